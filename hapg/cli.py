"""The ``hapg`` command: ``hapg train``, ``evaluate``, ``compare`` and ``plot``.

Anything a user typed that cannot work ends in a one-line ``hapg: error: …`` and exit code 1
(argparse's own usage errors exit with 2); Ctrl-C or SIGTERM saves a checkpoint and exits
with 130.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from pathlib import Path
from typing import Any

DEFAULT_ENV = "CartPole"


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("hapg")
    except PackageNotFoundError:  # run from a checkout that was never installed
        return "unknown"


def _methods_help() -> str:
    from hapg.methods import METHODS

    return "methods:\n" + "\n".join(f"  {name:10s} {m.summary}" for name, m in METHODS.items())


# Settings that a command sets with a flag of its own: --set may not give one of them as well
# as its flag (which of the two would win is not obvious).
FLAG_SETTINGS = {
    "total_steps": ("--total-steps", "total_steps"),
    "workers": ("--workers", "workers"),
    "diagnostics_every": ("--diagnostics", "diagnostics"),
}


def _given_flags(args: argparse.Namespace) -> dict[str, str]:
    """The settings whose own flag was given on this command line, with the flag's name."""
    return {
        key: flag
        for key, (flag, attr) in FLAG_SETTINGS.items()
        if getattr(args, attr, None) is not None
    }


