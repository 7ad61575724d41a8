"""The linear baseline's fit on Humanoid's 700 features, timed the same way under two builds.

Run (from the repository root), alternating the installed build and another one, such as a
``pip install --no-deps --target /tmp/build-before .`` of an earlier commit::

    python benchmarks/baseline_fit_ab.py
    PYTHONPATH=/tmp/build-before python benchmarks/baseline_fit_ab.py

For 5000, 1000 and 500 rows of standard-normal observations of 348 entries (step indices
0..499 repeating), it prints the median of 9 calls of ``hapg._core.linear_baseline_fit`` on one
core, and an MD5 of the weights' bytes, so that two builds can be compared for speed and for
their bits. 5000 rows are fitted in the primal form, 1000 in the primal form too (the Gram
matrix of 700 features is the cheaper system), 500 in the dual form.
"""

from __future__ import annotations

import hashlib
import time

import numpy as np

import hapg
from hapg import _core


def main() -> None:
    hapg.set_num_threads(1)
    rng = np.random.default_rng(0)
    cells = []
    for rows in (5000, 1000, 500):
        obs = rng.normal(size=(rows, 348))
        step_index = (np.arange(rows) % 500).astype(np.int64)
        targets = rng.normal(size=rows)
        times = []
        for _ in range(9):
            started = time.perf_counter()
            weights = _core.linear_baseline_fit(obs, step_index, targets, 1e-5, 5)
            times.append(time.perf_counter() - started)
        digest = hashlib.md5(weights.tobytes()).hexdigest()[:8]
        cells.append(f"{rows} rows {1e3 * float(np.median(times)):.2f} ms (weights {digest})")
    print(f"hapg from {hapg.__file__}: " + "; ".join(cells))


if __name__ == "__main__":
    main()
