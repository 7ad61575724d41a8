"""The settings of one training run, written to the run folder as config.json."""

from __future__ import annotations

import json
import math
import numbers
from collections.abc import Mapping
from dataclasses import MISSING, asdict, dataclass, fields
from typing import Any

import numpy as np

from hapg.methods import (
    ANCHORS,
    AXES,
    CORRECTIONS,
    IS_WEIGHTS,
    LR_SCHEDULES,
    METHODS,
    MOMENTA,
    OPTIMIZERS,
    RESTARTS,
    method_for,
)
from hapg.returns import PSI_KINDS

#: Settings every method uses; the others belong to an axis setting (:func:`used_settings`).
COMMON_SETTINGS = (
    "env", "algo", "seed", "total_steps", "horizon", "hidden_sizes", "init_std", "gamma",
    "psi", "baseline", "center_adv", "workers", "checkpoint_every", "checkpoint_min_seconds",
    "diagnostics_every", "diagnostics_probes", *(axis for axis in AXES if axis != "is_weights"),
)  # fmt: skip


#: The settings that must be integers.
INTEGER_SETTINGS = (
    "seed", "total_steps", "horizon", "batch_size", "m0", "m", "epoch_length", "workers",
    "checkpoint_every", "diagnostics_every", "diagnostics_probes",
)  # fmt: skip


def method_name(algo: str, settings: Mapping[str, Any] | None = None) -> str:
    """The name under which studies file and report a run: its method, then each axis that
    departs from the method's own ("pagepg-correction_hessian"), then hapg's variance-triggered
    restart when it is on ("hapg-restart0.5" for ``restart_noise=0.5``)."""
    settings = settings or {}
    name = algo
    method = METHODS.get(algo)
    if method is not None:
        for axis, own in method.axes().items():
            value = settings.get(axis, own)
            if (
                axis == "is_weights"
                and settings.get("correction", method.correction) != "importance"
            ):
                continue  # only an importance-weighted correction has weights
            if value != own and not (algo == "reinforce" and axis == "optimizer"):
                name += f"-{axis}_{value}"
    restart_noise = float(settings.get("restart_noise", 0.0))
    if restart_noise > 0 and settings.get("restart", getattr(method, "restart", "")) == "every":
        name += f"-restart{restart_noise:g}"
    # The biased options of an importance-weighted correction are part of what a run is.
    if settings.get("correction", getattr(method, "correction", "")) == "importance":
        clip = list(settings.get("weight_clip") or [])
        if len(clip) == 2:
            name += f"-clip{float(clip[0]):g}_{float(clip[1]):g}"
        if settings.get("self_normalize"):
            name += "-selfnorm"
    return name


