"""How fast hapg's sampler turns env steps into training data, against the floors and a peer.

Run (from the repository root; torch is optional, from the ``bench`` extras)::

    python benchmarks/bench_sampling.py                      # Walker2d-v5, 1-2 minutes
    python benchmarks/bench_sampling.py --env Hopper-v5 --steps 2000 --repeats 3

It first waits (``--wait``, up to 60 s) for other processes to leave the machine nearly idle,
and proceeds either way: on 2 cores, another user's job takes CPU from the sampler's two
workers first, so every section reports the load it was timed under.

Everything is counted in system probes (one ``env.step``) per second, on one env id (default
Walker2d-v5 with the paper preset's horizon of 500 and a 17-64-64-6 tanh Gaussian policy).
Each timed repeat of a row runs at least ``--steps`` probes. The rows are timed round-robin
(repeat 1 of every row, then repeat 2 of every row, ...), each timed repeat after a short untimed
lead-in of the same row. The table shows each row's median rate; the ratios are medians over
rounds of the two rows' rates in the same round, so that a burst of load from other users of
the machine, or a slow stretch of this VM, lands on both sides of a ratio alike. Rows:

1. **physics floor** -- ``mujoco.mj_step(model, data, nstep=frame_skip)`` on the env's own
   ``env.unwrapped.model/data``, with uniformly random controls, so one probe is the physics of
   one ``env.step``. Only the ``mj_step`` calls are timed; the episode is reset (``env.reset``,
   untimed) when the env's ``is_healthy`` says it would have ended, or at the horizon, so the
   walker stays in the states that training sees. A second line adds
   ``mj_rnePostConstraint``, which Gymnasium's MuJoCo envs also call in every step.
2. **single env, random actions** -- ``gymnasium.make(env, max_episode_steps=H)`` stepped with
   ``env.action_space.sample()``, resetting on terminated/truncated: the usual "raw env speed"
   number. Its episodes are as short as a random policy's, and the action sampling itself
   (Box.sample) is part of the loop; a second line steps the same env with uniform actions
   drawn in advance by numpy, which shows what Box.sample costs.
3. **hapg Sampler** with 1 and 2 worker processes: ``sampler.sample(steps, theta)`` with
   ``GaussianMLPPolicy(obs_dim, act_dim, (64, 64), seed=0)`` at its initial θ (σ = 1, actions
   clipped to the bounds when stepped). Worker start-up (process launch, imports, env
   construction) is outside the timed calls and reported separately; the timed call includes
   sending θ, the workers' rollouts, returning the batches and concatenating them. The
   "env.step + env.reset share" column is the workers' time inside ``env.step`` and
   ``env.reset`` over their rollout time (``sampler.last_stats``).
4. **PyTorch-policy loop** as a peer would write it: one env, a float32 ``nn.Sequential``
   17-64-64-6 tanh MLP and a log-std parameter, under ``torch.no_grad()``; each step converts the
   observation to a tensor, draws ``torch.distributions.Normal(mean, log_std.exp()).sample()``
   (argument validation on, torch's default), clips it with ``np.clip``, steps the env and appends
   obs/action/reward to Python lists. Once with torch's default thread count (what a user gets)
   and once with ``torch.set_num_threads(1)``. Skipped with a note if torch is missing.

Then the share of a training run's wall time spent outside env stepping, defined as

    share outside = 1 − (Σ_workers env seconds / n_workers) / wall seconds

where the env seconds are what the workers measured around their ``env.step`` and
``env.reset`` calls (``RolloutStats.env_seconds``). It is measured two ways: (a) real
``hapg.REINFORCE(...).learn`` and ``hapg.HAPG(...).learn`` runs with 2 workers and the paper
preset. After every iteration the callback reads ``algo.last_log``, where ``learn`` records
that iteration's ``time/env_seconds`` (the workers' mean time inside env.step + env.reset,
Σ_workers / n_workers), and notes the time. The verdict uses the steady state (from the end of
iteration 1 to the end of the run), and the whole ``learn`` call, worker start-up included, is
shown beside it, with hapg's own whole-call figure from ``algo.timings`` (``env_seconds`` over
``wall_seconds``). (b) The same REINFORCE and HAPG iterations rebuilt from hapg's public
pieces (Sampler, discounted_returns, the linear baseline, policy_gradient / hapg_correction,
Adam / the normalized step), which split the wall time into env time, the workers' loop
outside it, waiting for the slower worker, the parent's side of ``sample`` (IPC and
concatenation) and the parts of the update in the main process (while the workers wait).

Last, where a probe's time goes inside the sampler's loop: ``hapg.sampling.rollout`` itself in
this process (uninstrumented), and an instrumented copy of its per-step loop for a Gaussian
policy (one ``stepper.step`` call that keeps the observation, draws the action, keeps it and
returns it clipped for the env, ``env.step``, the reward write) with a ``perf_counter``
around each statement (timer cost subtracted), on the same env and policy.

Targets (the issue's), printed as PASS/FAIL, which never change the exit status: the sampler
with 2 workers at ≥ 1.6× the single random-action env and ≥ 2× the PyTorch-policy loop (torch
defaults), and < 10 % of training wall time outside env stepping. Each row and each training
measurement also reports the CPU that other processes used while it was timed ("other load",
in cores; this process and all of its descendants, the sampler's workers included, count as
own); a training measurement timed under more than 0.2 cores of other load is re-run once
(``--retries``) and the less loaded result kept.
"""

