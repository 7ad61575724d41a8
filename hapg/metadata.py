"""What a run folder's config.json records beside the settings: the commit and the versions."""

from __future__ import annotations

import platform
import subprocess
import sys
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np


def run_metadata() -> dict[str, Any]:
    """The git commit and package versions, for config.json (garage's metadata.json)."""
    import gymnasium
    import mujoco

    import hapg

    # The commit of the code that runs: the checkout's own when hapg runs from one (an
    # editable install); otherwise the one its extension was built from, since pip install .
    # copies the code out of the checkout (into site-packages, which may itself sit inside a
    # checkout whose HEAD has moved on since).
    # (An extension built before it recorded its commit has no __git_commit__.)
    commit = getattr(hapg._core, "__git_commit__", "") or None
    package = Path(hapg.__file__).parent
    if (package.parent / "pyproject.toml").exists() and (package.parent / "Cargo.toml").exists():
        try:
            out = subprocess.run(
                ["git", "rev-parse", "HEAD"],
                cwd=package.parent,
                capture_output=True,
                text=True,
                timeout=5,
            )
            commit = out.stdout.strip() or None if out.returncode == 0 else commit
        except (OSError, subprocess.SubprocessError):
            pass
    return {
        "git_commit": commit,
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "command": sys.argv,
        "versions": {
            "hapg": hapg.__version__,
            "python": platform.python_version(),
            "numpy": np.__version__,
            "gymnasium": gymnasium.__version__,
            "mujoco": mujoco.__version__,
        },
    }
