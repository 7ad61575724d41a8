"""Reproduce the paper's Figure 1: HAPG against REINFORCE on its six tasks, over many seeds.

    python examples/reproduce_figure1.py --out runs/figure1            # the full study
    python examples/reproduce_figure1.py --quick --out runs/figure1-quick
    python examples/reproduce_figure1.py --tasks CartPole Swimmer-v5 --seeds 5

The full study is Table 1 as printed (``preset="paper"``): six tasks, both algorithms, 10
seeds, each run with the paper's budget; for a seed, both algorithms start from the same
random policy, as in the paper. It has not been run in full: scaled from the quick study's
run times (docs/study-protocol.md gives them per task) it takes about 13 hours on 2 cores,
most of it Humanoid and HumanoidStandup. ``--quick`` runs 3 seeds, the full budget on the
cart-pole, Swimmer and Reacher, and shorter runs on Walker2d, Humanoid and HumanoidStandup:
22 minutes on a 2-core Zen 5 VM and 43 on a Zen 3 one, as measured for docs/results.md.

Re-running the same command skips finished runs and resumes interrupted ones. The figures and
tables go to OUT/report (``hapg plot OUT`` makes them again). ``--backend ray`` runs each job
as a task on a Ray cluster (``--address``); the numbers are the same.
"""

from __future__ import annotations

import argparse
import time

from hapg.compare import plan_study, run_study
from hapg.report import write_report

TASKS = ["CartPole", "Swimmer-v5", "Reacher-v5", "Walker2d-v5", "Humanoid-v5", "HumanoidStandup-v5"]
# --quick: budgets in system probes where they are shorter than Table 1's.
QUICK_BUDGETS = {"Walker2d-v5": 1_000_000, "Humanoid-v5": 300_000, "HumanoidStandup-v5": 300_000}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="runs/figure1")
    parser.add_argument(
        "--quick", action="store_true", help="3 seeds, shorter runs (about 22 minutes on 2 cores)"
    )
    parser.add_argument("--seeds", type=int, help="seeds 0..N-1 (10; --quick: 3)")
    parser.add_argument("--tasks", nargs="+", default=TASKS, help="a subset of the six tasks")
    parser.add_argument("--total-steps", type=int, help="one budget for every run")
    parser.add_argument("--preset", choices=("paper", "default"), default="paper")
    parser.add_argument("--backend", choices=("local", "ray"), default="local")
    parser.add_argument("--address", help="Ray cluster address")
    args = parser.parse_args()
    seeds = range(args.seeds or (3 if args.quick else 10))

    budgets = args.total_steps or (QUICK_BUDGETS if args.quick else None)  # None: Table 1's
    study = plan_study(
        args.tasks,
        ["hapg", "reinforce"],
        seeds,
        args.out,
        preset=args.preset,
        total_steps=budgets,
    )
    print(f"{len(study.jobs)} runs into {args.out}")
    started = time.perf_counter()
    run_study(
        study,
        backend=args.backend,
        address=args.address,
        on_result=lambda r: print(
            f"{r.label}: {r.status}, {r.num_timesteps} probes, {r.seconds:.0f} s"
        ),
    )
    print(f"study: {time.perf_counter() - started:.0f} s")
    for path in write_report(args.out):
        print(path)


if __name__ == "__main__":
    main()
