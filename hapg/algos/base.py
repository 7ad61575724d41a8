"""What every method shares: the run loop, the weighing of a batch's parts, logging,
checkpoints, save/load (evaluation lives in hapg.evaluation, diagnostics in
hapg.algos.diagnostics, the recursion of the family in hapg.algos.recursion).

An algorithm subclass supplies :meth:`Algorithm._batch_request`, what its next batch is;
:meth:`Algorithm._iteration`, which samples that batch through
:meth:`Algorithm._sample_weighed`, estimates the gradient and steps θ;
:meth:`Algorithm._diagnostic_estimate`; and the arrays of its own state. Everything else,
including what a checkpoint holds and how a run resumes bit for bit, lives here.
"""

from __future__ import annotations

import copy
import json
import signal
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, TypeVar

import numpy as np
from numpy.typing import NDArray
from threadpoolctl import threadpool_limits

from hapg import _core
from hapg.algos.diagnostics import Correction, record_diagnostics
from hapg.baselines import LinearFeatureBaseline
from hapg.batch import Batch
from hapg.checkpoint import (
    CHECKPOINT_NAME,
    check_run_record,
    holds_run,
    load_checkpoint,
    save_checkpoint,
)
from hapg.config import RunConfig
from hapg.evaluation import evaluate_policy
from hapg.logger import Logger
from hapg.metadata import run_metadata
from hapg.policies import CategoricalMLPPolicy, GaussianMLPPolicy, Policy
from hapg.presets import make_config, task_name
from hapg.returns import center_and_scale, discounted_returns
from hapg.sampling import (
    EnvError,
    EnvSource,
    NonFiniteObservation,
    Sampler,
    WorkerError,
    describe_env,
    env_source,
    exit_if_a_worker_imports_main,
    made_by,
    make_env,
)

Callback = Callable[["Algorithm"], bool | None]


@dataclass(frozen=True)
class Weighed:
    """A batch (or a worker's part of one) with its per-step weights: Ψ minus the baseline
    (``weights``), the Ψ targets the baseline is fitted to (``returns``), and the baseline's
    prediction (``baseline``, zeros without one)."""

    batch: Batch
    weights: NDArray[np.float64]
    returns: NDArray[np.float64]
    baseline: NDArray[np.float64]

    @staticmethod
    def concatenate(parts: list[Weighed]) -> Weighed:
        """One record holding the trajectories of ``parts`` in order."""
        return Weighed(
            Batch.concatenate([p.batch for p in parts]),
            np.concatenate([p.weights for p in parts]),
            np.concatenate([p.returns for p in parts]),
            np.concatenate([p.baseline for p in parts]),
        )


#: What a batch is: (probes, θ, direction v or None, for trajectories at θ + a_j v).
Request = tuple[int, NDArray[np.float64], NDArray[np.float64] | None]
#: An estimator's sums over the trajectories of a weighed batch or part of one.
PartSum = Callable[[Weighed], tuple[NDArray[np.float64], ...]]


@contextmanager
def _on_this_thread_only() -> Iterator[None]:
    """Batched core calls made inside run on this thread alone (same bits)."""
    try:
        _core.set_caller_only(True)
        yield
    finally:
        _core.set_caller_only(False)


#: predict's samples come from SeedSequence(seed, spawn_key=(PREDICT_STREAM,)), apart from the
#: sampler's streams (0 for training, DIAGNOSTICS_STREAM and CORRECTION_STREAM) and the
#: restart coins' (COIN_STREAM).
PREDICT_STREAM = 2000


AlgorithmT = TypeVar("AlgorithmT", bound="Algorithm")


class TrainingError(RuntimeError):
    """A run stopped because a number went bad; the message names the iteration and what."""


