"""The fair study of the family: every method tuned alike, then run on the evaluation seeds.

    python studies/family_study.py plan                 # every stage: runs, summarized, cost
    python studies/family_study.py run tune-cartpole    # one stage (resumes; --jobs 2)
    python studies/family_study.py run remaining        # every stage not complete, in order
    python studies/family_study.py picks                # each method's pick, from the summaries
    python studies/family_study.py report               # hapg plot of the evaluation summaries,
                                                        # and estimators.md beside it
    python studies/family_study.py calibrate            # ‖ĝ₀‖ per task (scales plain SGD steps)
    python studies/family_study.py summarize STAGE      # rewrite a stage's summaries from folders
    python studies/family_study.py save-in-flight       # copy unfinished runs' checkpoints to
                                                        # commit, before a machine is given up

docs/study-protocol.md is the protocol this script carries out, written and committed before
any evaluation run; the grid, the seeds, the pick rule and the stages below are its code, and
none of them may change once evaluation has started, except by the protocol's fixed cut order
(cut 1 applied on 2026-12-24: see HUMANOID_SEEDS). Every finished run's summary goes under
``docs/results/family-study/{tune,evaluate}/<stage>/`` (hapg.summaries) as it finishes; the
picks and the report are made from those summaries alone, so that the study survives losing
its run folders (``runs/family-study/``, which are not committed).

A run still going when its machine is given up would start again from nothing on the next
machine. ``save-in-flight`` copies each unfinished run's checkpoint, config.json and
progress.csv (and stopped.json, if it stopped) under ``studies/in-flight/``; committed, they let
``run`` resume those runs on a fresh clone (bit for bit, as a resume here does). A copy is
deleted when ``run`` writes its run's summary, or by the next ``save-in-flight``.

A stage that needs picks from an earlier one refuses to start until that stage is complete.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
from collections.abc import Iterable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
SUMMARIES = ROOT / "docs" / "results" / "family-study"
# Unfinished runs' checkpoints (see save-in-flight): beside this script, not under docs/, where
# hapg plot would take them for run folders and the site would publish them.
IN_FLIGHT = ROOT / "studies" / "in-flight"
RUNS = ROOT / "runs" / "family-study"

METHODS = (
    "reinforce", "hapg", "svrpg", "srvrpg", "stormpg", "pagepg", "ismbpg", "hambpg", "harpg",
    "nharpg",
)  # fmt: skip
TUNING_SEEDS = (100, 101)
EVALUATION_SEEDS = tuple(range(10))
HUMANOID_SEEDS = (0, 1)
"""The Humanoids' seeds: 3 in the plan, 2 since the protocol's first cut was applied on
2026-12-24, before their first run, when the measured costs ran over the plan (the protocol
page gives the figures)."""
STEP_MULTIPLIERS = (0.1, 0.3, 1.0, 3.0)
"""Each method's step size is its reference step times these: a factor of 30 in log steps."""

# Seconds of one run on one core, measured in the quick study (docs/results.md; the mean of the
# HAPG and REINFORCE runs, scaled to Table 1's budget), for the cost estimates of `plan`.
SECONDS_PER_RUN = {
    "CartPole": 20, "Reacher-v5": 115, "Swimmer-v5": 140, "Walker2d-v5": 650,
    "Humanoid-v5": 1750, "HumanoidStandup-v5": 1850,
}  # fmt: skip


@dataclass(frozen=True)
class Configuration:
    """One setting of a method that the study runs: its label and its settings for a task."""

    algo: str
    label: str
    """The name its runs are filed and reported under, e.g. ``svrpg@rtg-b2-x0.3``."""
    preset: str
    overrides: tuple[tuple[str, Any], ...]

    def settings(self) -> dict[str, Any]:
        return dict(self.overrides)


CALIBRATION = SUMMARIES / "calibration.json"
PLAIN_SGD = ("srvrpg", "stormpg", "pagepg", "harpg")
"""The methods whose step is lr × d_t, with no normalization or Adam: a rate set on one task
means another step length on a task whose gradients are larger."""


def _step_settings(algo: str, task: str, multiplier: float, psi: str) -> dict[str, Any]:
    """The reference step size of ``algo`` on ``task`` for Ψ = ``psi``, times ``multiplier``.

    The reference is the default preset's, which is tuned on the cart-pole and scaled across
    tasks as Table 1 scales Adam's rate and the normalized step. For plain SGD (and IS-MBPG's
    and HA-MBPG's k) Table 1 says nothing, and the default carries the cart-pole's value as
    it is. Here it is scaled so that the first step has the cart-pole's length: lr × ‖ĝ₀‖ is
    the same on every task, with ‖ĝ₀‖ the norm of the initial policy's gradient estimate
    (:func:`step_scale`). IS-MBPG's and HA-MBPG's first step is about k ‖ĝ₀‖^{1/3} (η₀ = k /
    (m + ‖ĝ₀‖²)^{1/3}), so their k scales by the cube root of the same ratio.
    """
    from hapg.presets import make_config

    base = make_config(task, algo, preset="default")
    scale = 1.0 if task == "CartPole" else step_scale(task, psi)
    if algo in ("ismbpg", "hambpg"):
        # c scales as 1/k² so that β_1 = c η_0² stays as the default preset has it
        # (benchmarks/family_settings.py).
        k = _round(base.mbpg_k * scale ** (1.0 / 3.0) * multiplier)
        return {"mbpg_k": k, "mbpg_c": _round(base.mbpg_c * (base.mbpg_k / k) ** 2)}
    if algo in PLAIN_SGD:
        return {"lr": _round(base.lr * scale * multiplier)}
    return {"lr": _round(base.lr * multiplier)}


