"""The episode store: zarr (format 2) in the DP3 / Diffusion Policy ReplayBuffer layout plus our streams.

Format 2 on disk because DP3's and Diffusion Policy's ``ReplayBuffer`` run on zarr 2, which cannot read
format 3; zarr 3 (ours) reads and writes format 2 as well.

See ``schema`` for the layout. This module owns how episodes get in and out safely:

* An episode being recorded lives in ``staging/`` (its own ``data/``, ``obs/`` and ``frames/``), which
  the ReplayBuffer readers never look at, so the committed part of the store is consistent at every
  instant. The recorder flushes staging at least once a second: a process killed mid-episode loses at
  most that last second.
* ``commit`` appends staging's ticks and observations to ``data/`` and ``obs/`` (small: a few MB),
  moves ``staging/frames`` to ``frames/episode_<k>`` with one directory rename (frames are never
  copied), writes the episode's metadata and finally ``meta/episode_ends``: that last write is the
  commit point. ``discard`` deletes ``staging/``: nothing of the take is left behind.
* Opening for writing repairs what a crash can leave: array tails past the last committed episode are
  cut off, and a leftover ``staging/`` is committed as an episode flagged ``interrupted`` (label
  ``unknown``) holding every row that was flushed before the crash.

Bad input (not a zarr store, a foreign or newer store, a missing key) raises ``StoreError`` (a
ValueError) naming the file and the key.
"""

from __future__ import annotations

import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ropotter_core.data import schema
from ropotter_core.provenance import code_version

LAYOUT = "replay_buffer"
FRAME_CHUNK = 8  # frames per chunk: the recorder hands over whole chunks, so appends never rewrite one
STAGING = "staging"


class StoreError(ValueError):
    """A store that cannot be used as asked; the message names the file and the key."""


def _zarr():
    import zarr

    return zarr


def _data_compressor():
    import numcodecs

    return numcodecs.Zstd(level=3)


def _frame_compressor(kind: str):
    import numcodecs

    # measured on the cell's frames (tests/data session, 1 thread): blosc-lz4 with byte shuffle decodes
    # in 0.03 ms a frame (depth) and 0.02 ms (colour) against 0.19 / 0.10 ms for the zstd level 1 +
    # bit shuffle used before, for 2.0-3.6x (depth) and 29-31x (colour) instead of 3.1-6.0x and 57-62x.
    # Replay decodes every frame, so decoding speed wins; zarr reads the codec from each array's
    # metadata, so stores written with the older codec open unchanged.
    return numcodecs.Blosc(cname="lz4", clevel=5, shuffle=numcodecs.Blosc.SHUFFLE)


