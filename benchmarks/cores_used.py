"""How many cores one study job uses: its process's CPU time over its wall time.

Run (from the repository root)::

    python benchmarks/cores_used.py Humanoid-v5 hapg,reinforce --probes 30000
    python benchmarks/cores_used.py Humanoid-v5 hapg --workers 2

A study runs one job per core (``workers=0``, the core's math on one thread), so a job that
burns more than one core takes it from the other job. Each method runs ``--probes`` probes
with its ``default`` preset into a temporary run folder, twice, alternated: as hapg runs it,
and with ``learn``'s hold of numpy's BLAS to one thread taken out (OpenBLAS's idle threads
spin on the other core after a long dot product). It prints the wall time, the process's
CPU time (every thread's, from ``resource.getrusage``) and their ratio, the cores used.
With ``--workers 2`` that is the main process alone, which should sleep while the workers
step: what it burns beyond its own work comes out of the workers' two cores.
"""

from __future__ import annotations

import argparse
import contextlib
import resource
import tempfile
import time
from typing import Any

import hapg
import hapg.algos.base as base
from hapg.algos import ALGORITHMS
from hapg.methods import METHOD_NAMES


def cores_used(task: str, method: str, probes: int, workers: int) -> tuple[float, float]:
    """(wall seconds, CPU seconds) of ``learn(probes)``."""
    cls = ALGORITHMS[method]
    with tempfile.TemporaryDirectory() as run_dir:
        algo = cls(task, preset="default", seed=0, workers=workers, verbose=0, run_dir=run_dir)
        before, started = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
        algo.learn(probes)
        after, wall = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter() - started
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("task")
    parser.add_argument("methods", help=f"comma-separated, of {', '.join(METHOD_NAMES)}")
    parser.add_argument("--probes", type=int, default=30_000)
    parser.add_argument("--workers", type=int, default=0)
    args = parser.parse_args()
    hapg.set_num_threads(1)  # as hapg compare runs its jobs
    pinned = base.threadpool_limits

    def unpinned(**kwargs: Any) -> contextlib.AbstractContextManager[None]:
        return contextlib.nullcontext()

    print(f"# {args.task}, {args.probes:,} probes, workers={args.workers}, the core on one thread")
    print("| method | numpy's BLAS | wall (s) | CPU (s) | cores used |")
    print("|---|---|---:|---:|---:|")
    for method in args.methods.split(","):
        for label, limits in (("one thread (hapg)", pinned), ("OpenBLAS's default", unpinned)):
            base.threadpool_limits = limits  # type: ignore[assignment]
            wall, cpu = cores_used(args.task, method, args.probes, args.workers)
            print(f"| {method} | {label} | {wall:.2f} | {cpu:.2f} | {cpu / wall:.3f} |")
        base.threadpool_limits = pinned  # type: ignore[assignment]


if __name__ == "__main__":
    main()
