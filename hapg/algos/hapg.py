"""HAPG, Algorithm 1 of the paper (design.md §2)."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from hapg.algos.base import Algorithm
from hapg.batch import Batch
from hapg.estimators import Policy, correction_sum, gradient_sum, half_gradient_sums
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
    (g_{t₀} − ∇J(θ_{t₀})) + Σ_s (Δ̄_s − E Δ̄_s), so its variance V_t (the trace of its
    covariance) is the sum of theirs, and grows through the epoch. hapg estimates it from the
    epoch's own batches: the large batch's share from the difference of its two halves (means
    x̄_A, x̄_B of n_A, n_B trajectories: E‖x̄_A − x̄_B‖² = σ²(1/n_A + 1/n_B)), and the
    corrections' from the spread of the epoch's inner-batch means Δ̄_s (n_s trajectories each):
    σ̂² = Σ_s n_s ‖Δ̄_s − D‖² / (S − 1), D their weighted mean, so that V_t = V_{t₀} +
    σ̂² Σ_s 1/n_s. Pooling over the epoch works for inner batches of a single trajectory (Table
    1's |M| is often one horizon); it overstates σ² by the spread of the true E Δ_s, so it errs
    towards restarting. The epoch ends, and the next iteration takes a fresh |M0| batch, as
    soon as √V_t > κ‖g_t‖, and after p iterations at the latest. κ = 0.5 keeps g_t's relative
    error near one half or below.
    """

    name = "hapg"

    def _init_algo_state(self) -> None:
        d = self.policy.num_params
        self.theta_prev = np.zeros(d)  # θ_{t−1}
        self.estimate = np.zeros(d)  # g_{t−1}, the running gradient estimate
        self.epoch_iteration = 0  # iterations since the epoch's large batch (0: take one now)
        self.spread = _CorrectionSpread(d)  # for restart_noise

    def _batch_request(self) -> tuple[int, NDArray[np.float64], NDArray[np.float64] | None]:
        c, theta = self.config, self.policy.get_params()
        if self.epoch_iteration == 0:
            return c.m0, theta, None  # the epoch's large batch, at θ_t
        return c.m, self.theta_prev, theta - self.theta_prev  # at θ_{t−1} + a_j v

    def _iteration(self, sampler: Sampler, logger: Logger) -> Batch:
        c = self.config
        theta = self.policy.get_params()
        epoch_start = self.epoch_iteration == 0
        if epoch_start:
            if c.restart_noise > 0.0:  # the variance needs the batch's two halves
                batch, weights, returns, _ = self._sample_weighed(sampler, center=c.center_adv)
                estimate, start_variance = _mean_and_half_variance(self.policy, batch, weights)
                self.spread = _CorrectionSpread(len(estimate), start_variance)
            else:
                batch, weights, returns, total = self._sample_weighed(
                    sampler,
                    center=c.center_adv,
                    part_sum=lambda part, w: gradient_sum(self.policy, part, w),
                )
                assert total is not None  # part_sum was given
                estimate = total / batch.n_trajectories  # eq. (6)
            correction_norm = 0.0
        else:
            direction = theta - self.theta_prev
            theta_prev = self.theta_prev
            batch, weights, returns, total = self._sample_weighed(
                sampler,
                center=c.center_adv,
                part_sum=lambda part, w: correction_sum(
                    self.policy, part, w, theta_prev, direction
                ),
            )
            assert total is not None  # part_sum was given
            correction = total / batch.n_trajectories  # eq. (15)
            self._check_finite("HAPG correction", correction)
            estimate = self.estimate + correction  # eq. (13): g_t = g_{t−1} + Δ_t
            correction_norm = float(np.linalg.norm(correction))
            if c.restart_noise > 0.0:
                self.spread.add(correction, batch.n_trajectories)
        self._check_finite("gradient estimate", estimate)
        norm = float(np.linalg.norm(estimate))
        step = c.lr * estimate / norm if norm > 0.0 else np.zeros_like(estimate)  # eq. (12)
        self._check_finite("parameter vector θ", theta + step)
        self.policy.set_params(theta + step)
        self.theta_prev, self.estimate = theta, estimate
        self.epoch_iteration += 1
        if self.epoch_iteration == c.epoch_length:
            self.epoch_iteration = 0
        if c.restart_noise > 0.0:
            noise = np.sqrt(self.spread.variance()) / norm if norm > 0.0 else float("inf")
            if noise > c.restart_noise:
                self.epoch_iteration = 0
            logger.record("train/estimate_relative_noise", float(noise))
        if self.baseline is not None:
            self.baseline.defer_fit(batch, returns)  # see Algorithm._sample_weighed
        logger.record("train/grad_norm", norm)
        logger.record("train/correction_norm", correction_norm)
        logger.record("train/epoch_start", int(epoch_start))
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
            **{f"spread_{k}": v for k, v in self.spread.get_state().items()},
        }

    def _set_algo_state(self, state: dict[str, NDArray[Any]]) -> None:
        self.theta_prev = np.array(state["theta_prev"])
        self.estimate = np.array(state["estimate"])
        self.epoch_iteration = int(state["epoch_iteration"])
        self.spread = _CorrectionSpread(len(self.estimate))
        self.spread.set_state(
            {k[len("spread_") :]: v for k, v in state.items() if k.startswith("spread_")}
        )