def step_scale(task: str, psi: str) -> float:
    """‖ĝ₀‖ on the cart-pole over ‖ĝ₀‖ on ``task``, for Ψ = ``psi``, from the calibration
    (``python studies/family_study.py calibrate``): the mean over the tuning seeds of the norm
    of the first gradient estimate, from 5000 probes of the initial policy, without centring
    (as the correction methods have it) and before any baseline fit."""
    if not CALIBRATION.exists():
        raise SystemExit(f"no {CALIBRATION}: run `python studies/family_study.py calibrate`")
    norms = json.loads(CALIBRATION.read_text())["norms"]
    return float(np.mean(norms["CartPole"][psi]) / np.mean(norms[task][psi]))


def calibrate() -> int:
    """Measure ‖ĝ₀‖ on every task, for both Ψ, on the tuning seeds (a few seconds a task)."""
    import tempfile

    import hapg
    from hapg.algos import ALGORITHMS
    from hapg.presets import TABLE_1, make_config

    hapg.set_num_threads(1)
    norms: dict[str, dict[str, list[float]]] = {}
    for task in TABLE_1:
        for psi in ("from_start", "reward_to_go"):
            for seed in TUNING_SEEDS:
                config = make_config(
                    task, "reinforce", preset="default", seed=seed, psi=psi, center_adv=False,
                    batch_size=5000, total_steps=5000, workers=0,
                )  # fmt: skip
                with tempfile.TemporaryDirectory() as folder:
                    algo = ALGORITHMS["reinforce"].from_config(config, Path(folder), verbose=0)
                    algo.learn(5000)
                    norm = float(algo.last_log["train/grad_norm"])
                norms.setdefault(task, {}).setdefault(psi, []).append(norm)
                print(f"{task:20s} {psi:13s} seed {seed}: ‖ĝ₀‖ = {norm:.6g}", flush=True)
    CALIBRATION.parent.mkdir(parents=True, exist_ok=True)
    record = {
        "what": "norm of the first gradient estimate of REINFORCE (5000 probes of the initial "
        "policy, center_adv off, no baseline fit yet), per task, Ψ and tuning seed",
        "seeds": list(TUNING_SEEDS),
        "norms": norms,
    }
    CALIBRATION.write_text(json.dumps(record, indent=1) + "\n")
    return 0


def _round(x: float) -> float:
    """12 significant digits: 0.005, not 0.005000000000000001, in config.json."""
    return float(f"{x:.12g}")


def _variant_settings(algo: str, task: str, variant: str) -> dict[str, Any]:
    """The variants of the protocol: Ψ (``fs`` from the start, ``rtg`` reward-to-go) and, for
    REINFORCE, centred advantages on (``c``) or off (``nc``); for the other methods, the
    preset's batch sizes (``b1``) or both doubled (``b2``)."""
    from hapg.presets import make_config

    psi, second = variant.split("-")
    settings: dict[str, Any] = {"psi": {"fs": "from_start", "rtg": "reward_to_go"}[psi]}
    if algo == "reinforce":
        settings["center_adv"] = second == "c"
    elif second == "b2":
        base = make_config(task, algo, preset="default")
        settings |= {"m0": 2 * base.m0, "m": 2 * base.m}
    return settings


def variants(algo: str) -> tuple[str, ...]:
    second = ("c", "nc") if algo == "reinforce" else ("b1", "b2")
    return tuple(f"{psi}-{b}" for b in second for psi in ("fs", "rtg"))


def grid_configuration(algo: str, task: str, variant: str, multiplier: float) -> Configuration:
    variant_settings = _variant_settings(algo, task, variant)
    settings = variant_settings | _step_settings(algo, task, multiplier, variant_settings["psi"])
    return Configuration(
        algo, f"{algo}@{variant}-x{multiplier:g}", "default", tuple(sorted(settings.items()))
    )


def paper_configuration(algo: str) -> Configuration | None:
    from hapg.presets import PAPER_UNAVAILABLE

    if algo in PAPER_UNAVAILABLE:
        return None
    return Configuration(algo, f"{algo}@paper", "paper", ())


# --- The stages -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Stage:
    name: str
    kind: str  # "tune", "evaluate", or "diagnose" (outside the protocol: see DIAGNOSTICS)
    task: str
    seeds: tuple[int, ...]
    budget: int


DIAGNOSTICS = (("diagnostics_every", 10), ("diagnostics_probes", 10_000))
"""The diagnose stages: why a method falls short, not whether it does (issue 13's point 4).
They re-run the evaluation configurations of the cart-pole and Reacher on two evaluation
seeds with ``--diagnostics``: every 10th iteration, the cosine of d_t with a gradient from
10,000 fresh probes, and the spread of the iteration's correction from a second correction
batch of m probes, none of which count towards the budget. A run's numbers are the same with
diagnostics as without, so each diagnose run's curve must equal its evaluation run's, and
``estimators.md`` checks that. They are added after the protocol, choose nothing, and their
cost is not in the protocol's plan."""
DIAGNOSE_SEEDS = (0, 1)
DIAGNOSE_COST = 2.0
"""Cost of a diagnose run against its evaluation run, for `plan`: about one budget of fresh
probes on top (a few hundred iterations, a diagnostic every 10th, 10,000 probes each, and m
more on a correction iteration)."""


def _budget(task: str) -> int:
    from hapg.presets import TABLE_1

    return TABLE_1[task].total_steps


