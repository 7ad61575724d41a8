"""HAPG's and REINFORCE's numbers are exactly those of the files in tests/golden/ (written by
tests/golden_runs.py; first before the methods shared one estimator class, which passed them
unchanged, then once more on purpose when the baseline fit moved into the core): a change
that is not meant to move a bit must not."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from golden_runs import GOLDEN, RUNS, kernels, mujoco_version, run, run_settings, uses_mujoco


@pytest.mark.parametrize("name", sorted(RUNS))
def test_the_run_gives_the_bits_it_gave_before(name):
    golden = json.loads((GOLDEN / f"{name}.json").read_text())
    recorded = golden["machine"]
    if kernels() != recorded["kernels"]:
        pytest.skip(f"bits were recorded with {recorded['kernels']} kernels, here {kernels()}")
    if uses_mujoco(name) and mujoco_version() not in recorded["mujoco"]:
        pytest.skip(
            f"bits were found on MuJoCo {', '.join(recorded['mujoco'])}, this is "
            f"{mujoco_version()}: if this one gives them too, add it to the file's list"
        )
    got = run(name)
    assert len(got["rows"]) == len(golden["rows"])
    for i, (row, expected) in enumerate(zip(got["rows"], golden["rows"], strict=True)):
        # Every column the run logged before is there, with the same text (repr of a float64).
        assert {k: row.get(k) for k in expected} == expected, f"row {i + 1}"
    assert got["theta_sha256"] == golden["theta_sha256"]


def numpy_avx512_targets() -> list[str]:
    """numpy's AVX-512 loops that this CPU takes (numpy picks its loops by CPU at import)."""
    try:
        from numpy._core import _multiarray_umath as umath
    except ImportError:  # numpy 1.x
        from numpy.core import _multiarray_umath as umath  # type: ignore[no-redef]
    found = umath.__cpu_features__
    return [t for t in umath.__cpu_dispatch__ if ("AVX512" in t or t == "X86_V4") and found.get(t)]


#: Short runs of every method, beside the golden ones: each method's own ingredients (its
#: weights, coins, momentum and step rules) with a baseline, centring, both Ψ and a MuJoCo task.
CPU_CHECKS: dict[str, tuple[str, str, dict[str, Any]]] = {
    **RUNS,
    **{
        f"cartpole-{algo}": (algo, "CartPole", dict(seed=3, workers=0, total_steps=3000))
        for algo in ("svrpg", "srvrpg", "stormpg", "pagepg", "ismbpg", "hambpg", "harpg", "nharpg")
    },
    "swimmer-svrpg-rtg": (
        "svrpg",
        "Swimmer-v5",
        dict(seed=4, workers=0, psi="reward_to_go", total_steps=4000),
    ),
    "swimmer-reinforce-rtg-centred": (
        "reinforce",
        "Swimmer-v5",
        dict(seed=5, workers=0, psi="reward_to_go", center_adv=True, batch_size=1000,
             total_steps=3000),
    ),
}  # fmt: skip


@pytest.mark.parametrize("name", sorted(CPU_CHECKS))
def test_the_bits_do_not_depend_on_numpys_cpu_specific_loops(name, tmp_path):
    """The same run with numpy's AVX-512 loops turned off gives the same bits.

    Some of those loops (exp, log and power) differ from the C library's in their last bits,
    so a run that used them would give other numbers on another CPU, and the golden files
    would only hold on machines like the one that wrote them. Only a CPU with AVX-512 has the
    second path to compare; elsewhere the test skips, saying so.
    """
    targets = numpy_avx512_targets()
    if not targets:
        pytest.skip("numpy takes no AVX-512 loop on this CPU: there is no second path to compare")
    algo, env, settings = CPU_CHECKS[name]
    code = (
        f"import json, sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); "
        "import golden_runs; "
        f"print(json.dumps(golden_runs.run_settings({algo!r}, {env!r}, {settings!r})))"
    )
    env_vars = {**os.environ, "NPY_DISABLE_CPU_FEATURES": " ".join(targets)}
    # From a scratch folder: `python -c` puts its working folder first on the path, and the
    # checkout's hapg/ (without the built extension) must not shadow the installed package.
    done = subprocess.run(
        [sys.executable, "-c", code], env=env_vars, capture_output=True, text=True, timeout=300,
        cwd=tmp_path,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout.splitlines()[-1]) == run_settings(algo, env, settings)


def test_discount_powers_are_the_c_librarys_pow():
    """γ^h is Python's float power, whatever the order and repetition of the step indices."""
    from hapg.returns import discount_powers

    rng = np.random.default_rng(0)
    steps = rng.integers(0, 1000, size=5000)
    for gamma in (0.0, 0.5, 0.99, 0.995, 1.0):
        got = discount_powers(gamma, steps)
        assert [float(g) for g in got] == [gamma ** int(h) for h in steps]
    assert discount_powers(0.99, np.zeros(0, dtype=np.int64)).shape == (0,)
