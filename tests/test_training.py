"""The algorithms end to end: presets, learning, save/load, resume bit for bit, failures."""

from __future__ import annotations

import csv
import importlib.util
import json
import signal
import struct
from pathlib import Path

import numpy as np
import pytest
from envs_for_tests import NAN_ENV_ID, NanAfterEnv, NanObsAfterEnv

import hapg
from hapg.baselines import LinearFeatureBaseline
from hapg.batch import Batch
from hapg.checkpoint import load_checkpoint
from hapg.presets import DEFAULT_CHANGES, TABLE_1
from hapg.sampling import Sampler

TIME_COLUMNS = {
    "time/fps",
    "time/time_elapsed",
    "time/sample_seconds",
    "time/env_seconds",
}  # wall-clock values; everything else is exact


def _rows(run_dir: Path) -> list[dict[str, str]]:
    with (run_dir / "progress.csv").open() as f:
        return [
            {k: v for k, v in row.items() if k not in TIME_COLUMNS} for row in csv.DictReader(f)
        ]


def _small(algo: type[hapg.algos.Algorithm], run_dir: Path | None, **kw) -> hapg.algos.Algorithm:
    settings = dict(
        seed=3, verbose=0, workers=0, run_dir=run_dir, baseline="linear", checkpoint_every=2,
        checkpoint_min_seconds=0.0,
    )  # fmt: skip
    settings.update(kw)
    if algo is hapg.HAPG:
        settings.setdefault("m0", 600)
        settings.setdefault("m", 150)
        settings.setdefault("epoch_length", 3)
    else:
        settings.setdefault("batch_size", 400)
    return algo("CartPole", **settings)


def test_presets_are_table_1():
    for name, task in TABLE_1.items():
        h = hapg.HAPG(name, preset="paper", verbose=0).config
        r = hapg.REINFORCE(name, preset="paper", verbose=0).config
        assert (h.horizon, h.hidden_sizes, h.total_steps) == (
            task.horizon,
            task.hidden_sizes,
            task.total_steps,
        )
        assert (h.lr, h.m0, h.m, h.epoch_length) == (
            task.hapg_lr,
            task.hapg_m0,
            task.hapg_m,
            task.hapg_p,
        )
        assert (r.lr, r.batch_size, r.baseline) == (
            task.reinforce_lr,
            task.reinforce_batch,
            task.baseline,
        )
        assert not h.center_adv and r.center_adv
    assert hapg.HAPG("CartPole", preset="paper", verbose=0).config.baseline == "none"


def test_default_preset_is_table_1_with_the_listed_changes():
    for name in TABLE_1:
        for algo in (hapg.HAPG, hapg.REINFORCE):
            paper = algo(name, preset="paper", verbose=0).config.to_dict()
            default = algo(name, verbose=0).config.to_dict()
            changed = {k for k in paper if paper[k] != default[k]}
            assert changed == set(DEFAULT_CHANGES.get(name, {}))


def test_both_algorithms_start_from_the_same_policy():
    a = hapg.HAPG("Walker2d-v5", seed=4, verbose=0)
    b = hapg.REINFORCE("Walker2d-v5", seed=4, verbose=0)
    np.testing.assert_array_equal(a.policy.get_params(), b.policy.get_params())
    assert not np.array_equal(
        a.policy.get_params(), hapg.HAPG("Walker2d-v5", seed=5, verbose=0).policy.get_params()
    )


def test_bad_settings_are_named():
    with pytest.raises(ValueError, match="lr"):
        hapg.HAPG("CartPole", lr=-1.0)
    with pytest.raises(ValueError, match="unknown settings"):
        hapg.HAPG("CartPole", learning_rate=0.1)
    with pytest.raises(ValueError, match="preset"):
        hapg.HAPG("CartPole-v1", preset="paper")
    with pytest.raises(ValueError, match="NoSuchEnv"):
        hapg.HAPG("NoSuchEnv-v3")


@pytest.mark.parametrize(
    ("algo", "settings"),
    [(hapg.HAPG, {}), (hapg.HAPG, {"restart_noise": 0.5}), (hapg.REINFORCE, {})],
    ids=["hapg", "hapg-restarts", "reinforce"],
)
def test_resume_matches_an_uninterrupted_run_bit_for_bit(tmp_path, algo, settings):
    straight = _small(algo, tmp_path / "straight", **settings).learn(4000)
    _small(algo, tmp_path / "split", **settings).learn(1500)
    resumed = hapg.load(tmp_path / "split")
    resumed.verbose = 0
    resumed.learn(4000)
    np.testing.assert_array_equal(straight.policy.get_params(), resumed.policy.get_params())
    assert straight.num_timesteps == resumed.num_timesteps
    assert _rows(tmp_path / "straight") == _rows(tmp_path / "split")
    a, _ = load_checkpoint(tmp_path / "straight")
    b, _ = load_checkpoint(tmp_path / "split")
    assert a.keys() == b.keys()
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])


def test_two_workers_resume_bit_for_bit(tmp_path):
    straight = _small(hapg.HAPG, tmp_path / "a", workers=2).learn(3000)
    _small(hapg.HAPG, tmp_path / "b", workers=2).learn(1000)
    resumed = hapg.load(tmp_path / "b")
    resumed.verbose = 0
    resumed.learn(3000)
    np.testing.assert_array_equal(straight.policy.get_params(), resumed.policy.get_params())
    assert _rows(tmp_path / "a") == _rows(tmp_path / "b")


@pytest.mark.parametrize("algo", [hapg.HAPG, hapg.REINFORCE], ids=["hapg", "reinforce"])
def test_fitting_the_baseline_while_sampling_changes_no_bit(tmp_path, monkeypatch, algo):
    deferred = _small(algo, tmp_path / "deferred", workers=2).learn(3000)
    monkeypatch.setattr(LinearFeatureBaseline, "defer_fit", LinearFeatureBaseline.fit)
    eager = _small(algo, tmp_path / "eager", workers=2).learn(3000)
    np.testing.assert_array_equal(deferred.policy.get_params(), eager.policy.get_params())
    assert _rows(tmp_path / "deferred") == _rows(tmp_path / "eager")


def _parts_coming_back(order: str):
    """Sampler.collect as if the parts came back in ``order``: "together" (none early),
    "in order" (all but the last early, first to last) or "reversed"."""
    original = Sampler.collect

    def collect(self, on_early_part=None):
        parts = original(self)
        if on_early_part is not None and order != "together":
            indices = list(range(len(parts)))
            for i in (indices if order == "in order" else indices[::-1])[:-1]:
                on_early_part(i, parts[i])
        return parts

    return collect


