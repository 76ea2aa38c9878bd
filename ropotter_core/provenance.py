"""Which code made an artefact: the package version and, in a git checkout, the commit (and whether the
tree had uncommitted changes). Stamped on episode stores so a dataset says what recorded it."""

from __future__ import annotations

import functools
import subprocess
from importlib import metadata
from pathlib import Path


@functools.lru_cache(maxsize=1)
def code_version() -> str:
    """``"ropotter 0.1.0"``, plus ``" git <sha12>"`` and ``"+dirty"`` when run from a git checkout."""
    try:
        v = f"ropotter {metadata.version('ropotter')}"
    except metadata.PackageNotFoundError:
        v = "ropotter (not installed)"
    root = Path(__file__).resolve().parent.parent
    if not (root / ".git").exists():
        return v
    try:
        sha = subprocess.run(["git", "-C", str(root), "rev-parse", "--short=12", "HEAD"], capture_output=True,
                             text=True, timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no", "--",
                                "ropotter_core", "app"], capture_output=True, text=True, timeout=10,
                               check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return v
    return f"{v} git {sha}{'+dirty' if dirty else ''}"
