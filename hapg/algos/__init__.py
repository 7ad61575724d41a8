"""The algorithms: each a small class over the shared sampler, policy and baseline."""

from hapg.algos.base import Algorithm, TrainingError, load
from hapg.algos.hapg import HAPG
from hapg.algos.reinforce import REINFORCE

ALGORITHMS: dict[str, type[Algorithm]] = {"hapg": HAPG, "reinforce": REINFORCE}

__all__ = ["ALGORITHMS", "HAPG", "REINFORCE", "Algorithm", "TrainingError", "load"]
