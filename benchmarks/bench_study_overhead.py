"""The share of a study job's wall time spent outside env stepping, per task, method and window.

Run (from the repository root)::

    python benchmarks/bench_study_overhead.py                        # everything
    python benchmarks/bench_study_overhead.py --tasks Humanoid-v5 --methods hapg,reinforce
    python benchmarks/bench_study_overhead.py --workers 0 --windows early

A study (``hapg compare``) runs each job with ``workers=0``, one job per core, and the core's
math on one thread. This measures such jobs: each method of the family with its ``default``
preset on each Table 1 task, for a window of two of HAPG's epochs (2·(N + (p − 1)·B) probes)
or four REINFORCE batches, whichever is longer (20,000 probes on every task), into a
temporary run folder (progress.csv and checkpoints, as in a study).

* **early**: from the random initial policy, whose episodes end after a few dozen steps on the
  tasks that end episodes early (the cart-pole, Walker2d, Humanoid).
* **late**: the same window on episodes that run to the horizon, as a trained policy's do:
  the env is wrapped so that it never ends an episode early (``NeverEndsEarly``; a fallen
  walker's physics then goes on). The other tasks never end early, so their two windows
  differ only in noise.

The share is measured along the run's critical path, as bench_training_share.py's is:
1 − (env.step and env.reset time of each sample call's slowest worker) / wall time, from the
end of the first iteration to the end of the window (start-up and imports excluded). With
``workers=0`` that is the main process's own time in env.step and env.reset. The window's last
iteration ends with a write of the logger's queued rows (``Logger.write_pending``), which a run
makes every 5 seconds and a window of a few seconds would otherwise leave out.

Every task and method with ``--workers 0`` took 8.5 minutes on the 2-core Zen 5 VM of
benchmarks/results_study_overhead.txt. Each row also gives the env time per probe, the
rest per probe (what a faster hapg could remove) and, with ``workers=0``, where that rest went:

* **sampling**: the rollout outside env.step and env.reset, the policy's draw and the loop;
* **fit**: the linear baseline's fit;
* **passes**: the policy's batched passes (gradients, Hessian-aided or importance-weighted
  corrections, log-probabilities);
* **other**: the rest, Python's own work between them (Ψ, logging, checkpoints).

The last column but one, also for ``workers=0``, is the share the run would have had if each of
its baseline fits had cost only its multiply-adds (the Gram matrix and the Cholesky factor) at
the rate that a large fit's Gram matrix streams at, measured just before the window
(:func:`gram_multiply_add_rate`). A large primal fit, REINFORCE's 5000 rows, costs about that;
the Cholesky and the smaller fits run slower. So the column says what the fit could gain at
most: a cell that misses the target in that column too cannot be brought under it by the fit.

``--repeats 3`` measures each cell three times, back to back, and keeps the run of the median
share, whose note gives all three: the host's speed moves by tens of percent from one minute to
the next.

Before it measures, it writes to three quarters of the free memory and frees it again
(``--cold-memory`` skips this): on a VM whose host backs the guest's memory only at its first
write, a run's first iterations would otherwise pay microseconds a page for their fresh buffers
(benchmarks/warm_memory.py). That is a cost of the VM's memory, not of a study's iterations: a
job that has run a while reuses pages it has already written.

Where a method's ``default`` preset stops the run before half the window is done (the family's
defaults were tuned on the cart-pole and carried over; an importance log-weight past
``max_log_weight`` stops most of them), the window is run again with the step size divided by
100, then 10⁴, then 10⁶, until it runs, and the row says so: an iteration's work does not
depend on the step size. Results: benchmarks/results_study_overhead.txt.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import math
import os
import platform
import statistics
import tempfile
import time
from collections.abc import Iterator
from typing import Any

import gymnasium as gym
import numpy as np
from warm_memory import touch_free_memory

import hapg
import hapg.sampling
from hapg import _core
from hapg.algos import ALGORITHMS
from hapg.baselines import LinearFeatureBaseline
from hapg.methods import METHOD_NAMES
from hapg.policies import _MLPPolicy
from hapg.presets import TABLE_1, make_config

TASKS = ["CartPole", "Swimmer-v5", "Reacher-v5", "Walker2d-v5", "Humanoid-v5",
         "HumanoidStandup-v5"]  # fmt: skip
TARGET = 0.10  # issue 14: under 10 % outside env stepping with workers=0
# Step sizes tried in turn, as divisors of the preset's, when its run stops early.
STEP_DIVISORS = {1e-2: "100", 1e-4: "10⁴", 1e-6: "10⁶"}
# The policy's batched passes, whose time the "passes" column sums.
PASSES = ("log_prob", "grad", "hvp", "hapg_terms", "hapg_correction", "importance_terms",
          "log_weights")  # fmt: skip


@contextlib.contextmanager
def time_spent(totals: dict[str, float], counting: list[bool]) -> Iterator[None]:
    """Sum into ``totals``, while ``counting[0]``, the time spent in the pieces an iteration is
    made of: the rollout outside env.step and env.reset (the policy's draw and the loop,
    ``"sampling"``), the baseline's fit (``"fit"``) and the policy's batched passes
    (``"passes"``). Each wrapper costs about a microsecond a call, and there are a few calls an
    iteration, so they do not move the shares."""
    patched: list[tuple[Any, str, Any]] = []

    def patch(owner: Any, name: str, key: str, inner: Any) -> None:
        @functools.wraps(inner)
        def timed(*args: Any, **kwargs: Any) -> Any:
            if not counting[0]:
                return inner(*args, **kwargs)
            started = time.perf_counter()
            try:
                return inner(*args, **kwargs)
            finally:
                totals[key] += time.perf_counter() - started

        patched.append((owner, name, inner))
        setattr(owner, name, timed)

    rollout = hapg.sampling.rollout

    def rollout_outside_env(*args: Any, **kwargs: Any) -> Any:
        batch, stats = rollout(*args, **kwargs)
        if counting[0]:
            totals["sampling"] += stats.total_seconds - stats.env_seconds
        return batch, stats

    patched.append((hapg.sampling, "rollout", rollout))
    hapg.sampling.rollout = rollout_outside_env  # what Sampler.collect calls with no workers
    fit = LinearFeatureBaseline.fit

    def counted_fit(self: LinearFeatureBaseline, batch: Any, targets: Any) -> None:
        if counting[0]:
            totals["fit_madds"] += fit_multiply_adds(batch.n_steps, batch.obs[0].size)
        return fit(self, batch, targets)

    patched.append((LinearFeatureBaseline, "fit", fit))
    LinearFeatureBaseline.fit = counted_fit  # type: ignore[method-assign]
    patch(LinearFeatureBaseline, "fit", "fit", LinearFeatureBaseline.fit)
    for name in PASSES:
        patch(_MLPPolicy, name, "passes", getattr(_MLPPolicy, name))
    try:
        yield
    finally:
        for owner, name, original in reversed(patched):
            setattr(owner, name, original)


def fit_multiply_adds(rows: int, obs_dim: int) -> float:
    """The multiply-adds of one baseline fit of ``rows`` steps, as the core chooses its form
    (rust/src/baseline.rs, ``fit``): the Gram matrix's upper triangle and its Cholesky
    factorization, f²n/2 + f³/6 (primal) or n²f/2 + n³/6 (dual), f = 2·obs_dim + 4 features."""
    n, f = float(rows), float(2 * obs_dim + 4)
    return min(f * f * n / 2 + f**3 / 6, n * n * f / 2 + n**3 / 6)


def gram_multiply_add_rate(obs_dim: int = 348, rows: tuple[int, int] = (1000, 9000)) -> float:
    """Multiply-adds a second of the core's fit of Humanoid-sized features, at the margin: the
    difference of two primal fits' median times (of five) over the difference of their Gram
    matrices' f²n/2 multiply-adds. That is the rate the Gram matrix streams at, packing and
    features included, with the fixed costs (the Cholesky, the copies) left out; measured here,
    in the same run, because the host's speed moves. A large fit costs about its multiply-adds
    at this rate; the Cholesky and the small dual fits run slower."""
    rng = np.random.default_rng(0)
    f = 2 * obs_dim + 4
    medians = []
    for n in rows:
        obs, targets = rng.standard_normal((n, obs_dim)), rng.standard_normal(n)
        step_index = (np.arange(n) % 500).astype(np.int64)
        times = []
        for _ in range(5):
            started = time.perf_counter()
            _core.linear_baseline_fit(obs, step_index, targets, 1e-5, 5)
            times.append(time.perf_counter() - started)
        medians.append(statistics.median(times))
    return f * f * (rows[1] - rows[0]) / 2 / (medians[1] - medians[0])


def at_floor_share(env: float, wall: float, fit: float, fit_floor: float) -> float:
    """The share outside env stepping had the fit taken ``fit_floor`` seconds, not ``fit``."""
    wall = wall - fit + fit_floor
    return 1 - env / wall if wall > 0 else math.nan


class NeverEndsEarly(gym.Wrapper):
    """Episodes end only at the horizon (``terminated`` is always False)."""

    def step(self, action: Any) -> Any:
        obs, reward, _, truncated, info = self.env.step(action)
        return obs, reward, False, truncated, info


def late_env(task: str) -> gym.Env:
    """``task``'s env at its Table 1 horizon, made so that it never ends an episode early."""
    t = TABLE_1[task]
    return NeverEndsEarly(gym.make(t.env_id, max_episode_steps=t.horizon))