STAGES = {
    s.name: s
    for s in (
        Stage("tune-cartpole", "tune", "CartPole", TUNING_SEEDS, _budget("CartPole")),
        Stage("tune-reacher", "tune", "Reacher-v5", TUNING_SEEDS, _budget("Reacher-v5")),
        Stage("eval-cartpole", "evaluate", "CartPole", EVALUATION_SEEDS, _budget("CartPole")),
        Stage("eval-reacher", "evaluate", "Reacher-v5", EVALUATION_SEEDS, _budget("Reacher-v5")),
        Stage("diagnose-cartpole", "diagnose", "CartPole", DIAGNOSE_SEEDS, _budget("CartPole")),
        Stage("diagnose-reacher", "diagnose", "Reacher-v5", DIAGNOSE_SEEDS,
              _budget("Reacher-v5")),
        Stage("eval-swimmer", "evaluate", "Swimmer-v5", EVALUATION_SEEDS, _budget("Swimmer-v5")),
        Stage("eval-walker2d", "evaluate", "Walker2d-v5", EVALUATION_SEEDS, _budget("Walker2d-v5")),
        Stage("eval-humanoid", "evaluate", "Humanoid-v5", HUMANOID_SEEDS, _budget("Humanoid-v5")),
        Stage("eval-humanoidstandup", "evaluate", "HumanoidStandup-v5", HUMANOID_SEEDS,
              _budget("HumanoidStandup-v5")),
    )
}  # fmt: skip
EVALUATED_TASKS = tuple(SECONDS_PER_RUN)
"""The tasks with an evaluation stage, in the plan's order."""


def stage_configurations(stage: Stage) -> list[Configuration]:
    """The configurations a stage runs: the protocol's rules, in code."""
    if stage.name == "tune-cartpole":
        # Every method: its paper preset (where there is one) and 4 variants × 4 step sizes.
        configs = []
        for algo in METHODS:
            paper = paper_configuration(algo)
            configs += [paper] if paper else []
            configs += [
                grid_configuration(algo, stage.task, v, x)
                for v in variants(algo)
                for x in STEP_MULTIPLIERS
            ]
        return configs
    if stage.name == "tune-reacher":
        # Ψ × 4 step sizes, at the batch (or centring) axis each method picked on the cart-pole,
        # and its paper preset.
        picks = picks_of("tune-cartpole")
        configs = []
        for algo in METHODS:
            paper = paper_configuration(algo)
            configs += [paper] if paper else []
            second = _variant_of(picks[algo]).split("-")[1] if picks[algo] != "paper" else None
            seconds = (second,) if second else (("c",) if algo == "reinforce" else ("b1",))
            configs += [
                grid_configuration(algo, stage.task, f"{psi}-{b}", x)
                for b in seconds
                for psi in ("fs", "rtg")
                for x in STEP_MULTIPLIERS
            ]
        return configs
    if stage.kind == "diagnose":
        evaluation = STAGES[evaluation_stage_of(stage.task)]
        return [
            replace(c, overrides=(*c.overrides, *DIAGNOSTICS))
            for c in stage_configurations(evaluation)
        ]
    return evaluation_configurations(stage)


def evaluation_stage_of(task: str) -> str:
    """The name of the evaluation stage of ``task``."""
    return next(n for n, e in STAGES.items() if e.kind == "evaluate" and e.task == task)


def _variant_of(label_suffix: str) -> str:
    """``rtg-b2-x0.3`` → ``rtg-b2``."""
    return label_suffix.rsplit("-", 1)[0]


def _multiplier_of(label_suffix: str) -> float:
    return float(label_suffix.rsplit("-x", 1)[1])


def _carried(algo: str, task: str, pick: str) -> Configuration:
    """A pick (``paper`` or a grid point's ``variant-xM``) made on another task, for ``task``:
    the same variant and the same multiple of ``task``'s own default step size."""
    if pick == "paper":
        paper = paper_configuration(algo)
        assert paper is not None
        return paper
    return grid_configuration(algo, task, _variant_of(pick), _multiplier_of(pick))


def evaluation_configurations(stage: Stage) -> list[Configuration]:
    cartpole = stage.task == "CartPole"
    picks = picks_of("tune-cartpole" if cartpole else "tune-reacher")
    fixed = [paper_configuration("hapg"), paper_configuration("reinforce")]
    everyone = [_carried(algo, stage.task, picks[algo]) for algo in METHODS]
    if stage.task in ("CartPole", "Reacher-v5"):
        chosen = everyone
    else:
        # The heavier tasks run REINFORCE and the methods that did best on the lighter ones.
        ranked_on, n_best = {
            "Swimmer-v5": (("eval-cartpole", "eval-reacher"), 3),
            "Walker2d-v5": (("eval-cartpole", "eval-reacher", "eval-swimmer"), 2),
        }.get(stage.task, (("eval-cartpole", "eval-reacher", "eval-swimmer", "eval-walker2d"), 1))
        others = [algo for algo in ranking(ranked_on) if algo != "reinforce"]
        keep = ["reinforce", *others[:n_best]]
        chosen = [c for c in everyone if c.algo in keep]
        if stage.task == "Walker2d-v5":
            fixed = [paper_configuration("hapg")]
        elif stage.task != "Swimmer-v5":  # the Humanoids
            fixed = []
    # A pick runs under its method's plain name; the paper presets beside it keep
    # "algo@paper", unless the pick is that preset (then its runs are the pick's).
    out = [replace(c, label=c.algo) for c in chosen]
    for f in fixed:
        if f is not None and all(
            (f.algo, f.preset, f.overrides) != (o.algo, o.preset, o.overrides) for o in out
        ):
            out.append(f)
    return out


# --- Picks and rankings from the summaries ---------------------------------------------------


def _summaries(stage_name: str) -> list[dict[str, Any]]:
    from hapg.summaries import SUMMARY_SUFFIX, read_summary

    folder = SUMMARIES / STAGES[stage_name].kind / stage_name
    return [read_summary(p) for p in sorted(folder.glob(f"*{SUMMARY_SUFFIX}"))]


