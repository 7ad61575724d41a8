"""Run summaries (hapg.summaries): what they keep, stopped runs, and a report from them alone."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from envs_for_tests import NAN_ENV_ID

from hapg import stats
from hapg.cli import main
from hapg.compare import plan_study, run_study
from hapg.report import find_runs, write_report
from hapg.summaries import CURVE_POINTS, read_summary, summarize_run, write_summary

TINY = {"m0": 600, "m": 150, "epoch_length": 3, "batch_size": 400}


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> tuple[Path, Path]:
    """A finished tiny cart-pole study (2 methods × 2 seeds) and the summaries it wrote."""
    root = tmp_path_factory.mktemp("summaries")
    study = plan_study(
        ["CartPole"], ["hapg", "reinforce"], range(2), root / "runs", total_steps=3000,
        settings=TINY,
    )  # fmt: skip
    results = run_study(study, jobs=2, summaries=root / "summaries")
    assert [r.status for r in results] == ["done"] * 4
    return root / "runs", root / "summaries"


def logged(run_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    with (run_dir / "progress.csv").open() as f:
        rows = [r for r in csv.DictReader(f) if r["rollout/ep_rew_mean"]]
    return (
        np.array([float(r["time/system_probes"]) for r in rows]),
        np.array([float(r["rollout/ep_rew_mean"]) for r in rows]),
    )


def test_a_summary_keeps_the_curve_on_its_grid_and_the_final_return(finished):
    runs, summaries = finished
    for run_dir in sorted(runs.iterdir()):
        if not run_dir.is_dir():
            continue
        summary = read_summary(summaries / f"{run_dir.name}.summary.json")
        probes, returns = logged(run_dir)
        budget = summary["budget"]
        assert budget == 3000 and summary["num_timesteps"] == int(probes[-1]) >= budget
        grid = np.linspace(budget / CURVE_POINTS, budget, CURVE_POINTS)
        grid = grid[grid >= probes[0]]
        curve = summary["curve"]
        # The first logged point, then the last value seen at each grid point: stats.align's
        # convention, to the 10 significant digits a summary keeps: rounding d.ddddddddd × 10^e
        # moves it by at most half a unit of its last digit, 5e-10 of it, relatively.
        np.testing.assert_array_equal(curve["probes"][1:], grid)
        assert (curve["probes"][0], curve["returns"][0]) == (
            probes[0],
            pytest.approx(returns[0], rel=5e-10),
        )
        expected = stats.align([(probes, returns)], grid)[0]
        np.testing.assert_allclose(curve["returns"][1:], expected, rtol=5e-10)
        # The final return counts the rows up to the budget (the last batch ends past it).
        within = probes <= budget
        assert not within.all()
        assert summary["final_return"] == pytest.approx(
            stats.final_return(probes[within], returns[within], 0.1), rel=5e-10
        )
        assert summary["config"]["seed"] == summary["seed"]
        assert summary["stopped"] is None and summary["wall_seconds"] > 0


def test_a_summary_keeps_the_estimator_statistics_by_tenth_of_the_budget(finished):
    runs, summaries = finished
    for method in ("hapg", "reinforce"):
        run_dir = runs / f"CartPole-{method}-seed0"
        estimator = read_summary(summaries / f"{run_dir.name}.summary.json")["estimator"]
        with (run_dir / "progress.csv").open() as f:
            rows = [r for r in csv.DictReader(f) if float(r["time/system_probes"]) <= 3000]
        # The iterations that are not a large batch, recomputed here row by row.
        kept = [r for r in rows if r.get("train/epoch_start", "0") == "0"]
        if method == "reinforce":
            assert "correction_ratio" not in estimator and "train/correction_norm" not in estimator
        else:
            assert 0 < len(kept) < len(rows)  # epoch starts are left out
            ratio = estimator["correction_ratio"]
            for k in range(10):
                values = [
                    float(r["train/correction_norm"]) / float(r["train/grad_norm"])
                    for r in kept
                    if k <= float(r["time/system_probes"]) * 10 / 3000 < k + 1
                    or (k == 9 and float(r["time/system_probes"]) == 3000)
                ]
                if values:
                    assert ratio["tenths"][k] == pytest.approx(np.median(values), rel=5e-10)
                else:
                    assert ratio["tenths"][k] is None
            assert min(v for v in ratio["tenths"] if v is not None) > 0  # no ĉ = 0 of a restart
        # The estimate's own columns count every iteration, large batches included.
        norms = [float(r["train/grad_norm"]) for r in rows]
        assert estimator["train/grad_norm"]["max"] == pytest.approx(max(norms), rel=5e-10)
        assert estimator["train/grad_norm"]["not_finite"] == 0


def test_a_value_logged_as_inf_is_counted_not_an_error(finished, tmp_path):
    # HAPG with restart_noise logs train/estimate_relative_noise = inf for a zero estimate.
    runs, _ = finished
    run_dir = tmp_path / "run"
    shutil.copytree(runs / "CartPole-hapg-seed0", run_dir)
    with (run_dir / "progress.csv").open() as f:
        reader = csv.DictReader(f)
        rows, columns = list(reader), [*reader.fieldnames, "train/estimate_relative_noise"]
    for i, row in enumerate(rows):
        row["train/estimate_relative_noise"] = "inf" if i == 1 else str(0.5 + i)
    with (run_dir / "progress.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, columns)
        writer.writeheader()
        writer.writerows(rows)
    noise = summarize_run(run_dir, budget=3000)["estimator"]["train/estimate_relative_noise"]
    assert noise["not_finite"] == 1 and noise["max"] < 0.5 + len(rows)
    rows[2]["train/grad_norm"] = "a lot"
    with (run_dir / "progress.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, columns)
        writer.writeheader()
        writer.writerows(rows)
    with pytest.raises(ValueError, match="line 4, train/grad_norm: not a number"):
        summarize_run(run_dir, budget=3000)


def test_the_report_from_summaries_alone_has_every_run(finished, tmp_path):
    _, summaries = finished
    copy = tmp_path / "summaries"
    shutil.copytree(summaries, copy)  # no run folder anywhere near it
    found = find_runs(copy)
    assert sorted((r.algo, r.seed) for r in found) == [
        ("hapg", 0), ("hapg", 1), ("reinforce", 0), ("reinforce", 1)
    ]  # fmt: skip
    assert main(["plot", str(copy), "--out", str(tmp_path / "report"), "--n-boot", "200"]) == 0
    text = (tmp_path / "report" / "results.md").read_text()
    assert "| hapg | 2 (0, 1) |" in text and "| reinforce | 2 (0, 1) |" in text
    # A deterministic function of the summaries: a second report is byte for byte the same.
    again = write_report(copy, tmp_path / "again", n_boot=200)
    assert again[-1].read_text() == text


def test_the_report_pools_several_folders(finished, tmp_path):
    # hapg plot A B: the runs of both, as if in one folder (a study kept in stages).
    _, summaries = finished
    for name in ("hapg", "reinforce"):
        for path in summaries.glob(f"*-{name}-seed*.summary.json"):
            (tmp_path / name).mkdir(exist_ok=True)
            shutil.copy(path, tmp_path / name)
    out = tmp_path / "report"
    args = ["plot", str(tmp_path / "hapg"), str(tmp_path / "reinforce"), "--out", str(out)]
    assert main([*args, "--n-boot", "200"]) == 0
    text = (out / "results.md").read_text()
    assert "| hapg | 2 (0, 1) |" in text and "| reinforce | 2 (0, 1) |" in text
    assert f"runs from `{tmp_path / 'hapg'}`, `{tmp_path / 'reinforce'}`" in text
    with pytest.raises(ValueError, match="seed 0"):
        find_runs([tmp_path / "hapg", tmp_path / "hapg"])


def test_a_folder_and_its_own_summary_would_count_a_seed_twice(finished, tmp_path):
    runs, summaries = finished
    mixed = tmp_path / "mixed"
    shutil.copytree(runs / "CartPole-hapg-seed0", mixed / "CartPole-hapg-seed0")
    shutil.copy(summaries / "CartPole-hapg-seed0.summary.json", mixed)
    with pytest.raises(ValueError, match="seed 0"):
        find_runs(mixed)


def test_a_stopped_run_is_summarized_as_stopped_and_not_run_again(tmp_path):
    # NanAfter's rewards turn NaN after 300 steps: REINFORCE stops at its fourth batch of 100.
    study = plan_study(
        [NAN_ENV_ID], ["reinforce"], [0], tmp_path / "runs", total_steps=2000,
        settings={"batch_size": 100, "checkpoint_every": 1},
    )  # fmt: skip
    first = run_study(study, jobs=1, summaries=tmp_path / "summaries")
    assert first[0].status == "stopped" and "not finite" in (first[0].error or "")
    record = json.loads((study.jobs[0].run_dir / "stopped.json").read_text())
    assert record["num_timesteps"] == first[0].num_timesteps < 2000
    again = run_study(study, jobs=1, summaries=tmp_path / "summaries")
    assert again[0].status == "skipped"
    summary = read_summary(next((tmp_path / "summaries").iterdir()))
    assert "not finite" in summary["stopped"]
    curve = summary["curve"]
    assert curve["probes"][-1] == 2000  # carried to the budget, at the last logged return
    # 10 significant digits, as above: within 5e-10 of the logged value, relatively.
    assert curve["returns"][-1] == pytest.approx(logged(study.jobs[0].run_dir)[1][-1], rel=5e-10)
    [run] = find_runs(tmp_path / "summaries")
    assert run.stopped is not None


def test_an_unfinished_run_is_not_summarized(tmp_path):
    study = plan_study(
        ["CartPole"], ["reinforce"], [0], tmp_path / "runs", total_steps=2000,
        settings={"batch_size": 400},
    )  # fmt: skip
    import hapg

    job = study.jobs[0]
    hapg.algos.ALGORITHMS["reinforce"].from_config(job.config, job.run_dir, verbose=0).learn(800)
    with pytest.raises(ValueError, match="of its 2000 probes"):
        summarize_run(job.run_dir)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("{", "not a run summary"),
        ('{"format": "other"}', "format is 'other'"),
        ('{"format": "hapg-run-summary/1", "curve": {"probes": [1], "returns": [1]}}', "method"),
    ],
)
def test_a_damaged_summary_is_an_error_naming_the_file(tmp_path, text, match):
    path = tmp_path / "x.summary.json"
    path.write_text(text)
    with pytest.raises(ValueError, match=match) as error:
        read_summary(path)
    assert str(path) in str(error.value)


def test_a_summary_under_a_study_label(finished, tmp_path):
    runs, _ = finished
    path = write_summary(runs / "CartPole-hapg-seed0", tmp_path, method="hapg@lr0.1")
    assert read_summary(path)["method"] == "hapg@lr0.1"
    assert find_runs(tmp_path)[0].algo == "hapg@lr0.1"


def test_configurations_in_subfolders_keep_their_own_summaries(tmp_path):
    """A study that files two configurations of one method in subfolders has the same run
    folder names twice; each finished run still gets its own summary under its own label."""
    from dataclasses import replace

    from hapg.compare import Study

    jobs = []
    for label, lr in (("reinforce@a", 0.05), ("reinforce@b", 0.01)):
        planned = plan_study(
            ["CartPole"], ["reinforce"], [0], tmp_path / "runs" / label, total_steps=800,
            settings={"batch_size": 400, "lr": lr},
        )  # fmt: skip
        jobs += [replace(job, method=label) for job in planned.jobs]
    assert jobs[0].label == jobs[1].label  # CartPole-reinforce-seed0, twice
    results = run_study(Study(tmp_path / "runs", jobs), jobs=2, summaries=tmp_path / "s")
    assert [r.status for r in results] == ["done", "done"]
    assert [Path(r.run_dir) for r in results] == [job.run_dir for job in jobs]
    lrs = {s["method"]: s["config"]["lr"] for s in map(read_summary, (tmp_path / "s").iterdir())}
    assert lrs == {"reinforce@a": 0.05, "reinforce@b": 0.01}


def test_a_stopped_run_folder_is_carried_to_its_budget_in_a_report(tmp_path):
    study = plan_study(
        [NAN_ENV_ID], ["reinforce"], [0], tmp_path / "runs", total_steps=2000,
        settings={"batch_size": 100, "checkpoint_every": 1},
    )  # fmt: skip
    run_study(study, jobs=1)
    [run] = find_runs(tmp_path / "runs")
    assert run.stopped is not None and "not finite" in run.stopped
    probes, returns = logged(study.jobs[0].run_dir)
    assert probes[-1] < 2000 and run.probes[-1] == 2000 and run.returns[-1] == returns[-1]


# Gymnasium's env checker warns of a NaN reward in the very first step, which this env returns.
@pytest.mark.filterwarnings("ignore:.*The reward is a NaN value")
def test_a_run_that_stops_before_logging_has_an_empty_summary(tmp_path):
    import gymnasium as gym

    env_id = "hapg_tests/NanAtOnce-v0"
    if env_id not in gym.registry:
        gym.register(env_id, entry_point="envs_for_tests:NanAfterEnv", max_episode_steps=5,
                     kwargs={"after": 0})  # fmt: skip
    study = plan_study(
        [env_id], ["reinforce"], [0], tmp_path / "runs", total_steps=2000,
        settings={"batch_size": 100},
    )  # fmt: skip
    [result] = run_study(study, jobs=1, summaries=tmp_path / "s")
    assert result.status == "stopped", result.error
    [path] = (tmp_path / "s").iterdir()
    summary = read_summary(path)
    assert summary["curve"]["probes"].size == 0 and summary["final_return"] is None
    with pytest.raises(ValueError, match="every run in it stopped before it logged"):
        find_runs(tmp_path / "s")


def test_a_longer_budget_continues_the_run_and_its_summary(tmp_path):
    settings = {"batch_size": 400}
    first = plan_study(["CartPole"], ["reinforce"], [0], tmp_path / "runs", total_steps=800,
                       settings=settings)  # fmt: skip
    run_study(first, jobs=1, summaries=tmp_path / "s")
    longer = plan_study(["CartPole"], ["reinforce"], [0], tmp_path / "runs", total_steps=1600,
                        settings=settings)  # fmt: skip
    run_study(longer, jobs=1, summaries=tmp_path / "s")
    [path] = (tmp_path / "s").iterdir()
    summary = read_summary(path)
    assert summary["budget"] == summary["config"]["total_steps"] == 1600
    assert summary["curve"]["probes"][-1] == 1600 and summary["num_timesteps"] >= 1600


def test_summaries_that_would_collide_or_be_read_twice_are_refused(tmp_path):
    study = plan_study(["CartPole"], ["reinforce"], [0], tmp_path / "runs", total_steps=800,
                       settings={"batch_size": 400})  # fmt: skip
    with pytest.raises(ValueError, match="inside the study folder"):
        run_study(study, jobs=1, summaries=tmp_path / "runs" / "s")
    from dataclasses import replace

    from hapg.compare import Study

    other = plan_study(["CartPole"], ["reinforce"], [0], tmp_path / "other", total_steps=800,
                       settings={"batch_size": 200})  # fmt: skip
    both = Study(tmp_path / "both", [*study.jobs, *other.jobs])
    with pytest.raises(ValueError, match="would both be"):
        run_study(both, jobs=1, summaries=tmp_path / "s")
    # One after the other under one name: the second is refused, not written over the first.
    run_study(study, jobs=1, summaries=tmp_path / "s")
    [result] = run_study(other, jobs=1, summaries=tmp_path / "s")
    assert result.status == "failed" and "holds a run of other settings (batch_size)" in (
        result.error or ""
    )
    renamed = Study(other.out, [replace(job, method="reinforce@small") for job in other.jobs])
    assert run_study(renamed, jobs=1, summaries=tmp_path / "s")[0].status == "skipped"
    assert len(list((tmp_path / "s").iterdir())) == 2


def test_a_summary_from_before_a_setting_existed_matches_the_same_run_with_its_default(tmp_path):
    # A summary written before hapg had a setting lacks it; the run it came from ran with the
    # default, so summarizing that run again is the same run, not another one.
    study = plan_study(["CartPole"], ["reinforce"], [0], tmp_path / "runs", total_steps=800,
                       settings={"batch_size": 400})  # fmt: skip
    run_study(study, jobs=1, summaries=tmp_path / "s")
    [path] = (tmp_path / "s").iterdir()
    old = json.loads(path.read_text())
    del old["config"]["max_log_weight"]
    path.write_text(json.dumps(old))
    write_summary(study.jobs[0].run_dir, tmp_path / "s", "reinforce")  # no error
    # When a run saves checkpoints does not make it another run.
    old["config"] |= {"checkpoint_every": 3, "checkpoint_min_seconds": 5.0}
    path.write_text(json.dumps(old))
    write_summary(study.jobs[0].run_dir, tmp_path / "s", "reinforce")  # no error
    old["config"]["max_log_weight"] = 5.0  # another value is another setting
    path.write_text(json.dumps(old))
    with pytest.raises(ValueError, match=r"other settings \(max_log_weight\)"):
        write_summary(study.jobs[0].run_dir, tmp_path / "s", "reinforce")
