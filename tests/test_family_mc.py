"""Monte-Carlo checks of the importance-weighted correction on the linear-quadratic task.

The task, its closed-form J(θ), the simulator and the confidence rule are those of
tests/test_estimators_mc.py (imported): each mean vector is tested coordinate by coordinate
with z = (mean − exact)/(s/√M) against the two-sided Bonferroni bound for a family-wise level
of 1e-3 over the d = 8 coordinates (z* ≈ 3.84), so a right estimator fails with probability at
most 1e-3 per test under the normal limit. Here the samples are g(θ; τ) − ω g(θ'; τ) over
H = 5 steps of Gaussian actions, with θ' = θ − v, ‖v‖∞ = 0.16: log ω has a standard deviation
of about 1 over the batch (|log ω| up to 6). The normal limit needs E_θ[ω² ‖g'‖²] < ∞, and its
rate a third moment, E_θ[ω³ ‖g'‖³] < ∞; for Gaussians of standard deviations σ (at θ) and σ'
(at θ') both hold when σ'² < 1.5 σ², and here σ'/σ ≤ e^0.16 ≈ 1.17 per action dimension.
The level is the normal limit's: at M = 10⁴, with weights this skewed, it is an approximation
that Berry–Esseen does not bound anywhere near 1e-3, and the evidence that it holds here is
empirical: over 5 other seeds of the two tests the largest |z| was 2.97 (3.84 allowed). The seed is
fixed, so the tests are deterministic; each states its resolution (the intervals' half-widths
against the exact value), and shows that biased weights, computed on the same batch, fall
outside the interval.
"""

from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray
from test_estimators_mc import (
    GAMMA,
    THETA,
    D,
    assert_mean_within_bound,
    assert_whole_batch_is_the_mean,
    exact_gradient,
    fitted_baseline,
    make_policy,
    rejected,
    simulate,
    single,
)
from test_family_exact import inverted_ratio, whole_psi, wrong_gradient

from hapg.algos.base import Weighed
from hapg.batch import Batch
from hapg.config import RunConfig
from hapg.estimators import importance_correction
from hapg.returns import discounted_returns

COUNT = 10_000


def weigh(batch: Batch, baseline) -> Weighed:
    """weights = Ψ − b, returns = Ψ ("from_start"), baseline = b, as the algorithms pass them."""
    psi = discounted_returns(batch, GAMMA, "from_start")
    base = baseline.predict(batch)
    return Weighed(batch, psi - base, psi, base)


def single_weighed(weighed: Weighed, j: int) -> Weighed:
    rows = weighed.batch.trajectory(j)
    return Weighed(
        single(weighed.batch, j),
        weighed.weights[rows],
        weighed.returns[rows],
        weighed.baseline[rows],
    )


# is_weights: (resolution, the mutants that must fall outside the interval)
CASES = {
    "trajectory": (0.25, (inverted_ratio, wrong_gradient)),
    "decision": (0.25, (inverted_ratio, wrong_gradient, whole_psi)),
}


@pytest.mark.parametrize("is_weights", CASES)
def test_importance_weighted_correction_mean_is_the_gradient_difference(is_weights: str) -> None:
    """E_{τ~θ}[g(θ; τ) − ω g(θ'; τ)] = ∇J(θ) − ∇J(θ'), per trajectory and per decision: the
    mean of importance_correction's ĉ over 10000 single-trajectory batches at θ, with a fitted
    baseline and anchor θ' = θ − v, is within the Bonferroni bound of the exact difference.
    The whole-batch call equals the mean of the single calls. The half-widths are below 25%
    of ‖∇J(θ) − ∇J(θ')‖∞ (13% per trajectory and 18% per decision at this seed; the correction
    is its own control variate, g − ω g' is O(v)). At this seed max |z| is 1.98 and 1.95.

    Power: on the same batch, the inverted ratio (893 and 764 standard errors out), the weight
    on g(θ; τ) instead of g(θ'; τ) (16 and 12), and per decision ω_{1:h} on Ψ_h as a whole
    (4.5: the weakest, its bias is a second-order effect of the late rewards) lie outside the
    interval. Clipping to [0.8, 1.2] and self-normalization are left to the exact tests, whose
    margins are 1e9 tolerances."""
    resolution, mutants = CASES[is_weights]
    rng = np.random.default_rng(6)
    policy = make_policy(THETA)
    baseline = fitted_baseline(rng)
    anchor = THETA - 0.1 * rng.standard_normal(D)
    config = RunConfig(
        env="x",
        algo="srvrpg",
        correction="importance",
        center_adv=False,  # RunConfig's default, which an importance correction refuses
        gamma=GAMMA,
        psi="from_start",
        is_weights=is_weights,
    )
    config.validate()
    weighed = weigh(simulate(policy, np.tile(THETA, (COUNT, 1)), rng), baseline)
    samples = np.array(
        [
            importance_correction(policy, single_weighed(weighed, j), anchor, config)[1]
            for j in range(COUNT)
        ]
    )
    fresh, whole, _ = importance_correction(policy, weighed, anchor, config)
    assert_whole_batch_is_the_mean(whole, samples)
    exact: NDArray[np.float64] = exact_gradient(THETA) - exact_gradient(anchor)
    standard_errors = assert_mean_within_bound(samples, exact, resolution)
    for mutant in mutants:
        value = fresh - mutant(policy, weighed, anchor, config)
        assert rejected(value, exact, standard_errors), mutant.__name__
