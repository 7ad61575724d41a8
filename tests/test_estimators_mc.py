"""Monte-Carlo checks of the estimators on a linear-quadratic Gaussian task, where J is exact.

The task: s ∈ R², a ∈ R², horizon H, s₀ ~ N(μ₀, Σ₀), s_{h+1} = A s_h + B a_h + w_h with
w_h ~ N(0, Σ_w), reward r_h = −(s_hᵀ Q s_h + a_hᵀ R a_h), J(θ) = E[Σ_h γ^h r_h]. The policy is
``GaussianMLPPolicy(2, 2, hidden_sizes=())``: a_h = Kᵀ s_h + b + diag(e^λ) ξ_h, with θ = (K row
by row, b, λ) (K is the (in, out) weight matrix of the layout).

Closed form. Given s_h ~ N(m_h, C_h) (exact for h = 0), the action is Gaussian with mean
Kᵀm_h + b and covariance KᵀC_hK + diag(e^{2λ}), and s_{h+1} = (A + BKᵀ) s_h + B b + B e^λ ξ_h + w_h
is Gaussian again:

    m_{h+1} = A m_h + B (Kᵀ m_h + b),
    C_{h+1} = (A + BKᵀ) C_h (A + BKᵀ)ᵀ + B diag(e^{2λ}) Bᵀ + Σ_w,
    E[r_h]  = −(tr(Q C_h) + m_hᵀ Q m_h) − (tr(R C^a_h) + (m^a_h)ᵀ R m^a_h).

So J(θ) is a finite sum of analytic functions of θ, written here so that it also takes a
complex θ: ∇J comes from the complex step and ∇²J·v from Richardson differences of it
(``mdp.complex_step_gradient``, ``mdp.hessian_vector_product``): exact up to rounding, and
to the Richardson bound of ~1e-11 for ∇²J·v, far below the Monte-Carlo error.

Trajectories come from a small numpy simulator that draws the env's noise and, through
``policy.sample``, the actions from one seeded Generator (unclipped, as the sampler keeps them).

Confidence: each mean vector is tested coordinate by coordinate with z = (mean − exact)/(s/√M),
s the sample standard deviation, against the two-sided Bonferroni bound z* for a family-wise
level of 1e-3 over the d coordinates (z* = Φ⁻¹(1 − 1e-3/(2d)) ≈ 3.84 for d = 8): a right
estimator fails with probability at most 1e-3 per test. The samples are sums of products of
Gaussians over H = 5 steps, with all moments finite, and M = 10000, so the normal
approximation of the mean is good (over 40 other seeds of the three Δ and g tests, the largest
|z| was 3.25). The seeds are fixed, so the tests are deterministic. A level says nothing of
power, so each test also states its resolution (the intervals' half-widths against the exact
value) and shows that the defects of docs/correctness.md (found in public implementations), computed on the same batch, fall outside
the interval.
"""

from __future__ import annotations

import itertools
from statistics import NormalDist

import mdp
import numpy as np
import pytest
import reference
from numpy.typing import NDArray
from test_estimators_exact import no_reward_hessian, product_of_means, shared_alpha, sign_flip

from hapg import GaussianMLPPolicy
from hapg.baselines import LinearFeatureBaseline
from hapg.batch import Batch
from hapg.estimators import hapg_correction, policy_gradient
from hapg.returns import PsiKind, discounted_returns

FAMILY_LEVEL = 1e-3

A_DYN = np.array([[0.9, 0.3], [-0.2, 0.8]])
B_DYN = np.array([[0.5, 0.1], [0.0, 0.4]])
NOISE_COV = 0.1**2 * np.eye(2)
MU0 = np.array([1.0, -0.5])
COV0 = np.diag([0.2**2, 0.3**2])
Q_COST = np.diag([1.0, 0.5])
R_COST = 0.1 * np.eye(2)
HORIZON = 5
GAMMA = 0.95
N, M_ACT = 2, 2
# θ = (K (2×2, row by row), b, λ): a moderately good linear controller with std ≈ 0.5.
THETA = np.array([-0.6, 0.2, -0.3, -0.5, 0.1, -0.1, np.log(0.5), np.log(0.6)])
D = len(THETA)


