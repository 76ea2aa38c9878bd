"""Content digests of files (checkpoints, CLIP weights): streamed, so a large file is never read whole."""

from __future__ import annotations

import hashlib
from pathlib import Path


def update_from_file(h, path: str | Path) -> None:
    """Feed a file's bytes into the hash object ``h``."""
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    update_from_file(h, path)
    return h.hexdigest()