from __future__ import annotations

import argparse
import itertools
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar

import gymnasium as gym
import mujoco
import numpy as np

import hapg
from hapg.algos import Algorithm
from hapg.baselines import LinearFeatureBaseline
from hapg.estimators import hapg_correction, policy_gradient
from hapg.optimizers import Adam
from hapg.presets import make_config
from hapg.returns import center_and_scale, discounted_returns
from hapg.sampling import RolloutStats, Sampler, rollout

#: Targets of the issue.
TARGET_VS_RANDOM = 1.6
TARGET_VS_TORCH = 2.0
TARGET_SHARE_OUTSIDE = 0.10
SEED = 0
#: Cores used by other processes above which a timing is flagged.
LOAD_LIMIT = 0.2


# --------------------------------------------------------------------------------------------
# CPU used by other processes
# --------------------------------------------------------------------------------------------


def _own_cpu_seconds() -> float:
    """CPU seconds of this process and all its descendants (the sampler's workers included).

    The workers are children of multiprocessing's forkserver, not of this process, so
    ``os.times()`` would not see them; /proc is walked instead (Linux only). Each process's
    cutime/cstime is included, so that workers that have exited since (``learn`` stops its
    own) still count, through the forkserver that reaped them.
    """
    table: dict[int, tuple[int, int]] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                rest = f.read().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        # Fields after "(comm)": state ppid ...; utime, stime, cutime, cstime are 14-17.
        table[int(entry)] = (int(rest[1]), sum(int(x) for x in rest[11:15]))
    children: dict[int, list[int]] = {}
    for pid, (ppid, _) in table.items():
        children.setdefault(ppid, []).append(pid)
    total, todo = 0, [os.getpid()]
    while todo:
        pid = todo.pop()
        total += table.get(pid, (0, 0))[1]
        todo.extend(children.get(pid, []))
    return total / os.sysconf("SC_CLK_TCK")


def _busy_seconds() -> float:
    with open("/proc/stat") as f:
        fields = [int(x) for x in f.readline().split()[1:]]
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0)
    return (sum(fields[:8]) - idle) / os.sysconf("SC_CLK_TCK")


class ForeignLoad:
    """Accumulates the cores used by other processes over several timed blocks (NaN if unknown)."""

    def __init__(self) -> None:
        self.foreign = 0.0
        self.wall = 0.0
        self.ok = sys.platform.startswith("linux")

    def __enter__(self) -> ForeignLoad:
        if self.ok:
            self._start = (_busy_seconds(), _own_cpu_seconds(), time.perf_counter())
        return self

    def __exit__(self, *exc: object) -> None:
        if not self.ok:
            return
        busy0, own0, wall0 = self._start
        busy, own, wall = _busy_seconds(), _own_cpu_seconds(), time.perf_counter()
        self.foreign += max(0.0, (busy - busy0) - (own - own0))
        self.wall += wall - wall0

    @property
    def cores(self) -> float:
        return self.foreign / self.wall if self.ok and self.wall > 0 else float("nan")


def wait_for_quiet(limit: float, max_wait: float) -> tuple[float, float]:
    """Sample other processes' load over 1 s windows until it is below ``limit`` cores or
    ``max_wait`` seconds have passed; return (the last window's load, seconds waited)."""
    start = time.perf_counter()
    while True:
        load = ForeignLoad()
        with load:
            time.sleep(1.0)
        waited = time.perf_counter() - start
        if not load.ok or load.cores <= limit or waited >= max_wait:
            return load.cores, waited


T = TypeVar("T")


def least_loaded(label: str, attempt: Callable[[], T], retries: int) -> T:
    """Run ``attempt`` (a training-share measurement) again, up to ``retries`` times, while other
    processes used more than LOAD_LIMIT cores during it; keep the least loaded result."""
    best = attempt()
    for i in range(retries):
        load = getattr(best, "other_load", 0.0)
        if not load > LOAD_LIMIT:
            break
        print(
            f"[retry] {label}: other processes used {load:.2f} cores; re-running "
            f"({i + 1}/{retries})",
            flush=True,
        )
        again = attempt()
        if getattr(again, "other_load", 0.0) < load:
            best = again
    return best


# --------------------------------------------------------------------------------------------
# Rows
# --------------------------------------------------------------------------------------------


@dataclass
class Run:
    """One timed repeat of a row."""

    probes: int
    seconds: float
    episodes: int
    env_seconds: float = float("nan")  # sampler rows: Σ over workers of env.step + env.reset
    worker_seconds: float = float("nan")  # sampler rows: Σ over workers


@dataclass
class Row:
    name: str
    run: Callable[[int], Run]
    note: str = ""
    runs: list[Run] = field(default_factory=list)
    load: ForeignLoad = field(default_factory=ForeignLoad)
    extra: dict[str, float] = field(default_factory=dict)

    @property
    def rate(self) -> float:
        return statistics.median(r.probes / r.seconds for r in self.runs)

    @property
    def mean_episode(self) -> float:
        return sum(r.probes for r in self.runs) / max(1, sum(r.episodes for r in self.runs))


def _bounds(env: gym.Env) -> tuple[np.ndarray, np.ndarray]:
    return (
        np.asarray(env.action_space.low, dtype=np.float64),
        np.asarray(env.action_space.high, dtype=np.float64),
    )


def _has_health(env: gym.Env) -> bool:
    return isinstance(getattr(type(env.unwrapped), "is_healthy", None), property)


