"""Every path of the ``hapg`` command, run as a user runs it: in a subprocess."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hapg.checkpoint import load_checkpoint

QUICK = ["--no-progress", "--workers", "0", "--set", "m0=500", "--set", "m=100"]
# Checkpoints as often as checkpoint_every says, for tests that wait for the first one.
EVERY_CHECKPOINT = ["--set", "checkpoint_min_seconds=0"]


# The installed console script, as a user runs it. (``python -m hapg`` from the checkout's root
# would import the source tree, which holds no built extension, instead of the installed package.)
HAPG = str(Path(sys.executable).parent / "hapg")


def hapg_cli(*args: str | Path, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [HAPG, *map(str, args)],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=300,
    )


def _default_sigint() -> None:
    """In the child, before it runs: Ctrl-C as a terminal gives it. A shell without job control
    starts background commands with SIGINT ignored, and Python then installs no handler, so
    a CI runner launched that way would otherwise see these tests hang."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def assert_one_line_error(result: subprocess.CompletedProcess[str], *needles: str) -> None:
    assert result.returncode == 1, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("hapg: error: "), result.stderr
    for needle in needles:
        assert needle in lines[0]


def test_console_script_is_installed():
    assert Path(HAPG).exists()


def test_train_then_evaluate(tmp_path):
    run = tmp_path / "run"
    result = hapg_cli("train", "--total-steps", "3000", "--out", run, *QUICK)
    assert result.returncode == 0, result.stderr
    assert "rollout/" in result.stdout and "done after" in result.stdout
    for name in ("config.json", "progress.csv", "checkpoint.npz", "learning_curve.png"):
        assert (run / name).exists()
    result = hapg_cli("evaluate", run, "--episodes", "2")
    assert result.returncode == 0, result.stderr
    assert "mean return" in result.stdout
    assert_one_line_error(hapg_cli("evaluate", run, "--seed", "-1"), "seed")


def test_default_run_folder_and_refusal_to_overwrite(tmp_path):
    first = hapg_cli("train", "--total-steps", "1000", *QUICK, cwd=tmp_path)
    assert first.returncode == 0, first.stderr
    assert (tmp_path / "runs" / "CartPole-hapg-seed0" / "checkpoint.npz").exists()
    again = hapg_cli("train", "--total-steps", "1000", *QUICK, cwd=tmp_path)
    assert_one_line_error(again, "already holds a run", "--resume")
    # HAPG with the restart option is another method, in another folder (as compare files it).
    restarts = hapg_cli(
        "train", "--total-steps", "1000", *QUICK, "--set", "restart_noise=0.5", cwd=tmp_path
    )
    assert restarts.returncode == 0, restarts.stderr
    assert (tmp_path / "runs" / "CartPole-hapg-restart0.5-seed0" / "checkpoint.npz").exists()


def test_resume_continues_bit_for_bit(tmp_path):
    args = ["--algo", "reinforce", "--set", "batch_size=500", "--no-progress", "--workers", "0"]
    assert (
        hapg_cli("train", "--total-steps", "4000", "--out", tmp_path / "a", *args).returncode == 0
    )
    assert (
        hapg_cli("train", "--total-steps", "2000", "--out", tmp_path / "b", *args).returncode == 0
    )
    result = hapg_cli("train", "--resume", tmp_path / "b", "--total-steps", "4000", "--no-progress")
    assert result.returncode == 0, result.stderr
    a, meta_a = load_checkpoint(tmp_path / "a")
    b, meta_b = load_checkpoint(tmp_path / "b")
    assert (a["theta"] == b["theta"]).all()
    assert meta_a["num_timesteps"] == meta_b["num_timesteps"]

    def rows(run):  # progress.csv without its wall-clock columns
        with (run / "progress.csv").open() as f:
            return [{k: v for k, v in r.items() if not k.startswith("time/") or k in
                     ("time/iterations", "time/system_probes")} for r in csv.DictReader(f)]  # fmt: skip

    assert rows(tmp_path / "a") == rows(tmp_path / "b")


def test_resume_refuses_new_settings(tmp_path):
    assert (
        hapg_cli("train", "--total-steps", "500", "--out", tmp_path / "r", *QUICK).returncode == 0
    )
    assert_one_line_error(hapg_cli("train", "--resume", tmp_path / "r", "--seed", "2"), "--seed")


