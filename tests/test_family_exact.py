"""The variance-reduced family's ingredients (docs/algorithms.md), exact in expectation on small MDPs.

Issue 12, point 4: each ingredient is proven on its own, in the style of
tests/test_estimators_exact.py and with its machinery (``Case``, ``cases``, the enumerated
trajectories of ``mdp.py``, the complex-step ∇J, the Gauss–Legendre quadrature). No sampling:
an expectation is Σ p(atom)·estimator(atom) over every atom, an atom being one trajectory,
one ordered pair of trajectories (a batch of B = 2, ``mdp.all_pairs``), or a pair of tuples
(a_j at a quadrature node, τ_j at θ(a_j)). The estimators are the functions the algorithms
call (hapg/algos/recursion.py): ``hapg.estimators.importance_sums`` and
``importance_correction`` on a ``hapg.algos.base.Weighed`` record (batch, weights = Ψ − b,
returns = Ψ, baseline = b) with a ``hapg.config.RunConfig``; ``hapg_correction``;
``recursive_estimate``; and ``hapg.algos.restarts.coin_says_fresh``.

Notation: the batch is sampled at the policy's own θ_t = case.theta + case.v; the anchor is
θ' = θ_{t−1} = case.theta (the snapshot θ̃ for SVRPG). ω = p(τ | θ') / p(τ | θ_t) per
trajectory, or ω_{1:h} per decision. Ψ is "from_start" (any γ) or "reward_to_go" with γ = 1,
the conventions for which the estimators are unbiased; b is a LinearFeatureBaseline with fixed
weights (Hypothesis chooses with or without).

Tolerances, and where they come from:

- ROUNDING (3e-12): as in tests/test_estimators_exact.py. Each summand p(atom)·
  estimator(atom) is of order one and computed to a few hundred ε. The importance weight does
  not change that: p_θ(τ)·ω(τ) = p_θ'(τ) up to the weight's own rounding, which is relative
  (log ω is a sum of at most 2H ≤ 6 log-probs of order one, each to a few ε, so ω carries a
  relative error of a few tens of ε). Sums have at most 400 atoms (20² pairs), or 72² per
  side for the Hessian step (12 nodes × 6 trajectories, squared), adding at most (number of
  atoms)·ε·Σ|summands| ≈ 6e-13·Σ|summands| for 5184. The tolerance is 5 times that,
  3e-12·scale, with scale = 1 + ‖truth‖∞ + Σ p(atom)‖estimator(atom)‖∞ (computed). Here
  |θ_t| ≤ 2, and ≤ 3.5 in the mutation cases: still order one. Measured over 200 Hypothesis
  examples per test, the largest error was 1.8e-4 of this tolerance.
- QUADRATURE: the Hessian-aided step integrates a₁, a₂ of a pair by the tensor product of the
  12-node Gauss–Legendre rule. The pair's ĉ is the mean of its two tuples', so for an unbiased
  estimator the tensor rule gives the 1-D rule's Q₁₂(m) of m(a) = ∇²J(θ(a))·v (the weights sum
  to 1); its error is measured on the oracle (tests/test_estimators_exact.py,
  ``quadrature_error``), never on the estimator under test. The variance
  comparison of mutation (e) uses v of up to 2.5 per coordinate, which narrows the strip, so
  it uses 32 nodes against 24 (their difference is ~2e-15 there).
- BINOMIAL: the coin is checked with 5 standard deviations of Binomial(n, p); see
  :func:`test_coin_frequency_is_p`.

Mutation checks (the last section) show that the checks see what they must: each biased
variant of the importance weight, written from policy.log_prob and policy.grad or through the
real options (weight_clip, self_normalize), misses the exact value by more than 1e3 times the
tolerance, and the real estimator and a correct re-implementation do not.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from dataclasses import dataclass

import mdp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from numpy.typing import NDArray
from test_estimators_exact import (
    QUAD_NODES,
    Case,
    cases,
    excess,
    expectation,
    quadrature_error,
    scaled_examples,
)

from hapg import CategoricalMLPPolicy, GaussianMLPPolicy
from hapg.algos.base import Weighed
from hapg.algos.restarts import coin_says_fresh
from hapg.baselines import LinearFeatureBaseline
from hapg.batch import Batch
from hapg.config import RunConfig
from hapg.envs import CONTINUOUS_CARTPOLE_ID
from hapg.estimators import (
    Policy,
    hapg_correction,
    importance_correction,
    importance_sums,
    policy_gradient,
    recursive_estimate,
)
from hapg.returns import PsiKind, discounted_returns, reward_terms
from hapg.sampling import Sampler

#: A mutant must miss the exact value by this many tolerances.
MUTANT_MARGIN = 1e3

#: (Ψ convention, weighting) pairs for which the importance-weighted estimators are unbiased.
SETTINGS: list[tuple[PsiKind, str]] = [
    (kind, weights)
    for kind in ("from_start", "reward_to_go")
    for weights in ("trajectory", "decision")
]

# Rows: Σ p(atom)·value(atom) and Σ p(atom)‖value(atom)‖∞, as ``expectation`` returns them.
Moments = tuple[NDArray[np.float64], NDArray[np.float64]]
# An estimate of (1/B) Σ_j ω_j g(θ'; τ_j) from a batch sampled at the policy's θ.
AnchorEstimator = Callable[[Policy, Weighed, NDArray[np.float64], RunConfig], NDArray[np.float64]]

#: See "ROUNDING" above: 5 times the recursive-summation bound for the largest sums here.
ROUNDING = 3e-12


def rounding(truth: NDArray, magnitude: NDArray | float) -> NDArray:
    return ROUNDING * (1.0 + np.max(np.abs(truth)) + magnitude)


def run_config(case: Case, kind: PsiKind, is_weights: str, **options) -> RunConfig:
    """The settings importance_sums reads: γ (the case's for "from_start", 1 for
    "reward_to_go", where it is unbiased), Ψ, the weighting and the options; validated."""
    config = RunConfig(
        env="x",
        algo="svrpg",
        correction="importance",
        center_adv=False,  # RunConfig's default, which an importance correction refuses
        gamma=case.gamma if kind == "from_start" else 1.0,
        psi=kind,
        is_weights=is_weights,
        **options,
    )
    config.validate()
    return config


def weigh(case: Case, batch: Batch, gamma: float, kind: PsiKind) -> Weighed:
    """The record the algorithms pass: weights = Ψ − b, returns = Ψ, baseline = b (zeros
    without a baseline), with b the case's fixed-weight LinearFeatureBaseline."""
    psi = discounted_returns(batch, gamma, kind)
    if case.baseline_weights is None:
        base = np.zeros(batch.n_steps)
    else:
        baseline = LinearFeatureBaseline()
        baseline.set_state({"weights": case.baseline_weights})
        base = baseline.predict(batch)
    return Weighed(batch, psi - base, psi, base)


