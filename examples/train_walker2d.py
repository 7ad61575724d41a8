"""Train on Walker2d-v5 with the paper's settings (Table 1), with HAPG or REINFORCE.

    python examples/train_walker2d.py [--algo hapg|reinforce] [--total-steps 3000000] [--seed 0]

The paper's budget is 3 million system probes. With 2 workers on 2 cores that took 3 to 4
minutes per algorithm (`python benchmarks/bench_training_share.py`, which times this very run;
benchmarks/results_training_share.txt). Pass a smaller --total-steps for a first look. Ctrl-C saves a checkpoint; continue with
``hapg train --resume runs/example-walker2d-ALGO``.
"""

import argparse

import hapg


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algo", choices=("hapg", "reinforce"), default="hapg")
    parser.add_argument("--total-steps", type=int, default=3_000_000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    algorithm = hapg.HAPG if args.algo == "hapg" else hapg.REINFORCE
    model = algorithm(
        "Walker2d-v5",
        preset="paper",
        seed=args.seed,
        run_dir=f"runs/example-walker2d-{args.algo}",
        progress_bar=True,
    )
    model.log_interval = 10
    model.learn(args.total_steps)
    mean, std = model.evaluate(episodes=5)
    print(f"return of the mean action: {mean:.1f} ± {std:.1f}")


if __name__ == "__main__":  # the sampler's worker processes import this file
    main()
