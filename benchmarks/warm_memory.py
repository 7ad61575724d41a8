"""Write to most of the machine's free memory and free it, so that a benchmark does not pay for
the host backing a VM's memory.

Run (from the repository root), to see whether a machine does this (the second write is then
many times faster than the first)::

    python benchmarks/warm_memory.py

bench_study_overhead.py and profile_iteration.py call :func:`touch_free_memory` in their own
process before they measure.

Why: some VMs' hosts back a guest's memory only when the guest first writes to it, and take it
back once it is freed. On the 2-core Zen 5 VM of benchmarks/results_study_overhead.txt, 18.3 GB
took 28-52 s to write the first time in a process and 1.5-1.7 s the second (freed in between),
and a new process's first write, a minute later, was slow again
(benchmarks/results_warm_memory.txt). A run's fresh buffers then cost microseconds a page:
in `python benchmarks/fresh_fits.py` there, a fresh process's first Humanoid-sized fit (5002
rows) took 45 and 79 ms in 2 of 8 processes without the write, against 32-34 ms in the other
6, and 32-35 ms in all 8 with it (the same file). That is the VM's cost, not one of a study's
iterations, which reuse buffers the run has already written.
"""

from __future__ import annotations

import time

import numpy as np

CHUNK = 1 << 28  # 256 MiB a chunk, held until the end, so that every chunk is a new page range


def available_bytes() -> int | None:
    """MemAvailable from /proc/meminfo, or None where there is none (not Linux)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


def touch_free_memory(fraction: float = 0.75) -> str:
    """Write to ``fraction`` of the available memory, twice, freeing it in between and after;
    returns a line for a results file with how long each pass took."""
    available = available_bytes()
    if available is None:
        return "memory not touched first: no /proc/meminfo here"
    chunks = max(1, int(available * fraction) // CHUNK)
    seconds = []
    for _ in range(2):
        started = time.perf_counter()
        held = [np.ones(CHUNK, dtype=np.uint8) for _ in range(chunks)]
        seconds.append(time.perf_counter() - started)
        del held
    gb = chunks * CHUNK / 1e9
    return (
        f"memory touched first: {gb:.1f} GB written in {seconds[0]:.1f} s, then again in "
        f"{seconds[1]:.1f} s (see benchmarks/warm_memory.py)"
    )


if __name__ == "__main__":
    print(touch_free_memory())