@dataclass
class Family:
    """A case with the importance setting: the batch at θ_t = θ + v, the anchor θ' = θ."""

    case: Case
    config: RunConfig

    @property
    def anchor(self) -> NDArray[np.float64]:
        return self.case.theta

    @property
    def theta_now(self) -> NDArray[np.float64]:
        return self.case.theta + self.case.v

    def gradient(self, theta: NDArray[np.float64]) -> NDArray[np.float64]:
        """∇J(θ) for the config's γ, by the complex step (exact up to rounding)."""
        return mdp.complex_step_gradient(self.case.objective(self.config.gamma), theta)

    @functools.cached_property
    def singles(self) -> list[Weighed]:
        return [weigh(self.case, b, self.config.gamma, self.config.psi) for b in self.case.singles]  # type: ignore[arg-type]

    @functools.cached_property
    def probs(self) -> NDArray[np.float64]:
        """p(τ | θ_t) for every trajectory."""
        return self.case.probabilities(self.theta_now)

    def atoms(self, pairs: bool) -> tuple[NDArray[np.float64], list[Weighed]]:
        """Every batch of one trajectory, or every ordered pair, at θ_t, with its probability."""
        if not pairs:
            return self.probs, self.singles
        index = list(mdp.all_pairs(len(self.singles)))
        probs = np.array([self.probs[i] * self.probs[j] for i, j in index])
        return probs, [Weighed.concatenate([self.singles[i], self.singles[j]]) for i, j in index]

    def expect(self, value: Callable[[Weighed], NDArray[np.float64]], pairs: bool) -> Moments:
        """E_{batch ~ θ_t}[value(batch)] with the policy at θ_t, and the summands' size."""
        self.case.policy.set_params(self.theta_now)
        probs, batches = self.atoms(pairs)
        return expectation(probs, [value(w) for w in batches])


def family(case: Case, setting: tuple[PsiKind, str], **options) -> Family:
    return Family(case, run_config(case, *setting, **options))


def real_anchor_gradient(policy: Policy, weighed: Weighed, anchor, config) -> NDArray[np.float64]:
    """(1/B) Σ_j ω_j g(θ'; τ_j), the second of importance_sums' sums over B."""
    return importance_sums(policy, weighed, anchor, config)[1] / weighed.batch.n_trajectories


def check_anchor_gradient(fam: Family, estimator: AnchorEstimator, pairs: bool) -> float:
    """E_{τ ~ θ_t}[(1/B) Σ_j ω_j g(θ'; τ_j)] against ∇J(θ') (ROUNDING)."""
    got, magnitude = fam.expect(
        lambda w: estimator(fam.case.policy, w, fam.anchor, fam.config), pairs
    )
    truth = fam.gradient(fam.anchor)
    return excess(got, truth, rounding(truth, magnitude))


# -- 1, 2: the importance weight and the importance-weighted correction -----------------------


SETTING_IDS = [f"{kind}-{weights}" for kind, weights in SETTINGS]


