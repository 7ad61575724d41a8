"""The estimators' expectations, computed exactly on small MDPs, against the exact derivatives.

No sampling: the expectation of an estimator is Σ_τ p(τ)·estimator(batch of τ alone) over
every trajectory τ of the MDP (``mdp.enumerate_trajectories``), with p(τ) from the numpy
reference policy. The estimators are the functions the algorithms call,
``hapg.estimators.policy_gradient`` and ``hapg.estimators.hapg_correction``, fed with Ψ from
``hapg.returns.discounted_returns`` and, where stated, a ``hapg.baselines.LinearFeatureBaseline``
with fixed weights. The truth is J(θ) = Σ_τ p_θ(τ) Σ_h γ^h r_h by enumeration, ∇J by the
complex step, ∇²J·v by Richardson central differences of that ∇J (see ``mdp.py``).

Tolerances, and where they come from:

- ROUNDING: both sides are the same real number computed two ways in float64. Every summand
  p(τ)·estimator(τ) has factors of order one here (rewards in [−1, 1]; |Ψ| ≤ H ≤ 3, plus at
  most 2S + 4 ≤ 10 for a baseline with weights in [−1, 1]; one-hot inputs; |θ| ≤ 1.5;
  |v| ≤ 0.5) and is computed with an error of at most a few hundred ε; the sum over at most
  400 summands (258 trajectories, or 20² pairs) adds at most 400·ε·Σ|summands| (recursive
  summation). Together that is below ~2e-13·scale, with scale = 1 + ‖truth‖∞ +
  Σ_τ p(τ)‖estimator(τ)‖∞ (computed); the tests allow 5 times that, 1e-12·scale. The
  complex-step ∇J carries only J's own rounding, of the same order. (Over 300 random cases
  the largest error was 2e-4 of this tolerance.)
- FD: ∇²J·v has ``reference.richardson``'s a-posteriori bound (the change between two
  Richardson extrapolations, plus the differences' rounding 3ε·|∇J|/(h/4)), about 4e-12
  here; the tests allow FD_FACTOR = 10 times it, as tests/test_policies.py does, plus
  ROUNDING. Why 10: the bound's first part is the error of the coarser extrapolation, and
  the estimate is the finer one, whose h⁴ error is a sixteenth of it, so that part covers
  the truncation about 15 times over once the h⁴ term leads. Its rounding part assumes ∇J
  computed to ε·|∇J|, and ∇J here is a sum over up to 258 trajectories, whose rounding is
  typically √258·ε ≈ 16ε of its size: the factor covers rounding up to about 20ε·|∇J|,
  the typical case. The worst case (258ε) would need an error analysis of each objective;
  the measurement below shows how far from the tolerance the errors stay. (Over 300 random
  cases the largest error was 3% of this tolerance.)
- QUADRATURE: the integrated correction uses 12-node Gauss–Legendre on [0, 1]. Its error is
  measured on the oracle, not on the estimator under test: the same rule applied to the
  oracle's integrand m(a) = ∇²J(θ(a))·v (Richardson, as FD) misses the exact integral
  ∇J(θ + v) − ∇J(θ) by |Q₁₂(m̃) − ∫m|, and Q₁₂(m) by at most Σ_i w_i·FD_FACTOR·bound_i more
  (``quadrature_error``). An unbiased estimator's Q₁₂ equals Q₁₂(m) up to rounding, so that
  sum bounds its distance to the exact integral; a biased one, however it depends on a, cannot
  widen its own tolerance. Why 12 nodes suffice: the integrand
  a ↦ Σ_τ p_{θ(a)}(τ) Δ(θ(a); τ, v) = ∇²J(θ(a))·v is analytic in a: it is a finite sum of
  products of softmax probabilities and their derivatives, and the softmax of logits that
  depend analytically on a (affine for a linear policy, through tanh for a hidden layer) has
  no singularity while the imaginary parts of the logit differences stay below π/2 (every
  exp term then has a positive real part, so their sum cannot vanish), and tanh none while
  the imaginary parts of its inputs stay below π/2. For the linear policy with |v| ≤ 0.5 the
  logit differences move at most 2 per unit of a, which leaves the strip |Im a| < π/4, of
  half-width π/2 in the variable x = 2a − 1 on [−1, 1]; it holds the Bernstein ellipse
  ρ = π/2 + √(1 + π²/4) ≈ 3.4, and Gauss–Legendre's error is at most
  (64/15)·max|f|·ρ^(−2Q)/(ρ² − 1) (Trefethen, Approximation Theory and Approximation
  Practice, Thm. 19.3). A hidden layer narrows the strip by a factor of order its weights.
  From Q = 8 to Q = 12 the bound falls by ρ^(−8) ≈ 6e-5. Measured on random cases, the error
  against the exact difference is up to ~2e-9 at Q = 6, ~1e-12 at Q = 8 and ~3e-16
  (rounding) at Q = 12, so the FD part of the tolerance is the larger.
"""

