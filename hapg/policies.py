"""MLP policies whose math runs in the Rust core (``hapg._core``).

Both policies share one flat parameter vector θ laid out layer by layer: the weight matrix
``W_l`` of shape ``(in, out)`` in row order, then its bias; the Gaussian's log-std comes last.

Every batched method takes the flat batch format of the core:

=========== ======================================= ======================================
argument    shape                                   meaning
=========== ======================================= ======================================
``obs``     ``(N, obs_dim)`` float64                one row per step
``actions`` ``(N, act_dim)`` float64 / ``(N,)`` int64 the action taken at that step
``weights`` ``(N,)`` float64                        Ψ_h, the step's return minus baseline
``lengths`` ``(n_traj,)`` int64, sum N              trajectories stored back to back
``v``       ``(d,)`` float64                        a direction in parameter space
=========== ======================================= ======================================

Lists are turned into arrays (a list of Python ints becomes int64, which the float arguments
refuse); arrays of another dtype are refused with a ``ValueError`` rather than converted silently.
"""

from __future__ import annotations

import itertools
import math
import numbers
import operator
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hapg import _core
from hapg._core import CategoricalStepper, GaussianStepper

FloatArray = NDArray[np.float64]


def _xavier_uniform_init(sizes: Sequence[int], rng: np.random.Generator) -> list[FloatArray]:
    """Xavier-uniform weights U(±sqrt(6 / (in + out))) and zero biases, layer by layer."""
    parts: list[FloatArray] = []
    for fan_in, fan_out in itertools.pairwise(sizes):
        bound = np.sqrt(6.0 / (fan_in + fan_out))
        parts.append(rng.uniform(-bound, bound, size=fan_in * fan_out))
        parts.append(np.zeros(fan_out))
    return parts


def _layer_widths(hidden_sizes: Sequence[int]) -> tuple[int, ...]:
    """The hidden widths as positive integers; a string or a float (``"64"``, ``2.7``) is an
    error, not a width read digit by digit or truncated."""
    if isinstance(hidden_sizes, (str, bytes)):
        raise ValueError(f"hidden_sizes: expected a sequence of integers, got {hidden_sizes!r}")
    return tuple(_count("hidden_sizes", h) for h in hidden_sizes)


def _count(name: str, value: int) -> int:
    """A positive integer argument (a width or a number of actions), named if it is not one."""
    try:
        count = operator.index(value)
    except TypeError:
        raise ValueError(f"{name}: expected a positive integer, got {value!r}") from None
    if count < 1:
        raise ValueError(f"{name}: expected a positive integer, got {count}")
    return count


def _as_array(x: ArrayLike) -> Any:
    """Arrays pass through untouched (the core checks their dtype); lists become arrays."""
    return x if isinstance(x, np.ndarray) else np.asarray(x)


def _as_observations(obs: ArrayLike) -> Any:
    """Observations to act on: an env's float32 observations (the cart-pole's) widen exactly
    to float64; anything else goes as :func:`_as_array` gives it, for the core to check."""
    array = _as_array(obs)
    return array.astype(np.float64) if array.dtype == np.float32 else array


