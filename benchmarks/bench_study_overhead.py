"""The share of a study job's wall time spent outside env stepping, per task, method and window.

Run (from the repository root)::

    python benchmarks/bench_study_overhead.py                        # everything (~40 min)
    python benchmarks/bench_study_overhead.py --tasks Humanoid-v5 --methods hapg,reinforce
    python benchmarks/bench_study_overhead.py --workers 0 --windows early

A study (``hapg compare``) runs each job with ``workers=0``, one job per core. This measures
such jobs: each method of the family with its ``default`` preset on each Table 1 task, for a
window of about two of HAPG's epochs (2·(N + (p − 1)·B) probes: 19,000 on the 500-step tasks),
into a temporary run folder (progress.csv and checkpoints, as in a study).

* **early**: from the random initial policy, whose episodes end after a few dozen steps on the
  tasks that end episodes early (the cart-pole, Walker2d, Humanoid).
* **late**: the same window on episodes that run to the horizon, as a trained policy's do.
  The env is made so that it does not end episodes early (MuJoCo's
  ``terminate_when_unhealthy=False``; the cart-pole with its bounds removed). The other
  tasks never end early, so their two windows differ only in noise.

The share is measured along the run's critical path, as bench_training_share.py's is:
1 − (env.step and env.reset time of each sample call's slowest worker) / wall time, from the
end of the first iteration to the end of the window (start-up and imports excluded). With
``workers=0`` that is the main process's own time in env.step and env.reset.

Each row also gives the env time per probe, the rest per probe (what a faster hapg could
remove), and the wall time of the window. Results: benchmarks/results_study_overhead.txt.
"""

from __future__ import annotations

import argparse
import functools
import math
import os
import platform
import tempfile
import time
from typing import Any

import gymnasium as gym

import hapg
from hapg.algos import ALGORITHMS
from hapg.methods import METHOD_NAMES
from hapg.presets import TABLE_1

TASKS = ["CartPole", "Swimmer-v5", "Reacher-v5", "Walker2d-v5", "Humanoid-v5",
         "HumanoidStandup-v5"]  # fmt: skip
TARGET = 0.10  # issue 14: under 10 % outside env stepping with workers=0


def late_env(env_id: str) -> gym.Env:
    """``env_id`` made so that it never ends an episode early (only at the horizon)."""
    if env_id in ("Walker2d-v5", "Humanoid-v5", "Hopper-v5", "Ant-v5"):
        return gym.make(env_id, terminate_when_unhealthy=False)
    env = gym.make(env_id)
    if hasattr(env.unwrapped, "bounds"):  # hapg's continuous cart-pole
        env.unwrapped.bounds = tuple(math.inf for _ in env.unwrapped.bounds)
    return env


def window_steps(task: str) -> int:
    t = TABLE_1[task]
    return 2 * (t.hapg_m0 + (t.hapg_p - 1) * t.hapg_m)


def measure(task: str, method: str, workers: int, window: str) -> dict[str, float]:
    env_id = TABLE_1[task].env_id
    env: Any = task if window == "early" else functools.partial(late_env, env_id)
    cls = ALGORITHMS[method]
    with tempfile.TemporaryDirectory() as run_dir:
        algo = cls(env, preset="default", seed=0, workers=workers, verbose=0, run_dir=run_dir)
        marks: list[tuple[float, int, float]] = []

        def note(a: hapg.algos.Algorithm) -> None:
            marks.append((time.perf_counter(), a.num_timesteps, a.last_log["time/env_seconds"]))

        algo.learn(window_steps(task), callback=note)
        t = algo.timings
    probes = marks[-1][1] - marks[0][1]
    steady_wall = marks[-1][0] - marks[0][0]
    # The first iteration's slowest worker is taken to have spent the workers' mean env time
    # (as in bench_training_share.py); with workers=0 the two are the same.
    critical_env = t["critical_env_seconds"] - marks[0][2]
    return {
        "iterations": len(marks),
        "probes": probes,
        "wall": steady_wall,
        "share": 1 - critical_env / steady_wall if steady_wall > 0 else math.nan,
        "env_us": 1e6 * critical_env / max(probes, 1),
        "rest_us": 1e6 * (steady_wall - critical_env) / max(probes, 1),
        "ep_len": float(algo.last_log.get("rollout/ep_len_mean", math.nan)),
        "learn_wall": t["wall_seconds"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tasks", default=",".join(TASKS))
    parser.add_argument("--methods", default=",".join(METHOD_NAMES))
    parser.add_argument("--workers", default="0,2")
    parser.add_argument("--windows", default="early,late")
    args = parser.parse_args()
    tasks, methods = args.tasks.split(","), args.methods.split(",")
    workers = [int(w) for w in args.workers.split(",")]
    windows = args.windows.split(",")
    print(f"# {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"hapg {hapg.__version__}")  # fmt: skip
    print(f"# load average before: {os.getloadavg()[0]:.2f}", flush=True)
    print("| task | method | workers | window | ep. length | probes | wall (s) | env µs/probe "
          "| rest µs/probe | share outside |")  # fmt: skip
    print("|---|---|---:|---|---:|---:|---:|---:|---:|---:|")
    misses = []
    started = time.perf_counter()
    for task in tasks:
        for method in methods:
            for w in workers:
                for window in windows:
                    r = measure(task, method, w, window)
                    print(
                        f"| {task} | {method} | {w} | {window} | {r['ep_len']:.0f} "
                        f"| {r['probes']:,.0f} | {r['wall']:.1f} | {r['env_us']:.0f} "
                        f"| {r['rest_us']:.0f} | {100 * r['share']:.1f} % |",
                        flush=True,
                    )
                    if w == 0 and not r["share"] < TARGET:
                        misses.append(f"{task} {method} {window} ({100 * r['share']:.1f} %)")
    print(f"\n# load average after: {os.getloadavg()[0]:.2f}; "
          f"{time.perf_counter() - started:.0f} s in all")  # fmt: skip
    print(f"target: under {100 * TARGET:.0f} % outside env stepping with workers=0")
    print("- PASS" if not misses else "- FAIL: " + "; ".join(misses))


if __name__ == "__main__":
    main()