def chunk_rows(shape: tuple[int, ...], target_bytes: int = 1 << 20, itemsize: int = 4) -> int:
    """Rows per chunk so a chunk holds about ``target_bytes`` (at least 16, at most 4096 rows)."""
    row = int(np.prod(shape, dtype=np.int64)) * itemsize if shape else itemsize
    return int(np.clip(target_bytes // max(row, 1), 16, 4096))


def _create(group, name: str, row_shape: tuple[int, ...], dtype: str, chunks0: int | None = None, kind: str = ""):
    chunks = (chunks0 or chunk_rows(row_shape, itemsize=np.dtype(dtype).itemsize), *row_shape)
    comp = _frame_compressor(kind) if kind else _data_compressor()
    fill = np.nan if np.dtype(dtype).kind == "f" else 0
    return group.create_array(name, shape=(0, *row_shape), chunks=chunks, dtype=dtype, compressors=comp,
                              fill_value=fill)


def pose7(pose) -> np.ndarray:
    """A Pose as position + quaternion wxyz (7,); NaN for None."""
    if pose is None:
        return np.full(7, np.nan)
    return np.concatenate([pose.position, pose.quat_wxyz])


@dataclass(frozen=True)
class EpisodeView:
    """Where one committed episode lives: tick rows, observation rows, and its metadata."""

    index: int
    rows: slice
    obs_rows: slice
    meta: dict[str, Any]

    @property
    def n_ticks(self) -> int:
        return self.rows.stop - self.rows.start


class EpisodeStore:
    """A RoPotter episode store on disk (a directory). ``EpisodeStore.open`` or ``EpisodeStore.create``."""

    def __init__(self, path: Path, root, writable: bool) -> None:
        self.path = Path(path)
        self.root = root
        self.writable = writable
        self.repair_notes: list[str] = []  # what opening for writing repaired or recovered
        self.direct_reads = True  # decode frame chunk files directly (False: everything through zarr)

    # ------------------------------------------------------------------ opening
    @classmethod
    def create(cls, path: str | Path, force: bool = False) -> EpisodeStore:
        """A new empty store at ``path``; an existing path is refused unless ``force``."""
        p = Path(path)
        if p.exists():
            if not force:
                raise FileExistsError(f"{p} already exists (use --force to overwrite)")
            if p.is_dir():
                shutil.rmtree(p)
            else:
                p.unlink()
        zarr = _zarr()
        root = zarr.open_group(str(p), mode="w", zarr_format=2)
        for k, (shape, dtype) in schema.ALL_TICK_KEYS.items():
            _create(root, f"data/{k}", shape, dtype)
        for k, (shape, dtype) in schema.OBS_KEYS.items():
            _create(root, f"obs/{k}", shape, dtype)
        root.require_group("frames")
        for name in ("episode_ends", "obs_episode_ends"):
            _create(root, f"meta/{name}", (), "int64", chunks0=1024)
        root.attrs.update({
            "schema_version": schema.SCHEMA_VERSION,
            "layout": LAYOUT,
            "created_by": "ropotter_core.data.store",
            "created_at": time.time(),
            "code_version": code_version(),  # which code recorded it (git commit, +dirty)
            "control_hz": schema.CONTROL_HZ,
            "episodes": [],
            "labels": [],
        })
        return cls(p, root, True)

    @classmethod
    def open(cls, path: str | Path, mode: str = "r", create: bool = False) -> EpisodeStore:
        """Open (``mode`` "r" read-only, "a" read-write and repair); ``create`` makes a missing one."""
        if mode not in ("r", "a"):
            raise ValueError(f"store mode must be 'r' or 'a', got {mode!r}")
        p = Path(path)
        if not p.exists():
            if create and mode == "a":
                return cls.create(p)
            raise FileNotFoundError(f"dataset {p} does not exist")
        if not ((p / ".zgroup").is_file() or (p / "zarr.json").is_file()):
            raise StoreError(f"{p}: not a zarr store (no {p / '.zgroup'} or {p / 'zarr.json'})")
        zarr = _zarr()
        try:
            root = zarr.open_group(str(p), mode="r" if mode == "r" else "r+")
        except Exception as e:  # zarr raises several types for corrupt metadata
            raise StoreError(f"{p}: cannot open as a zarr group ({type(e).__name__}: {e})") from None
        store = cls(p, root, mode == "a")
        store._check_header()
        if mode == "a":
            store.repair_notes = store.repair()
        store.validate()
        return store

    def _check_header(self) -> None:
        attrs = dict(self.root.attrs)
        if "schema_version" not in attrs:
            raise StoreError(
                f"{self.path}: attribute 'schema_version' missing in the root attributes: "
                "not a RoPotter episode store (foreign zarr store?)"
            )
        v = attrs["schema_version"]
        if not isinstance(v, int) or v < 1:
            raise StoreError(f"{self.path}: attribute 'schema_version' is {v!r}, expected a positive integer")
        if v > schema.SCHEMA_VERSION:
            raise StoreError(
                f"{self.path}: attribute 'schema_version' is {v}, newer than this build reads "
                f"({schema.SCHEMA_VERSION}); update RoPotter to open it"
            )
        for key in ("data", "obs", "meta/episode_ends", "meta/obs_episode_ends"):
            if key not in self.root:
                raise StoreError(f"{self.path}: key '{key}' missing")

    def _array(self, key: str):
        try:
            return self.root[key]
        except KeyError:
            raise StoreError(f"{self.path}: key '{key}' missing") from None
        except Exception as e:
            raise StoreError(f"{self.path}: key '{key}' unreadable ({type(e).__name__}: {e})") from None

    def _read(self, key: str, sl: slice | None = None) -> np.ndarray:
        arr = self._array(key)
        try:
            return np.asarray(arr[sl] if sl is not None else arr[...])
        except Exception as e:
            raise StoreError(f"{self.path}: key '{key}' unreadable ({type(e).__name__}: {e})") from None

    # ------------------------------------------------------------------ what is in it
    @property
    def episode_ends(self) -> np.ndarray:
        return self._read("meta/episode_ends").astype(np.int64)

    @property
    def obs_episode_ends(self) -> np.ndarray:
        return self._read("meta/obs_episode_ends").astype(np.int64)

    @property
    def n_episodes(self) -> int:
        return int(self._array("meta/episode_ends").shape[0])

    @property
    def episodes(self) -> list[dict[str, Any]]:
        return [dict(e) for e in self.root.attrs.get("episodes", [])]

    def tick_keys(self) -> list[str]:
        return sorted(k for k, _ in self.root["data"].arrays())

    def validate(self) -> None:
        """StoreError unless the committed part is consistent (lengths, ends, metadata, dtypes)."""
        ends = self.episode_ends
        n = int(ends[-1]) if len(ends) else 0
        if len(ends) and (ends[0] <= 0 or np.any(np.diff(ends) <= 0)):
            raise StoreError(f"{self.path}: key 'meta/episode_ends' must increase strictly, got {ends[:8].tolist()}")
        for k in schema.TICK_KEYS:
            arr = self._array(f"data/{k}")
            shape, dtype = schema.TICK_KEYS[k]
            if tuple(arr.shape[1:]) != shape:
                raise StoreError(f"{self.path}: key 'data/{k}' has rows of shape {arr.shape[1:]}, expected {shape}")
            if arr.shape[0] < n:  # longer is a crash's leftover tail: readers stop at the last end
                raise StoreError(f"{self.path}: key 'data/{k}' has {arr.shape[0]} rows, meta/episode_ends says {n}")
        oends = self.obs_episode_ends
        if len(oends) != len(ends):
            raise StoreError(
                f"{self.path}: key 'meta/obs_episode_ends' has {len(oends)} entries, meta/episode_ends {len(ends)}"
            )
        eps = self.root.attrs.get("episodes", [])
        if len(eps) < len(ends):
            raise StoreError(f"{self.path}: attribute 'episodes' has {len(eps)} entries for {len(ends)} episodes")

    def _index(self) -> tuple[np.ndarray, np.ndarray, list[dict[str, Any]]]:
        """(episode_ends, obs_episode_ends, episodes): cached on a read-only store (replay asks often)."""
        if not self.writable and getattr(self, "_idx", None) is not None:
            return self._idx
        idx = (self.episode_ends, self.obs_episode_ends, self.episodes)
        if not self.writable:
            self._idx = idx
        return idx

    def episode(self, k: int) -> EpisodeView:
        ends, oends, eps = self._index()
        n = len(ends)
        if not isinstance(k, int | np.integer) or not (-n <= k < n):
            raise ValueError(f"episode {k} out of range: {self.path} holds {n} episodes")
        k = int(k) % n
        s = int(ends[k - 1]) if k else 0
        os_ = int(oends[k - 1]) if k else 0
        return EpisodeView(k, slice(s, int(ends[k])), slice(os_, int(oends[k])), eps[k])

    def read_ticks(self, k: int, keys: list[str] | tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
        ep = self.episode(k)
        keys = keys or self.tick_keys()
        return {key: self._read_rows(f"data/{key}", ep.rows.start, ep.rows.stop) for key in keys}

    def read_obs(self, k: int, keys: list[str] | tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
        ep = self.episode(k)
        keys = keys or list(schema.OBS_KEYS)
        return {key: self._read_rows(f"obs/{key}", ep.obs_rows.start, ep.obs_rows.stop) for key in keys}

    def frame_cameras(self, k: int) -> list[str]:
        """Cameras with raw frames in episode k (empty when recorded with frames off)."""
        g = f"frames/episode_{self.episode(k).index}"
        if self.direct_reads and (self.path / g / ".zgroup").is_file():  # format 2 on disk: no zarr call
            return sorted(d.name for d in (self.path / g).iterdir() if (d / ".zgroup").is_file())
        if g not in self.root:
            return []
        return sorted(name for name, _ in self.root[g].groups())

    def frame_attrs(self, k: int, camera: str) -> dict[str, Any]:
        """One camera's frame attributes (intrinsics, depth scale, ...): read from the group's
        ``.zattrs`` file when there is one (a zarr call costs ~1 ms), else through zarr."""
        import json

        key = f"frames/episode_{self.episode(k).index}/{camera}"
        if self.direct_reads and (self.path / key / ".zgroup").is_file():
            try:
                return dict(json.loads((self.path / key / ".zattrs").read_text()))
            except (OSError, ValueError):
                pass
        return dict(self.frames_group(k, camera).attrs)

    def frames_group(self, k: int, camera: str):
        key = f"frames/episode_{self.episode(k).index}/{camera}"
        if key not in self.root:
            raise StoreError(f"{self.path}: key '{key}' missing (episode recorded without frames from {camera!r}?)")
        return self.root[key]

    def read_frames(self, k: int, camera: str, keys=None, sl: slice | None = None) -> dict[str, np.ndarray]:
        prefix = f"frames/episode_{self.episode(k).index}/{camera}"
        if not (self.direct_reads and (self.path / prefix / ".zgroup").is_file()):
            self.frames_group(k, camera)  # a clear error when the camera has no frames
        keys = keys or list(schema.FRAME_KEYS)
        if sl is None:
            return {key: self._read_rows(f"{prefix}/{key}", 0, None) for key in keys}
        return {key: self._read(f"{prefix}/{key}", sl) for key in keys}

    def read_frame_images(self, k: int, camera: str, start: int, stop: int) -> tuple[np.ndarray, np.ndarray]:
        """Depth and colour images ``start:stop`` of one camera.

        zarr spends about 1 ms of Python and event-loop overhead per call and chunk, ten times what
        decoding a frame costs, so format-2 arrays in the layout we write (C order, no filters,
        chunked along the first axis only) are read by decoding their chunk files directly with the
        codec named in their metadata (``ChunkReader``); anything else goes through zarr.
        """
        prefix = f"frames/episode_{self.episode(k).index}/{camera}"
        if f"{prefix}/depth" not in getattr(self, "_direct", {}):
            self.frames_group(k, camera)  # a clear error when the camera has no frames
        return tuple(self._read_rows(f"{prefix}/{key}", start, stop) for key in ("depth", "color"))

    def frame_readers(self, k: int, camera: str) -> tuple[ChunkReader, ChunkReader] | None:
        """Chunk readers for one camera's depth and colour images (picklable: replay hands them to a
        worker process), or None when a layout must go through zarr or ``direct_reads`` is off."""
        prefix = f"frames/episode_{self.episode(k).index}/{camera}"
        out = tuple(self._reader(f"{prefix}/{key}") for key in ("depth", "color"))
        return None if None in out else out  # type: ignore[return-value]

    def _reader(self, key: str) -> ChunkReader | None:
        if not self.direct_reads:
            return None
        direct = getattr(self, "_direct", None)
        if direct is None or self.writable:  # a writable store changes under us: look again every time
            direct = self._direct = {}
        if key not in direct:
            direct[key] = ChunkReader.open(self.path, key)
        return direct[key]

    def _read_rows(self, key: str, start: int, stop: int | None) -> np.ndarray:
        """Rows ``start:stop`` of ``key`` (decoding chunk files directly where ``ChunkReader`` can)."""
        reader = self._reader(key)
        if reader is None:
            return self._read(key, slice(start, stop))
        return reader.rows_between(start, stop)

    def size_bytes(self, sub: str = "") -> int:
        p = self.path / sub if sub else self.path
        if not p.exists():
            return 0
        return int(sum(f.stat().st_size for f in p.rglob("*") if f.is_file()))

    # ------------------------------------------------------------------ labels
    def relabel(self, k: int, label: str, note: str = "") -> None:
        """Set episode k's success label (DROID-style relabelling); the old one is kept in its notes."""
        self._need_writable()
        if label not in schema.LABELS:
            raise ValueError(f"label must be one of {schema.LABELS}, got {label!r}")
        ep = self.episode(k)
        eps = self.episodes
        e = eps[ep.index]
        hist = list(e.get("notes", []))
        hist.append({"relabelled_from": e.get("label"), "to": label, "at": time.time(), "note": note})
        e["label"], e["notes"] = label, hist
        self.root.attrs.update({"episodes": eps, "labels": [x.get("label", "unknown") for x in eps]})

    # ------------------------------------------------------------------ writing episodes
    def _need_writable(self) -> None:
        if not self.writable:
            raise ValueError(f"{self.path} is open read-only")

    def begin(self, meta: dict[str, Any]) -> StagingEpisode:
        """Start a new take in ``staging/``; refused while another one is open."""
        self._need_writable()
        if STAGING in self.root:
            raise ValueError(f"{self.path}: an episode is already being recorded (key '{STAGING}' exists)")
        return StagingEpisode(self, meta)

    def _commit(self, stage: StagingEpisode, meta: dict[str, Any]) -> int:
        """Append ``stage`` as the next episode (see the module docstring for the crash-safe order)."""
        k = self.n_episodes
        ends, oends = self.episode_ends, self.obs_episode_ends
        n0 = int(ends[-1]) if len(ends) else 0
        o0 = int(oends[-1]) if len(oends) else 0
        data, obs = stage.read_blocks()
        frames_small = stage.read_frame_fields()
        n_t, n_o = len(data["t"]), len(obs["t"])
        for key in schema.ALL_TICK_KEYS:
            arr = self.root[f"data/{key}"]
            if arr.shape[0] != n0:
                arr.resize((n0, *arr.shape[1:]))
            if n_t:
                arr.append(data[key])
        for key in schema.OBS_KEYS:
            arr = self.root[f"obs/{key}"]
            if arr.shape[0] != o0:
                arr.resize((o0, *arr.shape[1:]))
            if n_o:
                arr.append(obs[key])
        src = self.path / STAGING / "frames"
        dst = self.path / "frames" / f"episode_{k}"
        if dst.exists() and src.exists():  # a stale folder from an earlier crash: the take's own wins
            shutil.rmtree(dst)
        if src.exists():
            stage.finalize_frames(frames_small)
            os.rename(src, dst)
        eps = self.episodes[:k]
        meta = {**meta, "index": k, "n_ticks": n_t, "n_obs": n_o}
        eps.append(_jsonable(meta))
        self.root.attrs.update({"episodes": eps, "labels": [e.get("label", "unknown") for e in eps]})
        self.root["meta/obs_episode_ends"].append(np.array([o0 + n_o], dtype=np.int64))
        self.root["meta/episode_ends"].append(np.array([n0 + n_t], dtype=np.int64))  # the commit point
        shutil.rmtree(self.path / STAGING)
        self._reopen()
        return k

    def import_episode(self, src: EpisodeStore, k: int, move_frames: bool = False) -> int:
        """Append episode ``k`` of ``src`` as this store's next episode (frames moved when ``move_frames``,
        else copied); used to merge the per-worker stores of ``ropotter demos`` in seed order."""
        self._need_writable()
        ep = src.episode(k)
        stage = self.begin(ep.meta)
        try:
            ticks = src.read_ticks(k, [key for key in schema.ALL_TICK_KEYS if key not in OBS_DERIVED])
            stage.append_block(ticks, src.read_obs(k))
            src_dir = src.path / "frames" / f"episode_{ep.index}"
            if src_dir.exists():
                dst_dir = self.path / STAGING / "frames"
                if move_frames:
                    os.rename(src_dir, dst_dir)
                else:
                    shutil.copytree(src_dir, dst_dir)
            meta = {key: v for key, v in ep.meta.items() if key not in ("index", "n_ticks", "n_obs")}
            return stage.commit(meta)
        except BaseException:
            if not stage.closed:
                stage.discard()
            raise

    def _reopen(self) -> None:
        self.root = _zarr().open_group(str(self.path), mode="r+" if self.writable else "r")

    def repair(self) -> list[str]:
        """Make the committed part consistent after a crash and recover a leftover take (see module doc)."""
        self._need_writable()
        notes: list[str] = []
        ends = self.episode_ends
        valid = len(ends)
        while valid and (ends[valid - 1] <= 0 or (valid > 1 and ends[valid - 1] <= ends[valid - 2])):
            valid -= 1  # a half-written commit point
        if valid != len(ends):
            self.root["meta/episode_ends"].resize((valid,))
            notes.append(f"dropped {len(ends) - valid} half-written episode end(s)")
            ends = ends[:valid]
        oends = self.obs_episode_ends
        if len(oends) > valid:
            self.root["meta/obs_episode_ends"].resize((valid,))
            oends = oends[:valid]
        if len(oends) < valid:  # crash between the two meta appends: the obs end is recomputable
            raise StoreError(f"{self.path}: key 'meta/obs_episode_ends' is shorter than meta/episode_ends")
        n = int(ends[-1]) if valid else 0
        no = int(oends[-1]) if valid else 0
        for group, rows, keys in (("data", n, schema.ALL_TICK_KEYS), ("obs", no, schema.OBS_KEYS)):
            for key in keys:
                if f"{group}/{key}" not in self.root:
                    raise StoreError(f"{self.path}: key '{group}/{key}' missing")
                arr = self.root[f"{group}/{key}"]
                if arr.shape[0] > rows:
                    arr.resize((rows, *arr.shape[1:]))
                    notes.append(f"cut {group}/{key} back to {rows} rows")
        eps = self.episodes
        if len(eps) > valid:
            self.root.attrs.update({"episodes": eps[:valid], "labels": [e.get("label", "unknown") for e in eps[:valid]]})
        for d in (self.path / "frames").glob("episode_*"):
            try:
                idx = int(d.name.split("_", 1)[1])
            except ValueError:
                continue
            if idx >= valid and not (self.path / STAGING).exists():
                shutil.rmtree(d)
                notes.append(f"removed orphan frames {d.name}")
        if (self.path / STAGING).exists():
            notes += self._recover_staging()
        if notes:
            self._reopen()
        return notes

    def _recover_staging(self) -> list[str]:
        sp = self.path / STAGING
        try:
            meta = dict(self.root[STAGING].attrs.get("episode", {}))
        except Exception:  # unreadable staging attributes: recover the rows without the metadata
            meta = {}
        stage = StagingEpisode.reattach(self)
        if stage is None or stage.committed_rows() == 0:
            shutil.rmtree(sp)
            return ["removed an empty interrupted take"]
        meta = dict(meta)
        flags = list(meta.get("flags", []))
        if "interrupted" not in flags:
            flags.append("interrupted")
        meta.update(flags=flags, label="unknown")
        n = stage.committed_rows()
        t = stage.read_blocks()[0]["t"]
        meta["duration_s"] = float(t[-1] - t[0]) if len(t) > 1 else 0.0
        k = self._commit(stage, meta)
        return [f"recovered an interrupted take as episode {k} ({n} ticks)"]


# tick fields that repeat the latest observation: staged once per observation, expanded at commit
OBS_DERIVED = {"point_cloud": "points", "cross_section": "cross_section",
               "cross_section_mask": "cross_section_mask", "mesh_vertices": "mesh_vertices", "mesh_mask": "mesh_mask"}
BLOCKS = "_blocks"


class StagingEpisode:
    """The take being recorded, in ``staging/``: appended in blocks, committed or discarded whole.

    Ticks, observations and the frames' small fields are staged as one ``.npz`` block file per flush,
    written to a temporary name and renamed (atomic), so a kill never leaves half a block; the frames'
    images go straight into zarr arrays under ``staging/frames`` (what the committed episode keeps,
    moved into place by a rename), with a marker file counting the complete ones.
    """

    def __init__(self, store: EpisodeStore, meta: dict[str, Any] | None, _attach: bool = False) -> None:
        self.store = store
        root = store.root
        self.dir = store.path / STAGING
        self._frames: dict[str, Any] = {}
        self.closed = False
        if _attach:
            self.group = root[STAGING]
        else:
            self.group = root.require_group(STAGING)
            self.group.attrs.update({"episode": _jsonable(meta or {})})
        (self.dir / BLOCKS).mkdir(exist_ok=True)
        self._n_blocks = len(self._block_files())

    @classmethod
    def reattach(cls, store: EpisodeStore) -> StagingEpisode | None:
        if STAGING not in store.root:
            return None
        return cls(store, None, _attach=True)

    def _block_files(self) -> list[Path]:
        return sorted((self.dir / BLOCKS).glob("block_*.npz"))

    def committed_rows(self) -> int:
        """Tick rows in the blocks written so far."""
        n = 0
        for f in self._block_files():
            with np.load(f) as z:
                n += int(z["data/t"].shape[0])
        return n

    def append_block(self, ticks: dict[str, np.ndarray], obs: dict[str, np.ndarray],
                     frames: dict[str, dict[str, np.ndarray]] | None = None) -> None:
        """Stage a block: every non-derived tick key (same row count), every obs key (any count) and
        per camera the small per-frame fields (everything in FRAME_KEYS but the images)."""
        tick_keys = [k for k in schema.ALL_TICK_KEYS if k not in OBS_DERIVED]
        missing = [k for k in tick_keys if k not in ticks] + [k for k in schema.OBS_KEYS if obs and k not in obs]
        if missing:
            raise ValueError(f"staging block is missing keys {sorted(missing)}")
        if len({len(ticks[k]) for k in tick_keys}) != 1:
            raise ValueError("staging block has ragged tick rows")
        arrays = {f"data/{k}": np.asarray(ticks[k], dtype=schema.ALL_TICK_KEYS[k][1]) for k in tick_keys}
        for k, (shape, dtype) in schema.OBS_KEYS.items():
            v = obs.get(k) if obs else None
            arrays[f"obs/{k}"] = np.zeros((0, *shape), dtype) if v is None or len(v) == 0 else np.asarray(v, dtype)
        for cam, fields in (frames or {}).items():
            if "/" in cam or not cam:
                raise ValueError(f"camera id {cam!r} cannot name a store group")
            for k, (_, dtype) in schema.FRAME_KEYS.items():
                if k not in ("depth", "color"):
                    arrays[f"frames/{cam}/{k}"] = np.asarray(fields[k], dtype)
        name = self.dir / BLOCKS / f"block_{self._n_blocks:06d}.npz"
        tmp = name.with_suffix(".tmp")
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)
        os.replace(tmp, name)
        self._n_blocks += 1

    def read_frame_fields(self) -> dict[str, dict[str, np.ndarray]]:
        """Per camera, the small per-frame fields staged in the blocks, in order."""
        out: dict[str, dict[str, list[np.ndarray]]] = {}
        for f in self._block_files():
            with np.load(f) as z:
                for key in z.files:
                    if key.startswith("frames/"):
                        _, cam, k = key.split("/", 2)
                        out.setdefault(cam, {}).setdefault(k, []).append(z[key])
        return {cam: {k: np.concatenate(v) for k, v in d.items()} for cam, d in out.items()}

    def read_blocks(self) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """All staged ticks (derived observation fields expanded) and observations, in order."""
        parts: dict[str, list[np.ndarray]] = {}
        for f in self._block_files():
            with np.load(f) as z:
                for k in z.files:
                    parts.setdefault(k, []).append(z[k])
        data = {}
        for k, (shape, dtype) in schema.ALL_TICK_KEYS.items():
            if k in OBS_DERIVED:
                continue
            v = parts.get(f"data/{k}")
            data[k] = np.concatenate(v) if v else np.zeros((0, *shape), dtype)
        obs = {}
        for k, (shape, dtype) in schema.OBS_KEYS.items():
            v = parts.get(f"obs/{k}")
            obs[k] = np.concatenate(v) if v else np.zeros((0, *shape), dtype)
        n_obs = len(obs["t"])
        rows = np.clip(data["obs_row"], -1, n_obs - 1) if len(data["obs_row"]) else data["obs_row"]
        for k, ok in OBS_DERIVED.items():
            shape, dtype = schema.ALL_TICK_KEYS[k]
            out = np.zeros((len(rows), *shape), dtype)
            have = rows >= 0
            if n_obs and have.any():
                out[have] = obs[ok][rows[have]]
            data[k] = out
        return data, obs

    def append_frames(self, camera: str, block: dict[str, np.ndarray], attrs: dict[str, Any]) -> None:
        """Append one camera's depth and colour images (the writer thread); then note how many are
        complete in a marker file, since a kill can land between zarr's shape update and its chunk write."""
        if camera not in self._frames:
            g = self.group.require_group(f"frames/{camera}")
            if "depth" not in g:
                h, w = block["depth"].shape[1:3]
                _create(g, "depth", (h, w), "uint16", chunks0=FRAME_CHUNK, kind="depth")
                _create(g, "color", (h, w, 3), "uint8", chunks0=FRAME_CHUNK, kind="color")
                g.attrs.update(_jsonable(attrs))
            self._frames[camera] = g
        g = self._frames[camera]
        g["depth"].append(np.asarray(block["depth"], dtype=np.uint16))
        g["color"].append(np.asarray(block["color"], dtype=np.uint8))
        marker = self.dir / BLOCKS / f"frames_{camera}.count"
        tmp = marker.with_suffix(".tmp")
        tmp.write_text(str(g["depth"].shape[0]))
        os.replace(tmp, marker)

    def finalize_frames(self, small: dict[str, dict[str, np.ndarray]]) -> None:
        """Write each camera's per-frame fields (from the blocks) next to its images, both cut to the
        frames that are complete in both."""
        if "frames" not in self.group:
            return
        for cam, g in self.group["frames"].groups():
            if "t" in g:  # imported whole from another store
                continue
            marker = self.dir / BLOCKS / f"frames_{cam}.count"
            n_img = int(marker.read_text()) if marker.exists() else 0
            rows = small.get(cam, {})
            n = min(n_img, len(rows.get("t", ())))
            for k in ("depth", "color"):
                if g[k].shape[0] != n:
                    g[k].resize((n, *g[k].shape[1:]))
            for k, (shape, dtype) in schema.FRAME_KEYS.items():
                if k in ("depth", "color"):
                    continue
                arr = _create(g, k, shape, dtype, chunks0=1024)
                if n:
                    arr.append(np.asarray(rows[k][:n], dtype=dtype))

    def commit(self, meta: dict[str, Any]) -> int:
        if self.closed:
            raise ValueError("this take was already committed or discarded")
        self.closed = True
        return self.store._commit(self, meta)

    def discard(self) -> None:
        if self.closed:
            raise ValueError("this take was already committed or discarded")
        self.closed = True
        shutil.rmtree(self.store.path / STAGING)
        self.store._reopen()


_FILLS = {"NaN": np.nan, "Infinity": np.inf, "-Infinity": -np.inf}


@dataclass(frozen=True)
class ChunkReader:
    """Rows of one format-2 array decoded straight from its chunk files, without zarr: C order, no
    filters, chunked along the first axis only (every array we write). Picklable (no open files, the
    codec by its config), so a replay worker process reads frames with it."""

    store_path: Path
    key: str
    codec_config: dict
    rows: int  # per chunk
    shape: tuple[int, ...]
    dtype: str
    sep: str
    fill: Any

    @classmethod
    def open(cls, store_path: Path, key: str) -> ChunkReader | None:
        """The reader of ``key`` when its metadata (``.zarray``) allows one, else None."""
        import json

        try:
            meta = json.loads((Path(store_path) / key / ".zarray").read_text())
        except (OSError, ValueError):
            return None
        shape, chunks = tuple(meta.get("shape", ())), tuple(meta.get("chunks", ()))
        fill = meta.get("fill_value")
        fill = _FILLS.get(fill, fill) if isinstance(fill, str) else fill
        ok = (meta.get("zarr_format") == 2 and meta.get("order") == "C" and not meta.get("filters")
              and meta.get("compressor") and len(shape) == len(chunks) >= 1
              and tuple(chunks[1:]) == tuple(shape[1:]) and (fill is None or isinstance(fill, bool | int | float)))
        if not ok:
            return None
        try:
            dtype = np.dtype(meta["dtype"])
            if dtype.hasobject:
                return None
            cls._codec(dict(meta["compressor"]))
            np.array(0 if fill is None else fill).astype(dtype)
        except Exception:
            return None
        return cls(Path(store_path), key, dict(meta["compressor"]), int(chunks[0]), shape, dtype.str,
                   meta.get("dimension_separator", "."), 0 if fill is None else fill)

    @staticmethod
    def _codec(config: dict):
        import numcodecs

        return numcodecs.get_codec(dict(config))

    @property
    def n_chunks(self) -> int:
        return -(-self.shape[0] // self.rows)

    def chunk(self, c: int) -> np.ndarray:
        """Chunk ``c`` as a (rows, ...) array (read-only; an unwritten chunk holds the fill value)."""
        codec = self.__dict__.get("_codec_obj")
        if codec is None:  # cached on the instance: decoding needs no lookup per chunk
            codec = self._codec(self.codec_config)
            object.__setattr__(self, "_codec_obj", codec)
        name = self.sep.join([str(c)] + ["0"] * (len(self.shape) - 1))
        try:
            raw = (self.store_path / self.key / name).read_bytes()
            return np.frombuffer(codec.decode(raw), dtype=self.dtype).reshape((self.rows, *self.shape[1:]))
        except FileNotFoundError:
            return np.full((self.rows, *self.shape[1:]), self.fill, dtype=self.dtype)
        except Exception as e:
            raise StoreError(f"{self.store_path}: key '{self.key}' chunk {name} unreadable "
                             f"({type(e).__name__}: {e})") from None

    def rows_between(self, start: int, stop: int | None) -> np.ndarray:
        """Rows ``start:stop`` (clipped to the array, as a slice would be), a new array."""
        n = self.shape[0]
        start, stop = min(max(0, int(start)), n), n if stop is None else min(n, int(stop))
        if stop <= start:
            return np.empty((0, *self.shape[1:]), dtype=self.dtype)
        out = np.empty((stop - start, *self.shape[1:]), dtype=self.dtype)
        for c in range(start // self.rows, (stop - 1) // self.rows + 1):
            block = self.chunk(c)
            lo, hi = max(start, c * self.rows), min(stop, (c + 1) * self.rows)
            out[lo - start: hi - start] = block[lo - c * self.rows: hi - c * self.rows]
        return out

    def __getstate__(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k != "_codec_obj"}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)


def _jsonable(x: Any) -> Any:
    """Plain JSON types for zarr attributes (numpy scalars and arrays, tuples)."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.bool_):
        return bool(x)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.floating | float):
        v = float(x)
        return v if np.isfinite(v) else None
    return x
