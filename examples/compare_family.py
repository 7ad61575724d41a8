"""Every method of the family on the paper's continuous cart-pole, 3 seeds each: a smoke study.

    python examples/compare_family.py                      # 10 min on 2 cores (docs/algorithms.md)
    python examples/compare_family.py --out runs/family --seeds 3 --total-steps 500000

It runs the two commands a user would type,

    hapg compare --envs CartPole --algos all --seeds 3 --out runs/family
    hapg plot runs/family

with hapg's default settings for each method (hapg/presets.py). This is not the fair
comparison of the family: each method has the step size picked on two tuning seeds of this
task (benchmarks/family_settings.py), and three seeds say little. docs/algorithms.md shows
the figure it makes and what it shows. Re-running the command resumes the study.
"""

from __future__ import annotations

import argparse
import sys
import time

from hapg.cli import main as hapg


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="runs/family")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--total-steps", type=int, help="budget per run (default: Table 1's)")
    args = parser.parse_args()
    budget = [] if args.total_steps is None else ["--total-steps", str(args.total_steps)]
    started = time.perf_counter()
    compare = ["compare", "--envs", "CartPole", "--algos", "all", "--seeds", str(args.seeds)]
    # A job that fails (an importance weight past its bound, say) keeps its folder and its
    # curve up to there; the report shows the rest, and the exit code says a job failed.
    code = hapg([*compare, *budget, "--out", args.out])
    print(f"study: {time.perf_counter() - started:.0f} s")
    sys.exit(hapg(["plot", args.out]) or code)


if __name__ == "__main__":
    main()