def lq_objective(theta: NDArray) -> NDArray:
    """J(θ) in closed form (the module docstring); complex-safe (plain transposes only)."""
    gain = theta[: N * M_ACT].reshape(N, M_ACT).T  # Kᵀ: action mean = gain @ s + b
    bias = theta[N * M_ACT : N * M_ACT + M_ACT]
    action_var = np.diag(np.exp(2 * theta[-M_ACT:]))
    closed = A_DYN + B_DYN @ gain
    mean, cov = MU0.astype(theta.dtype), COV0.astype(theta.dtype)
    total = 0.0
    for h in range(HORIZON):
        a_mean = gain @ mean + bias
        a_cov = gain @ cov @ gain.T + action_var
        state_cost = np.trace(Q_COST @ cov) + mean @ Q_COST @ mean
        action_cost = np.trace(R_COST @ a_cov) + a_mean @ R_COST @ a_mean
        total = total - GAMMA**h * (state_cost + action_cost)
        mean = A_DYN @ mean + B_DYN @ a_mean
        cov = closed @ cov @ closed.T + B_DYN @ action_var @ B_DYN.T + NOISE_COV
    return total


def exact_gradient(theta: NDArray[np.float64]) -> NDArray[np.float64]:
    return mdp.complex_step_gradient(lq_objective, theta)


def make_policy(theta: NDArray[np.float64]) -> GaussianMLPPolicy:
    policy = GaussianMLPPolicy(N, M_ACT, hidden_sizes=(), seed=0)
    policy.set_params(theta)
    return policy


def simulate(
    policy: GaussianMLPPolicy,
    thetas: NDArray[np.float64],
    rng: np.random.Generator,
    alphas: NDArray[np.float64] | None = None,
) -> Batch:
    """One trajectory per row of ``thetas`` (M, d), trajectory j run with the policy at
    thetas[j]; all rows equal runs them side by side. The policy's θ is restored."""
    count = len(thetas)
    theta_now = policy.get_params()
    chol0, chol_w = np.linalg.cholesky(COV0), np.linalg.cholesky(NOISE_COV)
    obs = np.empty((count, HORIZON, N))
    actions = np.empty((count, HORIZON, M_ACT))
    state = MU0 + rng.standard_normal((count, N)) @ chol0.T
    noise = rng.standard_normal((HORIZON, count, N)) @ chol_w.T
    shared = bool(np.all(thetas == thetas[0]))
    if shared:
        policy.set_params(thetas[0])
    for h in range(HORIZON):
        obs[:, h] = state
        if shared:
            actions[:, h] = policy.sample(state, rng)
        else:
            for j in range(count):
                policy.set_params(thetas[j])
                actions[j, h] = policy.sample(state[j], rng)
        state = state @ A_DYN.T + actions[:, h] @ B_DYN.T + noise[h]
    policy.set_params(theta_now)
    cost = np.einsum("jhi,ik,jhk->jh", obs, Q_COST, obs) + np.einsum(
        "jhi,ik,jhk->jh", actions, R_COST, actions
    )
    return Batch(
        obs=obs.reshape(-1, N),
        actions=actions.reshape(-1, M_ACT),
        rewards=-cost.reshape(-1),
        lengths=np.full(count, HORIZON, dtype=np.int64),
        terminated=np.zeros(count, dtype=bool),
        alphas=alphas,
    )


def single(batch: Batch, j: int) -> Batch:
    rows = batch.trajectory(j)
    return Batch(
        obs=batch.obs[rows],
        actions=batch.actions[rows],
        rewards=batch.rewards[rows],
        lengths=batch.lengths[j : j + 1],
        terminated=batch.terminated[j : j + 1],
        alphas=None if batch.alphas is None else batch.alphas[j : j + 1],
    )


def z_scores(samples: NDArray[np.float64], exact: NDArray[np.float64]) -> NDArray[np.float64]:
    """Per-coordinate (mean − exact) / standard error."""
    count = len(samples)
    return (samples.mean(axis=0) - exact) / (samples.std(axis=0, ddof=1) / np.sqrt(count))


