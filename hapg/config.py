"""The settings of one training run, written to the run folder as config.json."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any, Literal

from hapg.returns import PSI_KINDS

ALGOS = ("hapg", "reinforce")


def method_name(algo: str, restart_noise: float = 0.0) -> str:
    """The name under which studies file and report a run: its algorithm, with hapg's named
    option when it is on ("hapg-restart0.5" for HAPG with ``restart_noise=0.5``)."""
    return f"{algo}-restart{restart_noise:g}" if algo == "hapg" and restart_noise > 0 else algo


@dataclass
class RunConfig:
    """Everything that decides a run's numbers. Presets fill it (hapg.presets)."""

    env: str
    """Gymnasium env id the run trains on (a preset's task name is resolved to its id)."""
    algo: Literal["hapg", "reinforce"]
    """The algorithm."""
    seed: int = 0
    """Run seed: the initial policy, every env, the policy's noise and HAPG's a_j derive from it."""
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
    baseline: Literal["linear", "none"] = "linear"
    """State-dependent baseline: garage's linear feature baseline, or none."""
    lr: float = 0.01
    """REINFORCE: the optimizer's learning rate. HAPG: η, the length of each normalized step."""
    batch_size: int = 5000
    """REINFORCE: probes per iteration."""
    optimizer: Literal["adam", "sgd"] = "adam"
    """REINFORCE: the ascent rule."""
    center_adv: bool = True
    """Centre and scale Ψ over each batch (garage's center_adv). Off for HAPG: see design.md §2."""
    m0: int = 5000
    """HAPG: |M0|, probes of the large batch at the start of each epoch."""
    m: int = 500
    """HAPG: |M|, probes of each inner batch."""
    epoch_length: int = 10
    """HAPG: p, iterations per epoch (one large batch, then p − 1 corrected ones)."""
    restart_noise: float = 0.0
    """HAPG: κ. 0 (the default) is Algorithm 1 as printed: a new epoch every p iterations. With
    κ > 0 an epoch also ends as soon as the estimated standard error of g_t exceeds κ‖g_t‖
    (hapg's variance-triggered restart; see :class:`hapg.HAPG`)."""
    workers: int = 2
    """Sampler worker processes (0 samples in the main process). Part of the seed's meaning."""
    checkpoint_every: int = 10
    """Iterations between checkpoints (one is also written at the end and on Ctrl-C)."""
    diagnostics_every: int = 0
    """Every K iterations (0: never), compare the gradient estimate the iteration stepped along
    with an independent large-batch gradient at the same θ, and log the cosine and relative
    error (``diagnostics/*``). Its probes are not counted in the budget, and it samples on its
    own random stream, so the run's numbers are the same with or without it."""
    diagnostics_probes: int = 20_000
    """Probes of each independent diagnostics batch."""

    def validate(self) -> None:
        """Raise ValueError naming the first setting that cannot be right."""
        if self.algo not in ALGOS:
            raise ValueError(f"algo: expected one of {ALGOS}, got {self.algo!r}")
        if self.psi not in PSI_KINDS:
            raise ValueError(f"psi: expected one of {PSI_KINDS}, got {self.psi!r}")
        if self.baseline not in ("linear", "none"):
            raise ValueError(f"baseline: expected 'linear' or 'none', got {self.baseline!r}")
        if self.optimizer not in ("adam", "sgd"):
            raise ValueError(f"optimizer: expected 'adam' or 'sgd', got {self.optimizer!r}")
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"gamma: expected a discount in [0, 1], got {self.gamma}")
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
        if self.workers < 0:
            raise ValueError(f"workers: expected 0 or more, got {self.workers}")
        if not self.restart_noise >= 0.0:
            raise ValueError(f"restart_noise: expected 0 (off) or more, got {self.restart_noise}")
        if not self.lr > 0.0:
            raise ValueError(f"lr: expected a positive step size, got {self.lr}")
        if not self.init_std > 0.0:
            raise ValueError(f"init_std: expected a positive number, got {self.init_std}")
        if any(h < 1 for h in self.hidden_sizes):
            raise ValueError(f"hidden_sizes: expected positive widths, got {self.hidden_sizes}")

    @property
    def method(self) -> str:
        """See :func:`method_name`."""
        return method_name(self.algo, self.restart_noise)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able values."""
        out = asdict(self)
        out["hidden_sizes"] = list(self.hidden_sizes)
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
        return cls(**values)