@pytest.mark.parametrize(
    ("args", "needles"),
    [
        (["--env", "NoSuchEnv-v9"], ["NoSuchEnv-v9"]),
        (["--set", "lr=fast"], ["lr", "float"]),
        (["--set", "lr=-1"], ["lr"]),
        (["--set", "colour=blue"], ["colour", "unknown"]),
        (["--preset", "paper", "--env", "CartPole-v1"], ["preset"]),
        (["--total-steps", "0"], ["total_steps"]),
    ],
)
def test_bad_input_gives_one_line(tmp_path, args, needles):
    assert_one_line_error(hapg_cli("train", "--out", tmp_path / "x", *args, *QUICK), *needles)


def test_unwritable_folder_gives_one_line(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    assert_one_line_error(hapg_cli("train", "--out", blocker / "run", *QUICK), "a-file")


def test_video_of_an_env_that_cannot_render_gives_one_line(tmp_path):
    assert (
        hapg_cli("train", "--total-steps", "500", "--out", tmp_path / "r", *QUICK).returncode == 0
    )
    # Without moviepy the error says so; with it, that the cart-pole has no rgb_array mode.
    assert_one_line_error(hapg_cli("evaluate", tmp_path / "r", "--video"), "video")


def test_evaluate_missing_run_gives_one_line(tmp_path):
    assert_one_line_error(hapg_cli("evaluate", tmp_path / "nothing"), "no checkpoint")


def test_bad_flag_is_a_usage_error():
    result = hapg_cli("train", "--algo", "ppo")
    assert result.returncode == 2 and "invalid choice" in result.stderr
    assert "Traceback" not in result.stderr


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_ctrl_c_or_sigterm_saves_a_checkpoint_and_exits_cleanly(tmp_path, signum):
    run = tmp_path / "run"
    proc = subprocess.Popen(
        [HAPG, "train", "--total-steps", "100000000", "--out", str(run),
         "--no-progress", "--workers", "2"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=_default_sigint,
    )  # fmt: skip
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        progress = run / "progress.csv"
        if progress.exists() and len(progress.read_text().splitlines()) > 3:
            break
        time.sleep(0.1)
    os.kill(proc.pid, signum)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    assert "interrupted" in stderr and "Traceback" not in stderr
    _, meta = load_checkpoint(run)
    with (run / "progress.csv").open() as f:
        assert meta["csv_rows"] == meta["iteration"] == len(list(csv.DictReader(f)))
    result = hapg_cli("train", "--resume", run, "--total-steps", str(meta["num_timesteps"] + 2000),
                      "--no-progress")  # fmt: skip
    assert result.returncode == 0, result.stderr


def test_compare_then_plot_gives_figures_and_tables(tmp_path):
    study = tmp_path / "study"
    args = ["compare", "--envs", "CartPole", "--seeds", "2", "--total-steps", "1500",
            "--out", study, "--set", "m0=500", "--set", "m=150", "--set", "batch_size=500",
            "--diagnostics", "2", "--set", "diagnostics_probes=500"]  # fmt: skip
    result = hapg_cli(*args)
    assert result.returncode == 0, result.stderr
    assert "[4/4]" in result.stdout and "hapg plot" in result.stdout
    again = hapg_cli(*args)
    assert again.stdout.count("already finished") == 4, again.stdout
    plotted = hapg_cli("plot", study)
    assert plotted.returncode == 0, plotted.stderr
    for name in ("figure-CartPole.png", "figure-all.png", "diagnostics-CartPole.png"):
        assert (study / "report" / name).stat().st_size > 0
    table = (study / "report" / "results.md").read_text()
    assert "| hapg | 2 (0, 1) |" in table and "| reinforce | 2 (0, 1) |" in table


def test_compare_and_plot_errors_are_one_line(tmp_path):
    assert_one_line_error(
        hapg_cli("compare", "--envs", "NoSuchEnv-v9", "--seeds", "1", "--out", tmp_path / "s"),
        "NoSuchEnv-v9",
    )
    assert_one_line_error(
        hapg_cli("compare", "--envs", "CartPole", "--seeds", "0", "--out", tmp_path / "s"),
        "--seeds",
    )
    assert_one_line_error(hapg_cli("plot", tmp_path), str(tmp_path))


def test_a_ctrl_c_with_an_idle_pool_worker_keeps_the_running_jobs_checkpoint(tmp_path):
    """Ctrl-C in a terminal reaches every process of the group. Two jobs on two processes,
    one of them already stopped (so its worker is idle at once): the idle worker used to die
    on the interrupt with a traceback, the pool then counted as broken and killed the busy
    worker before it saved. Now the idle one ignores it and the busy one saves."""
    study = tmp_path / "study"
    args = [HAPG, "compare", "--envs", "CartPole", "--algos", "hapg", "--seeds", "2",
            "--total-steps", "100000000", "--out", str(study),
            *EVERY_CHECKPOINT, "--jobs", "2"]  # fmt: skip
    stopped = study / "CartPole-hapg-seed1" / "stopped.json"
    stopped.parent.mkdir(parents=True)
    stopped.write_text(json.dumps({"error": "made up for the test", "num_timesteps": 1}))

    def own_group() -> None:
        _default_sigint()
        os.setpgrp()

    proc = subprocess.Popen(
        args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=own_group
    )
    run = study / "CartPole-hapg-seed0"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not (run / "checkpoint.npz").exists():
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGINT)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr, stderr
    _, meta = load_checkpoint(run)
    with (run / "progress.csv").open() as f:
        # Saved at the interrupt: a job killed instead keeps its periodic checkpoint, behind
        # the rows it logged after it.
        assert meta["csv_rows"] == meta["iteration"] == len(list(csv.DictReader(f)))


def _terminate_and_check_stopped(
    proc: subprocess.Popen[str], study: Path, runs: list[Path], timeout: float
) -> None:
    """SIGTERM to a running `hapg compare`; then check that it exits as interrupted, that its
    running jobs (``runs``) saved a checkpoint at the interrupt and stopped, and that no
    waiting job started."""
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=timeout)
    assert proc.returncode == 130, stderr
    assert "interrupted" in stderr and "Traceback" not in stderr
    sizes = [(r / "progress.csv").stat().st_size for r in runs]
    time.sleep(2)
    assert [(r / "progress.csv").stat().st_size for r in runs] == sizes  # nothing still running
    started = sorted(p for p in study.iterdir() if p.name.startswith("CartPole"))
    assert started == sorted(runs)  # the waiting jobs never started
    for run in runs:
        _, meta = load_checkpoint(run)
        with (run / "progress.csv").open() as f:
            assert meta["csv_rows"] == meta["iteration"] == len(list(csv.DictReader(f)))