def z_bound(d: int) -> float:
    """Two-sided Bonferroni bound: P(any |z_k| > z*) ≤ FAMILY_LEVEL under the normal limit."""
    return NormalDist().inv_cdf(1.0 - FAMILY_LEVEL / (2 * d))


def fitted_baseline(rng: np.random.Generator) -> LinearFeatureBaseline:
    """A linear feature baseline fitted on an earlier, independent batch (then held fixed)."""
    baseline = LinearFeatureBaseline()
    earlier = simulate(make_policy(THETA), np.tile(THETA, (500, 1)), rng)
    baseline.fit(earlier, discounted_returns(earlier, GAMMA, "from_start"))
    return baseline


def psi(batch: Batch, kind: PsiKind = "from_start", baseline=None) -> NDArray[np.float64]:
    values = discounted_returns(batch, GAMMA, kind)
    return values if baseline is None else values - baseline.predict(batch)


def per_trajectory(estimate, batch: Batch) -> NDArray[np.float64]:
    """estimate(batch of trajectory j alone) for every j, (M, d)."""
    return np.array([estimate(single(batch, j)) for j in range(batch.n_trajectories)])


def test_closed_form_matches_simulation() -> None:
    """The oracle: the simulated discounted return has mean J(θ) (z-test at level 1e-3)."""
    rng = np.random.default_rng(1)
    batch = simulate(make_policy(THETA), np.tile(THETA, (4000, 1)), rng)
    returns = discounted_returns(batch, GAMMA, "from_start")[batch.starts]  # Ψ₀ = Σ γ^h r_h
    assert abs(z_scores(returns[:, None], np.array([lq_objective(THETA)]))[0]) <= z_bound(1)


def test_closed_form_gradient_matches_finite_differences() -> None:
    """The oracle: the complex-step ∇J of the closed form agrees with Richardson central
    differences of it, coordinate by coordinate, within 10 times their error bound."""
    gradient = exact_gradient(THETA)
    for k in range(D):
        fd, bound = reference.richardson(lq_objective, THETA, np.eye(D)[k])
        assert abs(gradient[k] - fd) <= 10 * bound, (k, gradient[k], fd, bound)


def assert_whole_batch_is_the_mean(
    whole: NDArray[np.float64], samples: NDArray[np.float64]
) -> None:
    """The whole-batch call equals the mean of the single-trajectory calls ``samples``.

    Both are the same sum of the batch's row terms (H = 5 rows a trajectory, 5·10⁴ rows in
    all), grouped in two orders, so they differ by rounding alone: at most 5·10⁴·ε ≈ 1.1e-11
    of Σ|row terms| / count for a recursive sum (Higham, Accuracy and Stability of Numerical
    Algorithms, §4.2), and much less for the blocked and pairwise sums used. The tolerance,
    1e-10 of the mean |trajectory term| per coordinate, covers that bound while Σ|row terms| is
    at most 9 times Σ|trajectory terms| (cancellation within 5 rows); measured, over the six
    tests that call this, the difference is below 4e-15 of it. A defect of the batch's
    arithmetic moves it by far more: one trajectory of 10⁴ dropped or counted twice moves the
    mean by about 1e-4 of it.
    """
    scale = np.abs(samples).mean(axis=0)
    difference = np.abs(whole - samples.mean(axis=0))
    assert np.all(difference <= 1e-10 * scale), (difference / scale).max()


def assert_mean_within_bound(
    samples: NDArray[np.float64], exact: NDArray[np.float64], resolution: float
) -> NDArray[np.float64]:
    """Every |z_k| ≤ z*, and the test can see a bias of ``resolution``·‖exact‖∞: its
    half-widths z*·s_k/√M are below that. Returns the standard errors."""
    standard_errors = samples.std(axis=0, ddof=1) / np.sqrt(len(samples))
    z = (samples.mean(axis=0) - exact) / standard_errors
    assert np.all(np.abs(z) <= z_bound(len(exact))), z
    assert np.max(z_bound(len(exact)) * standard_errors) <= resolution * np.max(np.abs(exact))
    return standard_errors