@pytest.mark.parametrize("setting", SETTINGS, ids=SETTING_IDS)
@scaled_examples(0.5)
@given(case=cases())
def test_importance_weighted_anchor_gradient_is_unbiased(case: Case, setting) -> None:
    """E_{τ~θ_t}[ω(τ) g(θ'; τ)] = ∇J(θ'), ω = p(τ | θ')/p(τ | θ_t), per trajectory and per
    decision (each reward weighted by the ratio up to its own step, the baseline term of step
    h by the ratio up to h), Ψ "from_start" or "reward_to_go" with γ = 1, with or without a
    fixed baseline: importance_sums' second sum, over every trajectory (ROUNDING)."""
    fam = family(case, setting)
    assert check_anchor_gradient(fam, real_anchor_gradient, pairs=False) <= 1.0


@pytest.mark.parametrize("setting", SETTINGS, ids=SETTING_IDS)
@scaled_examples(0.5)
@given(case=cases())
def test_importance_weighted_correction_is_the_gradient_difference(case: Case, setting) -> None:
    """importance_correction on a batch sampled at the policy's θ_t: E[ĉ] = ∇J(θ_t) − ∇J(θ'),
    and E[ĝ] = ∇J(θ_t) (ROUNDING), in every setting of the test above."""
    fam = family(case, setting)
    got, magnitude = fam.expect(
        lambda w: np.concatenate(importance_correction(case.policy, w, fam.anchor, fam.config)[:2]),
        pairs=False,
    )
    now = fam.gradient(fam.theta_now)
    truth = np.concatenate([now, now - fam.gradient(fam.anchor)])
    assert excess(got, truth, rounding(truth, magnitude)) <= 1.0


# -- 3: one step of each momentum recursion ---------------------------------------------------


@st.composite
def steps(draw: st.DrawFn, **shape_limits: int) -> tuple[Case, float, NDArray[np.float64]]:
    """A case, β (0 and 1 included: SARAH-like and REINFORCE) and d_{t−1} in [−1, 1]^d."""
    case = draw(cases(**shape_limits))
    beta = draw(st.sampled_from([0.0, 1.0]) | st.floats(0.0, 1.0))
    d_prev = draw(hnp.arrays(np.float64, len(case.theta), elements=st.floats(-1.0, 1.0)))
    return case, beta, d_prev


def step_truth(beta: float, d_prev, now, prev) -> NDArray[np.float64]:
    """β ∇J(θ_t) + (1 − β)(d_{t−1} + ∇J(θ_t) − ∇J(θ_{t−1}))."""
    return beta * now + (1.0 - beta) * (d_prev + now - prev)


@scaled_examples(0.5)
@given(steps(max_states=2, max_actions=2, max_horizon=2), st.sampled_from(SETTINGS))
def test_importance_momentum_step_is_unbiased(step, setting) -> None:
    """E[d_t | d_{t−1}] = β ∇J(θ_t) + (1 − β)(d_{t−1} + ∇J(θ_t) − ∇J(θ_{t−1})) for
    d_t = recursive_estimate(β, ĝ_t, d_{t−1}, ĉ_t), ĝ_t and ĉ_t from one batch of two
    trajectories at θ_t (importance_correction, anchor θ_{t−1}), over every ordered pair
    (ROUNDING). ĝ_t and ĉ_t come from the same two trajectories, as the algorithms take them,
    so they are correlated; the sum over pairs takes the expectation with that batch shared."""
    case, beta, d_prev = step
    fam = family(case, setting)

    def d_t(w: Weighed) -> NDArray[np.float64]:
        fresh, correction, _ = importance_correction(case.policy, w, fam.anchor, fam.config)
        return recursive_estimate(beta, fresh, d_prev, correction)

    got, magnitude = fam.expect(d_t, pairs=True)
    truth = step_truth(beta, d_prev, fam.gradient(fam.theta_now), fam.gradient(fam.anchor))
    assert excess(got, truth, rounding(truth, magnitude)) <= 1.0


def tuple_atoms(case: Case, nodes: int) -> tuple[NDArray[np.float64], list[Batch], list[NDArray]]:
    """The tuples (a, τ) of the Hessian-aided correction as quadrature atoms: a at each
    Gauss–Legendre node on [0, 1], τ any trajectory; weight w(a)·p(τ | θ + a v), the batch of τ
    alone carrying a as its alpha, and Ψ (from_start, the case's baseline)."""
    x, w = np.polynomial.legendre.leggauss(nodes)
    probs, batches, weights = [], [], []
    psi = [case.weights(b) for b in case.singles]
    for a, weight in zip((x + 1) / 2, w / 2, strict=True):
        p = case.probabilities(case.theta + a * case.v)
        for j in range(len(case.paths)):
            probs.append(weight * p[j])
            batches.append(case.with_alpha(j, float(a)))
            weights.append(psi[j])
    return np.array(probs), batches, weights


