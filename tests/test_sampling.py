"""The sampler, the returns, the baseline and the continuous cart-pole.

Everything here is exact: counts, bit-for-bit equalities and closed forms.
"""

from __future__ import annotations

import functools
import time
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from envs_for_tests import HeldShortOrLongEnv, RecordingEnv, ShortOrLongEnv
from hypothesis import given
from hypothesis import strategies as st
from numpy.typing import NDArray

import hapg
import hapg.baselines
from hapg import _core
from hapg.baselines import LinearFeatureBaseline, linear_features
from hapg.batch import Batch
from hapg.envs import CONTINUOUS_CARTPOLE_ID, ContinuousCartPoleEnv
from hapg.returns import center_and_scale, discounted_returns
from hapg.sampling import (
    EnvError,
    NonFiniteObservation,
    Sampler,
    describe_env,
    make_env,
    rollout,
)

# -- the continuous cart-pole ---------------------------------------------------------------


def test_cartpole_passes_gymnasium_checker():
    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings():
        # Advice, not errors: the paper's force range is [−10, 10] where Gymnasium recommends
        # [−1, 1], and the velocities are unbounded, as in Gymnasium's own CartPole.
        warnings.filterwarnings("ignore", message=".*symmetric and normalized space.*")
        warnings.filterwarnings("ignore", message=".*infinity. This is probably too.*")
        check_env(gym.make(CONTINUOUS_CARTPOLE_ID).unwrapped)


def test_cartpole_reset_within_five_percent_of_bounds():
    env = gym.make(CONTINUOUS_CARTPOLE_ID)
    bounds = np.array([2.4, 4.0, 0.2, 4.0])
    starts = np.array([env.reset(seed=s)[0] for s in range(200)])
    assert np.all(np.abs(starts) <= 0.05 * bounds)
    # Uniform on the box: every coordinate uses most of its range over 200 draws.
    assert np.all(starts.max(axis=0) > 0.04 * bounds) and np.all(
        starts.min(axis=0) < -0.04 * bounds
    )


def test_cartpole_reward_termination_and_clipping():
    env = ContinuousCartPoleEnv()
    env.reset(seed=0)
    env.state = np.array([0.0, 0.0, 0.1, 0.0])
    obs, reward, terminated, truncated, _ = env.step(np.array([25.0]))  # clipped to 10
    assert not terminated and not truncated
    assert reward == pytest.approx(10.0 - (1.0 - np.cos(obs[2])) - 1e-5 * 10.0**2, abs=1e-12)
    # Same step with force exactly 10 gives the same next state: the env clips the force.
    env.state = np.array([0.0, 0.0, 0.1, 0.0])
    obs10, *_ = env.step(np.array([10.0]))
    np.testing.assert_array_equal(obs, obs10)
    env.state = np.array([2.39, 5.0, 0.0, 0.0])
    _, reward, terminated, _, _ = env.step(np.array([0.0]))
    assert terminated and reward == 0.0  # rllab pays nothing on the step that fails
    env.state = np.array([0.0, 0.0, 0.199, 3.0])
    assert env.step(np.array([0.0]))[2]


def test_cartpole_registered_with_paper_horizon():
    assert gym.spec(CONTINUOUS_CARTPOLE_ID).max_episode_steps == 100
    assert hapg.HAPG("CartPole", verbose=0).config.env == CONTINUOUS_CARTPOLE_ID


# -- returns and the baseline ---------------------------------------------------------------


def _batch(rewards: list[list[float]], obs_dim: int = 2) -> Batch:
    lengths = np.array([len(r) for r in rewards], dtype=np.int64)
    n = int(lengths.sum())
    return Batch(
        obs=np.arange(n * obs_dim, dtype=np.float64).reshape(n, obs_dim) / 7.0,
        actions=np.zeros((n, 1)),
        rewards=np.array([x for r in rewards for x in r], dtype=np.float64),
        lengths=lengths,
        terminated=np.zeros(len(lengths), dtype=bool),
    )


