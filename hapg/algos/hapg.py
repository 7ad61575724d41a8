"""HAPG, Algorithm 1 of the paper (design.md §2)."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from hapg.algos.base import Algorithm
from hapg.batch import Batch
from hapg.estimators import hapg_correction, policy_gradient
from hapg.logger import Logger
from hapg.sampling import Sampler


class HAPG(Algorithm):
    """Hessian Aided Policy Gradient (Shen et al., ICML 2019), Algorithm 1::

        for t = 0 … T:
          if t mod p == 0:  sample |M0| probes at θ_t;            g_t = mean_τ g(θ_t; τ)
          else:             v = θ_t − θ_{t−1}; trajectory j runs at θ(a_j) = θ_{t−1} + a_j v,
                            a_j ~ U[0, 1], until |M| probes;  g_t = g_{t−1} + mean_j Δ(θ(a_j); τ_j, v)
          θ_{t+1} = θ_t + η g_t / ‖g_t‖

    Choices where the paper is silent or ambiguous, and why:

    * Each trajectory of an inner batch has its own a_j, as the paper's tuples (a, τ(a)) do;
      the correction evaluates each at its own θ(a_j) (:func:`hapg.estimators.hapg_correction`).
    * |M0| and |M| count system probes, as Table 1's batch sizes do; a batch is made of
      complete trajectories, so it may exceed them by less than one horizon.
    * Ψ is not centred or scaled: rescaling each batch would change the scale of Δ_t against
      g_{t−1}. The baseline, fitted on earlier batches, is subtracted from Ψ as in eq. (31).
    * If g_t is exactly zero the step is skipped (its direction is undefined).
    """

    name = "hapg"

    def _init_algo_state(self) -> None:
        d = self.policy.num_params
        self.theta_prev = np.zeros(d)  # θ_{t−1}
        self.estimate = np.zeros(d)  # g_{t−1}, the running gradient estimate

    def _iteration(self, sampler: Sampler, logger: Logger) -> Batch:
        c = self.config
        theta = self.policy.get_params()
        epoch_start = self.iteration % c.epoch_length == 0
        if epoch_start:
            batch = sampler.sample(c.m0, theta)
            weights, returns = self._weights(batch, center=c.center_adv)
            estimate = policy_gradient(self.policy, batch, weights)
            correction_norm = 0.0
        else:
            direction = theta - self.theta_prev
            batch = sampler.sample(c.m, self.theta_prev, direction)
            weights, returns = self._weights(batch, center=c.center_adv)
            correction = hapg_correction(self.policy, batch, weights, self.theta_prev, direction)
            self._check_finite("HAPG correction", correction)
            estimate = self.estimate + correction  # eq. (13): g_t = g_{t−1} + Δ_t
            correction_norm = float(np.linalg.norm(correction))
        self._check_finite("gradient estimate", estimate)
        norm = float(np.linalg.norm(estimate))
        step = c.lr * estimate / norm if norm > 0.0 else np.zeros_like(estimate)  # eq. (12)
        self._check_finite("parameter vector θ", theta + step)
        self.policy.set_params(theta + step)
        self.theta_prev, self.estimate = theta, estimate
        if self.baseline is not None:
            self.baseline.fit(batch, returns)
        logger.record("train/grad_norm", norm)
        logger.record("train/correction_norm", correction_norm)
        logger.record("train/epoch_start", int(epoch_start))
        logger.record("train/step_length", float(np.linalg.norm(step)))
        logger.record("train/learning_rate", c.lr)
        return batch

    def _diagnostic_estimate(self) -> tuple[NDArray[np.float64], NDArray[np.float64], bool]:
        return self.theta_prev, self.estimate, True  # θ_t and g_t, after the iteration

    def _get_algo_state(self) -> dict[str, NDArray[Any]]:
        return {"theta_prev": self.theta_prev.copy(), "estimate": self.estimate.copy()}

    def _set_algo_state(self, state: dict[str, NDArray[Any]]) -> None:
        self.theta_prev = np.array(state["theta_prev"])
        self.estimate = np.array(state["estimate"])