class Algorithm:
    """A policy-gradient method over hapg's sampler, policy and baseline.

    ``env`` is a Table 1 task name ("CartPole", "Walker2d-v5", …), any Gymnasium id (or
    ``"module:id"``) of an env with a flat Box observation and a Box or Discrete action space,
    a factory (a picklable callable returning such a ``gymnasium.Env``), or an env instance
    when ``workers=0``. ``preset`` and ``settings`` pick
    the :class:`~hapg.config.RunConfig` (see :func:`hapg.presets.make_config`). With
    ``run_dir``, the run writes config.json, progress.csv, checkpoints and a learning-curve
    PNG there.
    """

    name: ClassVar[str]

    def __init__(
        self,
        env: Any = "CartPole",
        *,
        preset: str | None = None,
        seed: int = 0,
        run_dir: str | Path | None = None,
        verbose: int = 1,
        progress_bar: bool = False,
        **settings: Any,
    ) -> None:
        if not hasattr(type(self), "name"):
            raise TypeError(
                f"{type(self).__name__} is the family's shared recursion, not a method: use a "
                "named one with the axes you want, e.g. hapg.PAGEPG(env, correction='hessian')"
            )
        workers = settings.get("workers", RunConfig.workers)
        name, source, time_limit = env_source(env, workers)
        if "horizon" not in settings and task_name(name) is None and not isinstance(env, str):
            if time_limit is None:
                raise EnvError(
                    f"horizon: the env {name!r} has no time limit of its own (no TimeLimit "
                    "wrapper, no spec.max_episode_steps); pass horizon=, the most steps an "
                    "episode may take"
                )
            settings["horizon"] = time_limit  # an instance's or a factory's own limit
        config = make_config(name, self.name, preset=preset, seed=seed, **settings)
        # An id is made from config.env, where a task name ("CartPole") is resolved to its id.
        self._setup(
            config, run_dir, verbose, progress_bar, None if isinstance(env, str) else source
        )

    @classmethod
    def from_config(
        cls, config: RunConfig, run_dir: str | Path | None = None, *, verbose: int = 1
    ) -> Algorithm:
        """A new run with exactly ``config`` (``config.algo`` must name this class)."""
        if config.algo != cls.name:
            raise ValueError(f"config.algo is {config.algo!r}, but this is {cls.name!r}")
        config.validate()
        algo = cls.__new__(cls)
        algo._setup(config, run_dir, verbose, progress_bar=False)
        return algo

    def _setup(
        self,
        config: RunConfig,
        run_dir: str | Path | None,
        verbose: int,
        progress_bar: bool,
        env: EnvSource | None = None,
    ) -> None:
        self.config = config
        # What envs are built from: the config's id, or the factory or instance given.
        self.env_source: EnvSource = config.env if env is None else env
        self.run_dir = None if run_dir is None else _path_arg("run_dir", run_dir)
        self.verbose = verbose
        self.progress_bar = progress_bar
        self.log_interval = 1  # iterations between printed tables (progress.csv gets every one)
        # The iteration of the run folder's checkpoint.npz, when this run wrote it or was
        # loaded from it: its next save then keeps that file as checkpoint-previous.npz.
        self._saved_iteration: int | None = None
        # When this process last wrote the run folder's checkpoint (time.monotonic()), for
        # checkpoint_min_seconds; a run starts the clock when it starts.
        self._saved_at = time.monotonic()
        probe = make_env(self.env_source, config.horizon)
        self.env_info = describe_env(probe, config.horizon)
        probe.close()
        self.policy: Policy = self._make_policy()
        self.baseline = (
            LinearFeatureBaseline(report=self._print) if config.baseline == "linear" else None
        )
        self.num_timesteps = 0  # system probes so far
        self.iteration = 0
        self.elapsed_seconds = 0.0
        self.sampler_calls: dict[int, int] = {}
        self.logger: Logger | None = None
        self.last_log: dict[str, Any] = {}  # the latest iteration's logged values, for callbacks
        # Where the last learn() call's time went: its wall time, the time inside the sampler,
        # the workers' mean time inside env.step and env.reset, their mean time done and
        # waiting for the slowest of a call (Sampler.tail_seconds), and the slowest workers'
        # time inside the env (Sampler.critical_env_seconds).
        self.timings: dict[str, float] = {}
        self._csv_rows = 0
        self._predict_rng: np.random.Generator | None = None  # made at predict's first sample
        self._init_algo_state()

    def _make_policy(self) -> Policy:
        info, c = self.env_info, self.config
        # Built from the run seed alone: REINFORCE and HAPG with one seed start from one policy.
        if info.discrete:
            return CategoricalMLPPolicy(info.obs_dim, info.act_dim, c.hidden_sizes, seed=c.seed)
        return GaussianMLPPolicy(info.obs_dim, info.act_dim, c.hidden_sizes, c.init_std, c.seed)

    # -- what each algorithm supplies -------------------------------------------------------

    def _init_algo_state(self) -> None:
        """Create the algorithm's own state (optimizer, running estimate)."""
        raise NotImplementedError

    def _batch_request(
        self,
    ) -> Request:
        """What the next iteration samples: (probes, θ, direction v or None), from the state
        the last iteration left."""
        raise NotImplementedError

    def _iteration(self, sampler: Sampler, logger: Logger) -> Batch:
        """Sample the batch of :meth:`_batch_request` (with :meth:`_sample_weighed`),
        estimate, step θ, record the algorithm's own log keys; return the batch."""
        raise NotImplementedError

    def _get_algo_state(self) -> dict[str, NDArray[Any]]:
        raise NotImplementedError

    def _set_algo_state(self, state: dict[str, NDArray[Any]]) -> None:
        raise NotImplementedError

    # -- shared pieces the algorithms call --------------------------------------------------

    def _weigh_part(self, part: Batch) -> Weighed:
        """Ψ minus the baseline's prediction, the raw Ψ targets and that prediction, of a batch
        or a part of one.

        All are computed step by step within each trajectory, so a batch's weights are its
        parts' weights placed end to end, bit for bit.
        """
        returns = discounted_returns(part, self.config.gamma, self.config.psi)  # type: ignore[arg-type]
        self._check_finite("return", returns)
        if part.actions.dtype == np.float64 and not np.all(np.isfinite(part.actions)):
            # θ grew so large that the policy's actions overflowed
            raise TrainingError(f"iteration {self.iteration}: a sampled action is not finite")
        if self.baseline is None:
            return Weighed(part, returns, returns, np.zeros_like(returns))
        predicted = self.baseline.predict(part)
        return Weighed(part, returns - predicted, returns, predicted)

    def _sample_weighed(
        self,
        sampler: Sampler,
        *,
        center: bool,
        part_sum: PartSum | None = None,
        whole_batch: bool = False,
        request: Request | None = None,
    ) -> tuple[Weighed, tuple[NDArray[np.float64], ...] | None]:
        """Sample ``request`` (by default :meth:`_batch_request`'s, which the run loop may have
        submitted already); return the batch weighed (Ψ minus the baseline, centred over the
        batch if ``center``) and, given ``part_sum``, the sums of ``part_sum(part)`` over its
        parts, added entry by entry.

        The sampler hands back one part per worker. A part that comes back while another
        worker still steps is weighed at once, and summed too unless the sum needs the whole
        batch (``center``, or ``whole_batch`` for self-normalized weights), on this thread
        alone: one core is idle then. (Its weighing completes the baseline's deferred fit on
        the previous batch first.) After the first such part, the logger's queued rows are
        written to progress.csv and TensorBoard, on the same core. The remaining parts are
        weighed and summed when the last comes back, on every thread; a sum that needs the
        whole batch is one call on it.

        The parts' sums are added in worker order, so the result does not depend on which
        worker came back first. With no workers or one, there is one part, the batch.
        """
        per_part = part_sum is not None and not center and not whole_batch
        weighed: dict[int, Weighed] = {}
        sums: dict[int, tuple[NDArray[np.float64], ...]] = {}

        def weigh(i: int, part: Batch) -> None:
            weighed[i] = self._weigh_part(part)
            if per_part:
                assert part_sum is not None
                sums[i] = part_sum(weighed[i])

        def weigh_early(i: int, part: Batch) -> None:
            first = not weighed
            with _on_this_thread_only():
                weigh(i, part)
            if first and self.logger is not None:
                with _signals_deferred():  # a Ctrl-C must not cut a row in half
                    self.logger.write_pending()

        if request is None:
            request = self._batch_request()
        try:
            if sampler.busy and not sampler.is_out(*request):
                # A callback changed what this iteration samples. (The batch dropped here
                # was sampled; if the env gave it a non-finite observation, that stops the run
                # as any batch's does.)
                sampler.discard()
            if not sampler.busy:
                sampler.submit(*request)
            parts = sampler.collect(on_early_part=weigh_early)
        except NonFiniteObservation as e:
            raise TrainingError(f"iteration {self.iteration}: {e}") from None
        for i, part in enumerate(parts):
            if i not in weighed:
                weigh(i, part)
        whole = (
            weighed[0]
            if len(parts) == 1
            else Weighed.concatenate([weighed[i] for i in range(len(parts))])
        )
        if center:
            whole = Weighed(whole.batch, center_and_scale(whole.weights), whole.returns,
                            whole.baseline)  # fmt: skip
        if part_sum is None:
            return whole, None
        if not per_part:
            return whole, part_sum(whole)
        total = sums[0]
        for i in range(1, len(parts)):
            total = tuple(a + b for a, b in zip(total, sums[i], strict=True))
        return whole, total

    def _check_finite(self, what: str, values: NDArray[np.float64]) -> None:
        if not np.all(np.isfinite(values)):
            raise TrainingError(f"iteration {self.iteration}: the {what} is not finite")

    # -- the run loop -------------------------------------------------------------------

    def learn(
        self,
        total_steps: int | None = None,
        callback: Callback | None = None,
        *,
        total_timesteps: int | None = None,
    ) -> Algorithm:
        """Train until the run has spent ``total_steps`` system probes in all
        (``total_timesteps``, stable-baselines3's name, is the same).

        The count includes probes of earlier ``learn`` calls and of a resumed run, so
        ``hapg.load(run_dir).learn(total)`` finishes the run it continues. ``callback(self)``
        runs after every iteration; returning False stops training. Defaults to the config's
        budget. Ctrl-C, or a number going bad, saves a checkpoint of the last complete
        iteration (when the run has a folder) before the exception propagates.
        """
        if total_timesteps is not None:
            if total_steps is not None and total_steps != total_timesteps:
                raise ValueError("total_steps and total_timesteps: give one budget, not two")
            total_steps = total_timesteps
        if total_steps is None:
            total = self.config.total_steps
        elif isinstance(total_steps, bool) or not isinstance(total_steps, (int, float, np.number)):
            raise TypeError(f"total_steps: expected a number of probes, got {total_steps!r}")
        elif not float(total_steps).is_integer():  # 1e6 is a budget; 2.5 and NaN are not
            raise ValueError(f"total_steps: expected a whole number of probes, got {total_steps}")
        else:
            total = int(total_steps)
        if total < 1:
            raise ValueError(f"total_steps: expected a positive number of probes, got {total}")
        if callback is not None and not callable(callback):
            raise TypeError(f"callback: expected a function of the algorithm, got {callback!r}")
        # numpy's BLAS on one thread while training. OpenBLAS splits a dot product of over
        # 10,000 entries (a norm of θ on the Humanoid nets) between threads, which changes
        # its last bits with the machine's core count, and its idle threads then spin on the
        # core that the sampler's workers or a study's other job need.
        with threadpool_limits(limits=1, user_api="blas"):
            return self._learn(total, callback)

    def _learn(self, total: int, callback: Callback | None) -> Algorithm:
        exit_if_a_worker_imports_main()  # before the run folder is touched
        if self.run_dir is not None:
            self._prepare_run_dir()
        logger = Logger(self.run_dir, self.verbose, keep_rows=self._csv_rows, write=self._print)
        self.logger = logger
        bar = self._make_progress_bar(total)
        learn_started = time.perf_counter()
        self._saved_at = time.monotonic()
        started = time.perf_counter() - self.elapsed_seconds
        steps_at_start = self.num_timesteps
        sampler = Sampler(
            self.env_source,
            self.policy,
            horizon=self.config.horizon,
            seed=self.config.seed,
            workers=self.config.workers,
        )
        sampler.calls = dict(self.sampler_calls)
        # Whether θ, the state and the counters are those of a finished iteration, which a
        # checkpoint may then hold; not while they are being moved on together.
        consistent = True
        try:
            while self.num_timesteps < total:
                # The baseline is copied, not read: reading it would run a deferred fit now,
                # while both workers step, instead of on the idle core when the first part
                # comes back (_sample_weighed).
                snapshot, baseline = self._get_state(with_baseline=False), copy.copy(self.baseline)
                before = (sampler.sample_seconds, sampler.env_seconds)
                try:
                    batch = self._iteration(sampler, logger)
                    diagnostics_seconds = self._record_diagnostics(sampler, logger)
                    next_request = self._batch_request()
                except BaseException:
                    # A second Ctrl-C must not cut the rollback short; the run is stopping on
                    # the first error already, which is the one raised.
                    with _signals_deferred(deliver=False):
                        self._set_state(snapshot)  # nothing of an unfinished iteration survives
                        self.baseline = baseline
                    raise
                # The counters, the CSV row and the checkpoint of a finished iteration go
                # together: a Ctrl-C or a SIGTERM in between would save a checkpoint that
                # disagrees with progress.csv, so it is held until they are all written.
                started += diagnostics_seconds  # the run's own time leaves them out
                with _signals_deferred():
                    consistent = False
                    self.iteration += 1
                    self.num_timesteps += batch.n_steps
                    self.sampler_calls = dict(sampler.calls)
                    if self.num_timesteps < total:
                        # The workers start on the next batch while this iteration is logged
                        # and saved (its call is not in sampler_calls until it is complete).
                        # A run that stops here drops it (Sampler.close); a callback that
                        # changes θ or the algorithm's state makes _sample_weighed resubmit.
                        try:
                            sampler.submit(*next_request)
                        except WorkerError:
                            pass  # the next iteration's submit raises it, with the rollback
                    self.elapsed_seconds = time.perf_counter() - started
                    self._record_common(logger, batch, steps_at_start)
                    # This iteration's time in the sampler, and the workers' mean time in the env.
                    logger.record("time/sample_seconds", sampler.sample_seconds - before[0])
                    logger.record("time/env_seconds", sampler.env_seconds - before[1])
                    self.last_log = dict(logger.values)
                    logger.dump(self.num_timesteps, show=self.iteration % self.log_interval == 0)
                    self._csv_rows = logger.rows_written
                    if bar is not None:
                        bar.update(batch.n_steps)
                    if (
                        self.run_dir is not None
                        and self.iteration % self.config.checkpoint_every == 0
                        and time.monotonic() - self._saved_at >= self.config.checkpoint_min_seconds
                    ):
                        self._save_run_checkpoint()
                    consistent = True
                if callback is not None and callback(self) is False:
                    break
        except BaseException as error:
            # Whatever stopped the run (Ctrl-C, a number that is not finite, a worker that
            # died, a bug), the last finished iteration is kept, unless the error came while
            # its counters and files were being written.
            if self.run_dir is not None and consistent:
                try:
                    with _signals_deferred(deliver=False):  # a second Ctrl-C: not mid-save
                        self._save_run_checkpoint()
                except Exception as save_error:  # say so, but raise what stopped the run
                    self._print(
                        f"hapg: could not save the checkpoint ({save_error}); the run folder "
                        f"keeps its last one; the run stopped on {type(error).__name__}"
                    )
            raise
        finally:
            self.timings = {
                "wall_seconds": time.perf_counter() - learn_started,
                "sample_seconds": sampler.sample_seconds,
                "env_seconds": sampler.env_seconds,
                "tail_seconds": sampler.tail_seconds,
                "critical_env_seconds": sampler.critical_env_seconds,
            }
            sampler.close()
            if bar is not None:
                bar.close()
            logger.close()
            if self.run_dir is not None and self._csv_rows:
                self._plot_run()
        if self.run_dir is not None:
            self._save_run_checkpoint()
        return self

    def _plot_run(self) -> None:
        """The run folder's figures; a figure that cannot be drawn is said, not raised (it
        would hide the error that stopped the run, or the checkpoint that follows)."""
        from hapg.plots import plot_diagnostics, plot_learning_curve

        assert self.run_dir is not None
        try:
            plot_learning_curve(self.run_dir / "progress.csv", self.run_dir / "learning_curve.png")
            if self.config.diagnostics_every > 0:
                plot_diagnostics(self.run_dir / "progress.csv", self.run_dir / "diagnostics.png")
        except Exception as e:  # a figure is a convenience; the run's record is progress.csv
            self._print(f"hapg: could not draw the run's figures ({type(e).__name__}: {e})")

    def _diagnostic_estimate(self) -> tuple[NDArray[np.float64], NDArray[np.float64], bool]:
        """(θ_t, the gradient estimate the last iteration stepped along from θ_t, and whether
        that estimate has the scale of ∇J, so that a relative error means something)."""
        raise NotImplementedError

    def _diagnostic_correction(self) -> Correction | None:
        """The last iteration's correction, if it made one (None for a method without
        corrections, or after a fresh batch)."""
        return None

    def _record_diagnostics(self, sampler: Sampler, logger: Logger) -> float:
        """Every ``diagnostics_every`` iterations, compare the last estimate with a fresh one
        (:func:`hapg.algos.diagnostics.record_diagnostics`); returns the seconds spent, which
        the run's elapsed time leaves out.

        A diagnostics batch that is not finite stops the run as a training batch does.
        """
        try:
            return record_diagnostics(self, sampler, logger)
        except NonFiniteObservation as e:
            raise TrainingError(
                f"iteration {self.iteration}: in a diagnostics batch, {e}"
            ) from None

    def _record_common(self, logger: Logger, batch: Batch, steps_at_start: int) -> None:
        returns = batch.episode_returns()
        logger.record("rollout/ep_rew_mean", float(returns.mean()))
        logger.record("rollout/ep_len_mean", float(batch.lengths.mean()))
        logger.record("time/iterations", self.iteration)
        logger.record("time/system_probes", self.num_timesteps)
        logger.record("time/time_elapsed", round(self.elapsed_seconds, 3))
        fps = (self.num_timesteps - steps_at_start) / max(self.elapsed_seconds, 1e-9)
        logger.record("time/fps", int(fps))

    def _make_progress_bar(self, total: int) -> Any:
        if not self.progress_bar:
            return None
        from tqdm import tqdm

        return tqdm(
            total=total, initial=min(self.num_timesteps, total), unit="probe", dynamic_ncols=True
        )

    def _print(self, text: str) -> None:
        if self.progress_bar:
            from tqdm import tqdm

            tqdm.write(text)
        else:
            print(text)

    def _prepare_run_dir(self) -> None:
        """Create the folder and write config.json once (an unwritable folder fails here)."""
        assert self.run_dir is not None
        self.run_dir.mkdir(parents=True, exist_ok=True)
        config_path = self.run_dir / "config.json"
        if not config_path.exists():
            record = {"config": self.config.to_dict(), **run_metadata()}
            # Whole or not at all (a temp file, then a rename): a half-written config.json
            # would block resuming a run whose checkpoint is fine.
            tmp = config_path.with_name(config_path.name + ".tmp")
            tmp.write_text(json.dumps(record, indent=2) + "\n")
            tmp.replace(config_path)

    # -- state, save and load -----------------------------------------------------------

    def _get_state(self, with_baseline: bool = True) -> dict[str, Any]:
        return {
            "theta": self.policy.get_params(),
            "baseline": {}
            if self.baseline is None or not with_baseline
            else self.baseline.get_state(),
            "algo": self._get_algo_state(),
            "counters": (self.num_timesteps, self.iteration, dict(self.sampler_calls)),
        }

    def _set_state(self, state: dict[str, Any]) -> None:
        self.policy.set_params(state["theta"])
        if self.baseline is not None:
            self.baseline.set_state(state["baseline"])
        self._set_algo_state(state["algo"])
        self.num_timesteps, self.iteration, calls = state["counters"]
        self.sampler_calls = dict(calls)

    def save(self, path: str | Path) -> None:
        """Write everything needed to go on, atomically, to ``path`` (an .npz file)."""
        path = _path_arg("path", path)
        if path.is_dir():
            raise ValueError(f"path: {path} is a folder; give the name of the .npz file to write")
        try:
            self._save(path, keep_previous=False)
        except OSError as e:  # named for the file asked for, not for its temporary name
            e.filename = str(path)
            raise

    def _save_run_checkpoint(self) -> None:
        """The run folder's checkpoint, keeping the one it replaces beside it when that one is
        of an earlier iteration of this run (the end of a run saves the iteration it may have
        just saved; a run resumed from checkpoint-previous.npz does not know what
        checkpoint.npz holds, and keeps the fallback it has)."""
        assert self.run_dir is not None
        saved = self._saved_iteration
        earlier = saved is not None and saved != self.iteration
        self._save(self.run_dir / CHECKPOINT_NAME, keep_previous=earlier)
        self._saved_iteration = self.iteration
        self._saved_at = time.monotonic()

    def _save(self, path: Path, keep_previous: bool) -> None:
        if self.logger is not None:  # progress.csv first: it must hold every row counted here
            self.logger.write_pending()
        state = self._get_state()
        arrays = {"theta": state["theta"]}
        arrays |= {f"baseline/{k}": v for k, v in state["baseline"].items()}
        arrays |= {f"algo/{k}": v for k, v in state["algo"].items()}
        meta = {
            "algo": self.name,
            "config": self.config.to_dict(),
            "num_timesteps": self.num_timesteps,
            "iteration": self.iteration,
            "sampler_calls": {str(k): v for k, v in self.sampler_calls.items()},
            "elapsed_seconds": self.elapsed_seconds,
            "csv_rows": self._csv_rows,
            "env_made_by": made_by(self.env_source),
        }
        save_checkpoint(path, arrays, meta, keep_previous=keep_previous)

    @classmethod
    def load(
        cls: type[AlgorithmT],
        path: str | Path,
        *,
        run_dir: str | Path | None = None,
        env: Any = None,
    ) -> AlgorithmT:
        """:func:`hapg.load` under stable-baselines3's spelling, ``hapg.HAPG.load(path)``; a
        checkpoint of another method is refused, naming both."""
        algo = load(path, run_dir=run_dir, env=env)
        if not isinstance(algo, cls):
            raise ValueError(
                f"{path}: a checkpoint of {algo.name}, not of {cls.name}; "
                f"hapg.load(path) loads any method's"
            )
        return algo

    @classmethod
    def _from_checkpoint(
        cls,
        arrays: dict[str, NDArray[Any]],
        meta: dict[str, Any],
        run_dir: Path | None,
        env: EnvSource | None = None,
    ) -> Algorithm:
        config, counters, elapsed_seconds, csv_rows = _read_header(meta)
        if "theta" not in arrays:
            raise CheckpointContentError("it has no entry 'theta'")
        algo = cls.__new__(cls)
        algo._setup(config, run_dir, verbose=1, progress_bar=False, env=env)
        prefixed = {
            p: {k[len(p) + 1 :]: v for k, v in arrays.items() if k.startswith(p + "/")}
            for p in ("baseline", "algo")
        }
        try:
            algo._set_state({"theta": arrays["theta"], **prefixed, "counters": counters})
        except KeyError as e:  # a part of the method's or the baseline's saved state
            raise CheckpointContentError(f"the {cls.name} state it holds lacks {e}") from None
        algo.elapsed_seconds = elapsed_seconds
        algo._csv_rows = csv_rows
        algo._saved_iteration = counters[1]  # the next save keeps an earlier one
        return algo

    # -- evaluation ---------------------------------------------------------------------

    def evaluate(
        self,
        episodes: int = 10,
        *,
        deterministic: bool = True,
        seed: int = 0,
        video_folder: str | Path | None = None,
    ) -> tuple[float, float]:
        """Mean and standard deviation of the undiscounted return over ``episodes`` episodes.

        Runs in this process on a fresh env seeded with ``seed``; ``deterministic`` acts with
        the policy's mode, otherwise samples. ``video_folder`` records the episodes (needs
        MuJoCo rendering and moviepy).
        """
        return evaluate_policy(
            self.policy,
            self.config,
            self.env_source,
            episodes,
            deterministic=deterministic,
            seed=seed,
            video_folder=video_folder,
        )

    def predict(
        self,
        observation: Any,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = False,
    ) -> tuple[NDArray[Any], None]:
        """The policy's action for ``observation``, as stable-baselines3's ``predict``:
        ``(action, None)``, for one observation (obs_dim,) or a batch (n, obs_dim).

        ``deterministic`` acts with the policy's mode (the Gaussian's mean, the most likely
        action); otherwise it samples, from a generator of this model's own seeded by the run
        seed, so that predicting moves none of the streams training draws from. Gaussian
        actions come clipped to the action space's bounds, in float64, as the env receives
        them in training and in :meth:`evaluate` (stable-baselines3's come in its policy's
        float32; ``action_space.contains`` wants the space's own dtype, ``.astype`` gives
        it); a Discrete space's are int64. hapg's policies keep no recurrent state: ``state``
        and ``episode_start`` are there for SB3's signature.
        """
        obs = np.asarray(observation, dtype=np.float64)
        width = self.env_info.obs_dim
        if obs.ndim not in (1, 2) or obs.shape[-1] != width:
            raise ValueError(
                f"observation: expected shape ({width},) or (n, {width}), got {obs.shape}"
            )
        if not np.all(np.isfinite(obs)):
            raise ValueError("observation: some entries are not finite (NaN or inf)")
        if deterministic:
            action = self.policy.mode(obs)
        else:
            if self._predict_rng is None:
                seeds = np.random.SeedSequence(self.config.seed, spawn_key=(PREDICT_STREAM,))
                self._predict_rng = np.random.default_rng(seeds)
            action = self.policy.sample(obs, self._predict_rng)
        info = self.env_info
        if info.action_low is not None and info.action_high is not None:
            return np.clip(action, info.action_low, info.action_high), None
        return np.asarray(action, dtype=np.int64), None