class _CorrectionSpread:
    """Running sums of one epoch's corrections, for the variance of g_t (see :class:`HAPG`)."""

    def __init__(self, d: int, start_variance: float = 0.0) -> None:
        self.start_variance = start_variance  # V_{t₀}, of the epoch's large-batch gradient
        self.weighted_sum = np.zeros(d)  # Σ_s n_s Δ̄_s
        self.weighted_squares = 0.0  # Σ_s n_s ‖Δ̄_s‖²
        self.trajectories = 0.0  # Σ_s n_s
        self.inverse_counts = 0.0  # Σ_s 1/n_s
        self.batches = 0  # S

    def add(self, mean: NDArray[np.float64], n: int) -> None:
        self.weighted_sum += n * mean
        self.weighted_squares += n * float(mean @ mean)
        self.trajectories += n
        self.inverse_counts += 1.0 / n
        self.batches += 1

    def variance(self) -> float:
        """V_t = V_{t₀} + σ̂² Σ_s 1/n_s; with fewer than two corrections σ̂² is unknown and
        counts as 0 (no evidence for a restart yet)."""
        if self.batches < 2:
            return self.start_variance
        between = self.weighted_squares - float(self.weighted_sum @ self.weighted_sum) / (
            self.trajectories
        )
        sigma2 = max(between, 0.0) / (self.batches - 1)
        return self.start_variance + sigma2 * self.inverse_counts

    def get_state(self) -> dict[str, NDArray[Any]]:
        return {
            "weighted_sum": self.weighted_sum.copy(),
            "scalars": np.array(
                [
                    self.start_variance,
                    self.weighted_squares,
                    self.trajectories,
                    self.inverse_counts,
                    self.batches,
                ]
            ),
        }

    def set_state(self, state: dict[str, NDArray[Any]]) -> None:
        self.weighted_sum = np.array(state["weighted_sum"])
        scalars = [float(x) for x in state["scalars"]]
        self.start_variance, self.weighted_squares, self.trajectories = scalars[:3]
        self.inverse_counts, self.batches = scalars[3], int(scalars[4])


def _mean_and_half_variance(
    policy: Policy, batch: Batch, weights: NDArray[np.float64]
) -> tuple[NDArray[np.float64], float]:
    """The policy gradient of the batch, from the sums over its two halves of trajectories, and
    the estimated variance of that mean, tr Cov / n (0 for one trajectory: no estimate)."""
    sum_a, sum_b, n_a, n_b = half_gradient_sums(policy, batch, weights)
    n = n_a + n_b
    if n_a == 0:
        return (sum_a + sum_b) / n, 0.0
    sigma2 = float(np.sum((sum_a / n_a - sum_b / n_b) ** 2)) / (1.0 / n_a + 1.0 / n_b)
    return (sum_a + sum_b) / n, sigma2 / n