def rejected(value: NDArray[np.float64], exact, standard_errors) -> bool:
    """Some coordinate of ``value`` lies outside the Bonferroni interval around ``exact``."""
    return bool(np.any(np.abs(value - exact) > z_bound(len(exact)) * standard_errors))


@pytest.mark.parametrize(("with_baseline", "resolution"), [(False, 0.25), (True, 0.1)])
def test_policy_gradient_mean_is_the_gradient(with_baseline: bool, resolution: float) -> None:
    """E[g(θ; τ)] = ∇J(θ): the mean over 10000 trajectories is within the Bonferroni bound of
    the exact gradient, with Ψ "from_start", without and with a fitted linear baseline. The
    whole-batch call equals the mean of the single-trajectory calls that give the spread.
    The intervals' half-widths are below 25% (no baseline) and 10% (baseline) of ‖∇J‖∞."""
    rng = np.random.default_rng(2)
    policy = make_policy(THETA)
    baseline = fitted_baseline(rng) if with_baseline else None
    batch = simulate(policy, np.tile(THETA, (10000, 1)), rng)
    samples = per_trajectory(lambda b: policy_gradient(policy, b, psi(b, baseline=baseline)), batch)
    whole = policy_gradient(policy, batch, psi(batch, baseline=baseline))
    assert_whole_batch_is_the_mean(whole, samples)
    assert_mean_within_bound(samples, exact_gradient(THETA), resolution)


def test_hessian_estimator_mean_is_the_hessian_vector_product() -> None:
    """E_τ[Δ(θ; τ, v)] = ∇²J(θ)·v at one θ (every a_j = 1, θ_prev = θ − v), over 10000
    trajectories with a fitted baseline, within the Bonferroni bound. The half-widths are
    below ‖∇²J v‖∞ (33% of it at this seed, 15–78% over 40 other seeds). Power: the cross
    term with the wrong sign, and the Hessian of Σ log π without the rewards, computed on the
    same batch, lie outside the interval."""
    rng = np.random.default_rng(3)
    policy = make_policy(THETA)
    baseline = fitted_baseline(rng)
    v = 0.3 * rng.standard_normal(D)
    count = 10000
    batch = simulate(policy, np.tile(THETA, (count, 1)), rng, alphas=np.ones(count))
    exact, bound = mdp.hessian_vector_product(lq_objective, THETA, v)
    assert np.all(bound < 1e-8)

    weights = psi(batch, baseline=baseline)
    samples = per_trajectory(
        lambda b: hapg_correction(policy, b, psi(b, baseline=baseline), THETA - v, v), batch
    )
    whole = hapg_correction(policy, batch, weights, THETA - v, v)
    assert_whole_batch_is_the_mean(whole, samples)
    standard_errors = assert_mean_within_bound(samples, exact, 1.0)
    for mutant in (sign_flip, no_reward_hessian):
        value = mutant(policy, batch, weights, THETA - v, v)
        assert rejected(value, exact, standard_errors), mutant


def test_correction_mean_is_the_gradient_difference() -> None:
    """E_{a, τ(a)}[Δ(θ(a); τ, v)] = ∇J(θ_t) − ∇J(θ_{t−1}): 10000 tuples, a_j ~ U[0, 1] and
    τ_j run at θ_{t−1} + a_j v, with a fitted baseline, within the Bonferroni bound of the
    exact gradient difference. The half-widths are below its ‖·‖∞ (84% at this seed, 16–68%
    over 40 other seeds: the product c_τ·g_τ is noisy), so the test resolves only gross
    biases; but those are what the defects below produce.

    Power: every defect of docs/correctness.md that the exact tests catch is also outside the
    interval here, computed on the same batch: the wrong sign, the Hessian without rewards,
    the product of batch means and one a for the whole batch (the mutants' values are held
    against the right estimator's interval; the last two are not means of per-trajectory
    terms). At this seed they lie 22, 68, 11 and 29 standard errors out. One shared a is the
    weakest: its bias shrinks when the first a lands near 1/2 (2.5 standard errors at one of
    40 other seeds); the exact tests catch it at any a."""
    rng = np.random.default_rng(4)
    policy = make_policy(THETA)
    baseline = fitted_baseline(rng)
    v = 0.3 * rng.standard_normal(D)
    theta_prev = THETA - v
    count = 10000
    alphas = rng.uniform(size=count)
    batch = simulate(policy, theta_prev + alphas[:, None] * v, rng, alphas=alphas)
    exact = exact_gradient(THETA) - exact_gradient(theta_prev)
    weights = psi(batch, baseline=baseline)
    samples = per_trajectory(
        lambda b: hapg_correction(policy, b, psi(b, baseline=baseline), theta_prev, v), batch
    )
    whole = hapg_correction(policy, batch, weights, theta_prev, v)
    assert_whole_batch_is_the_mean(whole, samples)
    standard_errors = assert_mean_within_bound(samples, exact, 1.0)
    for mutant in (sign_flip, no_reward_hessian, product_of_means, shared_alpha):
        value = mutant(policy, batch, weights, theta_prev, v)
        assert rejected(value, exact, standard_errors), mutant