@pytest.mark.parametrize(
    ("algo", "settings"),
    [(hapg.HAPG, {}), (hapg.HAPG, {"center_adv": True}), (hapg.REINFORCE, {})],
    ids=["hapg", "hapg-centred", "reinforce"],
)
def test_which_worker_comes_back_first_changes_no_bit(tmp_path, monkeypatch, algo, settings):
    # Parts that come back early are weighed and summed at once, the rest after the last:
    # the sums are added in worker order either way.
    runs = {}
    for order in ("together", "in order", "reversed"):
        monkeypatch.setattr(Sampler, "collect", _parts_coming_back(order))
        runs[order] = _small(algo, tmp_path / order, workers=3, **settings).learn(3000)
    monkeypatch.undo()
    runs["as they come"] = _small(algo, tmp_path / "timed", workers=3, **settings).learn(3000)
    theta = runs["together"].policy.get_params()
    for order, run in runs.items():
        np.testing.assert_array_equal(run.policy.get_params(), theta, err_msg=order)
    for order in ("in order", "reversed"):
        assert _rows(tmp_path / order) == _rows(tmp_path / "together")


def test_a_batch_is_weighed_as_its_parts_end_to_end():
    # REINFORCE centres the weights over the whole batch and takes its gradient on the whole
    # batch, so its bits are those of weighing the batch at once if this holds.
    algo = _small(hapg.REINFORCE, None, workers=3)
    with Sampler(algo.config.env, algo.policy, horizon=200, seed=5, workers=3) as sampler:
        theta = algo.policy.get_params()
        first = sampler.sample_parts(900, theta)
        algo.baseline.fit(
            Batch.concatenate(first), np.linspace(-3.0, 7.0, sum(p.n_steps for p in first))
        )
        parts = sampler.sample_parts(900, theta)
    batch = Batch.concatenate(parts)
    whole = algo._weigh_part(batch)
    weighed = [algo._weigh_part(part) for part in parts]
    for field in ("weights", "returns", "baseline"):
        np.testing.assert_array_equal(
            getattr(whole, field), np.concatenate([getattr(w, field) for w in weighed])
        )
    assert np.any(whole.weights != whole.returns)  # the baseline took part


def test_an_interrupt_after_the_deferred_fit_keeps_the_iteration_out(tmp_path, monkeypatch):
    # A Ctrl-C late in an iteration (here in its diagnostics), after the baseline was handed
    # the iteration's batch, must leave the baseline of the last complete iteration.
    straight = _small(hapg.HAPG, tmp_path / "straight", diagnostics_every=1).learn(3000)
    record = hapg.HAPG._record_diagnostics

    def interrupted(self, sampler, logger):
        if self.iteration == 3:
            raise KeyboardInterrupt
        return record(self, sampler, logger)

    monkeypatch.setattr(hapg.HAPG, "_record_diagnostics", interrupted)
    with pytest.raises(KeyboardInterrupt):
        _small(hapg.HAPG, tmp_path / "split", diagnostics_every=1).learn(3000)
    monkeypatch.setattr(hapg.HAPG, "_record_diagnostics", record)
    resumed = hapg.load(tmp_path / "split")
    resumed.verbose = 0
    resumed.learn(3000)
    np.testing.assert_array_equal(straight.policy.get_params(), resumed.policy.get_params())
    assert _rows(tmp_path / "straight") == _rows(tmp_path / "split")


def _masked_crc32c(data: bytes) -> int:
    """TFRecord's masked CRC-32C, bit by bit from its definition (reflected polynomial
    0x82F63B78, TensorFlow's mask): a check independent of the core's table-driven one."""
    crc = 0xFFFFFFFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ (0x82F63B78 if crc & 1 else 0)
    crc ^= 0xFFFFFFFF
    return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def _tensorboard_scalars(folder: Path) -> dict[str, list[tuple[int, float]]]:
    """Every scalar in the TFRecord event files under ``folder``: tag -> [(step, value)].
    Each record's two CRCs are checked, and each file must start with the version event."""
    from tensorboardX.proto.event_pb2 import Event

    scalars: dict[str, list[tuple[int, float]]] = {}
    for path in sorted(folder.glob("events.out.tfevents.*")):
        data, i, first = path.read_bytes(), 0, True
        while i < len(data):  # records: u64 length, u32 crc, payload, u32 crc
            header, (length,) = data[i : i + 8], struct.unpack("<Q", data[i : i + 8])
            payload = data[i + 12 : i + 12 + length]
            assert struct.unpack("<I", data[i + 8 : i + 12])[0] == _masked_crc32c(header)
            assert struct.unpack("<I", data[i + 12 + length : i + 16 + length])[0] == (
                _masked_crc32c(payload)
            )
            event = Event.FromString(payload)
            assert (event.file_version == "brain.Event:2") == first, path
            first = False
            i += 12 + length + 4
            for value in event.summary.value:
                scalars.setdefault(value.tag, []).append((event.step, value.simple_value))
    return scalars


def test_tensorboard_gets_every_iteration(tmp_path):
    # The events are queued by each dump and written while the sampler waits, or at the end.
    pytest.importorskip("tensorboardX")
    _small(hapg.HAPG, tmp_path / "run", workers=2).learn(2500)
    with (tmp_path / "run" / "progress.csv").open() as f:
        rows = list(csv.DictReader(f))
    scalars = _tensorboard_scalars(tmp_path / "run" / "tensorboard")
    for key in ("rollout/ep_rew_mean", "train/grad_norm"):
        expected = [(int(r["time/system_probes"]), np.float32(r[key])) for r in rows]
        assert [(step, np.float32(value)) for step, value in scalars[key]] == expected


@pytest.mark.parametrize(
    ("wall_time", "step", "scalars"),
    [
        (1766645000.25, 0, {"a": 1.0}),  # step 0: left out, as proto3 does
        (1.0, 1, {"rollout/ep_rew_mean": 0.0, "train/grad_norm": -2.5}),  # 0.0: kept (a oneof)
        (0.0, 2**40 + 3, {"big": 1e40, "small": -1e40, "tiny": 1e-50, "int": 7}),
        (3.5, 300, {f"k{i}/" + "é" * (i % 3): i * 0.37 for i in range(200)}),  # long lengths
        (2.0, 200, {"t" * 130: 1.0}),  # varints of 128-255: two bytes
    ],
)
def test_tensorboard_events_have_the_bytes_of_the_protocol_buffers(wall_time, step, scalars):
    # hapg encodes its events itself; tensorboardX's classes are the reference.
    pytest.importorskip("tensorboardX")
    from tensorboardX.proto.event_pb2 import Event
    from tensorboardX.proto.summary_pb2 import Summary

    from hapg.logger import _event

    values = [Summary.Value(tag=k, simple_value=float(v)) for k, v in scalars.items()]
    expected = Event(wall_time=wall_time, step=step, summary=Summary(value=values))
    assert _event(wall_time, step, scalars=scalars) == expected.SerializeToString()
    version = Event(wall_time=wall_time, file_version="brain.Event:2").SerializeToString()
    assert _event(wall_time, 0, file_version="brain.Event:2") == version