def _number(name: str, value: Any) -> float:
    """``value`` as a float, if it is a real number (not a bool); a ValueError names ``name``."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name}: expected a real number, got {value!r}")
    try:
        return float(value)
    except OverflowError:
        raise ValueError(f"{name}: {value} is too large for a float") from None


#: Settings that say when a run saves checkpoints, which does not change its numbers: studies
#: and summaries do not count them when they ask whether two runs are the same one.
CHECKPOINT_SETTINGS = ("checkpoint_every", "checkpoint_min_seconds")


def setting_defaults() -> dict[str, Any]:
    """Each RunConfig setting's default, as JSON gives it back (lists for tuples): how a run
    recorded before a setting existed compares with one recorded after."""
    return json.loads(
        json.dumps({f.name: f.default for f in fields(RunConfig) if f.default is not MISSING})
    )


def differing_settings(recorded: Mapping[str, Any], other: Mapping[str, Any]) -> list[str]:
    """The RunConfig settings in which two records of a run's settings (as JSON gives them
    back) differ, sorted. A longer budget continues the same run and when it saves checkpoints
    does not change its numbers, so ``total_steps`` and :data:`CHECKPOINT_SETTINGS` do not
    count; a setting that a record lacks (made before hapg had it) counts as its default."""
    defaults = setting_defaults()
    ignore = {"total_steps", *CHECKPOINT_SETTINGS}
    return sorted(
        f.name
        for f in fields(RunConfig)
        if f.name not in ignore
        and recorded.get(f.name, defaults.get(f.name)) != other.get(f.name, defaults.get(f.name))
    )


def used_settings(config: RunConfig) -> set[str]:
    """The RunConfig fields that a run with these axes reads; the rest it ignores."""
    used = set(COMMON_SETTINGS)
    if config.lr_schedule in ("mbpg", "mbpg_star"):
        used |= {"mbpg_k", "mbpg_m"}
    else:
        used.add("lr")
    if config.restart == "always":
        used.add("batch_size")
    else:
        used |= {"m0", "m"}
    if config.restart == "every":
        used.add("epoch_length")
        # The variance model of hapg's restart holds for d_t = d_{t₀} + Σ_s ĉ_s: a recursive
        # anchor and no momentum.
        if config.anchor == "previous" and config.momentum == "none":
            used.add("restart_noise")
    if config.restart == "coin":
        used.add("restart_prob")
    if config.correction == "importance":
        used |= {"is_weights", "weight_clip", "self_normalize", "max_log_weight"}
        used.discard("center_adv")  # its Ψ is built from the rewards; centring would not apply
    if config.momentum in ("constant", "harpg"):
        used.add("beta")
    if config.momentum == "mbpg":
        used.add("mbpg_c")
    return used


@dataclass
class RunConfig:
    """Everything that decides a run's numbers. Presets fill it (hapg.presets)."""

    env: str
    """Gymnasium env id the run trains on (a preset's task name is resolved to its id)."""
    algo: str
    """The named method (hapg.methods.METHODS); it sets the axes below unless they are given."""
    seed: int = 0
    """Run seed: the initial policy, every env, the policy's noise, the a_j of a Hessian-aided
    correction and PAGE's coin derive from it."""
    total_steps: int = 500_000
    """Budget in system probes (env steps); the run stops at the first iteration that reaches it."""
    horizon: int = 100
    """H: a trajectory ends at ``terminated`` or after H steps."""
    hidden_sizes: tuple[int, ...] = (64, 64)
    """Widths of the policy's tanh hidden layers."""
    init_std: float = 1.0
    """Initial standard deviation of the Gaussian policy (garage's default)."""
    gamma: float = 0.99
    """Discount γ (garage's default; Table 1 does not give one)."""
    psi: str = "from_start"
    """Ψ convention: "from_start" (the paper's Σ γ^i r_i) or "reward_to_go" (garage's)."""
    baseline: str = "linear"
    """State-dependent baseline: garage's linear feature baseline, or none."""
    correction: str = "hessian"
    """Axis ĉ_t: "hessian", "importance" or "none" (see hapg.methods)."""
    anchor: str = "previous"
    """Axis: the correction's anchor, "previous" (θ_{t−1}) or "snapshot" (the epoch's θ̃)."""
    restart: str = "every"
    """Axis R: when d_t is a fresh large-batch gradient: "always", "every" (epoch_length),
    "coin" (restart_prob) or "never" (after the first iteration)."""
    momentum: str = "none"
    """Axis β_t: "none" (0), "constant" (beta), "mbpg" (c η_t²) or "harpg" (its schedule)."""
    optimizer: str = "adam"
    """Axis S, the ascent rule: "sgd" (θ + η_t d), "adam" (Adam on d) or "normalized"
    (θ + η_t d/‖d‖, HAPG's eq. 12)."""
    lr_schedule: str = "constant"
    """How η_t moves: "constant" (lr), "mbpg" (k/(m + Σ‖ĝ_i‖²)^{1/3}), "mbpg_star"
    (k/(m+t+1)^{1/3}), "harpg" or "nharpg" (lr times their decay; see hapg.schedules)."""
    lr: float = 0.01
    """η: Adam's or SGD's learning rate, or the length of each normalized step."""
    batch_size: int = 5000
    """Probes per iteration of a method whose every batch is fresh (REINFORCE)."""
    center_adv: bool = True
    """Centre and scale Ψ over each batch (garage's center_adv). Off for the methods with a
    correction: it would change the scale of ĉ_t against d_{t−1}. An importance-weighted
    correction builds its Ψ from the rewards and cannot be centred: ``validate`` refuses it."""
    m0: int = 5000
    """N (HAPG's |M0|): probes of a fresh large batch."""
    m: int = 500
    """B (HAPG's |M|): probes of each corrected iteration's batch."""
    epoch_length: int = 10
    """restart="every": p, iterations per epoch (one large batch, then p − 1 corrected ones)."""
    restart_noise: float = 0.0
    """restart="every": κ. 0 (the default) is a new epoch every p iterations, as the papers
    print it. With κ > 0 an epoch also ends as soon as the estimated standard error of d_t
    exceeds κ‖d_t‖ (hapg's variance-triggered restart; see :class:`hapg.HAPG`)."""
    restart_prob: float = 0.1
    """restart="coin": the probability of a fresh large batch at each iteration (PAGE's p)."""
    beta: float = 0.1
    """momentum="constant": β, the weight of the fresh gradient in d_t; momentum="harpg": η_0
    of β_t = η_0 · 2/(t + 2)."""
    mbpg_k: float = 0.1
    """lr_schedule="mbpg" or "mbpg_star": k of η_t = k/(m + ·)^{1/3}."""
    mbpg_m: float = 10.0
    """lr_schedule="mbpg" or "mbpg_star": m of η_t = k/(m + ·)^{1/3}."""
    mbpg_c: float = 10.0
    """momentum="mbpg": c of β_{t+1} = min(1, c η_t²)."""
    is_weights: str = "trajectory"
    """correction="importance": ω per "trajectory" (p(τ | θ')/p(τ | θ)) or per "decision"
    (each reward weighted by the ratio up to its own step: unbiased, less variance)."""
    weight_clip: tuple[float, ...] = ()
    """correction="importance": (lo, hi) clips every ω to [lo, hi]; empty (the default) does
    not. Clipping biases the estimator (the MBPG authors' code clips IS-MBPG's weights at 1.2
    to 1.5, and HA-MBPG's to [2 − th, th])."""
    self_normalize: bool = False
    """correction="importance", per trajectory: divide each ω by the batch's mean ω. Biased."""
    max_log_weight: float = 50.0
    """correction="importance": a log-weight |log ω| above this stops the run (TrainingError):
    such a weight (e^50 ≈ 5e21) means θ moved so far that the correction is noise. It is
    checked on the weights as computed, before any ``weight_clip``."""
    workers: int = 2
    """Sampler worker processes (0 samples in the main process). Part of the seed's meaning."""
    checkpoint_every: int = 10
    """Iterations between checkpoints (one is also written at the end, on Ctrl-C or SIGTERM,
    and when an error stops the run)."""
    checkpoint_min_seconds: float = 30.0
    """The least wall time between two checkpoints: one that falls due sooner after the last
    is skipped (0: none is). Short iterations (Reacher's 500 probes take a fiftieth of a
    second) would otherwise pay for a flush to disk many times a second. A run killed without
    a chance to save (SIGKILL, a power cut) loses at most about this long plus
    ``checkpoint_every`` iterations; where it stops, its numbers are the same."""
    diagnostics_every: int = 0
    """Every K iterations (0: never), compare the gradient estimate the iteration stepped along
    with an independent large-batch gradient at the same θ, and log the cosine and relative
    error, and on a correction iteration the correction's spread from a second correction
    (``diagnostics/*``). Their probes are not counted in the budget, and they sample on random
    streams of their own, so the run's numbers are the same with or without them."""
    diagnostics_probes: int = 20_000
    """Probes of each independent diagnostics batch."""

    def validate(self) -> None:
        """Raise ValueError naming the first setting that cannot be right."""
        self._check_types()
        self.validate_axes()
        self._validate_values()

    def _check_types(self) -> None:
        """Each setting of the kind its annotation names, converted where the value means the
        same (numpy's numbers, a whole float for an integer, a list for a tuple); a ValueError
        names the first that is not."""
        for f in fields(self):
            value = getattr(self, f.name)
            # The annotation as written ("float", "tuple[int, ...]"), whether or not the
            # module postpones its annotations' evaluation.
            kind = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", "")
            if isinstance(f.type, type(tuple[int, ...])):
                kind = str(f.type)
            if kind == "str" and not isinstance(value, str):
                raise ValueError(f"{f.name}: expected a string, got {value!r}")
            if kind == "bool":
                if not isinstance(value, (bool, np.bool_)):
                    raise ValueError(f"{f.name}: expected True or False, got {value!r}")
                setattr(self, f.name, bool(value))
            if kind == "float":
                setattr(self, f.name, _number(f.name, value))
            if kind.startswith("tuple["):
                if isinstance(value, np.ndarray) and value.ndim == 1:
                    value = value.tolist()
                if isinstance(value, (str, bytes)) or not isinstance(value, (tuple, list)):
                    raise ValueError(f"{f.name}: expected a sequence of numbers, got {value!r}")
                values = tuple(_number(f.name, v) for v in value)
                if kind == "tuple[int, ...]":
                    if not all(v.is_integer() for v in values):
                        raise ValueError(f"{f.name}: expected whole numbers, got {value!r}")
                    setattr(self, f.name, tuple(int(v) for v in values))
                else:
                    setattr(self, f.name, values)

    def validate_axes(self) -> None:
        """Raise ValueError if the method or an axis is not a known one (what
        :func:`used_settings` needs)."""
        method_for(self.algo)  # names the known methods
        for axis, choices in (
            ("correction", CORRECTIONS),
            ("anchor", ANCHORS),
            ("restart", RESTARTS),
            ("momentum", MOMENTA),
            ("optimizer", OPTIMIZERS),
            ("lr_schedule", LR_SCHEDULES),
            ("is_weights", IS_WEIGHTS),
        ):
            if getattr(self, axis) not in choices:
                raise ValueError(f"{axis}: expected one of {choices}, got {getattr(self, axis)!r}")
        if (self.correction == "none") != (self.restart == "always"):
            raise ValueError(
                f"restart={self.restart!r} with correction={self.correction!r}: a method "
                "without a correction samples a fresh batch every iteration (restart='always'), "
                "and one with a correction does not"
            )

    def _validate_values(self) -> None:
        if not 0.0 < self.restart_prob <= 1.0:
            raise ValueError(
                f"restart_prob: expected a probability in (0, 1], got {self.restart_prob}"
            )
        if not 0.0 <= self.beta <= 1.0:
            raise ValueError(f"beta: expected a momentum weight in [0, 1], got {self.beta}")
        for name in ("mbpg_k", "mbpg_m", "mbpg_c", "max_log_weight"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name}: expected a positive number, got {getattr(self, name)}")
        if self.weight_clip and not (
            len(self.weight_clip) == 2
            and 0.0 <= self.weight_clip[0] <= self.weight_clip[1]
            and self.weight_clip[1] > 0.0
        ):  # hi = 0 would zero every weight (and make a self-normalized one 0/0)
            raise ValueError(
                "weight_clip: expected (lo, hi) with 0 <= lo <= hi and hi > 0, or empty, "
                f"got {self.weight_clip}"
            )
        if self.self_normalize and self.is_weights == "decision":
            raise ValueError(
                "self_normalize: only per-trajectory weights (is_weights='trajectory')"
            )
        if self.psi not in PSI_KINDS:
            raise ValueError(f"psi: expected one of {PSI_KINDS}, got {self.psi!r}")
        if self.baseline not in ("linear", "none"):
            raise ValueError(f"baseline: expected 'linear' or 'none', got {self.baseline!r}")
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"gamma: expected a discount in [0, 1], got {self.gamma}")
        for name in INTEGER_SETTINGS:
            value = getattr(self, name)
            if isinstance(value, (float, np.floating)) and float(value).is_integer():
                setattr(self, name, int(value))  # 1e3 from Python or JSON is 1000
            elif isinstance(value, np.integer):
                setattr(self, name, int(value))
            elif isinstance(value, bool) or not isinstance(value, int):
                raise ValueError(f"{name}: expected an integer, got {value!r}")
        if self.seed < 0:
            raise ValueError(f"seed: expected a non-negative integer, got {self.seed}")
        for name in ("total_steps", "horizon", "batch_size", "m0", "m", "epoch_length"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: expected a positive integer, got {getattr(self, name)}")
        if self.diagnostics_every < 0:
            raise ValueError(
                f"diagnostics_every: expected 0 (off) or more, got {self.diagnostics_every}"
            )
        if self.diagnostics_probes < 1:
            raise ValueError(
                f"diagnostics_probes: expected a positive integer, got {self.diagnostics_probes}"
            )
        if self.checkpoint_every < 1:
            raise ValueError(f"checkpoint_every: expected 1 or more, got {self.checkpoint_every}")
        if not 0.0 <= self.checkpoint_min_seconds < float("inf"):
            raise ValueError(
                "checkpoint_min_seconds: expected 0 or more seconds, got "
                f"{self.checkpoint_min_seconds}"
            )
        if self.workers < 0:
            raise ValueError(f"workers: expected 0 or more, got {self.workers}")
        if not self.restart_noise >= 0.0:
            raise ValueError(f"restart_noise: expected 0 (off) or more, got {self.restart_noise}")
        if not self.lr > 0.0:
            raise ValueError(f"lr: expected a positive step size, got {self.lr}")
        if not self.init_std > 0.0:
            raise ValueError(f"init_std: expected a positive number, got {self.init_std}")
        for name in ("lr", "init_std", "restart_noise", "mbpg_k", "mbpg_m", "mbpg_c"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name}: expected a finite number, got {getattr(self, name)}")
        # Two combinations that would run but not as asked (make_config refuses them as
        # settings the method does not use; a RunConfig built by hand comes here).
        if self.center_adv and self.correction == "importance":
            raise ValueError(
                "center_adv: an importance-weighted correction builds its Ψ from the rewards "
                "and the baseline, so centring cannot apply to it; set center_adv=False"
            )
        if self.restart_noise > 0.0 and "restart_noise" not in used_settings(self):
            raise ValueError(
                "restart_noise: the variance-triggered restart needs restart='every', "
                "anchor='previous' and momentum='none' (its variance model is that of "
                "d_t = d_{t0} + the corrections since)"
            )
        if any(h < 1 for h in self.hidden_sizes):
            raise ValueError(f"hidden_sizes: expected positive widths, got {self.hidden_sizes}")

    @property
    def method(self) -> str:
        """See :func:`method_name`."""
        return method_name(self.algo, self.to_dict())

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able values."""
        out = asdict(self)
        out["hidden_sizes"] = list(self.hidden_sizes)
        out["weight_clip"] = list(self.weight_clip)
        return out

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> RunConfig:
        """Inverse of :meth:`to_dict`; unknown keys are an error."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"config: unknown settings {unknown}")
        values = dict(values)
        if "hidden_sizes" in values:
            values["hidden_sizes"] = tuple(int(h) for h in values["hidden_sizes"])
        if "weight_clip" in values:
            values["weight_clip"] = tuple(float(w) for w in values["weight_clip"])
        if "correction" not in values and values.get("algo") in METHODS:
            # Written before the methods shared the axes: the method's own, except REINFORCE's
            # optimizer, which was a setting already.
            axes = METHODS[values["algo"]].axes()
            if values["algo"] == "reinforce":
                axes.pop("optimizer")
            else:
                values.pop("optimizer", None)
            values = {**axes, **values}
        return cls(**values)
