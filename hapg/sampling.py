"""Run trajectories with a Rust-core policy on Gymnasium envs, in worker processes.

Each worker owns one env and one copy of the policy. Per call, only θ (and, for HAPG's inner
batches, a direction v) goes out, and one flat :class:`~hapg.batch.Batch` per worker comes
back: :meth:`Sampler.sample` returns them end to end, :meth:`Sampler.sample_parts` one by one,
and :meth:`Sampler.submit` with :meth:`Sampler.collect` lets the caller work while the workers
step.

Counting, as the paper counts system probes. Every ``env.step`` is a system probe, and a
batch is made of complete trajectories: a worker starts episodes until its share of the probe
budget is reached, then finishes the one in flight. A trajectory ends at ``terminated``, at
``truncated``, or at the horizon H, and is never bootstrapped.

Seeding. Call k of stream s gives worker w the random streams of
``SeedSequence(seed, spawn_key=(s, k, w))``: one seeds the env's first reset of the call, one
the action space, one the policy's noise and one the interpolation points. A batch is therefore
a function of (seed, stream, k, worker count, θ, v) alone, bit for bit, and a checkpoint only
has to hold the call counters.

Actions. Gaussian actions are clipped to the action space's bounds when the env is stepped; the
batch keeps the unclipped sample, whose log-prob is the one the estimators need (as garage does).

Worker processes start with ``forkserver`` where it exists, else ``spawn`` (a ``fork`` after the
Rust thread pool exists can deadlock). As with any such pool, a script that creates a sampler
with workers must guard its entry point with ``if __name__ == "__main__":``. Each worker's Rust
thread pool is sized to one thread.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import pickle
import signal
import sys
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from hapg._core import CategoricalStepper, GaussianStepper, NonFiniteObservation
from hapg.batch import Batch
from hapg.policies import GaussianMLPPolicy, Policy

EnvSource = str | Callable[[], gym.Env]


class EnvError(ValueError):
    """An env that hapg cannot train on (unknown id, unsupported spaces, no horizon)."""


def make_env(env: EnvSource, horizon: int | None = None) -> gym.Env:
    """Build an env from a registered id (with its time limit set to ``horizon``) or a factory."""
    if isinstance(env, str):
        import hapg.envs  # noqa: F401  (registers the continuous cart-pole)

        try:
            return gym.make(env, max_episode_steps=horizon)
        except gym.error.Error as e:
            raise EnvError(f"env: cannot make {env!r}: {e}") from None
        except ImportError as e:  # the module of a "module:id" name
            raise EnvError(f"env: cannot make {env!r}: {e}") from None
    if callable(env):
        made = env()
        if not isinstance(made, gym.Env):
            raise EnvError(f"env: the factory returned {type(made).__name__}, not a gymnasium.Env")
        return made
    raise EnvError(f"env: expected an env id or a factory, got {type(env).__name__}")


class _Borrowed(gym.Wrapper):
    """The caller's own env instance, which hapg uses but does not close."""

    def close(self) -> None:
        pass


class _TheEnv:
    """A factory that returns one given env instance (``workers=0`` only: it cannot be copied
    into worker processes). The instance stays the caller's: hapg never closes it."""

    def __init__(self, env: gym.Env) -> None:
        self.env = env

    def __call__(self) -> gym.Env:
        return _Borrowed(self.env)


def made_by(source: EnvSource) -> str:
    """How a run's envs are made: "id", "factory" or "instance" (for the checkpoint, so that a
    run made from a factory or an instance is not resumed on its id's plain env)."""
    if isinstance(source, str):
        return "id"
    return "instance" if isinstance(source, _TheEnv) else "factory"