class PhysicsFloor:
    """Row 1: mj_step(nstep=frame_skip) alone, random controls, resets when the env would end."""

    def __init__(self, env_id: str, horizon: int) -> None:
        self.env = gym.make(env_id, max_episode_steps=horizon)
        self.env.reset(seed=SEED)
        self.horizon = horizon
        self.rng = np.random.default_rng(SEED)
        self.rne_seconds: list[float] = []

    def run(self, n: int) -> Run:
        u = self.env.unwrapped
        model, data, frame_skip = u.model, u.data, u.frame_skip
        low, high = _bounds(self.env)
        ctrl = self.rng.uniform(low, high, size=(n, len(low)))
        health = _has_health(self.env)
        step_s = rne_s = 0.0
        episodes, h = 0, 0
        self.env.reset()
        clock = time.perf_counter
        for i in range(n):
            data.ctrl[:] = ctrl[i]
            t0 = clock()
            mujoco.mj_step(model, data, nstep=frame_skip)
            t1 = clock()
            mujoco.mj_rnePostConstraint(model, data)
            t2 = clock()
            step_s += t1 - t0
            rne_s += t2 - t1
            h += 1
            if h >= self.horizon or (health and not u.is_healthy):
                self.env.reset()
                episodes, h = episodes + 1, 0
        self.rne_seconds.append(rne_s)
        return Run(n, step_s, max(episodes, 1))


class RandomEnv:
    """Row 2: one Gymnasium env stepped with action_space.sample()."""

    def __init__(self, env_id: str, horizon: int) -> None:
        self.env = gym.make(env_id, max_episode_steps=horizon)
        self.env.reset(seed=SEED)
        self.env.action_space.seed(SEED)

    def run(self, n: int) -> Run:
        env = self.env
        episodes = 0
        start = time.perf_counter()
        env.reset()
        for _ in range(n):
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            if terminated or truncated:
                env.reset()
                episodes += 1
        return Run(n, time.perf_counter() - start, max(episodes, 1))


class PredrawnEnv:
    """Row 2b: the same env stepped with uniform actions drawn in advance (no Box.sample)."""

    def __init__(self, env_id: str, horizon: int) -> None:
        self.env = gym.make(env_id, max_episode_steps=horizon)
        self.env.reset(seed=SEED)
        self.rng = np.random.default_rng(SEED)

    def run(self, n: int) -> Run:
        env = self.env
        low, high = _bounds(env)
        actions = list(self.rng.uniform(low, high, size=(n, len(low))))
        episodes = 0
        start = time.perf_counter()
        env.reset()
        for action in actions:
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                env.reset()
                episodes += 1
        return Run(n, time.perf_counter() - start, max(episodes, 1))


class SamplerRow:
    """Row 3: hapg's Sampler.sample(n, θ) with ``workers`` processes (start-up untimed)."""

    def __init__(self, env_id: str, horizon: int, hidden: tuple[int, ...], workers: int) -> None:
        probe = gym.make(env_id)
        obs_dim, act_dim = probe.observation_space.shape[0], probe.action_space.shape[0]
        probe.close()
        self.policy = hapg.GaussianMLPPolicy(obs_dim, act_dim, hidden, seed=SEED)
        self.theta = self.policy.get_params()
        start = time.perf_counter()
        self.sampler = Sampler(env_id, self.policy, horizon=horizon, seed=SEED, workers=workers)
        self.startup = time.perf_counter() - start
        start = time.perf_counter()
        self.sampler.sample(1000, self.theta)
        self.first_call = time.perf_counter() - start

    def run(self, n: int) -> Run:
        start = time.perf_counter()
        batch = self.sampler.sample(n, self.theta)
        seconds = time.perf_counter() - start
        stats = self.sampler.last_stats
        return Run(
            batch.n_steps,
            seconds,
            batch.n_trajectories,
            sum(s.env_seconds for s in stats),
            sum(s.total_seconds for s in stats),
        )

    def close(self) -> None:
        self.sampler.close()


class TorchLoop:
    """Row 4: the PyTorch-policy Gymnasium loop a peer would write."""

    def __init__(self, env_id: str, horizon: int, hidden: tuple[int, ...], threads: int) -> None:
        import torch

        self.torch = torch
        self.threads = threads
        self.env = gym.make(env_id, max_episode_steps=horizon)
        self.env.reset(seed=SEED)
        obs_dim, act_dim = self.env.observation_space.shape[0], self.env.action_space.shape[0]
        torch.manual_seed(SEED)
        layers: list[Any] = []
        sizes = (obs_dim, *hidden)
        for fan_in, fan_out in itertools.pairwise(sizes):
            layers += [torch.nn.Linear(fan_in, fan_out), torch.nn.Tanh()]
        layers.append(torch.nn.Linear(sizes[-1], act_dim))
        self.net = torch.nn.Sequential(*layers)  # float32, torch's default
        self.log_std = torch.nn.Parameter(torch.zeros(act_dim))

    def run(self, n: int) -> Run:
        torch = self.torch
        torch.set_num_threads(self.threads)
        env, net, log_std = self.env, self.net, self.log_std
        low, high = env.action_space.low, env.action_space.high
        observations: list[Any] = []
        actions: list[Any] = []
        rewards: list[float] = []
        episodes = 0
        start = time.perf_counter()
        obs, _ = env.reset()
        with torch.no_grad():
            for _ in range(n):
                obs_t = torch.as_tensor(obs, dtype=torch.float32)
                dist = torch.distributions.Normal(net(obs_t), log_std.exp())
                action = dist.sample().numpy()
                next_obs, reward, terminated, truncated, _ = env.step(np.clip(action, low, high))
                observations.append(obs)
                actions.append(action)
                rewards.append(float(reward))
                obs = next_obs
                if terminated or truncated:
                    obs, _ = env.reset()
                    episodes += 1
        return Run(n, time.perf_counter() - start, max(episodes, 1))


