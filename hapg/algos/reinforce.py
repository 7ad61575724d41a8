"""REINFORCE as the paper ran it: garage's VPG (design.md §2)."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from hapg.algos.base import Algorithm
from hapg.batch import Batch
from hapg.estimators import policy_gradient
from hapg.logger import Logger
from hapg.optimizers import SGD, Adam
from hapg.sampling import Sampler


class REINFORCE(Algorithm):
    """Each iteration: sample ``batch_size`` probes at θ_t, take one optimizer step along the
    mean over trajectories of g(θ_t; τ) = Σ_h Ψ_h ∇ℓ_h (eq. 6).

    Choices where the paper is silent, and why:

    * The gradient is the mean over *trajectories*, as eq. (6) has it; garage's loss averages
      over steps instead. Under Adam (the default) the scale does not matter.
    * Ψ is centred and scaled over the batch by default (garage's ``center_adv``), dividing by
      the standard deviation.
    * The linear baseline is fitted after it is used, so each batch is weighed by the
      previous batch's fit (garage's order).
    """

    name = "reinforce"

    def _init_algo_state(self) -> None:
        c = self.config
        self.optimizer: Adam | SGD = (
            Adam(c.lr, self.policy.num_params) if c.optimizer == "adam" else SGD(c.lr)
        )

    def _batch_request(self) -> tuple[int, NDArray[np.float64], NDArray[np.float64] | None]:
        return self.config.batch_size, self.policy.get_params(), None

    def _iteration(self, sampler: Sampler, logger: Logger) -> Batch:
        theta = self.policy.get_params()
        batch, weights, returns, _ = self._sample_weighed(sampler, center=self.config.center_adv)
        gradient = policy_gradient(self.policy, batch, weights)
        self._check_finite("gradient estimate", gradient)
        step = self.optimizer.step(gradient)
        self._check_finite("parameter vector θ", theta + step)
        self.policy.set_params(theta + step)
        self._last_gradient = (theta, gradient)  # for diagnostics, right after this iteration
        if self.baseline is not None:
            self.baseline.defer_fit(batch, returns)  # see Algorithm._sample_weighed
        logger.record("train/grad_norm", float(np.linalg.norm(gradient)))
        logger.record("train/step_length", float(np.linalg.norm(step)))
        logger.record("train/learning_rate", self.config.lr)
        return batch

    def _diagnostic_estimate(self) -> tuple[NDArray[np.float64], NDArray[np.float64], bool]:
        theta, gradient = self._last_gradient
        # Centred and scaled Ψ change the gradient's scale: then only its direction compares.
        return theta, gradient, not self.config.center_adv

    def _get_algo_state(self) -> dict[str, NDArray[Any]]:
        return self.optimizer.get_state()

    def _set_algo_state(self, state: dict[str, NDArray[Any]]) -> None:
        self.optimizer.set_state(state)