def _positive_int(text: str) -> int:
    """An argparse type: a whole number of 1 or more."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected 1 or more, got {value}")
    return value


def _parser() -> argparse.ArgumentParser:
    from hapg.methods import METHOD_NAMES

    parser = argparse.ArgumentParser(
        prog="hapg",
        description="Train, evaluate and compare HAPG, REINFORCE and the variance-reduced "
        "policy-gradient family.",
    )
    parser.add_argument("--version", action="version", version=f"hapg {_version()}")
    commands = parser.add_subparsers(dest="command", required=True)

    train = commands.add_parser(
        "train",
        help="train a policy (default: HAPG on the continuous cart-pole)",
        description="Train a policy. With no flags: HAPG on the paper's continuous cart-pole "
        "with hapg's default settings, into runs/CartPole-hapg-seed0.",
        epilog=_methods_help(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    train.add_argument("--env", help=f"Table 1 task or Gymnasium id (default {DEFAULT_ENV})")
    train.add_argument(
        "--algo", choices=METHOD_NAMES, metavar="NAME", help="the method (default hapg; see below)"
    )
    train.add_argument(
        "--preset",
        choices=("paper", "default"),
        help="paper: the method's own paper's settings (Table 1 for HAPG and REINFORCE; Table 1's "
        "six tasks only; some methods have none); default (the default): hapg's measured "
        "settings, listed in hapg/presets.py, or generic ones for other envs",
    )
    train.add_argument("--seed", type=int, help="run seed (default 0)")
    train.add_argument("--total-steps", type=int, help="budget in system probes")
    train.add_argument("--workers", type=int, help="sampler worker processes (default 2)")
    train.add_argument(
        "--out",
        type=Path,
        help="run folder (default runs/ENV-METHOD-seedSEED, as compare names it)",
    )
    train.add_argument(
        "--resume",
        type=Path,
        metavar="DIR",
        help="continue the run in DIR (or from a checkpoint file of it, such as "
        "DIR/checkpoint-previous.npz; a file saved with model.save() goes on in --out); "
        "--total-steps sets a new budget, and the other settings flags, if given, must "
        "equal the run's own",
    )
    train.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="any other RunConfig setting, e.g. --set lr=0.02 --set m=1000",
    )
    train.add_argument(
        "--diagnostics",
        type=int,
        metavar="K",
        help="every K iterations, compare the gradient estimate with an independent "
        "large-batch gradient at the same θ, and a correction with a second one (logged as "
        "diagnostics/*; their probes are not counted); the batch size is --set "
        "diagnostics_probes=N (20000)",
    )
    train.add_argument(
        "--log-interval",
        type=_positive_int,
        default=10,
        help="print a table every N iterations (10)",
    )
    train.add_argument("--no-progress", action="store_true", help="hide the progress bar")

    evaluate = commands.add_parser("evaluate", help="run a trained policy and report its return")
    evaluate.add_argument("run_dir", type=Path, help="a run folder, or a checkpoint file")
    evaluate.add_argument("--episodes", type=int, default=10, help="episodes to run (10)")
    evaluate.add_argument("--stochastic", action="store_true", help="sample instead of the mode")
    evaluate.add_argument("--seed", type=int, default=0, help="seed of the evaluation env (0)")
    evaluate.add_argument(
        "--video", action="store_true", help="record each episode to RUN_DIR/videos (needs moviepy)"
    )
    compare = commands.add_parser(
        "compare",
        help="run a multi-seed study: every (env, algo, seed) job, each in its run folder",
        description="Run every (env, algorithm, seed) job of a study into OUT, one run folder "
        "per job as `hapg train` writes it. Finished jobs are skipped and interrupted ones "
        "resumed, so re-running the same command finishes a study. Then: hapg plot OUT.",
    )
    compare.add_argument("--envs", nargs="+", required=True, help="Table 1 tasks or env ids")
    compare.add_argument(
        "--algos",
        nargs="+",
        choices=(*METHOD_NAMES, "all"),
        default=["hapg", "reinforce"],
        metavar="NAME",
        help="methods to compare, or all (default: hapg reinforce); see hapg train --help",
    )
    compare.add_argument("--seeds", type=int, default=10, help="seeds 0..N-1 (10, as the paper)")
    compare.add_argument("--preset", choices=("paper", "default"), help="as for hapg train")
    compare.add_argument("--total-steps", type=int, help="budget per run (default: the preset's)")
    compare.add_argument("--out", type=Path, required=True, help="the study folder")
    compare.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="as for hapg train"
    )
    compare.add_argument(
        "--diagnostics", type=int, metavar="K", help="as for hapg train (every method)"
    )
    compare.add_argument("--backend", choices=("local", "ray"), default="local")
    compare.add_argument(
        "--jobs",
        type=int,
        help="jobs at once (default: the number of cores); with --backend ray, the CPUs of "
        "the Ray instance it starts when no --address is given",
    )
    compare.add_argument("--address", help="ray backend: the cluster's address (default: local)")
    compare.add_argument(
        "--summaries",
        type=Path,
        metavar="DIR",
        help="write a compact summary of each finished run into DIR (hapg plot DIR reads them)",
    )

    plot = commands.add_parser(
        "plot",
        help="figures and tables of a study folder",
        description="Write figure-<task>.png, figure-all.png and results.md for the runs in "
        "DIR: mean return against system probes with bootstrap bands, final return, probes "
        "to a threshold, area under the curve and IQM (docs/guide/studies.md).",
    )
    plot.add_argument(
        "study_dir",
        type=Path,
        nargs="+",
        help="a folder of run folders or run summaries, or several whose runs are pooled",
    )
    plot.add_argument("--out", type=Path, help="where to write (default DIR/report, of the first)")
    plot.add_argument("--confidence", type=float, default=0.9, help="interval level (0.9)")
    plot.add_argument("--n-boot", type=int, default=2000, help="bootstrap resamples (2000)")
    plot.add_argument("--seed", type=int, default=0, help="seed of the bootstrap (0)")
    plot.add_argument(
        "--reference",
        metavar="NAME",
        help="measure every method against this one: probes to its final return, normalized "
        "scores, performance profiles (e.g. reinforce)",
    )
    plot.add_argument("--title", help="the heading of results.md (default: Results: DIR's name)")
    for command in (train, evaluate, compare, plot):
        # An argument a command does not know is reported with that command's usage.
        command.set_defaults(command_parser=command)
    return parser


def _parse_settings(pairs: list[str], flags: dict[str, str]) -> dict[str, Any]:
    """``KEY=VALUE`` strings to RunConfig overrides, each converted to its field's type."""
    from hapg.config import RunConfig

    types = {f.name: f.type for f in dataclasses.fields(RunConfig)}
    settings: dict[str, Any] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep:
            raise ValueError(f"--set {pair!r}: expected KEY=VALUE")
        if not key:
            raise ValueError(f"--set {pair!r}: expected KEY=VALUE, with a setting's name as KEY")
        if key in ("env", "algo", "seed"):
            raise ValueError(f"--set {key}: use --{key} instead")
        if key in flags:
            raise ValueError(f"--set {key}: given with {flags[key]} too; give one of the two")
        if key in settings:
            raise ValueError(f"--set {key}: given twice; give each setting once")
        if key not in types:
            raise ValueError(f"--set {key}: unknown setting; known: {', '.join(sorted(types))}")
        kind = str(types[key])
        try:
            if kind == "int":
                settings[key] = int(value)
            elif kind == "float":
                settings[key] = float(value)
            elif kind == "bool":
                if value.lower() not in ("true", "false", "1", "0"):
                    raise ValueError
                settings[key] = value.lower() in ("true", "1")
            elif kind.startswith("tuple[float"):
                settings[key] = tuple(float(h) for h in value.split(",") if h)
            elif kind.startswith("tuple"):
                settings[key] = tuple(int(h) for h in value.split(",") if h)
            else:
                settings[key] = value
        except ValueError:
            raise ValueError(f"--set {key}={value!r}: expected a value of type {kind}") from None
    return settings