def test_discounted_returns_match_their_definitions():
    rewards = [[1.0, 2.0, 3.0], [4.0], [0.5, -1.0]]
    batch = _batch(rewards)
    g = 0.9
    # Written out by hand: Ψ_h = Σ_{i≥h} γ^{i−h} r_i and Σ_{i≥h} γ^i r_i, i counted per trajectory.
    to_go = [1 + g * 2 + g**2 * 3, 2 + g * 3, 3, 4, 0.5 - g, -1]
    start = [to_go[0], g * to_go[1], g**2 * to_go[2], 4, 0.5 - g, g * -1]
    np.testing.assert_allclose(discounted_returns(batch, g, "reward_to_go"), to_go, rtol=1e-15)
    np.testing.assert_allclose(discounted_returns(batch, g, "from_start"), start, rtol=1e-15)
    np.testing.assert_array_equal(
        discounted_returns(batch, 1.0, "reward_to_go"), discounted_returns(batch, 1.0, "from_start")
    )
    with pytest.raises(ValueError, match="psi"):
        discounted_returns(batch, g, "gae")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="gamma"):
        discounted_returns(batch, 1.5, "from_start")


def test_center_and_scale_divides_by_the_standard_deviation():
    psi = np.array([1.0, 3.0, 5.0, 7.0])
    out = center_and_scale(psi)
    np.testing.assert_allclose(out, (psi - 4.0) / (np.sqrt(5.0) + 1e-8), rtol=1e-15)


def test_linear_features_are_garages():
    obs = np.array([[0.5, -20.0], [3.0, 12.0]])
    steps = np.array([0, 150])
    phi = linear_features(obs, steps)
    expected = np.array(
        [
            [0.5, -10.0, 0.25, 100.0, 0.0, 0.0, 0.0, 1.0],
            [3.0, 10.0, 9.0, 100.0, 1.5, 2.25, 3.375, 1.0],
        ]
    )
    np.testing.assert_allclose(phi, expected, rtol=1e-15)


def test_a_deferred_baseline_fit_is_the_immediate_fit(monkeypatch):
    rng = np.random.default_rng(2)
    batch = Batch(
        obs=rng.standard_normal((30, 3)),
        actions=np.zeros((30, 1)),
        rewards=np.zeros(30),
        lengths=np.array([10, 20]),
        terminated=np.array([True, False]),
    )
    targets = rng.standard_normal(30)
    now, later = LinearFeatureBaseline(), LinearFeatureBaseline()
    now.fit(batch, targets)
    later.defer_fit(batch, targets)
    assert later._deferred is not None  # nothing solved yet
    np.testing.assert_array_equal(later.predict(batch), now.predict(batch))
    assert later._deferred is None
    # A fit whose every regularisation fails keeps the previous weights (garage's rule), and
    # a deferred fit counts as previous; the failure is reported once.
    reports: list[str] = []
    later = LinearFeatureBaseline(report=reports.append)
    later.defer_fit(batch, targets)
    singular = _singular_system()
    # A batch's step indices follow from its lengths, so the singular rows are handed to the
    # core in place of this batch's.
    other = Batch(np.zeros((16, 3)), np.zeros((16, 1)), np.zeros(16), np.array([16]),
                  np.array([False]))  # fmt: skip
    core_args = hapg.baselines._core_args
    monkeypatch.setattr(
        hapg.baselines, "_core_args", lambda b: singular[:2] if b is other else core_args(b)
    )
    for _ in range(2):
        later.fit(other, singular[2])
    np.testing.assert_array_equal(later.weights, now.weights)
    assert later.failed_fits == 2
    assert len(reports) == 1 and "failed at every λ from 1e-05 to 0.1" in reports[0]


def _singular_system() -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.float64]]:
    """16 rows whose features are zero but for t = 2³³ at every row (h = 100·2³³), and the
    bias: the columns t, t², t³ are proportional, and in floating point ΦᵀΦ + λI has the
    pivot (2¹³⁶ + λ) − (2⁶⁸)² = 0 exactly for every λ below 2¹³⁶·ε, so every λ fails."""
    n = 16
    return np.zeros((n, 1)), np.full(n, 100 * 2**33, dtype=np.int64), np.ones(n)


