"""What a lockstep sampler would save on the policy's draw: K envs stepped in turn, with one
batched draw for their K observations, against one draw after each env step.

Run (from the repository root)::

    python benchmarks/lockstep_draw.py 8

The sampler draws each action alone, right after its env's step, so every draw reads the net's
weights again, from the farther caches that the step leaves it (333 KB for Humanoid's Table 1
net). A sampler that stepped K envs in one process and drew their K actions in one
``GaussianMLP.sample`` call would read the weights once for K probes. This times both on
Humanoid-v5 with Table 1's net, from Python: ``stepper.step`` after each ``env.step``, and
``sample`` of the K observations (with the clip to the action bounds) after K of them. It prints
the median over five rounds of 3,000 probes of each, in µs a probe; env.step is not counted.

Both ways here pay a Python call a draw (the sampler's episodes call the stepper from the
core instead), so the difference, not either figure, is what a lockstep sampler would gain.
Such a sampler would change every batch's bits (its random streams would depend on K), and
HAPG's inner batches, whose trajectories each run at their own θ + a·v, could not share one
set of weights. Results: benchmarks/results_lockstep_draw.txt.
"""

from __future__ import annotations

import argparse
import statistics
import time

import gymnasium as gym
import numpy as np

import hapg
from hapg import _core

PROBES = 3000
ROUNDS = 5


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("envs", type=int, nargs="?", default=8, help="K, the envs in lockstep")
    args = parser.parse_args()
    k = args.envs
    hapg.set_num_threads(1)
    envs = [gym.make("Humanoid-v5") for _ in range(k)]
    obs = np.stack([env.reset(seed=i)[0] for i, env in enumerate(envs)])
    policy = _core.GaussianMLP(obs.shape[1], envs[0].action_space.shape[0], [100, 50, 25])
    policy.set_params(np.random.default_rng(0).standard_normal(policy.num_params) * 0.05)
    rng = np.random.default_rng(1)
    low = envs[0].action_space.low.astype(np.float64)
    high = envs[0].action_space.high.astype(np.float64)

    def step(i: int, action: np.ndarray) -> None:
        next_obs, _, terminated, truncated, _ = envs[i].step(action)
        if terminated or truncated:
            next_obs, _ = envs[i].reset()
        obs[i] = next_obs

    def one_at_a_time() -> float:
        stepper = policy.stepper(rng, low, high, PROBES + k)
        drawing = 0.0
        for _ in range(PROBES // k):
            for i in range(k):
                started = time.perf_counter()
                action = stepper.step(obs[i])
                drawing += time.perf_counter() - started
                step(i, action)
        return drawing / (PROBES // k * k)

    def in_lockstep() -> float:
        drawing = 0.0
        for _ in range(PROBES // k):
            started = time.perf_counter()
            actions = np.clip(policy.sample(obs, rng), low, high)
            drawing += time.perf_counter() - started
            for i in range(k):
                step(i, actions[i])
        return drawing / (PROBES // k * k)

    times: dict[str, list[float]] = {"one draw a step": [], f"one draw for {k} steps": []}
    for _ in range(ROUNDS):  # alternated, so that the host's speed moves both alike
        times["one draw a step"].append(one_at_a_time())
        times[f"one draw for {k} steps"].append(in_lockstep())
    for name, seconds in times.items():
        rounds = ", ".join(f"{s * 1e6:.2f}" for s in seconds)
        print(
            f"Humanoid-v5, K = {k}, {name}: {statistics.median(seconds) * 1e6:.2f} µs a probe "
            f"(rounds {rounds})"
        )


if __name__ == "__main__":
    main()