def _train(args: argparse.Namespace) -> int:
    import hapg
    from hapg.checkpoint import CHECKPOINT_NAME
    from hapg.presets import make_config, task_name

    if args.resume is not None:
        run_dir = _resumed_run_dir(args.resume, args.out)
        algo = hapg.load(args.resume, run_dir=run_dir)
        _check_resume_flags(args, algo.config, run_dir)
        total = args.total_steps or algo.config.total_steps
    else:
        env = DEFAULT_ENV if args.env is None else args.env
        algo_name = args.algo or "hapg"
        seed = 0 if args.seed is None else args.seed
        settings = _parse_settings(args.set, _given_flags(args))
        if args.total_steps is not None:
            settings["total_steps"] = args.total_steps
        if args.workers is not None:
            settings["workers"] = args.workers
        if args.diagnostics is not None:
            settings["diagnostics_every"] = args.diagnostics
        label = (task_name(env) or env).replace("/", "_")
        # Named from the run's settings with its preset applied, as hapg compare names it.
        method = make_config(env, algo_name, preset=args.preset, seed=seed, **settings).method
        run_dir = args.out or Path("runs") / f"{label}-{method}-seed{seed}"
        _check_out_is_not_a_file(run_dir)
        if (run_dir / CHECKPOINT_NAME).exists():
            raise ValueError(
                f"{run_dir} already holds a run; continue it with --resume {run_dir}, "
                "or pick another --out"
            )
        if (run_dir / "config.json").exists():
            raise ValueError(
                f"{run_dir} holds what is left of a run that stopped before its first "
                "checkpoint; remove the folder or pick another --out"
            )
        cls = hapg.algos.ALGORITHMS[algo_name]
        algo = cls(env, preset=args.preset, seed=seed, run_dir=run_dir, **settings)
        total = algo.config.total_steps
    algo.progress_bar = not args.no_progress
    algo.log_interval = args.log_interval
    print(
        f"hapg: training {algo.name} on {algo.config.env}, seed {algo.config.seed}, into {run_dir}"
    )
    from hapg.compare import terminate_as_interrupt

    terminate_as_interrupt()  # a job scheduler's SIGTERM saves the checkpoint, as Ctrl-C does
    if algo.num_timesteps >= total:
        print(
            f"hapg: the run has spent {algo.num_timesteps} probes already, its budget is "
            f"{total}: nothing to train (a larger --total-steps goes on)"
        )
    try:
        algo.learn(total)
    except KeyboardInterrupt:
        print(
            f"\nhapg: interrupted after iteration {algo.iteration}; checkpoint saved. "
            f"Continue with: hapg train --resume {run_dir}",
            file=sys.stderr,
        )
        return 130
    try:
        mean, std = algo.evaluate(episodes=5)
    except KeyboardInterrupt:
        print(f"\nhapg: interrupted while evaluating; the run is complete in {run_dir}",
              file=sys.stderr)  # fmt: skip
        return 130
    # A run stops at the end of the iteration that reaches its budget, so it may spend more.
    budget = "" if algo.num_timesteps == total else f" (budget {total}; the last batch ran over)"
    print(
        f"hapg: done after {algo.num_timesteps} system probes{budget}; deterministic return "
        f"{mean:.1f} ± {std:.1f} over 5 episodes; curve in {run_dir / 'learning_curve.png'}"
    )
    return 0