def env_source(env: Any, workers: int) -> tuple[str, EnvSource, int | None]:
    """What an algorithm was given as its env, checked: ``(the name config.json records, what
    the sampler builds envs from, the env's own time limit or None)``.

    ``env`` is a Gymnasium id (``"Walker2d-v5"``, or ``"module:id"``, whose module is imported
    first, as ``gymnasium.make`` does), a factory (a picklable callable that returns a
    ``gymnasium.Env``, so that worker processes can build their own), or a ``gymnasium.Env``
    instance, with ``workers=0`` only.
    """
    if isinstance(env, str):
        return env, env, None
    if isinstance(env, gym.Env):
        if workers != 0:
            raise ValueError(
                "env: an env instance can only be sampled in this process (workers=0); pass "
                "workers=0, or an env id or a factory so that each worker builds its own"
            )
        return _env_name(env, type(env.unwrapped).__name__), _TheEnv(env), _time_limit(env)
    if callable(env):
        if workers != 0:
            try:
                pickle.dumps(env)
            except Exception as e:
                raise ValueError(
                    f"env: the factory {env!r} cannot be sent to the worker processes ({e}); "
                    "use a module-level function, or workers=0"
                ) from None
        made = make_env(env)
        try:
            name = getattr(env, "__qualname__", type(env).__name__)
            return (
                _env_name(made, f"{getattr(env, '__module__', '')}:{name}"),
                env,
                _time_limit(made),
            )
        finally:
            made.close()
    raise ValueError(
        "env: expected a Gymnasium env id (str), a factory that returns a gymnasium.Env, or a "
        f"gymnasium.Env instance (with workers=0); got {type(env).__name__}"
    )


def _env_name(env: gym.Env, fallback: str) -> str:
    return env.spec.id if env.spec is not None else fallback


def _time_limit(env: gym.Env) -> int | None:
    """The env's own episode limit: its spec's, or a TimeLimit wrapper's (which a hand-built
    ``TimeLimit(MyEnv(), 50)`` has without a spec)."""
    if env.spec is not None and env.spec.max_episode_steps is not None:
        return env.spec.max_episode_steps
    layer: Any = env
    while isinstance(layer, gym.Wrapper):
        limit = getattr(layer, "_max_episode_steps", None)  # TimeLimit's own attribute
        if isinstance(layer, gym.wrappers.TimeLimit) and isinstance(limit, int):
            return limit
        layer = layer.env
    return None


@dataclass(frozen=True)
class EnvInfo:
    """What the algorithms need to know about an env before sampling from it."""

    obs_dim: int
    discrete: bool
    act_dim: int  # action width, or the number of actions of a Discrete space
    horizon: int
    # A Box action space's bounds, which the env's actions are clipped to (None if Discrete).
    action_low: NDArray[np.float64] | None = None
    action_high: NDArray[np.float64] | None = None


def describe_env(env: gym.Env, horizon: int | None) -> EnvInfo:
    """Check that ``env`` has a flat Box observation and a Box or Discrete action space."""
    obs_space, act_space = env.observation_space, env.action_space
    if not isinstance(obs_space, gym.spaces.Box) or len(obs_space.shape) != 1:
        raise EnvError(f"env: expected a 1-D Box observation space, got {obs_space}")
    if horizon is None:
        horizon = env.spec.max_episode_steps if env.spec is not None else None
        if horizon is None:
            raise EnvError("horizon: the env has no time limit; pass a horizon")
    if horizon < 1:
        raise EnvError(f"horizon: expected a positive step count, got {horizon}")
    if isinstance(act_space, gym.spaces.Discrete):
        if act_space.start != 0:
            raise EnvError("env: Discrete action spaces must start at 0")
        return EnvInfo(obs_space.shape[0], True, int(act_space.n), horizon)
    if isinstance(act_space, gym.spaces.Box) and len(act_space.shape) == 1:
        low, high = (np.asarray(b, dtype=np.float64) for b in (act_space.low, act_space.high))
        return EnvInfo(obs_space.shape[0], False, act_space.shape[0], horizon, low, high)
    raise EnvError(f"env: expected a Box or Discrete action space, got {act_space}")


@dataclass
class RolloutStats:
    """Where a worker's time went during one call."""

    env_seconds: float = 0.0  # inside env.step and env.reset
    total_seconds: float = 0.0