def _auc(summary: dict[str, Any]) -> float:
    """The mean of the run's curve at the 200 evenly spaced probe counts up to its budget: the
    area under the curve divided by the budget (:func:`hapg.stats.mean_over_budget`, which the
    report's AUC column is too).

    A summary's curve starts at the run's first logged point, so a method with a large first
    batch has no value at the grid points before it. There its policy is the initial one,
    whose return is the first logged one, and that is the value counted: leaving those points
    out would credit a method for the probes it spent before its first step.
    """
    from hapg.stats import mean_over_budget
    from hapg.summaries import CURVE_POINTS

    curve = summary["curve"]
    if len(curve["returns"]) == 0:  # stopped before it logged a return
        return -math.inf
    return mean_over_budget(curve["probes"], curve["returns"], summary["budget"], CURVE_POINTS)


def _stage_complete(stage: Stage) -> bool:
    expected = {(c.label, seed) for c in stage_configurations(stage) for seed in stage.seeds}
    have = {(s["method"], s["seed"]) for s in _summaries(stage.name)}
    return expected <= have


def scores(stage_name: str) -> dict[str, dict[str, Any]]:
    """Per configuration of a stage: its mean AUC over seeds and how many runs stopped, from
    the summaries of the stage's own (configuration, seed) pairs only."""
    stage = STAGES[stage_name]
    expected = {(c.label, seed) for c in stage_configurations(stage) for seed in stage.seeds}
    table: dict[str, dict[str, Any]] = {}
    for s in _summaries(stage_name):
        if (s["method"], s["seed"]) not in expected:
            continue
        row = table.setdefault(s["method"], {"aucs": [], "stopped": 0, "algo": s["algo"]})
        row["aucs"].append(_auc(s))
        row["stopped"] += s["stopped"] is not None
    for row in table.values():
        row["auc"] = float(np.mean(row["aucs"]))
    return table


def picks_of(stage_name: str) -> dict[str, str]:
    """Each method's pick on a finished tuning stage, as ``paper`` or ``variant-xM``.

    The rule (docs/study-protocol.md): the highest mean AUC over the tuning seeds among the
    configurations none of whose tuning runs stopped; if every configuration of a method had a
    run stop, the highest mean AUC over all of them (a stopped run's curve keeps its last
    return). Ties go to the smaller step size, then to the label's order.
    """
    stage = STAGES[stage_name]
    if not _stage_complete(stage):
        raise SystemExit(
            f"{stage_name} is not complete: run `python studies/family_study.py run {stage_name}`"
        )
    table = scores(stage_name)
    picks: dict[str, str] = {}
    for algo in METHODS:
        rows = {label: row for label, row in table.items() if row["algo"] == algo}
        clean = {label: row for label, row in rows.items() if row["stopped"] == 0} or rows

        def key(label: str, eligible: dict[str, Any] = clean) -> tuple[float, float, str]:
            suffix = label.split("@", 1)[1]
            step = _multiplier_of(suffix) if suffix != "paper" else math.inf
            return (-eligible[label]["auc"], step, label)

        picks[algo] = min(clean, key=key).split("@", 1)[1]
    return picks


def ranking(stage_names: Iterable[str]) -> list[str]:
    """Methods by their mean normalized AUC over finished evaluation stages, best first; only
    the methods that ran in every one of those stages are ranked.

    On each task a method's score is its picked configuration's mean AUC over the evaluation
    seeds, normalized as (AUC − R0) / (R_ref − R0): R0 is the mean first logged return over all
    of the task's runs (the initial policies, the same for every method on a seed), R_ref is
    the mean final return of REINFORCE's pick. 1 is REINFORCE's final return all along.
    """
    names = list(stage_names)
    per_task: dict[str, dict[str, float]] = {}
    for name in names:
        stage = STAGES[name]
        if not _stage_complete(stage):
            raise SystemExit(
                f"{name} is not complete: run `python studies/family_study.py run {name}`"
            )
        summaries = _summaries(name)
        logged = [s for s in summaries if len(s["curve"]["returns"])]  # not stopped at once
        r0 = float(np.mean([s["curve"]["returns"][0] for s in logged]))
        r_ref = float(np.mean([s["final_return"] for s in logged if s["method"] == "reinforce"]))
        if not r_ref > r0:
            raise SystemExit(
                f"{name}: REINFORCE's mean final return {r_ref:.4g} is not above the initial "
                f"return {r0:.4g}, so the normalized scores have no scale; the protocol does "
                "not say what to rank by then"
            )
        aucs: dict[str, list[float]] = {}
        for s in summaries:
            if s["method"] in METHODS:  # a pick (the paper presets are "algo@paper")
                aucs.setdefault(s["method"], []).append(_auc(s))
        for algo, values in aucs.items():
            per_task.setdefault(algo, {})[name] = (float(np.mean(values)) - r0) / (r_ref - r0)
    means = {
        a: float(np.mean(list(t.values()))) for a, t in per_task.items() if len(t) == len(names)
    }
    return sorted(means, key=lambda algo: (-means[algo], algo))


# --- Running --------------------------------------------------------------------------------


def stage_jobs(stage: Stage) -> list[Any]:
    from hapg.compare import plan_study

    jobs = []
    for c in stage_configurations(stage):
        planned = plan_study(
            [stage.task], [c.algo], stage.seeds, RUNS / stage.name / c.label,
            preset=c.preset, total_steps=stage.budget, settings=c.settings(),
        )  # fmt: skip
        jobs += [replace(job, method=c.label) for job in planned.jobs]
    # Seed by seed, every configuration at once: a stage that is stopped, or cut to fewer
    # seeds (the protocol's cut order), then has the same seeds done for every configuration.
    return sorted(jobs, key=lambda job: job.config.seed)


def _summary_of(stage: Stage, job: Any) -> Path:
    from hapg.summaries import summary_path

    return summary_path(
        SUMMARIES / stage.kind / stage.name,
        {"env": job.config.env, "method": job.method, "seed": job.config.seed},
    )


