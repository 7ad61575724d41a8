"""The baseline's first fits in a fresh process, with and without the free memory written first.

Run (from the repository root)::

    python benchmarks/fresh_fits.py            # 8 fresh processes each way, alternated

Each fresh process fits Humanoid-sized systems (700 features) in the order a Humanoid HAPG run's
first iterations fit them, 5002 rows and then 506, 509 and 515 (random observations: a fit's
work does not depend on the values), once each, and prints the milliseconds of each fit. Half
of the processes first write to three quarters of the free memory and free it
(``warm_memory.touch_free_memory``), as bench_study_overhead.py does. On a VM whose host backs
a page only at its first write, a fit whose buffers are larger than any before it can wait for
the host. Results: benchmarks/results_warm_memory.txt.
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
from pathlib import Path

ROWS = (5002, 506, 509, 515)
RUNS = 8

CHILD = f"""
import sys, time
import numpy as np
sys.path.insert(0, sys.argv[2])  # benchmarks/, for warm_memory
import hapg
from hapg import _core
if sys.argv[1] == "warm":
    from warm_memory import touch_free_memory
    touch_free_memory()
hapg.set_num_threads(1)
rng = np.random.default_rng(0)
times = []
for rows in {ROWS}:
    obs = rng.standard_normal((rows, 348))
    step_index = (np.arange(rows) % 22).astype(np.int64)  # Humanoid's early episodes
    targets = rng.standard_normal(rows)
    started = time.perf_counter()
    _core.linear_baseline_fit(obs, step_index, targets, 1e-5, 5)
    times.append(time.perf_counter() - started)
print(" / ".join(f"{{t * 1e3:.1f}}" for t in times))
"""


def main() -> None:
    print(f"ms for fits of {' / '.join(map(str, ROWS))} rows, each line a fresh process")
    for _ in range(RUNS):
        for way in ("cold", "warm"):
            # Run outside the checkout, whose hapg/ (without its built extension) would shadow
            # the installed package.
            out = subprocess.run(
                [sys.executable, "-c", CHILD, way, str(Path(__file__).resolve().parent)],
                capture_output=True,
                text=True,
                check=True,
                cwd=tempfile.gettempdir(),
            )
            print(f"{way}: {out.stdout.strip()}", flush=True)


if __name__ == "__main__":
    main()
