"""The policies' numbers: against numpy, finite differences, and their own algebra.

Tolerances and where they come from:
- numpy agreement: both sides compute the same float64 formula in different orders, with
  tanh's that differ by at most 2 ulp; for nets of at most 3 layers of width 6 and inputs of
  order one the forward error is below ~100·ε·(1 + |ℓ|), so 1e-12·(1 + |ℓ|) leaves a margin of 50.
- finite differences: `reference.richardson` returns an a-posteriori bound on its own error
  (the change between two extrapolations, plus 3ε·|f|/h of rounding); the exact value must lie
  within 10 times that bound.
- algebraic identities (symmetry, linearity): both sides are exact in real arithmetic and
  differ by rounding alone, which for d ≤ 200 parameters is at most about d·ε ≈ 4e-14
  relative to the norms involved; the tests allow 1e-11 relative to those norms.
- composition (``hapg_terms`` against separate calls): both sides are sums of the same row
  terms, grouped differently, so they differ by the rounding of summing n rows and of each
  row's own passes, at most about (n + 100)·ε times the sizes of the terms per coordinate
  (``composition_tolerances``, with ``reference.gradient_magnitude``), on each side. (Taken
  at |∇ℓ| instead of the terms' sizes, a row whose back-propagated terms cancel broke that
  bound: a categorical 4-6-6-3 net's row differed by 395·ε of its own size.)
"""

from __future__ import annotations

import itertools
import pickle

import numpy as np
import pytest
import reference
from hypothesis import given
from hypothesis import strategies as st

import hapg
from hapg import CategoricalMLPPolicy, GaussianMLPPolicy

EPS = np.finfo(float).eps


def split_lengths(rng: np.random.Generator, n: int, max_len: int) -> np.ndarray:
    lengths = []
    while n > 0:
        length = int(rng.integers(1, min(max_len, n) + 1))
        lengths.append(length)
        n -= length
    return np.array(lengths, dtype=np.int64)


class Case:
    """A random policy with θ, a batch, weights, trajectory lengths and two directions."""

    def __init__(self, kind: str, obs_dim: int, out: int, hidden: list[int], n: int, seed: int):
        rng = np.random.default_rng(seed)
        self.kind, self.n = kind, n
        self.sizes = (obs_dim, *hidden, out)
        if kind == "gaussian":
            self.policy = GaussianMLPPolicy(obs_dim, out, hidden, seed=seed)
            self.actions = rng.normal(0.0, 1.5, size=(n, out))
        else:
            self.policy = CategoricalMLPPolicy(obs_dim, out, hidden, seed=seed)
            self.actions = rng.integers(0, out, size=n).astype(np.int64)
        d = self.policy.num_params
        theta = rng.uniform(-0.8, 0.8, size=d)
        self.policy.set_params(theta)
        self.theta = theta
        self.obs = rng.normal(0.0, 1.0, size=(n, obs_dim))
        self.weights = rng.normal(0.0, 2.0, size=n)
        self.lengths = split_lengths(rng, n, 5)
        self.u = rng.normal(size=d)
        self.v = rng.normal(size=d)

    def at(self, theta: np.ndarray):
        """The same policy at another θ."""
        clone = pickle.loads(pickle.dumps(self.policy))
        clone.set_params(theta)
        return clone

    def reference_log_prob(self, theta: np.ndarray) -> np.ndarray:
        if self.kind == "gaussian":
            return reference.gaussian_log_prob(theta, self.sizes, self.obs, self.actions)
        return reference.categorical_log_prob(theta, self.sizes, self.obs, self.actions)


@st.composite
def cases(draw, kinds=("gaussian", "categorical")) -> Case:
    kind = draw(st.sampled_from(kinds))
    obs_dim = draw(st.integers(1, 5))
    out = draw(st.integers(1, 3) if kind == "gaussian" else st.integers(1, 4))
    hidden = draw(st.lists(st.integers(1, 6), max_size=2))
    n = draw(st.integers(1, 12))
    return Case(kind, obs_dim, out, hidden, n, draw(st.integers(0, 2**32 - 1)))


@given(cases())
def test_log_prob_matches_numpy(case: Case) -> None:
    expected = case.reference_log_prob(case.theta)
    got = case.policy.log_prob(case.obs, case.actions)
    np.testing.assert_array_less(np.abs(got - expected), 1e-12 * (1 + np.abs(expected)))


@given(cases())
def test_grad_matches_finite_differences(case: Case) -> None:
    def surrogate(theta: np.ndarray) -> float:
        return float(case.at(theta).log_prob(case.obs, case.actions) @ case.weights)

    grad = case.policy.grad(case.obs, case.actions, case.weights)
    for i in range(case.policy.num_params):
        e = np.zeros_like(case.theta)
        e[i] = 1.0
        fd, bound = reference.richardson(surrogate, case.theta, e)
        assert abs(grad[i] - fd) <= 10 * bound, (i, grad[i], fd, bound)


@given(cases())
def test_hvp_matches_finite_differences_of_grad(case: Case) -> None:
    def grad(theta: np.ndarray) -> np.ndarray:
        return case.at(theta).grad(case.obs, case.actions, case.weights)

    hv = case.policy.hvp(case.obs, case.actions, case.weights, case.v)
    fd, bound = reference.richardson(grad, case.theta, case.v)
    assert np.all(np.abs(hv - fd) <= 10 * bound), np.max(np.abs(hv - fd) - 10 * bound)


@given(cases())
def test_hessian_is_symmetric(case: Case) -> None:
    p, args = case.policy, (case.obs, case.actions, case.weights)
    hu, hv = p.hvp(*args, case.u), p.hvp(*args, case.v)
    scale = np.linalg.norm(case.u) * np.linalg.norm(hv) + np.linalg.norm(case.v) * np.linalg.norm(
        hu
    )
    assert abs(case.u @ hv - case.v @ hu) <= 1e-11 * scale + 1e-300


@given(cases(), st.floats(-3, 3), st.floats(-3, 3))
def test_hvp_is_linear_in_v(case: Case, alpha: float, beta: float) -> None:
    p, args = case.policy, (case.obs, case.actions, case.weights)
    hu, hv = p.hvp(*args, case.u), p.hvp(*args, case.v)
    combined = p.hvp(*args, alpha * case.u + beta * case.v)
    scale = abs(alpha) * np.linalg.norm(hu) + abs(beta) * np.linalg.norm(hv)
    assert np.linalg.norm(combined - (alpha * hu + beta * hv)) <= 1e-11 * scale + 1e-300


def composition(policy, obs, actions, weights, lengths, v):
    """Σ_τ (∇log p(τ)·v) g_τ + Hv from separate calls."""
    total = policy.hvp(obs, actions, weights, v)
    start = 0
    for length in lengths:
        rows = slice(start, start + length)
        c_tau = policy.grad(obs[rows], actions[rows], np.ones(length)) @ v
        g_tau = policy.grad(obs[rows], actions[rows], weights[rows])
        total = total + c_tau * g_tau
        start += length
    return total


def composition_tolerances(policy, obs, actions, weights, lengths, v):
    """Per-coordinate rounding bounds for g = Σ_i w_i ∇ℓ_i and for Δ, from one call per row.

    Each is a sum over rows, computed by hapg_terms and by the separate calls in two
    groupings: a recursive sum of n terms errs by at most (n − 1)·ε·Σ|terms| (Higham, Accuracy
    and Stability of Numerical Algorithms, §4.2), and each row's own value, a few dozen
    operations through at most 3 layers of width 6, errs by at most about 100·ε times G_i, the
    sizes of the terms it is made of (``reference.gradient_magnitude``: |∇ℓ_i| itself would
    miss a row whose terms cancel). So each side is within (n + 100)·ε·S of the exact sum:
    S_g = Σ_i |w_i| G_i, and S_Δ = Σ_i |w_i ∇²ℓ_i v| + Σ_τ (Σ_{i∈τ} G_i·|v|)(Σ_{i∈τ} |w_i| G_i).
    The Hessian rows' own part, |w_i ∇²ℓ_i v|, is taken at its value: a row whose Hessian
    terms cancel is not modelled. The two sides may differ by twice that.
    """
    n = len(weights)
    theta = policy.get_params()
    gaussian = isinstance(policy, GaussianMLPPolicy)
    kind = "gaussian" if gaussian else "categorical"
    out = policy.act_dim if gaussian else policy.n_actions
    sizes = (policy.obs_dim, *policy.hidden_sizes, out)
    magnitude = reference.gradient_magnitude(theta, sizes, obs, actions, kind)
    weighted = np.abs(weights)[:, None] * magnitude
    hessian_rows = [
        policy.hvp(obs[i : i + 1], actions[i : i + 1], weights[i : i + 1], v) for i in range(n)
    ]
    delta_scale = np.abs(np.array(hessian_rows)).sum(axis=0)
    start = 0
    for length in lengths:
        part = slice(start, start + length)
        delta_scale += (magnitude[part] @ np.abs(v)).sum() * weighted[part].sum(axis=0)
        start += length
    factor = 2 * (n + 100) * EPS
    return factor * weighted.sum(axis=0), factor * delta_scale