def test_a_system_singular_at_every_regularisation_has_no_fit():
    obs, steps, targets = _singular_system()
    assert _core.linear_baseline_fit(obs, steps, targets, 1e-5) is None
    # four rows: the dual form (fewer rows than the 6 features) fails the same way
    assert _core.linear_baseline_fit(obs[:4], steps[:4], targets[:4], 1e-5) is None
    # a λ above the pivot's rounding succeeds
    assert _core.linear_baseline_fit(obs, steps, targets, 2.0**90) is not None


def _ridge_reference(phi: NDArray[np.float64], y: NDArray[np.float64], lam: float):
    """The ridge solution as the least-squares solution of [Φ; √λ I] w ≈ [y; 0] by numpy's SVD
    solver: its condition number is the square root of the normal equations' one."""
    f = phi.shape[1]
    stacked = np.vstack([phi, np.sqrt(lam) * np.eye(f)])
    return np.linalg.lstsq(stacked, np.concatenate([y, np.zeros(f)]), rcond=None)[0]


@pytest.mark.parametrize(
    ("n", "obs_dim", "obs_range", "max_step"),
    [(300, 20, 1.0, 100), (2400, 348, 3.0, 200), (30, 20, 1.0, 100), (500, 348, 3.0, 200)],
)
def test_the_core_ridge_fit_matches_numpy(n, obs_dim, obs_range, max_step):
    """The weights against numpy on the same system, within the error of a solve.

    A backward-stable solve of A w = b has a relative error of about κ(A)·ε (the worst-case
    bound carries a further factor c·n, which is rarely attained: Higham, Accuracy and
    Stability of Numerical Algorithms, §1.6 and §10.1). The core and the reference each make
    one, so they may differ by 2κε. With more rows than features (the first two systems) the
    reference is today's fit, numpy's lstsq on ΦᵀΦ + λI; the first is well-conditioned
    (κε ≈ 10⁻¹¹), and there the two agree to 1e-10 relative. With fewer rows than features,
    ΦᵀΦ + λI has eigenvalues λ (κ ~ 10¹¹, so lstsq is only good to 10⁻⁶ there) and the core
    solves the dual form ΦΦᵀ + λI: it is checked against the ridge solution as a stacked
    least-squares problem, whose κ is the square root of the normal equations'.
    """
    rng = np.random.default_rng(n + obs_dim)
    obs = rng.uniform(-obs_range, obs_range, (n, obs_dim))
    steps = rng.integers(0, max_step, n).astype(np.int64)
    y = rng.standard_normal(n)
    lam, eps = 1e-5, np.finfo(float).eps
    phi = linear_features(obs, steps)
    f = phi.shape[1]
    w = _core.linear_baseline_fit(obs, steps, y, lam)
    assert w is not None
    if n > f:
        gram = phi.T @ phi + lam * np.eye(f)
        tolerance = 2 * np.linalg.cond(gram) * eps
        if n == 300:
            assert tolerance < 1e-10
        today = np.linalg.lstsq(gram, phi.T @ y, rcond=None)[0]
        assert np.linalg.norm(w - today) <= tolerance * np.linalg.norm(today)
    else:
        tolerance = 2 * np.linalg.cond(phi @ phi.T + lam * np.eye(n)) * eps
        reference = _ridge_reference(phi, y, lam)
        assert np.linalg.norm(w - reference) <= tolerance * np.linalg.norm(reference)


def test_the_core_prediction_is_the_features_times_the_weights():
    rng = np.random.default_rng(5)
    obs = rng.uniform(-15.0, 15.0, (400, 7))  # some entries clipped
    steps = rng.integers(0, 500, 400).astype(np.int64)
    w = rng.standard_normal(18)
    phi = linear_features(obs, steps)
    # |fl(Σ x_i y_i) − Σ x_i y_i| ≤ γ_n·Σ|x_i y_i| for any order of summation (Higham, §3.1),
    # γ_n < n·ε; the core and numpy each make such an error
    bound = 2 * len(w) * np.finfo(float).eps * (np.abs(phi) @ np.abs(w))
    got = _core.linear_baseline_predict(obs, steps, w)
    assert np.all(np.abs(got - phi @ w) <= bound)


