"""``hvp`` (Σ_i w_i ∇²ℓ_i v, one dual pass) on Table 1's Walker2d and Humanoid nets, one thread.

    python benchmarks/bench_hvp.py
    PYTHONPATH=/tmp/build-before python benchmarks/bench_hvp.py     # another build, in turn

Prints the median of 15 calls on 5000 rows of standard-normal observations, actions and
weights. Compare two builds by running them in turn, several times: the shared machine's speed
moves between runs.
"""

from __future__ import annotations

import statistics
import time

import numpy as np

import hapg
from hapg.policies import GaussianMLPPolicy

NETS = {"walker2d": (17, (64, 64), 6), "humanoid": (348, (100, 50, 25), 17)}


def main() -> None:
    hapg.set_num_threads(1)
    cells = []
    for name, (obs_dim, hidden, act_dim) in NETS.items():
        rng = np.random.default_rng(0)
        policy = GaussianMLPPolicy(obs_dim, act_dim, hidden, seed=0)
        n = 5000
        obs = rng.standard_normal((n, obs_dim))
        actions = rng.standard_normal((n, act_dim))
        weights = rng.standard_normal(n)
        v = rng.standard_normal(policy.num_params)
        times = []
        for _ in range(15):
            started = time.perf_counter()
            policy.hvp(obs, actions, weights, v)
            times.append(time.perf_counter() - started)
        cells.append(f"{name} {1e3 * statistics.median(times):.2f} ms")
    print(f"hvp, N = 5000, one thread: {'; '.join(cells)}")


if __name__ == "__main__":
    main()
