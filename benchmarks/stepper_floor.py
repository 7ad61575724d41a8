"""The rollout loop's own cost a step, with an env whose step does nothing.

Run (from the repository root)::

    python benchmarks/stepper_floor.py
    python benchmarks/stepper_floor.py --hidden 32,32 --obs-dim 10 --act-dim 2

``GaussianStepper.episode`` (what ``hapg.sampling.rollout`` runs an episode with) steps a
Python function that returns one fixed ``(obs, reward, terminated, truncated, info)`` tuple, so
what it takes a step is the loop itself: the call of the step function from the core, the
parsing of its result, the observation kept, the policy's draw with the numpy Generator's lock,
the clipped action made for the env, and the two clock reads around the call. The default net
and sizes are the cart-pole's (Table 1: 4 observations, 1 action, one hidden layer of 8). It
prints the median over ten blocks of 100 episodes of 100 steps, and, for scale, a bare Python
call of the same function.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

import hapg
from hapg.policies import GaussianMLPPolicy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--hidden", default="8", help="hidden layer widths")
    parser.add_argument("--obs-dim", type=int, default=4)
    parser.add_argument("--act-dim", type=int, default=1)
    args = parser.parse_args()
    hapg.set_num_threads(1)
    hidden = tuple(int(w) for w in args.hidden.split(","))
    policy = GaussianMLPPolicy(args.obs_dim, args.act_dim, hidden, seed=0)
    obs = np.zeros(args.obs_dim)
    result = (obs, 1.0, False, False, {})

    def step(action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, float]]:
        return result

    rng = np.random.default_rng(0)
    low, high = np.full(args.act_dim, -10.0), np.full(args.act_dim, 10.0)
    episodes, horizon = 100, 100
    per_step = []
    for _ in range(10):
        stepper = policy.stepper(rng, low, high, episodes * horizon + horizon)
        started = time.perf_counter()
        for _ in range(episodes):
            stepper.episode(step, obs, horizon)
        per_step.append((time.perf_counter() - started) / (episodes * horizon))
        stepper.take()
    started = time.perf_counter()
    for _ in range(episodes * horizon):
        step(obs)
    bare = (time.perf_counter() - started) / (episodes * horizon)
    print(f"{args.obs_dim}-{'-'.join(map(str, hidden))}-{args.act_dim} net: the loop takes "
          f"{1e6 * statistics.median(per_step):.2f} µs a step with a step that does nothing "
          f"(median of 10 blocks); a bare Python call of that step takes "
          f"{1e6 * bare:.2f} µs")  # fmt: skip


if __name__ == "__main__":
    main()
