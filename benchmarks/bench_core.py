"""Benchmark the hapg Rust core against PyTorch and JAX on the paper's policy networks.

What it measures, for the Gaussian MLP policies of Shen et al. (ICML 2019) -- Swimmer
(8 -> 32 -> 32 -> 2), Walker2d (17 -> 64 -> 64 -> 6) and Humanoid (348 -> 100 -> 50 -> 25 -> 17)
-- at batch sizes N = 1, 500, 5000 and 50000 (trajectories of 500 steps):

* hapg ``log_prob``, ``grad`` and ``hapg_terms`` (the policy gradient g and the HAPG
  correction delta from one dual-number pass), with all of hapg's threads;
* the same (g, delta) in PyTorch (CPU, float64, two threads) written two ways -- with
  ``torch.func`` (jvp over grad) and with double backward (``create_graph=True``) -- and the
  faster of the two reported as "torch"; torch's plain gradient is timed for reference;
* the same (g, delta) in JAX (CPU, float64, jit-compiled, compile time excluded);
* the importance-weighted (IS) correction's ``importance_terms`` -- (g, a) and the
  log-weights, trajectory and per-decision weights -- against the same quantity in PyTorch
  (two forward passes with a graph, two backward passes) and in JAX (two ``jax.vjp``, jit),
  next to ``hapg_terms`` on the same batch;
* single-observation ``sample`` and ``mode`` next to a PyTorch forward pass of the same net;
* the linear baseline's ridge fit (``hapg._core.linear_baseline_fit``, one core) on the
  features of Walker2d's and Humanoid's observations (38 and 700 features) at 500 and 5000
  rows, against numpy: ``lstsq`` on ΦᵀΦ + λI with the Gram matrix from numpy's BLAS, and the
  same with the Gram matrix from ``einsum`` (the Python baseline hapg had before);
* a numpy float64 GEMM rate, as the machine's ceiling.

Before timing, every cell checks that hapg's g and delta agree with every peer's to a relative
error (norm of the difference over norm of the reference) of at most 1e-9; the script exits
non-zero if any cell does not. Targets (speed-ups) are summarised at the end as PASS/FAIL, which
never changes the exit status.

Timings are medians of repeated ``time.perf_counter`` measurements; the competitors of a cell are
timed round-robin so that the noise of a shared machine hits them alike. Each cell also reports
the CPU that other processes used while it was timed, and is re-run (``--retries``) if that was
more than a fifth of a core.

Run (from the repository root, with the ``bench`` extras -- torch and jax -- installed)::

    python benchmarks/bench_core.py                  # full run, a few minutes on 2 cores
    python benchmarks/bench_core.py --quick          # no N=50000, fewer repeats
    python benchmarks/bench_core.py --nets swimmer,walker2d --sizes 1,500
    python benchmarks/bench_core.py --nets walker2d --sizes 5000 --only importance
    python benchmarks/bench_core.py --only baseline
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, TypeVar

import numpy as np
from numpy.typing import NDArray

import hapg

try:  # the bench extras; --help and --only baseline (against numpy) do without them
    import jax
    import jax.numpy as jnp
    import torch
except ImportError as missing:
    PEERS_MISSING: str | None = f"{missing} (pip install '.[bench]')"
else:
    PEERS_MISSING = None
    # Float64 everywhere: the peers must reproduce hapg to 1e-9, which float32 cannot.
    jax.config.update("jax_enable_x64", True)
# torch.func.jvp loads torch's forward-AD decompositions through torch.jit.script, which warns
# that it is deprecated; that is torch's own business, not this benchmark's.
warnings.filterwarnings(
    "ignore", message=r".*torch\.jit\.script.* is deprecated", category=FutureWarning
)

FloatArray = NDArray[np.float64]

#: Relative error (||x - ref|| / ||ref||) above which a cell fails the accuracy check.
TOLERANCE = 1e-9
#: Steps per trajectory; the last trajectory of a batch is shorter when N is not a multiple.
TRAJ_LEN = 500
#: Threads given to PyTorch (the machine this was written for has 2 cores).
TORCH_THREADS = 2
#: A cell timed while other processes used more than this many cores is flagged and re-run.
LOAD_LIMIT = 0.2
#: Fixed seed of every random input, so that runs are comparable.
SEED = 0
LOG_2PI = math.log(2.0 * math.pi)


# --------------------------------------------------------------------------------------------
# Networks and inputs
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Net:
    """A Gaussian MLP policy's shape."""

    name: str
    obs_dim: int
    hidden: tuple[int, ...]
    act_dim: int

    @property
    def sizes(self) -> tuple[int, ...]:
        """Layer widths from the observation to the action mean."""
        return (self.obs_dim, *self.hidden, self.act_dim)

    @property
    def layers(self) -> list[tuple[int, int, int]]:
        """(offset of W_l in theta, fan_in, fan_out) per layer; b_l follows W_l directly."""
        out, offset = [], 0
        for fan_in, fan_out in zip(self.sizes[:-1], self.sizes[1:], strict=True):
            out.append((offset, fan_in, fan_out))
            offset += fan_in * fan_out + fan_out
        return out

    def hapg_terms_flops(self, n: int) -> float:
        """Floating-point operations of one ``hapg_terms`` call on ``n`` rows (GEMMs only).

        The dual-number pass does, per layer, GEMM-sized products of the primal and of the
        tangent: 3 in the forward (h W, dh W, h dW) and 6 in the reverse (h^T g, dh^T g,
        h^T dg for the weight gradient and its tangent; g W^T, dg W^T, g dW^T for the input
        gradient and its tangent), 9 in all. The first layer's input is the observation, which
        has no tangent and needs no gradient, leaving 4 (h W, h dW, h^T g, h^T dg). Each product
        is fan_in * fan_out multiply-adds per row, i.e. 2 flops per multiply-add. Elementwise
        work (tanh, the Gaussian head) is ignored, so this slightly undercounts.
        """
        macs = [fan_in * fan_out for _, fan_in, fan_out in self.layers]
        products = 4 * macs[0] + 9 * sum(macs[1:])
        return 2.0 * n * products


def importance_flops(net: Net, n: int) -> float:
    """Floating-point operations of one ``importance_terms`` call on ``n`` rows (GEMMs only).

    Two plain forward passes (at θ and θ') and two plain reverse passes: per layer and per θ,
    1 product forward (h W) and 2 in reverse (h^T g for the weight gradient, g W^T for the
    input's), less the first layer's input gradient, which is not needed: 4 products for the
    first layer and 6 for the others, against ``hapg_terms``' 4 and 9 (``Net.hapg_terms_flops``).
    For the Walker2d net (17-64-64-6: 1088, 4096 and 384 multiply-adds a row) that is 31,232
    multiply-adds a row against 44,672, a ratio of 0.70. The dual pass's products have twice
    the columns ([value | tangent] blocks) and run faster per flop: on the Xeon of
    results_core_xeon.txt hapg_terms took 2.06 times grad's time for 2.86 times its products,
    while importance_terms does twice grad's products in plain passes. Prediction before
    measuring: importance_terms takes about twice grad's time, 0.9-1.0 times hapg_terms', on the
    Walker2d net at N = 5000.
    """
    macs = [fan_in * fan_out for _, fan_in, fan_out in net.layers]
    return 2.0 * n * (4 * macs[0] + 6 * sum(macs[1:]))