def test_a_killed_compare_stops_its_jobs_and_keeps_their_checkpoints(tmp_path):
    """SIGTERM to `hapg compare` alone: the running jobs save checkpoints and stop (none is
    left running), and the jobs still waiting never start. Four jobs on two processes: the
    pool used to move the waiting two into its call queue, and its workers ran them after the
    interrupt."""
    study = tmp_path / "study"
    args = [HAPG, "compare", "--envs", "CartPole", "--algos", "hapg", "--seeds", "4",
            "--total-steps", "100000000", "--out", str(study),
            *EVERY_CHECKPOINT, "--jobs", "2"]  # fmt: skip
    proc = subprocess.Popen(
        args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=_default_sigint
    )
    runs = [study / "CartPole-hapg-seed0", study / "CartPole-hapg-seed1"]
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not all((r / "checkpoint.npz").exists() for r in runs):
        time.sleep(0.2)
    _terminate_and_check_stopped(proc, study, runs, timeout=60)


def test_a_killed_compare_on_ray_stops_its_jobs_and_keeps_their_checkpoints(tmp_path):
    """The same with the Ray backend, on a Ray instance the command starts: the running jobs
    save their checkpoints at the interrupt (before the instance is shut down under them), and
    the waiting ones never start."""
    pytest.importorskip("ray", reason="the Ray backend needs the 'ray' extra")
    study = tmp_path / "study"
    args = [HAPG, "compare", "--envs", "CartPole", "--algos", "hapg", "--seeds", "4",
            "--total-steps", "100000000", "--out", str(study),
            *EVERY_CHECKPOINT, "--backend", "ray",
            "--jobs", "2"]  # fmt: skip
    proc = subprocess.Popen(
        args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
        preexec_fn=_default_sigint,
    )  # fmt: skip
    deadline = time.monotonic() + 180
    runs: list[Path] = []
    while time.monotonic() < deadline and len(runs) < 2:
        runs = sorted(r.parent for r in study.glob("CartPole-*/checkpoint.npz"))
        time.sleep(0.2)
    assert len(runs) == 2, "two jobs should have started on the instance's two CPUs"
    _terminate_and_check_stopped(proc, study, runs, timeout=120)
