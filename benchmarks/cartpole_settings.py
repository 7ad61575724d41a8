"""Which HAPG settings learn the paper's continuous cart-pole: Table 1's against hapg's default.

    python benchmarks/cartpole_settings.py [--seeds 8] [--steps 500000]

For each setting and seed, it trains for ``--steps`` system probes (2 sampler workers, as
`hapg train` does) and reports the mean episode return (``rollout/ep_rew_mean``) over the
first and the last 10 % of the budget. "rose" counts the seeds whose last-10 % return is above
their first-10 % return. Returns are deterministic for a given seed and worker count, so the
numbers are the same on every run of this command on one machine; only the timings move.

The rows are:
- REINFORCE and HAPG with ``preset="paper"`` (Table 1 as printed: no baseline; HAPG
  |M0| = 1000, |M| = 100, p = 10, η = 0.05);
- both with hapg's default preset (the linear baseline; HAPG |M0| = 5000, |M| = 2000);
- HAPG with the default preset but |M| = 1000, to show what the inner batch size does.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import hapg

VARIANTS: dict[str, tuple[type, dict]] = {
    "REINFORCE, paper": (hapg.REINFORCE, {"preset": "paper"}),
    "REINFORCE, default": (hapg.REINFORCE, {}),
    "HAPG, paper": (hapg.HAPG, {"preset": "paper"}),
    "HAPG, default": (hapg.HAPG, {}),
    "HAPG, default, |M| = 1000": (hapg.HAPG, {"m": 1000}),
}


def run(algo: type, settings: dict, seed: int, steps: int) -> tuple[float, float]:
    model = algo("CartPole", seed=seed, verbose=0, workers=2, **settings)
    curve: list[tuple[int, float]] = []
    model.learn(
        steps, callback=lambda m: curve.append((m.num_timesteps, m.last_log["rollout/ep_rew_mean"]))
    )
    probes, returns = np.array(curve).T
    first = returns[probes <= 0.1 * steps].mean()
    last = returns[probes >= 0.9 * steps].mean()
    return float(first), float(last)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=8)
    parser.add_argument("--steps", type=int, default=500_000)
    args = parser.parse_args()
    print(f"continuous cart-pole, {args.steps} probes, seeds 0–{args.seeds - 1}, 2 workers")
    print(
        "setting                     | first 10 % (per seed)                | last 10 % (per seed)                 | rose | median last | s/run"
    )
    for name, (algo, settings) in VARIANTS.items():
        started = time.perf_counter()
        results = np.array([run(algo, settings, seed, args.steps) for seed in range(args.seeds)])
        seconds = (time.perf_counter() - started) / args.seeds
        first, last = np.round(results.T).astype(int)
        rose = int((results[:, 1] > results[:, 0]).sum())
        print(
            f"{name:27s} | {' '.join(f'{x:4d}' for x in first):36s} | "
            f"{' '.join(f'{x:4d}' for x in last):36s} | {rose}/{args.seeds}  | "
            f"{np.median(results[:, 1]):11.0f} | {seconds:5.1f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