def test_the_core_baseline_refuses_bad_input_by_name():
    obs, steps, w = np.zeros((3, 2)), np.arange(3, dtype=np.int64), np.zeros(8)
    bad = obs.copy()
    bad[1, 1] = np.inf
    with pytest.raises(ValueError, match="obs: entries must be finite"):
        _core.linear_baseline_predict(bad, steps, w)
    with pytest.raises(ValueError, match="obs: entries must be finite"):
        _core.linear_baseline_fit(bad, steps, np.zeros(3), 1e-5)
    with pytest.raises(ValueError, match="targets: entries must be finite"):
        _core.linear_baseline_fit(obs, steps, np.array([0.0, np.nan, 0.0]), 1e-5)
    with pytest.raises(ValueError, match=r"weights: expected shape \(8,\)"):
        _core.linear_baseline_predict(obs, steps, np.zeros(7))
    with pytest.raises(ValueError, match="obs: expected shape"):
        _core.linear_baseline_predict(obs[:2], steps, w)
    with pytest.raises(ValueError, match="reg_coeff"):
        _core.linear_baseline_fit(obs, steps, np.zeros(3), 0.0)
    with pytest.raises(ValueError, match="step_index"):
        _core.linear_baseline_predict(obs, -steps - 1, w)


def test_the_core_reward_to_go_has_the_bits_of_the_python_recursion():
    rng = np.random.default_rng(3)
    lengths = np.array([1, 17, 500, 3], dtype=np.int64)
    rewards = rng.standard_normal(lengths.sum()) * 10.0
    expected = np.empty_like(rewards)
    start = 0
    for length in lengths:
        running = 0.0
        for h in range(start + length - 1, start - 1, -1):
            running = rewards[h] + 0.99 * running
            expected[h] = running
        start += length
    np.testing.assert_array_equal(_core.reward_to_go(rewards, lengths, 0.99), expected)
    with pytest.raises(ValueError, match="lengths"):
        _core.reward_to_go(rewards, lengths + 1, 0.99)


def test_linear_baseline_is_zero_until_fitted_then_fits_a_linear_target():
    batch = _batch([[1.0] * 6, [2.0] * 4])
    baseline = LinearFeatureBaseline()
    np.testing.assert_array_equal(baseline.predict(batch), np.zeros(10))
    phi = linear_features(batch.obs, batch.step_index)
    w = np.linspace(-1.0, 1.0, phi.shape[1])
    baseline.fit(batch, phi @ w)
    # A target y = Φw in the feature span: the ridge fit's prediction misses it by
    # Φ(ΦᵀΦ + λI)⁻¹λw, whose norm is at most max_σ λσ/(σ² + λ)·‖w‖ = (√λ/2)‖w‖ (at σ = √λ);
    # plus the fit's rounding, 2κε‖Φ‖‖w‖ with κ that of ΦᵀΦ + λI, the system the core's
    # Cholesky solves (as in the test above).
    lam = baseline.reg_coeff
    gram = phi.T @ phi + lam * np.eye(phi.shape[1])
    rounding = 2 * np.linalg.cond(gram) * np.finfo(float).eps * np.linalg.norm(phi, 2)
    miss = np.linalg.norm(baseline.predict(batch) - phi @ w)
    assert miss <= (0.5 * np.sqrt(lam) + rounding) * np.linalg.norm(w)
    restored = LinearFeatureBaseline()
    restored.set_state(baseline.get_state())
    np.testing.assert_array_equal(restored.predict(batch), baseline.predict(batch))


# -- the sampler ------------------------------------------------------------------------------


def _policy(obs_dim: int = 2, act_dim: int = 1, seed: int = 0) -> hapg.GaussianMLPPolicy:
    return hapg.GaussianMLPPolicy(obs_dim, act_dim, (4,), init_std=0.5, seed=seed)


