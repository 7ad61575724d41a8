"""Type stubs for the Rust extension ``hapg._core`` (checked with ``mypy.stubtest``)."""

from collections.abc import Callable
from typing import Any, final

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "CHUNK",
    "CategoricalMLP",
    "GaussianMLP",
    "GaussianStepper",
    "NonFiniteObservation",
    "__version__",
    "linear_baseline_fit",
    "linear_baseline_predict",
    "masked_crc32c",
    "num_threads",
    "reward_to_go",
    "set_caller_only",
    "set_num_threads",
]

__version__: str
CHUNK: int

_F64 = NDArray[np.float64]

class NonFiniteObservation(ValueError):
    """The env returned an observation with NaN or an infinity in it."""

def set_num_threads(threads: int) -> None: ...
def num_threads() -> int: ...
def set_caller_only(on: bool) -> None: ...
def linear_baseline_fit(
    obs: _F64, step_index: NDArray[np.int64], targets: _F64, reg_coeff: float, attempts: int = 5
) -> _F64 | None: ...
def linear_baseline_predict(obs: _F64, step_index: NDArray[np.int64], weights: _F64) -> _F64: ...
def reward_to_go(rewards: _F64, lengths: NDArray[np.int64], gamma: float) -> _F64: ...
def masked_crc32c(data: bytes) -> int: ...

@final
class GaussianMLP:
    def __new__(cls, obs_dim: int, act_dim: int, hidden_sizes: list[int]) -> GaussianMLP: ...
    @property
    def num_params(self) -> int: ...
    @property
    def obs_dim(self) -> int: ...
    @property
    def act_dim(self) -> int: ...
    @property
    def macs_per_sample(self) -> int: ...
    def get_params(self) -> _F64: ...
    def set_params(self, theta: Any) -> None: ...
    def log_prob(self, obs: Any, actions: Any) -> _F64: ...
    def grad(self, obs: Any, actions: Any, weights: Any) -> _F64: ...
    def hvp(self, obs: Any, actions: Any, weights: Any, v: Any) -> _F64: ...
    def hapg_terms(
        self, obs: Any, actions: Any, weights: Any, lengths: Any, v: Any
    ) -> tuple[_F64, _F64]: ...
    def hapg_correction(
        self,
        obs: Any,
        actions: Any,
        weights: Any,
        lengths: Any,
        theta_prev: Any,
        v: Any,
        alphas: Any,
    ) -> _F64: ...
    def importance_terms(
        self,
        obs: Any,
        actions: Any,
        rewards: Any,
        baseline: Any,
        lengths: Any,
        discount: Any,
        theta_anchor: Any,
        *,
        per_decision: bool = False,
        clip: Any = None,
        self_normalize: bool = False,
    ) -> tuple[_F64, _F64, _F64]: ...
    def log_weights(
        self, obs: Any, actions: Any, lengths: Any, theta_anchor: Any, *, per_decision: bool = False
    ) -> _F64: ...
    def mode(self, obs: Any) -> _F64: ...
    def sample(self, obs: Any, rng: np.random.Generator) -> _F64: ...
    def stepper(
        self, rng: np.random.Generator, low: Any, high: Any, capacity: int
    ) -> GaussianStepper: ...

@final
class GaussianStepper:
    def step(self, obs: Any) -> _F64: ...
    def episode(
        self, env_step: Callable[[_F64], tuple[Any, ...]], obs: Any, horizon: int
    ) -> tuple[_F64, bool, float]: ...
    def take(self) -> tuple[_F64, _F64]: ...
    def __len__(self) -> int: ...

@final
class CategoricalMLP:
    def __new__(cls, obs_dim: int, n_actions: int, hidden_sizes: list[int]) -> CategoricalMLP: ...
    @property
    def num_params(self) -> int: ...
    @property
    def obs_dim(self) -> int: ...
    @property
    def n_actions(self) -> int: ...
    @property
    def macs_per_sample(self) -> int: ...
    def get_params(self) -> _F64: ...
    def set_params(self, theta: Any) -> None: ...
    def log_prob(self, obs: Any, actions: Any) -> _F64: ...
    def grad(self, obs: Any, actions: Any, weights: Any) -> _F64: ...
    def hvp(self, obs: Any, actions: Any, weights: Any, v: Any) -> _F64: ...
    def hapg_terms(
        self, obs: Any, actions: Any, weights: Any, lengths: Any, v: Any
    ) -> tuple[_F64, _F64]: ...
    def hapg_correction(
        self,
        obs: Any,
        actions: Any,
        weights: Any,
        lengths: Any,
        theta_prev: Any,
        v: Any,
        alphas: Any,
    ) -> _F64: ...
    def importance_terms(
        self,
        obs: Any,
        actions: Any,
        rewards: Any,
        baseline: Any,
        lengths: Any,
        discount: Any,
        theta_anchor: Any,
        *,
        per_decision: bool = False,
        clip: Any = None,
        self_normalize: bool = False,
    ) -> tuple[_F64, _F64, _F64]: ...
    def log_weights(
        self, obs: Any, actions: Any, lengths: Any, theta_anchor: Any, *, per_decision: bool = False
    ) -> _F64: ...
    def probs(self, obs: Any) -> _F64: ...
    def mode(self, obs: Any) -> Any: ...
    def sample(self, obs: Any, rng: np.random.Generator) -> Any: ...