def window_steps(task: str) -> int:
    """Two of HAPG's epochs, N + (p − 1)·B probes each, and at least four REINFORCE batches."""
    t = TABLE_1[task]
    return max(2 * (t.hapg_m0 + (t.hapg_p - 1) * t.hapg_m), 4 * t.reinforce_batch)


def measure(
    task: str, method: str, workers: int, window: str, step_scale: float = 1.0
) -> dict[str, Any]:
    # Just before the window, as the host's speed moves; for workers=0, the column's only rows.
    madd_rate = gram_multiply_add_rate() if workers == 0 else math.nan
    env: Any = task if window == "early" else functools.partial(late_env, task)
    cls = ALGORITHMS[method]
    settings = {}
    if step_scale != 1.0:
        key = "mbpg_k" if method in ("ismbpg", "hambpg") else "lr"
        settings[key] = getattr(make_config(task, method, preset="default"), key) * step_scale
    totals = {"sampling": 0.0, "fit": 0.0, "passes": 0.0, "fit_madds": 0.0}
    counting = [False]  # from the end of the first iteration on
    with tempfile.TemporaryDirectory() as run_dir, time_spent(totals, counting):
        algo = cls(env, preset="default", seed=0, workers=workers, verbose=0, run_dir=run_dir,
                   **settings)  # fmt: skip
        marks: list[tuple[float, int, float, dict[str, float]]] = []

        def note(a: hapg.algos.Algorithm) -> None:
            if a.num_timesteps >= window_steps(task) and a.logger is not None:
                a.logger.write_pending()  # the window's rows, as the run writes them every 5 s
            now = time.perf_counter()
            marks.append((now, a.num_timesteps, a.last_log["time/env_seconds"], dict(totals)))
            counting[0] = True

        stopped = ""
        try:
            algo.learn(window_steps(task), callback=note)
        except hapg.TrainingError as e:  # measured up to the stop, and said so
            stopped = str(e).split(":")[0]
        t = algo.timings
    probes = marks[-1][1] - marks[0][1]
    steady_wall = marks[-1][0] - marks[0][0]
    if workers == 0 or stopped:
        # The main process's own env time of the iterations after the first (with workers,
        # the workers' mean: a stopped run's last call is not in the marks).
        critical_env = sum(m[2] for m in marks[1:])
    else:
        # The first iteration's slowest worker is taken to have spent the workers' mean env
        # time (as in bench_training_share.py).
        critical_env = t["critical_env_seconds"] - marks[0][2]
    per_probe = 1e6 / max(probes, 1)
    done = {k: marks[-1][3][k] - marks[0][3][k] for k in totals}
    pieces = {k: per_probe * done[k] for k in ("sampling", "fit", "passes")}
    rest_us = per_probe * (steady_wall - critical_env)
    return {
        "iterations": len(marks),
        "probes": probes,
        "wall": steady_wall,
        "share": 1 - critical_env / steady_wall if steady_wall > 0 else math.nan,
        "env_us": per_probe * critical_env,
        "rest_us": rest_us,
        # With workers the rollouts run in the workers, and the fit may run inside the
        # sampler's wait: the pieces are given for workers=0 only.
        "pieces": {**pieces, "other": rest_us - sum(pieces.values())} if workers == 0 else None,
        # The share had each fit taken its multiply-adds at the Gram's rate.
        "share_fit_at_floor": at_floor_share(
            critical_env, steady_wall, done["fit"], done["fit_madds"] / madd_rate
        ),
        "ep_len": float(algo.last_log.get("rollout/ep_len_mean", math.nan)),
        "stopped": stopped,
    }