def pair_corrections(case: Case, atoms) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """hapg_correction on every ordered pair of tuple atoms (independent a₁, a₂), with the
    pair's weight: the exact expectation over (a₁, τ₁), (a₂, τ₂), up to quadrature."""
    probs, batches, weights = atoms
    pair_probs, values = [], []
    for i, j in mdp.all_pairs(len(batches)):
        batch = Batch.concatenate([batches[i], batches[j]])
        w = np.concatenate([weights[i], weights[j]])
        values.append(hapg_correction(case.policy, batch, w, case.theta, case.v))
        pair_probs.append(probs[i] * probs[j])
    return np.array(pair_probs), np.array(values)


def hessian_step(case: Case, beta: float, d_prev, nodes: int) -> Moments:
    """E[recursive_estimate(β, ĝ_t, d_{t−1}, ĉ_t)] with ĝ_t = policy_gradient of a pair of
    trajectories at θ_t and ĉ_t = hapg_correction of an independent pair of tuples; the two
    batches independent, every combination of their atoms is summed."""
    theta_now = case.theta + case.v
    case.policy.set_params(theta_now)
    p_now = case.probabilities(theta_now)
    c_probs, c_values = pair_corrections(case, tuple_atoms(case, nodes))
    total, magnitude = np.zeros(len(case.theta)), 0.0
    for i, j in mdp.all_pairs(len(case.paths)):
        batch = Batch.concatenate([case.singles[i], case.singles[j]])
        fresh = policy_gradient(case.policy, batch, case.weights(batch))
        d_t = recursive_estimate(beta, fresh, d_prev, c_values)  # every ĉ atom at once
        mean, size = expectation(c_probs, list(d_t))
        total = total + p_now[i] * p_now[j] * mean
        magnitude = magnitude + p_now[i] * p_now[j] * size
    return total, magnitude


@scaled_examples(0.2)
@given(steps(max_states=2, max_actions=2, max_horizon=2, max_paths=4))
def test_hessian_aided_momentum_step_is_unbiased(step) -> None:
    """The same step with the Hessian-aided correction (HA-MBPG, HARPG; β = 0 is HAPG): ĝ_t
    from a pair of trajectories at θ_t, ĉ_t = HAPG's Δ on a pair of tuples (a_j, τ_j),
    τ_j at θ_{t−1} + a_j(θ_t − θ_{t−1}), a₁ and a₂ independent U[0, 1], by the tensor
    Gauss–Legendre rule (QUADRATURE + ROUNDING). Ψ "from_start"."""
    case, beta, d_prev = step
    got, magnitude = hessian_step(case, beta, d_prev, QUAD_NODES)
    now, prev = case.gradient(case.theta + case.v), case.gradient(case.theta)
    truth = step_truth(beta, d_prev, now, prev)
    # The rule enters only through (1 − β)·E[ĉ_t], whose exact value is ∇J(θ_t) − ∇J(θ_{t−1}).
    quadrature = (1.0 - beta) * quadrature_error(case, now - prev)
    assert excess(got, truth, quadrature + rounding(truth, magnitude)) <= 1.0


# -- 4: PAGE's coin, and SVRPG's snapshot ------------------------------------------------------


COIN_DRAWS = 20_000
COIN_SIGMAS = 5.0


def bernstein_tail(n: int, p: float, deviation: float) -> float:
    """Bernstein's bound on P(|X − np| ≥ deviation) for X ~ Binomial(n, p)."""
    variance = n * p * (1.0 - p)
    return 2.0 * math.exp(-(deviation**2) / 2.0 / (variance + deviation / 3.0))


@pytest.mark.parametrize("p", [0.1, 0.5])
def test_coin_frequency_is_p(p: float) -> None:
    """Over iterations t = 0 … n − 1 (n = 20000) the coin comes up fresh np times within
    5 standard deviations √(np(1 − p)), and of the n/2 disjoint pairs (2k, 2k + 1), p²·n/2
    are fresh twice within 5 of theirs (coins that repeated or alternated would fail that).
    For independent coins both counts are binomial, and each misses its bound with
    probability ≈ 5.7e-7 by the normal limit, and at most 1.2e-5 (the single coins) and
    4.5e-5 (the pairs at p = 0.1) by Bernstein's inequality, computed below. The seed is
    fixed, so the test is deterministic."""
    coins = np.array([coin_says_fresh(7, t, p) for t in range(COIN_DRAWS)])
    twice = coins[0::2] & coins[1::2]
    for count, n, q in ((coins.sum(), len(coins), p), (twice.sum(), len(twice), p * p)):
        sigma = math.sqrt(n * q * (1.0 - q))
        assert abs(count - n * q) <= COIN_SIGMAS * sigma, (count, n * q, sigma)
        # Not a check of the code: it keeps the bound the docstring states true of its
        # constants, should COIN_DRAWS or COIN_SIGMAS change.
        assert bernstein_tail(n, q, COIN_SIGMAS * sigma) < 5e-5