def _check_out_is_not_a_file(out: Path) -> None:
    """A run folder given with --out may be new or a folder, not an existing file."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: a file, not a folder; pick another --out")


def _resumed_run_dir(resume: Path, out: Path | None) -> Path:
    """Where ``--resume`` goes on: the run folder given, or the one that holds the checkpoint
    file given; a file saved outside a run folder (``model.save``) goes on in ``--out``."""
    from hapg.checkpoint import CHECKPOINT_NAME, PREVIOUS_CHECKPOINT_NAME, holds_run

    if resume.is_dir():
        return resume
    if not resume.exists():
        raise ValueError(f"--resume {resume}: no such file or run folder")
    folder = resume.parent
    if resume.name in (CHECKPOINT_NAME, PREVIOUS_CHECKPOINT_NAME) or holds_run(folder):
        return folder  # a checkpoint of the run in that folder
    if out is None:
        raise ValueError(
            f"--resume {resume}: this file is not in a run folder; give --out DIR, the "
            "folder the run goes on in"
        )
    _check_out_is_not_a_file(out)
    if holds_run(out):
        raise ValueError(
            f"--out {out}: this folder holds a run already; continue that one with "
            f"--resume {out}, or pick another --out"
        )
    return out


def _check_resume_flags(args: argparse.Namespace, config: Any, run_dir: Path) -> None:
    """``--resume`` goes on with the run's own settings: a flag given beside it must say the
    same, or a ValueError names the flag, the run's value and the given one."""
    from dataclasses import asdict

    from hapg.presets import make_config, resolve_env

    def refuse(flag: str, own: Any, given: Any) -> None:
        raise ValueError(
            f"--resume {args.resume}: {flag} is {own!r} for this run, not {given!r} "
            "(drop the flag to go on with the run's own)"
        )

    if args.env is not None and resolve_env(args.env) != config.env:
        refuse("--env", config.env, args.env)
    for flag, given, own in (
        ("--algo", args.algo, config.algo),
        ("--seed", args.seed, config.seed),
        ("--workers", args.workers, config.workers),
        ("--diagnostics", args.diagnostics, config.diagnostics_every),
    ):
        if given is not None and given != own:
            refuse(flag, own, given)
    if args.out is not None and args.out.resolve() != run_dir.resolve():
        refuse("--out", str(run_dir), str(args.out))
    own_settings = asdict(config)
    settings = _parse_settings(args.set, _given_flags(args))
    for key, value in settings.items():
        if own_settings[key] != value:
            refuse(f"--set {key}", own_settings[key], value)
    if args.preset is not None:
        # What the preset would have made, with the flags given, against what the run has.
        expected = make_config(
            config.env, config.algo, preset=args.preset, seed=config.seed,
            **{**settings, "workers": config.workers,
               "diagnostics_every": config.diagnostics_every},
        )  # fmt: skip
        for key, value in asdict(expected).items():
            if key != "total_steps" and own_settings[key] != value:
                refuse(f"--preset {args.preset}: {key}", own_settings[key], value)


def _evaluate(args: argparse.Namespace) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering, before mujoco is imported
    import hapg
    from hapg.checkpoint import CHECKPOINT_NAME

    # The checkpoint alone: it holds the settings, so a damaged config.json beside it (the
    # run's record, which resuming needs) does not stop an evaluation.
    is_dir = args.run_dir.is_dir()
    algo = hapg.load(args.run_dir / CHECKPOINT_NAME if is_dir else args.run_dir)
    folder = None
    if args.video:
        base = args.run_dir if is_dir else args.run_dir.parent
        folder = base / "videos"
    mean, std = algo.evaluate(
        args.episodes, deterministic=not args.stochastic, seed=args.seed, video_folder=folder
    )
    print(f"mean return {mean:.2f} ± {std:.2f} over {args.episodes} episodes")
    if folder is not None:
        print(f"videos in {folder}")
    return 0