NETS: dict[str, Net] = {
    net.name.lower(): net
    for net in (
        Net("Swimmer", 8, (32, 32), 2),
        Net("Walker2d", 17, (64, 64), 6),
        Net("Humanoid", 348, (100, 50, 25), 17),
    )
}
SIZES: tuple[int, ...] = (1, 500, 5000, 50000)


@dataclass
class Batch:
    """One batch of random inputs in the core's flat format, plus trajectory ids for peers."""

    obs: FloatArray  # (N, obs_dim)
    actions: FloatArray  # (N, act_dim)
    weights: FloatArray  # (N,)
    lengths: NDArray[np.int64]  # (n_traj,), sums to N
    traj_id: NDArray[np.int64]  # (N,), the trajectory of each row
    v: FloatArray  # (d,)


def trajectory_lengths(n: int) -> NDArray[np.int64]:
    """Trajectories of TRAJ_LEN steps back to back, with a shorter last one if needed."""
    lengths = [TRAJ_LEN] * (n // TRAJ_LEN)
    if n % TRAJ_LEN:
        lengths.append(n % TRAJ_LEN)
    return np.asarray(lengths, dtype=np.int64)


def make_batch(net: Net, n: int, d: int, seed: int) -> Batch:
    """Random obs, actions and weights ~ N(0, 1) and a direction v ~ N(0, 1) * 1e-2."""
    rng = np.random.default_rng(seed)
    lengths = trajectory_lengths(n)
    return Batch(
        obs=rng.standard_normal((n, net.obs_dim)),
        actions=rng.standard_normal((n, net.act_dim)),
        weights=rng.standard_normal(n),
        lengths=lengths,
        traj_id=np.repeat(np.arange(len(lengths), dtype=np.int64), lengths),
        v=rng.standard_normal(d) * 1e-2,
    )


@dataclass
class ImportanceInputs:
    """The IS correction's inputs beside a Batch: the paper's from-start Ψ (u_h = γ^h r_h,
    κ = 1), a baseline, the anchor θ' = θ − step·v/‖v‖ and each row's trajectory bounds."""

    rewards: FloatArray  # (N,) u_h
    baseline: FloatArray  # (N,) b_h
    anchor: FloatArray  # (d,) θ'
    first: NDArray[np.int64]  # (N,), the first row of each row's trajectory
    last: NDArray[np.int64]  # (N,), the last row of each row's trajectory


#: Length of θ − θ' in the IS cells: HAPG's normalized step (η = 0.01) ten times over, so that
#: the weights are not all close to 1.
ANCHOR_STEP = 0.1
#: γ of the from-start Ψ in the IS cells.
GAMMA = 0.99


def make_importance_inputs(b: Batch, theta: FloatArray, seed: int) -> ImportanceInputs:
    rng = np.random.default_rng(seed)
    n = len(b.obs)
    steps = np.concatenate([np.arange(length) for length in b.lengths]) if n else np.zeros(0)
    ends = np.cumsum(b.lengths)
    return ImportanceInputs(
        rewards=GAMMA**steps * rng.standard_normal(n),
        baseline=0.3 * rng.standard_normal(n),
        anchor=theta - ANCHOR_STEP * b.v / np.linalg.norm(b.v),
        first=np.repeat(ends - b.lengths, b.lengths).astype(np.int64),
        last=np.repeat(ends - 1, b.lengths).astype(np.int64),
    )


def make_policy(net: Net, seed: int) -> hapg.GaussianMLPPolicy:
    """The hapg policy with its default init, then perturbed so biases and lam are non-zero.

    (At the default init the biases are 0 and lam = log(init_std) = 0, which would leave the
    e^{-lam} factors of the Gaussian head untested.)
    """
    policy = hapg.GaussianMLPPolicy(
        net.obs_dim, net.act_dim, hidden_sizes=net.hidden, init_std=1.0, seed=seed
    )
    rng = np.random.default_rng(seed + 1)
    theta = policy.get_params()
    policy.set_params(theta + 0.1 * rng.standard_normal(theta.shape))
    return policy


# --------------------------------------------------------------------------------------------
# PyTorch peer
# --------------------------------------------------------------------------------------------


def torch_log_prob(
    theta: torch.Tensor, net: Net, obs: torch.Tensor, actions: torch.Tensor
) -> torch.Tensor:
    """Per-row log pi(a | s) from the flat theta (sliced into layers, so grads stay flat)."""
    h = obs
    last = len(net.layers) - 1
    for i, (offset, fan_in, fan_out) in enumerate(net.layers):
        w = theta[offset : offset + fan_in * fan_out].reshape(fan_in, fan_out)
        b = theta[offset + fan_in * fan_out : offset + fan_in * fan_out + fan_out]
        h = torch.addmm(b, h, w)  # b + h @ W in one kernel
        if i < last:
            h = torch.tanh(h)
    lam = theta[-net.act_dim :]
    z = (actions - h) * torch.exp(-lam)
    return -0.5 * (z * z).sum(dim=1) - lam.sum() - 0.5 * net.act_dim * LOG_2PI


@dataclass
class TorchInputs:
    """A batch as torch tensors (zero-copy views of the numpy arrays)."""

    theta: torch.Tensor
    obs: torch.Tensor
    actions: torch.Tensor
    weights: torch.Tensor
    traj_id: torch.Tensor
    n_traj: int
    v: torch.Tensor

    @classmethod
    def of(cls, theta: FloatArray, batch: Batch) -> TorchInputs:
        return cls(
            theta=torch.from_numpy(theta.copy()),
            obs=torch.from_numpy(batch.obs),
            actions=torch.from_numpy(batch.actions),
            weights=torch.from_numpy(batch.weights),
            traj_id=torch.from_numpy(batch.traj_id),
            n_traj=len(batch.lengths),
            v=torch.from_numpy(batch.v),
        )


def torch_terms_func(net: Net, x: TorchInputs) -> tuple[torch.Tensor, torch.Tensor]:
    """(g, delta) with torch.func: jvp over grad for (g, Hv), a jvp for c, a grad for the cross.

    delta = sum_tau c_tau g_tau + H v, with c_tau = sum_{h in tau} grad(log pi_h) . v; the cross
    term sum_tau c_tau g_tau is grad of sum_i c[tau(i)] w_i log pi_i with c held constant.
    """

    def log_prob(th: torch.Tensor) -> torch.Tensor:
        return torch_log_prob(th, net, x.obs, x.actions)

    def surrogate(th: torch.Tensor) -> torch.Tensor:
        return (x.weights * log_prob(th)).sum()

    g, hv = torch.func.jvp(torch.func.grad(surrogate), (x.theta,), (x.v,))
    _, dlogp = torch.func.jvp(log_prob, (x.theta,), (x.v,))  # grad(log pi_i) . v per row
    c = torch.zeros(x.n_traj, dtype=dlogp.dtype).index_add_(0, x.traj_id, dlogp)
    cw = c[x.traj_id] * x.weights

    def cross_surrogate(th: torch.Tensor) -> torch.Tensor:
        return (cw * log_prob(th)).sum()

    cross = torch.func.grad(cross_surrogate)(x.theta)
    return g, cross + hv


def torch_terms_double_backward(net: Net, x: TorchInputs) -> tuple[torch.Tensor, torch.Tensor]:
    """(g, delta) with double backward, fused: Hv and the per-row jvp come from one pass.

    s(u) = J^T u (J the Jacobian of the per-row log-probs) is built with create_graph=True at
    u = w, which gives g = s(w). Back-propagating v through s gives, at once, d(s.v)/dtheta =
    sum_i w_i H_i v and d(s.v)/du = J v, the per-row directional derivatives (the "double vjp"
    trick for a jvp). A last backward through the first graph gives the cross term.
    """
    theta = x.theta.detach().requires_grad_(True)
    u = x.weights.clone().requires_grad_(True)
    logp = torch_log_prob(theta, net, x.obs, x.actions)
    (g,) = torch.autograd.grad(logp, theta, u, create_graph=True)
    hv, dlogp = torch.autograd.grad(g, (theta, u), x.v, retain_graph=True)
    c = torch.zeros(x.n_traj, dtype=dlogp.dtype).index_add_(0, x.traj_id, dlogp)
    (cross,) = torch.autograd.grad(logp, theta, c[x.traj_id] * x.weights)
    return g.detach(), cross + hv


def torch_grad(net: Net, x: TorchInputs) -> torch.Tensor:
    """Plain policy gradient sum_i w_i grad log pi_i, by one backward pass."""
    theta = x.theta.detach().requires_grad_(True)
    logp = torch_log_prob(theta, net, x.obs, x.actions)
    (g,) = torch.autograd.grad(logp, theta, x.weights)
    return g


def _torch_segment_reverse_sum(
    x: torch.Tensor, first: torch.Tensor, last: torch.Tensor
) -> torch.Tensor:
    """Σ_{i≥h, i∈τ(h)} x_i for every row h (κ = 1), from one cumulative sum."""
    c = torch.cumsum(x, 0)
    return c[last] - c + x


def torch_importance(
    net: Net,
    x: TorchInputs,
    anchor: torch.Tensor,
    u: torch.Tensor,
    b: torch.Tensor,
    first: torch.Tensor,
    last: torch.Tensor,
    per_decision: bool,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(g, a, log ω) as a peer writes it: a forward pass with a graph at θ and at θ', the
    weights from the detached log-probs, and one backward pass at each, seeded with Ψ and Ψ̃."""
    theta = x.theta.detach().requires_grad_(True)
    theta_a = anchor.detach().requires_grad_(True)
    lp = torch_log_prob(theta, net, x.obs, x.actions)
    lq = torch_log_prob(theta_a, net, x.obs, x.actions)
    ratio = (lq - lp).detach()
    psi = _torch_segment_reverse_sum(u, first, last) - b
    if per_decision:
        c = torch.cumsum(ratio, 0)
        log_w = c - c[first] + ratio[first]  # Σ_{first ≤ i ≤ h} ratio_i
        w = torch.exp(log_w)
        psi_tilde = _torch_segment_reverse_sum(w * u, first, last) - w * b
    else:
        log_w = torch.zeros(x.n_traj, dtype=ratio.dtype).index_add_(0, x.traj_id, ratio)
        psi_tilde = torch.exp(log_w)[x.traj_id] * psi
    (g,) = torch.autograd.grad(lp, theta, psi)
    (a,) = torch.autograd.grad(lq, theta_a, psi_tilde)
    return g, a, log_w


def torch_forward_fns(net: Net, theta: FloatArray) -> dict[str, Callable[[torch.Tensor], Any]]:
    """Two ways to compute the action mean of one observation in torch, without autograd."""
    ws, bs = [], []
    for offset, fan_in, fan_out in net.layers:
        ws.append(
            torch.from_numpy(theta[offset : offset + fan_in * fan_out].reshape(fan_in, fan_out))
        )
        bs.append(
            torch.from_numpy(theta[offset + fan_in * fan_out : offset + fan_in * fan_out + fan_out])
        )

    modules: list[torch.nn.Module] = []
    for i, (w, b) in enumerate(zip(ws, bs, strict=True)):
        linear = torch.nn.Linear(w.shape[0], w.shape[1], dtype=torch.float64)
        with torch.no_grad():
            linear.weight.copy_(w.T)  # nn.Linear stores (out, in)
            linear.bias.copy_(b)
        modules.append(linear)
        if i < len(ws) - 1:
            modules.append(torch.nn.Tanh())
    sequential = torch.nn.Sequential(*modules).eval()

    def manual(obs: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            h = obs
            for i, (w, b) in enumerate(zip(ws, bs, strict=True)):
                h = torch.addmv(b, w.T, h)  # b + W^T h for a single row
                if i < len(ws) - 1:
                    h = torch.tanh(h)
            return h

    def nn_sequential(obs: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return sequential(obs)

    return {"manual": manual, "nn.Sequential": nn_sequential}


# --------------------------------------------------------------------------------------------
# JAX peer
# --------------------------------------------------------------------------------------------


def jax_terms_fn(net: Net, n_traj: int) -> Callable[..., Any]:
    """A jit-compiled (theta, obs, actions, weights, traj_id, v) -> (g, delta) for one net.

    jvp over grad gives (g, Hv); a jvp of the per-row log-probs and a sorted segment_sum give
    c_tau; a grad of sum_i c[tau(i)] w_i log pi_i gives the cross term. The layer shapes and the
    number of segments are static (closed over), so XLA sees fixed shapes.
    """
    last = len(net.layers) - 1

    def log_prob(theta: jax.Array, obs: jax.Array, actions: jax.Array) -> jax.Array:
        h = obs
        for i, (offset, fan_in, fan_out) in enumerate(net.layers):
            w = theta[offset : offset + fan_in * fan_out].reshape(fan_in, fan_out)
            b = theta[offset + fan_in * fan_out : offset + fan_in * fan_out + fan_out]
            h = h @ w + b
            if i < last:
                h = jnp.tanh(h)
        lam = theta[-net.act_dim :]
        z = (actions - h) * jnp.exp(-lam)
        return -0.5 * jnp.sum(z * z, axis=1) - jnp.sum(lam) - 0.5 * net.act_dim * LOG_2PI

    def terms(
        theta: jax.Array,
        obs: jax.Array,
        actions: jax.Array,
        weights: jax.Array,
        traj_id: jax.Array,
        v: jax.Array,
    ) -> tuple[jax.Array, jax.Array]:
        def logp(th: jax.Array) -> jax.Array:
            return log_prob(th, obs, actions)

        def surrogate(th: jax.Array) -> jax.Array:
            return jnp.sum(weights * logp(th))

        g, hv = jax.jvp(jax.grad(surrogate), (theta,), (v,))
        _, dlogp = jax.jvp(logp, (theta,), (v,))
        c = jax.ops.segment_sum(dlogp, traj_id, num_segments=n_traj, indices_are_sorted=True)
        cw = jax.lax.stop_gradient(c[traj_id] * weights)
        cross = jax.grad(lambda th: jnp.sum(cw * logp(th)))(theta)
        return g, cross + hv

    return jax.jit(terms)


def jax_importance_fn(net: Net, n_traj: int, per_decision: bool) -> Callable[..., Any]:
    """A jit-compiled (theta, anchor, obs, actions, u, b, traj_id, first, last) -> (g, a, log ω):
    one ``jax.vjp`` of the per-row log-probs at θ and one at θ', the weights from their values
    (a segment_sum, or a cumulative sum per decision), and each vjp seeded with Ψ and Ψ̃."""
    last_layer = len(net.layers) - 1

    def log_prob(theta: jax.Array, obs: jax.Array, actions: jax.Array) -> jax.Array:
        h = obs
        for i, (offset, fan_in, fan_out) in enumerate(net.layers):
            w = theta[offset : offset + fan_in * fan_out].reshape(fan_in, fan_out)
            bias = theta[offset + fan_in * fan_out : offset + fan_in * fan_out + fan_out]
            h = h @ w + bias
            if i < last_layer:
                h = jnp.tanh(h)
        lam = theta[-net.act_dim :]
        z = (actions - h) * jnp.exp(-lam)
        return -0.5 * jnp.sum(z * z, axis=1) - jnp.sum(lam) - 0.5 * net.act_dim * LOG_2PI

    def reverse_sum(x: jax.Array, last: jax.Array) -> jax.Array:
        c = jnp.cumsum(x)
        return c[last] - c + x

    def importance(theta, anchor, obs, actions, u, b, traj_id, first, last):
        lp, vjp_theta = jax.vjp(lambda th: log_prob(th, obs, actions), theta)
        lq, vjp_anchor = jax.vjp(lambda th: log_prob(th, obs, actions), anchor)
        ratio = lq - lp
        psi = reverse_sum(u, last) - b
        if per_decision:
            c = jnp.cumsum(ratio)
            log_w = c - c[first] + ratio[first]
            w = jnp.exp(log_w)
            psi_tilde = reverse_sum(w * u, last) - w * b
        else:
            log_w = jax.ops.segment_sum(
                ratio, traj_id, num_segments=n_traj, indices_are_sorted=True
            )
            psi_tilde = jnp.exp(log_w)[traj_id] * psi
        (g,) = vjp_theta(psi)
        (a,) = vjp_anchor(psi_tilde)
        return g, a, log_w

    return jax.jit(importance)


# --------------------------------------------------------------------------------------------
# Timing
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TimingPolicy:
    """How much to repeat: at least ``min_repeats`` and ``min_total`` seconds per function, but
    no more than ``max_total`` seconds (and never fewer than 3 repeats) for slow functions."""

    min_repeats: int
    min_total: float
    max_total: float
    #: Calls per repeat are raised until one repeat lasts this long (for microsecond calls).
    min_repeat_time: float = 2e-3


FULL = TimingPolicy(min_repeats=7, min_total=0.3, max_total=3.0)
QUICK = TimingPolicy(min_repeats=3, min_total=0.05, max_total=0.6)


@dataclass
class Timing:
    """Median seconds per call over ``repeats`` repeats of ``number`` calls each."""

    median: float
    repeats: int
    number: int


def _time_calls(fn: Callable[[], Any], number: int) -> float:
    start = time.perf_counter()
    for _ in range(number):
        fn()
    return (time.perf_counter() - start) / number


def time_group(fns: dict[str, Callable[[], Any]], policy: TimingPolicy) -> dict[str, Timing]:
    """Time several functions round-robin (one repeat of each in turn) and take medians.

    Every function must already be warm (called once). Interleaving keeps a burst of load from
    other users of the machine from landing on one competitor only; each repeat follows one
    untimed call of the same function, so that it is not timed in another library's wake
    (torch's OpenMP threads spin for a while after each call and take the cores meanwhile).
    """
    plan: dict[str, tuple[int, int]] = {}
    for name, fn in fns.items():
        number, per_call = 1, _time_calls(fn, 1)
        while per_call * number < policy.min_repeat_time:
            number = max(number + 1, math.ceil(policy.min_repeat_time / max(per_call, 1e-9)))
            per_call = _time_calls(fn, number)
        per_repeat = per_call * number
        repeats = max(policy.min_repeats, math.ceil(policy.min_total / per_repeat))
        if repeats * per_repeat > policy.max_total:
            repeats = max(3, min(repeats, int(policy.max_total / per_repeat)))
        plan[name] = (number, repeats)

    samples: dict[str, list[float]] = {name: [] for name in fns}
    for round_ in range(max(repeats for _, repeats in plan.values())):
        for name, fn in fns.items():
            number, repeats = plan[name]
            if round_ < repeats:
                # One untimed call first, so that the timed ones do not run in the wake of the
                # previous library (its thread pool still spinning, caches full of its data).
                fn()
                samples[name].append(_time_calls(fn, number))
    return {
        name: Timing(statistics.median(samples[name]), plan[name][1], plan[name][0]) for name in fns
    }


class ForeignLoad:
    """CPU used by *other* processes while a block runs, in cores (Linux only, else NaN).

    The machine is shared: another user's build on one of 2 cores can make a library that
    synchronises its threads at every op (torch's OpenMP) many times slower, so every cell reports
    this number. It is the machine's busy time (/proc/stat) minus this process's own CPU time,
    divided by the wall time.
    """

    def __init__(self) -> None:
        self.cores = math.nan

    @staticmethod
    def _busy_seconds() -> float:
        with open("/proc/stat") as f:
            fields = [int(x) for x in f.readline().split()[1:]]
        idle = fields[3] + (fields[4] if len(fields) > 4 else 0)  # idle + iowait
        busy = sum(fields[:8]) - idle  # user nice system idle iowait irq softirq steal
        return busy / os.sysconf("SC_CLK_TCK")

    def __enter__(self) -> ForeignLoad:
        try:
            self._start = (self._busy_seconds(), sum(os.times()[:2]), time.perf_counter())
        except (OSError, ValueError, AttributeError):
            self._start = None
        return self

    def __exit__(self, *exc: object) -> None:
        if self._start is None:
            return
        busy0, own0, wall0 = self._start
        busy, own, wall = self._busy_seconds(), sum(os.times()[:2]), time.perf_counter()
        self.cores = max(0.0, (busy - busy0) - (own - own0)) / (wall - wall0)


def fmt_time(seconds: float) -> str:
    """Milliseconds, or microseconds below 1 ms; the unit is part of the string."""
    if seconds < 1e-3:
        return f"{seconds * 1e6:.1f} µs"
    return f"{seconds * 1e3:.2f} ms"


def rel_err(x: Any, ref: Any) -> float:
    """||x - ref|| / ||ref|| in float64 (inputs may be numpy, torch or jax arrays)."""
    x, ref = np.asarray(x, dtype=np.float64), np.asarray(ref, dtype=np.float64)
    return float(np.linalg.norm(x - ref) / max(np.linalg.norm(ref), np.finfo(np.float64).tiny))


# --------------------------------------------------------------------------------------------
# One cell: a net at one batch size
# --------------------------------------------------------------------------------------------


@dataclass
class CellResult:
    net: Net
    n: int
    times: dict[str, Timing]
    max_err: float
    errors: dict[str, float]
    jax_compile: float
    foreign_load: float

    def t(self, name: str) -> float:
        return self.times[name].median

    @property
    def torch_best(self) -> tuple[str, float]:
        """The faster torch (g, delta) variant and its time."""
        return min(
            (("torch.func", self.t("torch.func")), ("double-bwd", self.t("torch dbl-bwd"))),
            key=lambda kv: kv[1],
        )

    @property
    def peer_best(self) -> float:
        return min(self.torch_best[1], self.t("jax"))

    @property
    def speedup(self) -> float:
        return self.peer_best / self.t("hapg_terms")

    @property
    def terms_over_grad(self) -> float:
        return self.t("hapg_terms") / self.t("hapg grad")


def run_cell(net: Net, n: int, timing: TimingPolicy) -> CellResult:
    """Verify hapg against every peer on one (net, N), then time them all side by side."""
    policy = make_policy(net, SEED)
    theta = policy.get_params()
    b = make_batch(net, n, policy.num_params, SEED + n)
    tx = TorchInputs.of(theta, b)

    # JAX inputs on the device up front so that no host-to-device copy is timed.
    jax_fn = jax_terms_fn(net, len(b.lengths))
    jx = [jnp.asarray(a) for a in (theta, b.obs, b.actions, b.weights, b.traj_id, b.v)]
    start = time.perf_counter()
    jax.block_until_ready(jax_fn(*jx))  # compiles
    jax_compile = time.perf_counter() - start

    def run_jax() -> Any:
        return jax.block_until_ready(jax_fn(*jx))

    fns: dict[str, Callable[[], Any]] = {
        "hapg log_prob": lambda: policy.log_prob(b.obs, b.actions),
        "hapg grad": lambda: policy.grad(b.obs, b.actions, b.weights),
        "hapg_terms": lambda: policy.hapg_terms(b.obs, b.actions, b.weights, b.lengths, b.v),
        "torch.func": lambda: torch_terms_func(net, tx),
        "torch dbl-bwd": lambda: torch_terms_double_backward(net, tx),
        "torch grad": lambda: torch_grad(net, tx),
        "jax": run_jax,
    }

    # Accuracy first (these calls also warm everything up).
    out = {name: fn() for name, fn in fns.items()}
    g, delta = out["hapg_terms"]
    errors = {
        "log_prob/torch": rel_err(
            out["hapg log_prob"], torch_log_prob(tx.theta, net, tx.obs, tx.actions)
        ),
        "grad/torch": rel_err(out["hapg grad"], out["torch grad"]),
        "g/grad": rel_err(g, out["hapg grad"]),
    }
    for peer in ("torch.func", "torch dbl-bwd", "jax"):
        errors[f"g/{peer}"] = rel_err(g, out[peer][0])
        errors[f"delta/{peer}"] = rel_err(delta, out[peer][1])
    # The two torch variants and JAX must also agree with each other, or the reference is moot.
    errors["delta torch.func/jax"] = rel_err(out["torch.func"][1], out["jax"][1])
    max_err = max(errors.values())
    worst = max(errors, key=lambda k: errors[k])
    status = "OK" if max_err <= TOLERANCE else "FAIL"
    print(
        f"[verify] {net.name:9s} N={n:<6d} max rel err {max_err:.1e} ({worst}) {status}",
        flush=True,
    )
    if max_err > TOLERANCE:
        detail = ", ".join(f"{k}={e:.2e}" for k, e in errors.items())
        sys.exit(f"ACCURACY FAILURE: {net.name} N={n}: {detail} (tolerance {TOLERANCE:.0e})")

    with ForeignLoad() as load:
        times = time_group(fns, timing)
    return CellResult(net, n, times, max_err, errors, jax_compile, load.cores)


@dataclass
class ImportanceResult:
    net: Net
    n: int
    times: dict[str, Timing]
    max_err: float
    log_weight_range: tuple[float, float]
    foreign_load: float

    def t(self, name: str) -> float:
        return self.times[name].median

    def peer_best(self, mode: str) -> tuple[str, float]:
        """The faster peer for ``mode`` ("traj" or "dec") and its time."""
        return min(((p, self.t(f"{p} IS {mode}")) for p in ("torch", "jax")), key=lambda kv: kv[1])

    def speedup(self, mode: str) -> float:
        return self.peer_best(mode)[1] / self.t(f"hapg IS {mode}")

    def over_terms(self, mode: str) -> float:
        return self.t(f"hapg IS {mode}") / self.t("hapg_terms")


def run_importance_cell(net: Net, n: int, timing: TimingPolicy) -> ImportanceResult:
    """Verify hapg's importance_terms against torch and JAX in both weightings, then time them
    all, with hapg_terms on the same batch, round-robin."""
    policy = make_policy(net, SEED)
    theta = policy.get_params()
    b = make_batch(net, n, policy.num_params, SEED + n)
    iw = make_importance_inputs(b, theta, SEED + n + 1)
    tx = TorchInputs.of(theta, b)
    t_extra = [torch.from_numpy(a) for a in (iw.anchor, iw.rewards, iw.baseline, iw.first, iw.last)]
    jx = [
        jnp.asarray(a)
        for a in (
            theta,
            iw.anchor,
            b.obs,
            b.actions,
            iw.rewards,
            iw.baseline,
            b.traj_id,
            iw.first,
            iw.last,
        )
    ]
    fns: dict[str, Callable[[], Any]] = {
        "hapg_terms": lambda: policy.hapg_terms(b.obs, b.actions, b.weights, b.lengths, b.v),
    }
    for mode, per_decision in (("traj", False), ("dec", True)):
        jax_fn = jax_importance_fn(net, len(b.lengths), per_decision)
        jax.block_until_ready(jax_fn(*jx))  # compiles

        def hapg_is(per_decision: bool = per_decision) -> Any:
            return policy.importance_terms(
                b.obs,
                b.actions,
                iw.rewards,
                iw.baseline,
                b.lengths,
                1.0,
                iw.anchor,
                per_decision=per_decision,
            )

        fns[f"hapg IS {mode}"] = hapg_is
        fns[f"torch IS {mode}"] = lambda per_decision=per_decision: torch_importance(
            net, tx, *t_extra, per_decision=per_decision
        )
        fns[f"jax IS {mode}"] = lambda jax_fn=jax_fn: jax.block_until_ready(jax_fn(*jx))

    out = {name: fn() for name, fn in fns.items()}
    errors: dict[str, float] = {}
    log_weights = []
    for mode in ("traj", "dec"):
        mine = out[f"hapg IS {mode}"]
        log_weights.append(mine[2])
        for peer in ("torch", "jax"):
            for i, what in enumerate(("g", "a", "log_w")):
                errors[f"{what}/{peer} {mode}"] = rel_err(mine[i], out[f"{peer} IS {mode}"][i])
    max_err = max(errors.values())
    worst = max(errors, key=lambda k: errors[k])
    status = "OK" if max_err <= TOLERANCE else "FAIL"
    all_lw = np.concatenate(log_weights)
    print(
        f"[verify] IS {net.name:9s} N={n:<6d} max rel err {max_err:.1e} ({worst}) {status}; "
        f"log-weights in [{all_lw.min():.2f}, {all_lw.max():.2f}]",
        flush=True,
    )
    if max_err > TOLERANCE:
        detail = ", ".join(f"{k}={e:.2e}" for k, e in errors.items())
        sys.exit(f"ACCURACY FAILURE: IS {net.name} N={n}: {detail} (tolerance {TOLERANCE:.0e})")
    with ForeignLoad() as load:
        times = time_group(fns, timing)
    return ImportanceResult(
        net, n, times, max_err, (float(all_lw.min()), float(all_lw.max())), load.cores
    )


class _Loaded(Protocol):
    foreign_load: float


R = TypeVar("R", bound=_Loaded)


def least_loaded(label: str, attempt: Callable[[], R], retries: int) -> R:
    """Run ``attempt``, re-running it up to ``retries`` times while other processes load the
    machine, and keep the attempt with the least foreign load (reported either way).

    On a shared 2-core machine another user's job can take a whole core for seconds; torch's
    per-op thread barriers then slow it down many times over, which would flatter hapg.
    """
    best = attempt()
    for i in range(retries):
        if best.foreign_load <= LOAD_LIMIT:
            break
        print(
            f"[retry]  {label}: other processes used {best.foreign_load:.2f} cores; "
            f"re-running ({i + 1}/{retries})",
            flush=True,
        )
        time.sleep(2.0)
        again = attempt()
        if again.foreign_load < best.foreign_load:
            best = again
    return best


@dataclass
class SampleResult:
    net: Net
    sample: float
    mode: float
    torch_forward: float
    torch_variant: str
    foreign_load: float

    @property
    def ratio(self) -> float:
        return self.torch_forward / self.sample


def run_sample(net: Net, timing: TimingPolicy) -> SampleResult:
    """Single-observation sample and mode against a torch no-grad forward of the same net."""
    policy = make_policy(net, SEED)
    theta = policy.get_params()
    obs = np.random.default_rng(SEED).standard_normal(net.obs_dim)
    rng = np.random.default_rng(SEED)
    torch_obs = torch.from_numpy(obs)
    forwards = torch_forward_fns(net, theta)
    for name, fwd in forwards.items():
        err = rel_err(fwd(torch_obs), policy.mode(obs))
        if err > TOLERANCE:
            sys.exit(f"ACCURACY FAILURE: {net.name} torch {name} forward vs hapg mode: {err:.2e}")

    fns: dict[str, Callable[[], Any]] = {
        "sample": lambda: policy.sample(obs, rng),
        "mode": lambda: policy.mode(obs),
    }
    for name, fwd in forwards.items():
        fns[name] = lambda fwd=fwd: fwd(torch_obs)
    for fn in fns.values():
        fn()
    with ForeignLoad() as load:
        times = time_group(fns, timing)
    variant = min(forwards, key=lambda k: times[k].median)
    return SampleResult(
        net,
        times["sample"].median,
        times["mode"].median,
        times[variant].median,
        variant,
        load.cores,
    )


# --------------------------------------------------------------------------------------------
# Reporting
# --------------------------------------------------------------------------------------------


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def machine_info() -> str:
    nproc = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    env = {k: os.environ[k] for k in ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE") if k in os.environ}
    env_str = f" | env {env}" if env else ""
    peers = (
        "torch and jax not installed | "
        if PEERS_MISSING is not None
        else f"torch {torch.__version__} ({torch.get_num_threads()} threads) | "
        f"jax {jax.__version__} ({jax.devices()[0].platform}, x64) | "
    )
    return (
        f"machine: {cpu_model()} | nproc {nproc} | python {platform.python_version()} | "
        f"hapg {hapg.__version__} ({hapg.num_threads()} threads) | "
        f"{peers}numpy {np.__version__}{env_str}"
    )


@dataclass
class GemmRate:
    gflops: float
    foreign_load: float


def numpy_gemm_rate(timing: TimingPolicy, n: int = 1000) -> GemmRate:
    """GFLOP/s of a float64 n x n @ n x n matmul (2 n^3 flops), the machine's BLAS ceiling.

    Note: OPENBLAS_CORETYPE / OPENBLAS_L2_SIZE may be set on this machine; if they pin OpenBLAS
    to a generic kernel or a wrong cache size, this rate may be lower than the hardware allows.
    """
    rng = np.random.default_rng(SEED)
    a, b = rng.standard_normal((n, n)), rng.standard_normal((n, n))
    a @ b  # warm-up
    with ForeignLoad() as load:
        t = time_group({"gemm": lambda: a @ b}, timing)["gemm"].median
    return GemmRate(2.0 * n**3 / t / 1e9, load.cores)


def print_table(headers: Sequence[str], rows: Sequence[Sequence[str]]) -> None:
    """A plain markdown table with right-aligned columns."""
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(headers)]
    print("| " + " | ".join(h.ljust(w) for h, w in zip(headers, widths, strict=True)) + " |")
    print("|" + "|".join("-" * (w + 1) + ":" for w in widths) + "|")
    for r in rows:
        print("| " + " | ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)) + " |")


def report_importance(cells: list[ImportanceResult]) -> list[tuple[str, list[str]]]:
    """The IS table, and its targets (for Walker2d at N = 5000)."""
    print("\n## Importance-weighted correction (g, a and log-weights) vs peers\n")
    rows = []
    for c in cells:
        rows.append(
            [
                c.net.name,
                str(c.n),
                fmt_time(c.t("hapg IS traj")),
                fmt_time(c.t("hapg IS dec")),
                fmt_time(c.t("hapg_terms")),
                fmt_time(c.t("torch IS traj")),
                fmt_time(c.t("jax IS traj")),
                fmt_time(c.t("torch IS dec")),
                fmt_time(c.t("jax IS dec")),
                f"{c.speedup('traj'):.2f}x",
                f"{c.speedup('dec'):.2f}x",
                f"{c.over_terms('traj'):.2f}",
                f"{c.over_terms('dec'):.2f}",
                f"{importance_flops(c.net, c.n) / c.t('hapg IS traj') / 1e9:.2f}",
                f"{c.max_err:.1e}",
                f"{c.foreign_load:.2f}",
            ]
        )
    print_table(
        [
            "net",
            "N",
            "hapg IS traj",
            "hapg IS dec",
            "hapg hapg_terms",
            "torch IS traj",
            "jax IS traj",
            "torch IS dec",
            "jax IS dec",
            "speed-up traj",
            "speed-up dec",
            "IS/terms traj",
            "IS/terms dec",
            "IS GFLOP/s",
            "max rel err",
            "other load",
        ],
        rows,
    )
    print(
        "\nIS = importance_terms (g, a and the log-weights; traj = one weight per trajectory, dec = "
        "per-decision weights), with the from-start Ψ (u_h = 0.99^h r_h, κ = 1), a baseline, and "
        f"‖θ − θ'‖ = {ANCHOR_STEP}; speed-up = faster of torch/jax over hapg; IS/terms = hapg's IS "
        "time over its hapg_terms time on the same batch; GFLOP/s counts 4 GEMM-sized products "
        "for the first layer and 6 for the others; max rel err is over g, a and log ω against "
        "both peers in both weightings."
    )
    key = [c for c in cells if c.net.name == "Walker2d" and c.n == 5000]
    modes = (("traj", "trajectory"), ("dec", "per-decision"))
    return [
        (
            f"(5) importance_terms ({label}) >= 2x the faster of torch and JAX, Walker2d N=5000",
            [f"{c.speedup(mode):.2f}x" for c in key if c.speedup(mode) < 2.0]
            + ([] if key else ["not measured"]),
        )
        for mode, label in modes
    ] + [
        (
            f"(6) importance_terms ({label}) no slower than hapg_terms, Walker2d N=5000",
            [f"{c.over_terms(mode):.2f}x hapg_terms" for c in key if c.over_terms(mode) > 1.0]
            + ([] if key else ["not measured"]),
        )
        for mode, label in modes
    ]


def report(
    cells: list[CellResult],
    samples: list[SampleResult],
    gemm: float,
    importance: list[ImportanceResult] | None = None,
) -> None:
    importance_targets = report_importance(importance) if importance else []
    if not cells:
        print("\n## Targets\n")
        for label, misses in importance_targets:
            verdict = "PASS" if not misses else "FAIL: " + ", ".join(misses)
            print(f"- {label}: {verdict}")
        return
    print("\n## hapg_terms (g and delta) vs peers\n")
    rows = []
    for c in cells:
        t_terms = c.t("hapg_terms")
        rows.append(
            [
                c.net.name,
                str(c.n),
                fmt_time(c.t("hapg log_prob")),
                fmt_time(c.t("hapg grad")),
                fmt_time(t_terms),
                fmt_time(c.torch_best[1]),
                fmt_time(c.t("jax")),
                f"{c.speedup:.2f}x",
                f"{c.terms_over_grad:.2f}",
                f"{c.n / t_terms:.3g}",
                f"{c.net.hapg_terms_flops(c.n) / t_terms / 1e9:.2f}",
            ]
        )
    print_table(
        [
            "net",
            "N",
            "hapg log_prob",
            "hapg grad",
            "hapg hapg_terms",
            "torch hapg_terms",
            "jax hapg_terms",
            "speed-up",
            "terms/grad",
            "terms samples/s",
            "terms GFLOP/s",
        ],
        rows,
    )
    print(
        f"\nspeed-up = fastest of torch/jax over hapg hapg_terms; GFLOP/s counts the dual pass's "
        f"GEMM-sized products (4 for the first layer, 9 for the others). numpy GEMM ceiling: "
        f"{gemm:.1f} GFLOP/s."
    )

    print("\n## Details\n")
    rows = []
    for c in cells:
        rows.append(
            [
                c.net.name,
                str(c.n),
                fmt_time(c.t("torch.func")),
                fmt_time(c.t("torch dbl-bwd")),
                c.torch_best[0],
                fmt_time(c.t("torch grad")),
                f"{c.t('torch grad') / c.t('hapg grad'):.2f}x",
                f"{c.jax_compile:.2f} s",
                f"{c.times['hapg_terms'].repeats}x{c.times['hapg_terms'].number}",
                f"{c.max_err:.1e}",
                f"{c.foreign_load:.2f}",
            ]
        )
    print_table(
        [
            "net",
            "N",
            "torch.func terms",
            "torch dbl-bwd terms",
            "faster torch",
            "torch grad",
            "grad speed-up",
            "jax compile",
            "hapg_terms reps",
            "max rel err",
            "other load",
        ],
        rows,
    )
    print(
        "\ngrad speed-up = torch plain gradient over hapg grad; reps = repeats x calls per "
        "repeat; max rel err is over g and delta vs torch.func, torch double-backward and jax, "
        "plus log_prob and grad vs torch; other load = CPU cores used by other processes "
        "while the cell was timed (above ~0.2 the cell's timings, torch's most, are suspect)."
    )

    print("\n## Single observation\n")
    rows = [
        [
            s.net.name,
            fmt_time(s.sample),
            fmt_time(s.mode),
            f"{fmt_time(s.torch_forward)} ({s.torch_variant})",
            f"{s.ratio:.1f}x",
            f"{s.foreign_load:.2f}",
        ]
        for s in samples
    ]
    print_table(
        ["net", "hapg sample", "hapg mode", "torch forward", "torch fwd / sample", "other load"],
        rows,
    )

    print("\n## Targets\n")
    targets: list[tuple[str, list[str]]] = [
        (
            "(1) hapg_terms faster than the fastest peer in every cell",
            [f"{c.net.name} N={c.n} ({c.speedup:.2f}x)" for c in cells if c.speedup <= 1.0],
        ),
        (
            "(2) hapg_terms >= 2x the fastest peer at N <= 5000 for Swimmer and Walker2d",
            [
                f"{c.net.name} N={c.n} ({c.speedup:.2f}x)"
                for c in cells
                if c.net.name in ("Swimmer", "Walker2d") and c.n <= 5000 and c.speedup < 2.0
            ],
        ),
        (
            "(3) sample >= 10x faster than a torch forward",
            [f"{s.net.name} ({s.ratio:.1f}x)" for s in samples if s.ratio < 10.0],
        ),
        (
            "(4) hapg_terms <= 3x hapg grad",
            [
                f"{c.net.name} N={c.n} ({c.terms_over_grad:.2f}x)"
                for c in cells
                if c.terms_over_grad > 3.0
            ],
        ),
    ]
    for label, misses in targets + importance_targets:
        verdict = "PASS" if not misses else "FAIL: " + ", ".join(misses)
        print(f"- {label}: {verdict}")
    loaded = [
        f"{c.net.name} N={c.n} ({c.foreign_load:.2f})" for c in cells if c.foreign_load > LOAD_LIMIT
    ] + [
        f"{s.net.name} single observation ({s.foreign_load:.2f})"
        for s in samples
        if s.foreign_load > LOAD_LIMIT
    ]
    if loaded:
        print(
            f"\nwarning: other processes used > {LOAD_LIMIT} cores while timing (even after retries): "
            f"{', '.join(loaded)}"
        )


#: Observation sizes of the baseline-fit cells: Walker2d's and Humanoid's.
BASELINE_OBS_DIMS = {"walker2d": 17, "humanoid": 348}
#: Rows of the baseline-fit cells: HAPG's small batch B and large batch N on Table 1's tasks.
BASELINE_ROWS = (500, 5000)
#: Targets of the core's fit at Humanoid's 700 features (issue 14), in seconds.
BASELINE_TARGETS = {500: 10e-3, 5000: 60e-3}


@dataclass
class BaselineResult:
    net: str
    rows: int
    features: int
    timings: dict[str, Timing]
    rel_diff: float  # ‖w_hapg − w_numpy‖ / ‖w_numpy‖
    foreign_load: float


def run_baseline_cell(net: str, rows: int, timing: TimingPolicy) -> BaselineResult:
    """The ridge fit of the linear baseline, hapg's core against numpy, on one random batch
    (the work does not depend on the values)."""
    from hapg import _core
    from hapg.baselines import REG_COEFF, linear_features

    rng = np.random.default_rng(SEED)
    obs = rng.uniform(-3.0, 3.0, (rows, BASELINE_OBS_DIMS[net]))
    steps = (np.arange(rows) % TRAJ_LEN).astype(np.int64)
    targets = rng.standard_normal(rows)

    def numpy_blas() -> FloatArray:
        phi = linear_features(obs, steps)
        gram = phi.T @ phi
        rhs = phi.T @ targets
        return np.linalg.lstsq(gram + REG_COEFF * np.eye(len(gram)), rhs, rcond=None)[0]

    def numpy_einsum() -> FloatArray:
        phi = linear_features(obs, steps)
        gram = np.einsum("ni,nj->ij", phi, phi)
        rhs = np.einsum("ni,n->i", phi, targets)
        return np.linalg.lstsq(gram + REG_COEFF * np.eye(len(gram)), rhs, rcond=None)[0]

    def hapg_fit() -> FloatArray | None:
        return _core.linear_baseline_fit(obs, steps, targets, REG_COEFF)

    w, reference = hapg_fit(), numpy_blas()
    numpy_einsum()
    assert w is not None
    rel = float(np.linalg.norm(w - reference) / np.linalg.norm(reference))
    with ForeignLoad() as load:
        timings = time_group(
            {
                "hapg": hapg_fit,
                "numpy (BLAS Gram)": numpy_blas,
                "numpy (einsum Gram)": numpy_einsum,
            },
            timing,
        )
    return BaselineResult(net, rows, 2 * obs.shape[1] + 4, timings, rel, load.cores)


def report_baseline(cells: list[BaselineResult]) -> list[tuple[str, list[str]]]:
    print("\n## The linear baseline's ridge fit (hapg: one core)\n")
    threads = os.environ.get("OPENBLAS_NUM_THREADS", "OpenBLAS's default")
    print(f"numpy's BLAS threads: {threads}; a relative difference is ‖w_hapg − w_numpy‖/‖w_numpy‖")
    print("(numpy's lstsq drops singular values below ~1e-13 of the largest, so on an")
    print("ill-conditioned system the two differ by more than rounding; tests/test_sampling.py)\n")
    rows = []
    misses = []
    for c in cells:
        t = {k: v.median for k, v in c.timings.items()}
        rows.append(
            [
                c.net,
                str(c.rows),
                str(c.features),
                fmt_time(t["hapg"]),
                fmt_time(t["numpy (BLAS Gram)"]),
                fmt_time(t["numpy (einsum Gram)"]),
                f"{t['numpy (BLAS Gram)'] / t['hapg']:.2f}x",
                f"{c.rel_diff:.1e}",
                f"{c.foreign_load:.2f}",
            ]
        )
        target = BASELINE_TARGETS.get(c.rows) if c.net == "humanoid" else None
        if target is not None and t["hapg"] >= target:
            misses.append(f"{c.rows} rows: {fmt_time(t['hapg'])} (target {fmt_time(target)})")
    print_table(
        ["net", "rows", "features", "hapg", "numpy BLAS", "numpy einsum", "BLAS/hapg",
         "rel. diff", "other load"],
        rows,
    )  # fmt: skip
    return [("baseline fit, Humanoid: 500 rows < 10 ms, 5000 rows < 60 ms", misses)]


def parse_list(text: str, allowed: Sequence[str], what: str) -> list[str]:
    items = [s.strip().lower() for s in text.split(",") if s.strip()]
    bad = [s for s in items if s not in allowed]
    if bad:
        raise argparse.ArgumentTypeError(f"unknown {what} {bad}; choose from {list(allowed)}")
    return items


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="skip N=50000, fewer repeats")
    parser.add_argument(
        "--nets",
        type=lambda s: parse_list(s, list(NETS), "net"),
        default=list(NETS),
        help="comma-separated subset of: " + ",".join(NETS),
    )
    parser.add_argument(
        "--sizes",
        type=lambda s: [int(x) for x in parse_list(s, [str(n) for n in SIZES], "size")],
        default=None,
        help="comma-separated subset of: " + ",".join(map(str, SIZES)),
    )
    parser.add_argument(
        "--retries",
        type=int,
        default=2,
        help=f"re-runs of a cell timed while other processes used > {LOAD_LIMIT} cores "
        "(the least loaded attempt is kept; default 2)",
    )
    parser.add_argument(
        "--only",
        choices=["terms", "importance", "baseline"],
        default=None,
        help="run only the hapg_terms and single-observation cells, only the IS cells, or "
        "only the baseline-fit cells",
    )
    args = parser.parse_args(argv)
    if PEERS_MISSING is not None and args.only != "baseline":
        parser.error(f"PyTorch and JAX are needed for this comparison: {PEERS_MISSING}")
    timing = QUICK if args.quick else FULL
    sizes = args.sizes or [n for n in SIZES if not (args.quick and n > 5000)]

    if PEERS_MISSING is None:
        torch.set_num_threads(TORCH_THREADS)
    print(machine_info())
    # The GEMM rate is only the ceiling; see numpy_gemm_rate about the OPENBLAS_* variables.
    gemm = least_loaded("numpy GEMM", lambda: numpy_gemm_rate(timing), args.retries)
    print(
        f"numpy float64 GEMM 1000x1000 @ 1000x1000: {gemm.gflops:.1f} GFLOP/s "
        f"(other load {gemm.foreign_load:.2f} cores)"
    )
    print(f"timing: {timing}\n", flush=True)

    start = time.perf_counter()
    if args.only == "baseline":
        fits = [
            least_loaded(
                f"baseline fit {net} {rows} rows",
                lambda net=net, rows=rows: run_baseline_cell(net, rows, timing),
                args.retries,
            )
            for net in BASELINE_OBS_DIMS
            for rows in BASELINE_ROWS
        ]
        targets = report_baseline(fits)
        print("\n## Targets\n")
        for label, misses in targets:
            print(f"- {label}: {'PASS' if not misses else 'FAIL: ' + ', '.join(misses)}")
        print(f"\nbenchmark time: {time.perf_counter() - start:.0f} s")
        return
    terms = args.only != "importance"
    cells = [
        least_loaded(
            f"{NETS[name].name} N={n}",
            lambda name=name, n=n: run_cell(NETS[name], n, timing),
            args.retries,
        )
        for name in args.nets
        for n in sizes
        if terms
    ]
    importance = [
        least_loaded(
            f"IS {NETS[name].name} N={n}",
            lambda name=name, n=n: run_importance_cell(NETS[name], n, timing),
            args.retries,
        )
        for name in args.nets
        for n in sizes
        if args.only != "terms"
    ]
    samples = [
        least_loaded(
            f"{NETS[name].name} single observation",
            lambda name=name: run_sample(NETS[name], timing),
            args.retries,
        )
        for name in args.nets
        if terms
    ]
    report(cells, samples, gemm.gflops, importance)
    print(f"\nbenchmark time: {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
