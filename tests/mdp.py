"""Small finite-horizon MDPs whose objective is known exactly, for the estimator tests.

An MDP here has S states, A actions and horizon H: an initial distribution ρ (S,), transitions
P (S, A, S + 1) whose last column is the probability that the episode *terminates* after the
step, and rewards r (S, A) in [−1, 1]. A trajectory runs until it terminates or has taken H
steps; it is never bootstrapped. The policy is a categorical MLP on one-hot states.

Every trajectory τ with non-zero dynamics probability is enumerated once
(:func:`enumerate_trajectories`), so that for any θ

    p_θ(τ) = ρ(s_0) Π_h π_θ(a_h | s_h) P(s_{h+1} | s_h, a_h)     and     J(θ) = Σ_τ p_θ(τ) R(τ),

R(τ) = Σ_h γ^h r_h, are exact sums with no sampling. The policy's probabilities come from the
numpy reference (``reference.mlp``), not from hapg's core, and every function on θ here is
written so that it also takes a *complex* θ: the derivatives of J are then taken by the
complex step, ∂J/∂θ_k = Im J(θ + i·h·e_k) / h, which has no subtractive cancellation, so with
h = 1e-30 its truncation error (h²·|∂³J| / 6 ≈ 1e-60) is nil and the result is exact up to the
rounding of J itself (:func:`complex_step_gradient`). ∇²J·v is the central difference of that
exact gradient along v, Richardson-extrapolated, with ``reference.richardson``'s a-posteriori
error bound (:func:`hessian_vector_product`).
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import reference
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from numpy.typing import NDArray

from hapg.batch import Batch

EPS = np.finfo(float).eps
COMPLEX_STEP = 1e-30


@dataclass(frozen=True)
class FiniteMDP:
    """ρ (S,), P (S, A, S + 1) with termination in the last column, r (S, A), horizon H."""

    rho: NDArray[np.float64]
    transitions: NDArray[np.float64]
    rewards: NDArray[np.float64]
    horizon: int

    @property
    def n_states(self) -> int:
        return len(self.rho)

    @property
    def n_actions(self) -> int:
        return self.rewards.shape[1]


def _normalize(weights: NDArray[np.float64], axis: int = -1) -> NDArray[np.float64]:
    """Rows of non-negative weights made into distributions (uniform where a row is all 0)."""
    total = weights.sum(axis=axis, keepdims=True)
    uniform = np.ones_like(weights) / weights.shape[axis]
    return np.where(total > 0, weights / np.where(total > 0, total, 1.0), uniform)


def shapes(
    max_states: int = 3, max_actions: int = 3, max_horizon: int = 3, max_paths: int = 216
) -> list[tuple[int, int, int]]:
    """Every (S, A, H) with S ≤ max_states, 2 ≤ A ≤ max_actions, H ≤ max_horizon and
    (S·A)^H ≤ ``max_paths``, so that enumeration stays cheap."""
    return [
        (s, a, h)
        for s, a, h in itertools.product(
            range(1, max_states + 1), range(2, max_actions + 1), range(1, max_horizon + 1)
        )
        if (s * a) ** h <= max_paths
    ]


@st.composite
def mdps(
    draw: st.DrawFn,
    shape: tuple[int, int, int] | None = None,
    termination: bool | None = None,
) -> FiniteMDP:
    """A random MDP of ``shape`` (S, A, H), or of one drawn from :func:`shapes`.

    ``termination``: True allows early termination, False never, None lets Hypothesis choose.
    Probabilities are drawn as non-negative weights (zeros included, which removes
    trajectories) and normalized; rewards lie in [−1, 1].
    """
    # One sampled_from over the allowed shapes: S, A and H drawn as separate integers came out
    # heavily skewed towards the smallest.
    n_states, n_actions, horizon = shape if shape is not None else draw(st.sampled_from(shapes()))
    terminates = draw(st.booleans()) if termination is None else termination
    unit = st.floats(0.0, 1.0)
    rho = _normalize(draw(hnp.arrays(np.float64, n_states, elements=unit)))
    weights = draw(hnp.arrays(np.float64, (n_states, n_actions, n_states + 1), elements=unit))
    if not terminates:
        weights[..., -1] = 0.0
    transitions = _normalize(weights)
    rewards = draw(hnp.arrays(np.float64, (n_states, n_actions), elements=st.floats(-1.0, 1.0)))
    return FiniteMDP(rho, transitions, rewards, horizon)


def random_mdp(
    rng: np.random.Generator, n_states: int, n_actions: int, horizon: int, terminates: bool
) -> FiniteMDP:
    """The same family as :func:`mdps`, from a numpy generator (for fixed-seed tests)."""
    weights = rng.uniform(size=(n_states, n_actions, n_states + 1))
    if not terminates:
        weights[..., -1] = 0.0
    return FiniteMDP(
        rho=_normalize(rng.uniform(size=n_states)),
        transitions=_normalize(weights),
        rewards=rng.uniform(-1.0, 1.0, size=(n_states, n_actions)),
        horizon=horizon,
    )


@dataclass(frozen=True)
class Trajectories:
    """Every trajectory of an MDP with positive dynamics probability, padded to (T, H).

    ``dynamics[j]`` = ρ(s_0) Π_h P(s_{h+1} | s_h, a_h), including the probability of
    terminating after the last step of a terminated trajectory; a trajectory that reaches H
    steps sums over whatever happens next, so that factor is 1.
    """

    n_states: int
    states: NDArray[np.int64]
    actions: NDArray[np.int64]
    rewards: NDArray[np.float64]
    mask: NDArray[np.bool_]
    lengths: NDArray[np.int64]
    terminated: NDArray[np.bool_]
    dynamics: NDArray[np.float64]

    def __len__(self) -> int:
        return len(self.lengths)

    def batch(self, j: int, alpha: float | None = None) -> Batch:
        """Trajectory j alone, as the sampler would return it (one-hot observations)."""
        length = int(self.lengths[j])
        return Batch(
            obs=np.eye(self.n_states)[self.states[j, :length]],
            actions=self.actions[j, :length].copy(),
            rewards=self.rewards[j, :length].copy(),
            lengths=np.array([length], dtype=np.int64),
            terminated=np.array([self.terminated[j]]),
            alphas=None if alpha is None else np.array([alpha], dtype=np.float64),
        )

    def probabilities(self, table: NDArray) -> NDArray:
        """p(τ) for every trajectory under the policy whose π(a|s) is ``table`` (S, A).

        Complex-safe: ``table`` may be complex (for the complex step)."""
        per_step = np.where(self.mask, table[self.states, self.actions], 1.0)
        return self.dynamics * np.prod(per_step, axis=1)

    def discounted_returns(self, gamma: float) -> NDArray[np.float64]:
        """R(τ) = Σ_h γ^h r_h for every trajectory."""
        return self.rewards @ gamma ** np.arange(self.states.shape[1], dtype=np.float64)


def enumerate_trajectories(mdp: FiniteMDP) -> Trajectories:
    """All trajectories of ``mdp`` with positive dynamics probability, depth first."""
    horizon, n_states = mdp.horizon, mdp.n_states
    found: list[tuple[list[int], list[int], bool, float]] = []

    def extend(states: list[int], actions: list[int], prob: float) -> None:
        s = states[-1]
        for a in range(mdp.n_actions):
            if len(states) == horizon:
                found.append((states, [*actions, a], False, prob))
                continue
            stop = mdp.transitions[s, a, n_states]
            if stop > 0:
                found.append((states, [*actions, a], True, prob * stop))
            for s_next in range(n_states):
                step = mdp.transitions[s, a, s_next]
                if step > 0:
                    extend([*states, s_next], [*actions, a], prob * step)

    for s0 in range(n_states):
        if mdp.rho[s0] > 0:
            extend([s0], [], float(mdp.rho[s0]))

    count = len(found)
    states = np.zeros((count, horizon), dtype=np.int64)
    actions = np.zeros((count, horizon), dtype=np.int64)
    rewards = np.zeros((count, horizon))
    mask = np.zeros((count, horizon), dtype=bool)
    lengths = np.zeros(count, dtype=np.int64)
    terminated = np.zeros(count, dtype=bool)
    dynamics = np.zeros(count)
    for j, (ss, aa, term, prob) in enumerate(found):
        length = len(aa)
        states[j, :length], actions[j, :length] = ss, aa
        rewards[j, :length] = mdp.rewards[ss, aa]
        mask[j, :length] = True
        lengths[j], terminated[j], dynamics[j] = length, term, prob
    return Trajectories(n_states, states, actions, rewards, mask, lengths, terminated, dynamics)


def policy_table(theta: NDArray, sizes: Sequence[int]) -> NDArray:
    """π_θ(a | s) for every one-hot state, (S, A), by the numpy reference MLP; complex-safe
    (softmax without the max shift, which the bounded logits here do not need)."""
    logits = reference.mlp(theta, sizes, np.eye(sizes[0]))
    exp = np.exp(logits)
    return exp / exp.sum(axis=1, keepdims=True)


def objective(
    trajectories: Trajectories, sizes: Sequence[int], gamma: float
) -> Callable[[NDArray], NDArray]:
    """θ ↦ J(θ) = Σ_τ p_θ(τ) Σ_h γ^h r_h, exact, complex-safe."""
    returns = trajectories.discounted_returns(gamma)

    def value(theta: NDArray) -> NDArray:
        return trajectories.probabilities(policy_table(theta, sizes)) @ returns

    return value


def complex_step_gradient(f: Callable[[NDArray], NDArray], x: NDArray[np.float64]) -> NDArray:
    """∇f(x) by the complex step: exact up to the rounding of f (no truncation, no cancellation).

    ``f`` may return a scalar or an array; the result has shape (len(x), *f's shape) for an
    array (the Jacobian's transpose) and (len(x),) for a scalar.
    """
    rows = []
    for k in range(len(x)):
        shifted = x.astype(np.complex128)
        shifted[k] += 1j * COMPLEX_STEP
        rows.append(np.imag(f(shifted)) / COMPLEX_STEP)
    return np.array(rows)


def hessian_vector_product(
    f: Callable[[NDArray], NDArray], x: NDArray[np.float64], v: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """∇²f(x)·v and a per-coordinate bound on its error.

    The directional derivative along v of the complex-step gradient, by
    ``reference.richardson`` (central differences at steps h, h/2, h/4, extrapolated twice):
    its bound is the change between the two extrapolations plus 3ε·max|∇f|/(h/4).
    """
    return reference.richardson(lambda y: complex_step_gradient(f, y), x, v)


def all_pairs(count: int) -> itertools.product[tuple[int, int]]:
    """Every ordered pair (i, j) of trajectory indices."""
    return itertools.product(range(count), repeat=2)
