"""Tiny envs for the sampler and training tests (importable, so worker processes can build them)."""

from __future__ import annotations

import time
from typing import Any

import gymnasium as gym
import numpy as np


class RecordingEnv(gym.Env):
    """1-D state that counts steps; records the actions it is given; ends after ``end_at`` steps.

    The reward is 1 per step, or NaN at step ``nan_at`` (to test the failure path).
    """

    def __init__(self, end_at: int = 7, nan_at: int | None = None, bound: float = 1.0) -> None:
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)
        self.action_space = gym.spaces.Box(-bound, bound, (1,), np.float32)
        self.end_at = end_at
        self.nan_at = nan_at
        self.received: list[np.ndarray] = []
        self.t = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self.t = 0
        return np.array([self.np_random.uniform(-1, 1), 0.0]), {}

    def step(self, action):
        self.received.append(np.array(action, dtype=np.float64))
        self.t += 1
        reward = float("nan") if self.nan_at is not None and self.t >= self.nan_at else 1.0
        return np.array([0.0, self.t / 10.0]), reward, self.t >= self.end_at, False, {}


class NanAfterEnv(RecordingEnv):
    """Episodes of 5 steps whose rewards turn NaN after ``after`` steps in all (of this env)."""

    def __init__(self, after: int = 300) -> None:
        super().__init__(end_at=5)
        self.after = after
        self.total_steps = 0

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        self.total_steps += 1
        return (
            obs,
            float("nan") if self.total_steps > self.after else reward,
            terminated,
            truncated,
            info,
        )


class NanObsAfterEnv(NanAfterEnv):
    """As NanAfterEnv, but the observation's second entry turns NaN, not the reward."""

    def step(self, action):
        obs, reward, terminated, truncated, info = RecordingEnv.step(self, action)
        self.total_steps += 1
        if self.total_steps > self.after:
            obs[1] = np.nan
        return obs, reward, terminated, truncated, info


NAN_ENV_ID = "hapg_tests/NanAfter-v0"
if NAN_ENV_ID not in gym.registry:
    gym.register(NAN_ENV_ID, entry_point="envs_for_tests:NanAfterEnv", max_episode_steps=5)


class ShortOrLongEnv(RecordingEnv):
    """Episodes of 1 or of 40 steps, chosen at reset from the env's own stream, with a 2 ms
    sleep per step (so that a batch of many steps takes a known least time)."""

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = super().reset(seed=seed)
        self.end_at = 1 if self.np_random.random() < 0.5 else 40
        return obs, info

    def step(self, action):
        time.sleep(0.002)
        return super().step(action)


class HeldShortOrLongEnv(ShortOrLongEnv):
    """ShortOrLongEnv whose 40-step episodes wait before their last step for as long as the
    file ``hold`` exists (at most ``HOLD_SECONDS``, after which it writes ``hold``.timed-out
    and goes on). A test holds the long worker with it, and releases it when the short
    worker's part has come back: the order of events is then fixed, not left to timing."""

    HOLD_SECONDS = 60.0

    def __init__(self, hold: str) -> None:
        super().__init__()
        self.hold = hold

    def step(self, action):
        import os

        if self.end_at == 40 and self.t == self.end_at - 1:
            deadline = time.monotonic() + self.HOLD_SECONDS
            while os.path.exists(self.hold):
                if time.monotonic() > deadline:
                    with open(self.hold + ".timed-out", "w"):
                        pass
                    break
                time.sleep(0.001)
        return super().step(action)


#: Registered when this module is imported, so that "envs_for_tests:Registered-v0" (Gymnasium's
#: module:id form) names it.
REGISTERED_ID = "Registered-v0"
if REGISTERED_ID not in gym.registry:
    gym.register(REGISTERED_ID, entry_point="envs_for_tests:RecordingEnv", max_episode_steps=12)


class CrashEnv(RecordingEnv):
    """Ends its process at the first step, as a segfault or the out-of-memory killer would."""

    def step(self, action):
        import os

        os._exit(3)


CRASH_ID = "hapg_tests/Crash-v0"
if CRASH_ID not in gym.registry:
    gym.register(CRASH_ID, entry_point="envs_for_tests:CrashEnv", max_episode_steps=5)


#: The environment variable that arms CrashOnceEnv: the path of a run's checkpoint.
CRASH_ONCE_VARIABLE = "HAPG_TESTS_CRASH_ONCE_AFTER"


class CrashOnceEnv(RecordingEnv):
    """Rewards −a², and ends its process once, at the first step after the checkpoint named by
    ``$HAPG_TESTS_CRASH_ONCE_AFTER`` exists (a node lost in mid-run). First it copies the
    checkpoint and progress.csv into a folder ``crashed-once`` beside them, which also tells
    the run's retry to go on. Unarmed, it never crashes."""

    def step(self, action):
        import os
        import shutil
        from pathlib import Path

        armed = os.environ.get(CRASH_ONCE_VARIABLE)
        if armed and Path(armed).exists():
            kept = Path(armed).with_name("crashed-once")
            if not kept.exists():
                kept.mkdir()
                shutil.copy(armed, kept / Path(armed).name)
                shutil.copy(Path(armed).with_name("progress.csv"), kept / "progress.csv")
                os._exit(3)
        obs, _, terminated, truncated, info = super().step(action)
        return obs, -float(np.sum(np.square(action))), terminated, truncated, info


CRASH_ONCE_ID = "hapg_tests/CrashOnce-v0"
if CRASH_ONCE_ID not in gym.registry:
    gym.register(CRASH_ONCE_ID, entry_point="envs_for_tests:CrashOnceEnv", max_episode_steps=7)
