"""The core's batched calls when they follow a pause, as they do in training.

Run (from the repository root)::

    python benchmarks/bench_pause.py

In a training run the main process sleeps while the sampler's workers step the envs, then
makes one batched core call (the HAPG correction, or the policy gradient). By then the core's
pool threads have been asleep for tens of milliseconds, and on a VM a sleeping thread can take
a millisecond to wake. This times the calls back to back and after a 40 ms sleep (the length
of an inner HAPG batch on Walker2d-v5 with 2 workers), on the Walker2d net (17-64-64-6) and a
batch shaped like an inner HAPG batch there (656 steps in 4 trajectories), and on 16
trajectories just over and under one chunk of 128 steps (which nest a parallel call inside
each trajectory's), with 1 and 2 threads, and prints the medians. It also checks that every
call of a row returns the same bits.
"""

from __future__ import annotations

import platform
import time

import numpy as np
from numpy.typing import NDArray

import hapg

REPEATS = 40
PAUSE_SECONDS = 0.04


def time_shape(shape: str, lengths: NDArray[np.int64], rng: np.random.Generator) -> None:
    """One table row per call and thread count for a batch of trajectories of ``lengths``."""
    policy = hapg.GaussianMLPPolicy(17, 6, (64, 64), seed=0)
    theta = policy.get_params()
    v = 1e-3 * rng.standard_normal(len(theta))
    n = int(lengths.sum())
    obs, actions = rng.standard_normal((n, 17)), rng.standard_normal((n, 6))
    weights, alphas = rng.standard_normal(n), rng.random(len(lengths))
    calls = {
        "hapg_correction": lambda: policy.hapg_correction(
            obs, actions, weights, lengths, theta, v, alphas
        ),
        "grad": lambda: policy.grad(obs, actions, weights),
    }
    for name, call in calls.items():
        reference = call()
        for threads in (1, 2):
            hapg.set_num_threads(threads)
            call()
            hot, paused = [], []
            for pause, times in ((0.0, hot), (PAUSE_SECONDS, paused)):
                for _ in range(REPEATS):
                    time.sleep(pause)
                    t = time.perf_counter()
                    out = call()
                    times.append(time.perf_counter() - t)
                    assert np.array_equal(out, reference), "a call returned other bits"
            a, b = 1e3 * np.median(hot), 1e3 * np.median(paused)
            print(f"| {name} | {shape} | {threads} | {a:.2f} | {b:.2f} | {b / a:.2f} |")


def main() -> None:
    rng = np.random.default_rng(0)
    print(f"# {platform.processor() or platform.machine()}, hapg {hapg.__version__}")
    print(f"Walker2d net; median of {REPEATS} calls\n")
    print(
        "| call | trajectories | threads | back to back (ms) | after a 40 ms pause (ms) | ratio |"
    )
    print("|---|---|---:|---:|---:|---:|")
    default_threads = hapg.num_threads()
    time_shape("200, 151, 185, 120", np.array([200, 151, 185, 120]), rng)
    time_shape("129, 128 × 15", np.array([129] + [128] * 15), rng)
    hapg.set_num_threads(default_threads)
    print("\nevery call of a row returned the same bits, whatever the thread count")


if __name__ == "__main__":
    main()