def rollout(
    env: gym.Env,
    policy: Policy,
    horizon: int,
    n_probes: int,
    theta: NDArray[np.float64],
    direction: NDArray[np.float64] | None,
    seed_seq: np.random.SeedSequence,
) -> tuple[Batch, RolloutStats]:
    """Complete trajectories totalling at least ``n_probes`` steps, on one env.

    Without ``direction`` every trajectory runs at ``theta``. With it, trajectory j runs at
    θ + a_j v with its own a_j ~ U[0, 1], recorded in ``Batch.alphas``.
    """
    started = time.perf_counter()
    # Children by explicit key, not seed_seq.spawn(), which would change seed_seq itself.
    env_ss, space_ss, noise_ss, alpha_ss = (
        np.random.SeedSequence(seed_seq.entropy, spawn_key=(*seed_seq.spawn_key, i))
        for i in range(4)
    )
    noise_rng = np.random.Generator(np.random.PCG64(noise_ss))
    alpha_rng = np.random.Generator(np.random.PCG64(alpha_ss))
    env.action_space.seed(int(space_ss.generate_state(1)[0]))
    reset_seed: int | None = int(env_ss.generate_state(1)[0])

    space = env.action_space
    capacity = n_probes + horizon
    # The episodes run in the core (the steppers' episode): a step keeps the observation,
    # draws the action and keeps it for the batch; a Gaussian policy's action is given to the
    # env clipped to its bounds, a categorical one's as an int.
    stepper: GaussianStepper | CategoricalStepper
    if isinstance(policy, GaussianMLPPolicy):
        if not isinstance(space, gym.spaces.Box):
            raise EnvError(f"a Gaussian policy needs a Box action space; the env's is {space}")
        low = np.asarray(space.low, dtype=np.float64)
        high = np.asarray(space.high, dtype=np.float64)
        stepper = policy.stepper(noise_rng, low, high, capacity)
    else:
        if not isinstance(space, gym.spaces.Discrete):
            raise EnvError(
                f"a categorical policy needs a Discrete action space; the env's is {space}"
            )
        stepper = policy.stepper(noise_rng, capacity)
    rewards: list[NDArray[np.float64]] = []
    lengths: list[int] = []
    terminated_flags: list[bool] = []
    alphas: list[float] = []
    env_seconds = 0.0  # inside env.step and env.reset: the simulator's share of the time
    policy.set_params(theta)
    n = 0
    while n < n_probes:
        if direction is not None:
            alpha = float(alpha_rng.random())
            alphas.append(alpha)
            policy.set_params_along(theta, direction, alpha)
        t0 = time.perf_counter()
        obs, _ = env.reset(seed=reset_seed)
        env_seconds += time.perf_counter() - t0
        reset_seed = None  # later resets continue the env's own stream, as Gymnasium intends
        episode_rewards, ended_by_termination, stepping = stepper.episode(env.step, obs, horizon)
        env_seconds += stepping
        rewards.append(episode_rewards)
        lengths.append(len(episode_rewards))
        terminated_flags.append(ended_by_termination)
        n += len(episode_rewards)
    obs_rows, actions = stepper.take()
    batch = Batch(
        obs=obs_rows,
        actions=actions,
        rewards=np.concatenate(rewards) if rewards else np.zeros(0),
        lengths=np.array(lengths, dtype=np.int64),
        terminated=np.array(terminated_flags, dtype=bool),
        alphas=np.array(alphas) if direction is not None else None,
    )
    return batch, RolloutStats(env_seconds, time.perf_counter() - started)


