"""Where one study job's iterations spend their time outside env stepping, call by call.

Run (from the repository root)::

    python benchmarks/profile_iteration.py Reacher-v5 stormpg --step-scale 0.01
    python benchmarks/profile_iteration.py Reacher-v5 stormpg --step-scale 0.01 --no-tensorboard
    python benchmarks/profile_iteration.py HumanoidStandup-v5 ismbpg --step-scale 0.01

It runs one window of bench_study_overhead.py (``workers=0``, the core on one thread, the
early window; ``--probes`` sets its length) with the pieces of an iteration wrapped, and prints
for each piece its time per probe, its calls, its median time a call (its own time: what the
wrapped pieces it calls took is left out) and its minor page faults a call. Everything is
counted from the end of the first iteration to the end of the last. The wrappers add about a
microsecond a call. ``--no-tensorboard`` runs without TensorBoard events, for the logger's cost;
``--cold-memory`` skips writing the free memory first (see benchmarks/warm_memory.py).
``--write-seconds 0`` writes progress.csv and TensorBoard at every iteration's end
(``hapg.logger.WRITE_SECONDS``), as hapg did before it queued the rows (it flushed the
TensorBoard file every 5 s even then, and this flushes it every time), for the queue's gain.

The names give what each piece is; "rollout outside env" is the rollout's time outside
env.step and env.reset, "the rest" the window's wall time less the env's and every piece's.
"""

from __future__ import annotations

import argparse
import functools
import resource
import statistics
import time
from collections import defaultdict
from typing import Any

import bench_study_overhead as study
from warm_memory import touch_free_memory

import hapg
import hapg.algos.base as base
import hapg.algos.recursion as recursion
import hapg.baselines as baselines
import hapg.logger as logger
import hapg.sampling as sampling
from hapg.policies import _MLPPolicy


def minor_faults() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("task")
    parser.add_argument("method")
    parser.add_argument("--step-scale", type=float, default=1.0, help="of the preset's step")
    parser.add_argument(
        "--probes", type=int, default=None, help="window length (default: the benchmark's)"
    )
    parser.add_argument("--no-tensorboard", action="store_true")
    parser.add_argument("--cold-memory", action="store_true", help="as in bench_study_overhead.py")
    parser.add_argument(
        "--write-seconds", type=float, default=None, help="hapg.logger.WRITE_SECONDS for the run"
    )
    args = parser.parse_args()
    hapg.set_num_threads(1)
    if not args.cold_memory:
        print(f"# {touch_free_memory()}", flush=True)
    if args.probes:
        study.window_steps = lambda task: args.probes  # type: ignore[assignment]
    if args.no_tensorboard:
        logger._tensorboard_writer = lambda folder: None  # type: ignore[assignment]
    if args.write_seconds is not None:
        logger.WRITE_SECONDS = args.write_seconds

    counting = [False]
    calls: dict[str, list[tuple[float, int]]] = defaultdict(list)  # (own seconds, faults)
    stack: list[float] = []  # the time of wrapped pieces called by the running one

    def wrap(owner: Any, name: str, label: str) -> None:
        inner = getattr(owner, name)

        @functools.wraps(inner)
        def timed(*a: Any, **k: Any) -> Any:
            if not counting[0]:
                return inner(*a, **k)
            stack.append(0.0)
            f0, t0 = minor_faults(), time.perf_counter()
            try:
                return inner(*a, **k)
            finally:
                spent, within = time.perf_counter() - t0, stack.pop()
                calls[label].append((spent - within, minor_faults() - f0))
                if stack:
                    stack[-1] += spent

        setattr(owner, name, timed)

    rollout = sampling.rollout

    def rollout_split(*a: Any, **k: Any) -> Any:
        t0 = time.perf_counter()
        batch, stats = rollout(*a, **k)
        if counting[0]:
            calls["rollout outside env"].append((stats.total_seconds - stats.env_seconds, 0))
            if stack:
                stack[-1] += time.perf_counter() - t0
        return batch, stats

    sampling.rollout = rollout_split
    for name in study.PASSES:
        wrap(_MLPPolicy, name, f"core: {name}")
    wrap(baselines._core, "linear_baseline_fit", "core: linear_baseline_fit")
    wrap(baselines._core, "linear_baseline_predict", "core: linear_baseline_predict")
    wrap(base, "discounted_returns", "discounted_returns")
    for owner, names in [
        (base.Algorithm, ["_weigh_part", "_sample_weighed", "_save_run_checkpoint", "_get_state",
                          "_record_common"]),
        (recursion.VarianceReduced, ["_iteration", "_importance_correction",
                                     "_hessian_correction", "_fresh_gradient"]),
        (sampling.Sampler, ["submit", "collect"]),
        (logger.Logger, ["dump", "write_pending"]),
    ]:  # fmt: skip
        for name in names:
            wrap(owner, name, name)

    marks: list[tuple[float, dict[str, int]]] = []
    learn = base.Algorithm.learn

    def learn_marked(self: Any, total: Any = None, callback: Any = None, **k: Any) -> Any:
        def noted(a: Any) -> Any:
            marks.append((time.perf_counter(), {key: len(v) for key, v in calls.items()}))
            counting[0] = True
            return callback(a) if callback else None

        return learn(self, total, callback=noted, **k)

    base.Algorithm.learn = learn_marked  # type: ignore[method-assign]
    r = study.measure(args.task, args.method, 0, "early", step_scale=args.step_scale)
    print(f"# {args.task} {args.method}, step × {args.step_scale:g}, {r['probes']:,} probes, "
          f"tensorboard {'off' if args.no_tensorboard else 'on'}, rows written every "
          f"{logger.WRITE_SECONDS:g} s: env {r['env_us']:.1f} µs a probe, the rest "
          f"{r['rest_us']:.2f}, share outside {100 * r['share']:.1f} %")  # fmt: skip
    last = marks[-1][1]  # calls up to the last mark
    rows, accounted = [], 0.0
    for label, values in calls.items():
        kept = values[: last.get(label, 0)]
        if not kept:
            continue
        total = sum(t for t, _ in kept)
        accounted += total
        rows.append((total, label, len(kept), statistics.median(t for t, _ in kept),
                     sum(f for _, f in kept) / len(kept)))  # fmt: skip
    print("| piece | µs a probe | calls | median µs a call | minor faults a call |")
    # (the rollout's faults are not counted)
    print("|---|---:|---:|---:|---:|")
    for total, label, n, median, f in sorted(rows, reverse=True):
        print(f"| {label} | {1e6 * total / r['probes']:.2f} | {n} | {1e6 * median:.0f} | {f:.0f} |")
    rest = r["rest_us"] - 1e6 * accounted / r["probes"]
    print(f"| the rest | {rest:.2f} | | | |")


if __name__ == "__main__":
    main()
