"""Ψ_h, the per-step weights of the policy-gradient estimators (docs/algorithms.md).

Two conventions, named for what they sum:

* ``"from_start"``: Ψ_h = Σ_{i≥h} γ^i r_i, discounted from the start of the episode. This is
  the paper's choice (eq. 6 and 31): with it, g(θ; τ) is an unbiased estimate of ∇J(θ) for
  J(θ) = E[Σ_h γ^h r_h], and the HAPG correction is unbiased for the gradient difference.
* ``"reward_to_go"``: Ψ_h = Σ_{i≥h} γ^{i−h} r_i, discounted from step h, as garage computes it
  (the library the paper's experiments ran on). For γ < 1 it is *not* the gradient of any
  objective (Nota & Thomas, AAMAS 2020); for γ = 1 the two coincide.

A baseline b(s_h) is subtracted in either case (eq. 31). Any b that does not depend on the
action at step h or later keeps both estimators' expectations unchanged.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import NDArray

from hapg import _core
from hapg.batch import Batch

PsiKind = Literal["from_start", "reward_to_go"]
PSI_KINDS: tuple[PsiKind, ...] = ("from_start", "reward_to_go")


def discounted_returns(batch: Batch, gamma: float, kind: PsiKind) -> NDArray[np.float64]:
    """Ψ_h for every step of ``batch`` (no baseline), shape (N,).

    Computed by the backward recursion G_h = r_h + γ G_{h+1} within each trajectory, which
    avoids dividing by γ^h; ``"from_start"`` then multiplies G_h by γ^h.
    """
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma: expected a discount in [0, 1], got {gamma!r}")
    if kind not in PSI_KINDS:
        raise ValueError(f"psi: expected one of {PSI_KINDS}, got {kind!r}")
    to_go = _core.reward_to_go(batch.rewards, batch.lengths, gamma)  # the recursion, in Rust
    if kind == "reward_to_go":
        return to_go
    return to_go * discount_powers(gamma, batch.step_index)


def discount_powers(gamma: float, step_index: NDArray[np.int64]) -> NDArray[np.float64]:
    """γ^h for each step index h, the same bits on every CPU.

    Python's float power (the C library's ``pow``) over the batch's distinct h, looked up per
    step. ``np.power`` is not used: on a CPU with AVX-512, numpy takes a vectorized path whose
    last bits differ from ``pow``'s for about one h in twenty, and a run's numbers would then
    depend on the machine it ran on (tests/test_golden.py checks this).
    """
    if len(step_index) == 0:
        return np.zeros(0)
    return _discount_table(gamma, int(np.max(step_index)) + 1)[step_index]


_DISCOUNT_TABLES: dict[float, NDArray[np.float64]] = {}


def _discount_table(gamma: float, length: int) -> NDArray[np.float64]:
    """γ^0, …, γ^(length − 1) or more, each ``gamma**h``, kept per γ: a run asks for the
    same table every iteration, and 500 Python powers are a tenth of a millisecond."""
    table = _DISCOUNT_TABLES.get(gamma)
    if table is None or len(table) < length:
        table = np.array([gamma**h for h in range(length)], dtype=np.float64)
        table.flags.writeable = False
        _DISCOUNT_TABLES[gamma] = table
    return table


def reward_terms(batch: Batch, gamma: float, kind: PsiKind) -> tuple[NDArray[np.float64], float]:
    """(u, κ) with Ψ_h = Σ_{i≥h} κ^{i−h} u_i within each trajectory: u_h = γ^h r_h and κ = 1
    for ``"from_start"``, u_h = r_h and κ = γ for ``"reward_to_go"``. The importance-weighted
    correction takes Ψ in this form, to weigh each reward by the ratio up to its own step."""
    if kind == "from_start":
        return batch.rewards * discount_powers(gamma, batch.step_index), 1.0
    return batch.rewards.astype(np.float64), float(gamma)


def center_and_scale(psi: NDArray[np.float64], eps: float = 1e-8) -> NDArray[np.float64]:
    """(Ψ − mean) / (std + eps) over the batch, garage's ``center_adv``.

    Divides by the standard deviation, not the variance (a defect of one garage version).
    """
    return (psi - psi.mean()) / (psi.std() + eps)