def test_probe_counting_and_complete_trajectories():
    policy = _policy(4)
    with Sampler(CONTINUOUS_CARTPOLE_ID, policy, horizon=100, seed=1, workers=0) as sampler:
        batch = sampler.sample(1000, policy.get_params())
    starts_after_target = np.cumsum(batch.lengths)[:-1] >= 1000
    assert batch.n_steps >= 1000
    assert not starts_after_target.any()  # no episode started once the budget was reached
    assert np.all(batch.lengths <= 100)
    # A trajectory ends at `terminated`, or at the horizon.
    assert np.all(batch.terminated | (batch.lengths == 100))
    assert sampler.calls == {0: 1}


def test_horizon_cuts_trajectories():
    policy = _policy()
    with Sampler(lambda: RecordingEnv(end_at=50), policy, horizon=7, seed=0, workers=0) as s:
        batch = s.sample(30, policy.get_params())
    np.testing.assert_array_equal(batch.lengths, [7] * 5)
    assert not batch.terminated.any()
    np.testing.assert_array_equal(batch.step_index, np.tile(np.arange(7), 5))


def test_same_seed_same_batch_and_local_equals_one_worker():
    policy = _policy(4)
    theta = policy.get_params()
    batches = []
    for workers in (0, 1, 0):
        with Sampler(CONTINUOUS_CARTPOLE_ID, policy, horizon=100, seed=5, workers=workers) as s:
            batches.append(s.sample(500, theta))
    for other in batches[1:]:
        for field in ("obs", "actions", "rewards", "lengths", "terminated"):
            np.testing.assert_array_equal(getattr(batches[0], field), getattr(other, field))
    with Sampler(CONTINUOUS_CARTPOLE_ID, policy, horizon=100, seed=6, workers=0) as s:
        assert not np.array_equal(s.sample(500, theta).obs[:10], batches[0].obs[:10])


def test_two_workers_are_reproducible_and_split_the_budget():
    policy = _policy(4)
    theta = policy.get_params()
    runs = []
    for _ in range(2):
        with Sampler(CONTINUOUS_CARTPOLE_ID, policy, horizon=100, seed=3, workers=2) as s:
            runs.append((s.sample(600, theta), s.sample(600, theta), list(s.last_stats)))
    for a, b in zip(runs[0][:2], runs[1][:2], strict=True):
        np.testing.assert_array_equal(a.obs, b.obs)
        np.testing.assert_array_equal(a.actions, b.actions)
    assert not np.array_equal(runs[0][0].obs[:5], runs[0][1].obs[:5])  # calls differ
    assert len(runs[0][2]) == 2  # both workers took a share


def test_streams_do_not_disturb_each_other():
    policy = _policy(4)
    theta = policy.get_params()
    with Sampler(CONTINUOUS_CARTPOLE_ID, policy, horizon=100, seed=3, workers=0) as s:
        plain = [s.sample(300, theta).obs for _ in range(2)]
    with Sampler(CONTINUOUS_CARTPOLE_ID, policy, horizon=100, seed=3, workers=0) as s:
        first = s.sample(300, theta).obs
        s.sample(300, theta, stream=1)  # e.g. a diagnostic batch
        second = s.sample(300, theta).obs
    np.testing.assert_array_equal(plain[0], first)
    np.testing.assert_array_equal(plain[1], second)


def test_each_trajectory_runs_at_its_own_interpolation_point():
    policy = _policy(4)
    theta = policy.get_params()
    direction = np.random.default_rng(0).normal(size=theta.shape)
    env = make_env(CONTINUOUS_CARTPOLE_ID, 100)
    seed_seq = np.random.SeedSequence(9)
    batch, _ = rollout(env, policy, 100, 400, theta, direction, seed_seq)
    assert batch.alphas is not None and len(np.unique(batch.alphas)) == batch.n_trajectories
    assert np.all((batch.alphas >= 0) & (batch.alphas < 1))
    np.testing.assert_array_equal(policy.get_params(), theta + batch.alphas[-1] * direction)
    # The noise and env streams do not depend on the alphas, so the first trajectory is the
    # one a plain rollout at θ + a_0 v gives, bit for bit.
    single, _ = rollout(env, policy, 100, 1, theta + batch.alphas[0] * direction, None, seed_seq)
    rows = batch.trajectory(0)
    np.testing.assert_array_equal(single.actions, batch.actions[rows])
    np.testing.assert_array_equal(single.obs, batch.obs[rows])