def _in_flight_copy(stage: Stage, job: Any) -> Path:
    """Where ``save-in-flight`` keeps the files of ``job``'s unfinished run."""
    return IN_FLIGHT / stage.name / job.run_dir.relative_to(RUNS / stage.name)


def _csv_rows(path: Path) -> int:
    with path.open("rb") as f:
        return max(0, sum(1 for _ in f) - 1)  # less the header


def save_in_flight() -> int:
    """Copy every unfinished run's checkpoint, config.json and progress.csv to IN_FLIGHT (and
    drop the copies of runs finished since), so that committing them keeps those runs' progress
    when this machine is given up. Safe while the study runs: the checkpoint is copied before
    progress.csv, which only grows, and a copy whose log lacks rows the checkpoint counts (a
    checkpoint written between the two copies) is taken again."""
    from hapg.checkpoint import CHECKPOINT_NAME, load_checkpoint
    from hapg.summaries import STOPPED_NAME

    saved = 0
    for stage in STAGES.values():
        try:
            jobs = stage_jobs(stage)
        except SystemExit:  # its configurations wait on picks: none of its runs has started
            continue
        for job in jobs:
            copy = _in_flight_copy(stage, job)
            if _summary_of(stage, job).exists():
                if copy.exists():
                    shutil.rmtree(copy)
                continue
            if not (job.run_dir / CHECKPOINT_NAME).exists():
                continue
            for _attempt in range(3):
                tmp = copy.with_name(copy.name + ".tmp")
                shutil.rmtree(tmp, ignore_errors=True)
                tmp.mkdir(parents=True)
                for name in (CHECKPOINT_NAME, "config.json", "progress.csv", STOPPED_NAME):
                    if name != STOPPED_NAME or (job.run_dir / name).exists():
                        shutil.copy2(job.run_dir / name, tmp / name)
                _, meta = load_checkpoint(tmp / CHECKPOINT_NAME)
                if _csv_rows(tmp / "progress.csv") >= int(meta["csv_rows"]):
                    break
            else:
                raise SystemExit(f"{job.run_dir}: its log kept changing under the copy; try again")
            if copy.exists():
                shutil.rmtree(copy)
            tmp.rename(copy)
            saved += 1
            print(f"{copy.relative_to(ROOT)}: {int(meta['num_timesteps'])} probes")
    print(f"{saved} unfinished runs copied; commit {IN_FLIGHT.relative_to(ROOT)}/")
    return 0


def _restore_in_flight(stage: Stage, jobs: list[Any]) -> None:
    """Put back the saved files of each unfinished run whose folder here is missing or further
    behind (a fresh clone has no run folders)."""
    from hapg.checkpoint import CHECKPOINT_NAME, load_checkpoint

    for job in jobs:
        copy = _in_flight_copy(stage, job)
        if not (copy / CHECKPOINT_NAME).exists():
            continue
        saved = int(load_checkpoint(copy / CHECKPOINT_NAME)[1]["num_timesteps"])
        here = job.run_dir / CHECKPOINT_NAME
        try:
            if here.exists() and int(load_checkpoint(here)[1]["num_timesteps"]) >= saved:
                continue
        except ValueError:  # the folder's own checkpoint is damaged: the saved one replaces it
            pass
        shutil.rmtree(job.run_dir, ignore_errors=True)
        shutil.copytree(copy, job.run_dir)
        print(f"{job.run_dir.relative_to(ROOT)}: resumes from the saved {saved} probes", flush=True)


def run_stage(stage: Stage, n_jobs: int) -> int:
    from hapg.compare import Study, run_study, terminate_as_interrupt

    summaries = SUMMARIES / stage.kind / stage.name
    planned = stage_jobs(stage)
    # A run with a committed summary is finished, even where its folder is gone.
    jobs = [job for job in planned if not _summary_of(stage, job).exists()]
    _restore_in_flight(stage, jobs)
    total = len(jobs)
    print(
        f"{stage.name}: {len(planned)} runs, {len(planned) - total} summarized already; "
        f"the other {total}: about {_hours(stage, total):.1f} h on 2 cores",
        flush=True,
    )
    done = 0

    def report(result: Any) -> None:
        nonlocal done
        done += 1
        detail = result.status
        if result.status in ("done", "stopped"):
            detail += f" in {result.seconds:.0f} s"
        if result.error:
            detail += f": {result.error}"
        where = Path(result.run_dir).relative_to(RUNS / stage.name)
        print(f"[{done}/{total}] {where}: {detail}", flush=True)
        saved = IN_FLIGHT / stage.name / where
        if result.status in ("done", "stopped", "skipped") and saved.exists():
            shutil.rmtree(saved)  # its summary is written: the saved progress is spent

    terminate_as_interrupt()
    study = Study(RUNS / stage.name, jobs)
    try:
        results = run_study(study, jobs=n_jobs, on_result=report, summaries=summaries)
    except KeyboardInterrupt:
        print("interrupted: run the same command again to finish the stage", file=sys.stderr)
        return 130
    failed = [r for r in results if r.status == "failed"]
    for r in failed:
        print(f"failed: {r.label}: {r.error}", file=sys.stderr)
    return 1 if failed else 0


def run_remaining(n_jobs: int) -> int:
    """Every stage not complete yet, in the plan's order (each waits on the ones before it);
    stops at the first that fails or is interrupted."""
    for stage in STAGES.values():
        if _stage_complete(stage):
            continue
        code = run_stage(stage, n_jobs)
        if code != 0:
            return code
    return 0


