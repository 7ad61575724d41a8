"""The flat batch of complete trajectories that the sampler returns and the estimators read.

Trajectories are stored back to back, as garage's EpisodeBatch stores them (docs/guide/policy-core.md):

================ ====================================== ==========================================
field            shape                                  meaning
================ ====================================== ==========================================
``obs``          ``(N, obs_dim)`` float64               s_h, one row per env step
``actions``      ``(N, act_dim)`` float64 / ``(N,)``     a_h as sampled (Gaussian actions are kept
                 int64                                  unclipped: their log-prob is what counts)
``rewards``      ``(N,)`` float64                       r_h returned by ``env.step``
``lengths``      ``(n,)`` int64, sum N                  steps of each trajectory
``terminated``   ``(n,)`` bool                          ended by ``terminated`` (else: horizon)
``alphas``       ``(n,)`` float64 or ``None``           the interpolation point a_j of each
                                                        trajectory, when it ran at θ + a_j v
================ ====================================== ==========================================

Every step in a batch is a system probe: N is what the batch cost.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

from hapg import _core

Actions = NDArray[np.float64] | NDArray[np.int64]  # Gaussian or categorical


@dataclass(frozen=True)
class Batch:
    """Complete trajectories stored flat; see the module docstring for the fields."""

    obs: NDArray[np.float64]
    actions: Actions
    rewards: NDArray[np.float64]
    lengths: NDArray[np.int64]
    terminated: NDArray[np.bool_]
    alphas: NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        n_steps = int(self.lengths.sum())
        for name in ("obs", "actions", "rewards"):
            if len(getattr(self, name)) != n_steps:
                raise ValueError(
                    f"{name}: expected {n_steps} rows (the sum of lengths), "
                    f"got {len(getattr(self, name))}"
                )
        if len(self.terminated) != len(self.lengths):
            raise ValueError("terminated: expected one flag per trajectory")
        if self.alphas is not None and len(self.alphas) != len(self.lengths):
            raise ValueError("alphas: expected one interpolation point per trajectory")

    @property
    def n_steps(self) -> int:
        """N, the number of env steps (system probes) in the batch."""
        return len(self.rewards)

    @property
    def n_trajectories(self) -> int:
        """The number of trajectories."""
        return len(self.lengths)

    # The two index arrays below are computed once per batch (an iteration reads step_index
    # for Ψ, the baseline's prediction and its fit) and are read-only, as the batch is.

    # Each in as few calls as can make it: the first reads of an iteration come just after
    # the env's steps have filled the caches, where each numpy call is slow. There, the numpy
    # form of step_index (five calls) took 25–44 µs and the core's one call 5–10 µs (medians
    # of three runs of `python benchmarks/first_reads.py`, Reacher IS-MBPG).

    @cached_property
    def starts(self) -> NDArray[np.int64]:
        """Row index where each trajectory starts, shape (n,)."""
        lengths = self.lengths.astype(np.int64, copy=False)
        starts = np.cumsum(lengths) - lengths
        starts.flags.writeable = False
        return starts

    @cached_property
    def step_index(self) -> NDArray[np.int64]:
        """The 0-based step h of every row within its trajectory, shape (N,)."""
        index = _core.step_index(np.ascontiguousarray(self.lengths, dtype=np.int64))
        index.flags.writeable = False
        return index

    def episode_returns(self) -> NDArray[np.float64]:
        """Undiscounted return Σ_h r_h of each trajectory, shape (n,)."""
        return np.add.reduceat(self.rewards, self.starts) if self.n_steps else np.zeros(0)

    def trajectory(self, j: int) -> slice:
        """Rows of trajectory ``j``."""
        start = int(self.starts[j])
        return slice(start, start + int(self.lengths[j]))

    @staticmethod
    def concatenate(batches: list[Batch]) -> Batch:
        """One batch holding the trajectories of ``batches`` in order."""
        alphas = None
        if all(b.alphas is not None for b in batches):
            alphas = np.concatenate([b.alphas for b in batches])  # type: ignore[misc]
        # Every part's actions have one dtype (the policy's), which numpy's stubs cannot see.
        actions: Actions = np.concatenate([b.actions for b in batches])  # type: ignore[assignment]
        return Batch(
            obs=np.concatenate([b.obs for b in batches]),
            actions=actions,
            rewards=np.concatenate([b.rewards for b in batches]),
            lengths=np.concatenate([b.lengths for b in batches]),
            terminated=np.concatenate([b.terminated for b in batches]),
            alphas=alphas,
        )
