"""Gradients, Hessian-vector products and the HAPG correction of a Walker2d-sized policy.

Run: python examples/policy_derivatives.py

It builds the paper's Walker2d net (17-64-64-6), makes a batch of 10 trajectories of 500
random steps, and prints the three numbers HAPG needs, with a finite-difference check of the
Hessian-vector product beside them.
"""

import time

import numpy as np

import hapg

rng = np.random.default_rng(0)
policy = hapg.GaussianMLPPolicy(obs_dim=17, act_dim=6, hidden_sizes=(64, 64), seed=0)
n_traj, horizon = 10, 500
obs = rng.standard_normal((n_traj * horizon, 17))
actions = policy.sample(obs, rng)
weights = rng.standard_normal(n_traj * horizon)  # stands in for Ψ_h = return-to-go − baseline
lengths = np.full(n_traj, horizon, dtype=np.int64)
v = 1e-2 * rng.standard_normal(policy.num_params)  # stands in for θ_t − θ_{t−1}

start = time.perf_counter()
g, delta = policy.hapg_terms(obs, actions, weights, lengths, v)
elapsed = time.perf_counter() - start
hv = policy.hvp(obs, actions, weights, v)

# Central difference of the gradient along v, for comparison.
theta, h = policy.get_params(), 1e-5
policy.set_params(theta + h * v)
g_plus = policy.grad(obs, actions, weights)
policy.set_params(theta - h * v)
g_minus = policy.grad(obs, actions, weights)
policy.set_params(theta)
fd = (g_plus - g_minus) / (2 * h)

print(f"policy: 17-64-64-6 Gaussian, d = {policy.num_params} parameters")
print(f"batch: {n_traj} trajectories x {horizon} steps = {len(obs)} rows")
print(f"|g|      = {np.linalg.norm(g):.6f}   (sum of w_h grad log pi over the batch)")
print(f"|H v|    = {np.linalg.norm(hv):.6f}")
print(
    f"|delta|  = {np.linalg.norm(delta):.6f}   (HAPG correction, eq. 15, summed over trajectories)"
)
print(f"H v vs central difference: relative gap {np.linalg.norm(hv - fd) / np.linalg.norm(hv):.2e}")
print(f"hapg_terms took {elapsed * 1e3:.2f} ms on {hapg.num_threads()} threads")