def summarize_stage(stage: Stage) -> int:
    """Rewrite the summary of every finished run of ``stage`` that has its folder here."""
    from hapg.summaries import write_summary

    written = 0
    for job in stage_jobs(stage):
        if not (job.run_dir / "progress.csv").exists():
            continue
        try:
            write_summary(job.run_dir, SUMMARIES / stage.kind / stage.name, job.method,
                          job.config.total_steps)  # fmt: skip
            written += 1
        except ValueError as e:  # unfinished, or its files damaged: said, not summarized
            print(f"{job.run_dir}: {e}", file=sys.stderr)
    print(f"{stage.name}: {written} summaries written")
    return 0


def _hours(stage: Stage, runs: int) -> float:
    cost = DIAGNOSE_COST if stage.kind == "diagnose" else 1.0
    return runs * cost * SECONDS_PER_RUN[stage.task] / 2 / 3600


def plan() -> None:
    """Every stage: its runs, how many are summarized already, its estimated cost, and the
    run time its summaries record so far (the sum of their runs' wall times over the two
    cores: what the stage took, give or take the time between runs)."""
    total = extra = spent = 0.0
    for stage in STAGES.values():
        try:
            n = len(stage_configurations(stage)) * len(stage.seeds)
            note = ""
        except SystemExit as e:
            n, note = _planned_runs(stage), f" (configurations wait on: {e})"
        found = _summaries(stage.name) if (SUMMARIES / stage.kind / stage.name).exists() else []
        took = sum(s["wall_seconds"] or 0.0 for s in found) / 2 / 3600
        hours = _hours(stage, n)
        if stage.kind == "diagnose":
            extra += hours
            note += " (outside the protocol)"
        else:
            total += hours
            spent += took
        print(
            f"{stage.name:22s} {n:4d} runs  {len(found):4d} summarized  ≈ {hours:5.1f} h"
            f"  took {took:4.1f} h{note}"
        )
    print(f"{'total':22s}                            ≈ {total:5.1f} h  took {spent:4.1f} h so far")
    print(f"{'diagnose stages':22s}                            ≈ {extra:5.1f} h more")


def _planned_runs(stage: Stage) -> int:
    """Runs of a stage whose configurations depend on picks not made yet (the protocol's counts)."""
    papers = sum(paper_configuration(a) is not None for a in METHODS)
    per_stage = {
        "tune-reacher": papers + 8 * len(METHODS),
        "eval-cartpole": len(METHODS) + 2,
        "eval-reacher": len(METHODS) + 2,
        "eval-swimmer": 1 + 3 + 2,
        "eval-walker2d": 1 + 2 + 1,
        "eval-humanoid": 2,
        "diagnose-cartpole": len(METHODS) + 2,
        "diagnose-reacher": len(METHODS) + 2,
    }
    return per_stage[stage.name] * len(stage.seeds)


def picks_markdown(stage_name: str) -> str:
    """One row per method of a finished tuning stage: its pick, the pick's mean AUC, the
    best and worst configuration's, and how many configurations had a run stop."""
    table = scores(stage_name)
    picks = picks_of(stage_name)
    lines = [
        "| method | pick | pick's mean AUC | best / worst mean AUC of its configurations "
        "| configurations with a stopped run |",
        "|---|---|---:|---|---:|",
    ]
    for algo in METHODS:
        rows = {label: row for label, row in table.items() if row["algo"] == algo}
        aucs = [row["auc"] for row in rows.values()]
        n_stopped = sum(row["stopped"] > 0 for row in rows.values())
        pick = f"{algo}@{picks[algo]}"
        lines.append(
            f"| {algo} | `{pick}` | {rows[pick]['auc']:.1f} | {max(aucs):.1f} / {min(aucs):.1f} "
            f"| {n_stopped} of {len(rows)} |"
        )
    return "\n".join(lines)


def _stops(runs: list[dict[str, Any]]) -> str:
    """How many runs stopped, and on what: ``3 (2 log ω, 1 non-finite)``."""
    reasons = [r["stopped"] for r in runs if r["stopped"] is not None]
    if not reasons:
        return "0"
    kinds = {"log ω": 0, "non-finite": 0, "other": 0}
    for why in reasons:
        kind = (
            "log ω" if "max_log_weight" in why else "non-finite" if "not finite" in why else "other"
        )
        kinds[kind] += 1
    return f"{len(reasons)} ({', '.join(f'{n} {k}' for k, n in kinds.items() if n)})"


def _median_tenth(values: list[list[float | None]], tenth: int) -> float | None:
    """The median over runs of one tenth's median (runs that logged none there left out)."""
    present = [v[tenth] for v in values if v[tenth] is not None]
    return float(np.median(present)) if present else None