class _MLPPolicy:
    """What both policies share: θ, and the batched calls into the core."""

    _core: _core.GaussianMLP | _core.CategoricalMLP

    @property
    def num_params(self) -> int:
        """d, the number of parameters."""
        return self._core.num_params

    @property
    def obs_dim(self) -> int:
        """Observation width."""
        return self._core.obs_dim

    def get_params(self) -> FloatArray:
        """A float64 copy of θ, shape (d,)."""
        return self._core.get_params()

    def set_params(self, theta: ArrayLike) -> None:
        """Replace θ; it must be a finite float64 array of shape (d,)."""
        self._core.set_params(_as_array(theta))

    def set_params_along(self, theta: ArrayLike, direction: ArrayLike, alpha: float) -> None:
        """Replace θ by ``theta + alpha * direction``, with the bits numpy gives it, in one
        pass and without temporaries; both of shape (d,), and the result finite."""
        self._core.set_params_along(_as_array(theta), _as_array(direction), float(alpha))

    def log_prob(self, obs: ArrayLike, actions: ArrayLike) -> FloatArray:
        """log π_θ(a_i | s_i) for every row, shape (N,)."""
        return self._core.log_prob(_as_array(obs), _as_array(actions))

    def grad(self, obs: ArrayLike, actions: ArrayLike, weights: ArrayLike) -> FloatArray:
        """Σ_i w_i ∇_θ log π_θ(a_i | s_i), shape (d,): eq. (6) of the paper before the 1/|M|."""
        return self._core.grad(_as_array(obs), _as_array(actions), _as_array(weights))

    def hvp(
        self, obs: ArrayLike, actions: ArrayLike, weights: ArrayLike, v: ArrayLike
    ) -> FloatArray:
        """Σ_i w_i ∇²_θ log π_θ(a_i | s_i) v, shape (d,), exact (one dual-number pass)."""
        return self._core.hvp(_as_array(obs), _as_array(actions), _as_array(weights), _as_array(v))

    def hapg_terms(
        self,
        obs: ArrayLike,
        actions: ArrayLike,
        weights: ArrayLike,
        lengths: ArrayLike,
        v: ArrayLike,
    ) -> tuple[FloatArray, FloatArray]:
        """The policy gradient and the HAPG correction of a batch, from one dual pass.

        Returns ``(g, delta)`` with ``g = Σ_i w_i ∇ℓ_i`` and ``delta = Σ_τ Δ(θ; τ, v)``, where
        eq. (14)–(15) of the paper give, for one trajectory τ with weights Ψ_h = w_h,
        ``Δ(θ; τ, v) = (∇log p(τ; θ)·v) Σ_{h∈τ} Ψ_h ∇ℓ_h + Σ_{h∈τ} Ψ_h ∇²ℓ_h v``.
        Both are sums; dividing by the number of trajectories is the caller's choice.
        """
        return self._core.hapg_terms(
            _as_array(obs),
            _as_array(actions),
            _as_array(weights),
            _as_array(lengths),
            _as_array(v),
        )

    def hapg_correction(
        self,
        obs: ArrayLike,
        actions: ArrayLike,
        weights: ArrayLike,
        lengths: ArrayLike,
        theta_prev: ArrayLike,
        v: ArrayLike,
        alphas: ArrayLike,
    ) -> FloatArray:
        """``Σ_τ Δ(θ_prev + a_τ v; τ, v)``: the HAPG correction with each trajectory at its own θ.

        Trajectory τ (of ``lengths``) is evaluated at θ(a_τ) = ``theta_prev + alphas[τ] * v``,
        the point HAPG sampled it at (eq. 15 with the paper's tuples (a, τ(a))). The policy's
        own θ is neither used nor changed. Equal, up to rounding, to calling
        :meth:`hapg_terms` on each trajectory after ``set_params(theta_prev + alphas[τ] * v)``
        and adding the deltas, in one call that spreads the trajectories over the threads.
        """
        return self._core.hapg_correction(
            _as_array(obs),
            _as_array(actions),
            _as_array(weights),
            _as_array(lengths),
            _as_array(theta_prev),
            _as_array(v),
            _as_array(alphas),
        )

    def importance_terms(
        self,
        obs: ArrayLike,
        actions: ArrayLike,
        rewards: ArrayLike,
        baseline: ArrayLike,
        lengths: ArrayLike,
        discount: float,
        theta_anchor: ArrayLike,
        *,
        per_decision: bool = False,
        clip: tuple[float, float] | None = None,
        self_normalize: bool = False,
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The importance-weighted correction's sums, for a batch sampled at the policy's θ.

        With ℓ_h(θ) = log π_θ(a_h | s_h), θ' = ``theta_anchor``, u_h = ``rewards``, b_h =
        ``baseline`` (both (N,)) and κ = ``discount``, per step h of trajectory j:

        - Ψ_h = Σ_{i≥h, i∈τ_j} κ^{i−h} u_i − b_h (u_h = γ^h r_h with κ = 1 gives the paper's
          from-start Ψ; u_h = r_h with κ = γ the reward-to-go);
        - log ω_j = Σ_{h∈τ_j} [ℓ_h(θ') − ℓ_h(θ)], so ω_j = p(τ_j | θ') / p(τ_j | θ);
        - log ω_{j,1:h} = Σ_{i≤h, i∈τ_j} [ℓ_i(θ') − ℓ_i(θ)].

        Returns ``(g_sum, a_sum, log_weights)``: ``g_sum = Σ_j Σ_h Ψ_h ∇ℓ_h(θ)`` and
        ``a_sum = Σ_j Σ_h Ψ̃_h ∇ℓ_h(θ')``, both (d,), where Ψ̃_h = ω_j Ψ_h by default, and
        with ``per_decision=True`` Ψ̃_h = Σ_{i≥h} κ^{i−h} ω_{j,1:i} u_i − ω_{j,1:h} b_h (each
        reward carries the ratio up to its own step, the baseline the ratio up to h: the
        unbiased G(PO)MDP form). ``log_weights`` is log ω_j, (n_traj,), or log ω_{j,1:h},
        (N,) with ``per_decision``, as defined: before the options below. For either form
        E[a_sum / B] = ∇J(θ'), and the correction is ``(g_sum − a_sum) / B``.

        Options, off by default because each biases the estimator: ``clip=(lo, hi)``
        (0 ≤ lo ≤ hi) clips every ω (ω_j or ω_{j,1:h}) to [lo, hi] before use;
        ``self_normalize=True`` (trajectory weights only, a ``ValueError`` with
        ``per_decision``) then divides every ω_j by their mean (1/B) Σ_j ω_j, computed with
        the largest log-weight taken out so that large weights do not overflow it.

        Two forward passes (at θ and θ') and two reverse passes (at θ seeded with Ψ, at θ'
        seeded with Ψ̃) per step. ω = exp(log ω) is formed only where it is used, and is not
        clamped: a log-weight of 800 comes back as 800, and its ω = inf makes ``a_sum``
        non-finite, for the caller to check. The policy's own θ is not changed.
        """
        return self._core.importance_terms(
            _as_array(obs),
            _as_array(actions),
            _as_array(rewards),
            _as_array(baseline),
            _as_array(lengths),
            discount,
            _as_array(theta_anchor),
            per_decision=per_decision,
            clip=clip,
            self_normalize=self_normalize,
        )

    def log_weights(
        self,
        obs: ArrayLike,
        actions: ArrayLike,
        lengths: ArrayLike,
        theta_anchor: ArrayLike,
        *,
        per_decision: bool = False,
    ) -> FloatArray:
        """The log importance weights of :meth:`importance_terms` alone (its two forward
        passes), for diagnostics: log ω_j = Σ_{h∈τ_j} [ℓ_h(θ') − ℓ_h(θ)], shape (n_traj,),
        or with ``per_decision=True`` log ω_{j,1:h}, shape (N,). The same bits as there.
        """
        return self._core.log_weights(
            _as_array(obs),
            _as_array(actions),
            _as_array(lengths),
            _as_array(theta_anchor),
            per_decision=per_decision,
        )

    def __getstate__(self) -> dict[str, Any]:
        return {"args": self._init_args(), "params": self.get_params()}

    def __setstate__(self, state: dict[str, Any]) -> None:
        obs_dim, out_dim, hidden = state["args"]
        self.hidden_sizes = tuple(hidden)
        self._core = self._new_core(obs_dim, out_dim, self.hidden_sizes)
        self.set_params(state["params"])

    def _init_args(self) -> tuple[Any, ...]:
        raise NotImplementedError

    def _new_core(self, *args: Any) -> Any:
        raise NotImplementedError


class GaussianMLPPolicy(_MLPPolicy):
    """Diagonal Gaussian policy: a tanh MLP gives the mean, a state-independent log-std λ.

    log π(a | s) = −½ Σ_j ((a_j − μ_j(s)) e^{−λ_j})² − Σ_j λ_j − (k/2) log 2π.

    Weights start Xavier-uniform from ``seed``, biases at zero and λ at ``log(init_std)``.
    """

    _core: _core.GaussianMLP

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden_sizes: Sequence[int] = (64, 64),
        init_std: float = 1.0,
        seed: int = 0,
    ) -> None:
        if (
            isinstance(init_std, bool)
            or not isinstance(init_std, numbers.Real)
            or not np.isfinite(init_std)
            or init_std <= 0
        ):
            raise ValueError(f"init_std: expected a positive finite number, got {init_std!r}")
        obs_dim, act_dim = _count("obs_dim", obs_dim), _count("act_dim", act_dim)
        self.hidden_sizes = _layer_widths(hidden_sizes)
        self._core = self._new_core(obs_dim, act_dim, self.hidden_sizes)
        rng = np.random.default_rng(seed)
        sizes = (obs_dim, *self.hidden_sizes, act_dim)
        # The C library's log: np.log's last bits differ on CPUs with AVX-512.
        log_std = np.full(act_dim, math.log(init_std))
        self.set_params(np.concatenate([*_xavier_uniform_init(sizes, rng), log_std]))

    @property
    def act_dim(self) -> int:
        """Action width k."""
        return self._core.act_dim

    def mode(self, obs: ArrayLike) -> FloatArray:
        """The mean action: shape (act_dim,) for one observation, (N, act_dim) for a batch."""
        return self._core.mode(_as_observations(obs))

    def sample(self, obs: ArrayLike, rng: np.random.Generator) -> FloatArray:
        """μ(s) + e^λ ⊙ z with z ~ N(0, I); shaped like :meth:`mode`.

        z comes from ``rng``'s bit generator by the Box–Muller transform, drawn in the core:
        the same ``rng`` state gives the same actions, but not the numbers that
        ``rng.standard_normal`` would have given.
        """
        return self._core.sample(_as_observations(obs), rng)

    def stepper(
        self,
        rng: np.random.Generator,
        low: NDArray[np.float64],
        high: NDArray[np.float64],
        capacity: int = 0,
    ) -> GaussianStepper:
        """The sampler's step, one core call per env step, for one rollout.

        ``stepper.step(obs)`` keeps the observation, draws the action :meth:`sample` would
        draw from ``rng`` at the policy's current θ, keeps it unclipped, and returns it clipped
        to ``[low, high]`` (float64 ``(act_dim,)`` arrays) for the env. ``stepper.take()``
        returns the observations ``(n, obs_dim)`` and the unclipped actions ``(n, act_dim)``
        kept so far. ``capacity`` reserves room for that many steps.

        ``stepper.episode(env.step, obs, horizon)`` runs a whole episode from its first
        observation: ``step`` then ``env.step`` until ``terminated``, ``truncated`` or the
        horizon. It returns the rewards, whether the episode ended by ``terminated``, and the
        seconds spent in ``env.step``; an observation that is not finite raises
        :class:`hapg.sampling.NonFiniteObservation`, naming its step.

        Against a numpy row write and a call to :meth:`sample` per step, it looks up the
        generator and the bounds once per rollout, and the episode's loop runs in the core
        (``benchmarks/profile_iteration.py`` times the rollout outside ``env.step``).
        """
        if operator.index(capacity) < 0:
            raise ValueError(f"capacity: expected 0 or more steps, got {capacity}")
        return self._core.stepper(rng, low, high, capacity)

    def _init_args(self) -> tuple[Any, ...]:
        return (self.obs_dim, self.act_dim, self.hidden_sizes)

    def _new_core(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...]) -> Any:
        return _core.GaussianMLP(obs_dim, act_dim, list(hidden))


class CategoricalMLPPolicy(_MLPPolicy):
    """Categorical policy whose logits come from a tanh MLP.

    log π(a | s) = o_a(s) − logsumexp(o(s)). Weights start Xavier-uniform from ``seed`` and
    biases at zero.
    """

    _core: _core.CategoricalMLP

    def __init__(
        self,
        obs_dim: int,
        n_actions: int,
        hidden_sizes: Sequence[int] = (64, 64),
        seed: int = 0,
    ) -> None:
        obs_dim, n_actions = _count("obs_dim", obs_dim), _count("n_actions", n_actions)
        self.hidden_sizes = _layer_widths(hidden_sizes)
        self._core = self._new_core(obs_dim, n_actions, self.hidden_sizes)
        rng = np.random.default_rng(seed)
        sizes = (obs_dim, *self.hidden_sizes, n_actions)
        self.set_params(np.concatenate(_xavier_uniform_init(sizes, rng)))

    @property
    def n_actions(self) -> int:
        """Number of actions."""
        return self._core.n_actions

    def probs(self, obs: ArrayLike) -> FloatArray:
        """Action probabilities: shape (n_actions,) for one observation, (N, n_actions) for a batch."""
        return self._core.probs(_as_observations(obs))

    def mode(self, obs: ArrayLike) -> Any:
        """The most likely action: an int for one observation, int64 (N,) for a batch."""
        return self._core.mode(_as_observations(obs))

    def sample(self, obs: ArrayLike, rng: np.random.Generator) -> Any:
        """An action per observation, by inverse CDF with one uniform draw from ``rng``'s bit
        generator each (drawn in the core)."""
        return self._core.sample(_as_observations(obs), rng)

    def stepper(self, rng: np.random.Generator, capacity: int = 0) -> CategoricalStepper:
        """The sampler's step, one core call per env step, for one rollout: what
        :meth:`GaussianMLPPolicy.stepper` gives for a Gaussian policy.

        ``stepper.step(obs)`` keeps the observation, draws the action (an int) that
        :meth:`sample` would draw from ``rng`` at the policy's current θ, keeps it, and returns
        it. ``stepper.take()`` returns the observations ``(n, obs_dim)`` and the actions
        (int64 ``(n,)``) kept so far, and ``stepper.episode(env.step, obs, horizon)`` runs a
        whole episode. ``capacity`` reserves room for that many steps.
        """
        if operator.index(capacity) < 0:
            raise ValueError(f"capacity: expected 0 or more steps, got {capacity}")
        return self._core.stepper(rng, capacity)

    def _init_args(self) -> tuple[Any, ...]:
        return (self.obs_dim, self.n_actions, self.hidden_sizes)

    def _new_core(self, obs_dim: int, n_actions: int, hidden: tuple[int, ...]) -> Any:
        return _core.CategoricalMLP(obs_dim, n_actions, list(hidden))


#: Either policy: what the sampler, the estimators and the algorithms take.
Policy = GaussianMLPPolicy | CategoricalMLPPolicy