def measure_whole_window(task: str, method: str, workers: int, window: str) -> dict[str, Any]:
    """:func:`measure`, and again with the step size divided by 100, then 10⁴, then 10⁶, while
    the run stops (a log-weight past max_log_weight, say) before half the window: an
    iteration's work does not depend on the step size, only whether the run goes on."""
    r = measure(task, method, workers, window)
    r["note"] = ""
    if r["stopped"] and r["probes"] < window_steps(task) / 2:
        first = r["stopped"]
        for scale in STEP_DIVISORS:
            r = measure(task, method, workers, window, step_scale=scale)
            if not r["stopped"] or r["probes"] >= window_steps(task) / 2:
                break
        r["note"] = f"step size ÷ {STEP_DIVISORS[scale]} (the default stopped at {first})"
        if r["stopped"]:
            r["note"] += f"; stopped again at {r['stopped']}"
    elif r["stopped"]:
        r["note"] = f"stopped at {r['stopped']}, measured up to it"
    r["valid"] = r["probes"] >= window_steps(task) / 2
    return r


def median_run(task: str, method: str, workers: int, window: str, repeats: int) -> dict[str, Any]:
    """:func:`measure_whole_window` ``repeats`` times, back to back: the run whose share is the
    median (the host's speed moves by tens of percent from minute to minute), its note naming
    every run's share."""
    runs = [measure_whole_window(task, method, workers, window) for _ in range(max(repeats, 1))]
    if len(runs) == 1:
        return runs[0]
    valid = sorted((r for r in runs if r["valid"]), key=lambda r: r["share"])
    if not valid:
        return runs[0]
    chosen = dict(valid[(len(valid) - 1) // 2])
    shares = " / ".join(f"{100 * r['share']:.1f}" if r["valid"] else "—" for r in runs)
    median = f"median of {len(runs)} runs ({shares} %)"
    chosen["note"] = f"{median}; {chosen['note']}" if chosen["note"] else median
    return chosen


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tasks", default=",".join(TASKS))
    parser.add_argument("--methods", default=",".join(METHOD_NAMES))
    parser.add_argument("--workers", default="0,2")
    parser.add_argument("--windows", default="early,late")
    parser.add_argument(
        "--repeats",
        type=int,
        default=1,
        help="measure each cell this many times and keep the run of the median share",
    )
    parser.add_argument(
        "--cold-memory",
        action="store_true",
        help="skip writing to the free memory first (see benchmarks/warm_memory.py)",
    )
    args = parser.parse_args()
    tasks, methods = args.tasks.split(","), args.methods.split(",")
    workers = [int(w) for w in args.workers.split(",")]
    windows = args.windows.split(",")
    hapg.set_num_threads(1)  # as hapg compare runs each job (compare._run_job): one core a job
    print(f"# {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"hapg {hapg.__version__}")  # fmt: skip
    if not args.cold_memory:
        print(f"# {touch_free_memory()}", flush=True)
    print(f"# load average before: {os.getloadavg()[0]:.2f}", flush=True)
    print("| task | method | workers | window | ep. length | probes | wall (s) | env µs/probe "
          "| rest µs/probe | sampling | fit | passes | other | share outside "
          "| with the fit at its floor | note |")  # fmt: skip
    print("|---|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|")
    misses = []
    started = time.perf_counter()
    for task in tasks:
        for method in methods:
            for w in workers:
                for window in windows:
                    r = median_run(task, method, w, window, args.repeats)
                    share = f"{100 * r['share']:.1f} %" if r["valid"] else "—"
                    pieces = r["pieces"] or {}
                    split = " | ".join(
                        f"{pieces[k]:.1f}" if k in pieces else ""
                        for k in ("sampling", "fit", "passes", "other")
                    )
                    at_floor = f"{100 * r['share_fit_at_floor']:.1f} %" if pieces else ""
                    print(
                        f"| {task} | {method} | {w} | {window} | {r['ep_len']:.0f} "
                        f"| {r['probes']:,.0f} | {r['wall']:.1f} | {r['env_us']:.0f} "
                        f"| {r['rest_us']:.1f} | {split} | {share} | {at_floor} | {r['note']} |",
                        flush=True,
                    )
                    if w == 0 and r["valid"] and not r["share"] < TARGET:
                        misses.append(f"{task} {method} {window} ({share})")
                    elif not r["valid"]:
                        misses.append(f"{task} {method} {window} (not measured: {r['note']})")
    print(f"\n# load average after: {os.getloadavg()[0]:.2f}; "
          f"{time.perf_counter() - started:.0f} s in all")  # fmt: skip
    print(f"target: under {100 * TARGET:.0f} % outside env stepping with workers=0")
    print("- PASS" if not misses else "- FAIL: " + "; ".join(misses))


if __name__ == "__main__":
    main()
