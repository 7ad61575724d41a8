"""Where a whole training run's wall time goes: env stepping, and everything else.

Run (from the repository root; about 10 minutes on 2 cores)::

    python benchmarks/bench_training_share.py                       # Walker2d-v5, both algorithms
    python benchmarks/bench_training_share.py --algos hapg --total-steps 1000000

Each algorithm trains once on the env with the paper's preset and 2 workers, for the preset's
whole budget (3·10⁶ probes on Walker2d-v5), into a temporary run folder (progress.csv,
checkpoints, TensorBoard when it is installed), as ``hapg train`` would. Episodes grow from
about 20 steps to hundreds during such a run, so a window at the start (what
``bench_sampling.py`` measures) is not a whole run.

The share outside env stepping is 1 − (workers' mean time in env.step and env.reset) / wall
time, from the end of the first iteration to the end of the run (worker start-up and imports
excluded; the whole ``learn`` call is shown beside it). It splits into:

* tail: within each sample call, the time a worker spent done and waiting for the slowest
  (``Sampler.tail_seconds``: max − mean of their rollout times). Each worker finishes the
  trajectory in flight when its share is reached, so the shares end unevenly, and unevenly
  fast cores add to it.
* rest of sampling: the rest of each sample call (from its submit to the end of its collect)
  outside env.step and env.reset: the workers' own loop (the policy's draw, buffer writes), θ
  out and the batch back, wake-ups, and what the main process does meanwhile (the previous
  iteration's CSV row and checkpoint, the parts weighed as they come back).
* update: the main process from the end of a collect to the next submit (the last parts'
  weights and sums, the step, the checks), while the workers wait.

The same run is also measured along its critical path: 1 − (env time of each sample call's
slowest worker, the one the call waited for) / wall time. That is the share of the wall time
in which the run was not waiting for an env step. The tail is not in it: while one worker
waits, the run is waiting for the other's env steps, which a faster sampler could not remove
(see the README's Sampling speed section).
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time

import hapg


def measure(algo_name: str, env: str, total_steps: int | None, workers: int) -> dict[str, float]:
    cls = hapg.HAPG if algo_name == "hapg" else hapg.REINFORCE
    with tempfile.TemporaryDirectory() as run_dir:
        algo = cls(env, preset="paper", seed=0, workers=workers, verbose=0, run_dir=run_dir)
        marks: list[tuple[float, float, float]] = []

        def note(a: hapg.algos.Algorithm) -> None:
            log = a.last_log
            marks.append((time.perf_counter(), log["time/env_seconds"], log["time/sample_seconds"]))

        algo.learn(total_steps, callback=note)
        t = algo.timings
    steady_wall = marks[-1][0] - marks[0][0]
    env_seconds = sum(m[1] for m in marks[1:])
    # The first iteration's slowest worker is taken to have spent the workers' mean env time:
    # one call of hundreds, and the two differ by the tail's small part of it.
    critical_env = t["critical_env_seconds"] - marks[0][1]
    sample_seconds = sum(m[2] for m in marks[1:])
    # The tail is only summed over the whole call; the first iteration's share of it is left
    # in proportion to its iterations.
    tail = t["tail_seconds"] * (len(marks) - 1) / len(marks)
    return {
        "probes": float(algo.num_timesteps),
        "iterations": float(len(marks)),
        "learn wall (s)": t["wall_seconds"],
        "whole learn call, share outside": 1 - t["env_seconds"] / t["wall_seconds"],
        "steady wall (s)": steady_wall,
        "steady share outside": 1 - env_seconds / steady_wall,
        "  tail": tail / steady_wall,
        "  rest of sampling": (sample_seconds - env_seconds - tail) / steady_wall,
        "  update": (steady_wall - sample_seconds) / steady_wall,
        "critical path: whole learn call, share outside": 1
        - t["critical_env_seconds"] / t["wall_seconds"],
        "critical path: steady share outside": 1 - critical_env / steady_wall,
        "final batch ep_len_mean": float(algo.last_log.get("rollout/ep_len_mean", float("nan"))),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--env", default="Walker2d-v5")
    parser.add_argument("--algos", default="reinforce,hapg")
    parser.add_argument("--total-steps", type=int, default=None, help="default: the preset's")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    print(f"# {platform.processor() or platform.machine()}, {os.cpu_count()} cores, hapg")
    print(f"# {args.env}, paper preset, {args.workers} workers, seed 0")
    load = os.getloadavg()[0]
    results = {}
    for name in args.algos.split(","):
        started = time.perf_counter()
        results[name] = measure(name, args.env, args.total_steps, args.workers)
        print(f"# {name}: {time.perf_counter() - started:.0f} s", flush=True)
    print(f"# load average before the runs: {load:.2f}, after: {os.getloadavg()[0]:.2f}\n")
    names = list(results)
    print("| | " + " | ".join(names) + " |")
    print("|---|" + "---:|" * len(names))
    for key in results[names[0]]:
        cells = []
        for name in names:
            value = results[name][key]
            if "share" in key or key.startswith("  "):
                cells.append(f"{100 * value:.1f} %")
            elif "(s)" in key or "ep_len" in key:
                cells.append(f"{value:.1f}")
            else:
                cells.append(f"{value:,.0f}")
        print(f"| {key} | " + " | ".join(cells) + " |")
    print("\ntarget (issue 3): < 10 % of a training run's wall time outside env stepping")
    for name in names:
        share = results[name]["steady share outside"]
        critical = results[name]["critical path: steady share outside"]
        print(
            f"- {name}: {100 * share:.1f} % {'PASS' if share < 0.10 else 'FAIL'} "
            f"(workers' mean); {100 * critical:.1f} % {'PASS' if critical < 0.10 else 'FAIL'} "
            "(critical path)"
        )


if __name__ == "__main__":
    main()
