"""Load a finished (or interrupted) run and evaluate its policy.

    python examples/evaluate_run.py RUN_DIR [--episodes 10]

RUN_DIR is a folder that ``hapg train`` or ``run_dir=`` wrote, or a file that ``.save()`` wrote.
"""

import argparse

import hapg


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir")
    parser.add_argument("--episodes", type=int, default=10)
    args = parser.parse_args()

    try:
        model = hapg.load(args.run_dir)
    except (OSError, ValueError) as e:  # no such folder, or not a hapg checkpoint
        raise SystemExit(f"evaluate_run.py: {e}") from None
    print(f"{model.name} on {model.config.env}: {model.num_timesteps} system probes trained")
    for deterministic in (True, False):
        mean, std = model.evaluate(episodes=args.episodes, deterministic=deterministic)
        kind = "mean action" if deterministic else "sampled actions"
        print(f"  {kind}: return {mean:.1f} ± {std:.1f} over {args.episodes} episodes")


if __name__ == "__main__":
    main()