def test_gaussian_actions_clipped_for_the_env_and_kept_unclipped_in_the_batch():
    policy = hapg.GaussianMLPPolicy(2, 1, (), init_std=5.0, seed=0)
    env = RecordingEnv(end_at=20, bound=1.0)
    batch, _ = rollout(env, policy, 20, 200, policy.get_params(), None, np.random.SeedSequence(0))
    received = np.array(env.received)
    assert np.abs(batch.actions).max() > 1.0  # σ = 5: many samples leave [−1, 1]
    np.testing.assert_array_equal(received, np.clip(batch.actions, -1.0, 1.0))


def test_a_rollout_of_no_probes_is_an_empty_batch():
    policy = hapg.GaussianMLPPolicy(2, 1, (), seed=0)
    env = RecordingEnv(end_at=20, bound=1.0)
    batch, _ = rollout(env, policy, 20, 0, policy.get_params(), None, np.random.SeedSequence(0))
    assert batch.n_steps == 0 and batch.rewards.shape == (0,) and batch.obs.shape == (0, 2)
    assert env.received == []


class _NanAtSecondStep(gym.Env):
    """Observations of 3 entries whose entry 1 is NaN from step 1 on (every observation that
    env.step returns); Box or Discrete actions."""

    def __init__(self, discrete: bool) -> None:
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float64)
        self.action_space = (
            gym.spaces.Discrete(2) if discrete else gym.spaces.Box(-1.0, 1.0, (1,), np.float64)
        )

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(3), {}

    def step(self, action):
        return np.array([0.0, np.nan, 0.0]), 1.0, False, False, {}


@pytest.mark.parametrize("discrete", [False, True])
def test_a_non_finite_observation_is_named_alike_for_both_policies(discrete):
    # Both policies' episodes run in the core, through their own steppers; both say the same
    # of the observation, in the words hapg.sampling has always used.
    policy = (
        hapg.CategoricalMLPPolicy(3, 2, (4,), seed=0)
        if discrete
        else hapg.GaussianMLPPolicy(3, 1, (4,), seed=0)
    )
    with pytest.raises(NonFiniteObservation) as raised:
        rollout(_NanAtSecondStep(discrete), policy, 5, 10, policy.get_params(), None,
                np.random.SeedSequence(0))  # fmt: skip
    assert str(raised.value) == (
        "the env returned an observation that is not finite (nan in its entry 1, at step 1 of "
        "an episode); the simulation may have become unstable"
    )


def test_discrete_env_samples_int_actions():
    policy = hapg.CategoricalMLPPolicy(4, 2, (8,), seed=0)
    with Sampler("CartPole-v1", policy, horizon=200, seed=0, workers=0) as s:
        batch = s.sample(300, policy.get_params())
    assert batch.actions.dtype == np.int64 and set(np.unique(batch.actions)) <= {0, 1}


def test_bad_envs_are_named():
    with pytest.raises(EnvError, match="NoSuchEnv-v0"):
        make_env("NoSuchEnv-v0")
    with pytest.raises(EnvError, match="1-D Box observation"):
        describe_env(gym.make("Blackjack-v1"), 10)  # a Tuple observation
    with pytest.raises(EnvError, match="Box or Discrete action"):
        env = RecordingEnv()
        env.action_space = gym.spaces.MultiDiscrete([2, 3])
        describe_env(env, 10)
    with pytest.raises(ValueError, match="n_probes"):
        policy = _policy()
        Sampler(lambda: RecordingEnv(), policy, horizon=5, seed=0, workers=0).sample(
            0, policy.get_params()
        )


