"""Short runs whose progress.csv and final θ are kept in tests/golden/, to prove that a change
to the algorithms leaves HAPG's and REINFORCE's numbers exactly as they were.

``python tests/golden_runs.py`` rewrites the files; do that only on purpose, for a change that
is meant to move the bits, and say so in docs/changelog.md. The files were first written on
commit 8d6d9db, before the family of methods shared one estimator class, and rewritten when
the linear baseline's fit moved into the core (a Cholesky solve in place of numpy's lstsq).

Bits depend on the CPU's kernels (hapg's own FMA kernels on x86-64; matrixmultiply elsewhere)
but not on numpy's CPU-specific loops (test_golden.py runs them again with numpy's AVX-512
loops off), and, for a MuJoCo task, on MuJoCo's version. Each file records the kernels, and a
MuJoCo run's file the versions its bits were found on (the first that wrote it, and any found
since to give the same bits; a rewrite lists only the version it ran on, since the bits it
writes are new); the test skips, saying why, on a machine that differs. The cart-pole, hapg's
own env, does not depend on MuJoCo, so its runs are checked whatever MuJoCo is installed.
"""

from __future__ import annotations

import csv
import hashlib
import json
import platform
import sys
import tempfile
from pathlib import Path
from typing import Any

GOLDEN = Path(__file__).parent / "golden"

#: name -> (algorithm, env, settings). Small budgets: a few iterations each, epoch starts and
#: corrections for HAPG, with and without the baseline, 0 and 2 workers.
RUNS: dict[str, tuple[str, str, dict[str, Any]]] = {
    "cartpole-hapg": (
        "hapg",
        "CartPole",
        dict(seed=0, workers=0, m0=1000, m=300, epoch_length=3, total_steps=4000),
    ),
    "cartpole-hapg-restart": (
        "hapg",
        "CartPole",
        dict(seed=1, workers=0, m0=1000, m=200, restart_noise=0.5, total_steps=4000),
    ),
    "cartpole-hapg-2workers": (
        "hapg",
        "CartPole",
        dict(seed=2, workers=2, m0=1000, m=300, epoch_length=3, total_steps=3000),
    ),
    "cartpole-reinforce": (
        "reinforce",
        "CartPole",
        dict(seed=0, workers=0, batch_size=600, total_steps=4000),
    ),
    "swimmer-hapg": (
        "hapg",
        "Swimmer-v5",
        dict(seed=0, workers=0, m0=2000, m=500, epoch_length=3, total_steps=5000),
    ),
    "swimmer-reinforce": (
        "reinforce",
        "Swimmer-v5",
        dict(seed=0, workers=0, batch_size=1000, total_steps=4000),
    ),
}

#: Wall-clock columns of progress.csv; every other column is exact.
TIME_COLUMNS = {"time/fps", "time/time_elapsed", "time/sample_seconds", "time/env_seconds"}


def kernels() -> str:
    """The CPU's kernel family, which the bits of every run depend on."""
    flags = ""
    if sys.platform == "linux":
        flags = Path("/proc/cpuinfo").read_text()
    fma = platform.machine() == "x86_64" and " fma" in flags
    return "x86-64-fma" if fma else "other"


def uses_mujoco(name: str) -> bool:
    return RUNS[name][1] != "CartPole"


def mujoco_version() -> str:
    import mujoco

    return str(mujoco.__version__)


def machine(name: str) -> dict[str, Any]:
    """What the bits of run ``name`` depend on besides the code, as its file records it."""
    here: dict[str, Any] = {"kernels": kernels()}
    if uses_mujoco(name):
        here["mujoco"] = [mujoco_version()]
    return here


def run(name: str) -> dict[str, Any]:
    """Train the named run in a scratch folder; its exact columns and θ's SHA-256."""
    algo, env, settings = RUNS[name]
    return run_settings(algo, env, settings)


def run_settings(algo: str, env: str, settings: dict[str, Any]) -> dict[str, Any]:
    """Train ``algo`` (a name of hapg.algos.ALGORITHMS) on ``env`` with ``settings`` (which
    hold ``total_steps``) in a scratch folder; its exact columns and θ's SHA-256."""
    import numpy as np

    from hapg.algos import ALGORITHMS

    settings = dict(settings)
    total = settings.pop("total_steps")
    cls = ALGORITHMS[algo]
    with tempfile.TemporaryDirectory() as tmp:
        model = cls(env, verbose=0, run_dir=tmp, **settings)
        model.learn(total)
        with (Path(tmp) / "progress.csv").open() as f:
            rows = [
                {k: v for k, v in row.items() if k not in TIME_COLUMNS} for row in csv.DictReader(f)
            ]
    theta = np.ascontiguousarray(model.policy.get_params(), dtype=np.float64)
    return {"rows": rows, "theta_sha256": hashlib.sha256(theta.tobytes()).hexdigest()}


def write_all() -> None:
    GOLDEN.mkdir(exist_ok=True)
    for name in RUNS:
        record = {"machine": machine(name), **run(name)}
        (GOLDEN / f"{name}.json").write_text(json.dumps(record, indent=1) + "\n")
        print(f"wrote {name}: {len(record['rows'])} rows")


if __name__ == "__main__":
    write_all()
