"""An independent numpy implementation of the policies' math, for the tests to compare with.

It reads θ in the layout that docs/guide/policy-core.md gives: per layer W (in, out) in row order, then the
bias; the Gaussian's log-std last.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import numpy as np


def unpack(theta: np.ndarray, sizes: Sequence[int]) -> tuple[list, np.ndarray]:
    """Splits θ into [(W, b), …] and the remainder (the Gaussian's log-std, or nothing)."""
    layers, at = [], 0
    for fan_in, fan_out in itertools.pairwise(sizes):
        w = theta[at : at + fan_in * fan_out].reshape(fan_in, fan_out)
        at += fan_in * fan_out
        layers.append((w, theta[at : at + fan_out]))
        at += fan_out
    return layers, theta[at:]


def mlp(theta: np.ndarray, sizes: Sequence[int], obs: np.ndarray) -> np.ndarray:
    layers, _ = unpack(theta, sizes)
    h = obs
    for i, (w, b) in enumerate(layers):
        h = h @ w + b
        if i + 1 < len(layers):
            h = np.tanh(h)
    return h


def gaussian_log_prob(theta, sizes, obs, actions) -> np.ndarray:
    mean = mlp(theta, sizes, obs)
    _, log_std = unpack(theta, sizes)
    z = (actions - mean) * np.exp(-log_std)
    k = actions.shape[1]
    return -0.5 * np.sum(z**2, axis=1) - np.sum(log_std) - 0.5 * k * np.log(2 * np.pi)


def categorical_log_prob(theta, sizes, obs, actions) -> np.ndarray:
    logits = mlp(theta, sizes, obs)
    m = logits.max(axis=1, keepdims=True)
    lse = m[:, 0] + np.log(np.exp(logits - m).sum(axis=1))
    return logits[np.arange(len(actions)), actions] - lse


def richardson(f, x: np.ndarray, u: np.ndarray, h: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Directional derivative of f at x along u by Richardson-extrapolated central differences.

    Returns the estimate and an a-posteriori bound on its error: the change between the
    extrapolations from steps (h, h/2) and (h/2, h/4), whose truncation errors are O(h⁴), plus
    the rounding error 3·ε·max|f|/h of the differences themselves.
    """

    def central(step: float) -> np.ndarray:
        return (np.asarray(f(x + step * u)) - np.asarray(f(x - step * u))) / (2 * step)

    d1, d2, d3 = central(h), central(h / 2), central(h / 4)
    r1, r2 = (4 * d2 - d1) / 3, (4 * d3 - d2) / 3
    size = np.max(np.abs(np.asarray(f(x)))) + 1.0
    rounding = 3 * np.finfo(float).eps * size / (h / 4)
    return r2, np.abs(r1 - r2) + rounding


def gradient_magnitude(theta, sizes, obs, actions, kind: str) -> np.ndarray:
    """Per row, entry by entry, a bound on the sizes of the terms that any float64 evaluation
    of ∇ℓ adds up, shape (N, d): backpropagation with every factor replaced by its absolute
    value, and every value that carries the forward pass's rounding widened by the size of that
    rounding (a first-order running error bound, Higham, Accuracy and Stability of Numerical
    Algorithms, §3.3). A pass that rounds each of its at most k operations on a path errs by at
    most about k·ε times this, in any order of summation, even where ∇ℓ itself is far smaller
    than its terms (a residual a − μ near 0, a softmax near one-hot, a hidden unit whose
    back-propagated terms cancel), which a bound of k·ε·|∇ℓ| misses.
    """
    layers, log_std = unpack(theta, sizes)
    # Forward: h_l and F_l, the size of the rounding errors z_l carries in units of k·ε
    # (tanh is 1-Lipschitz, so an error in z_l is at most as large in h_l).
    hs, errs = [np.asarray(obs, dtype=np.float64)], [np.zeros_like(obs, dtype=np.float64)]
    for i, (w, b) in enumerate(layers):
        z = hs[-1] @ w + b
        err = (np.abs(hs[-1]) + errs[-1]) @ np.abs(w) + np.abs(b)
        if i + 1 < len(layers):
            z = np.tanh(z)
            err = err + np.abs(z)  # tanh's own rounding, a few ulp of its value
        hs.append(z)
        errs.append(err)
    out, out_err = hs[-1], errs[-1]
    n = len(out)
    if kind == "gaussian":
        inv_var = np.exp(-2.0 * log_std)
        diff = np.abs(actions - out)
        reach = diff + out_err + np.abs(actions) + np.abs(out)  # a − μ and its rounding
        residual = reach * inv_var
        log_std_part = diff * (diff + 2.0 * reach) * inv_var + 1.0
    else:
        logits = out - out.max(axis=1, keepdims=True)
        p = np.exp(logits) / np.exp(logits).sum(axis=1, keepdims=True)
        onehot = np.zeros_like(p)
        onehot[np.arange(n), actions] = 1.0
        residual = onehot + p + 2.0 * p * out_err.max(axis=1, keepdims=True)
        log_std_part = np.zeros((n, 0))
    parts: list[np.ndarray] = []
    back = residual  # the size of ∂ℓ/∂z_l's terms
    for i in range(len(layers) - 1, -1, -1):
        w, _ = layers[i]
        h_in = np.abs(hs[i]) + errs[i]
        parts.insert(0, back)  # the bias
        parts.insert(0, (h_in[:, :, None] * back[:, None, :]).reshape(n, -1))  # W, row order
        if i > 0:
            h = np.abs(hs[i])
            slope = 1.0 + h * h + 2.0 * h * (errs[i] + h)  # 1 − h² and its rounding
            back = (back @ np.abs(w).T) * slope
    return np.concatenate([*parts, log_std_part], axis=1)