# --------------------------------------------------------------------------------------------
# Share of training time outside env stepping
# --------------------------------------------------------------------------------------------


@dataclass
class LearnShare:
    algo: str
    probes: int
    iterations: int
    construct_seconds: float
    learn_seconds: float
    first_mark: float  # seconds from the learn call to the end of iteration 1
    steady_wall: float
    steady_env: float  # Σ of the iterations' time/env_seconds, iterations 2..k
    total_env: float  # the same over all iterations
    steady_probes: int
    other_load: float
    hapg_share: float  # 1 − env_seconds / wall_seconds from algo.timings

    @property
    def steady_share(self) -> float:
        return 1.0 - self.steady_env / self.steady_wall

    @property
    def total_share(self) -> float:
        return 1.0 - self.total_env / self.learn_seconds


def measure_learn(
    algo_cls: type[Algorithm], env_id: str, total: int, workers: int
) -> LearnShare | str:
    """A real ``learn`` run; after each iteration the callback reads the time/env_seconds that
    learn recorded in ``algo.last_log``."""
    start = time.perf_counter()
    algo = algo_cls(env_id, seed=SEED, verbose=0, workers=workers)
    construct = time.perf_counter() - start
    marks: list[tuple[float, float, int]] = []  # (time, env seconds / n_workers, probes so far)

    def callback(a: Algorithm) -> None:
        marks.append((time.perf_counter(), a.last_log["time/env_seconds"], a.num_timesteps))

    start = time.perf_counter()
    load = ForeignLoad()
    with load:
        algo.learn(total, callback=callback)
    learn_seconds = time.perf_counter() - start
    if len(marks) < 2:
        return f"only {len(marks)} iteration(s); raise --train-steps"
    return LearnShare(
        algo=algo_cls.name,
        probes=algo.num_timesteps,
        iterations=len(marks),
        construct_seconds=construct,
        learn_seconds=learn_seconds,
        first_mark=marks[0][0] - start,
        steady_wall=marks[-1][0] - marks[0][0],
        steady_env=sum(m[1] for m in marks[1:]),
        total_env=sum(m[1] for m in marks),
        steady_probes=marks[-1][2] - marks[0][2],
        other_load=load.cores,
        hapg_share=1.0 - algo.timings["env_seconds"] / algo.timings["wall_seconds"],
    )


REPLICA_PHASES = (
    "env.step + env.reset (Σ_workers / n_workers)",
    "workers' rollout outside env.step + env.reset (Σ_workers / n_workers)",
    "waiting for the slower worker (max − mean rollout)",
    "parent side of sample (θ out, batch back, concat)",
    "update: returns, baseline.predict, centring",
    "update: estimator (policy_gradient / hapg_correction)",
    "update: baseline.fit",
    "update: step (Adam / normalized), set_params, rest",
)


@dataclass
class ReplicaShare:
    algo: str
    iterations: int
    probes: int
    startup: float
    wall: float
    phases: dict[str, float]
    other_load: float
    main_cpu_in_sample: float  # CPU seconds of the main process while it waited in sample()

    @property
    def share(self) -> float:
        return 1.0 - self.phases[REPLICA_PHASES[0]] / self.wall


def measure_replica(env_id: str, algo: str, total: int, workers: int) -> ReplicaShare:
    """An iteration of REINFORCE or HAPG (as hapg/algos has them) from hapg's public pieces,
    timed phase by phase, until ``total`` probes."""
    c = make_config(env_id, algo, seed=SEED, workers=workers)
    probe = gym.make(env_id)
    obs_dim, act_dim = probe.observation_space.shape[0], probe.action_space.shape[0]
    probe.close()
    policy = hapg.GaussianMLPPolicy(obs_dim, act_dim, c.hidden_sizes, c.init_std, c.seed)
    theta = policy.get_params()
    theta_prev, estimate = np.zeros_like(theta), np.zeros_like(theta)
    baseline = LinearFeatureBaseline()
    optimizer = Adam(policy.num_params)
    start = time.perf_counter()
    sampler = Sampler(env_id, policy, horizon=c.horizon, seed=c.seed, workers=workers)
    startup = time.perf_counter() - start
    n_w = max(workers, 1)
    phases = dict.fromkeys(REPLICA_PHASES, 0.0)
    probes = iterations = 0
    main_cpu = 0.0
    clock = time.perf_counter
    load = ForeignLoad()
    try:
        sampler.sample(1000, theta, stream=1)  # warm-up on its own stream
        load.__enter__()
        start = clock()
        while probes < total:
            epoch_start = algo == "reinforce" or iterations % c.epoch_length == 0
            direction = None if epoch_start else theta - theta_prev
            size = c.batch_size if algo == "reinforce" else (c.m0 if epoch_start else c.m)
            c0 = time.process_time()
            t0 = clock()
            if direction is None:
                batch = sampler.sample(size, theta)
            else:
                batch = sampler.sample(size, theta_prev, direction)
            t1 = clock()
            main_cpu += time.process_time() - c0
            returns = discounted_returns(batch, c.gamma, c.psi)  # type: ignore[arg-type]
            weights = returns - baseline.predict(batch)
            if c.center_adv:
                weights = center_and_scale(weights)
            t2 = clock()
            if direction is None:
                gradient = policy_gradient(policy, batch, weights)
            else:
                gradient = estimate + hapg_correction(policy, batch, weights, theta_prev, direction)
            t3 = clock()
            baseline.fit(batch, returns)
            t4 = clock()
            if algo == "reinforce":
                step = optimizer.step(gradient, c.lr)
            else:
                step = c.lr * gradient / max(float(np.linalg.norm(gradient)), 1e-300)
            theta_prev, estimate, theta = theta, gradient, theta + step
            policy.set_params(theta)
            t5 = clock()
            stats: list[RolloutStats] = sampler.last_stats
            totals = [s.total_seconds for s in stats]
            for name, seconds in zip(
                REPLICA_PHASES,
                (
                    sum(s.env_seconds for s in stats) / n_w,
                    sum(s.total_seconds - s.env_seconds for s in stats) / n_w,
                    max(totals) - sum(totals) / n_w,
                    (t1 - t0) - max(totals),
                    t2 - t1,
                    t3 - t2,
                    t4 - t3,
                    t5 - t4,
                ),
                strict=True,
            ):
                phases[name] += seconds
            probes += batch.n_steps
            iterations += 1
        wall = clock() - start
        load.__exit__()
    finally:
        sampler.close()
    return ReplicaShare(algo, iterations, probes, startup, wall, phases, load.cores, main_cpu)