def estimators_markdown() -> str:
    """Per evaluation stage and configuration, from the summaries alone: the runs that stopped,
    and how the estimator behaved early (the first tenth of the budget) and late (the last):
    ‖ĉ_t‖/‖d_t‖, the spread of the importance log-weights, the largest |log ω|, and the cosine
    of d_t with a fresh gradient where the runs logged diagnostics. Medians over seeds of each
    run's median in that tenth; the largest |log ω| is the largest over every run."""

    def cell(x: float | None, digits: int = 3) -> str:
        return "–" if x is None else f"{x:.{digits}g}"

    def early_late(stats: list[dict[str, Any]], name: str) -> str:
        tenths = [s[name]["tenths"] for s in stats if name in s]
        if not tenths:
            return "–"
        return f"{cell(_median_tenth(tenths, 0))} → {cell(_median_tenth(tenths, -1))}"

    lines = [
        "| configuration | runs | stopped | ‖ĉ‖/‖d‖ early → late | log ω std early → late "
        r"| max \|log ω\| | cos(d, fresh) early → late | ĉ's spread / ‖fresh‖ early → late |",
        "|---|---:|---:|---|---|---:|---|---|",
    ]
    out = []
    complete = complete_evaluation_stages()
    for name, stage in STAGES.items():
        if stage.kind == "tune" or not _summaries(name):
            continue
        by_config: dict[str, list[dict[str, Any]]] = {}
        for s in _summaries(name):
            by_config.setdefault(s["method"], []).append(s)
        heading = f"## {stage.task} ({name})"
        if stage.kind == "evaluate" and name not in complete:
            heading += f", in progress: {len(_summaries(name))} runs so far"
        if stage.kind == "diagnose":
            heading = f"## {stage.task} with diagnostics ({name}, seeds {DIAGNOSE_SEEDS})"
            evaluated = {
                (e["method"], e["seed"]): e["curve"]
                for e in _summaries(evaluation_stage_of(stage.task))
            }
            pairs = [(s["curve"], evaluated[s["method"], s["seed"]])
                     for runs in by_config.values() for s in runs
                     if (s["method"], s["seed"]) in evaluated]  # fmt: skip
            same = sum(
                all(np.array_equal(c[k], e[k]) for k in ("probes", "returns")) for c, e in pairs
            )
            heading += (
                f"\n\nOf the {len(pairs)} runs here that have an evaluation run of the same "
                f"seed, {same} repeat its curve exactly (the diagnostics' fresh probes change "
                "nothing)."
            )
        rows = []
        for label in sorted(by_config, key=lambda m: (m.split("@")[0] != "reinforce", m)):
            runs = by_config[label]
            stats = [r.get("estimator") or {} for r in runs]
            worst = [s["train/log_weight_max_abs"]["max"] for s in stats
                     if "train/log_weight_max_abs" in s]  # fmt: skip
            rows.append(
                f"| {label} | {len(runs)} | {_stops(runs)} "
                f"| {early_late(stats, 'correction_ratio')} "
                f"| {early_late(stats, 'train/log_weight_std')} "
                f"| {cell(max(worst) if worst else None)} "
                f"| {early_late(stats, 'diagnostics/cosine')} "
                f"| {early_late(stats, 'diagnostics/correction_noise')} |"
            )
        out += [heading, "", *lines, *rows, ""]
    return "\n".join(out)


REPORT_SETTINGS = {"confidence": 0.9, "n_boot": 2000, "seed": 0}
"""The report's interval level, bootstrap resamples and bootstrap seed (hapg plot's defaults)."""
HESSIAN_AIDED = ("hapg", "hambpg", "harpg", "nharpg", "hapg@paper")
"""The configurations the question is asked of (docs/study-protocol.md, "The question")."""
GOAL_RATIO, GOAL_TASKS = 0.5, 4
RESULTS_PAGE = ROOT / "docs" / "results.md"
BEGIN_MARK, END_MARK = (
    "<!-- family-study: begin generated -->",
    "<!-- family-study: end generated -->",
)


def complete_evaluation_stages() -> list[str]:
    """The evaluation stages whose every run has a summary, in the plan's order: the report is
    made of these alone, so that a task half run does not enter its tables."""

    def complete(stage: Stage) -> bool:
        try:
            return _stage_complete(stage)
        except SystemExit:  # its configurations wait on a stage that is not complete
            return False

    names = [evaluation_stage_of(t) for t in EVALUATED_TASKS]
    return [name for name in names if complete(STAGES[name])]


def answer_markdown(report_md: str) -> str:
    """The question's answer as the protocol reads it, and the report's table against
    REINFORCE (cut from ``report_md``, the report's results.md, so that the two agree).

    A configuration passes on a task when its probes ratio is a number (its mean curve and
    REINFORCE's reach REINFORCE's final return) and the upper end of its interval is at most
    the goal. Only the tasks evaluated on 10 seeds count towards the goal: the protocol runs
    the Humanoids on fewer, which "cannot give that answer", and their ratios are listed as
    they are.
    """
    from hapg.report import find_runs, summarise

    stages = complete_evaluation_stages()
    folders = [SUMMARIES / "evaluate" / name for name in stages]
    runs = find_runs(folders) if folders else []
    tasks, _ = summarise(runs, reference="reinforce", **REPORT_SETTINGS) if runs else ([], [])
    evaluations = [STAGES[evaluation_stage_of(t)] for t in EVALUATED_TASKS]
    n_all, n_ten = len(SECONDS_PER_RUN), sum(len(e.seeds) >= 10 for e in evaluations)
    n_few = len(evaluations) - n_ten
    few = sorted({len(e.seeds) for e in evaluations if len(e.seeds) < 10})
    ten_seeds = {STAGES[name].task for name in stages if len(STAGES[name].seeds) >= 10}
    counted = [t for t in tasks if t.task in ten_seeds]
    runs_on = [f"{n_ten} of the {n_all} tasks on 10 seeds"]
    if n_few:
        runs_on.append(f"{n_few} on {', '.join(map(str, few))}, which cannot count")
    lines = [
        f"**The question's test** (a probes ratio whose 90 % interval ends at or below "
        f"{GOAL_RATIO}, on at least {GOAL_TASKS} tasks over 10 seeds. The protocol runs "
        f"{'; '.join(runs_on)}; so the issue's {GOAL_TASKS} of {n_all} means {GOAL_TASKS} of "
        f"these {n_ten}. Complete so far: {len(counted)} of the {n_ten}, and "
        f"{len(tasks) - len(counted)} of the other {n_few}):",
        "",
    ]

    def passes(t: Any, config: str) -> bool:
        ratio = t.algos[config].ratio_to_reference
        return bool(ratio) and math.isfinite(ratio[0]) and ratio[1][1] <= GOAL_RATIO

    met = []
    for config in HESSIAN_AIDED:
        ran = [t for t in counted if config in t.algos and t.algos[config].ratio_to_reference]
        passed = [t.task for t in ran if passes(t, config)]
        if len(passed) >= GOAL_TASKS:
            met.append(config)
        where = f": {', '.join(passed)}" if passed else ""
        lines.append(f"- {config}: {len(passed)} of the {len(ran)} tasks it ran{where}")
        for t in tasks:
            if t.task not in ten_seeds and config in t.algos:
                ratio = t.algos[config].ratio_to_reference
                lines.append(
                    f"  - {t.task} ({len({run.seed for run in t.algos[config].runs})} seeds, "
                    "not counted): "
                    + (f"ratio {_ratio(ratio[0])}, interval [{_ratio(ratio[1][0])}, "
                       f"{_ratio(ratio[1][1])}]" if ratio else "no ratio")
                )  # fmt: skip
    lines += ["", f"Met by: {', '.join(met) if met else 'none'}.", ""]
    start = report_md.index("## Against reinforce\n")
    end = report_md.find("\n## ", start + 1)
    section = report_md[start : end if end > 0 else len(report_md)].strip()
    section = section.replace("## Against reinforce", "### Every method against REINFORCE", 1)
    return "\n".join([*lines, section, ""])


