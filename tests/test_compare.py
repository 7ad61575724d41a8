"""Multi-seed studies (hapg.compare): planning, skipping and resuming, and backend equality."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

import hapg
from hapg.compare import plan_study, run_job, run_study

# Wall-clock columns; every other logged value is a function of the run's settings alone.
TIME_COLUMNS = {"time/fps", "time/time_elapsed", "time/sample_seconds", "time/env_seconds"}
TINY = {"m0": 600, "m": 150, "epoch_length": 3, "batch_size": 400}
HAPG_TINY = {k: v for k, v in TINY.items() if k != "batch_size"}  # what HAPG uses of it


def tiny_study(out: Path, total: int = 2000, seeds: int = 2):
    return plan_study(
        ["CartPole"], ["hapg", "reinforce"], range(seeds), out, total_steps=total, settings=TINY
    )


def rows(run_dir: Path) -> list[dict[str, str]]:
    with (run_dir / "progress.csv").open() as f:
        return [{k: v for k, v in r.items() if k not in TIME_COLUMNS} for r in csv.DictReader(f)]


def test_plan_has_one_job_per_env_algo_and_seed(tmp_path):
    study = tiny_study(tmp_path, seeds=3)
    assert sorted(job.label for job in study.jobs) == sorted(
        f"CartPole-{algo}-seed{seed}" for algo in ("hapg", "reinforce") for seed in range(3)
    )
    for job in study.jobs:
        assert job.config.workers == 0  # parallel across jobs, not within one
        assert job.config.total_steps == 2000
        # Each setting goes to the methods that use it.
        if job.config.algo == "hapg":
            assert (job.config.m0, job.config.m, job.config.epoch_length) == (600, 150, 3)
        else:
            assert job.config.batch_size == 400


def test_a_study_setting_that_no_method_uses_is_refused(tmp_path):
    with pytest.raises(ValueError, match=r"batch_size: not a setting of any method .*\(hapg\)"):
        plan_study(["CartPole"], ["hapg"], [0], tmp_path, settings={"batch_size": 400})


def test_a_job_whose_process_dies_fails_and_the_study_goes_on(tmp_path):
    # A job's process that dies (here its env calls os._exit, as a segfault or the
    # out-of-memory killer would end it) breaks the pool, which stops the jobs running beside
    # it. Those come back failed; the study goes on with a new pool for the jobs left, and
    # a second run resumes the ones that were stopped.
    from envs_for_tests import CRASH_ID

    crash = f"envs_for_tests:{CRASH_ID}"
    jobs = plan_study([crash], ["reinforce"], [0], tmp_path, settings={"batch_size": 50},
                      total_steps=500).jobs  # fmt: skip
    jobs += plan_study(["CartPole"], ["reinforce"], [0, 1, 2], tmp_path, total_steps=1200,
                       settings={"batch_size": 400}).jobs  # fmt: skip
    study = hapg.compare.Study(tmp_path, jobs)
    results = {r.label: r for r in run_study(study, jobs=2)}
    died = results[jobs[0].label]
    assert died.status == "failed" and "its process died" in (died.error or "")
    assert results[jobs[-1].label].status == "done"  # started on the new pool
    # Without the crashing job (it would stop its neighbours again), the rest completes.
    again = run_study(hapg.compare.Study(tmp_path, jobs[1:]), jobs=2)
    assert all(r.status in ("done", "skipped") for r in again), again


def test_a_run_given_twice_is_refused(tmp_path):
    # Two jobs in one folder would append to one progress.csv at once.
    with pytest.raises(ValueError, match=r"CartPole-hapg-seed0 is in the study twice"):
        plan_study(["CartPole"], ["hapg"], [0, 0], tmp_path)
    with pytest.raises(ValueError, match=r"is in the study twice"):
        plan_study(["CartPole", "hapg/ContinuousCartPole-v0"], ["hapg"], [0], tmp_path)


def test_a_study_runs_skips_finished_jobs_and_resumes_interrupted_ones(tmp_path):
    study = tiny_study(tmp_path / "study")
    # One job stopped half way, as a Ctrl-C or a lost machine would leave it.
    first = study.jobs[0]
    partial = hapg.algos.ALGORITHMS[first.config.algo].from_config(
        first.config, first.run_dir, verbose=0
    )
    partial.learn(900)
    results = run_study(study, jobs=2)
    assert [r.status for r in results] == ["done"] * 4
    assert all(r.num_timesteps >= 2000 for r in results)
    recorded = json.loads((tmp_path / "study" / "study.json").read_text())["jobs"]
    assert sorted(job["run_dir"] for job in recorded) == sorted(j.label for j in study.jobs)
    again = run_study(study, jobs=1)
    assert [r.status for r in again] == ["skipped"] * 4
    # The resumed job matches the same job run in one go, value for value.
    fresh = tiny_study(tmp_path / "fresh").jobs[0]
    assert run_job(fresh).status == "done"
    assert rows(first.run_dir) == rows(fresh.run_dir)


def test_a_folder_with_other_settings_is_refused(tmp_path):
    study = tiny_study(tmp_path)
    run_job(study.jobs[0])
    with pytest.raises(
        ValueError, match=r"CartPole-hapg-seed0 holds a run with other settings \(m\)"
    ):
        plan_study(
            ["CartPole"],
            ["hapg"],
            [0],
            tmp_path,
            total_steps=2000,
            settings={**HAPG_TINY, "m": 200},
        )
    # A longer budget continues the same run.
    plan_study(["CartPole"], ["hapg"], [0], tmp_path, total_steps=5000, settings=HAPG_TINY)


def test_a_stopped_job_and_a_failed_one_are_reported_and_the_others_finish(tmp_path):
    from envs_for_tests import NAN_ENV_ID

    study = plan_study(
        ["CartPole", NAN_ENV_ID], ["reinforce"], [0], tmp_path, total_steps=1200,
        settings={"batch_size": 400, "horizon": 50},
    )  # fmt: skip
    # A folder whose config.json is damaged: the job cannot even start.
    broken = plan_study(
        ["CartPole"], ["reinforce"], [1], tmp_path, total_steps=1200,
        settings={"batch_size": 400, "horizon": 50},
    )  # fmt: skip
    job = broken.jobs[0]
    job.run_dir.mkdir(parents=True)
    (job.run_dir / "checkpoint.npz").write_text("not a checkpoint")
    study.jobs.append(job)
    results = run_study(study, jobs=1)
    # A TrainingError is a result of the study (the run stopped); anything else is a failure.
    assert [r.status for r in results] == ["done", "stopped", "failed"]
    assert "not finite" in (results[1].error or "")
    assert "damaged or not a hapg checkpoint" in (results[2].error or "")


def test_unknown_backend_and_bad_job_counts_are_errors(tmp_path):
    study = tiny_study(tmp_path)
    with pytest.raises(ValueError, match="backend: expected one of"):
        run_study(study, backend="slurm")
    with pytest.raises(ValueError, match="jobs: expected 1 or more"):
        run_study(study, jobs=0)


def test_ray_backend_gives_the_local_backend_numbers(tmp_path, monkeypatch):
    ray = pytest.importorskip("ray", reason="the Ray backend needs the 'ray' extra")
    # Ray's workers put the driver's working folder first on sys.path; from the checkout's
    # root they would import its source tree, which holds no built extension.
    monkeypatch.chdir(tmp_path)
    local = tiny_study(tmp_path / "local")
    run_study(local, jobs=2)
    remote = tiny_study(tmp_path / "ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)  # a local instance
    try:
        results = run_study(remote, backend="ray")
    finally:
        ray.shutdown()
    assert [r.status for r in results] == ["done"] * 4
    for a, b in zip(local.jobs, remote.jobs, strict=True):
        assert rows(a.run_dir) == rows(b.run_dir)
        theta_a = hapg.load(a.run_dir).policy.get_params()
        theta_b = hapg.load(b.run_dir).policy.get_params()
        assert theta_a.tobytes() == theta_b.tobytes()


def test_a_ray_job_whose_worker_dies_fails_and_the_others_finish(tmp_path, monkeypatch):
    # As with the local backend: a job whose process dies is one failed result, named, and
    # not an exception that ends the study (and with it every other job's result).
    ray = pytest.importorskip("ray", reason="the Ray backend needs the 'ray' extra")
    from envs_for_tests import CRASH_ID

    monkeypatch.chdir(tmp_path)  # as above: not the checkout's root
    jobs = plan_study([f"envs_for_tests:{CRASH_ID}"], ["reinforce"], [0], tmp_path,
                      settings={"batch_size": 50}, total_steps=500).jobs  # fmt: skip
    jobs += tiny_study(tmp_path, seeds=1).jobs
    tests = str(Path(__file__).resolve().parent)  # where the workers find envs_for_tests
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"PYTHONPATH": tests}})  # fmt: skip
    try:
        results = run_study(hapg.compare.Study(tmp_path, jobs), backend="ray")
    finally:
        ray.shutdown()
    died, *others = results
    assert died.status == "failed" and died.run_dir == str(jobs[0].run_dir)
    assert "its Ray task failed (WorkerCrashedError: " in (died.error or ""), died.error
    assert [r.status for r in others] == ["done", "done"]


def test_a_ray_job_whose_worker_dies_once_resumes_from_its_checkpoint(tmp_path, monkeypatch):
    # Ray runs a task again when its worker dies (up to 3 times); the retry must resume from
    # the run's last checkpoint and end with the numbers of a run that never crashed.
    ray = pytest.importorskip("ray", reason="the Ray backend needs the 'ray' extra")
    from envs_for_tests import CRASH_ONCE_ID, CRASH_ONCE_VARIABLE

    monkeypatch.chdir(tmp_path)  # as above: not the checkout's root
    # 10 iterations; checkpoints at 2, 4, ...
    settings = {**HAPG_TINY, "checkpoint_every": 2, "checkpoint_min_seconds": 0.0}

    def study(out: Path) -> hapg.compare.Study:
        return plan_study([f"envs_for_tests:{CRASH_ONCE_ID}"], ["hapg"], [0], out,
                          total_steps=2000, settings=settings)  # fmt: skip

    unbroken = study(tmp_path / "local")
    assert [r.status for r in run_study(unbroken, jobs=1)] == ["done"]
    crashing = study(tmp_path / "ray")
    run_dir = crashing.jobs[0].run_dir
    tests = str(Path(__file__).resolve().parent)  # where the workers find envs_for_tests
    env_vars = {"PYTHONPATH": tests, CRASH_ONCE_VARIABLE: str(run_dir / "checkpoint.npz")}
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": env_vars})  # fmt: skip
    try:
        results = run_study(crashing, backend="ray")
    finally:
        ray.shutdown()
    kept = run_dir / "crashed-once"  # what the run had written when its first worker died
    assert kept.exists()
    assert [r.status for r in results] == ["done"]
    # Resumed, not started again: the rows up to the checkpoint are the first worker's own,
    # to the byte (wall-clock columns included, which a fresh start would write anew).
    _, meta = hapg.checkpoint.load_checkpoint(kept / "checkpoint.npz")
    rows_kept = 1 + int(meta["csv_rows"])  # the header, then the checkpointed rows
    assert rows_kept >= 3
    before = (kept / "progress.csv").read_text().splitlines()[:rows_kept]
    assert (run_dir / "progress.csv").read_text().splitlines()[:rows_kept] == before
    assert rows(run_dir) == rows(unbroken.jobs[0].run_dir)
    theta = hapg.load(run_dir).policy.get_params()
    assert theta.tobytes() == hapg.load(unbroken.jobs[0].run_dir).policy.get_params().tobytes()


def test_hapg_with_restarts_is_filed_and_reported_as_its_own_method(tmp_path):
    from hapg.report import find_runs

    plain = plan_study(["CartPole"], ["hapg"], [0], tmp_path, total_steps=1500, settings=HAPG_TINY)
    restarts = plan_study(
        ["CartPole"], ["hapg"], [0], tmp_path, total_steps=1500,
        settings={**HAPG_TINY, "restart_noise": 0.5},
    )  # fmt: skip
    assert [j.label for j in restarts.jobs] == ["CartPole-hapg-restart0.5-seed0"]
    run_study(plain, jobs=1)
    run_study(restarts, jobs=1)
    assert sorted(run.algo for run in find_runs(tmp_path)) == ["hapg", "hapg-restart0.5"]
    recorded = json.loads((tmp_path / "study.json").read_text())["jobs"]
    assert [job["run_dir"] for job in recorded] == [
        "CartPole-hapg-restart0.5-seed0",
        "CartPole-hapg-seed0",
    ]


def test_a_run_made_before_a_setting_existed_has_its_default(tmp_path):
    study = tiny_study(tmp_path)
    run_job(study.jobs[0])
    path = study.jobs[0].run_dir / "config.json"
    record = json.loads(path.read_text())
    del record["config"]["restart_noise"]  # as written by a hapg without that setting
    path.write_text(json.dumps(record))
    tiny_study(tmp_path)  # still the same run