def test_the_tensorboard_writer_needs_no_protocol_buffer_library(tmp_path):
    """hapg writes its event files without tensorboardX, TensorBoard or protobuf (and so
    without the PyTorch that tensorboardX imports where it is installed)."""
    import subprocess
    import sys

    script = (
        "import sys, pathlib\n"
        "from hapg.logger import _tensorboard_writer\n"
        f"w = _tensorboard_writer(pathlib.Path({str(tmp_path)!r}))\n"
        "w.add_scalars(3, {'a': 1.0}); w.close()\n"
        "loaded = [m for m in ('tensorboardX', 'tensorboard', 'google.protobuf', 'torch')\n"
        "          if m in sys.modules]\n"
        "assert not loaded, loaded\n"
    )
    ran = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, cwd=tmp_path
    )
    assert ran.returncode == 0, ran.stderr
    if importlib.util.find_spec("tensorboardX") is not None:
        assert _tensorboard_scalars(tmp_path / "tensorboard") == {"a": [(3, 1.0)]}


@pytest.mark.parametrize("workers", [0, 2])
def test_interrupt_keeps_the_last_complete_iteration(tmp_path, workers):
    # With workers, the next iteration's batch is out when the callback runs: the checkpoint
    # must not count its sampler call.
    def stop_at_five(algo):
        if algo.iteration == 5:
            raise KeyboardInterrupt

    run = _small(hapg.HAPG, tmp_path / "run", checkpoint_every=100, workers=workers)
    with pytest.raises(KeyboardInterrupt):
        run.learn(10_000, callback=stop_at_five)
    _, meta = load_checkpoint(tmp_path / "run")
    assert meta["iteration"] == 5  # saved on Ctrl-C although no periodic checkpoint was due
    assert len(_rows(tmp_path / "run")) == 5
    resumed = hapg.load(tmp_path / "run")
    resumed.verbose = 0
    resumed.learn(6000)
    straight = _small(hapg.HAPG, tmp_path / "straight", workers=workers).learn(6000)
    np.testing.assert_array_equal(straight.policy.get_params(), resumed.policy.get_params())


def test_a_fresh_run_in_a_folder_with_an_old_log_starts_the_log_afresh(tmp_path):
    # A study job killed after it logged but before its first checkpoint is started again
    # from scratch in the same folder: its progress.csv must hold one header and its own rows,
    # as a run in an empty folder writes them (a second header made the file unreadable).
    _small(hapg.REINFORCE, tmp_path / "run", checkpoint_every=100).learn(2000)
    for name in ("checkpoint.npz", "checkpoint-previous.npz"):
        (tmp_path / "run" / name).unlink(missing_ok=True)
    _small(hapg.REINFORCE, tmp_path / "run", checkpoint_every=100).learn(1200)
    _small(hapg.REINFORCE, tmp_path / "straight", checkpoint_every=100).learn(1200)
    assert _rows(tmp_path / "run") == _rows(tmp_path / "straight")
    header = (tmp_path / "run" / "progress.csv").read_text().splitlines()[0]
    assert (tmp_path / "run" / "progress.csv").read_text().count(header) == 1


def test_any_error_keeps_the_last_finished_iteration_and_the_run_resumes(tmp_path):
    # Not only Ctrl-C and a non-finite number: a worker that dies, a bug, a full disk. The
    # checkpoint is of the last finished iteration, and resuming it gives the straight run.
    run = _small(hapg.REINFORCE, tmp_path / "run", checkpoint_every=100)
    iteration = run._iteration

    def fails_at_three(sampler, logger):
        if run.iteration == 3:
            raise RuntimeError("a bug")
        return iteration(sampler, logger)

    run._iteration = fails_at_three  # type: ignore[method-assign]
    with pytest.raises(RuntimeError, match="a bug"):
        run.learn(4000)
    _, meta = load_checkpoint(tmp_path / "run")
    assert meta["iteration"] == 3 and meta["csv_rows"] == 3
    resumed = hapg.load(tmp_path / "run")
    resumed.verbose = 0
    resumed.learn(4000)
    straight = _small(hapg.REINFORCE, tmp_path / "straight", checkpoint_every=100).learn(4000)
    np.testing.assert_array_equal(straight.policy.get_params(), resumed.policy.get_params())
    assert _rows(tmp_path / "run") == _rows(tmp_path / "straight")


def test_a_stop_signal_during_a_rollback_is_dropped_and_an_ignored_one_stays_ignored():
    from hapg.algos.base import _signals_deferred

    def stop(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, stop)
    try:
        with _signals_deferred(deliver=False):  # the run is stopping on another error
            signal.raise_signal(signal.SIGTERM)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        with _signals_deferred():
            signal.raise_signal(signal.SIGTERM)
        assert signal.getsignal(signal.SIGTERM) == signal.SIG_IGN
    finally:
        signal.signal(signal.SIGTERM, previous)


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_stop_signal_while_an_iteration_is_written_waits_for_its_end(signum):
    # A SIGTERM (a job scheduler's, or hapg compare's) is held as Ctrl-C is, and delivered to
    # the handler that was set before once the block has run to its end.
    from hapg.algos.base import _signals_deferred

    class Stopped(Exception):
        pass

    def stop(signum, frame):
        raise Stopped

    previous = signal.signal(signum, stop)
    ended = False
    try:
        with pytest.raises(Stopped):
            with _signals_deferred():
                signal.raise_signal(signum)
                ended = True
        assert ended
        assert signal.getsignal(signum) is stop
    finally:
        signal.signal(signum, previous)


@pytest.mark.parametrize("min_seconds", [0.0, 3600.0])
def test_checkpoints_that_fall_due_too_soon_after_the_last_are_skipped(tmp_path, min_seconds):
    # checkpoint_every=1: one falls due at every iteration. With an hour between them, none is
    # written during a run of seconds; the run's end writes its last iteration all the same.
    run_dir = tmp_path / "run"
    seen: list[int | None] = []

    def saved_iteration(algo: hapg.algos.Algorithm) -> None:
        path = run_dir / "checkpoint.npz"
        seen.append(load_checkpoint(path)[1]["iteration"] if path.exists() else None)

    run = _small(hapg.REINFORCE, run_dir, checkpoint_every=1, checkpoint_min_seconds=min_seconds)
    run.learn(4 * 400, callback=saved_iteration)
    assert seen == ([1, 2, 3, 4] if min_seconds == 0.0 else [None] * 4)
    assert load_checkpoint(run_dir)[1]["iteration"] == 4