# --------------------------------------------------------------------------------------------
# Where a probe's time goes inside the sampler's loop
# --------------------------------------------------------------------------------------------

SEGMENTS = (
    "stepper.step(obs)",
    "env.step(env_action)",
    "rew_buf[n+h] = reward; done check",
    "env.reset (per probe)",
)
SEG_STEP, SEG_RESET = SEGMENTS[1], SEGMENTS[3]


def instrumented_rollout(
    env: gym.Env, policy: hapg.GaussianMLPPolicy, horizon: int, n_probes: int, seed: int
) -> tuple[dict[str, float], int]:
    """The per-step loop that rollout() ran in Python (Gaussian policy, no direction) until
    GaussianStepper.episode took it into the core, with a perf_counter around each statement.
    rollout() itself is timed beside it, uninstrumented (Breakdown.rollout_total)."""
    clock = time.perf_counter
    noise_rng = np.random.default_rng(seed)
    stepper = policy.stepper(noise_rng, *_bounds(env), n_probes + horizon)
    rew_buf = np.empty(n_probes + horizon)
    acc = dict.fromkeys(SEGMENTS, 0.0)
    n = 0
    while n < n_probes:
        t0 = clock()
        obs, _ = env.reset()
        acc[SEG_RESET] += clock() - t0
        for h in range(horizon):
            t0 = clock()
            env_action = stepper.step(obs)
            t1 = clock()
            obs, reward, terminated, truncated, _ = env.step(env_action)
            t2 = clock()
            rew_buf[n + h] = reward
            done = terminated or truncated
            t3 = clock()
            marks = (t0, t1, t2, t3)
            for name, a, b in zip(SEGMENTS[:-1], marks[:-1], marks[1:], strict=True):
                acc[name] += b - a
            if done:
                break
        n += h + 1
    return acc, n


def timer_cost() -> float:
    """Seconds between two back-to-back perf_counter reads (median), to subtract per segment."""
    clock = time.perf_counter
    gaps = []
    for _ in range(200):
        t0 = clock()
        for _ in range(100):
            clock()
        gaps.append((clock() - t0) / 101)
    return statistics.median(gaps)


@dataclass
class Breakdown:
    per_step: dict[str, float]  # µs per probe, timer cost subtracted
    rollout_total: float  # µs per probe, rollout() uninstrumented
    rollout_env: float  # µs per probe inside env.step + env.reset, rollout() uninstrumented
    timer: float  # µs per perf_counter read


def measure_breakdown(env_id: str, horizon: int, hidden: tuple[int, ...], n: int, repeats: int):
    env = gym.make(env_id, max_episode_steps=horizon)
    env.reset(seed=SEED)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    policy = hapg.GaussianMLPPolicy(obs_dim, act_dim, hidden, seed=SEED)
    theta = policy.get_params()
    timer = timer_cost()
    per_step: dict[str, list[float]] = {name: [] for name in SEGMENTS}
    totals, envs = [], []
    rollout(env, policy, horizon, 500, theta, None, np.random.SeedSequence(SEED))  # warm-up
    for r in range(repeats):  # alternate the two, so that both see the same machine
        batch, stats = rollout(
            env, policy, horizon, n, theta, None, np.random.SeedSequence(SEED, spawn_key=(r,))
        )
        totals.append(stats.total_seconds / batch.n_steps * 1e6)
        envs.append(stats.env_seconds / batch.n_steps * 1e6)
        acc, steps = instrumented_rollout(env, policy, horizon, n, SEED + r)
        for name in SEGMENTS:
            per_step[name].append(max(0.0, acc[name] / steps * 1e6))
    env.close()
    # Each segment is bracketed by two reads: one read's cost lands inside it.
    medians = {
        name: statistics.median(v) - (timer * 1e6 if name != SEG_RESET else 0.0)
        for name, v in per_step.items()
    }
    return Breakdown(medians, statistics.median(totals), statistics.median(envs), timer * 1e6)


