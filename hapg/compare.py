"""Multi-seed studies: every (task, algorithm, seed) job of a comparison, locally or on Ray.

    hapg compare --envs CartPole Swimmer-v5 --algos hapg reinforce --seeds 10 --out DIR
    hapg plot DIR

Each job is one training run in its own folder, ``DIR/<task>-<method>-seed<seed>``, exactly
as ``hapg train`` writes it; the method is the algorithm, with hapg's named option when it is
on (:func:`hapg.config.method_name`), so that a study of HAPG with and without it can share a
folder. A job whose checkpoint has reached its budget is skipped; one with
an earlier checkpoint is resumed from it, so re-running an interrupted study finishes it.

A job's numbers depend only on its settings (:class:`~hapg.config.RunConfig`, seed included),
so they are the same whichever backend ran it and in whatever order. Jobs sample in their own
process (``workers=0``, which has the same random streams as one worker process); the
parallelism is across jobs: a local pool of processes, or Ray tasks.
"""

from __future__ import annotations

import collections
import contextlib
import json
import multiprocessing as mp
import os
import signal
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from hapg.checkpoint import CHECKPOINT_NAME, load_checkpoint
from hapg.config import RunConfig, differing_settings, setting_defaults
from hapg.presets import make_config, settings_for, task_name
from hapg.sampling import (
    UNGUARDED_EXIT,
    exit_if_a_worker_imports_main,
    worker_context,
    worker_exit_reason,
)
from hapg.summaries import STOPPED_NAME, summary_path, write_summary

BACKENDS = ("local", "ray")
# How long an interrupted study waits for its running Ray jobs to save their checkpoints.
RAY_CANCEL_SECONDS = 60.0


class Terminated(KeyboardInterrupt):
    """A SIGTERM, raised where Ctrl-C would be (see :func:`terminate_as_interrupt`)."""


def terminate_as_interrupt() -> None:
    """From now on, a SIGTERM to this process stops a study as Ctrl-C does (main thread only)."""

    def handler(signum: int, frame: Any) -> None:
        raise Terminated

    signal.signal(signal.SIGTERM, handler)


@dataclass(frozen=True)
class Job:
    """One training run of a study."""

    config: RunConfig
    run_dir: Path
    method: str | None = None
    """The name its summary files the run under (default: its method name)."""

    @property
    def label(self) -> str:
        return self.run_dir.name


@dataclass
class JobResult:
    """What a finished (or failed) job reports back."""

    label: str
    status: str  # "done", "skipped" (already finished or stopped), "stopped" or "failed"
    num_timesteps: int = 0
    seconds: float = 0.0
    last_return: float | None = None
    error: str | None = None
    run_dir: str = ""
    """The job's run folder (labels repeat when a study files configurations in subfolders)."""


@dataclass
class Study:
    """The jobs of ``hapg compare`` and where they go."""

    out: Path
    jobs: list[Job] = field(default_factory=list)


def plan_study(
    envs: Sequence[str],
    algos: Sequence[str],
    seeds: Sequence[int],
    out: str | Path,
    *,
    preset: str | None = None,
    total_steps: int | Mapping[str, int] | None = None,
    settings: dict[str, Any] | None = None,
) -> Study:
    """Every (env, algo, seed) job, with its settings checked now rather than mid-study.

    ``total_steps`` is every run's budget, or a budget per env name (the envs it leaves out,
    like None, get their preset's). A folder that already holds a run with other settings is
    an error naming it: resuming it would mix two studies.
    """
    if not envs or not algos or not seeds:
        raise ValueError("compare: expected at least one env, one algorithm and one seed")
    overrides = dict(settings or {})
    overrides.setdefault("workers", 0)  # parallel across jobs, not within one
    # A setting applies to the methods that use it; one that none of them uses is a mistake.
    per_algo = {algo: settings_for(algo, overrides) for algo in algos}
    unused = sorted(set(overrides) - {k for s in per_algo.values() for k in s})
    if unused:
        raise ValueError(
            f"{', '.join(unused)}: not a setting of any method of the study ({', '.join(algos)})"
        )
    study = Study(Path(out))
    for env in envs:
        label = (task_name(env) or env).replace("/", "_")
        budget = total_steps.get(env) if isinstance(total_steps, Mapping) else total_steps
        for algo in algos:
            algo_overrides = per_algo[algo]
            if budget is not None:
                algo_overrides = {**algo_overrides, "total_steps": budget}
            for seed in seeds:
                config = make_config(env, algo, preset=preset, seed=seed, **algo_overrides)
                run_dir = study.out / f"{label}-{config.method}-seed{seed}"
                if any(job.run_dir == run_dir for job in study.jobs):
                    # Two jobs in one folder would write one progress.csv at once.
                    raise ValueError(
                        f"compare: {run_dir.name} is in the study twice (an env, method or "
                        "seed given twice, or two names of one env)"
                    )
                _check_same_settings(run_dir, config)
                study.jobs.append(Job(config, run_dir))
    return study