def test_coin_is_a_function_of_seed_and_t() -> None:
    """coin_says_fresh(seed, t, p) is the same however often and in whatever order it is
    asked, with other coins asked in between; another seed gives another sequence; p = 1 is
    always fresh."""
    ts = list(range(300))
    first = [coin_says_fresh(3, t, 0.3) for t in ts]
    backwards = []
    for t in reversed(ts):
        coin_says_fresh(t, 3, 0.5)  # another coin asked in between
        backwards.append(coin_says_fresh(3, t, 0.3))
    backwards.reverse()
    assert first == backwards == [coin_says_fresh(3, t, 0.3) for t in ts]
    assert first != [coin_says_fresh(4, t, 0.3) for t in ts]
    assert all(coin_says_fresh(3, t, 1.0) for t in ts)
    assert 0 < sum(first) < len(ts)


@given(cases(), st.sampled_from(SETTINGS), st.floats(0.0, 1.0), st.data())
def test_page_mix_is_unbiased(case: Case, setting, p: float, data) -> None:
    """PAGE-PG's step: with probability p (the coin's, checked above) d_t = ĝ_t from a fresh
    batch at θ_t, else d_t = recursive_estimate(0, ·, d_{t−1}, ĉ_t) with the importance-weighted
    ĉ_t anchored at θ_{t−1}. Combined with p: E[d_t | d_{t−1}] = p ∇J(θ_t) + (1 − p)(d_{t−1} +
    ∇J(θ_t) − ∇J(θ_{t−1})) (ROUNDING)."""
    fam = family(case, setting)
    d_prev = data.draw(hnp.arrays(np.float64, len(case.theta), elements=st.floats(-1.0, 1.0)))
    fresh, fresh_size = fam.expect(
        lambda w: policy_gradient(case.policy, w.batch, w.weights), False
    )

    def corrected(w: Weighed) -> NDArray[np.float64]:
        _, correction, _ = importance_correction(case.policy, w, fam.anchor, fam.config)
        return recursive_estimate(0.0, None, d_prev, correction)

    other, other_size = fam.expect(corrected, pairs=False)
    got = p * fresh + (1.0 - p) * other
    truth = step_truth(p, d_prev, fam.gradient(fam.theta_now), fam.gradient(fam.anchor))
    magnitude = p * fresh_size + (1.0 - p) * other_size
    assert excess(got, truth, rounding(truth, magnitude)) <= 1.0


@scaled_examples(0.5)
@given(cases(), st.sampled_from(SETTINGS))
def test_svrpg_snapshot_step_is_unbiased(case: Case, setting) -> None:
    """SVRPG's form: d_t = recursive_estimate(0, ·, μ̃, ĉ_t) with μ̃ = ∇J(θ̃) (given exactly)
    and ĉ_t importance-weighted against the snapshot θ̃ on a batch at θ_t: E[d_t] = ∇J(θ_t)
    (ROUNDING). Here θ̃ = θ_t − v, any number of iterations back."""
    fam = family(case, setting)
    snapshot_gradient = fam.gradient(fam.anchor)

    def d_t(w: Weighed) -> NDArray[np.float64]:
        _, correction, _ = importance_correction(case.policy, w, fam.anchor, fam.config)
        return recursive_estimate(0.0, None, snapshot_gradient, correction)

    got, magnitude = fam.expect(d_t, pairs=False)
    truth = fam.gradient(fam.theta_now)
    assert excess(got, truth, rounding(truth, magnitude)) <= 1.0


# -- 5: mutation checks ------------------------------------------------------------------------
#
# Each mutant computes (1/B) Σ_j Σ_h Ψ̃_h ∇ℓ_h from policy.log_prob and policy.grad, as an
# importance_sums that went wrong would; the correct re-implementations beside them ("control")
# use the same calls.


def log_ratios(policy: Policy, batch: Batch, anchor) -> list[NDArray[np.float64]]:
    """ℓ_h(θ') − ℓ_h(θ) for the steps of each trajectory (θ the policy's own)."""
    theta = policy.get_params()
    here = policy.log_prob(batch.obs, batch.actions)
    policy.set_params(anchor)
    there = policy.log_prob(batch.obs, batch.actions)
    policy.set_params(theta)
    ratio = there - here
    return [ratio[batch.trajectory(j)] for j in range(batch.n_trajectories)]


def weighted_gradient(policy: Policy, batch: Batch, psi_tilde, at) -> NDArray[np.float64]:
    """(1/B) Σ_h Ψ̃_h ∇ℓ_h(at) over the batch."""
    theta = policy.get_params()
    policy.set_params(at)
    total = policy.grad(batch.obs, batch.actions, psi_tilde)
    policy.set_params(theta)
    return total / batch.n_trajectories


def trajectory_weights(policy, weighed: Weighed, anchor) -> NDArray[np.float64]:
    """ω_j for every step of trajectory j."""
    parts = log_ratios(policy, weighed.batch, anchor)
    return np.concatenate([np.full(len(r), np.exp(r.sum())) for r in parts])


def decision_weights(policy, weighed: Weighed, anchor) -> NDArray[np.float64]:
    """ω_{j,1:h} = exp Σ_{i≤h} [ℓ_i(θ') − ℓ_i(θ)] for every step h."""
    return np.exp(np.concatenate([np.cumsum(r) for r in log_ratios(policy, weighed.batch, anchor)]))


