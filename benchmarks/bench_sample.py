"""Where the time of one-observation `sample` and `mode` goes, net by net.

Run: python benchmarks/bench_sample.py

A 1-1 policy with no hidden layer shows the fixed cost of a call (the Python call, the array
checks and, for `sample` and the sampler's `stepper.step`, the access to the Generator's bit
generator); the paper's nets add their forward pass on top. The last row is Humanoid's first layer alone, with the rate at
which it reads its 278 KB of weights. Medians of 7 repeats of 20,000 calls each.
"""

import statistics
import timeit

import numpy as np

import hapg

NETS = {
    "1-1 (no hidden layer)": (1, (), 1),
    "Swimmer 8-32-32-2": (8, (32, 32), 2),
    "Walker2d 17-64-64-6": (17, (64, 64), 6),
    "Humanoid 348-100-50-25-17": (348, (100, 50, 25), 17),
}


def median_us(call, number: int = 20_000) -> float:
    return statistics.median(timeit.repeat(call, number=number, repeat=7)) / number * 1e6


def main() -> None:
    rng = np.random.default_rng(0)
    print("| net | mode (µs) | sample (µs) | stepper.step (µs) |")
    print("|---|---:|---:|---:|")
    for name, (obs_dim, hidden, act_dim) in NETS.items():
        policy = hapg.GaussianMLPPolicy(obs_dim, act_dim, hidden, seed=0)
        obs = rng.standard_normal(obs_dim)
        mode = median_us(lambda: policy.mode(obs))  # noqa: B023
        sample = median_us(lambda: policy.sample(obs, rng))  # noqa: B023
        # The sampler's call per step: it also keeps the observation and the action.
        bounds = -np.ones(act_dim), np.ones(act_dim)
        stepper = policy.stepper(rng, *bounds, capacity=2_000 * 7)
        step = median_us(lambda: stepper.step(obs), number=2_000)  # noqa: B023
        print(f"| {name} | {mode:.2f} | {sample:.2f} | {step:.2f} |")
    layer = hapg.GaussianMLPPolicy(348, 100, (), seed=0)
    obs = rng.standard_normal(348)
    mode = median_us(lambda: layer.mode(obs))
    weight_bytes = 348 * 100 * 8
    print(
        f"\nHumanoid's first layer alone (348→100): mode {mode:.2f} µs, "
        f"{weight_bytes / mode / 1e3:.0f} GB/s of weights"
    )


if __name__ == "__main__":
    main()