def recursion_errors(m: int, path: list[NDArray[np.float64]], baseline, rng) -> NDArray:
    """‖g_t − ∇J(θ_t)‖² along ``path`` for g₀ from m trajectories and g_t = g_{t−1} + Δ_t
    with Δ_t from m tuples (a_j, τ_j(a_j)), as Algorithm 1 runs between two full gradients."""
    policy = make_policy(path[0])
    batch = simulate(policy, np.tile(path[0], (m, 1)), rng)
    estimate = policy_gradient(policy, batch, psi(batch, baseline=baseline))
    errors = [estimate - exact_gradient(path[0])]
    for theta_prev, theta in itertools.pairwise(path):
        v = theta - theta_prev
        alphas = rng.uniform(size=m)
        batch = simulate(policy, theta_prev + alphas[:, None] * v, rng, alphas=alphas)
        weights = psi(batch, baseline=baseline)
        estimate = estimate + hapg_correction(policy, batch, weights, theta_prev, v)
        errors.append(estimate - exact_gradient(theta))
    return np.sum(np.array(errors) ** 2, axis=1)


def test_recursion_tracks_the_gradient_better_with_larger_batches() -> None:
    """g_t = g_{t−1} + Δ_t along θ_t = θ₀ + t·η·u (u the exact ascent direction, η = 0.1,
    t = 0…3, a fixed fitted baseline), for |M₀| = |M| = m = 50 and 800, each run R = 8 times
    with fresh samples.

    Reasoning: e_t = g_t − ∇J(θ_t) = (g₀ − ∇J(θ₀)) + Σ_{s≤t} (Δ_s − (∇J(θ_s) − ∇J(θ_{s−1}))),
    a sum of independent zero-mean terms (the tests above and the exact tests prove the
    means), each a mean of m i.i.d. samples, so E‖e_t‖² = (tr C₀ + Σ_s tr C_s)/m: 16 times
    smaller at m = 800. The test asks only for the mean of ‖e_t‖² over the R runs and the 4
    steps to be at least 2 times smaller. Even if all the variance lay in one direction, each
    of the two means would be a scaled χ² with at least R = 8 degrees of freedom, and missing
    the factor 2 would need F(8, 8) > 8, which has probability 4e-3 (at this seed the factor
    is 15). And the estimate stays informative: at m = 800 the root-mean-square error is below
    60% of ‖∇J(θ_t)‖ at every step (6–25% at this seed, at most 43% over 40 other seeds), a
    sanity bound, not a test level."""
    rng = np.random.default_rng(5)
    baseline = fitted_baseline(rng)
    gradient = exact_gradient(THETA)
    path = [THETA + 0.1 * t * gradient / np.linalg.norm(gradient) for t in range(4)]
    small = np.array([recursion_errors(50, path, baseline, rng) for _ in range(8)])
    large = np.array([recursion_errors(800, path, baseline, rng) for _ in range(8)])
    assert large.mean() * 2 < small.mean(), (large.mean(), small.mean())
    norms = np.array([np.sum(exact_gradient(theta) ** 2) for theta in path])
    relative = np.sqrt(large.mean(axis=0) / norms)
    assert np.all(relative < 0.6), relative