def _check_same_settings(run_dir: Path, config: RunConfig) -> None:
    path = run_dir / "config.json"
    if not path.exists():
        return
    try:
        existing = json.loads(path.read_text())["config"]
    except (OSError, ValueError, KeyError) as e:
        raise ValueError(f"{path}: cannot read the run's settings ({e})") from None
    # A run made before the methods shared the axes has its method's own (RunConfig.from_dict).
    if isinstance(existing, dict) and "correction" not in existing:
        try:
            defaults = setting_defaults()
            known = {k: v for k, v in existing.items() if k in defaults or k in ("env", "algo")}
            existing = RunConfig.from_dict(known).to_dict()
        except (TypeError, ValueError):
            pass  # compared as it is: the mismatch names what differs
    mismatched = differing_settings(
        existing if isinstance(existing, dict) else {}, config.to_dict()
    )
    if mismatched:
        raise ValueError(
            f"{run_dir} holds a run with other settings ({', '.join(mismatched)}); "
            "use another --out, or the settings it was started with"
        )


def _ignore_stops() -> None:
    """A pool worker ignores Ctrl-C and SIGTERM while it has no job (the pool's initializer).
    Otherwise a Ctrl-C in the terminal, which reaches every process of the group, would kill
    an idle worker; the pool would count as broken and terminate the busy ones before they
    saved their checkpoints. :func:`_run_pool_job` turns both on for the length of a job."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


def _run_pool_job(job: Job) -> JobResult:
    """:func:`run_job` in a worker of the local pool: a Ctrl-C or a SIGTERM during the job
    stops it as Ctrl-C stops a run, with its checkpoint saved."""
    signal.signal(signal.SIGINT, signal.default_int_handler)
    terminate_as_interrupt()
    try:
        return run_job(job)
    finally:
        _ignore_stops()


def run_job(job: Job) -> JobResult:
    """Run (or resume, or skip) one job in this process; errors come back in the result.

    A run that stops on a :class:`hapg.TrainingError` (a number gone bad, such as an
    importance log-weight past ``max_log_weight``) is a result of the study, not a failure of
    it: the job writes ``stopped.json`` into its folder (the error and the probes reached) and
    reports "stopped", and a re-run of the study skips it, since resuming would stop at the
    same iteration again, bit for bit.
    """
    return replace(_run_job(job), run_dir=str(job.run_dir))


def _run_job(job: Job) -> JobResult:
    import hapg

    hapg.set_num_threads(1)  # one core per job: the jobs are the parallelism
    started = time.perf_counter()
    checkpoint = job.run_dir / CHECKPOINT_NAME
    stopped = job.run_dir / STOPPED_NAME
    algo = None
    try:
        if stopped.exists():
            return JobResult(
                job.label, "skipped", int(json.loads(stopped.read_text())["num_timesteps"])
            )
        if checkpoint.exists():
            _, meta = load_checkpoint(checkpoint)
            if int(meta["num_timesteps"]) >= job.config.total_steps:
                return JobResult(job.label, "skipped", int(meta["num_timesteps"]))
            algo = hapg.load(job.run_dir)
            algo.verbose = 0
        else:
            from hapg.algos import ALGORITHMS

            algo = ALGORITHMS[job.config.algo].from_config(job.config, job.run_dir, verbose=0)
        algo.learn(job.config.total_steps)
    except hapg.TrainingError as e:
        error = f"{e}".strip()
        if algo is None:  # cannot happen (learn raises it), but never a bare traceback
            return JobResult(
                job.label, "failed", seconds=time.perf_counter() - started, error=error
            )
        try:
            tmp = stopped.with_name(stopped.name + ".tmp")
            tmp.write_text(json.dumps({"error": error, "num_timesteps": algo.num_timesteps}) + "\n")
            tmp.replace(stopped)
        except OSError as write_error:
            return JobResult(
                job.label, "failed", seconds=time.perf_counter() - started,
                error=f"{error}; and {stopped} could not be written ({write_error})",
            )  # fmt: skip
        return JobResult(
            job.label, "stopped", algo.num_timesteps, time.perf_counter() - started,
            algo.last_log.get("rollout/ep_rew_mean"), error,
        )  # fmt: skip
    except Exception as e:  # one failed job must not stop the others
        return JobResult(
            job.label, "failed", seconds=time.perf_counter() - started, error=f"{e}".strip()
        )
    return JobResult(
        job.label,
        "done",
        algo.num_timesteps,
        time.perf_counter() - started,
        algo.last_log.get("rollout/ep_rew_mean"),
    )


def run_study(
    study: Study,
    *,
    backend: str = "local",
    jobs: int | None = None,
    address: str | None = None,
    on_result: Callable[[JobResult], None] | None = None,
    summaries: str | Path | None = None,
) -> list[JobResult]:
    """Run every job of ``study``; returns their results in the study's order.

    With ``summaries``, each job that finishes (or stops on a TrainingError, or was finished
    already) gets its summary written there (:mod:`hapg.summaries`) as soon as it reports,
    under its job's ``method`` name.

    ``backend="local"`` runs ``jobs`` processes at once (default: the number of cores);
    ``"ray"`` submits each job as a Ray task (one CPU each) to the cluster at ``address``, or
    to a Ray instance started on this machine when there is none. With Ray, ``study.out``
    must be on a file system that every node sees, and the driver should not run from a
    source checkout of hapg: Ray's workers put the driver's working folder first on their
    import path, and would import that checkout instead of the installed package. ``jobs``
    with Ray is the CPU count of a Ray instance started here (default: every core). A job
    whose Ray worker dies is retried as Ray retries any task (three times by default; a
    retry resumes from the job's checkpoint, if it wrote one), and then reported failed;
    Ctrl-C or SIGTERM stops the running jobs with their checkpoints saved, as with the
    local backend.
    """
    exit_if_a_worker_imports_main()  # before the study's folder is touched
    if backend not in BACKENDS:
        raise ValueError(f"backend: expected one of {BACKENDS}, got {backend!r}")
    if jobs is not None and jobs < 1:
        raise ValueError(f"jobs: expected 1 or more, got {jobs}")
    if summaries is not None:
        _check_summaries(study, Path(summaries))
    study.out.mkdir(parents=True, exist_ok=True)
    _record_jobs(study)
    callback = on_result or (lambda result: None)
    by_folder = {str(job.run_dir): job for job in study.jobs}

    def report(result: JobResult) -> JobResult:
        if summaries is not None and result.status in ("done", "skipped", "stopped"):
            job = by_folder[result.run_dir]
            try:
                write_summary(job.run_dir, summaries, job.method, job.config.total_steps)
            except (ValueError, OSError) as e:
                result = replace(result, status="failed", error=f"no summary: {e}")
        callback(result)
        return result

    if backend == "ray":
        results = _run_ray(study.jobs, address, jobs, report)
    else:
        results = _run_local(study.jobs, jobs or mp.cpu_count(), report)
    order = {str(job.run_dir): i for i, job in enumerate(study.jobs)}
    return sorted(results, key=lambda r: order[r.run_dir])


def _check_summaries(study: Study, summaries: Path) -> None:
    """Refuse a summaries folder that the study's report would read twice, or in which two of
    its jobs would write one file."""
    out = study.out.resolve()
    where = summaries.resolve()
    if where == out or out in where.parents:
        raise ValueError(
            f"summaries: {summaries} is inside the study folder {study.out}, where hapg plot "
            "would find each run twice (its folder and its summary); put them elsewhere"
        )
    seen: dict[Path, Job] = {}
    for job in study.jobs:
        key = {"env": job.config.env, "method": job.method or job.config.method}
        path = summary_path(summaries, {**key, "seed": job.config.seed})
        if path in seen:
            raise ValueError(
                f"summaries: {seen[path].run_dir} and {job.run_dir} would both be {path.name}; "
                "give each configuration its own method name"
            )
        seen[path] = job


def _record_jobs(study: Study) -> None:
    """Add the study's jobs to DIR/study.json, which lists every job ever run into DIR (two
    studies can share a folder, e.g. HAPG with and without an option)."""
    path = study.out / "study.json"
    jobs: dict[str, Any] = {}
    if path.exists():
        try:
            jobs = {job["run_dir"]: job["config"] for job in json.loads(path.read_text())["jobs"]}
        except (ValueError, KeyError, TypeError) as e:
            raise ValueError(f"{path}: not a study record ({e})") from None
    # Keyed by the folder within the study: a study may file configurations in subfolders.
    jobs |= {_relative(job.run_dir, study.out): job.config.to_dict() for job in study.jobs}
    records = [{"run_dir": name, "config": config} for name, config in sorted(jobs.items())]
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps({"jobs": records}, indent=2) + "\n")
    tmp.replace(path)


def _relative(run_dir: Path, out: Path) -> str:
    try:
        return str(run_dir.relative_to(out))
    except ValueError:
        return str(run_dir)


def _run_local(
    jobs: list[Job], n_processes: int, report: Callable[[JobResult], JobResult]
) -> list[JobResult]:
    if n_processes == 1:
        import hapg

        threads = hapg.num_threads()  # run_job sets 1; this process is the caller's
        results = []
        try:
            for job in jobs:
                results.append(report(run_job(job)))
        finally:
            hapg.set_num_threads(threads)
        return results
    context = worker_context()
    results = []
    queue = collections.deque(jobs)
    while True:  # a new pool after one whose process died, until the queue is empty
        broken = _run_pool(queue, n_processes, context, report, results)
        if not broken:
            return results


def _run_pool(
    queue: collections.deque[Job],
    n_processes: int,
    context: Any,
    report: Callable[[JobResult], JobResult],
    results: list[JobResult],
) -> bool:
    """Run jobs from ``queue`` on one pool, appending their results; returns whether the pool
    broke (a worker process died: a crash, or the machine's out-of-memory killer).

    The jobs that were running then come back as failed: the one whose process died, and
    the others, which the pool stopped (each saved its checkpoint on the pool's SIGTERM, so a
    re-run of the study resumes them). The caller goes on with a new pool.
    """
    with ProcessPoolExecutor(n_processes, mp_context=context, initializer=_ignore_stops) as pool:
        # At most one job per process is ever submitted: the pool moves submitted jobs into
        # its call queue ahead of time, where a Ctrl-C can no longer cancel them, and its
        # workers would start them after the interrupt.
        pending: dict[Future[JobResult], Job] = {}
        broken = False

        def submit_next() -> None:
            nonlocal broken
            if broken or not queue:
                return
            job = queue.popleft()
            try:
                pending[pool.submit(_run_pool_job, job)] = job
            except BrokenProcessPool:  # it broke since: the job goes to the next pool
                queue.appendleft(job)
                broken = True

        for _ in range(n_processes):
            submit_next()
        try:
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for future in done:
                    job = pending.pop(future)
                    try:
                        result = future.result()
                    except BrokenProcessPool:
                        _refuse_an_unguarded_script(pool)
                        broken = True
                        result = JobResult(
                            job.label, "failed", run_dir=str(job.run_dir),
                            error="its process died (a crash or out of memory) or was stopped "
                            "with one that did; run the study again to resume it",
                        )  # fmt: skip
                    results.append(report(result))
                    submit_next()
        except KeyboardInterrupt as interrupt:
            # A Ctrl-C in a terminal reaches the jobs too, and each saves a checkpoint of its
            # last complete iteration; queued jobs never start. A SIGTERM to this process
            # alone (Terminated) is passed on to them as that same Ctrl-C, so that none is
            # left running with nobody to collect it.
            for future in pending:
                future.cancel()
            if isinstance(interrupt, Terminated):
                for process in list(getattr(pool, "_processes", {}).values()):
                    with contextlib.suppress(OSError):
                        os.kill(process.pid, signal.SIGINT)
            raise
    return broken


def _refuse_an_unguarded_script(pool: ProcessPoolExecutor) -> None:
    """A RuntimeError if the pool broke because its processes found the main script unguarded
    (see hapg.sampling.worker_context): every new pool would break the same way. The pool's
    processes are read from its ``_processes``, a private attribute that CPython has had since
    the executor was added; without it, the pool counts as broken by a crash."""
    processes = getattr(pool, "_processes", None) or {}
    if any(p.exitcode == UNGUARDED_EXIT for p in processes.values()):
        reason = worker_exit_reason(UNGUARDED_EXIT, in_process="run the study with jobs=1")
        raise RuntimeError(f"a study's job process ended: {reason}")


def _run_ray(
    jobs: list[Job],
    address: str | None,
    n_jobs: int | None,
    report: Callable[[JobResult], JobResult],
) -> list[JobResult]:
    try:
        import ray
    except ImportError:
        raise RuntimeError("backend ray: needs the ray package (pip install 'hapg[ray]')") from None
    started_here = not ray.is_initialized()
    if started_here:
        # ray.init puts in its own SIGTERM handler, which exits the driver without the jobs
        # saving their checkpoints; a handler of the caller's (such as hapg compare's
        # terminate_as_interrupt: stop as Ctrl-C does) must stay.
        handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
        # A Ray instance started here takes n_jobs CPUs (all of them by default); a cluster's
        # count is the cluster's (and Ray refuses num_cpus when it joins one, which it does
        # for an address, or for RAY_ADDRESS in the environment).
        starts_one = address is None and not os.environ.get("RAY_ADDRESS")
        ray.init(
            address=address,
            num_cpus=n_jobs if starts_one else None,
            include_dashboard=False,
            log_to_driver=False,
        )
        if threading.current_thread() is threading.main_thread():
            for signum, handler in handlers.items():
                if callable(handler):
                    signal.signal(signum, handler)
    try:
        remote = ray.remote(num_cpus=1)(run_job)
        job_of = {remote.remote(job): job for job in jobs}
        pending = list(job_of)
        results = []
        try:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                for ref in done:
                    try:
                        result = ray.get(ref)
                    except ray.exceptions.RayError as e:
                        # Its worker died (a segfault, the out-of-memory killer, a lost node):
                        # that job failed, and the others go on, as with the local backend.
                        job = job_of[ref]
                        result = JobResult(
                            job.label, "failed", error=_ray_failure(e), run_dir=str(job.run_dir)
                        )
                    results.append(report(result))
        except KeyboardInterrupt:
            # Ray delivers a KeyboardInterrupt to each running job, which saves its
            # checkpoint as a Ctrl-C does; those not started yet never start. The wait lets
            # the running ones save before the instance is shut down under them.
            for ref in pending:
                ray.cancel(ref)
            ray.wait(pending, num_returns=len(pending), timeout=RAY_CANCEL_SECONDS)
            raise
        return results
    finally:
        if started_here:
            ray.shutdown()


def _ray_failure(error: Exception) -> str:
    """One line for a Ray task that did not come back: what Ray says happened to it."""
    kind = type(error).__name__
    first = next((line.strip() for line in str(error).splitlines() if line.strip()), "")
    return f"its Ray task failed ({kind}: {first}); run the study again to resume it"
