"""Compose a method of your own from the family's axes, train it, and compare it with HAPG.

    python examples/custom_estimator.py                    # five short cart-pole runs

Every method of hapg is one recursion with a few axes (docs/algorithms.md): the correction
(Hessian-aided or importance-weighted), its anchor, the restart rule, the momentum and the step
rule. Any named method takes any of them as a setting; here, PAGE-PG's coin with HAPG's
Hessian-aided correction and Adam steps. Such a run is filed under its own name,
``pagepg-correction_hessian-optimizer_adam``, so it sits beside HAPG in one study.
"""

from __future__ import annotations

import argparse

import hapg
from hapg.compare import plan_study, run_study
from hapg.report import write_report

#: The new method: PAGE's probabilistic restarts, HAPG's exact Hessian-aided correction (no
#: importance weights), and Adam on the running estimate.
AXES = {"correction": "hessian", "optimizer": "adam", "lr": 0.005}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="runs/custom")
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--total-steps", type=int, default=300_000)
    args = parser.parse_args()

    # One run, from the Python API: a Hessian-aided PAGE with Adam.
    model = hapg.PAGEPG("CartPole", seed=0, verbose=0, workers=0, **AXES)
    model.learn(args.total_steps // 3)
    mean, _ = model.evaluate(episodes=3)
    print(f"{model.config.method}: return of the mean action {mean:.1f}")

    # The same method beside HAPG in one study (as `hapg compare` runs it).
    seeds = range(args.seeds)
    study = plan_study(["CartPole"], ["hapg"], seeds, args.out, total_steps=args.total_steps)
    custom = plan_study(
        ["CartPole"], ["pagepg"], seeds, args.out, total_steps=args.total_steps, settings=AXES
    )
    study.jobs += custom.jobs
    run_study(study, on_result=lambda r: print(f"{r.label}: {r.status}, {r.seconds:.0f} s"))
    for path in write_report(args.out):
        print(path)


if __name__ == "__main__":
    main()
