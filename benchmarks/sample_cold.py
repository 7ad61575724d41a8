"""How long the sampling loop's one-observation ``stepper.step`` takes when other work has pushed
the policy's weights and the stepper's code out of the caches in between, as an env step does.

Run (from the repository root; under a minute each)::

    python benchmarks/sample_cold.py
    python benchmarks/sample_cold.py --env Humanoid-v5

Without ``--env``: the Walker2d-v5 policy of Table 1 (17-64-64-6, about 46 KB of float64
weights) draws one action per call; before each call the script adds 1 to an array of the size
shown (0 KiB: nothing in between, the hot case). It prints the median over 3000 calls for each
size.

With ``--env``: the env's policy of Table 1 and an 8-unit one, each stepped three ways, 3000
calls a way in five alternated rounds: back to back; with the env's physics between two calls
(``mujoco.mj_step`` for one env step's frames, reset every 30 steps as an early episode ends);
and with the env's own ``env.step`` between two calls (reset when the episode ends). It prints
each way's median over the rounds of the per-round medians.

With ``--env`` and ``--path-point``: ``set_params_along``, which HAPG's sampler calls once an
episode to put the policy at the trajectory's point θ + a·v of the path, for the env's Table 1
net, 300 calls a way in five alternated rounds: back to back, and after an early episode's
22 ``env.step`` calls (zero actions) in between.
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Any

import gymnasium as gym
import numpy as np

from hapg.policies import GaussianMLPPolicy
from hapg.presets import TABLE_1


def traffic_sizes() -> None:
    policy = GaussianMLPPolicy(17, 6, (64, 64), seed=0)
    low, high = -np.ones(6), np.ones(6)
    rng = np.random.default_rng(0)
    obs = np.zeros(17)
    for kib in (0, 32, 128, 512, 1024, 2048, 4096, 16384):
        traffic = np.ones(kib * 128) if kib else None  # kib KiB of float64
        times = []
        stepper = policy.stepper(rng, low, high, 3000)
        for _ in range(3000):
            if traffic is not None:
                traffic += 1.0  # reads and writes every line
            started = time.perf_counter()
            stepper.step(obs)
            times.append(time.perf_counter() - started)
        print(f"{kib:6d} KiB between calls: stepper.step median {1e6 * np.median(times):.2f} µs")


def table_1_net(env_id: str) -> tuple[int, ...]:
    """The hidden sizes of ``env_id``'s Table 1 policy, or 64-64 for an env not in Table 1."""
    task = next((t for t in TABLE_1.values() if t.env_id == env_id), None)
    return task.hidden_sizes if task else (64, 64)


def between_env_steps(env_id: str) -> None:
    import mujoco

    env = gym.make(env_id)
    model, data = env.unwrapped.model, env.unwrapped.data  # type: ignore[attr-defined]
    frames = env.unwrapped.frame_skip  # type: ignore[attr-defined]
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]  # type: ignore[index]
    low = np.asarray(env.action_space.low, dtype=np.float64)  # type: ignore[attr-defined]
    high = np.asarray(env.action_space.high, dtype=np.float64)  # type: ignore[attr-defined]
    nets = {"Table 1's": table_1_net(env_id), "8-unit": (8,)}
    first, _ = env.reset(seed=0)
    calls = 3000

    def timed(stepper: Any, obs: Any, between: Any) -> float:
        times = []
        for i in range(calls):
            started = time.perf_counter()
            action = stepper.step(obs)
            times.append(time.perf_counter() - started)
            obs = between(i, action, obs)
        return float(np.median(times))

    def nothing(i: int, action: Any, obs: Any) -> Any:
        return obs

    def physics(i: int, action: Any, obs: Any) -> Any:
        data.ctrl[:] = action
        mujoco.mj_step(model, data, nstep=frames)
        if i % 30 == 29:
            mujoco.mj_resetData(model, data)
        return obs

    def env_step(i: int, action: Any, obs: Any) -> Any:
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            obs, _ = env.reset()
        return obs

    ways = {"back to back": nothing, "between physics steps": physics, "between env.step": env_step}
    for name, hidden in nets.items():
        policy = GaussianMLPPolicy(obs_dim, act_dim, hidden, seed=0)
        medians: dict[str, list[float]] = {way: [] for way in ways}
        for _ in range(5):
            for way, between in ways.items():
                env.reset(seed=0)
                stepper = policy.stepper(np.random.default_rng(0), low, high, calls)
                medians[way].append(timed(stepper, first, between))
        for way, values in medians.items():
            print(
                f"{env_id}, {name} net {hidden}: stepper.step {way}: "
                f"{1e6 * statistics.median(values):.2f} µs "
                f"(rounds {', '.join(f'{1e6 * v:.2f}' for v in values)})"
            )


def path_point_between_episodes(env_id: str) -> None:
    env = gym.make(env_id)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]  # type: ignore[index]
    policy = GaussianMLPPolicy(obs_dim, act_dim, table_1_net(env_id), seed=0)
    theta = policy.get_params()
    direction = np.random.default_rng(0).standard_normal(theta.size) * 1e-3
    zero = np.zeros(act_dim)
    env.reset(seed=0)

    def timed(episode_steps: int) -> float:
        times = []
        for _ in range(300):
            for _ in range(episode_steps):
                _, _, terminated, truncated, _ = env.step(zero)
                if terminated or truncated:
                    env.reset()
            started = time.perf_counter()
            policy.set_params_along(theta, direction, 0.3)
            times.append(time.perf_counter() - started)
        return float(np.median(times))

    ways = {"back to back": 0, "after 22 env.step calls": 22}
    medians: dict[str, list[float]] = {way: [] for way in ways}
    for _ in range(5):
        for way, steps in ways.items():
            medians[way].append(timed(steps))
    for way, values in medians.items():
        print(
            f"{env_id}, {theta.size} parameters: set_params_along {way}: "
            f"{1e6 * statistics.median(values):.1f} µs "
            f"(rounds {', '.join(f'{1e6 * v:.1f}' for v in values)})"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description="A stepper's step, hot and after other work.")
    parser.add_argument("--env", default=None, help="a MuJoCo env id (default: memory traffic)")
    parser.add_argument(
        "--path-point", action="store_true", help="time set_params_along instead (with --env)"
    )
    args = parser.parse_args()
    if args.env is None:
        if args.path_point:
            parser.error("--path-point needs --env")
        traffic_sizes()
    elif args.path_point:
        path_point_between_episodes(args.env)
    else:
        between_env_steps(args.env)


if __name__ == "__main__":
    main()