def test_a_checkpoint_is_written_once_the_least_time_since_the_last_has_passed(
    tmp_path, monkeypatch
):
    # A clock that moves 6 s at each iteration's end (in the callback): with 10 s between
    # checkpoints and one due every iteration, iterations 3 and 5 write one; so does the
    # resumed run's first due one 10 s after it starts, not the first of its iterations.
    import hapg.algos.base as base

    now = [0.0]
    monkeypatch.setattr(base.time, "monotonic", lambda: now[0])
    run_dir = tmp_path / "run"
    seen: list[int | None] = []

    def tick(algo: hapg.algos.Algorithm) -> None:
        path = run_dir / "checkpoint.npz"
        seen.append(load_checkpoint(path)[1]["iteration"] if path.exists() else None)
        now[0] += 6.0

    run = _small(hapg.REINFORCE, run_dir, checkpoint_every=1, checkpoint_min_seconds=10.0)
    run.learn(6 * 400, callback=tick)
    assert seen == [None, None, 3, 3, 5, 5]
    assert load_checkpoint(run_dir)[1]["iteration"] == 6  # the end's own
    seen.clear()
    resumed = hapg.load(run_dir)
    resumed.verbose = 0
    resumed.learn(10 * 400, callback=tick)
    assert seen == [6, 6, 9, 9]


@pytest.mark.parametrize("bad", [-1.0, float("nan"), float("inf")])
def test_checkpoint_min_seconds_must_be_a_finite_time(bad):
    with pytest.raises(ValueError, match="checkpoint_min_seconds: expected 0 or more seconds"):
        hapg.REINFORCE("CartPole", verbose=0, checkpoint_min_seconds=bad)


def test_resuming_from_the_previous_checkpoint_keeps_it_as_the_fallback(tmp_path):
    # checkpoint.npz at iteration 8, checkpoint-previous.npz at 4. Resumed from the previous
    # file and stopped at iteration 6, the run must not move the later (or damaged)
    # checkpoint.npz into the fallback's place: the fallback stays the one it resumed from.
    run_dir = tmp_path / "run"
    _small(hapg.REINFORCE, run_dir, checkpoint_every=4).learn(8 * 400)
    previous = run_dir / "checkpoint-previous.npz"
    assert load_checkpoint(previous)[1]["iteration"] == 4
    resumed = hapg.load(previous, run_dir=run_dir)
    resumed.verbose = 0
    resumed.learn(6 * 400)
    assert load_checkpoint(run_dir)[1]["iteration"] == 6
    assert load_checkpoint(previous)[1]["iteration"] == 4


def test_the_log_of_a_resumed_run_is_cut_to_its_checkpoint_and_otherwise_left_alone(tmp_path):
    from hapg.logger import Logger

    path = tmp_path / "progress.csv"
    path.write_text("a,b\n1,2\n3,4\n5,6\n")
    said: list[str] = []
    Logger(tmp_path, verbose=0, keep_rows=5, write=said.append).close()
    assert path.read_text() == "a,b\n1,2\n3,4\n5,6\n"  # nothing to drop: not rewritten
    assert said and "holds 3 rows, but the checkpoint was saved after 5" in said[0]
    Logger(tmp_path, verbose=0, keep_rows=2).close()
    assert path.read_text() == "a,b\n1,2\n3,4\n"
    assert not list(tmp_path.glob("*.tmp"))  # no temp file left


def test_rows_are_written_every_few_seconds_and_when_the_log_closes(tmp_path, monkeypatch):
    # A clock the test moves: rows queue until WRITE_SECONDS have passed since the last write.
    import hapg.logger as logging

    now = [100.0]
    monkeypatch.setattr(logging.time, "monotonic", lambda: now[0])
    log = logging.Logger(tmp_path, verbose=0)
    path = tmp_path / "progress.csv"
    for i in range(3):
        log.record("train/x", i)
        log.dump(i)
    assert path.read_text() == ""  # nothing due yet
    assert log.rows_written == 3  # counted when dumped: what a checkpoint now would count
    now[0] += logging.WRITE_SECONDS
    log.record("train/x", 3)
    log.dump(3)
    assert path.read_text().splitlines() == ["train/x", "0", "1", "2", "3"]
    log.record("train/x", 4)
    log.dump(4)
    assert path.read_text().splitlines()[-1] == "3"  # the clock starts again at each write
    log.close()
    assert path.read_text().splitlines()[-1] == "4"


def test_tensorboard_events_keep_the_time_their_row_was_logged(tmp_path, monkeypatch):
    # Queued for seconds, each event still carries the wall time of its own iteration.
    pytest.importorskip("tensorboardX")
    from tensorboardX.proto.event_pb2 import Event

    import hapg.logger as logging

    wall = [1000.0]
    monkeypatch.setattr(logging.time, "time", lambda: wall[0])
    log = logging.Logger(tmp_path, verbose=0)
    for i in range(3):
        log.record("train/x", float(i))
        log.dump(i + 1)
        wall[0] += 2.5
    log.close()
    (events,) = (tmp_path / "tensorboard").glob("events.out.tfevents.*")
    data, times, i = events.read_bytes(), [], 0
    while i < len(data):
        (length,) = struct.unpack("<Q", data[i : i + 8])
        event = Event.FromString(data[i + 12 : i + 12 + length])
        if event.summary.value:
            times.append((event.step, event.wall_time))
        i += 16 + length
    assert times == [(1, 1000.0), (2, 1002.5), (3, 1005.0)]


def test_progress_csv_holds_every_row_a_checkpoint_counts_when_it_is_saved(tmp_path):
    # A run of a second or two writes no row on the clock: only the checkpoints make the log
    # catch up. A process killed just after a save must leave the rows the checkpoint counts.
    from hapg.algos.base import Algorithm

    run_dir = tmp_path / "run"
    on_disk: list[tuple[int, int]] = []
    save = Algorithm._save

    def save_and_count(self, path, keep_previous):
        save(self, path, keep_previous)
        with (self.run_dir / "progress.csv").open() as f:
            on_disk.append((self._csv_rows, len(list(csv.DictReader(f)))))

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(Algorithm, "_save", save_and_count)
        model = _small(hapg.REINFORCE, tmp_path / "saving", checkpoint_every=100)
        model.learn(3 * 400, callback=lambda m: m.save(tmp_path / "saved.npz"))  # save() too
        _small(hapg.REINFORCE, run_dir, checkpoint_every=1).learn(4 * 400)
    assert on_disk[:3] == [(1, 1), (2, 2), (3, 3)]  # model.save in the callback
    assert on_disk[4:8] == [(1, 1), (2, 2), (3, 3), (4, 4)]  # the run's own checkpoints


