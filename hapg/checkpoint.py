"""Checkpoint files: numpy arrays plus a JSON header, in one ``.npz``, written atomically.

The file is written to a temporary name in the same folder, flushed to disk, then renamed over
the old one, so a crash or Ctrl-C at any moment leaves either the old checkpoint or the new
one, never a torn file. A run folder also keeps the checkpoint before the latest
(``checkpoint-previous.npz``), so that a latest one damaged later (a full disk, a copy cut
short) can still be resumed from the one before. Loading never unpickles
(``allow_pickle=False``).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

CHECKPOINT_NAME = "checkpoint.npz"
PREVIOUS_CHECKPOINT_NAME = "checkpoint-previous.npz"
FORMAT_VERSION = 1


def save_checkpoint(
    path: Path,
    arrays: dict[str, NDArray[Any]],
    meta: dict[str, Any],
    *,
    keep_previous: bool = False,
) -> None:
    """Write ``arrays`` and ``meta`` to ``path`` atomically; with ``keep_previous``, the file it
    replaces becomes ``checkpoint-previous.npz`` beside it (and ``path`` exists throughout)."""
    header = {"format_version": FORMAT_VERSION, **meta}
    payload = {**arrays, "__meta__": np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)}
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **payload)  # type: ignore[arg-type]
            f.flush()
            os.fsync(f.fileno())
        if keep_previous and path.exists():
            _keep_as_previous(path)
        os.replace(tmp_name, path)
    except BaseException:
        Path(tmp_name).unlink(missing_ok=True)
        raise


def _keep_as_previous(path: Path) -> None:
    """Put a copy of ``path`` at checkpoint-previous.npz atomically, leaving ``path`` in place
    (a hard link where the file system has them)."""
    previous = path.parent / PREVIOUS_CHECKPOINT_NAME
    fd, tmp_name = tempfile.mkstemp(prefix=previous.name + ".", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        try:
            os.unlink(tmp_name)
            os.link(path, tmp_name)
        except OSError:
            shutil.copyfile(path, tmp_name)
        os.replace(tmp_name, previous)
    except BaseException:
        Path(tmp_name).unlink(missing_ok=True)
        raise


#: What a run folder holds from its first iteration on (config.json from its start).
RUN_FILES = ("config.json", "progress.csv", CHECKPOINT_NAME)


def holds_run(folder: Path) -> bool:
    """Whether ``folder`` holds a run, or what is left of one."""
    return any((folder / name).exists() for name in RUN_FILES)


def load_checkpoint(path: Path) -> tuple[dict[str, NDArray[Any]], dict[str, Any]]:
    """Read what :func:`save_checkpoint` wrote: ``(arrays, meta)``."""
    if path.is_dir():
        path = path / CHECKPOINT_NAME
    if not path.exists():
        raise FileNotFoundError(f"no checkpoint at {path}{_previous_hint(path)}")
    try:
        # Opened here, so that the file is closed when numpy cannot read it.
        with path.open("rb") as f:
            if not zipfile.is_zipfile(f):  # numpy would try it as a pickle, and say so
                raise ValueError("it is not a complete .npz (zip) file")
            f.seek(0)
            with np.load(f, allow_pickle=False) as data:
                arrays = {k: data[k] for k in data.files if k != "__meta__"}
                meta = json.loads(data["__meta__"].tobytes().decode())
        if not isinstance(meta, dict):
            raise ValueError("its header is not a JSON object")
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
        raise ValueError(
            f"{path}: damaged or not a hapg checkpoint ({type(e).__name__}: {e}){_previous_hint(path)}"
        ) from None
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path}: checkpoint format {meta.get('format_version')} is not supported")
    return arrays, meta


def _previous_hint(path: Path) -> str:
    """Where the checkpoint before a run folder's latest is, if it is there."""
    previous = path.parent / PREVIOUS_CHECKPOINT_NAME
    if path.name != CHECKPOINT_NAME or not previous.exists():
        return ""
    return (
        f"; the checkpoint before it is {previous}: go on from there with "
        f"hapg train --resume {previous} (or hapg.load of that file)"
    )


def check_run_record(run_dir: Path) -> None:
    """A ValueError naming ``run_dir``'s config.json if it is there but not readable JSON."""
    path = run_dir / "config.json"
    if not path.exists():
        return
    try:
        record = json.loads(path.read_text())
        if not isinstance(record, dict) or not isinstance(record.get("config"), dict):
            raise ValueError("expected an object with the run's settings under 'config'")
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise ValueError(f"{path}: not a readable run record ({type(e).__name__}: {e})") from None
