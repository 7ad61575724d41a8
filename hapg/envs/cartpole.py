"""The continuous cart-pole of the paper's Table 1 (rllab's), as a Gymnasium env.

Gymnasium's CartPole has two discrete actions; the paper's has a continuous force. The task:

* action: a force in [−10, 10] N on the cart (the env clips to that range);
* reward while alive: 10 − (1 − cos θ) − 1e-5 ‖a‖² with a the clipped force; the step that
  ends the episode earns 0, as in rllab;
* the episode terminates when |x| > 2.4 or |θ| > 0.2;
* reset: x, ẋ, θ, θ̇ each uniform within ±5 % of the bounds (2.4, 4, 0.2, 4).

The dynamics are the classic cart-pole equations (Barto, Sutton and Anderson 1983, as
Gymnasium's CartPole integrates them: cart 1 kg, pole 0.1 kg with half-length 0.5 m, g = 9.8,
semi-implicit Euler with τ = 0.02 s), not rllab's Box2D simulation, so returns are comparable
in scale and trend with the paper's, not equal to them. The time limit is the preset's horizon
(100 in Table 1).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray


class ContinuousCartPoleEnv(gym.Env[NDArray[np.float64], NDArray[np.float64]]):
    """Balance a pole on a cart by pushing the cart with a continuous force."""

    metadata = {"render_modes": []}  # noqa: RUF012  (Gymnasium declares it per class)

    gravity = 9.8
    cart_mass = 1.0
    pole_mass = 0.1
    half_length = 0.5
    dt = 0.02
    max_force = 10.0
    x_limit = 2.4  # |x| past it ends the episode
    theta_limit = 0.2  # and so does |θ| past it
    bounds = np.array([x_limit, 4.0, theta_limit, 4.0])  # x, ẋ, θ, θ̇: the reset's scale

    def __init__(self) -> None:
        self.action_space = gym.spaces.Box(-self.max_force, self.max_force, (1,), np.float64)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (4,), np.float64)
        self.state = np.zeros(4)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float64], dict[str, Any]]:
        super().reset(seed=seed)
        self.state = self.np_random.uniform(-0.05 * self.bounds, 0.05 * self.bounds)
        return self.state.copy(), {}

    def step(
        self, action: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], float, bool, bool, dict[str, Any]]:
        # Python floats rather than numpy scalars: the same IEEE operations in the same order,
        # at a fraction of numpy's per-scalar cost (this step is a third of a cart-pole run).
        # cos and sin stay numpy's: for float64 they give the C library's bits on every CPU
        # (checked with numpy's AVX-512 loops on and off), unlike numpy's exp, log and power.
        action = np.asarray(action, dtype=np.float64).reshape(1)
        force = min(max(float(action[0]), -self.max_force), self.max_force)
        x, x_dot, theta, theta_dot = self.state.tolist()
        cos, sin = float(np.cos(theta)), float(np.sin(theta))
        total_mass = self.cart_mass + self.pole_mass
        pole_moment = self.pole_mass * self.half_length
        temp = (force + pole_moment * theta_dot**2 * sin) / total_mass
        theta_acc = (self.gravity * sin - cos * temp) / (
            self.half_length * (4.0 / 3.0 - self.pole_mass * cos**2 / total_mass)
        )
        x_acc = temp - pole_moment * theta_acc * cos / total_mass
        x_dot = x_dot + self.dt * x_acc
        x = x + self.dt * x_dot
        theta_dot = theta_dot + self.dt * theta_acc
        theta = theta + self.dt * theta_dot
        self.state = np.array([x, x_dot, theta, theta_dot])
        terminated = abs(x) > self.x_limit or abs(theta) > self.theta_limit
        # rllab pays the reward only while alive: the step that ends the episode earns 0.
        reward = 0.0 if terminated else 10.0 - (1.0 - float(np.cos(theta))) - 1e-5 * force**2
        return self.state.copy(), float(reward), terminated, False, {}
