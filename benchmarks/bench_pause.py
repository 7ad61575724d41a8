"""The core's batched calls when they follow a pause, as they do in training.

Run (from the repository root)::

    python benchmarks/bench_pause.py

In a training run the main process sleeps while the sampler's workers step the envs, then
makes one batched core call (the HAPG correction, or the policy gradient). By then the core's
pool threads have been asleep for tens of milliseconds, and on a VM a sleeping thread can take
a millisecond to wake. This times the calls back to back and after a 40 ms sleep (the length
of an inner HAPG batch on Walker2d-v5 with 2 workers), on the Walker2d net (17-64-64-6) and a
batch shaped like an inner HAPG batch there (656 steps in 4 trajectories), with 1 and 2
threads, and prints the medians. The bits are the same in every case; only the time differs.
"""

from __future__ import annotations

import platform
import time

import numpy as np

import hapg

REPEATS = 40
PAUSE_SECONDS = 0.04


def main() -> None:
    rng = np.random.default_rng(0)
    policy = hapg.GaussianMLPPolicy(17, 6, (64, 64), seed=0)
    theta = policy.get_params()
    lengths = np.array([200, 151, 185, 120])
    n = int(lengths.sum())
    obs, actions, weights = (
        rng.standard_normal((n, 17)),
        rng.standard_normal((n, 6)),
        rng.standard_normal(n),
    )
    v = 1e-3 * rng.standard_normal(len(theta))
    alphas = rng.random(len(lengths))
    calls = {
        "hapg_correction": lambda: policy.hapg_correction(
            obs, actions, weights, lengths, theta, v, alphas
        ),
        "grad": lambda: policy.grad(obs, actions, weights),
    }
    print(f"# {platform.processor() or platform.machine()}, hapg {hapg.__version__}")
    print(f"Walker2d net, {n} steps in {len(lengths)} trajectories; median of {REPEATS} calls\n")
    print("| call | threads | back to back (ms) | after a 40 ms pause (ms) | ratio |")
    print("|---|---:|---:|---:|---:|")
    default_threads = hapg.num_threads()
    for name, call in calls.items():
        for threads in (1, 2):
            hapg.set_num_threads(threads)
            call()
            hot, paused = [], []
            for _ in range(REPEATS):
                t = time.perf_counter()
                call()
                hot.append(time.perf_counter() - t)
            for _ in range(REPEATS):
                time.sleep(PAUSE_SECONDS)
                t = time.perf_counter()
                call()
                paused.append(time.perf_counter() - t)
            a, b = 1e3 * np.median(hot), 1e3 * np.median(paused)
            print(f"| {name} | {threads} | {a:.2f} | {b:.2f} | {b / a:.2f} |")
    hapg.set_num_threads(default_threads)


if __name__ == "__main__":
    main()
