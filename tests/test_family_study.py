"""The family study's protocol in code (studies/family_study.py): the grid and the pick rule."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "studies"))
import family_study as fs

from hapg.summaries import FORMAT, summary_path


def test_every_method_gets_the_same_grid():
    configs = fs.stage_configurations(fs.STAGES["tune-cartpole"])
    labels = [c.label for c in configs]
    assert len(labels) == len(set(labels))
    for algo in fs.METHODS:
        mine = [c for c in configs if c.algo == algo]
        grid = [c for c in mine if c.preset == "default"]
        paper = [c for c in mine if c.preset == "paper"]
        assert len(grid) == 16
        assert len(paper) == (0 if algo in ("srvrpg", "stormpg", "harpg", "nharpg") else 1)
        key = "mbpg_k" if algo in ("ismbpg", "hambpg") else "lr"
        steps = sorted({c.settings()[key] for c in grid})
        assert len(steps) == 4 and steps[-1] / steps[0] == pytest.approx(30.0)
        assert {c.settings()["psi"] for c in grid} == {"from_start", "reward_to_go"}


def test_every_configuration_is_a_valid_run(tmp_path, monkeypatch):
    monkeypatch.setattr(fs, "RUNS", tmp_path)
    jobs = fs.stage_jobs(fs.STAGES["tune-cartpole"])  # plan_study checks every setting
    assert len(jobs) == 2 * len(fs.stage_configurations(fs.STAGES["tune-cartpole"]))
    assert {job.config.seed for job in jobs} == set(fs.TUNING_SEEDS)
    assert all(job.config.total_steps == 500_000 and job.config.workers == 0 for job in jobs)
    doubled = [job for job in jobs if job.method == "svrpg@fs-b2-x1"]
    single = [job for job in jobs if job.method == "svrpg@fs-b1-x1"]
    assert doubled[0].config.m == 2 * single[0].config.m
    assert doubled[0].config.m0 == 2 * single[0].config.m0


def test_jobs_run_seed_by_seed(tmp_path, monkeypatch):
    # A stage stopped part way, or cut to fewer seeds, must leave every configuration with
    # the same seeds done: all of seed 0's runs are queued before any of seed 1's.
    monkeypatch.setattr(fs, "RUNS", tmp_path)
    stage = fs.STAGES["eval-reacher"]
    jobs = fs.stage_jobs(stage)
    labels = {c.label for c in fs.stage_configurations(stage)}
    per_seed = len(labels)
    for k, seed in enumerate(stage.seeds):
        block = jobs[k * per_seed : (k + 1) * per_seed]
        assert {job.config.seed for job in block} == {seed}
        assert {job.method for job in block} == labels


def fake_summary(
    folder: Path, label: str, algo: str, seed: int, auc: float, stopped=None, estimator=None,
    env="hapg/ContinuousCartPole-v0",
):  # fmt: skip
    budget = 500_000
    summary = {
        "format": FORMAT, "run": "x", "method": label, "env": env,
        "algo": algo, "seed": seed, "budget": budget, "num_timesteps": budget,
        "stopped": stopped, "final_return": auc, "wall_seconds": 1.0, "env_seconds": 0.5,
        "curve": {"probes": [2500.0] + [budget * k / 200 for k in range(1, 201)],
                  "returns": [0.0] + [auc] * 200},
        "config": {}, "git_commit": None, "estimator": estimator or {},
    }  # fmt: skip
    path = summary_path(folder, summary)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(summary))


def test_the_pick_rule(tmp_path, monkeypatch):
    monkeypatch.setattr(fs, "SUMMARIES", tmp_path)
    stage = fs.STAGES["tune-cartpole"]
    folder = tmp_path / "tune" / "tune-cartpole"
    with pytest.raises(SystemExit, match="not complete"):
        fs.picks_of("tune-cartpole")
    for c in fs.stage_configurations(stage):
        suffix = c.label.split("@")[1]
        x = 1.0 if suffix == "paper" else fs._multiplier_of(suffix)
        for seed in stage.seeds:
            # Scores rise with the step size (paper presets score as the x1 points).
            auc = 100 * x
            stopped = None
            # svrpg's fs-b1-x3 has the best mean but one stopped run: ineligible. Its other
            # x3 points tie, so the label's order picks fs-b2-x3.
            if c.label == "svrpg@fs-b1-x3" and seed == 100:
                auc, stopped = 1e6, "iteration 3: log-weight past 50"
            # hapg's two best tie at different steps: the smaller step wins.
            if c.algo == "hapg" and suffix in ("rtg-b2-x1", "rtg-b2-x3"):
                auc = 1e5
            # reinforce's paper preset ties with its best grid points: the paper preset counts
            # as the largest step, so a grid point wins.
            if c.label == "reinforce@paper":
                auc = 300
            # Every pagepg configuration has a stopped run: the best of them all is picked.
            if c.algo == "pagepg" and seed == 101:
                stopped = "iteration 9: log-weight past 50"
                auc = 1e4 if suffix == "rtg-b1-x0.1" else auc
            fake_summary(folder, c.label, c.algo, seed, auc, stopped)
    picks = fs.picks_of("tune-cartpole")
    assert picks["svrpg"] == "fs-b2-x3"
    assert picks["hapg"] == "rtg-b2-x1"
    assert picks["reinforce"] == "fs-c-x3"  # before fs-nc-x3, rtg-c-x3 and the paper preset
    assert picks["pagepg"] == "rtg-b1-x0.1"
    # The cart-pole's evaluation: every pick under its method's name, and the two paper presets.
    evaluation = fs.stage_configurations(fs.STAGES["eval-cartpole"])
    assert [c.label for c in evaluation] == [*fs.METHODS, "hapg@paper", "reinforce@paper"]
    [svrpg] = [c for c in evaluation if c.algo == "svrpg"]
    assert svrpg.settings() == fs.grid_configuration("svrpg", "CartPole", "fs-b2", 3.0).settings()
    # A summary of another stage's label or seed in the folder does not count.
    fake_summary(folder, "hapg@fs-b1-x3", "hapg", 7, 1e9)
    fake_summary(folder, "hapg@stray", "hapg", 100, 1e9)
    assert fs.picks_of("tune-cartpole")["hapg"] == "rtg-b2-x1"
    # Reacher is then tuned over Ψ × step sizes at each method's picked second axis.
    reacher = fs.stage_configurations(fs.STAGES["tune-reacher"])
    hapg = [c.label for c in reacher if c.algo == "hapg" and c.preset == "default"]
    assert len(hapg) == 8 and all("-b2-" in label for label in hapg)


def test_the_estimator_table_gives_medians_over_seeds_early_and_late(tmp_path, monkeypatch):
    monkeypatch.setattr(fs, "SUMMARIES", tmp_path)
    folder = tmp_path / "evaluate" / "eval-cartpole"

    def stat(early, late, top=None):
        return {"tenths": [early, *[None] * 8, late], "max": top if top is not None else late}

    for seed, (early, late) in enumerate([(0.1, 0.5), (0.3, None), (0.2, 0.7)]):
        stop = "iteration 9: an importance log-weight is 60, past max_log_weight=50"
        fake_summary(folder, "svrpg", "svrpg", seed, 1.0, stop if seed == 1 else None, {
            "correction_ratio": stat(early, late),
            "train/log_weight_std": stat(early / 10, 1.0),
            "train/log_weight_max_abs": stat(1.0, 2.0, top=[3.0, 49.5, 7.0][seed]),
            "diagnostics/correction_noise": stat(seed + 1.0, 10.0 * (seed + 1)),
        })  # fmt: skip
        fake_summary(folder, "reinforce", "reinforce", seed, 1.0)
    # Six runs of a 120-run stage: marked as in progress, then as complete.
    assert fs.estimators_markdown().splitlines()[0] == (
        "## CartPole (eval-cartpole), in progress: 6 runs so far"
    )
    monkeypatch.setattr(fs, "complete_evaluation_stages", lambda: ["eval-cartpole"])
    table = fs.estimators_markdown().splitlines()
    assert table[0] == "## CartPole (eval-cartpole)"
    [reinforce] = [row for row in table if row.startswith("| reinforce |")]
    assert reinforce == "| reinforce | 3 | 0 | – | – | – | – | – |"
    [svrpg] = [row for row in table if row.startswith("| svrpg |")]
    # Early: the median of 0.1, 0.3, 0.2. Late: the seeds that logged that tenth (0.5, 0.7).
    assert svrpg == "| svrpg | 3 | 1 (1 log ω) | 0.2 → 0.6 | 0.02 → 1 | 49.5 | – | 2 → 20 |"
    assert table.index(reinforce) < table.index(svrpg)  # the reference first
    # A diagnose stage: its curves are checked against the evaluation runs of the same seeds.
    diagnose = tmp_path / "diagnose" / "diagnose-cartpole"
    fake_summary(diagnose, "svrpg", "svrpg", 0, 1.0)
    fake_summary(diagnose, "reinforce", "reinforce", 0, 2.0)  # not the evaluation's curve
    fake_summary(diagnose, "hapg", "hapg", 0, 1.0)  # no evaluation run to compare with
    text = fs.estimators_markdown()
    assert "## CartPole with diagnostics (diagnose-cartpole, seeds (0, 1))" in text
    assert "Of the 2 runs here that have an evaluation run of the same seed, 1 repeat" in text


def test_the_answer_reads_the_question_from_the_report(tmp_path, monkeypatch):
    monkeypatch.setattr(fs, "ROOT", tmp_path)
    monkeypatch.setattr(fs, "SUMMARIES", tmp_path)
    monkeypatch.chdir(tmp_path)  # the report moves there; this puts the test's folder back
    folder = tmp_path / "evaluate" / "eval-cartpole"
    budget = 500_000
    grid = np.array([budget * k / 200 for k in range(1, 201)])
    # REINFORCE climbs to 100 over the budget; hapg gets there in a quarter of it (a ratio near
    # 0.25 whatever the bootstrap draws: every seed has the same curve); harpg never does.
    curves = {
        "reinforce": 100 * grid / budget,
        "hapg": np.minimum(100.0, 400 * grid / budget),
        "harpg": 20 * grid / budget,
    }
    # The same runs stand for the Humanoid's complete stage (fewer seeds: listed, not counted)
    # and, REINFORCE's alone, for Reacher's stage half run (left out of the report).
    stages = [("eval-cartpole", "hapg/ContinuousCartPole-v0", curves),
              ("eval-humanoid", "Humanoid-v5", curves),
              ("eval-reacher", "Reacher-v5", {"reinforce": curves["reinforce"]})]  # fmt: skip
    for stage_name, env, stage_curves in stages:
        folder = tmp_path / "evaluate" / stage_name
        seeds = fs.HUMANOID_SEEDS if stage_name == "eval-humanoid" else range(3)
        for method, curve in stage_curves.items():
            for seed in seeds:
                fake_summary(folder, method, method, seed, 0.0, env=env)
                [path] = folder.glob(f"*-{method}-seed{seed}.summary.json")
                summary = json.loads(path.read_text())
                summary["curve"]["returns"] = [0.0, *curve.tolist()]
                summary["final_return"] = float(curve[grid > 0.9 * budget].mean())
                path.write_text(json.dumps(summary))
    page = tmp_path / "results.md"
    page.write_text(f"# Results\n\nbefore\n{fs.BEGIN_MARK}\nold\n{fs.END_MARK}\nafter\n")
    monkeypatch.setattr(fs, "RESULTS_PAGE", page)
    monkeypatch.setattr(fs, "GOAL_TASKS", 1)

    # Only complete evaluation stages count; these made-up runs stand for complete ones.
    def complete(stage):
        if stage.name in ("eval-swimmer", "eval-walker2d"):
            raise SystemExit("eval-reacher is not complete")  # as stage_configurations says
        return stage.name in ("eval-cartpole", "eval-humanoid")

    monkeypatch.setattr(fs, "_stage_complete", complete)
    report = tmp_path / "report"
    assert fs.main(["report", "--out", str(report)]) == 0
    text = page.read_text()
    assert text.startswith("# Results\n\nbefore\n") and text.endswith(f"{fs.END_MARK}\nafter\n")
    assert "old" not in text
    few = len(fs.HUMANOID_SEEDS)
    assert (
        f"The protocol runs 4 of the 6 tasks on 10 seeds; 2 on {few}, which cannot count; "
        "so the issue's 1 of 6 means 1 of these 4. Complete so far: 1 of the 4, and 1 of the "
        "other 2"  # GOAL_TASKS 1
    ) in text
    assert "- hapg: 1 of the 1 tasks it ran: CartPole" in text
    assert f"  - Humanoid-v5 ({few} seeds, not counted): ratio 0.26, interval [0.26, 0.26]" in text
    assert (
        f"  - Humanoid-v5 ({few} seeds, not counted): ratio never, interval [never, never]" in text
    )
    assert "- harpg: 0 of the 1 tasks it ran" in text and "Met by: hapg." in text
    assert "| CartPole | harpg | 3 | never [never, never] |" in text  # the report's own table
    assert "Reacher" not in text  # half run: in neither the test nor the table
    assert "| hapg | 2 (CartPole, Humanoid-v5) |" in text  # the aggregate names its tasks
    # A stage not complete yet is left out of the test.
    monkeypatch.setattr(fs, "_stage_complete", lambda stage: False)
    fs.write_answer(report)
    text = page.read_text()
    assert "Complete so far: 0 of the 4, and 0 of the other 2" in text and "Met by: none." in text
    page.write_text("# Results\n")
    with pytest.raises(SystemExit, match="no <!-- family-study: begin"):
        fs.write_answer(report)


def test_a_diagnose_stage_reruns_the_evaluation_configurations_with_diagnostics(monkeypatch):
    evaluation = [
        fs.Configuration("svrpg", "svrpg", "default", (("lr", 0.1),)),
        fs.Configuration("hapg", "hapg@paper", "paper", ()),
    ]
    real = fs.stage_configurations

    def configurations(stage):
        return evaluation if stage.name == "eval-reacher" else real(stage)

    monkeypatch.setattr(fs, "stage_configurations", configurations)
    diagnose = real(fs.STAGES["diagnose-reacher"])
    assert [c.label for c in diagnose] == ["svrpg", "hapg@paper"]
    assert diagnose[0].settings() == {"lr": 0.1, **dict(fs.DIAGNOSTICS)}
    assert diagnose[1].preset == "paper" and diagnose[1].settings() == dict(fs.DIAGNOSTICS)
    assert fs.STAGES["diagnose-reacher"].seeds == (0, 1)


def test_a_pick_carried_to_another_task_keeps_its_multiple_of_that_tasks_step():
    from hapg.presets import make_config

    carried = fs._carried("svrpg", "Walker2d-v5", "rtg-b1-x0.3")
    default = make_config("Walker2d-v5", "svrpg", preset="default")
    assert carried.settings()["lr"] == pytest.approx(0.3 * default.lr)
    assert carried.settings()["psi"] == "reward_to_go"
    assert fs._carried("hapg", "Walker2d-v5", "paper").preset == "paper"


def test_the_score_counts_the_initial_return_before_a_runs_first_step():
    """A run whose first logged point is at 10 % of the budget: its score counts the first
    logged return (the initial policy's) at the 19 grid points before it."""
    budget = 1000
    grid = [budget * k / 200 for k in range(1, 201)]
    late = [p for p in grid if p >= 100]
    summary = {"budget": budget, "curve": {"probes": np.array([100.0, *late]),
                         "returns": np.array([-50.0, *[10.0] * len(late)])}}  # fmt: skip
    assert len(late) == 181  # 100 is itself a grid point: 19 points before it
    assert fs._auc(summary) == pytest.approx((19 * -50.0 + 181 * 10.0) / 200)


def test_plain_sgd_steps_keep_the_cart_poles_first_step_length_on_other_tasks():
    """lr × ‖ĝ₀‖ is the cart-pole's on Reacher for the plain-SGD methods (k × ‖ĝ₀‖^{1/3} for
    the MBPG ones); Adam's and the normalized steps are the default preset's. Steps are kept
    to 12 significant digits (family_study._round): a relative 5e-12 at most."""
    import json as json_

    from hapg.presets import make_config

    norms = json_.loads(fs.CALIBRATION.read_text())["norms"]
    for psi, variant in (("from_start", "fs-b1"), ("reward_to_go", "rtg-b1")):
        ratio = np.mean(norms["CartPole"][psi]) / np.mean(norms["Reacher-v5"][psi])
        for algo in fs.METHODS:
            here = fs.grid_configuration(algo, "Reacher-v5", variant, 1.0).settings()
            default = make_config("Reacher-v5", algo, preset="default")
            if algo in fs.PLAIN_SGD:
                assert here["lr"] == pytest.approx(default.lr * ratio, rel=1e-11)
            elif algo in ("ismbpg", "hambpg"):
                assert here["mbpg_k"] == pytest.approx(default.mbpg_k * ratio ** (1 / 3), rel=1e-11)
            else:
                assert here["lr"] == pytest.approx(default.lr, rel=1e-11)
        cartpole = fs.grid_configuration("srvrpg", "CartPole", variant, 1.0).settings()
        assert cartpole["lr"] == make_config("CartPole", "srvrpg", preset="default").lr


def test_run_remaining_runs_the_stages_left_in_order_and_stops_at_a_failure(monkeypatch):
    done = {"tune-cartpole", "tune-reacher", "eval-cartpole"}
    ran = []

    def run_stage(stage, n_jobs):
        ran.append(stage.name)
        return 1 if stage.name == "diagnose-cartpole" else 0

    monkeypatch.setattr(fs, "_stage_complete", lambda stage: stage.name in done)
    monkeypatch.setattr(fs, "run_stage", run_stage)
    assert fs.run_remaining(2) == 1
    assert ran == ["eval-reacher", "diagnose-cartpole"]


def test_an_unfinished_run_saved_in_flight_resumes_bit_for_bit_on_a_fresh_clone(
    tmp_path, monkeypatch
):
    # A machine given up mid-run: save-in-flight copies the run's checkpoint, config and log
    # to the committed folder; on a fresh clone (no run folders) `run` puts them back, and the
    # run goes on as if it had never moved. Its log must equal an uninterrupted run's.
    import csv
    import shutil
    from dataclasses import replace

    from hapg.algos import ALGORITHMS
    from hapg.checkpoint import load_checkpoint
    from hapg.compare import plan_study, run_job

    monkeypatch.setattr(fs, "ROOT", tmp_path)
    monkeypatch.setattr(fs, "RUNS", tmp_path / "runs")
    monkeypatch.setattr(fs, "SUMMARIES", tmp_path / "summaries")
    monkeypatch.setattr(fs, "IN_FLIGHT", tmp_path / "summaries" / "in-flight")
    stage = fs.STAGES["tune-cartpole"]
    settings = {"m0": 600, "m": 150, "epoch_length": 3, "checkpoint_every": 1}
    job = plan_study(["CartPole"], ["hapg"], [0], fs.RUNS / stage.name / "hapg",
                     total_steps=6000, settings=settings).jobs[0]  # fmt: skip
    job = replace(job, method="hapg")
    monkeypatch.setattr(fs, "stage_jobs", lambda s: [job] if s is stage else [])

    # Part of the run, as a machine would leave it when given up.
    ALGORITHMS["hapg"].from_config(job.config, job.run_dir, verbose=0).learn(2500)
    assert fs.save_in_flight() == 0
    copy = fs.IN_FLIGHT / stage.name / "hapg" / job.run_dir.name
    assert sorted(p.name for p in copy.iterdir()) == [
        "checkpoint.npz", "config.json", "progress.csv"
    ]  # fmt: skip

    def rows(run_dir):
        with (run_dir / "progress.csv").open() as f:
            return [
                {k: v for k, v in r.items() if not k.startswith("time/") or k == "time/iterations"}
                for r in csv.DictReader(f)
            ]

    shutil.rmtree(fs.RUNS)  # the fresh clone
    fs._restore_in_flight(stage, [job])
    _, meta = load_checkpoint(job.run_dir / "checkpoint.npz")
    assert 2500 <= meta["num_timesteps"] < 6000  # so run_job resumes it, not starts afresh
    assert run_job(job).status == "done"
    resumed = rows(job.run_dir)

    whole = replace(job, run_dir=tmp_path / "whole")
    assert run_job(whole).status == "done"
    assert resumed == rows(whole.run_dir) and len(resumed) > 5

    # A folder here that is further on than the saved copy is left alone; one whose
    # checkpoint is damaged is replaced by the copy.
    fs._restore_in_flight(stage, [job])
    assert rows(job.run_dir) == resumed
    (job.run_dir / "checkpoint.npz").write_bytes(b"damaged")
    fs._restore_in_flight(stage, [job])
    assert (
        load_checkpoint(job.run_dir / "checkpoint.npz")[1]["num_timesteps"] == meta["num_timesteps"]
    )

    # A run that stopped (a TrainingError) keeps its stopped.json, so it is not run again.
    (job.run_dir / "stopped.json").write_text('{"error": "x", "num_timesteps": 6000}')
    fs.save_in_flight()
    assert (copy / "stopped.json").exists()

    # Once its summary is written, the next save drops the spent copy.
    summary = fs._summary_of(stage, job)
    summary.parent.mkdir(parents=True)
    summary.write_text("{}")
    fs.save_in_flight()
    assert not copy.exists()


def test_run_puts_a_saved_run_back_finishes_it_and_drops_the_spent_copy(
    tmp_path, monkeypatch, capsys
):
    # The same, through `run STAGE` as a fresh clone runs it: the saved run is resumed, its
    # summary is written, and its copy is gone.
    import shutil
    import signal
    from dataclasses import replace

    from hapg.algos import ALGORITHMS
    from hapg.compare import plan_study

    monkeypatch.setattr(fs, "ROOT", tmp_path)
    monkeypatch.setattr(fs, "RUNS", tmp_path / "runs")
    monkeypatch.setattr(fs, "SUMMARIES", tmp_path / "summaries")
    monkeypatch.setattr(fs, "IN_FLIGHT", tmp_path / "in-flight")
    stage = fs.STAGES["tune-cartpole"]
    job = plan_study(["CartPole"], ["hapg"], [0], fs.RUNS / stage.name / "hapg",
                     total_steps=4000, settings={"m0": 600, "m": 150}).jobs[0]  # fmt: skip
    job = replace(job, method="hapg")
    monkeypatch.setattr(fs, "stage_jobs", lambda s: [job] if s is stage else [])
    ALGORITHMS["hapg"].from_config(job.config, job.run_dir, verbose=0).learn(1500)
    fs.save_in_flight()
    copy = fs.IN_FLIGHT / stage.name / "hapg" / job.run_dir.name
    assert copy.exists()
    shutil.rmtree(fs.RUNS)

    sigterm = signal.getsignal(signal.SIGTERM)  # run_stage takes SIGTERM as Ctrl-C
    try:
        assert fs.run_stage(stage, 1) == 0
    finally:
        signal.signal(signal.SIGTERM, sigterm)
    out = capsys.readouterr().out
    assert "resumes from the saved" in out and "done in" in out
    assert fs._summary_of(stage, job).exists()
    assert not copy.exists()


def test_the_stop_kinds_are_read_from_hapg_s_own_messages(tmp_path):
    # The report tells a log-weight stop from a non-finite one by its message; these are the
    # messages hapg raises, so a reworded one shows up here, not as "other" in the report.
    from envs_for_tests import NAN_ENV_ID

    import hapg

    small = dict(seed=4, verbose=0, workers=0, m0=600, m=200, epoch_length=3)
    runs = [
        hapg.SRVRPG("CartPole", run_dir=tmp_path / "w", max_log_weight=1e-9, **small),
        hapg.REINFORCE(NAN_ENV_ID, run_dir=tmp_path / "n", seed=0, verbose=0, workers=0,
                       batch_size=400, horizon=50),
    ]  # fmt: skip
    messages = []
    for run in runs:
        with pytest.raises(hapg.TrainingError) as stop:
            run.learn(20_000)
        messages.append(str(stop.value))
    assert fs._stops([{"stopped": message} for message in messages]) == "2 (1 log ω, 1 non-finite)"
