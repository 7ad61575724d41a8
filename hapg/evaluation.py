"""Running a trained policy: its return over episodes, and videos of them."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from hapg.config import RunConfig
from hapg.policies import Policy
from hapg.sampling import EnvSource, make_env


def evaluate_policy(
    policy: Policy,
    config: RunConfig,
    env_source: EnvSource,
    episodes: int = 10,
    *,
    deterministic: bool = True,
    seed: int = 0,
    video_folder: str | Path | None = None,
) -> tuple[float, float]:
    """Mean and standard deviation of the undiscounted return of ``policy`` on an env built from
    ``env_source`` over ``episodes`` episodes (see :meth:`hapg.algos.Algorithm.evaluate`)."""
    if isinstance(episodes, bool) or not isinstance(episodes, (int, np.integer)):
        raise ValueError(f"episodes: expected a whole number of episodes, got {episodes!r}")
    if episodes < 1:
        raise ValueError(f"episodes: expected 1 or more, got {episodes}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed: expected an integer of 0 or more, got {seed!r}")
    if video_folder is None:
        env = make_env(env_source, config.horizon)
    else:
        if not isinstance(env_source, str):
            raise RuntimeError(
                "video: recording makes the env from its id; this run's env is a factory or an instance"
            )
        env = _video_env(config, Path(video_folder))
    rng = np.random.default_rng(seed)
    space = env.action_space
    low = getattr(space, "low", None)
    high = getattr(space, "high", None)
    totals = []
    try:
        for episode in range(episodes):
            obs, _ = env.reset(seed=seed if episode == 0 else None)
            total = 0.0
            for _ in range(config.horizon):
                obs = np.asarray(obs, dtype=np.float64)
                action = policy.mode(obs) if deterministic else policy.sample(obs, rng)
                if low is not None:
                    action = np.clip(action, low, high)
                obs, reward, terminated, truncated, _ = env.step(action)
                total += float(reward)
                if terminated or truncated:
                    break
            totals.append(total)
    finally:
        env.close()
    return float(np.mean(totals)), float(np.std(totals))


def _video_env(config: RunConfig, folder: Path) -> Any:
    import gymnasium as gym

    try:
        import moviepy  # noqa: F401
    except ImportError:
        raise RuntimeError("video: recording needs moviepy (pip install moviepy)") from None
    plain = make_env(config.env, config.horizon)
    modes = plain.metadata.get("render_modes", [])
    plain.close()
    if "rgb_array" not in modes:
        raise RuntimeError(f"video: {config.env} cannot render frames (its render modes: {modes})")
    try:
        env = gym.make(config.env, max_episode_steps=config.horizon, render_mode="rgb_array")
    except Exception as e:
        raise RuntimeError(f"video: {config.env} cannot render here ({e})") from None
    return gym.wrappers.RecordVideo(env, str(folder), episode_trigger=lambda _: True)
