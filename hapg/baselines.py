"""garage's linear feature baseline (design.md §2).

Features of step h with observation o: φ = [c, c², t, t², t³, 1] with c = clip(o, −10, 10) and
t = h / 100. The weights are a ridge fit w = lstsq(ΦᵀΦ + λI, Φᵀy) to the Ψ targets, with λ =
1e-5 multiplied by 10 until the fit is finite. Predictions are zero until the first fit. The
algorithms fit it *after* using it on a batch, so each batch is weighed by a baseline fitted on
earlier data, which keeps the estimators unbiased.

Because the next batch does not need the fit until it comes back, the algorithms hand a batch
over with :meth:`LinearFeatureBaseline.defer_fit`, and the fit runs when the weights are next
read: usually when the next batch's first part is weighed while the last worker finishes its
trajectory (a core is idle then). Every read of the weights completes a deferred fit first, so
the weights are the same, bit for bit, as with an immediate fit.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from hapg.batch import Batch


def linear_features(obs: NDArray[np.float64], step_index: NDArray[np.int64]) -> NDArray[np.float64]:
    """φ for each row: shape (N, 2·obs_dim + 4)."""
    clipped = np.clip(obs, -10.0, 10.0)
    t = (step_index.astype(np.float64) / 100.0)[:, None]
    return np.concatenate([clipped, clipped**2, t, t**2, t**3, np.ones_like(t)], axis=1)


class LinearFeatureBaseline:
    """b(s_h) = φ(s_h, h)·w, refitted on each batch after it is used."""

    def __init__(self, reg_coeff: float = 1e-5) -> None:
        self.reg_coeff = reg_coeff
        self._weights: NDArray[np.float64] | None = None
        self._deferred: tuple[Batch, NDArray[np.float64]] | None = None

    @property
    def weights(self) -> NDArray[np.float64] | None:
        """w, or None before the first fit (a deferred fit is completed first)."""
        self.fit_deferred()
        return self._weights

    def predict(self, batch: Batch) -> NDArray[np.float64]:
        """b for every step of ``batch``, shape (N,); zeros before the first fit."""
        weights = self.weights
        if weights is None:
            return np.zeros(batch.n_steps)
        return np.einsum("ni,i->n", linear_features(batch.obs, batch.step_index), weights)

    def defer_fit(self, batch: Batch, targets: NDArray[np.float64]) -> None:
        """:meth:`fit`, run later: by :meth:`fit_deferred`, or by the next read of the weights."""
        self.fit_deferred()
        self._deferred = (batch, targets)

    def fit_deferred(self) -> None:
        """Run the fit that :meth:`defer_fit` put off, if there is one."""
        if self._deferred is not None:
            batch, targets = self._deferred
            self._deferred = None
            self.fit(batch, targets)

    def fit(self, batch: Batch, targets: NDArray[np.float64]) -> None:
        """Ridge-fit the weights to ``targets`` (one per step of ``batch``)."""
        self.fit_deferred()  # an earlier fit is the fallback if this one fails
        features = linear_features(batch.obs, batch.step_index)
        # einsum's own loops rather than BLAS: a multithreaded OpenBLAS call leaves its threads
        # spinning for a while afterwards, taking the cores from the sampler's workers just as
        # the next batch starts (benchmarks/bench_sampling.py saw the main process burn 47 % of
        # a core that way). The products are small (N × 38² for Walker2d), so one core suffices.
        gram = np.einsum("ni,nj->ij", features, features)
        rhs = np.einsum("ni,n->i", features, targets)
        reg = self.reg_coeff
        for _ in range(5):
            weights = np.asarray(
                np.linalg.lstsq(gram + reg * np.eye(len(gram)), rhs, rcond=None)[0], np.float64
            )
            if np.all(np.isfinite(weights)):
                self._weights = weights
                return
            reg *= 10.0
        # garage keeps its previous fit when every regularisation fails; so does hapg.

    def get_state(self) -> dict[str, NDArray[np.float64]]:
        """The fitted weights, for a checkpoint (empty before the first fit)."""
        weights = self.weights
        return {} if weights is None else {"weights": weights.copy()}

    def set_state(self, state: dict[str, NDArray[np.float64]]) -> None:
        """Restore what :meth:`get_state` returned."""
        self._deferred = None
        self._weights = None if "weights" not in state else np.asarray(state["weights"])