def control_trajectory(policy, weighed: Weighed, anchor, config) -> NDArray[np.float64]:
    """Correct: Ψ̃_h = ω_j (Ψ_h − b_h), at θ'."""
    psi_tilde = trajectory_weights(policy, weighed, anchor) * weighed.weights
    return weighted_gradient(policy, weighed.batch, psi_tilde, anchor)


def control_decision(policy, weighed: Weighed, anchor, config) -> NDArray[np.float64]:
    """Correct: Ψ̃_h = Σ_{i≥h} κ^{i−h} ω_{1:i} u_i − ω_{1:h} b_h (Ψ_h = Σ κ^{i−h} u_i), at θ'."""
    batch = weighed.batch
    u, kappa = reward_terms(batch, config.gamma, config.psi)
    w = decision_weights(policy, weighed, anchor)
    psi_tilde = np.empty(batch.n_steps)
    for j in range(batch.n_trajectories):
        rows = batch.trajectory(j)
        wu, running = w[rows] * u[rows], 0.0
        for h in range(len(wu) - 1, -1, -1):
            running = wu[h] + kappa * running
            psi_tilde[rows.start + h] = running
    psi_tilde -= w * weighed.baseline
    return weighted_gradient(policy, batch, psi_tilde, anchor)


def inverted_ratio(policy, weighed: Weighed, anchor, config) -> NDArray[np.float64]:
    """(a) ω⁻¹ = p(τ | θ)/p(τ | θ') in place of ω."""
    psi_tilde = weighed.weights / trajectory_weights(policy, weighed, anchor)
    return weighted_gradient(policy, weighed.batch, psi_tilde, anchor)


def clipped(policy, weighed: Weighed, anchor, config) -> NDArray[np.float64]:
    """(b) The real estimator with weight_clip=(0.8, 1.2) (either weighting), taken as if
    unbiased."""
    return real_anchor_gradient(
        policy, weighed, anchor, dataclasses.replace(config, weight_clip=(0.8, 1.2))
    )


def self_normalized(policy, weighed: Weighed, anchor, config) -> NDArray[np.float64]:
    """(b) The real estimator with self_normalize=True (ω_j / mean ω), taken as if unbiased."""
    return real_anchor_gradient(
        policy, weighed, anchor, dataclasses.replace(config, self_normalize=True)
    )


def whole_psi(policy, weighed: Weighed, anchor, config) -> NDArray[np.float64]:
    """(c) ω_{1:h} Ψ_h: the per-decision weight on Ψ_h as a whole, though Ψ_h holds the
    rewards of later steps, which need their own ratio."""
    psi_tilde = decision_weights(policy, weighed, anchor) * weighed.weights
    return weighted_gradient(policy, weighed.batch, psi_tilde, anchor)


def wrong_gradient(policy, weighed: Weighed, anchor, config) -> NDArray[np.float64]:
    """(d) ω g(θ; τ): the weight on the gradient at the batch's own θ instead of at θ'."""
    psi_tilde = trajectory_weights(policy, weighed, anchor) * weighed.weights
    return weighted_gradient(policy, weighed.batch, psi_tilde, policy.get_params())


# name: (estimator, weighting, whether it is unbiased)
MUTANTS: dict[str, tuple[AnchorEstimator, str, bool]] = {
    "importance_sums-trajectory": (real_anchor_gradient, "trajectory", True),
    "importance_sums-decision": (real_anchor_gradient, "decision", True),
    "control-trajectory": (control_trajectory, "trajectory", True),
    "control-decision": (control_decision, "decision", True),
    "inverted_ratio": (inverted_ratio, "trajectory", False),
    "clipped-trajectory": (clipped, "trajectory", False),
    "clipped-decision": (clipped, "decision", False),
    "self_normalized": (self_normalized, "trajectory", False),
    "whole_psi": (whole_psi, "decision", False),
    "wrong_gradient": (wrong_gradient, "trajectory", False),
}


def far_case(seed: int, n_states: int, n_actions: int, horizon: int, hidden, baseline) -> Case:
    """A case whose θ_t and θ' lie far apart (v ~ U[−1.5, 1.5]^d, so ω spreads over orders of
    magnitude) with rewards in [−1, 1], γ = 0.9, no termination."""
    rng = np.random.default_rng(seed)
    problem = mdp.random_mdp(rng, n_states, n_actions, horizon, False)
    d = CategoricalMLPPolicy(n_states, n_actions, hidden).num_params
    return Case(
        mdp=problem,
        hidden=hidden,
        gamma=0.9,
        theta=rng.uniform(-1.5, 1.5, d),
        v=rng.uniform(-1.5, 1.5, d),
        alpha=0.5,
        alpha_pair=(0.25, 0.75),
        baseline_weights=rng.uniform(-1, 1, 2 * n_states + 4) if baseline else None,
    )