def _one_step_shares(env, policy, theta, call: int) -> list[hapg.batch.Batch]:
    """What each of 2 workers samples in call ``call`` of a 2-probe sampler with seed 0."""
    return [
        rollout(env, policy, 50, 1, theta, None, np.random.SeedSequence(0, spawn_key=(0, call, w)))[
            0
        ]
        for w in range(2)
    ]


def test_sample_parts_hands_over_the_part_that_comes_back_early(tmp_path):
    # The order of events is fixed, not timed: on a call whose two shares are uneven (one
    # episode of 1 step, one of 40), the long worker waits before its last step while the
    # file `hold` exists, and the test removes it only when the short part is handed over.
    # A sampler that waited for both parts would hand over none (after the env's timeout).
    policy = hapg.GaussianMLPPolicy(2, 1, (), seed=0)
    theta = policy.get_params()
    local = make_env(ShortOrLongEnv)  # the same episodes, for the expected shares
    hold = tmp_path / "hold"
    uneven = 0
    early: list[tuple[int, hapg.batch.Batch, bool]] = []

    def on_early_part(i: int, part: hapg.batch.Batch) -> None:
        early.append((i, part, hold.exists()))  # still held: the other worker is still out
        hold.unlink(missing_ok=True)

    factory = functools.partial(HeldShortOrLongEnv, hold=str(hold))
    with Sampler(factory, policy, horizon=50, seed=0, workers=2) as s:
        for k in range(6):
            shares = _one_step_shares(local, policy, theta, call=k)
            lengths = [share.n_steps for share in shares]
            if sorted(lengths) == [1, 40]:
                hold.touch()
            early.clear()
            parts = s.sample_parts(2, theta, on_early_part=on_early_part)
            # Part w is worker w's share, whatever order they finished in.
            for part, share in zip(parts, shares, strict=True):
                for field in ("obs", "actions", "rewards", "lengths"):
                    np.testing.assert_array_equal(getattr(part, field), getattr(share, field))
            assert len(early) <= 1
            if sorted(lengths) == [1, 40]:
                uneven += 1
                assert len(early) == 1, "the short part was not handed over while held"
                i, part, held = early[0]
                assert part is parts[i] and lengths[i] == 1 and held
    assert not Path(f"{hold}.timed-out").exists()
    assert uneven > 0  # the seeds give at least one uneven call (fixed by seed=0)


def test_one_batch_is_out_at_a_time_and_close_drops_it_without_waiting():
    policy = hapg.GaussianMLPPolicy(2, 1, (), seed=0)
    theta = policy.get_params()
    with Sampler(ShortOrLongEnv, policy, horizon=50, seed=0, workers=2) as s:
        s.submit(2, theta)
        assert s.busy
        with pytest.raises(RuntimeError, match="out already"):
            s.submit(2, theta)
        assert len(s.collect()) == 2 and not s.busy
        with pytest.raises(RuntimeError, match="no batch"):
            s.collect()
        # 20,000 steps of at least 2 ms on each worker: at least 40 s to sample. A close that
        # waited for them would take that long, and one that first gave a busy worker
        # close()'s 2 s join before ending it at least 2 s; one that drops them ends both
        # workers at once (a process shutdown, well under a second even on a loaded machine).
        s.submit(40_000, theta)
        closing = time.perf_counter()
    assert time.perf_counter() - closing < 2.0


