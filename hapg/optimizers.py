"""Gradient-ascent steps for REINFORCE: plain SGD, and Adam as torch.optim.Adam defines it.

HAPG does not use these: its step is the paper's normalized one, θ ← θ + η g/‖g‖ (eq. 12).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


class SGD:
    """θ ← θ + lr·g."""

    def __init__(self, lr: float) -> None:
        self.lr = lr

    def step(self, gradient: NDArray[np.float64]) -> NDArray[np.float64]:
        """The change to add to θ."""
        return self.lr * gradient

    def get_state(self) -> dict[str, NDArray[np.float64]]:
        """Nothing to keep; for checkpoints."""
        return {}

    def set_state(self, state: dict[str, NDArray[np.float64]]) -> None:
        """Nothing to restore."""


class Adam:
    """Adam (Kingma and Ba, 2015) with bias correction, β = (0.9, 0.999), ε = 1e-8, ascending."""

    def __init__(
        self, lr: float, num_params: int, betas: tuple[float, float] = (0.9, 0.999)
    ) -> None:
        self.lr = lr
        self.beta1, self.beta2 = betas
        self.eps = 1e-8
        self.m = np.zeros(num_params)
        self.v = np.zeros(num_params)
        self.t = 0

    def step(self, gradient: NDArray[np.float64]) -> NDArray[np.float64]:
        """Update the moments with ``gradient`` and return the change to add to θ."""
        self.t += 1
        self.m = self.beta1 * self.m + (1.0 - self.beta1) * gradient
        self.v = self.beta2 * self.v + (1.0 - self.beta2) * gradient**2
        m_hat = self.m / (1.0 - self.beta1**self.t)
        v_hat = self.v / (1.0 - self.beta2**self.t)
        return self.lr * m_hat / (np.sqrt(v_hat) + self.eps)

    def get_state(self) -> dict[str, NDArray[np.float64]]:
        """The moments and the step count, for checkpoints."""
        return {"m": self.m.copy(), "v": self.v.copy(), "t": np.array(self.t)}

    def set_state(self, state: dict[str, NDArray[np.float64]]) -> None:
        """Restore what :meth:`get_state` returned."""
        self.m, self.v, self.t = np.array(state["m"]), np.array(state["v"]), int(state["t"])