MUTATION_CASES = {
    "linear": (21, 2, 2, 2, (), False),
    "hidden-baseline": (22, 2, 2, 2, (2,), True),
    # Two states at least: with one, the steps are independent and a later reward is
    # uncorrelated with an earlier score under either θ, so (c)'s misplaced ratios cancel.
    "three-actions": (23, 2, 3, 2, (), True),
}


@functools.cache
def mutation_ratios(mutant: str, case_name: str) -> tuple[float, float]:
    estimator, weighting, _ = MUTANTS[mutant]
    fam = family(far_case(*MUTATION_CASES[case_name]), ("from_start", weighting))  # type: ignore[arg-type]
    return (
        check_anchor_gradient(fam, estimator, pairs=False),
        check_anchor_gradient(fam, estimator, pairs=True),
    )


@pytest.mark.parametrize("case_name", MUTATION_CASES)
@pytest.mark.parametrize("mutant", MUTANTS)
def test_importance_mutants_are_caught(mutant: str, case_name: str) -> None:
    """E[(1/B) Σ ω̃ g̃] against ∇J(θ') over single trajectories and over pairs (B = 2, where
    self-normalization couples the two): the real estimator and the controls pass both; every
    mutant (a)–(d) fails both by more than 1e3 tolerances."""
    _, _, unbiased = MUTANTS[mutant]
    singles, pairs = mutation_ratios(mutant, case_name)
    if unbiased:
        assert singles <= 1.0 and pairs <= 1.0, (singles, pairs)
    else:
        assert min(singles, pairs) > MUTANT_MARGIN, (singles, pairs)


# -- 5 (e): one a per batch --------------------------------------------------------------------


VARIANCE_NODES, VARIANCE_CHECK_NODES = 32, 24


def variance_case() -> Case:
    """One state, two actions of rewards 1 and −1, two steps (4 trajectories), θ and θ + v far
    apart (v ~ U[−2.5, 2.5]^4, |θ + v| ≤ 2.5), so that m(a) = E_{τ~θ(a)}[Δ(θ(a); τ, v)] =
    ∇²J(θ(a))·v changes much along the segment. The quadrature's error estimate is ~2e-15
    here: the strip of analyticity is narrower than in the Hypothesis cases, 32 nodes more
    than make up for it."""
    problem = mdp.FiniteMDP(
        rho=np.ones(1),
        transitions=np.array([[[1.0, 0.0], [1.0, 0.0]]]),  # stay in state 0, never terminate
        rewards=np.array([[1.0, -1.0]]),
        horizon=2,
    )
    rng = np.random.default_rng(4)
    return Case(
        mdp=problem,
        hidden=(),
        gamma=1.0,
        theta=rng.uniform(-1.0, 1.0, 4),
        v=rng.uniform(-2.5, 2.5, 4),
        alpha=0.5,
        alpha_pair=(0.25, 0.75),
        baseline_weights=None,
    )


def batch_moments(case: Case, nodes: int) -> dict[str, NDArray[np.float64] | float]:
    """Exact moments (enumeration + Gauss–Legendre over a) of HAPG's correction:

    - single tuples: mean m̄ = E_{a,τ}[Δ], Var_single = E‖Δ‖² − ‖m̄‖² (trace of the covariance),
      E_a Var_τ(Δ | a) and Var_a m(a) with m(a) = E_τ[Δ | a];
    - the mean of B = 2 tuples with one shared a, from hapg_correction on every pair of
      trajectories at each node: its mean and its variance;
    - the sizes of the second-moment summands, for ROUNDING.
    """
    x, w = np.polynomial.legendre.leggauss(nodes)
    mean, second, within, shared_mean, shared_second = 0.0, 0.0, 0.0, 0.0, 0.0
    m_of_a = []
    psi = [case.weights(b) for b in case.singles]
    for a, weight in zip((x + 1) / 2, w / 2, strict=True):
        p = case.probabilities(case.theta + a * case.v)
        singles = np.array(
            [
                hapg_correction(case.policy, case.with_alpha(j, a), psi[j], case.theta, case.v)
                for j in range(len(case.paths))
            ]
        )
        m = p @ singles
        s = p @ np.sum(singles**2, axis=1)
        m_of_a.append(m)
        mean, second = mean + weight * m, second + weight * s
        within = within + weight * (s - m @ m)
        for i, j in mdp.all_pairs(len(case.paths)):
            batch = Batch.concatenate([case.with_alpha(i, a), case.with_alpha(j, a)])
            c = hapg_correction(
                case.policy, batch, np.concatenate([psi[i], psi[j]]), case.theta, case.v
            )
            shared_mean = shared_mean + weight * p[i] * p[j] * c
            shared_second = shared_second + weight * p[i] * p[j] * float(c @ c)
    between = float(w / 2 @ np.sum((np.array(m_of_a) - mean) ** 2, axis=1))
    return {
        "mean": mean,
        "single": second - mean @ mean,
        "within": within,
        "between": between,
        "shared_mean": shared_mean,
        "shared": shared_second - shared_mean @ shared_mean,
        "size": second,
    }


