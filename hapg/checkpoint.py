"""Checkpoint files: numpy arrays plus a JSON header, in one ``.npz``, written atomically.

The file is written to a temporary name in the same folder, flushed to disk, then renamed over
the old one, so a crash or Ctrl-C at any moment leaves either the old checkpoint or the new
one, never a torn file. Loading never unpickles (``allow_pickle=False``).
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

CHECKPOINT_NAME = "checkpoint.npz"
FORMAT_VERSION = 1


def save_checkpoint(path: Path, arrays: dict[str, NDArray[Any]], meta: dict[str, Any]) -> None:
    """Write ``arrays`` and ``meta`` to ``path`` atomically."""
    header = {"format_version": FORMAT_VERSION, **meta}
    payload = {**arrays, "__meta__": np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)}
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **payload)  # type: ignore[arg-type]
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp_name, path)
    except BaseException:
        Path(tmp_name).unlink(missing_ok=True)
        raise


def load_checkpoint(path: Path) -> tuple[dict[str, NDArray[Any]], dict[str, Any]]:
    """Read what :func:`save_checkpoint` wrote: ``(arrays, meta)``."""
    if path.is_dir():
        path = path / CHECKPOINT_NAME
    if not path.exists():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files if k != "__meta__"}
            meta = json.loads(data["__meta__"].tobytes().decode())
    except (OSError, ValueError, KeyError) as e:
        raise ValueError(f"{path}: not a hapg checkpoint ({e})") from None
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path}: checkpoint format {meta.get('format_version')} is not supported")
    return arrays, meta
