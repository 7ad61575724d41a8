"""Learning-curve figures: mean episode return against system probes (the paper's axes)."""

from __future__ import annotations

import csv
from pathlib import Path


def read_progress(path: Path) -> dict[str, list[float]]:
    """progress.csv as columns of floats (empty cells are skipped per column)."""
    columns: dict[str, list[float]] = {}
    with path.open(newline="") as f:
        for row in csv.DictReader(f):
            for key, value in row.items():
                if value not in ("", None):
                    columns.setdefault(key, []).append(float(value))
    return columns


def plot_learning_curve(progress_csv: Path, out_png: Path, title: str | None = None) -> None:
    """Write a PNG of ``rollout/ep_rew_mean`` against ``time/system_probes``."""
    import matplotlib

    matplotlib.use("Agg")  # files only; never needs a display
    import matplotlib.pyplot as plt

    columns = read_progress(progress_csv)
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    ax.plot(columns.get("time/system_probes", []), columns.get("rollout/ep_rew_mean", []))
    ax.set_xlabel("system probes")
    ax.set_ylabel("mean episode return")
    ax.set_title(title or progress_csv.parent.name)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    tmp = out_png.with_suffix(".tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(out_png)
