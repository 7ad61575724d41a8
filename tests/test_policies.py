"""The policies' numbers: against numpy, finite differences, and their own algebra.

Tolerances and where they come from:
- numpy agreement: both sides compute the same float64 formula in different orders, with
  tanh's that differ by at most 2 ulp; for nets of at most 3 layers of width 6 and inputs of
  order one the forward error is below ~100·ε·(1 + |ℓ|), so 1e-12·(1 + |ℓ|) leaves a margin of 50.
- finite differences: `reference.richardson` returns an a-posteriori bound on its own error
  (the change between two extrapolations, plus 3ε·|f|/h of rounding); the exact value must lie
  within 10 times that bound.
- algebraic identities (symmetry, linearity, composition): both sides are exact in real
  arithmetic and differ by rounding alone, which for d ≤ 200 parameters is at most about
  d·ε ≈ 4e-14 relative to the norms involved; the tests allow 1e-11 relative to those norms.
"""

from __future__ import annotations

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
    """Σ_τ (∇log p(τ)·v) g_τ + Hv from separate calls, and the sizes of its parts."""
    total = policy.hvp(obs, actions, weights, v)
    parts = [np.linalg.norm(total)]
    start = 0
    for length in lengths:
        rows = slice(start, start + length)
        c_tau = policy.grad(obs[rows], actions[rows], np.ones(length)) @ v
        g_tau = policy.grad(obs[rows], actions[rows], weights[rows])
        total = total + c_tau * g_tau
        parts.append(abs(c_tau) * np.linalg.norm(g_tau))
        start += length
    return total, sum(parts)


@given(cases())
def test_hapg_terms_equal_per_trajectory_composition(case: Case) -> None:
    """delta = Σ_τ (∇log p(τ)·v) g_τ + Σ_h w_h ∇²ℓ_h v, each piece from a separate call."""
    p = case.policy
    g, delta = p.hapg_terms(case.obs, case.actions, case.weights, case.lengths, case.v)
    expected_g = p.grad(case.obs, case.actions, case.weights)
    expected, scale = composition(p, case.obs, case.actions, case.weights, case.lengths, case.v)
    assert np.linalg.norm(g - expected_g) <= 1e-11 * np.linalg.norm(expected_g) + 1e-300
    assert np.linalg.norm(delta - expected) <= 1e-11 * scale + 1e-300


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
    g, delta = case.policy.hapg_terms(case.obs, case.actions, case.weights, lengths_array, case.v)
    expected, scale = composition(
        case.policy, case.obs, case.actions, case.weights, lengths_array, case.v
    )
    expected_g = case.policy.grad(case.obs, case.actions, case.weights)
    assert np.linalg.norm(g - expected_g) <= 1e-11 * np.linalg.norm(expected_g)
    assert np.linalg.norm(delta - expected) <= 1e-11 * scale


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
        (lambda: GaussianMLPPolicy(3, 2, (0,)), "hidden_sizes: every layer needs at least 1 unit"),
        (
            lambda: GaussianMLPPolicy(3, 2, init_std=0.0),
            "init_std: expected a positive finite number",
        ),
        (lambda: GaussianMLPPolicy(0, 2), "obs_dim and the action count must be at least 1"),
        (lambda: GaussianMLPPolicy(3, 2, (2**40,)), "too large"),
        (lambda: GAUSS.log_prob(np.zeros((2, 3, 1)), ACT), r"obs: expected shape \(N, 3\)"),
        (lambda: GAUSS.log_prob(np.float64(1.0), ACT), r"obs: expected shape \(N, 3\), got \(\)"),
    ],
)
def test_bad_input_raises_a_value_error_naming_it(call, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        call()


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


def test_sample_into_matches_sample_and_clips():
    policy = GaussianMLPPolicy(3, 2, (5,), init_std=3.0, seed=1)
    obs = np.array([0.3, -1.0, 2.0])
    low, high = np.array([-1.0, -0.5]), np.array([1.0, 0.5])
    out = np.zeros((4, 2))
    for row in range(4):
        expected = policy.sample(obs, np.random.default_rng(row))
        clipped = policy.sample_into(obs, np.random.default_rng(row), out[row], low, high)
        np.testing.assert_array_equal(out[row], expected)  # the same draw, to the bit
        np.testing.assert_array_equal(clipped, np.minimum(np.maximum(expected, low), high))


def test_sample_into_rejects_bad_arguments():
    policy = GaussianMLPPolicy(3, 2, (), seed=0)
    obs, rng, out = np.zeros(3), np.random.default_rng(0), np.zeros(2)
    low, high = -np.ones(2), np.ones(2)
    with pytest.raises(ValueError, match="out: expected shape"):
        policy.sample_into(obs, rng, np.zeros(3), low, high)
    with pytest.raises(ValueError, match="out: expected a numpy array of dtype float64"):
        policy.sample_into(obs, rng, np.zeros(2, dtype=np.float32), low, high)
    frozen = np.zeros(2)
    frozen.flags.writeable = False
    with pytest.raises(ValueError, match="out: expected a writable array"):
        policy.sample_into(obs, rng, frozen, low, high)
    with pytest.raises(ValueError, match="low: expected shape"):
        policy.sample_into(obs, rng, out, -np.ones(3), high)
    with pytest.raises(ValueError, match="obs: expected one observation"):
        policy.sample_into(np.zeros((2, 3)), rng, out, low, high)
    with pytest.raises(ValueError, match="rng"):
        policy.sample_into(obs, 0, out, low, high)
