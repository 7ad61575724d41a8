"""Time one bench_core cell of ``hapg_terms`` in a loop, for A/B runs and ``perf record``.

    python benchmarks/time_terms.py walker2d 5000          # median of calls over 3 s
    perf record -g python benchmarks/time_terms.py walker2d 5000 4

The batch is the one bench_core.py builds in shape: N rows of standard-normal observations,
actions and weights, trajectories of 500 steps (one trajectory if N < 500). The shared machine
is noisy, so compare two builds by alternating them (copy each build's ``hapg/_core*.so`` in
turn) rather than by two separate runs.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import hapg

NETS = {
    "swimmer": (8, (32, 32), 2),
    "walker2d": (17, (64, 64), 6),
    "humanoid": (348, (100, 50, 25), 17),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("net", choices=sorted(NETS))
    parser.add_argument("n", type=int, help="rows in the batch")
    parser.add_argument("seconds", type=float, nargs="?", default=3.0)
    args = parser.parse_args()
    obs_dim, hidden, act_dim = NETS[args.net]
    policy = hapg.GaussianMLPPolicy(obs_dim, act_dim, hidden_sizes=hidden, seed=0)
    rng = np.random.default_rng(0)
    obs = rng.standard_normal((args.n, obs_dim))
    actions = rng.standard_normal((args.n, act_dim))
    weights = rng.standard_normal(args.n)
    n_traj = max(args.n // 500, 1)
    lengths = np.full(n_traj, args.n // n_traj, dtype=np.int64)
    lengths[-1] += args.n - lengths.sum()
    v = rng.standard_normal(policy.num_params)
    for _ in range(3):
        policy.hapg_terms(obs, actions, weights, lengths, v)
    times = []
    start = time.perf_counter()
    while time.perf_counter() - start < args.seconds:
        t0 = time.perf_counter()
        policy.hapg_terms(obs, actions, weights, lengths, v)
        times.append(time.perf_counter() - t0)
    print(
        f"{args.net} N={args.n}: hapg_terms median {np.median(times) * 1e3:.3f} ms "
        f"over {len(times)} calls"
    )


if __name__ == "__main__":
    main()