def test_worker_failure_is_reported():
    policy = _policy()
    with pytest.raises(hapg.sampling.WorkerError, match="cannot make"):
        Sampler("NoSuchEnv-v0", policy, horizon=5, seed=0, workers=1)


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_a_gaussian_policy_on_discrete_actions_is_an_env_error():
    env = gym.make("CartPole-v1")  # Discrete(2) actions
    policy = hapg.GaussianMLPPolicy(4, 2, (4,), seed=0)
    with pytest.raises(EnvError, match="a Gaussian policy needs a Box action space"):
        rollout(env, policy, 10, 10, policy.get_params(), None, np.random.SeedSequence(0))


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_a_categorical_rollout_is_the_python_loop_it_replaced():
    # The loop that sampling._SampleStepper ran, written out with rollout's seeds: the
    # batch of the core's CategoricalStepper must be the same to the bit.
    env = gym.make("CartPole-v1")
    policy = hapg.CategoricalMLPPolicy(4, 2, (8,), seed=3)
    seed_seq = np.random.SeedSequence(11)
    batch, _ = rollout(env, policy, 200, 300, policy.get_params(), None, seed_seq)
    env_ss, _, noise_ss, _ = (
        np.random.SeedSequence(seed_seq.entropy, spawn_key=(*seed_seq.spawn_key, i))
        for i in range(4)
    )
    rng = np.random.Generator(np.random.PCG64(noise_ss))
    reset_seed: int | None = int(env_ss.generate_state(1)[0])
    obs_rows, actions, rewards, lengths = [], [], [], []
    while sum(lengths) < 300:
        obs, _ = env.reset(seed=reset_seed)
        reset_seed = None
        steps = 0
        while steps < 200:  # the horizon
            obs_rows.append(np.asarray(obs, dtype=np.float64))
            actions.append(policy.sample(obs_rows[-1], rng))
            obs, reward, terminated, truncated, _ = env.step(actions[-1])
            rewards.append(reward)
            steps += 1
            if terminated or truncated:
                break
        lengths.append(steps)
    assert len(lengths) > 3  # several episodes, so that resets are covered
    np.testing.assert_array_equal(batch.obs, np.array(obs_rows))
    assert batch.actions.dtype == np.int64
    np.testing.assert_array_equal(batch.actions, np.array(actions))
    np.testing.assert_array_equal(batch.rewards, np.array(rewards, dtype=np.float64))
    np.testing.assert_array_equal(batch.lengths, np.array(lengths))


def test_a_categorical_policy_on_box_actions_is_an_env_error():
    env = gym.make("Pendulum-v1")  # Box(1,) actions
    policy = hapg.CategoricalMLPPolicy(3, 2, (4,), seed=0)
    with pytest.raises(EnvError, match="a categorical policy needs a Discrete action space"):
        rollout(env, policy, 10, 10, policy.get_params(), None, np.random.SeedSequence(0))


def test_a_refused_or_closed_sampler_says_so():
    import gc

    from hapg.sampling import WorkerError

    policy = hapg.GaussianMLPPolicy(4, 1, (), seed=0)
    with pytest.raises(ValueError, match="workers: expected 0 or more, got -1"):
        Sampler(CONTINUOUS_CARTPOLE_ID, policy, horizon=10, seed=0, workers=-1)
    gc.collect()  # its __del__ closes it: no AttributeError (pytest fails on one)
    sampler = Sampler(CONTINUOUS_CARTPOLE_ID, policy, horizon=10, seed=0, workers=0)
    sampler.close()
    with pytest.raises(WorkerError, match="the sampler is closed: close\\(\\) was called"):
        sampler.sample(10, policy.get_params())


@given(st.lists(st.integers(0, 40), max_size=12))
def test_step_index_and_starts_count_each_trajectory_from_zero(lengths):
    # The definitions the core's one call replaces (numpy's: five calls, slow on cold caches).
    n = sum(lengths)
    batch = Batch(obs=np.zeros((n, 1)), actions=np.zeros((n, 1)), rewards=np.zeros(n),
                  lengths=np.array(lengths, dtype=np.int64),
                  terminated=np.zeros(len(lengths), dtype=bool))  # fmt: skip
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)[: len(lengths)]
    np.testing.assert_array_equal(batch.starts, starts)
    expected = np.arange(n, dtype=np.int64) - np.repeat(starts, lengths)
    assert batch.step_index.dtype == np.int64
    np.testing.assert_array_equal(batch.step_index, expected)
    assert not batch.step_index.flags.writeable


def test_step_index_names_a_negative_length():
    with pytest.raises(ValueError, match="lengths: entry 1 is -2"):
        _core.step_index(np.array([3, -2], dtype=np.int64))
