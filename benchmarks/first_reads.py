"""What an iteration's first reads of a batch cost, on the caches the env's steps leave.

Run (from the repository root)::

    python benchmarks/first_reads.py

It runs IS-MBPG on Reacher-v5 (``workers=0``, the core on one thread, 500-probe iterations of
one episode each) and, at each iteration's first ``discounted_returns`` (the first read of the
fresh batch), times in turn, on that batch:

- the step index in numpy's five calls (``np.arange(n) − np.repeat(starts, lengths)``, with
  ``starts`` from ``np.cumsum``), as ``Batch.step_index`` made it before it was one call;
- the core's one call, ``_core.step_index``;
- ``discounted_returns`` itself, then once more at once (warm).

The two step-index forms take turns at going first, iteration by iteration, and each is
reported (median) when it went first, so that both pay the cold caches alike. The two forms
are checked to agree.
"""

from __future__ import annotations

import statistics
import tempfile
import time

import numpy as np

import hapg
import hapg.algos.base as base
from hapg import _core
from hapg.returns import discounted_returns


def numpy_step_index(lengths: np.ndarray) -> np.ndarray:
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    return np.arange(int(lengths.sum()), dtype=np.int64) - np.repeat(starts, lengths)


def main() -> None:
    hapg.set_num_threads(1)
    first: dict[str, list[float]] = {"numpy": [], "core": []}
    returns_first: list[float] = []
    returns_again: list[float] = []

    def timed(part, gamma, kind):  # type: ignore[no-untyped-def]
        lengths = np.ascontiguousarray(part.lengths, dtype=np.int64)
        order = ("numpy", "core") if len(returns_first) % 2 == 0 else ("core", "numpy")
        results = {}
        for j, name in enumerate(order):
            started = time.perf_counter()
            results[name] = (
                numpy_step_index(lengths) if name == "numpy" else _core.step_index(lengths)
            )
            if j == 0:
                first[name].append(time.perf_counter() - started)
        assert np.array_equal(results["numpy"], results["core"])
        started = time.perf_counter()
        out = discounted_returns(part, gamma, kind)
        middle = time.perf_counter()
        discounted_returns(part, gamma, kind)
        returns_first.append(middle - started)
        returns_again.append(time.perf_counter() - middle)
        return out

    base.discounted_returns = timed  # type: ignore[assignment]
    with tempfile.TemporaryDirectory() as run_dir:
        # The default preset's step stops the run on Reacher (a log-weight past its limit);
        # a hundredth of it does not change an iteration's work.
        default = hapg.ISMBPG("Reacher-v5", verbose=0, workers=0).config.mbpg_k
        algo = hapg.ISMBPG("Reacher-v5", seed=0, workers=0, verbose=0, run_dir=run_dir,
                           mbpg_k=default / 100)  # fmt: skip
        algo.learn(60_000)

    def median_us(values: list[float]) -> float:
        return statistics.median(values) * 1e6

    print(f"Reacher-v5 IS-MBPG, {len(returns_first)} iterations, medians:")
    for name in ("numpy", "core"):
        print(f"  step index, {name:5s} form, when first: {median_us(first[name]):6.1f} µs")
    print(f"  discounted_returns after them: {median_us(returns_first):6.1f} µs, "
          f"at once again: {median_us(returns_again):6.1f} µs")  # fmt: skip


if __name__ == "__main__":
    main()