def _compare(args: argparse.Namespace) -> int:
    from hapg.compare import JobResult, plan_study, run_study, terminate_as_interrupt

    settings = _parse_settings(args.set, _given_flags(args))
    if args.diagnostics is not None:
        settings["diagnostics_every"] = args.diagnostics
    if args.seeds < 1:
        raise ValueError(f"--seeds: expected 1 or more, got {args.seeds}")
    from hapg.methods import METHOD_NAMES

    algos = list(METHOD_NAMES) if "all" in args.algos else args.algos
    study = plan_study(
        args.envs,
        algos,
        range(args.seeds),
        args.out,
        preset=args.preset,
        total_steps=args.total_steps,
        settings=settings,
    )
    total = len(study.jobs)
    print(f"hapg: {total} jobs into {study.out} ({args.backend} backend)")
    finished = 0

    def report(result: JobResult) -> None:
        nonlocal finished
        finished += 1
        if result.status == "failed":
            detail = f"failed: {result.error}"
        elif result.status == "stopped":
            detail = f"stopped at {result.num_timesteps} probes: {result.error}"
        elif result.status == "skipped":
            detail = "already finished"
        else:
            last = "" if result.last_return is None else f", last return {result.last_return:.1f}"
            detail = f"{result.num_timesteps} probes in {result.seconds:.0f} s{last}"
        print(f"[{finished}/{total}] {result.label}: {detail}", flush=True)

    terminate_as_interrupt()  # a kill stops the jobs too, each with its checkpoint
    try:
        results = run_study(
            study, backend=args.backend, jobs=args.jobs, address=args.address, on_result=report,
            summaries=args.summaries,
        )  # fmt: skip
    except KeyboardInterrupt:
        print(
            "\nhapg: interrupted; the running jobs saved checkpoints. Run the same command "
            "again to finish the study.",
            file=sys.stderr,
        )
        return 130
    failed = [r for r in results if r.status == "failed"]
    if failed:
        print(f"hapg: error: {len(failed)} of {total} jobs failed: {failed[0].label}: "
              f"{failed[0].error}", file=sys.stderr)  # fmt: skip
        return 1
    stopped = [r for r in results if r.status == "stopped"]
    if stopped:
        print(f"hapg: {len(stopped)} of {total} runs stopped on an error before their budget "
              "(each folder's stopped.json says why); a re-run skips them")  # fmt: skip
    print(f"hapg: study complete; figures and tables with: hapg plot {study.out}")
    return 0


def _plot(args: argparse.Namespace) -> int:
    from hapg.report import write_report

    paths = write_report(
        args.study_dir,
        args.out,
        confidence=args.confidence,
        n_boot=args.n_boot,
        seed=args.seed,
        reference=args.reference,
        title=args.title,
    )
    for path in paths:
        print(path)
    return 0


COMMANDS = {"train": _train, "evaluate": _evaluate, "compare": _compare, "plot": _plot}


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``hapg`` command; returns the exit code."""
    parser = _parser()
    args, unknown = parser.parse_known_args(argv)
    if unknown:
        # Reported by the parser whose place it is in: before the command's name, the top
        # level's; after it, the command's.
        given = sys.argv[1:] if argv is None else list(argv)
        before = given.index(unknown[0]) < given.index(args.command)
        (parser if before else args.command_parser).error(
            f"unrecognized arguments: {' '.join(unknown)}"
        )
    # --env module:Id imports the module from the current folder too, as `python -m hapg`
    # does (a console script's sys.path starts at its own folder). Last, so that a file here
    # does not hide an installed package.
    if os.getcwd() not in sys.path and "" not in sys.path:
        sys.path.append(os.getcwd())
    from gymnasium.error import Error as GymnasiumError

    from hapg.algos import TrainingError
    from hapg.sampling import WorkerError

    try:
        return COMMANDS[args.command](args)
    except (ValueError, OSError, TrainingError, WorkerError, RuntimeError, GymnasiumError) as e:
        lines = str(e).strip().splitlines() or [type(e).__name__]
        # A worker's traceback is for developers; the user gets its first and last lines.
        message = lines[0] if len(lines) == 1 else f"{lines[0]} {lines[-1].strip()}"
        print(f"hapg: error: {message}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