@given(cases())
def test_hapg_terms_equal_per_trajectory_composition(case: Case) -> None:
    """delta = Σ_τ (∇log p(τ)·v) g_τ + Σ_h w_h ∇²ℓ_h v, each piece from a separate call."""
    p, args = case.policy, (case.obs, case.actions, case.weights, case.lengths, case.v)
    g, delta = p.hapg_terms(*args)
    expected_g = p.grad(case.obs, case.actions, case.weights)
    expected = composition(p, *args)
    g_tol, delta_tol = composition_tolerances(p, *args)
    assert np.all(np.abs(g - expected_g) <= g_tol)
    assert np.all(np.abs(delta - expected) <= delta_tol)


CHUNK = hapg._core.CHUNK


@pytest.mark.parametrize(
    "lengths",
    [
        [3 * CHUNK + 7],  # one trajectory across every chunk
        [1] * (2 * CHUNK + 3),  # one-step trajectories
        [CHUNK, CHUNK, CHUNK + 1],  # borders on chunk borders
        [CHUNK - 1, 2, CHUNK - 1, 5],  # trajectories that cross one border each
        [5, 2 * CHUNK + 9, 3],  # a long one between short ones
        # More chunks than the core keeps partial sums for (16), so that groups hold several
        # chunks and trajectories start and end inside a group, cross groups, or span them.
        [40 * CHUNK + 3],
        [700, 1, 900, 3 * CHUNK, 1500, 3, CHUNK * 5],
        [*[CHUNK // 3] * 70, 2 * CHUNK + 1],
    ],
    ids=[
        "one-long",
        "all-short",
        "aligned",
        "crossing",
        "mixed",
        "groups-one",
        "groups-mixed",
        "groups-short",
    ],
)
@pytest.mark.parametrize("kind", ["gaussian", "categorical"])
def test_hapg_terms_on_batches_of_several_chunks(lengths: list[int], kind: str) -> None:
    n = sum(lengths)
    case = Case(kind, 4, 3, [6], n, seed=n)
    lengths_array = np.array(lengths, dtype=np.int64)
    args = (case.obs, case.actions, case.weights, lengths_array, case.v)
    g, delta = case.policy.hapg_terms(*args)
    expected = composition(case.policy, *args)
    expected_g = case.policy.grad(case.obs, case.actions, case.weights)
    g_tol, delta_tol = composition_tolerances(case.policy, *args)
    assert np.all(np.abs(g - expected_g) <= g_tol), np.max(np.abs(g - expected_g) / g_tol)
    assert np.all(np.abs(delta - expected) <= delta_tol), np.max(
        np.abs(delta - expected) / delta_tol
    )


def correction_loop(case: Case, theta_prev, v, alphas, lengths):
    """Σ_τ Δ(θ_prev + a_τ v; τ, v) from one hapg_terms call per trajectory, and Σ_τ |Δ_τ|."""
    total, magnitude = np.zeros(len(v)), np.zeros(len(v))
    start = 0
    for alpha, length in zip(alphas, lengths, strict=True):
        rows = slice(start, start + length)
        policy = case.at(theta_prev + alpha * v)
        _, delta = policy.hapg_terms(
            case.obs[rows], case.actions[rows], case.weights[rows], np.array([length]), v
        )
        total += delta
        magnitude += np.abs(delta)
        start += length
    return total, magnitude


def check_correction(case: Case, lengths: np.ndarray, seed: int) -> None:
    rng = np.random.default_rng(seed)
    alphas = rng.uniform(0.0, 1.0, size=len(lengths))
    theta_prev = case.theta - 0.1 * case.v
    before = case.policy.get_params()
    result = case.policy.hapg_correction(
        case.obs, case.actions, case.weights, lengths, theta_prev, case.v, alphas
    )
    assert case.policy.get_params().tobytes() == before.tobytes()  # its own θ is not used
    expected, magnitude = correction_loop(case, theta_prev, case.v, alphas, lengths)
    # Each trajectory's Δ is computed from the same bits as by the loop (θ(a) is formed the
    # same way, and a one-trajectory hapg_terms call is the same computation), so the two
    # differ only in the order of the additions over trajectories: a sum of n terms in any
    # order is within (n − 1)·ε·Σ|terms| of the exact one (Higham, §4.2), hence 2n·ε between
    # two orders.
    bound = 2 * len(lengths) * EPS * magnitude
    assert np.all(np.abs(result - expected) <= bound), np.max(np.abs(result - expected) - bound)


@given(cases(), st.integers(0, 2**32 - 1))
def test_hapg_correction_evaluates_each_trajectory_at_its_own_theta(case: Case, seed: int) -> None:
    check_correction(case, case.lengths, seed)


@pytest.mark.parametrize(
    "lengths",
    [[5, 2 * CHUNK + 9, 3], [*[CHUNK // 3] * 70, 2 * CHUNK + 1], [1] * 40],
    ids=["long-between-short", "more-trajectories-than-groups", "one-step"],
)
def test_hapg_correction_on_long_and_many_trajectories(lengths: list[int]) -> None:
    n = sum(lengths)
    check_correction(Case("gaussian", 4, 3, [6], n, seed=n), np.array(lengths), seed=n)


def test_hapg_correction_does_not_depend_on_thread_count() -> None:
    case = Case("gaussian", 6, 3, [16, 8], 3 * CHUNK + 5, seed=7)
    lengths = split_lengths(np.random.default_rng(1), case.n, 20)  # more than 16 groups' worth
    alphas = np.random.default_rng(2).uniform(size=len(lengths))
    args = (case.obs, case.actions, case.weights, lengths, case.theta, case.v, alphas)
    before = hapg.num_threads()
    try:
        hapg.set_num_threads(1)
        one = case.policy.hapg_correction(*args)
        hapg.set_num_threads(2)
        two = case.policy.hapg_correction(*args)
    finally:
        hapg.set_num_threads(before)
    assert one.tobytes() == two.tobytes()


@given(cases(kinds=("categorical",)))
def test_categorical_probabilities_sum_to_one(case: Case) -> None:
    probs = case.policy.probs(case.obs)
    assert np.all(probs >= 0)
    np.testing.assert_array_less(np.abs(probs.sum(axis=1) - 1), 4 * probs.shape[1] * EPS)
    np.testing.assert_allclose(
        np.log(probs[np.arange(case.n), case.actions]),
        case.policy.log_prob(case.obs, case.actions),
        rtol=1e-12,
        atol=1e-12,
    )


def test_results_do_not_depend_on_thread_count() -> None:
    case = Case("gaussian", 6, 3, [16, 8], 3 * hapg._core.CHUNK + 5, seed=7)
    case.lengths = split_lengths(np.random.default_rng(1), case.n, 200)
    args = (case.obs, case.actions, case.weights, case.lengths, case.v)
    before = hapg.num_threads()
    try:
        hapg.set_num_threads(1)
        one = case.policy.hapg_terms(*args)
        hapg.set_num_threads(2)
        two = case.policy.hapg_terms(*args)
    finally:
        hapg.set_num_threads(before)
    for a, b in zip(one, two, strict=True):
        assert a.tobytes() == b.tobytes()


def test_sampling_shapes_and_reproducibility() -> None:
    obs = np.random.default_rng(0).normal(size=(4, 5))
    gauss = GaussianMLPPolicy(5, 2, (8,), init_std=0.5, seed=3)
    assert gauss.mode(obs).shape == (4, 2) and gauss.mode(obs[0]).shape == (2,)
    np.testing.assert_allclose(gauss.mode(obs[0]), gauss.mode(obs)[0], rtol=1e-13, atol=1e-15)
    assert gauss.sample(obs, np.random.default_rng(1)).shape == (4, 2)
    assert gauss.sample(obs[0], np.random.default_rng(1)).shape == (2,)
    a, b = (gauss.sample(obs, np.random.default_rng(11)) for _ in range(2))
    assert np.array_equal(a, b)
    rng = np.random.default_rng(11)
    assert not np.array_equal(gauss.sample(obs, rng), gauss.sample(obs, rng))
    cat = CategoricalMLPPolicy(5, 3, (8,), seed=3)
    assert isinstance(cat.mode(obs[0]), int) and cat.mode(obs).dtype == np.int64
    assert isinstance(cat.sample(obs[0], np.random.default_rng(0)), int)
    np.testing.assert_allclose(cat.probs(obs[0]), cat.probs(obs)[0], rtol=1e-13, atol=1e-16)
    assert np.array_equal(
        cat.sample(obs, np.random.default_rng(2)), cat.sample(obs, np.random.default_rng(2))
    )


@pytest.mark.parametrize(
    "width", [1, 2, 5, 7, 8, 9, 17, 25, 50, 63, 64, 65, 100, 127, 128, 129, 200]
)
def test_one_observation_matches_the_reference(width: int) -> None:
    """One observation takes its own product kernels (blocks of rows, ragged ends, padded
    blocks); they agree with numpy to rounding (1e-12 relative, as for log_prob above)."""
    rng = np.random.default_rng(width)
    for obs_dim, hidden, act_dim in [(37, (), width), (19, (width,), 3)]:
        policy = GaussianMLPPolicy(obs_dim, act_dim, hidden, seed=width)
        obs = rng.normal(size=obs_dim)
        expected = reference.mlp(policy.get_params(), (obs_dim, *hidden, act_dim), obs[None])[0]
        np.testing.assert_allclose(policy.mode(obs), expected, rtol=1e-12, atol=1e-12)


def test_gaussian_samples_have_the_policy_distribution() -> None:
    """Standardized samples (a − μ)/σ have mean 0, variance 1 and no correlation.

    With n = 40000 draws the sample mean has standard deviation 1/√n, the sample variance
    √(2/n) and the sample correlation 1/√n; each check allows 5 of those (a false failure has
    probability about 6e-7 per check), and a fixed seed makes the test repeatable.
    """
    n, k = 40_000, 3
    policy = GaussianMLPPolicy(4, k, (6,), init_std=0.3, seed=1)
    obs = np.repeat(np.random.default_rng(0).normal(size=(1, 4)), n, axis=0)
    z = (policy.sample(obs, np.random.default_rng(123)) - policy.mode(obs)) / 0.3
    assert np.all(np.abs(z.mean(axis=0)) < 5 / np.sqrt(n))
    assert np.all(np.abs(z.var(axis=0) - 1) < 5 * np.sqrt(2 / n))
    corr = np.corrcoef(z.T)[np.triu_indices(k, 1)]
    assert np.all(np.abs(corr) < 5 / np.sqrt(n))


def test_categorical_samples_have_the_policy_distribution() -> None:
    """Each action's frequency is within 5 binomial standard deviations of its probability."""
    n = 20_000
    cat = CategoricalMLPPolicy(5, 3, (8,), seed=3)
    obs = np.repeat(np.random.default_rng(0).normal(size=(1, 5)), n, axis=0)
    freq = np.bincount(cat.sample(obs, np.random.default_rng(5)), minlength=3) / n
    p = cat.probs(obs[:1])[0]
    assert np.all(np.abs(freq - p) <= 5 * np.sqrt(p * (1 - p) / n) + 1e-12)


def test_initialization_follows_the_documented_layout() -> None:
    policy = GaussianMLPPolicy(4, 2, (3,), init_std=0.7, seed=0)
    layers, log_std = reference.unpack(policy.get_params(), (4, 3, 2))
    np.testing.assert_allclose(log_std, np.log(0.7))
    for (w, b), bound in zip(layers, [np.sqrt(6 / 7), np.sqrt(6 / 5)], strict=True):
        assert np.all(b == 0) and np.all(np.abs(w) <= bound)
    assert GaussianMLPPolicy(4, 2, (), seed=0).num_params == 4 * 2 + 2 + 2
    same = GaussianMLPPolicy(4, 2, (3,), init_std=0.7, seed=0).get_params()
    assert np.array_equal(policy.get_params(), same)


@given(
    cases(),
    st.floats(0.0, 1.0),
    st.integers(0, 2**32 - 1),
    st.floats(-300, 300),
)
def test_set_params_along_has_the_bits_of_numpy(case: Case, alpha: float, seed: int, scale: float):
    # The sampler's per-episode θ + a·v, one pass in the core, against numpy's two operations
    # (rounded product, rounded sum): equal bits, at every magnitude the entries may have.
    rng = np.random.default_rng(seed)
    d = case.policy.num_params
    theta = rng.normal(size=d) * 2.0 ** rng.integers(-60, 60, size=d)
    direction = rng.normal(size=d) * 2.0 ** (scale / 10)
    case.policy.set_params_along(theta, direction, alpha)
    along = case.policy.get_params()
    case.policy.set_params(theta + alpha * direction)
    assert along.tobytes() == case.policy.get_params().tobytes()


def test_a_refused_set_params_along_leaves_theta_as_it_was() -> None:
    policy = GaussianMLPPolicy(3, 2, (4,), seed=1)
    before = policy.get_params()
    d = policy.num_params
    for call, message in [
        (lambda: policy.set_params_along(np.zeros(d), np.zeros(d - 1), 0.5), "direction: expected shape"),
        (lambda: policy.set_params_along(np.zeros((d, 1)), np.zeros(d), 0.5), "theta: expected shape"),
        (lambda: policy.set_params_along(np.zeros(d), np.full(d, 1e308), 1e10), r"theta \+ alpha \* direction: entries must be finite"),
        (lambda: policy.set_params_along(np.zeros(d), np.ones(d), np.nan), r"theta \+ alpha \* direction: entries must be finite"),
    ]:  # fmt: skip
        with pytest.raises(ValueError, match=message):
            call()
        assert policy.get_params().tobytes() == before.tobytes()
    policy.set_params_along(before, np.ones(d), 0.25)  # and a good call after them works
    assert np.array_equal(policy.get_params(), before + 0.25)


def test_pickle_round_trip() -> None:
    policy = CategoricalMLPPolicy(3, 4, (5,), seed=2)
    clone = pickle.loads(pickle.dumps(policy))
    assert np.array_equal(clone.get_params(), policy.get_params())
    assert clone.n_actions == 4 and clone.hidden_sizes == (5,)


GAUSS = GaussianMLPPolicy(3, 2, (4,), seed=0)
CAT = CategoricalMLPPolicy(3, 4, (4,), seed=0)
OBS = np.zeros((2, 3))
ACT = np.zeros((2, 2))
W = np.ones(2)
V = np.zeros(GAUSS.num_params)
LENGTHS = np.array([2], dtype=np.int64)
LEN = np.array([2], dtype=np.int64)


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (
            lambda: GAUSS.log_prob(OBS.astype(np.float32), ACT),
            "obs: expected a numpy array of dtype float64",
        ),
        (
            lambda: GAUSS.log_prob(np.zeros((2, 4)), ACT),
            r"obs: expected shape \(N, 3\), got \(2, 4\)",
        ),
        (lambda: GAUSS.log_prob(np.zeros(3), ACT), r"obs: expected shape \(N, 3\), got \(3,\)"),
        (lambda: GAUSS.log_prob(OBS, np.zeros((3, 2))), r"actions: expected shape \(2, 2\)"),
        (lambda: GAUSS.log_prob(np.full((2, 3), np.nan), ACT), "obs: entries must be finite"),
        (lambda: GAUSS.log_prob(OBS, np.full((2, 2), np.inf)), "actions: entries must be finite"),
        (lambda: GAUSS.grad(OBS, ACT, np.ones(3)), r"weights: expected shape \(2,\)"),
        (lambda: GAUSS.grad(OBS, ACT, np.array([1.0, np.nan])), "weights: entries must be finite"),
        (lambda: GAUSS.hvp(OBS, ACT, W, V[:-1]), "v: expected shape"),
        (
            lambda: GAUSS.hapg_terms(OBS, ACT, W, np.array([3], dtype=np.int64), V),
            "lengths: they add up to 3",
        ),
        (
            lambda: GAUSS.hapg_terms(OBS, ACT, W, np.array([2, 0], dtype=np.int64), V),
            "lengths: entry 1 is 0",
        ),
        (
            lambda: GAUSS.hapg_terms(OBS, ACT, W, np.array([2.0]), V),
            "lengths: expected a numpy array of dtype int64",
        ),
        (
            lambda: GAUSS.hapg_correction(OBS, ACT, W, LENGTHS, V, V, np.array([0.5, 0.5])),
            r"alphas: expected shape \(1,\) \(one per trajectory\), got \(2,\)",
        ),
        (
            lambda: GAUSS.hapg_correction(OBS, ACT, W, LENGTHS, V, V, np.array([np.nan])),
            "alphas: entries must be finite",
        ),
        (
            lambda: GAUSS.hapg_correction(OBS, ACT, W, LENGTHS, V[:-1], V, np.array([0.5])),
            "theta_prev: expected shape",
        ),
        (
            lambda: GAUSS.hapg_correction(OBS, ACT, W, LENGTHS, V, V + 1e10, np.array([1e300])),
            r"theta_prev \+ alpha \* v: entries must be finite",
        ),
        (lambda: GAUSS.set_params(V[:-1]), "theta: expected shape"),
        (
            lambda: GAUSS.set_params(np.full(GAUSS.num_params, np.nan)),
            "theta: entries must be finite",
        ),
        (lambda: GAUSS.sample(np.zeros(4), np.random.default_rng()), "obs: expected shape"),
        (lambda: GAUSS.sample(np.zeros(3), 42), "rng: expected a numpy.random.Generator"),
        (lambda: CAT.sample(np.zeros(3), np.random), "rng: expected a numpy.random.Generator"),
        (
            lambda: CAT.log_prob(OBS, np.array([0, 4])),
            "actions: entry 1 is 4, expected an action in 0..4",
        ),
        (
            lambda: CAT.log_prob(OBS, np.array([0.0, 1.0])),
            "actions: expected a numpy array of dtype int64",
        ),
        (lambda: CAT.log_prob(OBS, np.array([-1, 0])), "actions: entry 0 is -1"),
        (lambda: GaussianMLPPolicy(3, 2, (0,)), "hidden_sizes: expected a positive integer, got 0"),
        (
            lambda: GaussianMLPPolicy(3, 2, init_std=0.0),
            "init_std: expected a positive finite number",
        ),
        (lambda: GaussianMLPPolicy(0, 2), "obs_dim: expected a positive integer, got 0"),
        (lambda: GaussianMLPPolicy(3, -2), "act_dim: expected a positive integer, got -2"),
        (lambda: CategoricalMLPPolicy(3, 2.0), "n_actions: expected a positive integer"),
        (lambda: GaussianMLPPolicy(3, 2, (-1,)), "hidden_sizes: expected a positive integer"),
        (lambda: GaussianMLPPolicy(3, 2, init_std=np.ones(2)), "init_std: expected a positive"),
        (lambda: GAUSS.stepper(np.random.default_rng(0), -np.ones(2), np.ones(2), -1), "capacity"),
        (lambda: GaussianMLPPolicy(3, 2, (2**40,)), "too large"),
        (lambda: GaussianMLPPolicy(3, 2, (4096, 4096)), r"too large \(at most 16777216"),
        (lambda: GaussianMLPPolicy(3, 2, "64"), "hidden_sizes: expected a sequence of integers"),
        (lambda: GaussianMLPPolicy(3, 2, (2.7,)), "hidden_sizes: expected a positive integer"),
        (lambda: hapg.set_num_threads(2**40), "threads: expected a count from 1 to 1024"),
        (
            lambda: GAUSS.stepper(np.random.default_rng(0), np.ones(2), -np.ones(2)),
            "low, high: expected low <= high with neither NaN, got 1 and -1 in entry 0",
        ),
        (
            lambda: GAUSS.stepper(np.random.default_rng(0), np.array([-1, np.nan]), np.ones(2)),
            "low, high: expected low <= high with neither NaN, got NaN and 1 in entry 1",
        ),
        (lambda: GAUSS.log_prob(np.zeros((2, 3, 1)), ACT), r"obs: expected shape \(N, 3\)"),
        (lambda: GAUSS.log_prob(np.float64(1.0), ACT), r"obs: expected shape \(N, 3\), got \(\)"),
    ],
)
def test_bad_input_raises_a_value_error_naming_it(call, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        call()


def test_a_categorical_log_prob_keeps_its_precision_at_large_logits() -> None:
    # Four equal logits of 1e17: ℓ = −ln 4. Written as o_a − (max + ln Σ) it came out 0 (ln 4
    # is below half an ulp of 1e17); the core forms (o_a − max) − ln Σ, exact here.
    policy = CategoricalMLPPolicy(3, 4, (), seed=0)
    policy.set_params(np.concatenate([np.zeros(12), np.full(4, 1e17)]))
    obs = np.ones((2, 3))
    np.testing.assert_allclose(policy.log_prob(obs, np.array([0, 3])), -np.log(4.0), rtol=1e-15)


def test_empty_batches_give_zeros() -> None:
    policy = GaussianMLPPolicy(3, 2, (4,), seed=0)
    obs, actions, weights = np.zeros((0, 3)), np.zeros((0, 2)), np.zeros(0)
    assert policy.log_prob(obs, actions).shape == (0,)
    assert np.all(policy.grad(obs, actions, weights) == 0)
    v = np.ones(policy.num_params)
    g, delta = policy.hapg_terms(obs, actions, weights, np.zeros(0, dtype=np.int64), v)
    assert np.all(g == 0) and np.all(delta == 0)


def test_non_contiguous_inputs_are_read_in_logical_order() -> None:
    case = Case("gaussian", 4, 3, [5], 9, seed=4)
    args = (case.obs, case.actions, case.weights, case.lengths, case.v)
    expected = case.policy.hapg_terms(*args)
    fortran = [np.asfortranarray(a) for a in args]
    strided = [np.repeat(a, 2, axis=0)[::2] for a in args]
    for variant in (fortran, strided):
        for a, b in zip(case.policy.hapg_terms(*variant), expected, strict=True):
            assert np.array_equal(a, b)


def test_previous_parameters_survive_a_rejected_update() -> None:
    policy = GaussianMLPPolicy(3, 2, (4,), seed=0)
    before = policy.get_params()
    with pytest.raises(ValueError):
        policy.set_params(np.full(policy.num_params, np.inf))
    assert np.array_equal(policy.get_params(), before)


def test_the_stepper_draws_as_sample_does_keeps_the_steps_and_clips():
    policy = GaussianMLPPolicy(3, 2, (5,), init_std=3.0, seed=1)
    observations = np.random.default_rng(7).standard_normal((6, 3))
    low, high = np.array([-1.0, -0.5]), np.array([1.0, 0.5])
    reference, rng = np.random.default_rng(3), np.random.default_rng(3)
    stepper = policy.stepper(rng, low, high, capacity=2)  # grows past its capacity
    expected = []
    for row, obs in enumerate(observations):
        if row == 3:  # θ as it is at the step, as the sampler's direction runs need
            policy.set_params(policy.get_params() + 0.1)
        want = policy.sample(obs, reference)
        clipped = stepper.step(obs)
        np.testing.assert_array_equal(clipped, np.minimum(np.maximum(want, low), high))
        expected.append(want)
    assert len(stepper) == 6
    kept_obs, kept_actions = stepper.take()
    np.testing.assert_array_equal(kept_obs, observations)
    np.testing.assert_array_equal(kept_actions, np.array(expected))  # unclipped, to the bit
    assert len(stepper) == 0 and stepper.take()[0].shape == (0, 3)
    # A float32 observation (an env of float32 observations) is kept as float64.
    stepper.step(observations[0].astype(np.float32))
    kept = stepper.take()[0]
    assert kept.dtype == np.float64
    np.testing.assert_array_equal(kept[0], observations[0].astype(np.float32))


def test_the_stepper_rejects_bad_arguments_and_keeps_nothing_for_them():
    policy = GaussianMLPPolicy(3, 2, (), seed=0)
    rng, low, high = np.random.default_rng(0), -np.ones(2), np.ones(2)
    with pytest.raises(ValueError, match="low: expected shape"):
        policy.stepper(rng, -np.ones(3), high)
    with pytest.raises(ValueError, match="high: expected a numpy array of dtype float64"):
        policy.stepper(rng, low, [1.0, 1.0])
    with pytest.raises(ValueError, match="rng"):
        policy.stepper(0, low, high)
    with pytest.raises(MemoryError, match="capacity: no memory for"):
        policy.stepper(rng, low, high, capacity=2**62)
    stepper = policy.stepper(rng, low, high)
    with pytest.raises(ValueError, match="obs: expected one observation"):
        stepper.step(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="obs: entries must be finite"):
        stepper.step(np.array([0.0, np.nan, 0.0]))
    assert len(stepper) == 0


def test_the_stepper_steps_from_another_thread_as_from_its_own():
    # It used to belong to the thread that made it, and another thread's call was a Rust
    # panic. Its generator is drawn under numpy's own lock, so any thread may step it.
    import threading

    policy = GaussianMLPPolicy(3, 2, (4,), seed=0)
    obs = np.array([0.1, 0.2, 0.3])
    stepper = policy.stepper(np.random.default_rng(5), -np.ones(2), np.ones(2))
    reference = np.random.default_rng(5)
    actions = []
    thread = threading.Thread(target=lambda: actions.append(stepper.step(obs)))
    thread.start()
    thread.join()
    np.testing.assert_array_equal(actions[0], np.clip(policy.sample(obs, reference), -1, 1))
    assert len(stepper) == 1


def test_the_stepper_keeps_the_generator_alive_and_shares_its_lock():
    policy = GaussianMLPPolicy(3, 2, (4,), seed=0)
    obs = np.array([0.1, 0.2, 0.3])
    rng, reference = np.random.default_rng(11), np.random.default_rng(11)
    stepper = policy.stepper(rng, -np.ones(2), np.ones(2))
    del rng
    import gc

    gc.collect()
    want = np.clip(policy.sample(obs, reference), -1, 1)
    np.testing.assert_array_equal(stepper.step(obs), want)
    # A non-contiguous observation draws as its contiguous copy does.
    wide = np.zeros(6)
    wide[::2] = obs
    np.testing.assert_array_equal(
        stepper.step(wide[::2]), np.clip(policy.sample(obs, reference), -1, 1)
    )


class ScriptedEnvStep:
    """An env's ``step`` that returns given observations and rewards and records each action
    it was given; it ends the episode at step ``end`` by ``terminated`` or ``truncated``."""

    def __init__(self, observations, rewards, end=None, by="terminated"):
        self.observations, self.rewards, self.end, self.by = observations, rewards, end, by
        self.actions = []
        self.action_types = []

    def __call__(self, action):
        h = len(self.actions)
        self.actions.append(np.copy(action))
        self.action_types.append(type(action))
        ended = h == self.end
        flags = (ended, False) if self.by == "terminated" else (False, np.bool_(ended))
        return self.observations[h + 1], self.rewards[h], *flags, {}


def test_an_episode_steps_the_env_as_the_python_loop_does():
    # The episode loop in the core against the loop it replaced, step for step: the same
    # draws from the same generator, the env given the clipped action, the unclipped one
    # kept, and every reward type an env may return (float, numpy scalars, int) as float64.
    policy = GaussianMLPPolicy(3, 2, (5,), init_std=3.0, seed=1)
    observations = np.random.default_rng(7).standard_normal((8, 3))
    rewards = [1.5, np.float32(0.25), np.float64(-2.0), 3, 0.5, 0.125, 7.0]
    low, high = np.array([-1.0, -0.5]), np.array([1.0, 0.5])
    for end, by, horizon in ((4, "terminated", 7), (2, "truncated", 7), (None, "", 6)):
        reference, rng = np.random.default_rng(3), np.random.default_rng(3)
        env_step = ScriptedEnvStep(observations, rewards, end, by)
        stepper = policy.stepper(rng, low, high)
        got_rewards, terminated, env_seconds = stepper.episode(env_step, observations[0], horizon)
        length = horizon if end is None else end + 1
        want = np.array([policy.sample(o, reference) for o in observations[:length]])
        np.testing.assert_array_equal(np.array(env_step.actions), np.clip(want, low, high))
        kept_obs, kept_actions = stepper.take()
        np.testing.assert_array_equal(kept_obs, observations[:length])
        np.testing.assert_array_equal(kept_actions, want)  # unclipped, to the bit
        assert got_rewards.dtype == np.float64
        np.testing.assert_array_equal(got_rewards, np.array(rewards[:length], dtype=np.float64))
        assert terminated is (by == "terminated")
        assert 0.0 <= env_seconds < 1.0


def test_the_categorical_stepper_draws_as_sample_does_and_keeps_the_steps():
    policy = CategoricalMLPPolicy(3, 4, (5,), seed=1)
    observations = np.random.default_rng(7).standard_normal((40, 3))
    reference, rng = np.random.default_rng(3), np.random.default_rng(3)
    stepper = policy.stepper(rng, capacity=2)  # grows past its capacity
    expected = []
    for row, obs in enumerate(observations):
        if row == 20:  # θ as it is at the step
            policy.set_params(policy.get_params() + 0.5)
        want = policy.sample(obs, reference)
        got = stepper.step(obs)
        assert type(got) is int and got == want
        expected.append(want)
    assert len(set(expected)) > 1  # the draws are not all one action
    assert len(stepper) == 40
    kept_obs, kept_actions = stepper.take()
    np.testing.assert_array_equal(kept_obs, observations)
    assert kept_actions.dtype == np.int64
    np.testing.assert_array_equal(kept_actions, np.array(expected))
    assert len(stepper) == 0 and stepper.take()[0].shape == (0, 3)
    stepper.step(observations[0].astype(np.float32))  # kept as float64
    kept = stepper.take()[0]
    assert kept.dtype == np.float64
    np.testing.assert_array_equal(kept[0], observations[0].astype(np.float32))


def test_the_categorical_stepper_rejects_bad_arguments_and_keeps_nothing_for_them():
    policy = CategoricalMLPPolicy(3, 2, (), seed=0)
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="rng"):
        policy.stepper(0)
    with pytest.raises(ValueError, match="capacity"):
        policy.stepper(rng, -1)
    with pytest.raises(MemoryError, match="capacity: no memory for"):
        policy.stepper(rng, capacity=2**62)
    stepper = policy.stepper(rng)
    with pytest.raises(ValueError, match="obs: expected one observation"):
        stepper.step(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="obs: entries must be finite"):
        stepper.step(np.array([0.0, np.nan, 0.0]))
    assert len(stepper) == 0


@pytest.mark.parametrize("discrete", [False, True])
def test_a_stepper_keeps_float32_observations_as_their_float64_widening(discrete):
    # Widened in the core, contiguous or not, and drawn from as the float64 copy is.
    policy = CategoricalMLPPolicy(3, 2, (4,), seed=0) if discrete else GaussianMLPPolicy(3, 2, (4,))
    args = () if discrete else (-np.ones(2), np.ones(2))
    obs32 = np.array([0.1, -2.5, 3.0e-8], dtype=np.float32)
    wide = np.zeros(6, dtype=np.float32)
    wide[::2] = obs32
    stepper = policy.stepper(np.random.default_rng(4), *args)
    reference = policy.stepper(np.random.default_rng(4), *args)
    for obs in (obs32, wide[::2]):
        np.testing.assert_array_equal(stepper.step(obs), reference.step(obs32.astype(np.float64)))
    kept = stepper.take()[0]
    assert kept.dtype == np.float64
    np.testing.assert_array_equal(kept, np.stack([obs32.astype(np.float64)] * 2))
    with pytest.raises(ValueError, match=r"obs: expected one observation of shape \(3,\)"):
        stepper.step(np.zeros((2, 3), dtype=np.float32))
    assert len(stepper) == 0


def test_a_categorical_episode_steps_the_env_as_the_python_loop_does():
    # The env is given each action as an int, the one policy.sample draws from the same
    # generator, and each step is kept. (After an error the steps before it stay kept, where
    # the Python loop this replaced kept nothing of the episode: the sampler drops the
    # stepper then, so a batch is the same either way.)
    policy = CategoricalMLPPolicy(3, 3, (5,), seed=1)
    observations = np.random.default_rng(7).standard_normal((8, 3))
    rewards = [1.5, np.float32(0.25), np.float64(-2.0), 3, 0.5, 0.125, 7.0]
    for end, by, horizon in ((4, "terminated", 7), (2, "truncated", 7), (None, "", 6)):
        reference, rng = np.random.default_rng(3), np.random.default_rng(3)
        env_step = ScriptedEnvStep(observations, rewards, end, by)
        stepper = policy.stepper(rng)
        got_rewards, terminated, env_seconds = stepper.episode(env_step, observations[0], horizon)
        length = horizon if end is None else end + 1
        want = [policy.sample(o, reference) for o in observations[:length]]
        assert env_step.action_types == [int] * length
        np.testing.assert_array_equal(np.array(env_step.actions), want)
        kept_obs, kept_actions = stepper.take()
        np.testing.assert_array_equal(kept_obs, observations[:length])
        np.testing.assert_array_equal(kept_actions, want)
        np.testing.assert_array_equal(got_rewards, np.array(rewards[:length], dtype=np.float64))
        assert terminated is (by == "terminated")
        assert 0.0 <= env_seconds < 1.0
    # A NaN observation after two good steps: named with its step and entry, and not kept.
    obs, bad = np.zeros(3), np.array([0.0, 0.0, np.nan])
    steps = ScriptedEnvStep(np.array([obs, obs, bad, obs]), [1.0, 1.0, 1.0], end=None)
    stepper = policy.stepper(np.random.default_rng(0))
    with pytest.raises(hapg._core.NonFiniteObservation, match=r"\(nan in its entry 2, at step 2 "):
        stepper.episode(steps, obs, 4)
    assert len(stepper) == 2


def test_an_episode_names_what_the_env_returned_wrong_and_passes_its_errors_through():
    policy = GaussianMLPPolicy(3, 2, (4,), seed=0)
    obs = np.zeros(3)

    def stepper():
        return policy.stepper(np.random.default_rng(0), -np.ones(2), np.ones(2))

    with pytest.raises(TypeError, match=r"returned a tuple of 4 items, not \(obs, reward"):
        stepper().episode(lambda a: (obs, 1.0, False, {}), obs, 3)
    with pytest.raises(TypeError, match="returned a list, not"):
        stepper().episode(lambda a: [obs, 1.0, False, False, {}], obs, 3)
    with pytest.raises(TypeError, match="a reward of a str, not a real number"):
        stepper().episode(lambda a: (obs, "1.0", False, False, {}), obs, 3)
    failure = RuntimeError("the simulator failed")

    def failing_step(action):
        raise failure

    with pytest.raises(RuntimeError) as raised:
        stepper().episode(failing_step, obs, 3)
    assert raised.value is failure
    # A NaN observation after two good steps: named with its step and entry, and not kept.
    bad = np.array([0.0, 0.0, np.nan])
    steps = ScriptedEnvStep(np.array([obs, obs, bad, obs]), [1.0, 1.0, 1.0], end=None)
    kept = stepper()
    with pytest.raises(hapg._core.NonFiniteObservation, match=r"\(nan in its entry 2, at step 2 "):
        kept.episode(steps, obs, 3)
    assert len(kept) == 2
    assert issubclass(hapg._core.NonFiniteObservation, ValueError)
    # It pickles, as an error sent from another process must.
    error = hapg._core.NonFiniteObservation("a message")
    assert type(pickle.loads(pickle.dumps(error))) is type(error)
    for value, spelled in ((np.inf, "inf"), (-np.inf, "-inf")):
        with pytest.raises(ValueError, match=rf"\({spelled} in its entry 0, at step 0 "):
            stepper().episode(steps, np.array([value, 0.0, 0.0]), 3)


# --------------------------------------------------------------------------------------------
# The importance-weighted correction: importance_terms and log_weights
# --------------------------------------------------------------------------------------------
#
# The reference below computes every quantity by its definition, from policy.log_prob and
# policy.grad at θ and at θ' (a copy of the policy with set_params(θ')): log ω as the sum of
# ℓ_h(θ') − ℓ_h(θ), Ψ and Ψ̃ as the explicit sums Σ_{i≥h} κ^{i−h} (·), and the sums as grad calls
# seeded with them. Tolerances, from rounding:
# - ROUNDING covers the two sides' different orders of the same sums (the reverse passes over
#   other chunks, Ψ̃ by Horner's rule against the explicit sum): at most about (N + n_τ)·ε ≈
#   1e-12 relative for the batches here, against the sum of the terms' absolute values,
#   M_i = Σ_h |Ψ̃|_h |∂_i ℓ_h(θ')| with |Ψ̃|_h = Σ_{i≥h} |κ|^{i−h} |ω u_i| + |ω b_h|, taken from
#   one-row grad calls; 1e-11 leaves a margin of 10.
# - ℓ itself is computed in other chunks on the two sides (the core's chunks start at its blocks'
#   first rows), so each log ω may differ by the rounding of its log-probs, which the numpy
#   test above bounds by 1e-12·(1 + |ℓ|) per step: η_j = 1e-12 Σ_{h∈τ_j} (2 + |ℓ_h| + |ℓ'_h|),
#   an absolute bound on log ω_j and a relative one on ω_j (twice that once self-normalized).

ROUNDING = 1e-11


def psi_by_definition(u: np.ndarray, b: np.ndarray, kappa: float, w=None) -> np.ndarray:
    """Σ_{i≥h} κ^{i−h} w_i u_i − w_h b_h for one trajectory (w = 1 without weights)."""
    w = np.ones(len(u)) if w is None else w
    return np.array(
        [(kappa ** np.arange(len(u) - h)) @ (w[h:] * u[h:]) - w[h] * b[h] for h in range(len(u))]
    )


def psi_magnitude(u: np.ndarray, b: np.ndarray, kappa: float, w: np.ndarray) -> np.ndarray:
    """Σ_{i≥h} |κ|^{i−h} |w_i u_i| + |w_h b_h|: the size of the terms of Ψ̃_h."""
    return np.array(
        [
            (abs(kappa) ** np.arange(len(u) - h)) @ np.abs(w[h:] * u[h:]) + abs(w[h] * b[h])
            for h in range(len(u))
        ]
    )


def row_grads(policy, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """∇ℓ_h, one row per step, (N, d), from one-row grad calls."""
    return np.array(
        [policy.grad(obs[h : h + 1], actions[h : h + 1], np.ones(1)) for h in range(len(obs))]
    )


class Reference:
    """importance_terms by its definition (see above), with the sizes that bound its rounding."""

    def __init__(
        self,
        case: Case,
        anchor: np.ndarray,
        u,
        b,
        lengths,
        kappa,
        per_decision,
        clip=None,
        self_normalize=False,
    ):
        p, q = case.policy, case.at(anchor)
        lp, lq = p.log_prob(case.obs, case.actions), q.log_prob(case.obs, case.actions)
        ratio = lq - lp
        starts = np.concatenate([[0], np.cumsum(lengths)]).astype(int)
        rows = [slice(s, e) for s, e in itertools.pairwise(starts)]
        self.log_weights = (
            np.concatenate([np.cumsum(ratio[r]) for r in rows])
            if per_decision
            else np.array([ratio[r].sum() for r in rows])
        )
        eta = [1e-12 * np.sum(2 + np.abs(lp[r]) + np.abs(lq[r])) for r in rows]
        self.eta = (
            np.concatenate([np.full(r.stop - r.start, e) for r, e in zip(rows, eta, strict=True)])
            if per_decision
            else np.array(eta)
        )
        omega = np.exp(self.log_weights)
        if clip is not None:
            omega = np.clip(omega, *clip)
        if self_normalize:
            omega = omega / omega.mean()
            self.eta = 2 * self.eta
        psi, psi_t, mag, mag_t = (np.zeros(case.n) for _ in range(4))
        for j, r in enumerate(rows):
            ones = np.ones(r.stop - r.start)
            w = omega[r] if per_decision else omega[j] * ones
            psi[r] = psi_by_definition(u[r], b[r], kappa)
            mag[r] = psi_magnitude(u[r], b[r], kappa, ones)
            if per_decision:
                psi_t[r] = psi_by_definition(u[r], b[r], kappa, w)
            else:
                psi_t[r] = omega[j] * psi[r]
            mag_t[r] = psi_magnitude(u[r], b[r], kappa, w)
        self.psi, self.psi_tilde = psi, psi_t
        self.g = p.grad(case.obs, case.actions, psi)
        self.a = q.grad(case.obs, case.actions, psi_t)
        self.g_size = mag @ np.abs(row_grads(p, case.obs, case.actions))
        self.a_size = mag_t @ np.abs(row_grads(q, case.obs, case.actions))
        self.eta_max = float(np.max(self.eta, initial=0.0))

    def check(self, g, a, log_weights) -> None:
        assert np.all(np.abs(log_weights - self.log_weights) <= self.eta)
        assert np.all(np.abs(g - self.g) <= ROUNDING * self.g_size + 1e-300)
        bound = (ROUNDING + self.eta_max) * self.a_size + 1e-300
        assert np.all(np.abs(a - self.a) <= bound), np.max(np.abs(a - self.a) - bound)


def step_inputs(case: Case, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.normal(0.0, 1.0, size=case.n), rng.normal(0.0, 0.5, size=case.n)


@given(
    cases(),
    st.integers(0, 2**32 - 1),
    st.sampled_from([1.0, 0.9]),
    st.floats(0.0, 0.3),
    st.booleans(),
)
def test_importance_terms_match_the_reference(case, seed, kappa, spread, per_decision) -> None:
    u, b = step_inputs(case, seed)
    anchor = case.theta + spread * np.random.default_rng(seed + 1).normal(size=len(case.theta))
    before = case.policy.get_params()
    got = case.policy.importance_terms(
        case.obs, case.actions, u, b, case.lengths, kappa, anchor, per_decision=per_decision
    )
    assert case.policy.get_params().tobytes() == before.tobytes()  # θ is not changed
    assert got[2].shape == ((case.n,) if per_decision else (len(case.lengths),))
    Reference(case, anchor, u, b, case.lengths, kappa, per_decision).check(*got)
    lw = case.policy.log_weights(
        case.obs, case.actions, case.lengths, anchor, per_decision=per_decision
    )
    assert lw.tobytes() == got[2].tobytes()  # the same passes, the same bits


@given(cases(), st.integers(0, 2**32 - 1), st.sampled_from([1.0, 0.9]))
def test_unit_weights_give_the_plain_gradient(case, seed, kappa) -> None:
    """θ' = θ: every log ω is exactly 0, Ψ̃ is exactly Ψ (per decision too), so a = g to the
    bit; and g is policy.grad with Ψ, within rounding."""
    u, b = step_inputs(case, seed)
    ref = Reference(case, case.theta, u, b, case.lengths, kappa, per_decision=False)
    for per_decision in (False, True):
        g, a, lw = case.policy.importance_terms(
            case.obs, case.actions, u, b, case.lengths, kappa, case.theta, per_decision=per_decision
        )
        assert np.all(lw == 0)
        assert a.tobytes() == g.tobytes()
        assert np.all(np.abs(g - ref.g) <= ROUNDING * ref.g_size + 1e-300)


@pytest.mark.parametrize(
    "lengths",
    [
        [3 * CHUNK + 7],  # one trajectory over several chunks: one block, split over groups
        [1] * (2 * CHUNK + 3),  # one-step trajectories, many to a block
        [CHUNK - 1, 2, CHUNK - 1, 5, 4 * CHUNK, 4 * CHUNK + 1],  # blocks end on and past 4 chunks
        [700, 1, 900, 3 * CHUNK, 1500, 3, CHUNK * 5],  # more blocks than SERIAL_BLOCKS
        [*[CHUNK // 3] * 70, 2 * CHUNK + 1],  # more blocks than the 16 groups
    ],
    ids=["one-long", "all-short", "block-borders", "mixed", "many-blocks"],
)
@pytest.mark.parametrize("per_decision", [False, True], ids=["trajectory", "decision"])
@pytest.mark.parametrize("kind", ["gaussian", "categorical"])
def test_importance_terms_on_batches_of_several_chunks(lengths, per_decision, kind) -> None:
    n = sum(lengths)
    case = Case(kind, 4, 3, [6], n, seed=n)
    lengths_array = np.array(lengths, dtype=np.int64)
    rng = np.random.default_rng(n)
    # Small steps, so that weights over trajectories of 1500 steps stay moderate; u = γ^h r.
    anchor = case.theta + 2e-3 * rng.normal(size=len(case.theta))
    steps = np.concatenate([np.arange(length) for length in lengths])
    u, b = 0.99**steps * rng.normal(size=n), rng.normal(0, 0.5, size=n)
    got = case.policy.importance_terms(
        case.obs, case.actions, u, b, lengths_array, 1.0, anchor, per_decision=per_decision
    )
    Reference(case, anchor, u, b, lengths_array, 1.0, per_decision).check(*got)


@pytest.mark.parametrize(
    "options",
    [
        {},
        {"per_decision": True},
        {"clip": (0.8, 1.2)},
        {"self_normalize": True},
        {"per_decision": True, "clip": (0.0, 1.1)},
    ],
    ids=["trajectory", "decision", "clip", "self-normalize", "decision-clip"],
)
@pytest.mark.parametrize(
    "lengths", [[3 * CHUNK + 7, 40], [*[37] * 60]], ids=["few-blocks", "many-blocks"]
)
def test_importance_terms_do_not_depend_on_thread_count(options, lengths) -> None:
    n = sum(lengths)
    case = Case("gaussian", 6, 3, [16, 8], n, seed=7)
    lengths_array = np.array(lengths, dtype=np.int64)
    rng = np.random.default_rng(3)
    u, b = rng.normal(size=n), rng.normal(size=n)
    anchor = case.theta + 0.01 * rng.normal(size=len(case.theta))
    args = (case.obs, case.actions, u, b, lengths_array, 0.99, anchor)
    before = hapg.num_threads()
    try:
        hapg.set_num_threads(1)
        one = case.policy.importance_terms(*args, **options)
        hapg.set_num_threads(2)
        two = case.policy.importance_terms(*args, **options)
    finally:
        hapg.set_num_threads(before)
    for x, y in zip(one, two, strict=True):
        assert x.tobytes() == y.tobytes()
    assert all(np.all(np.isfinite(x)) for x in one)


def large_weight_case(log_weight: float) -> tuple[Case, np.ndarray, np.ndarray]:
    """A linear Gaussian policy, θ' = θ with the mean's bias moved by δ, and actions at θ'’s
    mean, so that each step adds ½‖δ‖² exactly in real arithmetic to log ω; two trajectories
    of 50 steps, the first with log ω = `log_weight`, the second with 0 (its actions' rows have
    θ's mean instead, see below)."""
    case = Case("gaussian", 3, 2, [], 100, seed=5)
    theta = case.theta.copy()
    theta[-2:] = 0.0  # unit std
    case.policy.set_params(theta)
    case.theta = theta
    anchor = theta.copy()
    step = np.sqrt(2 * log_weight / 50 / 2)  # per step ½·2·step² = log_weight / 50
    anchor[3 * 2 : 3 * 2 + 2] += step
    case.actions = np.concatenate(
        [case.at(anchor).mode(case.obs[:50]), case.policy.mode(case.obs[50:])]
    )
    # The second trajectory: log ω = −50 · ½·2·step² (its actions are at θ's mean) — a tiny one.
    return case, anchor, np.array([50, 50], dtype=np.int64)


def test_a_large_log_weight_comes_back_finite() -> None:
    case, anchor, lengths = large_weight_case(800.0)
    u, b = step_inputs(case, 0)
    g, a, lw = case.policy.importance_terms(case.obs, case.actions, u, b, lengths, 1.0, anchor)
    np.testing.assert_allclose(lw, [800.0, -800.0], rtol=1e-12)
    assert np.all(np.isfinite(g))
    assert not np.all(np.isfinite(a))  # ω = e^800 overflows, and the sum says so
    np.testing.assert_array_equal(
        case.policy.log_weights(case.obs, case.actions, lengths, anchor), lw
    )
    # Self-normalized, the weights are 2 and ~0 (e^800 over the mean (e^800 + e^−800)/2):
    # finite, and equal to 2 × the first trajectory's anchor gradient.
    _, a_sn, _ = case.policy.importance_terms(
        case.obs, case.actions, u, b, lengths, 1.0, anchor, self_normalize=True
    )
    psi = psi_by_definition(u[:50], b[:50], 1.0)
    expected = 2 * case.at(anchor).grad(case.obs[:50], case.actions[:50], psi)
    size = (
        2
        * psi_magnitude(u[:50], b[:50], 1.0, np.ones(50))
        @ np.abs(row_grads(case.at(anchor), case.obs[:50], case.actions[:50]))
    )
    assert np.all(np.abs(a_sn - expected) <= ROUNDING * size)


@given(
    cases(),
    st.integers(0, 2**32 - 1),
    st.booleans(),
    st.sampled_from([(0.0, 1.0), (0.9, 1.1), (1.0, 1.0), (0.5, np.inf)]),
)
def test_clip_follows_its_definition(case, seed, per_decision, clip) -> None:
    u, b = step_inputs(case, seed)
    anchor = case.theta + 0.2 * np.random.default_rng(seed).normal(size=len(case.theta))
    got = case.policy.importance_terms(
        case.obs,
        case.actions,
        u,
        b,
        case.lengths,
        0.9,
        anchor,
        per_decision=per_decision,
        clip=clip,
    )
    Reference(case, anchor, u, b, case.lengths, 0.9, per_decision, clip=clip).check(*got)
    if clip == (1.0, 1.0):  # every ω clipped to 1: the anchor's plain gradient with Ψ
        ref = Reference(case, anchor, u, b, case.lengths, 0.9, False)
        np.testing.assert_allclose(
            got[1],
            case.at(anchor).grad(case.obs, case.actions, ref.psi),
            rtol=0,
            atol=ROUNDING * np.max(ref.a_size + 1),
        )


@given(cases(), st.integers(0, 2**32 - 1), st.sampled_from([None, (0.5, 1.5)]))
def test_self_normalize_follows_its_definition(case, seed, clip) -> None:
    u, b = step_inputs(case, seed)
    anchor = case.theta + 0.2 * np.random.default_rng(seed).normal(size=len(case.theta))
    got = case.policy.importance_terms(
        case.obs, case.actions, u, b, case.lengths, 0.9, anchor, clip=clip, self_normalize=True
    )
    Reference(case, anchor, u, b, case.lengths, 0.9, False, clip=clip, self_normalize=True).check(
        *got
    )


def enumerate_chain(policy: CategoricalMLPPolicy, theta: np.ndarray):
    """Every trajectory of a 2-state, 2-action chain with horizon 3 that may end after each step,
    with its probability at θ (numpy reference log-probs), as one flat batch.

    s_0 = 0; after (s, a) the episode ends with probability 0.2 + 0.3 a, else moves to s' = a
    with probability 0.7 and to 1 − a with 0.3; r(s, a) = s − 0.5 a + 0.3 s a; u_h = 0.9^h r,
    κ = 1 (the from-start Ψ), and a baseline b(s, h) = 0.2 s − 0.1 h that is not the value."""
    sizes = (2, *policy.hidden_sizes, 2)
    obs, actions, u, b, lengths, probs = [], [], [], [], [], []

    def visit(states, acts, prob):
        h = len(acts)
        s = states[-1]
        for a in (0, 1):
            o = np.eye(2)[[s]]
            pi = np.exp(reference.categorical_log_prob(theta, sizes, o, np.array([a])))[0]
            end = 0.2 + 0.3 * a
            path_s, path_a = states, [*acts, a]
            if h + 1 == 3:
                yield path_s, path_a, prob * pi
                continue
            yield path_s, path_a, prob * pi * end
            for s_next, move in ((a, 0.7), (1 - a, 0.3)):
                yield from visit([*states, s_next], path_a, prob * pi * (1 - end) * move)

    for states, acts, prob in visit([0], [], 1.0):
        h = np.arange(len(acts))
        s, a = np.array(states), np.array(acts)
        obs.append(np.eye(2)[s])
        actions.append(a.astype(np.int64))
        u.append(0.9**h * (s - 0.5 * a + 0.3 * s * a))
        b.append(0.2 * s - 0.1 * h)
        lengths.append(len(acts))
        probs.append(prob)
    return (
        np.concatenate(obs),
        np.concatenate(actions),
        np.concatenate(u),
        np.concatenate(b),
        np.array(lengths, dtype=np.int64),
        np.array(probs),
    )


@pytest.mark.parametrize("hidden", [(), (3,)])
@pytest.mark.parametrize("per_decision", [False, True], ids=["trajectory", "decision"])
def test_the_weighted_anchor_gradient_is_exact_in_expectation(hidden, per_decision) -> None:
    """Σ_τ p_θ(τ) a(τ) = Σ_τ p_θ'(τ) g_θ'(τ) = ∇J(θ') (less the baseline's zero), exactly, over
    every trajectory of a small chain: the property the correction rests on. Both sides are
    exact sums of at most 2·4³ terms of order one, so they differ by rounding alone; 1e-11
    relative to their size, as ROUNDING. Weighting Ψ_h as a whole by ω_{1:h} fails this."""
    policy = CategoricalMLPPolicy(2, 2, hidden, seed=1)
    rng = np.random.default_rng(2)
    theta = policy.get_params() + 0.3 * rng.normal(size=policy.num_params)
    anchor = theta + 0.5 * rng.normal(size=policy.num_params)
    policy.set_params(theta)
    obs, actions, u, b, lengths, p_theta = enumerate_chain(policy, theta)
    _, _, _, _, _, p_anchor = enumerate_chain(policy, anchor)
    assert abs(p_theta.sum() - 1) < 1e-12 and abs(p_anchor.sum() - 1) < 1e-12
    # Ψ̃ is linear in (u, b) for fixed weights: scaling a trajectory's u and b by p_θ(τ) makes
    # the batch's a the expectation Σ_τ p_θ(τ) a(τ).
    per_row = np.repeat(p_theta, lengths)
    _, expected_a, _ = policy.importance_terms(
        obs, actions, per_row * u, per_row * b, lengths, 1.0, anchor, per_decision=per_decision
    )
    anchor_policy = pickle.loads(pickle.dumps(policy))
    anchor_policy.set_params(anchor)
    starts = np.concatenate([[0], np.cumsum(lengths)])
    psi = np.concatenate(
        [psi_by_definition(u[s:e], b[s:e], 1.0) for s, e in itertools.pairwise(starts)]
    )
    target = anchor_policy.grad(obs, actions, np.repeat(p_anchor, lengths) * psi)
    assert np.linalg.norm(target) > 0.05
    assert np.linalg.norm(expected_a - target) <= ROUNDING * (1 + np.linalg.norm(target))


def importance_bad_inputs():
    th = GAUSS.get_params()
    u = np.ones(2)
    ok = (OBS, ACT, u, u, LENGTHS, 0.99, th)
    far_anchor = np.concatenate([th[:-2], [-400.0, -400.0]])  # log-std −400

    def call(*args, **kw):
        return lambda: GAUSS.importance_terms(*args, **kw)

    def replace(i, value):
        args = list(ok)
        args[i] = value
        return args

    return [
        (call(*replace(2, np.ones(3))), r"rewards: expected shape \(2,\)"),
        (call(*replace(2, np.array([1.0, np.nan]))), "rewards: entries must be finite"),
        (
            call(*replace(2, np.ones(2, dtype=np.float32))),
            "rewards: expected a numpy array of dtype float64",
        ),
        (call(*replace(3, np.ones((2, 1)))), r"baseline: expected shape \(2,\)"),
        (call(*replace(3, np.array([np.inf, 0.0]))), "baseline: entries must be finite"),
        (call(*replace(4, np.array([3], dtype=np.int64))), "lengths: they add up to 3"),
        (call(*replace(4, np.array([2, 0], dtype=np.int64))), "lengths: entry 1 is 0"),
        (call(*replace(5, np.nan)), "discount: expected a finite number"),
        (call(*replace(5, np.inf)), "discount: expected a finite number"),
        (call(*replace(5, "0.99")), "discount: expected a real number"),
        (call(*replace(6, th[:-1])), "theta_anchor: expected shape"),
        (call(*replace(6, np.full_like(th, np.nan))), "theta_anchor: entries must be finite"),
        (call(*replace(6, th[None])), "theta_anchor: expected shape"),
        (call(*replace(0, np.zeros((2, 4)))), r"obs: expected shape \(N, 3\)"),
        (call(*replace(1, np.zeros((3, 2)))), r"actions: expected shape \(2, 2\)"),
        (call(*ok, clip=(2.0, 1.0)), "clip: expected .* 0 <= lo <= hi"),
        (call(*ok, clip=(-0.1, 1.0)), "clip: expected .* 0 <= lo <= hi"),
        (call(*ok, clip=(np.nan, 1.0)), "clip: expected .* 0 <= lo <= hi"),
        (call(*ok, clip=(np.inf, np.inf)), "clip: expected .* lo finite"),
        (call(*ok, clip=1.5), r"clip: expected None or a pair \(lo, hi\)"),
        (
            call(*ok, per_decision=True, self_normalize=True),
            "self_normalize: is defined for trajectory weights only",
        ),
        (call(*ok, clip=(0.0, 0.0), self_normalize=True), "clip: hi must be above 0"),
        (
            # An anchor whose log-std is -400, and actions 1 away from its mean, give every
            # trajectory a log-weight of -inf: the normalized weights would be 0/0.
            call(OBS, ACT + 1.0, u, u, LENGTHS, 1.0, far_anchor, self_normalize=True),
            "self_normalize: every importance weight of the batch is 0",
        ),
        (lambda: GAUSS.log_weights(OBS, ACT, LENGTHS, th[:-1]), "theta_anchor: expected shape"),
        (
            lambda: GAUSS.log_weights(OBS, ACT, np.array([1], dtype=np.int64), th),
            "lengths: they add up to 1",
        ),
        (
            lambda: CAT.importance_terms(
                OBS, np.array([0, 4]), u, u, LENGTHS, 1.0, CAT.get_params()
            ),
            "actions: entry 1 is 4",
        ),
    ]


@pytest.mark.parametrize(("call", "message"), importance_bad_inputs())
def test_importance_bad_input_raises_a_value_error_naming_it(call, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        call()


def test_importance_terms_of_an_empty_batch_are_zeros() -> None:
    policy = GaussianMLPPolicy(3, 2, (4,), seed=0)
    obs, actions, zero = np.zeros((0, 3)), np.zeros((0, 2)), np.zeros(0)
    lengths, th = np.zeros(0, dtype=np.int64), policy.get_params()
    for options in ({}, {"per_decision": True}, {"self_normalize": True}):
        g, a, lw = policy.importance_terms(
            obs, actions, zero, zero, lengths, 1.0, th + 1, **options
        )
        assert np.all(g == 0) and np.all(a == 0) and lw.shape == (0,)


def test_float32_observations_act_as_their_exact_float64_widening():
    # Acting on an env's own observations (the cart-pole's are float32) needs no cast by the
    # user; float32 → float64 is exact, so the actions are those of the widened array.
    obs32 = np.random.default_rng(3).normal(size=(5, 3)).astype(np.float32)
    obs64 = obs32.astype(np.float64)
    np.testing.assert_array_equal(GAUSS.mode(obs32), GAUSS.mode(obs64))
    np.testing.assert_array_equal(CAT.mode(obs32), CAT.mode(obs64))
    np.testing.assert_array_equal(CAT.probs(obs32[0]), CAT.probs(obs64[0]))
    for policy in (GAUSS, CAT):
        a = policy.sample(obs32, np.random.default_rng(7))
        b = policy.sample(obs64, np.random.default_rng(7))
        np.testing.assert_array_equal(a, b)
    # Only float32 is widened: other dtypes are still the core's to refuse, by name.
    for dtype in (np.int64, np.float16, np.longdouble):
        with pytest.raises(ValueError, match="obs: expected a numpy array of dtype float64"):
            GAUSS.mode(obs64.astype(dtype))


@given(cases())
def test_gradient_magnitude_bounds_every_rows_gradient(case: Case) -> None:
    """The composition tolerances rest on reference.gradient_magnitude: it must bound |∇ℓ_i|
    entry by entry (it bounds the terms ∇ℓ_i is a sum of), in the same layout as θ. A layout
    slip or a dropped factor would put a gradient entry above its bound."""
    p = case.policy
    gaussian = isinstance(p, GaussianMLPPolicy)
    sizes = (p.obs_dim, *p.hidden_sizes, p.act_dim if gaussian else p.n_actions)
    kind = "gaussian" if gaussian else "categorical"
    magnitude = reference.gradient_magnitude(case.theta, sizes, case.obs, case.actions, kind)
    rows = np.array(
        [p.grad(case.obs[i : i + 1], case.actions[i : i + 1], np.ones(1)) for i in range(case.n)]
    )
    assert magnitude.shape == rows.shape
    # |∇ℓ_i| is itself a rounded sum of those terms, so it may exceed them by its rounding.
    assert np.all(np.abs(rows) <= magnitude * (1 + 100 * EPS))
