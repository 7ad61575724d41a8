"""A loop of baseline fits on one batch, to run under a profiler.

Run (from the repository root)::

    perf record -g python benchmarks/profile_fit.py 1024
    perf report --no-children

It fits Humanoid's 700 features (348 observation values, random) to random targets, ``ROWS``
rows (1024 by default: the two 500-probe batches a Hessian-aided method fits at once), 200
times on one thread, and prints the mean time of a fit.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import hapg
from hapg import _core


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("rows", type=int, nargs="?", default=1024)
    parser.add_argument("--fits", type=int, default=200)
    args = parser.parse_args()
    hapg.set_num_threads(1)
    rng = np.random.default_rng(0)
    obs = rng.standard_normal((args.rows, 348))
    step_index = (np.arange(args.rows) % 22).astype(np.int64)  # Humanoid's early episodes
    targets = rng.standard_normal(args.rows)
    started = time.perf_counter()
    for _ in range(args.fits):
        _core.linear_baseline_fit(obs, step_index, targets, 1e-5, 5)
    print(f"{(time.perf_counter() - started) / args.fits * 1e3:.2f} ms a fit of {args.rows} rows")


if __name__ == "__main__":
    main()