#: The signals that stop a run: Ctrl-C, and the SIGTERM of a job scheduler or of
#: ``hapg compare`` (:func:`hapg.compare.terminate_as_interrupt`).
_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


@contextmanager
def _signals_blocked() -> Iterator[None]:
    """Hold SIGINT and SIGTERM at the OS level for the block (where the OS can), so that none
    lands between the handlers being swapped one by one."""
    if not hasattr(signal, "pthread_sigmask"):
        yield
        return
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, _STOP_SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)


@contextmanager
def _signals_deferred(deliver: bool = True) -> Iterator[None]:
    """Hold a SIGINT or SIGTERM that arrives inside the block, and deliver it, to the handler
    that was set before, when the block has run to its end (``deliver=False`` drops it: for a
    block that runs while the run is stopping already).

    Signal handlers can only be set from the main thread; elsewhere the block runs as is.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []
    with _signals_blocked():
        previous = {
            stop: signal.signal(stop, lambda signum, frame: caught.append(signum))
            for stop in _STOP_SIGNALS
        }
    try:
        yield
    finally:
        with _signals_blocked():
            for stop, handler in previous.items():
                signal.signal(stop, handler)
    if not deliver:
        return
    for stop in _STOP_SIGNALS:
        if stop not in caught:
            continue
        handler = previous[stop]
        if callable(handler):
            handler(stop, None)  # Python's SIGINT handler raises KeyboardInterrupt
        elif handler == signal.SIG_DFL:
            signal.raise_signal(stop)  # the default action: for SIGTERM, the end


def _article(noun: str) -> str:
    """ "a factory", "an instance"."""
    return f"{'an' if noun[:1] in 'aeiou' else 'a'} {noun}"


def _path_arg(name: str, value: Any) -> Path:
    """``value`` as a Path; a TypeError names the argument if it is not a path."""
    if not isinstance(value, (str, Path)) and not hasattr(value, "__fspath__"):
        raise TypeError(f"{name}: expected a path (str or pathlib.Path), got {value!r}")
    return Path(value)


class CheckpointContentError(ValueError):
    """A checkpoint file that numpy reads but that lacks what a hapg checkpoint holds."""


def _read_header(
    meta: dict[str, Any],
) -> tuple[RunConfig, tuple[int, int, dict[int, int]], float, int]:
    """The settings, counters, elapsed time and CSV row count of a checkpoint's header; a
    CheckpointContentError names the first entry that is missing or of the wrong kind."""

    def entry(key: str, convert: Callable[[Any], Any]) -> Any:
        if key not in meta:
            raise CheckpointContentError(f"its header has no {key!r}")
        try:
            return convert(meta[key])
        except (TypeError, ValueError, AttributeError):
            raise CheckpointContentError(
                f"its header's {key!r} is {meta[key]!r}, not what a checkpoint holds"
            ) from None

    if not isinstance(meta.get("config", {}), dict):
        raise CheckpointContentError(f"its header's 'config' is {meta['config']!r}, not settings")
    config = entry("config", RunConfig.from_dict)
    try:  # the kinds only: a value that a later hapg refuses still loads, as it trained
        config._check_types()
    except ValueError as e:
        raise CheckpointContentError(f"its header's settings: {e}") from None
    calls = entry("sampler_calls", lambda c: {int(k): int(v) for k, v in c.items()})
    counters = (entry("num_timesteps", int), entry("iteration", int), calls)
    return config, counters, entry("elapsed_seconds", float), entry("csv_rows", int)


def load(path: str | Path, *, run_dir: str | Path | None = None, env: Any = None) -> Algorithm:
    """Load a saved algorithm: a checkpoint file, or a run folder (whose run it then continues).

    ``env`` rebuilds the env from a factory or an instance, for a run that was made from one
    (its config.json has only the env's name); by default the config's env id is made.
    """
    from hapg.algos import ALGORITHMS

    path = _path_arg("path", path)
    if run_dir is None and path.is_dir():
        run_dir = path
    if run_dir is not None:
        check_run_record(Path(run_dir))
    arrays, meta = load_checkpoint(path)
    cls = ALGORITHMS.get(meta.get("algo", ""))
    if cls is None:
        raise ValueError(f"{path}: unknown algorithm {meta.get('algo')!r}")
    source = None
    if env is not None:
        config = meta.get("config")
        workers = config.get("workers", RunConfig.workers) if isinstance(config, dict) else 0
        try:
            source = env_source(env, int(workers))[1]
        except (TypeError, ValueError) as e:
            raise ValueError(f"{path}: {e}") from None
    elif meta.get("env_made_by", "id") != "id":
        raise ValueError(
            f"{path}: this run's env was made from {_article(meta['env_made_by'])}, not from its id "
            f"{meta['config']['env']!r}; pass it again: hapg.load(path, env=...)"
        )
    # A folder that holds no run yet: the saved state goes on there as a run of its own, with
    # a progress.csv that starts at its next iteration.
    new_folder = run_dir is not None and not holds_run(Path(run_dir))
    try:
        algo = cls._from_checkpoint(
            arrays, meta, None if run_dir is None else Path(run_dir), source
        )
    except CheckpointContentError as e:
        raise ValueError(f"{path}: damaged or not a hapg checkpoint ({e})") from None
    if run_dir is not None and path.is_file() and path.name != CHECKPOINT_NAME:
        algo._saved_iteration = None  # checkpoint.npz is not the file this state came from
    if new_folder:
        algo._csv_rows = 0
    return algo