from __future__ import annotations

import functools
import itertools
from collections.abc import Callable
from dataclasses import dataclass, field

import mdp
import numpy as np
import pytest
import reference
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from numpy.typing import NDArray

from hapg import CategoricalMLPPolicy
from hapg.baselines import LinearFeatureBaseline
from hapg.batch import Batch
from hapg.estimators import (
    Policy,
    correction_sum,
    gradient_sum,
    hapg_correction,
    policy_gradient,
)
from hapg.returns import PsiKind, discounted_returns

ROUNDING = 1e-12
FD_FACTOR = 10.0
QUAD_NODES = 12

Correction = Callable[
    [Policy, Batch, NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]],
    NDArray[np.float64],
]


def scaled_examples(fraction: float) -> settings:
    """The profile's example count (HAPG_HYPOTHESIS_EXAMPLES), scaled for a costlier test."""
    return settings(max_examples=max(5, int(settings().max_examples * fraction)))


@dataclass
class Case:
    """An MDP with all its trajectories, a categorical policy, θ, v, γ, a's, and a baseline.

    θ is θ_{t−1} and θ + v is θ_t for the correction; ``alpha`` is the a of the per-a check,
    ``alpha_pair`` the two a's of the minibatch check.
    """

    mdp: mdp.FiniteMDP
    hidden: tuple[int, ...]
    gamma: float
    theta: NDArray[np.float64]
    v: NDArray[np.float64]
    alpha: float
    alpha_pair: tuple[float, float]
    baseline_weights: NDArray[np.float64] | None
    paths: mdp.Trajectories = field(init=False)
    policy: CategoricalMLPPolicy = field(init=False)

    def __post_init__(self) -> None:
        self.paths = mdp.enumerate_trajectories(self.mdp)
        self.policy = CategoricalMLPPolicy(self.mdp.n_states, self.mdp.n_actions, self.hidden)
        self.policy.set_params(self.theta)

    @property
    def sizes(self) -> tuple[int, ...]:
        return (self.mdp.n_states, *self.hidden, self.mdp.n_actions)

    def objective(self, gamma: float | None = None) -> Callable[[NDArray], NDArray]:
        return mdp.objective(self.paths, self.sizes, self.gamma if gamma is None else gamma)

    def gradient(self, theta: NDArray[np.float64]) -> NDArray[np.float64]:
        """∇J(θ), exact up to rounding."""
        return mdp.complex_step_gradient(self.objective(), theta)

    def hvp(self, theta: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """∇²J(θ)·v and its error bound."""
        return mdp.hessian_vector_product(self.objective(), theta, self.v)

    def probabilities(self, theta: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.real(self.paths.probabilities(mdp.policy_table(theta, self.sizes)))

    def weights(
        self, batch: Batch, kind: PsiKind = "from_start", gamma: float | None = None
    ) -> NDArray[np.float64]:
        """Ψ as the algorithms compute it: discounted returns minus the baseline, if any."""
        psi = discounted_returns(batch, self.gamma if gamma is None else gamma, kind)
        if self.baseline_weights is None:
            return psi
        baseline = LinearFeatureBaseline()
        baseline.set_state({"weights": self.baseline_weights})
        return psi - baseline.predict(batch)

    @functools.cached_property
    def singles(self) -> list[Batch]:
        return [self.paths.batch(j) for j in range(len(self.paths))]

    def with_alpha(self, j: int, alpha: float) -> Batch:
        return self.paths.batch(j, alpha)


@st.composite
def cases(draw: st.DrawFn, **shape_limits: int) -> Case:
    # Every discrete choice in one sampled_from, drawn first: drawn one by one (and after
    # the arrays), Hypothesis returned the first option most of the time.
    shape, hidden, terminates, with_baseline, undiscounted = draw(
        st.sampled_from(
            list(
                itertools.product(
                    mdp.shapes(**shape_limits), [(), (2,), (3,)], *[[False, True]] * 3
                )
            )
        )
    )
    problem = draw(mdp.mdps(shape=shape, termination=terminates))
    gamma = 1.0 if undiscounted else draw(st.floats(0.3, 1.0))
    d = CategoricalMLPPolicy(problem.n_states, problem.n_actions, hidden).num_params
    unit = st.floats(0.0, 1.0)
    return Case(
        mdp=problem,
        hidden=hidden,
        gamma=gamma,
        theta=draw(hnp.arrays(np.float64, d, elements=st.floats(-1.5, 1.5))),
        v=draw(hnp.arrays(np.float64, d, elements=st.floats(-0.5, 0.5))),
        alpha=draw(unit),
        alpha_pair=(draw(unit), draw(unit)),
        baseline_weights=(
            draw(hnp.arrays(np.float64, 2 * problem.n_states + 4, elements=st.floats(-1, 1)))
            if with_baseline
            else None
        ),
    )


def fixed_case(
    seed: int,
    n_states: int,
    n_actions: int,
    horizon: int,
    terminates: bool,
    hidden: tuple[int, ...],
    baseline: bool,
) -> Case:
    """A case from a numpy seed, for the mutation table (no Hypothesis)."""
    rng = np.random.default_rng(seed)
    problem = mdp.random_mdp(rng, n_states, n_actions, horizon, terminates)
    d = CategoricalMLPPolicy(n_states, n_actions, hidden).num_params
    return Case(
        mdp=problem,
        hidden=hidden,
        gamma=0.9,
        theta=rng.uniform(-1.5, 1.5, d),
        v=rng.uniform(-0.5, 0.5, d),
        alpha=0.4,
        alpha_pair=(0.15, 0.85),
        baseline_weights=rng.uniform(-1, 1, 2 * n_states + 4) if baseline else None,
    )


# -- The exact checks. Each returns max |estimate − truth| / tolerance: ≤ 1 passes. ----------


def excess(got: NDArray, want: NDArray, tol: NDArray) -> float:
    return float(np.max(np.abs(got - want) / tol))


def expectation(
    probs: NDArray[np.float64], values: list[NDArray[np.float64]]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Σ_τ p(τ)·value(τ), and Σ_τ p(τ)‖value(τ)‖∞ (the size of the summands, for ROUNDING)."""
    stacked = np.array(values)
    return probs @ stacked, probs @ np.max(np.abs(stacked), axis=1)


def rounding(truth: NDArray, magnitude: NDArray | float) -> NDArray:
    return ROUNDING * (1.0 + np.max(np.abs(truth)) + magnitude)


def check_policy_gradient(case: Case, kind: PsiKind = "from_start", gamma: float | None = None):
    """E_τ[policy_gradient] against ∇J at θ (ROUNDING: both sides exact up to rounding)."""
    case.policy.set_params(case.theta)
    values = [policy_gradient(case.policy, b, case.weights(b, kind, gamma)) for b in case.singles]
    got, magnitude = expectation(case.probabilities(case.theta), values)
    truth = mdp.complex_step_gradient(case.objective(gamma), case.theta)
    return excess(got, truth, rounding(truth, magnitude)), got, truth


def check_hessian(case: Case, correction: Correction) -> float:
    """E_τ[Δ(θ; τ, v)] at one θ against ∇²J(θ)·v (FD + ROUNDING).

    The correction evaluates trajectory j at θ_prev + a_j v: with θ_prev = θ − a·v and every
    a_j = a that point is θ.
    """
    a = case.alpha
    theta_prev = case.theta - a * case.v
    values = [
        correction(case.policy, case.with_alpha(j, a), case.weights(b), theta_prev, case.v)
        for j, b in enumerate(case.singles)
    ]
    got, magnitude = expectation(case.probabilities(case.theta), values)
    truth, bound = case.hvp(case.theta)
    return excess(got, truth, FD_FACTOR * bound + rounding(truth, magnitude))


def integrated_correction(case: Case, correction: Correction, nodes: int):
    """Σ_i w_i E_{τ ~ θ(a_i)}[Δ(θ(a_i); τ, v)]: Gauss–Legendre over a ∈ [0, 1]."""
    x, w = np.polynomial.legendre.leggauss(nodes)
    total, magnitude = 0.0, 0.0
    for a, weight in zip((x + 1) / 2, w / 2, strict=True):
        values = [
            correction(case.policy, case.with_alpha(j, a), case.weights(b), case.theta, case.v)
            for j, b in enumerate(case.singles)
        ]
        mean, size = expectation(case.probabilities(case.theta + a * case.v), values)
        total, magnitude = total + weight * mean, magnitude + weight * size
    return total, magnitude


def quadrature_error(case: Case, truth: NDArray[np.float64]) -> NDArray[np.float64]:
    """A bound on |Q₁₂(m) − ∫₀¹ m(a) da| for m(a) = ∇²J(θ(a))·v, from the oracle alone
    (QUADRATURE): the rule on the Richardson m̃ against ``truth`` = ∫m, plus the FD error of
    m̃ at the nodes, weighed by the rule."""
    x, w = np.polynomial.legendre.leggauss(QUAD_NODES)
    rule, fd = np.zeros_like(truth), np.zeros_like(truth)
    for a, weight in zip((x + 1) / 2, w / 2, strict=True):
        m, bound = case.hvp(case.theta + a * case.v)
        rule, fd = rule + weight * m, fd + weight * bound
    return np.abs(rule - truth) + FD_FACTOR * fd


def check_integrated(case: Case, correction: Correction) -> float:
    """∫₀¹ E[Δ(θ(a); τ(a), v)] da against ∇J(θ + v) − ∇J(θ) (QUADRATURE + ROUNDING; the
    exact difference of two complex-step gradients carries rounding only)."""
    got, magnitude = integrated_correction(case, correction, QUAD_NODES)
    truth = case.gradient(case.theta + case.v) - case.gradient(case.theta)
    return excess(got, truth, quadrature_error(case, truth) + rounding(truth, magnitude))


def check_pairs(case: Case, correction: Correction) -> float:
    """A minibatch of two tuples (a₁, τ₁), (a₂, τ₂) with τ_i ~ θ(a_i), fixed a₁ ≠ a₂.

    Its exact expectation over τ₁, τ₂ (every ordered pair) must be the mean of the two per-a
    expectations, (∇²J(θ(a₁))·v + ∇²J(θ(a₂))·v) / 2 (FD + ROUNDING). A product of batch
    means, or one a used for both tuples, breaks this.
    """
    a1, a2 = case.alpha_pair
    p1 = case.probabilities(case.theta + a1 * case.v)
    p2 = case.probabilities(case.theta + a2 * case.v)
    probs, values = [], []
    for i, j in mdp.all_pairs(len(case.paths)):
        batch = Batch.concatenate([case.with_alpha(i, a1), case.with_alpha(j, a2)])
        values.append(correction(case.policy, batch, case.weights(batch), case.theta, case.v))
        probs.append(p1[i] * p2[j])
    got, magnitude = expectation(np.array(probs), values)
    (h1, b1), (h2, b2) = case.hvp(case.theta + a1 * case.v), case.hvp(case.theta + a2 * case.v)
    truth, bound = (h1 + h2) / 2, (b1 + b2) / 2
    return excess(got, truth, FD_FACTOR * bound + rounding(truth, magnitude))


def check_decomposition(case: Case, correction: Correction, count: int = 5) -> float:
    """A batch of several trajectories with different a's is the mean of its tuples, each at
    its own θ(a_j) (ROUNDING: the same numbers summed in another order)."""
    rng = np.random.default_rng(len(case.paths))
    picks = rng.integers(0, len(case.paths), size=count)
    alphas = np.linspace(0.05, 0.95, count)
    parts = [case.with_alpha(int(j), float(a)) for j, a in zip(picks, alphas, strict=True)]
    batch = Batch.concatenate(parts)
    got = correction(case.policy, batch, case.weights(batch), case.theta, case.v)
    singles = [correction(case.policy, b, case.weights(b), case.theta, case.v) for b in parts]
    truth, magnitude = expectation(np.full(count, 1.0 / count), singles)
    return excess(got, truth, rounding(truth, magnitude))


def check_parts(case: Case, count: int = 5) -> float:
    """A batch's correction_sum and gradient_sum are the sums of its parts' (ROUNDING: the
    same numbers summed in another order), as the algorithms add a batch's parts."""
    rng = np.random.default_rng(len(case.paths))
    picks = rng.integers(0, len(case.paths), size=count)
    alphas = np.linspace(0.05, 0.95, count)
    tuples = [case.with_alpha(int(j), float(a)) for j, a in zip(picks, alphas, strict=True)]
    cut = int(rng.integers(1, count))
    parts = [Batch.concatenate(tuples[:cut]), Batch.concatenate(tuples[cut:])]
    batch = Batch.concatenate(parts)
    case.policy.set_params(case.theta)
    worst = 0.0
    for estimator in (
        lambda b: correction_sum(case.policy, b, case.weights(b), case.theta, case.v),
        lambda b: gradient_sum(case.policy, b, case.weights(b)),
    ):
        singles = [estimator(b) for b in tuples]
        truth, magnitude = expectation(np.ones(count), singles)
        worst = max(worst, excess(estimator(batch), truth, rounding(truth, magnitude)))
        got = estimator(parts[0]) + estimator(parts[1])
        worst = max(worst, excess(got, truth, rounding(truth, magnitude)))
    return worst


# -- The checks on the real estimators, over Hypothesis' MDPs. --------------------------------


@given(cases())
def test_objective_oracle(case: Case) -> None:
    """The oracle itself: p(τ) sums to 1 (T·ε), and the complex-step ∇J agrees with
    Richardson central differences of J coordinate by coordinate (FD)."""
    probs = case.probabilities(case.theta)
    assert np.all(probs >= 0)
    assert abs(probs.sum() - 1.0) <= 4 * len(probs) * mdp.EPS
    gradient = case.gradient(case.theta)
    for k in range(len(case.theta)):
        e = np.zeros_like(case.theta)
        e[k] = 1.0
        fd, bound = reference.richardson(case.objective(), case.theta, e)
        assert abs(gradient[k] - fd) <= FD_FACTOR * bound, (k, gradient[k], fd, bound)


@given(cases())
def test_policy_gradient_is_unbiased(case: Case) -> None:
    """(a) E[g(θ; τ)] = ∇J(θ) with Ψ "from_start", with or without a fixed baseline b(s_h, h)."""
    ratio, _, _ = check_policy_gradient(case)
    assert ratio <= 1.0, ratio


@given(cases())
def test_hessian_estimator_is_unbiased(case: Case) -> None:
    """(b) E_τ[Δ(θ; τ, v)] = ∇²J(θ)·v at a fixed θ (also with a fixed baseline: E[Σ b ∇ℓ_h]
    is 0 for every θ, so its derivative, the baseline's part of Δ, has expectation 0 too)."""
    ratio = check_hessian(case, hapg_correction)
    assert ratio <= 1.0, ratio


@scaled_examples(0.5)
@given(cases())
def test_integrated_correction_is_the_gradient_difference(case: Case) -> None:
    """(c) ∫₀¹ E_{τ ~ θ(a)}[Δ(θ(a); τ, v)] da = ∇J(θ_t) − ∇J(θ_{t−1}), by Gauss–Legendre,
    each trajectory's batch carrying its node as alpha."""
    ratio = check_integrated(case, hapg_correction)
    assert ratio <= 1.0, ratio


@scaled_examples(0.5)
@given(cases(max_states=2, max_actions=2, max_horizon=2))
def test_minibatch_of_two_tuples_is_unbiased(case: Case) -> None:
    """The minibatch estimator over two tuples with different a's (every pair of trajectories,
    exactly), and policy_gradient over pairs of trajectories at one θ (ROUNDING)."""
    assert check_pairs(case, hapg_correction) <= 1.0
    probs = case.probabilities(case.theta)
    pair_probs, values = [], []
    for i, j in mdp.all_pairs(len(case.paths)):
        batch = Batch.concatenate([case.singles[i], case.singles[j]])
        values.append(policy_gradient(case.policy, batch, case.weights(batch)))
        pair_probs.append(probs[i] * probs[j])
    got, magnitude = expectation(np.array(pair_probs), values)
    truth = case.gradient(case.theta)
    assert excess(got, truth, rounding(truth, magnitude)) <= 1.0


@given(cases())
def test_batch_is_the_mean_of_its_tuples(case: Case) -> None:
    """hapg_correction on five trajectories with five different a's equals the mean of the
    five single-trajectory calls (ROUNDING): each tuple is weighed at its own θ(a_j)."""
    assert check_decomposition(case, hapg_correction) <= 1.0


@given(cases())
def test_batch_sums_are_the_sums_of_its_parts(case: Case) -> None:
    """Summing a batch part by part, as the algorithms do with the sampler's parts, gives its
    correction and gradient sums (ROUNDING)."""
    assert check_parts(case) <= 1.0


# -- (d) Ψ "reward_to_go" --------------------------------------------------------------------


@given(cases(), st.booleans())
def test_reward_to_go_is_unbiased_without_discount(case: Case, baseline: bool) -> None:
    """(d) With γ = 1 the two Ψ are the same numbers, and E[g] = ∇J (ROUNDING)."""
    if not baseline:
        case.baseline_weights = None
    ratio, _, _ = check_policy_gradient(case, kind="reward_to_go", gamma=1.0)
    assert ratio <= 1.0, ratio


def chain_case(gamma: float) -> Case:
    """Two steps through two states: s₀ = 0, then s₁ = 1 whatever a₀; r(0, ·) = (1, 0),
    r(1, ·) = (0, 1); a linear policy at θ = 0 (uniform). Then J = π(0|0) + γ π(1|1) while
    "reward_to_go" has expectation ∇π(0|0) + ∇π(1|1): the gap is (1 − γ)∇π(1|1), which at
    θ = 0 is (1 − γ)/4 · (0, 0, −1, 1, −1, 1) in θ's layout (W₀₀, W₀₁, W₁₀, W₁₁, b₀, b₁)."""
    transitions = np.zeros((2, 2, 3))
    transitions[:, :, 1] = 1.0
    problem = mdp.FiniteMDP(
        rho=np.array([1.0, 0.0]),
        transitions=transitions,
        rewards=np.array([[1.0, 0.0], [0.0, 1.0]]),
        horizon=2,
    )
    return Case(problem, (), gamma, np.zeros(6), np.zeros(6), 0.0, (0.0, 0.0), None)


@pytest.mark.parametrize("gamma", [0.5, 0.9, 1.0])
def test_reward_to_go_gap_on_a_chain(gamma: float) -> None:
    """(d) The gap of "reward_to_go" from ∇J is the predicted (1 − γ)∇π(1|1), far above the
    tolerance for γ < 1, and nil for γ = 1 (ROUNDING); "from_start" has no gap."""
    case = chain_case(gamma)
    assert check_policy_gradient(case, "from_start")[0] <= 1.0
    ratio, got, truth = check_policy_gradient(case, "reward_to_go")
    predicted = (1.0 - gamma) / 4.0 * np.array([0.0, 0.0, -1.0, 1.0, -1.0, 1.0])
    tol = rounding(truth, 1.0)
    assert excess(got - truth, predicted, tol) <= 1.0
    if gamma < 1.0:
        assert ratio >= 1e9, ratio  # the gap is ≥ 0.0125, the tolerance 2e-11


def expected_gradient_field(case: Case, kind: PsiKind) -> Callable[[NDArray], NDArray]:
    """θ ↦ E_θ[policy_gradient] exactly, through hapg."""

    def field(theta: NDArray[np.float64]) -> NDArray[np.float64]:
        case.policy.set_params(theta)
        values = [policy_gradient(case.policy, b, case.weights(b, kind)) for b in case.singles]
        return expectation(case.probabilities(theta), values)[0]

    return field


@pytest.mark.parametrize("gamma", [0.5, 1.0])
def test_reward_to_go_is_not_a_gradient(gamma: float) -> None:
    """(d) For γ < 1 the expected "reward_to_go" estimate is not the gradient of any objective
    (Nota & Thomas, AAMAS 2020): its Jacobian, by Richardson central differences, is not
    symmetric. For γ = 1 it is ∇J and its Jacobian ∇²J is symmetric (FD)."""
    case = fixed_case(3, 2, 2, 3, False, (), baseline=False)
    case.gamma = gamma
    field = expected_gradient_field(case, "reward_to_go")
    d = len(case.theta)
    columns = [reference.richardson(field, case.theta, np.eye(d)[k]) for k in range(d)]
    jacobian = np.array([c[0] for c in columns]).T  # [i, k] = ∂F_i/∂θ_k
    bound = np.array([c[1] for c in columns]).T
    asymmetry = np.abs(jacobian - jacobian.T) / (FD_FACTOR * (bound + bound.T))
    if gamma < 1.0:
        assert asymmetry.max() >= 1e3, asymmetry.max()
    else:
        assert asymmetry.max() <= 1.0, asymmetry.max()


# -- Mutation checks ---------------------------------------------------------------------------


def tuple_terms(policy: Policy, batch: Batch, weights, theta_prev, direction, alphas):
    """Per trajectory j at θ_prev + alphas[j]·v, from the public policy calls:
    c_j = ∇log p(τ_j)·v, g_j = Σ Ψ_h ∇ℓ_h, Hv_j = Σ Ψ_h ∇²ℓ_h v, and Σ ∇²ℓ_h v (no rewards)."""
    theta_now = policy.get_params()
    out = []
    for j, alpha in enumerate(alphas):
        rows = batch.trajectory(j)
        obs, actions, w = batch.obs[rows], batch.actions[rows], weights[rows]
        ones = np.ones(len(w))
        policy.set_params(theta_prev + alpha * direction)
        out.append(
            (
                policy.grad(obs, actions, ones) @ direction,
                policy.grad(obs, actions, w),
                policy.hvp(obs, actions, w, direction),
                policy.hvp(obs, actions, ones, direction),
            )
        )
    policy.set_params(theta_now)
    return out


def control(policy, batch, weights, theta_prev, direction):
    """A correct re-implementation: mean_j (c_j g_j + Hv_j), each at its own a_j."""
    terms = tuple_terms(policy, batch, weights, theta_prev, direction, batch.alphas)
    return np.mean([c * g + hv for c, g, hv, _ in terms], axis=0)


def sign_flip(policy, batch, weights, theta_prev, direction):
    """The cross term with the wrong sign: mean_j (−c_j g_j + Hv_j)."""
    terms = tuple_terms(policy, batch, weights, theta_prev, direction, batch.alphas)
    return np.mean([-c * g + hv for c, g, hv, _ in terms], axis=0)


def no_reward_hessian(policy, batch, weights, theta_prev, direction):
    """The Hessian term of Σ log π alone: mean_j (c_j g_j + Σ_h ∇²ℓ_h v)."""
    terms = tuple_terms(policy, batch, weights, theta_prev, direction, batch.alphas)
    return np.mean([c * g + h0 for c, g, _, h0 in terms], axis=0)


def product_of_means(policy, batch, weights, theta_prev, direction):
    """mean_j(c_j)·mean_j(g_j) + mean_j(Hv_j) instead of mean_j(c_j g_j) + mean_j(Hv_j)."""
    terms = tuple_terms(policy, batch, weights, theta_prev, direction, batch.alphas)
    c, g, hv, _ = (np.array(x) for x in zip(*terms, strict=True))
    return c.mean() * g.mean(axis=0) + hv.mean(axis=0)


def at_theta_prev(policy, batch, weights, theta_prev, direction):
    """The interpolation point ignored: every tuple evaluated at θ_{t−1} (a = 0)."""
    alphas = np.zeros(batch.n_trajectories)
    terms = tuple_terms(policy, batch, weights, theta_prev, direction, alphas)
    return np.mean([c * g + hv for c, g, hv, _ in terms], axis=0)


def shared_alpha(policy, batch, weights, theta_prev, direction):
    """Every trajectory evaluated at the first trajectory's a, though each ran at its own."""
    alphas = np.full(batch.n_trajectories, batch.alphas[0])
    terms = tuple_terms(policy, batch, weights, theta_prev, direction, alphas)
    return np.mean([c * g + hv for c, g, hv, _ in terms], axis=0)


CHECKS = {
    "hessian": check_hessian,
    "integrated": check_integrated,
    "pairs": check_pairs,
    "decomposition": check_decomposition,
}

# Which checks each estimator must fail (all others it must pass), and why.
MUTANTS = {
    "hapg": (hapg_correction, set()),
    "control": (control, set()),
    # Wrong at every a and every τ: every expectation is off by 2·E[c g].
    "sign_flip": (sign_flip, {"hessian", "integrated", "pairs"}),
    # Off by E[Σ_h (1 − Ψ_h) ∇²ℓ_h v] in every expectation.
    "no_reward_hessian": (no_reward_hessian, {"hessian", "integrated", "pairs"}),
    # Same as the right estimator on one trajectory; on two i.i.d. tuples
    # E[c̄ ḡ] = (E[c₁g₁] + E[c₂g₂])/4, half the right cross term, since E[c_i] = 0.
    "product_of_means": (product_of_means, {"pairs", "decomposition"}),
    # Same on one trajectory; on two, τ₂ ~ θ(a₂) is weighed at θ(a₁).
    "shared_alpha": (shared_alpha, {"pairs", "decomposition"}),
    # Not one of the four listed defects: ∇²J(θ_{t−1})·v in place of the integral. It is
    # consistent from batch to batch, so only the checks at a ≠ 0 see it.
    "at_theta_prev": (at_theta_prev, {"hessian", "integrated", "pairs"}),
}

MUTATION_CASES = {
    "linear": (11, 2, 2, 2, False, (), False),
    "hidden-terminal-baseline": (12, 2, 2, 2, True, (2,), True),
    "three-actions": (13, 1, 3, 2, True, (), True),
}


@functools.cache
def mutation_case(name: str) -> Case:
    return fixed_case(*MUTATION_CASES[name])  # type: ignore[arg-type]


@pytest.mark.parametrize("case_name", MUTATION_CASES)
@pytest.mark.parametrize("mutant", MUTANTS)
def test_mutants_are_caught(mutant: str, case_name: str) -> None:
    """Every mutant fails exactly the checks listed for it, by a wide margin; the real
    estimator and a correct re-implementation from the same public calls fail none."""
    estimator, must_fail = MUTANTS[mutant]
    case = mutation_case(case_name)
    ratios = {name: check(case, estimator) for name, check in CHECKS.items()}
    failed = {name for name, ratio in ratios.items() if ratio > 1.0}
    assert failed == must_fail, ratios
    for name in must_fail:
        assert ratios[name] > 1e3, ratios
