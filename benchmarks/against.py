"""Ours against another revision, side by side: each round runs a benchmark loop in a fresh process that
imports ``ropotter_core`` from this checkout and from ``git archive REV`` (the checkout is untouched),
alternately, so both see the same machine load."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def run_loop(package_root: str, call: str, what: str) -> dict:
    """``call`` (a Python expression returning a JSON-able dict, e.g. ``"_cell_loop(...)"`` after
    ``from benchmarks.cell import _cell_loop``) in a fresh process importing ``ropotter_core`` from
    ``package_root``; raises if the process failed or imported another package."""
    code = f"import json, ropotter_core; {call}; r['package'] = ropotter_core.__file__; print(json.dumps(r))"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([package_root, str(ROOT)]))
    # the working directory comes first on sys.path: run where the package under test is
    out = subprocess.run([sys.executable, "-c", code], cwd=package_root, env=env, capture_output=True, text=True)
    if out.returncode != 0:
        raise RuntimeError(f"{what} failed for {package_root}: {out.stderr.strip()[-2000:]}")
    r = json.loads(out.stdout.strip().splitlines()[-1])
    if not Path(r["package"]).resolve().is_relative_to(Path(package_root).resolve()):
        raise RuntimeError(f"{what} imported {r['package']}, not the package under {package_root}")
    return r


def rounds(rev: str, n: int, call: str, what: str) -> tuple[list[dict], list[dict]]:
    """``n`` alternating rounds of ``call`` on ours and on ``rev``: (ours, theirs)."""
    from tqdm import tqdm

    with tempfile.TemporaryDirectory(prefix="ropotter-bench-") as tmp:
        arch = subprocess.run(["git", "archive", "--format=tar", rev, "ropotter_core"], cwd=ROOT, capture_output=True)
        if arch.returncode != 0:
            raise ValueError(f"--against {rev!r}: {arch.stderr.decode().strip()}")
        subprocess.run(["tar", "-x", "-C", tmp], input=arch.stdout, check=True)
        ours, theirs = [], []
        for _ in tqdm(range(n), desc=f"{what}: ours vs {rev}", leave=False):
            ours.append(run_loop(str(ROOT), call, what))
            theirs.append(run_loop(tmp, call, what))
    return ours, theirs
