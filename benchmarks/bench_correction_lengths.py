"""HAPG's correction on short trajectories against one long one, on one thread.

    python benchmarks/bench_correction_lengths.py                 # Humanoid's net, 22 steps
    python benchmarks/bench_correction_lengths.py walker2d --length 30

``hapg_correction`` evaluates each trajectory at its own point θ(a) = θ_prev + a·v, so a
batch of short trajectories (a random policy's falls: about 22 steps on Humanoid) makes many
small passes, and each pays for what a pass sets up once: θ(a), the weights' copy for the
reverse pass, the buffers. This times the same number of rows as trajectories of
``--length`` steps and as one trajectory, and prints the medians and their ratio (the ratio
moves less with the shared machine's speed than either time). To compare two builds, run
them in turn (``PYTHONPATH`` set to one build's install folder, then the other's).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

import hapg
from hapg.policies import GaussianMLPPolicy

NETS = {  # obs_dim, hidden, act_dim: Table 1's nets
    "swimmer": (8, (32, 32), 2),
    "walker2d": (17, (64, 64), 6),
    "humanoid": (348, (100, 50, 25), 17),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("net", nargs="?", default="humanoid", choices=sorted(NETS))
    parser.add_argument("--length", type=int, default=22, help="steps per short trajectory")
    parser.add_argument("--rows", type=int, default=512)
    parser.add_argument("--calls", type=int, default=40)
    args = parser.parse_args()
    hapg.set_num_threads(1)  # as a study job runs
    obs_dim, hidden, act_dim = NETS[args.net]
    rng = np.random.default_rng(0)
    policy = GaussianMLPPolicy(obs_dim, act_dim, hidden, seed=0)
    theta = policy.get_params()
    v = 1e-3 * rng.standard_normal(policy.num_params)
    n = args.rows // args.length * args.length
    obs = rng.standard_normal((n, obs_dim))
    actions = rng.standard_normal((n, act_dim))
    weights = rng.standard_normal(n)
    short = np.full(n // args.length, args.length, dtype=np.int64)
    alphas = rng.random(len(short))
    times: dict[str, list[float]] = {"short": [], "long": []}
    for _ in range(args.calls):  # alternated, so that both see the same machine
        for name, lengths, a in (("short", short, alphas), ("long", np.array([n]), alphas[:1])):
            started = time.perf_counter()
            policy.hapg_correction(obs, actions, weights, lengths, theta, v, a)
            times[name].append(time.perf_counter() - started)
    short_ms = 1e3 * statistics.median(times["short"])
    long_ms = 1e3 * statistics.median(times["long"])
    print(
        f"{args.net}, {n} rows: {len(short)} trajectories of {args.length} steps "
        f"{short_ms:.2f} ms, one of {n} steps {long_ms:.2f} ms, ratio {short_ms / long_ms:.2f} "
        f"(medians of {args.calls} calls, one thread)"
    )


if __name__ == "__main__":
    main()