def _ratio(value: float) -> str:
    """A probes ratio as the report prints it: "never" for a curve that never got there."""
    return f"{value:.2f}" if math.isfinite(value) else "never"


def write_answer(report_dir: Path) -> None:
    """Put :func:`answer_markdown` between the markers of docs/results.md."""
    page = RESULTS_PAGE.read_text()
    if BEGIN_MARK not in page or END_MARK not in page:
        raise SystemExit(f"{RESULTS_PAGE}: no {BEGIN_MARK} … {END_MARK} region to fill")
    head, rest = page.split(BEGIN_MARK, 1)
    _, tail = rest.split(END_MARK, 1)
    block = answer_markdown((report_dir / "results.md").read_text())
    note = "<!-- written by `python studies/family_study.py report`; edits here are lost -->"
    RESULTS_PAGE.write_text(f"{head}{BEGIN_MARK}\n{note}\n\n{block}\n{END_MARK}{tail}")


def print_picks() -> None:
    for name in ("tune-cartpole", "tune-reacher"):
        stage = STAGES[name]
        if not _summaries(name):
            print(f"{name}: no summaries yet")
            continue
        table = scores(name)
        print(f"## {name}")
        for label in sorted(table):
            row = table[label]
            aucs = " ".join(f"{a:9.2f}" for a in row["aucs"])
            print(f"{label:30s} {aucs}  mean {row['auc']:9.2f}  stopped {row['stopped']}")
        if _stage_complete(stage):
            print(json.dumps(picks_of(name), indent=1))
            print(picks_markdown(name))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    commands.add_parser("plan", help="every stage's runs and cost")
    commands.add_parser("calibrate", help="the initial gradient norms that scale plain SGD steps")
    run = commands.add_parser("run", help="run (or resume) one stage, or every one left")
    run.add_argument("stage", choices=[*sorted(STAGES), "remaining"])
    run.add_argument("--jobs", type=int, default=2)
    commands.add_parser("picks", help="the tuning scores and picks, from the summaries")
    resummarize = commands.add_parser(
        "summarize", help="rewrite a stage's summaries from its run folders (after a fix)"
    )
    resummarize.add_argument("stage", choices=sorted(STAGES))
    commands.add_parser(
        "save-in-flight", help="copy unfinished runs' checkpoints where git keeps them"
    )
    report = commands.add_parser("report", help="hapg plot of every evaluation stage's summaries")
    report.add_argument(
        "--out", type=Path, default=ROOT / "docs" / "results" / "family-study-report"
    )
    args = parser.parse_args(argv)
    if args.command == "plan":
        plan()
        return 0
    if args.command == "calibrate":
        return calibrate()
    if args.command == "run":
        if args.stage == "remaining":
            return run_remaining(args.jobs)
        return run_stage(STAGES[args.stage], args.jobs)
    if args.command == "picks":
        print_picks()
        return 0
    if args.command == "summarize":
        return summarize_stage(STAGES[args.stage])
    if args.command == "save-in-flight":
        return save_in_flight()
    from hapg.cli import main as hapg_main

    os.chdir(ROOT)  # the report names its folders relative to the repository
    stages = complete_evaluation_stages()
    if not stages:
        raise SystemExit("no evaluation stage is complete yet: nothing to report")
    folders = [str((SUMMARIES / "evaluate" / name).relative_to(ROOT)) for name in stages]
    code = hapg_main(
        ["plot", *folders, "--out", str(args.out),
         "--reference", "reinforce", "--confidence", str(REPORT_SETTINGS["confidence"]),
         "--n-boot", str(REPORT_SETTINGS["n_boot"]), "--seed", str(REPORT_SETTINGS["seed"]),
         "--title", "The family study: every method's pick against REINFORCE's"]
    )  # fmt: skip
    if code == 0:
        write_answer(args.out)
        (args.out / "estimators.md").write_text(
            "# The family study: how each estimator behaved\n\n"
            "From the evaluation summaries (`python studies/family_study.py report`). Early is "
            "the first tenth of the budget, late the last; each cell is the median over seeds "
            "of a run's median over its correction iterations (a large batch has no "
            "correction); late counts only the runs that reached the last tenth, so a run "
            "that stopped earlier is not in it. ‖ĉ‖/‖d‖ is how much of the estimate the "
            "correction carries; the log-weights are the importance-weighted methods' (the "
            "largest |log ω| is over the logged iterations: a run stopped by a log-weight "
            "counts in the stopped column, since its last iteration was not logged). Only "
            "runs with `--diagnostics` "
            "have the last two: the cosine of d_t with a fresh gradient, and a correction's "
            "spread (its standard deviation, from a second, independent correction batch) "
            "over that fresh gradient's norm.\n\n" + estimators_markdown()
        )
    return code


if __name__ == "__main__":
    sys.exit(main())
