"""Envs that hapg registers with Gymnasium when it is imported.

``hapg/ContinuousCartPole-v0``: the paper's continuous cart-pole (see :mod:`hapg.envs.cartpole`).
"""

import gymnasium as gym

from hapg.envs.cartpole import ContinuousCartPoleEnv

CONTINUOUS_CARTPOLE_ID = "hapg/ContinuousCartPole-v0"

if CONTINUOUS_CARTPOLE_ID not in gym.registry:
    gym.register(
        id=CONTINUOUS_CARTPOLE_ID,
        entry_point="hapg.envs.cartpole:ContinuousCartPoleEnv",
        max_episode_steps=100,
    )

__all__ = ["CONTINUOUS_CARTPOLE_ID", "ContinuousCartPoleEnv"]