# --------------------------------------------------------------------------------------------
# Reporting
# --------------------------------------------------------------------------------------------


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def print_table(headers: Sequence[str], rows: Sequence[Sequence[str]]) -> None:
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(headers)]
    print("| " + " | ".join(h.ljust(w) for h, w in zip(headers, widths, strict=True)) + " |")
    print("|" + "|".join("-" * (w + 1) + ":" for w in widths) + "|")
    for r in rows:
        print("| " + " | ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)) + " |")


def verdict(ok: bool) -> str:
    return "PASS" if ok else "FAIL"


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="Walker2d-v5", help="Gymnasium MuJoCo env id")
    parser.add_argument(
        "--steps", type=int, default=5000, help="probes per timed repeat of each row"
    )
    parser.add_argument(
        "--repeats", type=int, default=9, help="timed round-robin repeats of each row"
    )
    parser.add_argument(
        "--train-steps",
        type=int,
        default=30_000,
        help="probe budget of each learn() run and of the replica (default 30000)",
    )
    parser.add_argument(
        "--wait",
        type=float,
        default=60.0,
        help=f"seconds to wait at start for other processes to use < {LOAD_LIMIT} cores "
        "(default 60; the run proceeds either way)",
    )
    parser.add_argument(
        "--retries",
        type=int,
        default=1,
        help=f"re-runs of a training-share measurement timed while other processes used > "
        f"{LOAD_LIMIT} cores (the least loaded is kept; default 1)",
    )
    args = parser.parse_args(argv)
    config = make_config(args.env, "reinforce", seed=SEED)
    horizon, hidden = config.horizon, config.hidden_sizes
    lead = max(200, args.steps // 10)

    torch_mod: Any = None
    try:
        import torch as torch_mod
    except ImportError:
        pass
    default_threads = torch_mod.get_num_threads() if torch_mod is not None else 0
    nproc = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    versions = (
        f"python {platform.python_version()} | hapg {hapg.__version__} | numpy {np.__version__} | "
        f"gymnasium {gym.__version__} | mujoco {mujoco.__version__}"
    )
    if torch_mod is not None:
        versions += f" | torch {torch_mod.__version__} (default {default_threads} threads)"
    print(f"machine: {cpu_model()} | nproc {nproc} | load average {os.getloadavg()[0]:.2f}")
    print(versions)
    print(
        f"env {args.env}, horizon {horizon}, policy {hidden} tanh Gaussian; {args.repeats} "
        f"round-robin repeats of >= {args.steps} probes per row (each after an untimed lead-in "
        f"of {lead}); training share over {args.train_steps} probes\n",
        flush=True,
    )
    bench_start = time.perf_counter()
    quiet, waited = wait_for_quiet(LOAD_LIMIT, args.wait)
    print(
        f"other processes used {quiet:.2f} cores in the last second before the start "
        f"(waited {waited:.0f} s for < {LOAD_LIMIT})",
        flush=True,
    )

    floor = PhysicsFloor(args.env, horizon)
    random_env = RandomEnv(args.env, horizon)
    samplers = {w: SamplerRow(args.env, horizon, hidden, w) for w in (1, 2)}
    for w, s in samplers.items():
        print(
            f"sampler workers={w}: start-up {s.startup:.2f} s (processes, imports, env), "
            f"first sample(1000) {s.first_call:.2f} s",
            flush=True,
        )
    rows = [
        Row(f"physics floor: mj_step x{floor.env.unwrapped.frame_skip}", floor.run),
        Row("single env, random actions", random_env.run),
        Row("single env, pre-drawn actions", PredrawnEnv(args.env, horizon).run),
        Row("hapg Sampler, 1 worker", samplers[1].run),
        Row("hapg Sampler, 2 workers", samplers[2].run),
    ]
    torch_rows: list[Row] = []
    if torch_mod is not None:
        torch_rows = [
            Row(
                f"torch loop ({default_threads} threads, default)",
                TorchLoop(args.env, horizon, hidden, default_threads).run,
            ),
            Row("torch loop (set_num_threads(1))", TorchLoop(args.env, horizon, hidden, 1).run),
        ]
        rows += torch_rows
    else:
        print("torch is not installed: the PyTorch-policy rows are skipped")

    for row in rows:  # warm-up
        row.run(lead)
    for _ in range(args.repeats):
        for row in rows:
            row.run(lead)
            with row.load:
                row.runs.append(row.run(args.steps))
    for s in samplers.values():
        s.close()
    if torch_mod is not None:
        torch_mod.set_num_threads(default_threads)

    print("\n## Probes per second\n")
    table = []
    by_name = {row.name: row for row in rows}
    for row in rows:
        share = ""
        if not np.isnan(row.runs[0].env_seconds):
            env_s = sum(r.env_seconds for r in row.runs)
            share = f"{env_s / sum(r.worker_seconds for r in row.runs):.1%}"
        table.append(
            [
                row.name,
                f"{row.rate:,.0f}",
                f"{1e6 / row.rate:.1f}",
                f"{min(r.probes / r.seconds for r in row.runs):,.0f}-"
                f"{max(r.probes / r.seconds for r in row.runs):,.0f}",
                f"{row.mean_episode:.1f}",
                share,
                f"{row.load.cores:.2f}",
            ]
        )
    rne = statistics.median(floor.rne_seconds) / args.steps * 1e6
    floor_row = rows[0]
    table.insert(
        1,
        [
            "  + mj_rnePostConstraint",
            f"{1e6 / (1e6 / floor_row.rate + rne):,.0f}",
            f"{1e6 / floor_row.rate + rne:.1f}",
            "",
            "",
            "",
            "",
        ],
    )
    print_table(
        [
            "row",
            "probes/s (median)",
            "µs/probe",
            "range over repeats",
            "mean episode",
            "env.step + env.reset share",
            "other load",
        ],
        table,
    )
    print(
        "\nmean episode = probes per episode (short episodes mean more resets per probe); "
        "env.step + env.reset share = workers' time inside env.step and env.reset over their "
        "rollout time; other load = cores used by other processes while the row was timed."
    )

    def ratio(a: Row, b: Row) -> tuple[float, float, float]:
        """Median, min and max over rounds of a's rate over b's in the same round."""
        per_round = [
            (x.probes / x.seconds) / (y.probes / y.seconds)
            for x, y in zip(a.runs, b.runs, strict=True)
        ]
        return statistics.median(per_round), min(per_round), max(per_round)

    s1_row, s2_row = by_name["hapg Sampler, 1 worker"], by_name["hapg Sampler, 2 workers"]
    pairs = [
        (s2_row, by_name["single env, random actions"]),
        (s2_row, by_name["single env, pre-drawn actions"]),
        (s1_row, by_name["single env, random actions"]),
        (s2_row, s1_row),
        (s1_row, floor_row),
        *[(s2_row, t) for t in torch_rows],
        *[(s1_row, t) for t in torch_rows[:1]],
    ]
    print("\n## Ratios\n")
    print(
        "Each ratio is the median over the rounds of the two rows' rates in the same round "
        "(rows of one round ran seconds apart), with the range over rounds.\n"
    )
    ratios: dict[tuple[str, str], float] = {}
    for a, b in pairs:
        med, lo, hi = ratio(a, b)
        ratios[a.name, b.name] = med
        print(f"- {a.name} / {b.name}: {med:.2f}x ({lo:.2f}-{hi:.2f})")
    vs_random = ratios[s2_row.name, "single env, random actions"]
    torch_ratio = ratios[s2_row.name, torch_rows[0].name] if torch_rows else float("nan")
    sys.stdout.flush()

    print("\n## Share of training wall time outside env stepping\n")
    print(
        "share outside = 1 − (Σ_workers env seconds / n_workers) / wall seconds, with the env "
        "seconds the workers' own perf_counter time around env.step + env.reset "
        "(RolloutStats.env_seconds; learn records each iteration's mean over the workers as "
        "time/env_seconds)."
    )
    learns: list[LearnShare] = []
    for cls in (hapg.REINFORCE, hapg.HAPG):
        result = least_loaded(
            f"{cls.name} learn",
            lambda cls=cls: measure_learn(cls, args.env, args.train_steps, workers=2),
            args.retries,
        )
        if isinstance(result, str):
            print(f"- {cls.name} learn: not measured ({result})")
        else:
            learns.append(result)
    if learns:
        print()
        print_table(
            [
                "run (2 workers)",
                "probes",
                "iterations",
                "learn wall",
                "to end of iter 1",
                "steady wall",
                "steady env time / worker",
                "steady share outside",
                "whole-learn share outside",
                "same, by hapg's timings",
                "other load",
            ],
            [
                [
                    f"{x.algo}.learn({args.train_steps})",
                    str(x.probes),
                    str(x.iterations),
                    f"{x.learn_seconds:.2f} s",
                    f"{x.first_mark:.2f} s",
                    f"{x.steady_wall:.2f} s",
                    f"{x.steady_env:.2f} s",
                    f"{x.steady_share:.1%}",
                    f"{x.total_share:.1%}",
                    f"{x.hapg_share:.1%}",
                    f"{x.other_load:.2f}",
                ]
                for x in learns
            ],
        )
        print(
            "\nsteady = from the end of iteration 1 to the end of the last iteration (worker "
            "start-up and the first batch excluded); whole-learn = the learn call, which starts "
            "and stops the workers; hapg's timings (algo.timings, env_seconds / wall_seconds) "
            "cover the same call, timed inside it. Each iteration's env time is the "
            "time/env_seconds that learn records in algo.last_log, read by the callback."
        )
    replicas = [
        least_loaded(
            f"{algo} replica",
            lambda algo=algo: measure_replica(args.env, algo, args.train_steps, workers=2),
            args.retries,
        )
        for algo in ("reinforce", "hapg")
    ]
    print(
        "\nThe same iterations rebuilt from hapg's public pieces (Sampler, discounted_returns, "
        "LinearFeatureBaseline, policy_gradient / hapg_correction, Adam / the normalized step), "
        "2 workers, timed phase by phase (worker start-up excluded; the phases add up to the "
        "wall time):\n"
    )
    headers = ["where the wall time went"]
    for r in replicas:
        headers += [f"{r.algo} s", f"{r.algo} share"]
    body = []
    for name in REPLICA_PHASES:
        line = [name]
        for r in replicas:
            line += [f"{r.phases[name]:.3f}", f"{r.phases[name] / r.wall:.1%}"]
        body.append(line)
    line = ["wall"]
    for r in replicas:
        line += [f"{r.wall:.3f}", "100%"]
    body.append(line)
    line = ["iterations / probes / probes per s"]
    for r in replicas:
        line += [f"{r.iterations} / {r.probes}", f"{r.probes / r.wall:,.0f}/s"]
    body.append(line)
    line = ["share outside env stepping"]
    for r in replicas:
        line += ["", f"{r.share:.1%}"]
    body.append(line)
    line = ["other load (cores)"]
    for r in replicas:
        line += ["", f"{r.other_load:.2f}"]
    body.append(line)
    line = ["main-process CPU while waiting in sample()"]
    for r in replicas:
        line += [f"{r.main_cpu_in_sample:.3f}", f"{r.main_cpu_in_sample / r.wall:.1%}"]
    body.append(line)
    print_table(headers, body)
    print(
        "\nThe last line is not part of the wall time: it is CPU that the main process burned "
        "while it should have been asleep in sample(), taken from the two workers on a 2-core "
        "machine. OpenBLAS's threads, for one, busy-wait for a while after a multithreaded "
        "call (a BLAS Gram matrix in baseline.fit was one such call); OPENBLAS_NUM_THREADS=1 "
        "removes that."
    )
    sys.stdout.flush()

    print("\n## Inside the sampler's per-step loop (one process)\n")
    br = measure_breakdown(args.env, horizon, hidden, args.steps, max(3, args.repeats // 2))
    loop_total = sum(br.per_step.values())
    print_table(
        ["statement", "µs/probe", "share of loop"],
        [[name, f"{us:.2f}", f"{us / loop_total:.1%}"] for name, us in br.per_step.items()]
        + [["sum of the above", f"{loop_total:.2f}", "100%"]],
    )
    physics = 1e6 / floor_row.rate + rne
    print(
        f"\nhapg.sampling.rollout uninstrumented: {br.rollout_total:.1f} µs/probe, of which "
        f"{br.rollout_env:.1f} inside env.step + env.reset "
        f"({br.rollout_env / br.rollout_total:.1%}); the loop outside them costs "
        f"{br.rollout_total - br.rollout_env:.2f} µs/probe (the per-step statements, per-call "
        f"set-up and batch copy). Timer cost {br.timer * 1e3:.0f} ns per read, subtracted once "
        f"per segment. env.step = {br.per_step[SEG_STEP]:.1f} µs here against "
        f"{physics:.1f} µs of physics (mj_step x frame_skip + mj_rnePostConstraint, row 1 "
        "conditions): the rest is Gymnasium's Python (wrappers, observation, reward, info dict)."
    )

    print("\n## Targets\n")
    print(
        f"- sampler(2 workers) >= {TARGET_VS_RANDOM}x single random-action env: "
        f"{vs_random:.2f}x {verdict(vs_random >= TARGET_VS_RANDOM)}"
    )
    if torch_rows:
        print(
            f"- sampler(2 workers) >= {TARGET_VS_TORCH}x PyTorch-policy loop (torch defaults): "
            f"{torch_ratio:.2f}x {verdict(torch_ratio >= TARGET_VS_TORCH)}"
        )
    else:
        print(f"- sampler(2 workers) >= {TARGET_VS_TORCH}x PyTorch-policy loop: not measured")
    shares = [(f"{x.algo} learn, steady", x.steady_share) for x in learns] or [
        (f"{r.algo} replica", r.share) for r in replicas
    ]
    for label, share in shares:
        print(
            f"- < {TARGET_SHARE_OUTSIDE:.0%} of training wall time outside env stepping "
            f"({label}): {share:.1%} {verdict(share < TARGET_SHARE_OUTSIDE)}"
        )
    loaded = [row.name for row in rows if row.load.cores > LOAD_LIMIT]
    loaded += [f"{x.algo} learn" for x in learns if x.other_load > LOAD_LIMIT]
    loaded += [f"{r.algo} replica" for r in replicas if r.other_load > LOAD_LIMIT]
    if loaded:
        print(
            f"\nwarning: other processes used > {LOAD_LIMIT} cores while timing: "
            f"{', '.join(loaded)}; on 2 cores that takes CPU from the sampler's workers first"
        )
    print("\n## Notes\n")
    print(
        "- Everything runs at the initial policy (σ = 1, clipped), whose episodes end after "
        "~20 steps: an env.reset every ~20 probes, counted as env time here (hapg's timer "
        f"includes it) and costing {br.per_step[SEG_RESET]:.1f} µs per probe (table above). "
        "Later in training episodes grow towards the horizon; resets then vanish, but a "
        "worker's overshoot past its share (it finishes the trajectory in flight) grows "
        "towards H."
    )
    print(
        "- The share metric counts everything but the workers' env.step + env.reset time as "
        "outside: stepper.step (observation and action kept, draw, clipping), the reward "
        "write, IPC, "
        "waiting for the slower worker and the whole update in the main process (during "
        "which the workers idle). A faster env makes it worse, not better; "
        "CPU taken from a worker during an env call (another process, a spinning thread) "
        "counts as env time and hides from it."
    )
    print(
        "- The torch rows are float32 with torch's defaults (Normal validates its arguments); "
        "the hapg policy is float64. Both clip the action to the bounds before env.step."
    )
    print(
        "- 2 workers on 2 cores leave no core for the main process or anyone else; the "
        "sampler's 2-worker rows are the most sensitive to other load."
    )
    print(f"\nbenchmark time: {time.perf_counter() - bench_start:.0f} s")


if __name__ == "__main__":
    main()