def test_one_alpha_per_batch_has_a_larger_variance() -> None:
    """(e) One a for the whole batch keeps the expectation (every trajectory is still
    evaluated where it ran), so it is a variance defect. Exactly, for B = 2: with one a_j per
    trajectory the batch mean has Var_single / B; with one shared a it has
    (1/B) E_a Var_τ + Var_a E_τ, larger by (1 − 1/B) Var_a m(a) (variances as traces of the
    covariance). The shared form is computed from hapg_correction on every pair of
    trajectories at one a and checked against that formula; its excess over the per-trajectory
    form is more than 1e3 times the tolerance (QUADRATURE, 32 against 24 nodes, + ROUNDING on
    the second moments' size), and 12% of it here. The same moments give the paper's B = 100:
    the shared a's variance is then (within + B·between)/(within + between) ≈ 13 times."""
    case = variance_case()
    fine, coarse = batch_moments(case, VARIANCE_NODES), batch_moments(case, VARIANCE_CHECK_NODES)

    def tol(key: str) -> float:
        quadrature = float(np.max(np.abs(np.asarray(fine[key]) - np.asarray(coarse[key]))))
        return quadrature + ROUNDING * (1.0 + float(fine["size"]))

    truth = case.gradient(case.theta + case.v) - case.gradient(case.theta)
    for key in ("mean", "shared_mean"):
        assert np.max(np.abs(fine[key] - truth)) <= tol(key), key  # the same expectation
    single, within, between = (float(fine[k]) for k in ("single", "within", "between"))
    assert abs(single - within - between) <= tol("single") + tol("within") + tol("between")
    b = 2
    independent, shared = single / b, float(fine["shared"])
    assert abs(shared - (within / b + between)) <= tol("shared") + tol("within") + tol("between")
    excess_variance = shared - independent
    margin = tol("shared") + tol("single")
    assert excess_variance > MUTANT_MARGIN * margin, (excess_variance, margin)
    assert excess_variance > 0.1 * independent, (excess_variance, independent)
    assert (within + 100 * between) / (within + between) > 10.0


def test_the_samplers_alphas_are_uniform_on_the_unit_interval() -> None:
    """The unbiasedness of the Hessian-aided correction (eq. 15 integrated over a) needs
    a_j ~ U[0, 1]: the Kolmogorov–Smirnov distance of about 2000 of the sampler's a_j to the
    uniform law stays below its critical value at level 1e-3, c(α)/√n with
    c(α) = √(−ln(α/2)/2) ≈ 1.95 (the asymptotic Kolmogorov law; n is large). With the seeds
    fixed, the test is deterministic; a sampler drawing from a skewed or narrowed law (a
    Beta(2, 1), or U[0, 0.9]) lands past 3 and 1.5 times the critical value at this n."""
    policy = GaussianMLPPolicy(4, 1, (8,), seed=0)
    theta = policy.get_params()
    direction = 0.01 * np.random.default_rng(1).standard_normal(policy.num_params)
    with Sampler(CONTINUOUS_CARTPOLE_ID, policy, horizon=100, seed=5, workers=0) as sampler:
        alphas = np.concatenate(
            [sampler.sample(10_000, theta, direction).alphas for _ in range(8)]  # type: ignore[misc]
        )
    n = len(alphas)
    assert n >= 1500, n
    critical = np.sqrt(-np.log(1e-3 / 2) / 2) / np.sqrt(n)

    def ks_distance(values: np.ndarray) -> float:
        x, ranks = np.sort(values), np.arange(1, n + 1)
        return float(max(np.max(ranks / n - x), np.max(x - (ranks - 1) / n)))

    assert ks_distance(alphas) < critical, (ks_distance(alphas), critical)
    # The two mutants, made from the same draws (√a is Beta(2, 1)): far outside.
    assert ks_distance(np.sqrt(alphas)) > 3 * critical
    assert ks_distance(0.9 * alphas) > 1.5 * critical


def test_sampler_draws_one_alpha_per_trajectory() -> None:
    """The sampler behind the Hessian-aided correction gives each trajectory its own a_j:
    on the continuous cart-pole, a batch at θ + a_j v has one alpha per trajectory, all in
    [0, 1] and all distinct, and the next batch draws new ones."""
    policy = GaussianMLPPolicy(4, 1, (8,), seed=0)
    theta = policy.get_params()
    direction = 0.1 * np.random.default_rng(0).standard_normal(policy.num_params)
    with Sampler(CONTINUOUS_CARTPOLE_ID, policy, horizon=100, seed=0, workers=0) as sampler:
        first = sampler.sample(400, theta, direction)
        second = sampler.sample(400, theta, direction)
    for batch in (first, second):
        assert batch.alphas is not None
        assert batch.n_trajectories >= 4
        assert len(batch.alphas) == batch.n_trajectories
        assert np.all((batch.alphas >= 0.0) & (batch.alphas <= 1.0))
        assert len(np.unique(batch.alphas)) == batch.n_trajectories
    assert not set(first.alphas.tolist()) & set(second.alphas.tolist())  # type: ignore[union-attr]