def test_a_failed_write_of_progress_csv_keeps_every_checkpoint_true_to_it(tmp_path, monkeypatch):
    # Each iteration's callback saves the model, which writes the queued rows first; every
    # second iteration the run saves its checkpoint too. The disk fills at the third write,
    # the callback's save at iteration 3. The run stops with the OSError, and the checkpoint
    # it saves on the way out must not count the row the file may lack: it cannot be saved,
    # and the run folder keeps iteration 2's.
    import hapg.logger as logging

    writes = [0]
    open_file = logging.Path.open

    class FillsUp:
        def __init__(self, file):
            self.file = file

        def write(self, text):
            writes[0] += 1
            if writes[0] == 3:
                self.file.write(text[: len(text) // 2])  # half of it reached the disk
                raise OSError(28, "No space left on device")
            return self.file.write(text)

        def __getattr__(self, name):
            return getattr(self.file, name)

    def opened(path, *args, **kwargs):
        f = open_file(path, *args, **kwargs)
        return FillsUp(f) if path.name == "progress.csv" and args[:1] == ("a",) else f

    monkeypatch.setattr(logging.Path, "open", opened)
    run_dir, said = tmp_path / "run", []
    model = _small(hapg.REINFORCE, run_dir)  # a checkpoint every 2 iterations
    model._print = said.append
    with pytest.raises(OSError, match="No space left"):
        model.learn(6 * 400, callback=lambda m: m.save(tmp_path / "saved.npz"))
    assert load_checkpoint(run_dir)[1]["iteration"] == 2
    assert load_checkpoint(run_dir)[1]["csv_rows"] == 2
    assert any("could not save the checkpoint" in line for line in said)
    with (run_dir / "progress.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [r["time/iterations"] for r in rows[:2]] == ["1", "2"]  # then half a row


def test_a_self_normalized_batch_whose_weights_are_all_zero_stops_the_run(tmp_path):
    # With the snapshot's log-std at −400, every trajectory has probability 0 there: each
    # log-weight is −∞, and the core refuses to normalize weights that are all 0. That is the
    # run's own numbers: a TrainingError naming the iteration, the log-weight bound's, as
    # without self-normalization (hapg compare then files the run as stopped, not failed).
    def far_snapshot(algo):
        if algo.iteration == 1:  # the next iteration (index 1) corrects against the snapshot
            algo.snapshot[-algo.policy.act_dim :] = -400.0

    for normalized in (True, False):
        run = hapg.SVRPG("CartPole", seed=0, verbose=0, workers=0, m0=300, m=100,
                         is_weights="trajectory", self_normalize=normalized,
                         run_dir=tmp_path / f"run-{normalized}")  # fmt: skip
        with pytest.raises(
            hapg.TrainingError, match=r"iteration 1: an importance log-weight is inf"
        ):
            run.learn(5000, callback=far_snapshot)


def test_a_callback_that_changes_theta_changes_the_next_batch(tmp_path):
    # The next batch is out when the callback runs; if the callback moves θ, the iteration
    # drops it and samples at the new θ, with the same seeds, as a run stopped there, moved
    # by hand and resumed does.
    def halve_at_three(algo):
        if algo.iteration == 3:
            algo.policy.set_params(algo.policy.get_params() * 0.5)

    moved = _small(hapg.REINFORCE, tmp_path / "moved", workers=2)
    moved.learn(4000, callback=halve_at_three)
    by_hand = _small(hapg.REINFORCE, tmp_path / "by_hand", workers=2)
    by_hand.learn(4000, callback=lambda algo: algo.iteration < 3)
    by_hand.policy.set_params(by_hand.policy.get_params() * 0.5)
    by_hand.learn(4000)
    np.testing.assert_array_equal(moved.policy.get_params(), by_hand.policy.get_params())
    assert _rows(tmp_path / "moved") == _rows(tmp_path / "by_hand")


def test_a_run_stopped_by_its_callback_goes_on_as_if_never_stopped(tmp_path):
    straight = _small(hapg.HAPG, tmp_path / "straight", workers=2).learn(6000)
    stopped = _small(hapg.HAPG, tmp_path / "stopped", workers=2)
    stopped.learn(6000, callback=lambda algo: algo.iteration < 4)
    assert stopped.iteration == 4
    stopped.learn(6000)  # the same object, a new sampler
    np.testing.assert_array_equal(straight.policy.get_params(), stopped.policy.get_params())
    assert _rows(tmp_path / "straight") == _rows(tmp_path / "stopped")


NON_FINITE_CASES = {
    # The return turns NaN: found while weighing a part that came back early, or the last one.
    "return": (NanAfterEnv, r"the return is not finite"),
    # The observation turns NaN: the rollout names it before the policy or the baseline can.
    "observation": (
        NanObsAfterEnv,
        r"the env returned an observation that is not finite \(nan in its entry 1, at step 1 "
        r"of an episode\)",
    ),
}


@pytest.mark.parametrize("what", list(NON_FINITE_CASES))
@pytest.mark.parametrize(("workers", "bad_iteration"), [(0, 3), (2, 6)])
def test_a_non_finite_number_stops_with_the_iteration_and_keeps_the_checkpoint(
    tmp_path, monkeypatch, what, workers, bad_iteration
):
    # Each env's rewards (or observations) turn NaN after its 300th step: with 2 workers each
    # steps 50 a batch. The workers cannot make the env from its id (only this process
    # registered it), so they get its class.
    env_class, message = NON_FINITE_CASES[what]
    monkeypatch.setattr(
        hapg.algos.base, "Sampler", lambda env, *args, **kw: Sampler(env_class, *args, **kw)
    )
    run = hapg.REINFORCE(
        NAN_ENV_ID, seed=0, verbose=0, workers=workers, batch_size=100, checkpoint_every=1,
        baseline="linear", run_dir=tmp_path / "run",
    )  # fmt: skip
    with pytest.raises(hapg.TrainingError, match=rf"iteration {bad_iteration}: {message}"):
        run.learn(10_000)
    _, meta = load_checkpoint(tmp_path / "run")
    assert meta["iteration"] == bad_iteration
    assert meta["num_timesteps"] == 100 * bad_iteration
    assert meta["sampler_calls"] == {"0": bad_iteration}


DIAGNOSTICS_NON_FINITE = {
    "return": r"the return of a diagnostics batch is not finite",
    "observation": (
        r"in a diagnostics batch, the env returned an observation that is not finite \(nan in "
        r"its entry 1, at step 1 of an episode\)"
    ),
}


@pytest.mark.parametrize("what", list(NON_FINITE_CASES))
def test_a_non_finite_number_in_a_diagnostics_batch_stops_as_in_training(
    tmp_path, monkeypatch, what
):
    # With workers=0 one env steps both streams: iteration 0 samples 100 probes and its
    # diagnostics 100 more, iteration 1's batch takes the env to its 300th step, and its
    # diagnostics batch turns NaN. The run stops there as it does in training, with the
    # iteration named and the checkpoint of iteration 1 kept.
    env_class, _ = NON_FINITE_CASES[what]
    monkeypatch.setattr(
        hapg.algos.base, "Sampler", lambda env, *args, **kw: Sampler(env_class, *args, **kw)
    )
    run = hapg.REINFORCE(
        NAN_ENV_ID, seed=0, verbose=0, workers=0, batch_size=100, checkpoint_every=1,
        baseline="linear", diagnostics_every=1, diagnostics_probes=100, run_dir=tmp_path / "run",
    )  # fmt: skip
    with pytest.raises(hapg.TrainingError, match=rf"iteration 1: {DIAGNOSTICS_NON_FINITE[what]}"):
        run.learn(10_000)
    _, meta = load_checkpoint(tmp_path / "run")
    assert meta["iteration"] == 1
    assert len(_rows(tmp_path / "run")) == 1


@pytest.mark.parametrize("what", ["hessian correction", "gradient estimate", "parameter vector θ"])
def test_a_non_finite_estimate_or_step_stops_with_the_iteration(tmp_path, what):
    # The guide promises a TrainingError when a gradient, a correction or θ stops being
    # finite, not only a return or an observation. Each is made NaN here at iteration 1 (the
    # first corrected one) by wrapping the piece that computes it.
    run = _small(hapg.HAPG, tmp_path / "run", checkpoint_every=1)
    nan = np.full(run.policy.num_params, np.nan)
    if what == "hessian correction":
        correct = run._hessian_correction
        run._hessian_correction = lambda *a: (correct(*a)[0], nan)  # type: ignore[method-assign]
    elif what == "gradient estimate":
        fresh = run._fresh_gradient

        def nan_at_one(*args):
            weighed, estimate = fresh(*args)
            return weighed, nan if run.iteration == 1 else estimate

        run._fresh_gradient = nan_at_one  # type: ignore[method-assign]
        run.config.epoch_length = 1  # every iteration fresh, so that iteration 1 is one
    else:
        rule = run.step_rule
        step = rule.step
        rule.step = lambda d, lr: step(d, lr) + (np.inf if run.iteration == 1 else 0.0)  # type: ignore[method-assign]
    with pytest.raises(hapg.TrainingError, match=rf"iteration 1: the {what} is not finite"):
        run.learn(10_000)
    _, meta = load_checkpoint(tmp_path / "run")
    assert meta["iteration"] == 1


def test_learns_on_the_continuous_cartpole():
    """REINFORCE with Table 1's CartPole settings reaches a high return on a small budget.

    Not a statistical claim about the algorithm: a fixed seed, checked against a wide margin
    (the random policy scores about 300, a balanced pole 1000).
    """
    run = hapg.REINFORCE("CartPole", seed=0, verbose=0, workers=0)
    start, _ = run.evaluate(5)
    run.learn(150_000)
    end, _ = run.evaluate(5)
    assert end > start + 300


def test_save_load_and_evaluate(tmp_path):
    run = _small(hapg.REINFORCE, None).learn(800)
    run.save(tmp_path / "model.npz")
    loaded = hapg.load(tmp_path / "model.npz")
    assert isinstance(loaded, hapg.REINFORCE) and loaded.run_dir is None
    np.testing.assert_array_equal(run.policy.get_params(), loaded.policy.get_params())
    np.testing.assert_array_equal(run.step_rule.m, loaded.step_rule.m)
    assert loaded.evaluate(3, seed=1) == run.evaluate(3, seed=1)
    with pytest.raises(ValueError, match="episodes"):
        run.evaluate(0)
    (tmp_path / "junk.npz").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a hapg checkpoint"):
        hapg.load(tmp_path / "junk.npz")
    # stable-baselines3's spelling, Method.load(path): the same model, or a clear refusal of
    # another method's checkpoint.
    again = hapg.REINFORCE.load(tmp_path / "model.npz")
    assert type(again) is hapg.REINFORCE
    assert again.policy.get_params().tobytes() == loaded.policy.get_params().tobytes()
    assert isinstance(hapg.VarianceReduced.load(tmp_path / "model.npz"), hapg.REINFORCE)
    with pytest.raises(ValueError, match=r"model.npz: a checkpoint of reinforce, not of hapg"):
        hapg.HAPG.load(tmp_path / "model.npz")


def test_run_folder_contents(tmp_path):
    _small(hapg.HAPG, tmp_path / "run").learn(2000)
    record = json.loads((tmp_path / "run" / "config.json").read_text())
    assert record["config"]["algo"] == "hapg" and record["config"]["m"] == 150
    assert set(record["versions"]) >= {"hapg", "numpy", "gymnasium", "mujoco"}
    assert "git_commit" in record
    rows = _rows(tmp_path / "run")
    assert {"rollout/ep_rew_mean", "rollout/ep_len_mean", "time/system_probes",
            "train/grad_norm", "train/step_length"} <= set(rows[0])  # fmt: skip
    probes = [int(r["time/system_probes"]) for r in rows]
    assert probes == sorted(probes) and probes[-1] >= 2000
    assert (tmp_path / "run" / "learning_curve.png").read_bytes()[:4] == b"\x89PNG"


def test_discrete_env_trains():
    run = hapg.HAPG("CartPole-v1", seed=0, verbose=0, workers=0, m0=500, m=100, hidden_sizes=(8,))
    assert isinstance(run.policy, hapg.CategoricalMLPPolicy)
    run.learn(2000)
    assert run.num_timesteps >= 2000


def test_hapg_steps_are_normalized_and_epochs_restart():
    # θ_{t+1} = θ_t + η d_t/‖d_t‖ (Algorithm 1): each step has length η and points along the
    # estimate it was taken with (ascent); a large batch starts every epoch of p = 3 iterations.
    run = _small(hapg.HAPG, None, lr=0.07)
    steps, estimates, fresh, sizes = [], [], [], []

    def record(algo):
        theta = algo.policy.get_params()
        steps.append(theta - algo.theta_prev)
        sizes.append(np.abs(theta) + np.abs(algo.theta_prev))
        estimates.append(algo.estimate.copy())
        fresh.append(algo.last_log["train/epoch_start"])

    run.learn(3000, callback=record)
    eps = np.finfo(float).eps
    n = len(steps[0])
    # The step read back as θ_{t+1} − θ_t carries the rounding of θ_t + s and of the
    # subtraction, at most ε(|θ_t| + |θ_{t+1}|) a coordinate; η d/‖d‖ computed here and in the
    # run differ by the two norms' rounding, at most about n·ε relative each.
    for step, d, size in zip(steps, estimates, sizes, strict=True):
        expected = 0.07 * d / np.linalg.norm(d)
        assert np.all(np.abs(step - expected) <= 2 * n * eps * np.abs(expected) + eps * size)
        assert abs(np.linalg.norm(step) - 0.07) <= 2 * n * eps * 0.07 + eps * np.linalg.norm(size)
    assert len(fresh) >= 4 and fresh == [int(t % 3 == 0) for t in range(len(fresh))]


@pytest.mark.parametrize("algo", [hapg.HAPG, hapg.REINFORCE])
def test_diagnostics_do_not_change_the_run(algo, tmp_path):
    """The diagnostics batches come from their own stream and are not counted: θ, the probe
    count and every logged training value are the same with them as without them."""
    plain = _small(algo, tmp_path / "plain").learn(2500)
    probed = _small(algo, tmp_path / "probed", diagnostics_every=2, diagnostics_probes=300).learn(
        2500
    )
    assert plain.policy.get_params().tobytes() == probed.policy.get_params().tobytes()
    assert plain.num_timesteps == probed.num_timesteps
    with_diagnostics = _rows(tmp_path / "probed")
    for row_plain, row in zip(_rows(tmp_path / "plain"), with_diagnostics, strict=True):
        assert row_plain == {k: v for k, v in row.items() if not k.startswith("diagnostics/")}
    measured = [row["diagnostics/cosine"] != "" for row in with_diagnostics]
    assert measured == [(i + 1) % 2 == 0 for i in range(len(with_diagnostics))]
    for row in with_diagnostics:
        if row["diagnostics/cosine"]:
            assert -1.0 <= float(row["diagnostics/cosine"]) <= 1.0
            # REINFORCE centres Ψ by default, which changes the gradient's scale.
            assert (row["diagnostics/relative_error"] != "") == (algo is hapg.HAPG)
    assert (tmp_path / "probed" / "diagnostics.png").stat().st_size > 0


def test_diagnostics_compare_the_estimate_with_a_fresh_batch_at_the_same_theta():
    """Rebuild the first diagnostic by hand: the fresh batch is the sampler's stream-1 call 0
    at θ_t, and the estimate is g_t; the logged cosine and relative error must be theirs."""
    from hapg.estimators import policy_gradient
    from hapg.returns import discounted_returns
    from hapg.sampling import Sampler

    seen = {}

    def grab(a):
        seen.update(theta=a.theta_prev.copy(), estimate=a.estimate.copy(), log=dict(a.last_log))
        return False  # stop after the first iteration

    algo = _small(hapg.HAPG, None, baseline="none", diagnostics_every=1, diagnostics_probes=700)
    algo.learn(10_000, callback=grab)
    c = algo.config
    with Sampler(c.env, algo.policy, horizon=c.horizon, seed=c.seed, workers=0) as sampler:
        batch = sampler.sample(c.diagnostics_probes, seen["theta"], stream=1)
    algo.policy.set_params(seen["theta"])
    fresh = policy_gradient(algo.policy, batch, discounted_returns(batch, c.gamma, c.psi))
    g = seen["estimate"]
    cosine = g @ fresh / (np.linalg.norm(g) * np.linalg.norm(fresh))
    relative = np.linalg.norm(g - fresh) / np.linalg.norm(fresh)
    # The run adds the two halves' gradient sums before dividing, this adds them in one call:
    # the same N row terms ψ_h ∇ℓ_h summed in other orders, so the two fresh gradients differ
    # by ‖δ‖ ≤ 2Nε‖Σ_h |ψ_h||∇ℓ_h|‖ / (trajectories) (Higham §3.1). The cosine moves by at
    # most 2‖δ‖/‖f‖ (the unit vector f/‖f‖ moves by that much), the relative error by
    # (1 + relative)‖δ‖/‖f‖; a few ε more for the last operations.
    weights = discounted_returns(batch, c.gamma, c.psi)
    rows = [algo.policy.grad(batch.obs[h : h + 1], batch.actions[h : h + 1], np.ones(1))
            for h in range(len(weights))]  # fmt: skip
    magnitude = sum(abs(w) * np.abs(row) for w, row in zip(weights, rows, strict=True))
    eps = np.finfo(float).eps
    delta = 2 * len(weights) * eps * np.linalg.norm(magnitude) / batch.n_trajectories
    moved = delta / np.linalg.norm(fresh)
    assert abs(seen["log"]["diagnostics/cosine"] - cosine) <= 2 * moved + 8 * eps
    assert abs(seen["log"]["diagnostics/relative_error"] - relative) <= (
        (1 + relative) * moved + 8 * eps * relative
    )
    assert abs(cosine) < 0.999  # an independent batch: not the estimate's own batch again


@pytest.mark.parametrize("workers", [0, 2])
@pytest.mark.parametrize("name", ["hapg", "svrpg"])
def test_the_correction_noise_is_a_second_correction_from_its_own_stream(name, workers):
    """Rebuild the first correction diagnostic by hand: the second correction is the
    sampler's stream-2 call 0, drawn as the iteration's own correction batch was (at θ_anchor
    + a_j v, or at θ_t), weighed with the baseline the iteration used (fitted on the batch
    before); the logged value is ‖ĉ_t − ĉ'‖ / √2 over the fresh gradient's norm."""
    from hapg.algos.base import Weighed
    from hapg.estimators import correction_sum, importance_sums
    from hapg.returns import discounted_returns
    from hapg.sampling import Sampler

    seen = []

    def grab(a):
        # After the first iteration the baseline holds the fit that the second one weighs with.
        seen.append((a.last_correction, dict(a.last_log), a.baseline.weights.copy()))
        return len(seen) < 2  # the first iteration is a fresh batch; stop after the second

    algo = hapg.algos.ALGORITHMS[name](
        "CartPole", seed=3, verbose=0, workers=workers, m0=600, m=150, epoch_length=3,
        diagnostics_every=1, diagnostics_probes=700,
    )  # fmt: skip
    algo.learn(10_000, callback=grab)
    (first, first_log, fitted), (last, log, _) = seen
    assert first is None and first_log["diagnostics/correction_noise"] is None
    assert last.kind == algo.config.correction
    c, anchor, theta = algo.config, last.anchor, last.theta
    with Sampler(c.env, algo.policy, horizon=c.horizon, seed=c.seed, workers=workers) as sampler:
        if last.kind == "hessian":  # at θ_anchor + a_j v
            batch = sampler.sample(c.m, anchor, theta - anchor, stream=2)
        else:  # at θ_t
            batch = sampler.sample(c.m, theta, stream=2)
    returns = discounted_returns(batch, c.gamma, c.psi)
    baseline = LinearFeatureBaseline()
    baseline.set_state({"weights": fitted})
    predicted = baseline.predict(batch)
    algo.policy.set_params(theta)
    if last.kind == "hessian":
        other = correction_sum(algo.policy, batch, returns - predicted, anchor, theta - anchor)
        other /= batch.n_trajectories
    else:
        weighed = Weighed(batch, returns - predicted, returns, predicted)
        g_sum, a_sum, _ = importance_sums(algo.policy, weighed, anchor, c)
        other = g_sum / batch.n_trajectories - a_sum / batch.n_trajectories
    spread = np.linalg.norm(last.value - other) / np.sqrt(2)
    assert log["diagnostics/correction_noise"] == pytest.approx(
        spread / log["diagnostics/fresh_grad_norm"], rel=1e-12
    )
    assert 0 < spread < np.inf


def _epoch_starts(run_dir: Path) -> list[str]:
    return [row["train/epoch_start"] for row in _rows(run_dir)]


def test_restarts_follow_the_noise_bound(tmp_path):
    """κ → ∞ never ends an epoch early (epochs of p, as Algorithm 1); κ → 0 ends every one."""
    plain = _small(hapg.HAPG, tmp_path / "plain").learn(6000)
    _small(hapg.HAPG, tmp_path / "never", restart_noise=1e12).learn(6000)
    _small(hapg.HAPG, tmp_path / "always", restart_noise=1e-12).learn(6000)
    p = plain.config.epoch_length
    starts = _epoch_starts(tmp_path / "plain")
    assert starts == [str(int(i % p == 0)) for i in range(len(starts))]
    never = _epoch_starts(tmp_path / "never")
    assert never == starts[: len(never)]
    assert set(_epoch_starts(tmp_path / "always")) == {"1"}
    noise = [float(r["train/estimate_relative_noise"]) for r in _rows(tmp_path / "never")]
    assert all(0 < x < float("inf") for x in noise)


class _SumPolicy:
    """Stands in for a policy whose per-step gradient term is the step's observation row."""

    def grad(self, obs, actions, weights):
        return (weights[:, None] * obs).sum(axis=0)


def test_split_half_variance_estimates_the_variance_of_the_mean():
    """For n i.i.d. terms x_j ~ N(μ, σ²I_d), ‖x̄_A − x̄_B‖² / (σ²(1/n_A + 1/n_B)) ~ χ²_d, so
    the estimate of tr Cov(x̄) = dσ²/n is within 1 ± 5·sqrt(2/d) of it but for a 5-sigma
    event (d = 4000: ±11 %)."""
    from hapg.algos.restarts import mean_and_half_variance
    from hapg.batch import Batch

    rng = np.random.default_rng(0)
    d, sigma = 4000, 0.3
    for n in (2, 3, 10, 101):
        terms = rng.normal(1.0, sigma, size=(n, d))  # one-step trajectories, one term each
        ones = np.ones(n, dtype=np.int64)
        batch = Batch(terms, np.zeros((n, 1)), np.zeros(n), ones, np.zeros(n, bool))
        mean, variance = mean_and_half_variance(_SumPolicy(), batch, np.ones(n))
        np.testing.assert_allclose(mean, terms.mean(axis=0), rtol=1e-13)
        assert abs(variance / (d * sigma**2 / n) - 1) < 5 * np.sqrt(2 / d)


def test_pooled_correction_spread_estimates_the_variance_of_their_sum():
    """S batch means Δ̄_s of n_s i.i.d. N(μ, σ²I_d) terms: Σ_s n_s‖Δ̄_s − D‖² ~ σ²χ²_{d(S−1)},
    so σ̂² is within 1 ± 5·sqrt(2/(d(S−1))) of dσ², and V = V₀ + σ̂² Σ 1/n_s; with one batch
    there is no estimate yet and V = V₀. Batches of one trajectory count like any other."""
    from hapg.algos.restarts import CorrectionSpread

    rng = np.random.default_rng(1)
    d, sigma, start = 3000, 0.2, 0.7
    counts = [1, 1, 4, 1, 9, 2]
    spread = CorrectionSpread(d, start)
    for i, n in enumerate(counts):
        spread.add(rng.normal(0.5, sigma / np.sqrt(n), size=d), n)
        if i == 0:
            assert spread.variance() == start
    expected = d * sigma**2
    sigma2 = (spread.variance() - start) / sum(1 / n for n in counts)
    assert abs(sigma2 / expected - 1) < 5 * np.sqrt(2 / (d * (len(counts) - 1)))
    copy = CorrectionSpread(d)
    copy.set_state(spread.get_state())
    assert copy.variance() == spread.variance()


def test_a_runs_bits_do_not_depend_on_how_many_threads_numpy_s_blas_has(tmp_path):
    # OpenBLAS splits a dot product of over 10,000 entries between its threads, so a norm of
    # θ on a large net had other last bits on a machine with other cores, and so did every
    # step after it. learn holds numpy's BLAS to one thread. The control: the same norm,
    # outside learn, does change with the thread count here (else the check proves nothing).
    import os
    import subprocess
    import sys

    script = (
        "import numpy as np, hapg\n"
        "x = np.random.default_rng(0).standard_normal(41_000)\n"
        "print(repr(float(np.linalg.norm(x))))\n"
        "run = hapg.HAPG('CartPole', seed=0, verbose=0, workers=0, m0=400, m=100,\n"
        "                hidden_sizes=(128, 96))\n"
        "assert run.policy.num_params > 10_000\n"
        "run.learn(1_000)\n"
        "print(run.policy.get_params().tobytes().hex())\n"
    )

    def run(threads: str) -> list[str]:
        done = subprocess.run(
            [sys.executable, "-c", script], capture_output=True, text=True, cwd=tmp_path,
            env={**os.environ, "OPENBLAS_NUM_THREADS": threads, "OMP_NUM_THREADS": threads},
        )  # fmt: skip
        assert done.returncode == 0, done.stderr
        return done.stdout.split()

    (norm_1, theta_1), (norm_2, theta_2) = run("1"), run("2")
    if norm_1 == norm_2:
        pytest.skip("numpy's BLAS gives a long norm the same bits on one thread and on two")
    assert theta_1 == theta_2