def _worker_main(conn: Connection, env: EnvSource, horizon: int, policy: Policy) -> None:
    """A worker's loop: build the env once, then answer ``sample`` requests until ``close``."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the main process's to handle
    import hapg

    hapg.set_num_threads(1)
    try:
        made = make_env(env, horizon)
    except Exception as e:  # reported to the main process, which raises it
        conn.send(("error", f"{type(e).__name__}: {e}"))
        return
    conn.send(("ready", None))
    while True:
        message = conn.recv()
        if message[0] == "close":
            break
        _, n_probes, theta, direction, seed_seq = message
        try:
            conn.send(("ok", rollout(made, policy, horizon, n_probes, theta, direction, seed_seq)))
        except NonFiniteObservation as e:  # the env's doing, not a failure of the worker
            conn.send(("bad_observation", str(e)))
        except Exception:
            conn.send(("error", traceback.format_exc()))
    made.close()


def exit_if_a_worker_imports_main() -> None:
    """Ends this process at once, with :data:`UNGUARDED_EXIT`, if it is a worker process
    still importing the main script.

    Worker processes (``forkserver`` or ``spawn``) start by importing the main script afresh.
    A script that trains at its top level, without ``if __name__ == "__main__":``, would then
    start training again inside each worker, writing to the run's folder, and multiprocessing
    would stop it with a long traceback that does not name the cause. hapg calls this where
    training and studies start, before they write anything; the main process's error then
    explains the exit code (:func:`worker_exit_reason`).
    """
    if getattr(mp.current_process(), "_inheriting", False):  # multiprocessing's own test
        os._exit(UNGUARDED_EXIT)


def worker_context() -> Any:
    """The multiprocessing context that hapg's worker processes start in: ``forkserver`` where
    it exists, else ``spawn``."""
    exit_if_a_worker_imports_main()
    method = "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"
    return mp.get_context(method)


# The exit code of a worker that found itself importing an unguarded main script: EX_CONFIG
# of sysexits.h, a code that neither a signal nor an uncaught Python error gives.
UNGUARDED_EXIT = 78

# What to do about an unguarded main script, for the errors that suspect one.
GUARD_ADVICE = 'train under `if __name__ == "__main__":` (see the getting-started guide)'


def worker_exit_reason(exitcode: int | None, in_process: str = "pass workers=0") -> str:
    """Why a worker process that ended with ``exitcode`` ended, for an error message;
    ``in_process`` says how to run without worker processes."""
    if exitcode == UNGUARDED_EXIT:
        script = getattr(sys.modules.get("__main__"), "__file__", None) or "the main script"
        return (
            f"it imported {script}, which starts training when it is imported: "
            f"{GUARD_ADVICE}, or {in_process}"
        )
    if exitcode is None:
        return "it closed its pipe and was still running 5 s later"
    if exitcode < 0:
        return f"it was killed by signal {-exitcode}"
    return f"its exit code was {exitcode}"


class WorkerError(RuntimeError):
    """A worker process failed; the message carries its traceback."""


@dataclass
class _Submitted:
    """A call that :meth:`Sampler.submit` started and :meth:`Sampler.collect` has not returned."""

    started: float
    stream: int
    call: int
    n_shares: int
    active: list[int]
    first_seed: np.random.SeedSequence
    # The call's arguments (copies): without workers it runs in collect().
    n_probes: int
    theta: NDArray[np.float64]
    direction: NDArray[np.float64] | None


class Sampler:
    """Samples batches of complete trajectories at given parameters, with ``workers`` processes.

    ``workers=0`` samples in the calling process, with the same streams as ``workers=1``.
    """

    def __init__(
        self,
        env: EnvSource,
        policy: Policy,
        *,
        horizon: int,
        seed: int,
        workers: int = 2,
    ) -> None:
        # What close() reads, first, so that a sampler refused below still closes quietly.
        self._submitted: _Submitted | None = None
        self._conns: list[Connection] = []
        self._procs: list[Any] = []
        self._local_env: gym.Env | None = None
        self._closed = False
        if workers < 0:
            raise ValueError(f"workers: expected 0 or more, got {workers}")
        self.env_source = env
        self.horizon = horizon
        self.seed = seed
        self.n_workers = workers
        self.calls: dict[int, int] = {}
        self.last_stats: list[RolloutStats] = []
        # Wall time from each call's submit() to the end of its collect() (other work the
        # caller did in between included), and the part of it the workers spent in env.step
        # and env.reset (the mean over the workers of each call).
        self.sample_seconds = 0.0
        self.env_seconds = 0.0
        # The part of sample()'s wall time that a worker, on average, spent done and waiting
        # for the slowest (max − mean of their rollout times): each finishes the trajectory in
        # flight when its share is reached, so shares end unevenly.
        self.tail_seconds = 0.0
        # The env time of each call's slowest worker, whose steps the call waited for: the
        # part of sample()'s wall time that the run spent stepping an env on its critical path.
        self.critical_env_seconds = 0.0
        self._policy = policy
        self._closed_by = "close() was called"  # why it is closed, for a later submit()
        if workers == 0:
            self._local_env = make_env(env, horizon)
            return
        ctx = worker_context()
        try:
            for _ in range(workers):
                parent, child = ctx.Pipe()
                proc = ctx.Process(
                    target=_worker_main, args=(child, env, horizon, policy), daemon=True
                )
                proc.start()
                child.close()
                self._conns.append(parent)
                self._procs.append(proc)
        except (EOFError, OSError) as e:
            # The start method's own server process failed. Newer CPythons have the
            # forkserver import the main script too, and an unguarded one ends it.
            self.close()
            self._closed_by = (
                f"the sampler's worker processes could not start ({type(e).__name__}: {e}); "
                f"if the main script trains when it is imported, {GUARD_ADVICE}"
            )
            raise WorkerError(self._closed_by) from None
        for conn in self._conns:
            self._receive(conn)

    def _receive(self, conn: Connection) -> Any:
        try:
            status, payload = conn.recv()
        except EOFError:
            proc = self._procs[self._conns.index(conn)] if conn in self._conns else None
            if proc is not None:
                proc.join(timeout=5.0)
            reason = worker_exit_reason(proc.exitcode if proc is not None else None)
            self.close()
            self._closed_by = f"a sampler worker exited unexpectedly ({reason})"
            raise WorkerError(self._closed_by) from None
        if status == "error":
            self.close()
            self._closed_by = f"a sampler worker failed:\n{payload}"
            raise WorkerError(self._closed_by)
        if status == "bad_observation":
            self.close()
            self._closed_by = payload
            raise NonFiniteObservation(payload)
        return payload

    def sample(
        self,
        n_probes: int,
        theta: NDArray[np.float64],
        direction: NDArray[np.float64] | None = None,
        *,
        stream: int = 0,
    ) -> Batch:
        """Complete trajectories totalling at least ``n_probes`` env steps.

        Trajectories run at ``theta``, or, given ``direction`` v, each at its own θ + a_j v
        with a_j ~ U[0, 1]. ``stream`` keeps separate call counters, so that extra batches
        (diagnostics, say) do not shift the training's random streams. To work on each
        worker's part while the others still step, use :meth:`sample_parts`.
        """
        return Batch.concatenate(self.sample_parts(n_probes, theta, direction, stream=stream))

    def sample_parts(
        self,
        n_probes: int,
        theta: NDArray[np.float64],
        direction: NDArray[np.float64] | None = None,
        *,
        stream: int = 0,
        on_early_part: Callable[[int, Batch], None] | None = None,
    ) -> list[Batch]:
        """:meth:`sample`'s batch as the workers' parts, in worker order (one part without
        workers); :meth:`sample` returns their concatenation. The same as :meth:`submit`
        then :meth:`collect`."""
        self.submit(n_probes, theta, direction, stream=stream)
        return self.collect(on_early_part)

    def submit(
        self,
        n_probes: int,
        theta: NDArray[np.float64],
        direction: NDArray[np.float64] | None = None,
        *,
        stream: int = 0,
    ) -> None:
        """Start :meth:`sample_parts`'s call and return at once; :meth:`collect` returns its
        parts. The workers step while the caller does other work (the algorithms log the
        iteration that chose this batch). One call is out at a time; without workers, the
        trajectories run in :meth:`collect`.
        """
        if n_probes < 1:
            raise ValueError(f"n_probes: expected a positive number of steps, got {n_probes}")
        if self._submitted is not None:
            raise RuntimeError("sampler: a batch is out already; collect it first")
        if self._closed or (self.n_workers > 0 and not self._conns):
            raise WorkerError(f"the sampler is closed: {self._closed_by}")
        started = time.perf_counter()
        call = self.calls.get(stream, 0)
        shares = [n_probes // max(self.n_workers, 1)] * max(self.n_workers, 1)
        for w in range(n_probes % max(self.n_workers, 1)):
            shares[w] += 1
        seeds = [
            np.random.SeedSequence(self.seed, spawn_key=(stream, call, w))
            for w in range(len(shares))
        ]
        active = [w for w, share in enumerate(shares) if share > 0]
        if self._local_env is None:
            try:
                for w in active:
                    self._conns[w].send(("sample", shares[w], theta, direction, seeds[w]))
            except OSError:  # a worker died: the others may have started, so stop them all
                self.close()
                self._closed_by = "a sampler worker exited unexpectedly"
                raise WorkerError(self._closed_by) from None
        self.calls[stream] = call + 1
        self._submitted = _Submitted(
            started,
            stream,
            call,
            len(shares),
            active,
            seeds[0],
            n_probes,
            theta.copy(),  # copies: the caller may change its arrays before collect()
            None if direction is None else direction.copy(),
        )

    def is_out(
        self,
        n_probes: int,
        theta: NDArray[np.float64],
        direction: NDArray[np.float64] | None = None,
        *,
        stream: int = 0,
    ) -> bool:
        """Whether the batch that is out is this call's, to the bit."""
        out = self._submitted
        if out is None or (out.n_probes, out.stream) != (n_probes, stream):
            return False
        if (out.direction is None) != (direction is None):
            return False
        if out.direction is not None and direction is not None:
            if not np.array_equal(out.direction, direction):
                return False
        return bool(np.array_equal(out.theta, theta))

    def discard(self) -> None:
        """Wait for the batch that is out, drop it and take its call back, so that the next
        call gets its seeds (the algorithms resubmit when a callback changed the state that
        chose it)."""
        out = self._submitted
        if out is None:
            return
        if self._local_env is None:
            self._collect(out.active, None)
        self._submitted = None
        self.calls[out.stream] = out.call

    @property
    def busy(self) -> bool:
        """Whether a batch was submitted and has not been returned by :meth:`collect`."""
        return self._submitted is not None

    def collect(self, on_early_part: Callable[[int, Batch], None] | None = None) -> list[Batch]:
        """The parts of the batch that :meth:`submit` started, in worker order.

        ``on_early_part(i, part)`` is called for each part (``i`` its place in the returned
        list) that comes back while another worker still runs the last trajectory of its
        share, in the order they come back. A core is idle then, and the caller can start on
        that part (the algorithms weigh and sum it there). Parts that come back last are not
        passed to it.
        """
        submitted = self._submitted
        if submitted is None:
            raise RuntimeError("sampler: no batch was submitted")
        if self._local_env is not None:
            try:
                results = [
                    rollout(
                        self._local_env,
                        self._policy,
                        self.horizon,
                        submitted.n_probes,
                        submitted.theta,
                        submitted.direction,
                        submitted.first_seed,
                    )
                ]
            finally:
                self._submitted = None
        else:
            # Still out until every part is in: a close() on the way (Ctrl-C, an error in
            # on_early_part) stops the workers without waiting for them.
            results = self._collect(submitted.active, on_early_part)
        self._submitted = None
        self.last_stats = [stats for _, stats in results]
        self.sample_seconds += time.perf_counter() - submitted.started
        self.env_seconds += sum(s.env_seconds for s in self.last_stats) / submitted.n_shares
        totals = [s.total_seconds for s in self.last_stats]
        self.tail_seconds += max(totals) - sum(totals) / submitted.n_shares
        slowest = max(self.last_stats, key=lambda s: s.total_seconds)
        self.critical_env_seconds += slowest.env_seconds
        return [batch for batch, _ in results]

    def _collect(
        self, active: list[int], on_early_part: Callable[[int, Batch], None] | None
    ) -> list[tuple[Batch, RolloutStats]]:
        """The results of workers ``active``, in that order, whatever order they come in,
        passing each that comes in while others are out to ``on_early_part``."""
        results: dict[int, tuple[Batch, RolloutStats]] = {}
        pending = {self._conns[w]: i for i, w in enumerate(active)}
        while pending:
            arrived = []
            for ready in wait(list(pending)):
                conn: Connection = ready  # type: ignore[assignment]
                i = pending.pop(conn)
                results[i] = self._receive(conn)
                arrived.append(i)
            if on_early_part is not None and pending:
                try:
                    for i in arrived:
                        on_early_part(i, results[i][0])
                except BaseException:
                    self.close()  # results still in flight would reach the next call
                    raise
        return [results[i] for i in range(len(active))]

    def close(self) -> None:
        """Stop the workers (idempotent). A batch still out is dropped without waiting."""
        self._closed = True
        out, self._submitted = self._submitted is not None, None
        for conn in self._conns:
            try:
                conn.send(("close",))
            except (BrokenPipeError, OSError):
                pass
        for proc in self._procs:
            if out:
                proc.terminate()
            proc.join(timeout=2)
            if proc.is_alive():
                proc.terminate()
        self._conns, self._procs = [], []
        if self._local_env is not None:
            self._local_env.close()
            self._local_env = None

    def __enter__(self) -> Sampler:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        self.close()
