"""The sampler's own time per probe, outside ``env.step`` and ``env.reset``, on one env.

Run (from the repository root), alternating builds to compare them (see
baseline_fit_ab.py)::

    python benchmarks/rollout_outside_env.py CartPole-v1 --hidden 32,32
    PYTHONPATH=/tmp/build-before python benchmarks/rollout_outside_env.py CartPole-v1 --hidden 32,32

It runs ``hapg.sampling.rollout`` six times, 20,000 probes each, with a categorical policy on a
Discrete env and a Gaussian one on a Box env, at the policy's initial θ, and prints the median
over the six of (rollout time − env time) per probe and of the env time per probe, and an MD5 of
the last batch's observations and actions, so that two builds can be compared for their bits.
"""

from __future__ import annotations

import argparse
import hashlib

import gymnasium as gym
import numpy as np

import hapg
from hapg import sampling
from hapg.policies import CategoricalMLPPolicy, GaussianMLPPolicy, Policy


def main() -> None:
    parser = argparse.ArgumentParser(description="The sampler's own time per probe.")
    parser.add_argument("env")
    parser.add_argument("--hidden", default="32,32", help="hidden layer widths")
    parser.add_argument("--probes", type=int, default=20_000)
    args = parser.parse_args()
    hapg.set_num_threads(1)
    env = gym.make(args.env)
    hidden = tuple(int(w) for w in args.hidden.split(","))
    obs_dim = env.observation_space.shape[0]  # type: ignore[index]
    policy: Policy
    if isinstance(env.action_space, gym.spaces.Discrete):
        policy = CategoricalMLPPolicy(obs_dim, int(env.action_space.n), hidden, seed=0)
    else:
        policy = GaussianMLPPolicy(obs_dim, env.action_space.shape[0], hidden, seed=0)  # type: ignore[index]
    horizon = env.spec.max_episode_steps if env.spec and env.spec.max_episode_steps else 1000
    theta = policy.get_params()
    outside, inside = [], []
    for repeat in range(6):
        batch, stats = sampling.rollout(
            env, policy, horizon, args.probes, theta, None, np.random.SeedSequence(repeat)
        )
        outside.append((stats.total_seconds - stats.env_seconds) / batch.n_steps)
        inside.append(stats.env_seconds / batch.n_steps)
    digest = hashlib.md5(batch.obs.tobytes() + batch.actions.tobytes()).hexdigest()[:8]
    print(
        f"hapg from {hapg.__file__}: {args.env}, {hidden} net: outside the env "
        f"{1e6 * float(np.median(outside)):.2f} µs a probe, in it "
        f"{1e6 * float(np.median(inside)):.2f} (medians of 6; batch {digest})"
    )


if __name__ == "__main__":
    main()
