"""HAPG, Algorithm 1 of the paper (design.md §2)."""

from __future__ import annotations

from collections.abc import Callable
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

    **Variance-triggered restarts** (``restart_noise=κ > 0``; hapg's option, not the paper's).
    g_t is unbiased, but its error is a sum of independent terms, g_t − ∇J(θ_t) =
    (g_{t₀} − ∇J(θ_{t₀})) + Σ_s (Δ_s − E Δ_s), so its variance V_t is the sum of their variances,
    and grows through the epoch (the bound behind the paper's Lemma on ‖g_t − ∇J‖²). Each term's
    variance is estimated from its own batch: with the batch's trajectories cut into two halves
    of n_A and n_B with means x̄_A and x̄_B, E‖x̄_A − x̄_B‖² = σ²(1/n_A + 1/n_B) for
    σ² = tr Cov of one trajectory's term, and the batch mean's variance is σ²/n. The epoch ends
    (the next iteration takes a fresh |M0| batch) as soon as √V_t > κ‖g_t‖, and after p
    iterations at the latest. κ = 0.5 keeps g_t's relative error below about one half.
    """

    name = "hapg"

    def _init_algo_state(self) -> None:
        d = self.policy.num_params
        self.theta_prev = np.zeros(d)  # θ_{t−1}
        self.estimate = np.zeros(d)  # g_{t−1}, the running gradient estimate
        self.epoch_iteration = 0  # iterations since the epoch's large batch (0: take one now)
        self.estimate_variance = 0.0  # V_{t−1}, for restart_noise

    def _iteration(self, sampler: Sampler, logger: Logger) -> Batch:
        c = self.config
        theta = self.policy.get_params()
        epoch_start = self.epoch_iteration == 0
        if epoch_start:
            batch = sampler.sample(c.m0, theta)
            weights, returns = self._weights(batch, center=c.center_adv)
            if c.restart_noise > 0.0:
                estimate, variance = _mean_and_variance(
                    batch, lambda rows: self.policy.grad(*_rows(batch, weights, rows))
                )
            else:
                estimate, variance = policy_gradient(self.policy, batch, weights), 0.0
            correction_norm = 0.0
        else:
            direction = theta - self.theta_prev
            batch = sampler.sample(c.m, self.theta_prev, direction)
            weights, returns = self._weights(batch, center=c.center_adv)
            if c.restart_noise > 0.0:
                correction, variance = _mean_and_variance(
                    batch,
                    lambda rows: self.policy.hapg_correction(
                        *_rows(batch, weights, rows),
                        batch.lengths[rows],
                        self.theta_prev,
                        direction,
                        batch.alphas[rows],  # type: ignore[index]
                    ),
                )
                variance += self.estimate_variance
            else:
                correction = hapg_correction(
                    self.policy, batch, weights, self.theta_prev, direction
                )
                variance = 0.0
            self._check_finite("HAPG correction", correction)
            estimate = self.estimate + correction  # eq. (13): g_t = g_{t−1} + Δ_t
            correction_norm = float(np.linalg.norm(correction))
        self._check_finite("gradient estimate", estimate)
        norm = float(np.linalg.norm(estimate))
        step = c.lr * estimate / norm if norm > 0.0 else np.zeros_like(estimate)  # eq. (12)
        self._check_finite("parameter vector θ", theta + step)
        self.policy.set_params(theta + step)
        self.theta_prev, self.estimate = theta, estimate
        self.estimate_variance = variance
        self.epoch_iteration += 1
        relative_noise = float(np.sqrt(variance)) / norm if norm > 0.0 else float("inf")
        if self.epoch_iteration == c.epoch_length or (
            c.restart_noise > 0.0 and relative_noise > c.restart_noise
        ):
            self.epoch_iteration = 0
        if self.baseline is not None:
            self.baseline.fit(batch, returns)
        logger.record("train/grad_norm", norm)
        logger.record("train/correction_norm", correction_norm)
        logger.record("train/epoch_start", int(epoch_start))
        if c.restart_noise > 0.0:
            logger.record("train/estimate_relative_noise", relative_noise)
        logger.record("train/step_length", float(np.linalg.norm(step)))
        logger.record("train/learning_rate", c.lr)
        return batch

    def _diagnostic_estimate(self) -> tuple[NDArray[np.float64], NDArray[np.float64], bool]:
        return self.theta_prev, self.estimate, True  # θ_t and g_t, after the iteration

    def _get_algo_state(self) -> dict[str, NDArray[Any]]:
        return {
            "theta_prev": self.theta_prev.copy(),
            "estimate": self.estimate.copy(),
            "epoch_iteration": np.array(self.epoch_iteration),
            "estimate_variance": np.array(self.estimate_variance),
        }

    def _set_algo_state(self, state: dict[str, NDArray[Any]]) -> None:
        self.theta_prev = np.array(state["theta_prev"])
        self.estimate = np.array(state["estimate"])
        self.epoch_iteration = int(state["epoch_iteration"])
        self.estimate_variance = float(state["estimate_variance"])


def _rows(batch: Batch, weights: NDArray[np.float64], rows: slice) -> tuple[Any, Any, Any]:
    """obs, actions and weights of the steps of trajectories ``rows``."""
    starts = np.append(batch.starts, batch.n_steps)
    steps = slice(int(starts[rows.start]), int(starts[rows.stop]))
    return batch.obs[steps], batch.actions[steps], weights[steps]


def _mean_and_variance(
    batch: Batch, total_of: Callable[[slice], NDArray[np.float64]]
) -> tuple[NDArray[np.float64], float]:
    """The mean over trajectories of a per-trajectory term, from the sums ``total_of(rows)``
    over the two halves of the batch, and the estimated variance of that mean, tr Cov / n
    (one trajectory: variance unknown, taken as infinite so that the epoch restarts)."""
    n = batch.n_trajectories
    half = n // 2
    if half == 0:
        return total_of(slice(0, n)) / n, float("inf")
    sum_a, sum_b = total_of(slice(0, half)), total_of(slice(half, n))
    n_a, n_b = half, n - half
    sigma2 = float(np.sum((sum_a / n_a - sum_b / n_b) ** 2)) / (1.0 / n_a + 1.0 / n_b)
    return (sum_a + sum_b) / n, sigma2 / n
