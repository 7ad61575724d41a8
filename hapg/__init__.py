"""hapg: Hessian Aided Policy Gradient (Shen et al., ICML 2019) with an exact Rust core."""

from hapg._core import __version__, num_threads, set_num_threads
from hapg.policies import CategoricalMLPPolicy, GaussianMLPPolicy

__all__ = [
    "CategoricalMLPPolicy",
    "GaussianMLPPolicy",
    "__version__",
    "num_threads",
    "set_num_threads",
]
