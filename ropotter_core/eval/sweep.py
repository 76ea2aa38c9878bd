"""Parallel, resumable sweeps: one result file per job, written atomically, so a cut-off run loses at most
the jobs that were in flight.

A job is a JSON-able dict with a ``key`` (its file name). ``run_sweep`` runs the jobs not yet on disk in
worker processes (spawned: torch and mitsuba keep threads and global state that a fork would copy
half-initialised) and writes ``<dir>/<key>.json`` (plus ``<key>.npz`` for arrays) through a temporary
file and ``os.replace``: a file is either complete or absent. The JSON is written last and also holds
the job itself; on resume a file whose job differs from the one asked for (another checkpoint, other
seconds) is an error, not silently reused.

The job function is named as ``"module:function"`` so a spawned worker can import it; it returns a
dict whose numpy array values go to the ``.npz``.
"""

from __future__ import annotations

import importlib
import json
import os
import sys
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np


class SweepError(ValueError):
    """The sweep cannot run as asked (existing results without --resume, a changed job, a bad key)."""


@dataclass(frozen=True)
class SweepResult:
    results: dict[str, dict]  # key -> result (arrays loaded back from the .npz)
    ran: tuple[str, ...]  # keys computed by this call
    reused: tuple[str, ...]  # keys found on disk (resume)
    failed: dict[str, str]  # key -> error message of a job that raised
    not_run: tuple[str, ...] = ()  # keys left unfinished on purpose (``run_missing=False``)


def _resolve(fn: str) -> Callable[[dict], dict]:
    mod, _, name = fn.partition(":")
    if not mod or not name:
        raise SweepError(f"job function must be 'module:function', got {fn!r}")
    return getattr(importlib.import_module(mod), name)


def _write_atomic(path: Path, write: Callable[[Path], None]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    os.replace(tmp, path)


def save_result(folder: Path, job: dict, result: dict) -> None:
    """``<key>.npz`` (arrays) then ``<key>.json`` (the rest and the job): complete or absent."""
    key = job["key"]
    arrays = {k: np.asarray(v) for k, v in result.items() if isinstance(v, np.ndarray)}
    rest = {k: v for k, v in result.items() if k not in arrays}
    if arrays:
        def w_npz(p: Path) -> None:
            with open(p, "wb") as fh:
                np.savez_compressed(fh, **arrays)
        _write_atomic(folder / f"{key}.npz", w_npz)
    payload = {"job": job, "result": rest, "arrays": sorted(arrays)}
    _write_atomic(folder / f"{key}.json", lambda p: p.write_text(json.dumps(payload, indent=1, default=float)))


def load_result(folder: Path, key: str) -> tuple[dict, dict] | None:
    """(job, result with arrays) of a finished job, or None if it has not finished."""
    js = folder / f"{key}.json"
    if not js.is_file():
        return None
    payload = json.loads(js.read_text())
    res = dict(payload["result"])
    if payload.get("arrays"):
        with np.load(folder / f"{key}.npz") as z:
            for k in payload["arrays"]:
                res[k] = z[k]
    return payload["job"], res


def _init_worker(threads: int) -> None:
    """Before anything imports torch or numpy's BLAS: each worker's share of the cores."""
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = str(max(1, threads))


def _run_one(fn: str, job: dict, folder: str, threads: int) -> str:
    f = _resolve(fn)
    torch = sys.modules.get("torch")  # only if the job's module uses it: importing torch costs seconds
    if torch is not None:
        torch.set_num_threads(max(1, threads))
    result = f(job)
    save_result(Path(folder), job, result)
    return job["key"]


def _what(job: dict, same_except: tuple[str, ...]) -> dict:
    return {k: v for k, v in job.items() if k not in same_except}


def run_sweep(
    jobs: Iterable[dict],
    folder: str | os.PathLike,
    fn: str,
    workers: int = 2,
    resume: bool = False,
    progress: bool = True,
    desc: str = "sweep",
    threads_per_worker: int | None = None,
    run_missing: bool = True,
    same_except: tuple[str, ...] = (),
) -> SweepResult:
    """Run every job not already finished in ``folder``; ``workers`` processes (1: in this process).
    ``run_missing=False`` only collects what is finished (a report while the sweep goes on elsewhere).
    ``same_except``: job keys that say where, not what (a checkpoint's path when its sha256 is in the
    job): a stored result whose job differs only in them is reused."""
    from tqdm import tqdm

    jobs = list(jobs)
    keys = [j.get("key") for j in jobs]
    if any(not isinstance(k, str) or not k or "/" in k or k.startswith(".") for k in keys):
        raise SweepError("every job needs a 'key' that is a plain file name")
    if len(set(keys)) != len(keys):
        raise SweepError("job keys must be unique")
    if not (isinstance(workers, int) and workers >= 1):
        raise SweepError(f"workers must be a positive integer, got {workers!r}")
    _resolve(fn)  # fail before any process starts
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    done: dict[str, dict] = {}
    for j in jobs:
        got = load_result(folder, j["key"])
        if got is None:
            continue
        if not resume:
            raise SweepError(
                f"{folder} already holds results (e.g. {j['key']}.json): pass --resume to continue that run, "
                "or choose another --out"
            )
        if _what(got[0], same_except) != _what(json.loads(json.dumps(j, default=float)), same_except):
            raise SweepError(f"{folder}/{j['key']}.json was made by a different job {got[0]} (now {j}); use another --out")
        done[j["key"]] = got[1]
    todo = [j for j in jobs if j["key"] not in done]
    if not run_missing:
        return SweepResult(dict(done), (), tuple(done), {}, tuple(j["key"] for j in todo))
    threads = threads_per_worker or max(1, (os.cpu_count() or 2) // workers)
    failed: dict[str, str] = {}
    ran: list[str] = []
    with tqdm(total=len(jobs), initial=len(done), desc=desc, unit="job", disable=not progress) as bar:
        if workers == 1 or len(todo) <= 1:
            for j in todo:
                try:
                    _run_one(fn, j, str(folder), threads)
                    ran.append(j["key"])
                except Exception as e:  # one bad job must not lose the others
                    failed[j["key"]] = f"{type(e).__name__}: {e}"
                bar.update(1)
        else:
            import multiprocessing as mp

            with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                     initializer=_init_worker, initargs=(threads,)) as ex:
                futs = {ex.submit(_run_one, fn, j, str(folder), threads): j["key"] for j in todo}
                pending = set(futs)
                while pending:
                    fin, pending = wait(pending, return_when=FIRST_COMPLETED)
                    for f in fin:
                        k = futs[f]
                        try:
                            f.result()
                            ran.append(k)
                        except Exception as e:
                            failed[k] = f"{type(e).__name__}: {e}"
                        bar.update(1)
    results = dict(done)
    for k in ran:
        got = load_result(folder, k)
        if got is not None:
            results[k] = got[1]
    return SweepResult(results, tuple(ran), tuple(done), failed)


def job_key(*parts: Any) -> str:
    """A file-name-safe key from parts (``dp3_wide_250g_s0``)."""
    s = "_".join(str(p) for p in parts)
    return "".join(c if c.isalnum() or c in "-_." else "-" for c in s)
