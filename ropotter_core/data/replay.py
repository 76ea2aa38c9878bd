"""Headless replay: a recorded episode's raw streams back through perception and the estimator.

The recorded camera frames (with the finger pose the session gave each one) are fed, in the order the
session saw them (``frames/.../seq``), to a fresh ``Perception`` and ``MeshTracker``; nothing is
re-rendered and no browser is involved. Every merged observation that comes out is compared with
the one recorded at the same position in ``obs/``, stream by stream (points, cross-section, mesh
vertices, times, coverage), and the perceived wheel angle with ``data/wheel_angle`` at the tick that
delivered the frames. With a policy, each replayed observation is also given to it (with the recorded
finger pose), and its first action is compared with what was commanded at that tick.

Episodes recorded with frames off replay the recorded observations through the estimator (and the
policy) only: ``mode`` says which happened.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ropotter_core.data.store import EpisodeStore
from ropotter_core.types import CameraFrame, CameraIntrinsics, Observation, Pose

BATCH = 64  # frames decoded per read (a multiple of the store's 8-frame chunks)


@dataclass(frozen=True)
class ReplayReport:
    episode: int
    mode: str  # "frames" (perception + estimator) or "observations" (estimator only)
    n_frames: int
    n_obs_recorded: int
    n_obs_replayed: int
    diffs: dict[str, float]  # per stream: max absolute difference (m, s or rad); 0.0 = identical
    session_s: float
    wall_s: float
    policy_chunks: int = 0
    policy_ms_mean: float | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    # frames mode re-runs everything from the same bytes: exact. Observation mode starts from the
    # float32-stored clouds, so the estimator sees inputs rounded by ~1e-9 m: allow a micrometre.
    tolerance: float = 0.0

    @property
    def realtime_factor(self) -> float:
        return self.session_s / self.wall_s if self.wall_s > 0 else float("inf")

    @property
    def identical(self) -> bool:
        return self.n_obs_recorded == self.n_obs_replayed and all(v <= self.tolerance for v in self.diffs.values())

    def as_dict(self) -> dict:
        return {"episode": self.episode, "mode": self.mode, "n_frames": self.n_frames,
                "n_obs_recorded": self.n_obs_recorded, "n_obs_replayed": self.n_obs_replayed,
                "identical": self.identical, "diffs": self.diffs, "session_s": self.session_s,
                "wall_s": self.wall_s, "realtime_factor": self.realtime_factor, "tolerance": self.tolerance,
                "policy_chunks": self.policy_chunks, "policy_ms_mean": self.policy_ms_mean, **self.extra}


def _pose(v: np.ndarray) -> Pose | None:
    v = np.asarray(v, dtype=float)
    return None if not np.all(np.isfinite(v)) else Pose(v[:3], v[3:])


def _frame_stream(store: EpisodeStore, k: int):
    """Yield (seq, tick, CameraFrame, finger Pose | None) over all cameras in recorded order.

    Images are read ``BATCH`` frames per zarr call, and the next batch of each camera is read by a
    background thread while perception works on the current one (file reads and blosc decoding
    release the GIL), so decoding overlaps perception instead of adding to it.
    """
    from concurrent.futures import ThreadPoolExecutor

    cams = store.frame_cameras(k)
    heads = []
    for cam in cams:
        g = store.frames_group(k, cam)
        a = dict(g.attrs)
        K = a["intrinsics"]
        intr = CameraIntrinsics(int(K["width"]), int(K["height"]), K["fx"], K["fy"], K["cx"], K["cy"])
        small = store.read_frames(k, cam, ["seq", "tick", "t", "index", "T_W_C", "finger_pose"])
        heads.append((cam, g, intr, float(a["depth_scale"]), small))
    order = sorted((int(s), ci, j) for ci, h in enumerate(heads) for j, s in enumerate(h[4]["seq"]))

    def read(ci: int, start: int) -> tuple[int, np.ndarray, np.ndarray]:
        depth, color = store.read_frame_images(k, heads[ci][0], start, start + BATCH)
        return start, depth, color

    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="replay-frames") as pool:
        ahead: dict[int, Any] = {ci: pool.submit(read, ci, 0) for ci in range(len(heads))}
        cur: dict[int, tuple[int, np.ndarray, np.ndarray]] = {}
        for seq, ci, j in order:
            cam, _, intr, scale, small = heads[ci]
            start, depth, color = cur.get(ci, (-1, None, None))
            if depth is None or not (start <= j < start + len(depth)):
                start, depth, color = ahead[ci].result()
                if not (start <= j < start + len(depth)):  # frames out of camera order: read directly
                    start, depth, color = read(ci, j)
                cur[ci] = (start, depth, color)
                if start + len(depth) < len(small["seq"]):
                    ahead[ci] = pool.submit(read, ci, start + len(depth))
            pose = small["finger_pose"][j]
            fr = CameraFrame(cam, depth[j - start], scale, color[j - start], intr, small["T_W_C"][j],
                             float(small["t"][j]), int(small["index"][j]))
            yield seq, int(small["tick"][j]), fr, _pose(pose)


def _recorded_obs(store: EpisodeStore, k: int) -> dict[str, np.ndarray]:
    return store.read_obs(k)


def _obs_row(obs: Observation) -> dict[str, np.ndarray]:
    from ropotter_core.data import schema
    from ropotter_core.data.recorder import _pad

    cs, cs_mask, _ = _pad(obs.cross_section, schema.CS_SIZE)
    if obs.cross_section_mask is not None and obs.cross_section is not None:
        cs_mask[: len(obs.cross_section_mask)] &= np.asarray(obs.cross_section_mask, bool)[: schema.CS_SIZE]
    mesh, mesh_mask, _ = _pad(obs.mesh_vertices, schema.MESH_SIZE)
    return {"t": np.float64(obs.t), "points": np.asarray(obs.points, np.float32), "cross_section": cs,
            "cross_section_mask": cs_mask, "mesh_vertices": mesh, "mesh_mask": mesh_mask,
            "coverage": np.float32(obs.coverage)}


def _max_diff(a: np.ndarray, b: np.ndarray) -> float:
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape:
        return float("inf")
    if a.dtype == bool:
        return float(np.count_nonzero(a != b))
    d = np.abs(a.astype(np.float64) - b.astype(np.float64))
    d = np.where(np.isnan(a.astype(float)) & np.isnan(b.astype(float)), 0.0, d)
    return float(np.nanmax(d)) if d.size else 0.0


def replay_episode(
    store: EpisodeStore, k: int = 0, policy: Any = None, estimator: bool = True, finger: Any = None,
    progress: bool = False, frames: bool = True, overlap: bool = True,
) -> ReplayReport:
    """Replay episode ``k`` of ``store`` headless and deterministically; see the module docstring.

    ``frames`` False replays the recorded observations (estimator and policy only) even where raw
    frames were recorded. ``overlap`` (frames mode) runs the estimator and the policy on one worker
    thread, in observation order, while perception goes on with the next frames (NumPy and SciPy
    release the GIL in their heavy loops); the results are the same as without it.
    """
    from ropotter_core.perception import Perception, PerceptionConfig
    from ropotter_core.session import MeshTracker
    from ropotter_core.types import FingerGeometry

    ep = store.episode(k)
    finger = finger or FingerGeometry()
    rec = _recorded_obs(store, k)
    ticks = store.read_ticks(k, ["t", "wheel_angle", "wheel_angle_valid", "ee_pose", "action", "obs_row"])
    n_rec = len(rec["t"])
    mesh = MeshTracker(finger) if estimator else None
    if hasattr(policy, "reset"):
        policy.reset()
    cams = store.frame_cameras(k)
    mode = "frames" if cams and frames else "observations"
    replayed: list[dict[str, np.ndarray]] = []
    obs_ticks: list[int] = []
    angle_diff = 0.0
    pol_ms: list[float] = []
    act_err: list[float] = []
    n_frames = 0

    def on_obs(obs: Observation, tick: int) -> None:
        if mesh is not None:
            obs, _ = mesh.update(obs)
        replayed.append(_obs_row(obs))
        obs_ticks.append(tick)
        if policy is not None:
            pose = _pose(ticks["ee_pose"][min(tick, len(ticks["t"]) - 1)])
            chunk = policy.act(obs, pose, float(ticks["t"][min(tick, len(ticks["t"]) - 1)]))
            pol_ms.append(chunk.inference_ms)
            a0 = chunk.targets[0].pose.position
            act_err.append(float(np.linalg.norm(a0 - ticks["action"][min(tick, len(ticks["t"]) - 1)][:3])))

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=None, desc=f"replay episode {ep.index}", unit="frame")
    t0 = time.perf_counter()
    if mode == "frames":
        from concurrent.futures import ThreadPoolExecutor

        perc = Perception(PerceptionConfig(finger=finger))
        last_tick = None
        worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="replay-estimator") if overlap else None
        pending = []
        try:
            for _, tick, fr, pose in _frame_stream(store, k):
                if last_tick is not None and tick != last_tick:
                    angle_diff = max(angle_diff, _angle_diff(perc.wheel_angle, ticks, last_tick))
                last_tick = tick
                res = perc.process(fr, pose)
                n_frames += 1
                if bar is not None:
                    bar.update(1)
                if res.observation is not None:
                    if worker is None:
                        on_obs(res.observation, tick)
                    else:  # one worker: the estimator sees the observations in order
                        pending.append(worker.submit(on_obs, res.observation, tick))
            for f in pending:
                f.result()  # re-raises an estimator or policy error here
        finally:
            if worker is not None:
                worker.shutdown(wait=True)
        if last_tick is not None:
            angle_diff = max(angle_diff, _angle_diff(perc.wheel_angle, ticks, last_tick))
    else:
        for i in range(n_rec):
            m = rec["mesh_mask"][i]
            cs_m = rec["cross_section_mask"][i]
            obs = Observation(points=rec["points"][i].astype(np.float64), t=float(rec["t"][i]),
                              finger_pose=_pose(rec["finger_pose"][i]),
                              cross_section=rec["cross_section"][i].astype(np.float64), cross_section_mask=cs_m,
                              coverage=float(rec["coverage"][i]), n_raw_points=int(rec["n_raw_points"][i]))
            on_obs(obs, int(rec["tick"][i]))
            if bar is not None:
                bar.update(1)
            del m
    wall = time.perf_counter() - t0
    if bar is not None:
        bar.close()
    n = min(n_rec, len(replayed))
    diffs: dict[str, float] = {}
    keys = ["mesh_vertices", "mesh_mask"] if mode == "observations" else \
        ["t", "points", "cross_section", "cross_section_mask", "mesh_vertices", "mesh_mask", "coverage"]
    for key in keys:
        d = 0.0
        for i in range(n):
            a, b = replayed[i][key], rec[key][i]
            if key == "mesh_vertices":  # padding is arbitrary: compare real vertices only
                a = np.where(replayed[i]["mesh_mask"][:, None], a, 0)
                b = np.where(rec["mesh_mask"][i][:, None], b, 0)
            d = max(d, _max_diff(a, b))
        diffs[key] = d
    if mode == "frames":
        diffs["obs_tick"] = float(max((abs(obs_ticks[i] - int(rec["tick"][i])) for i in range(n)), default=0))
        diffs["wheel_angle"] = float(angle_diff)
    t = ticks["t"]
    session_s = float(t[-1] - t[0]) if len(t) > 1 else 0.0
    extra = {}
    if act_err:
        extra["policy_first_action_vs_recorded_mm_mean"] = float(np.mean(act_err) * 1e3)
    return ReplayReport(ep.index, mode, n_frames, n_rec, len(replayed), diffs, session_s, wall,
                        len(pol_ms), float(np.mean(pol_ms)) if pol_ms else None, extra,
                        tolerance=0.0 if mode == "frames" else 1e-6)


def _angle_diff(angle: float | None, ticks: dict[str, np.ndarray], tick: int) -> float:
    if tick >= len(ticks["t"]):
        return 0.0
    valid = bool(ticks["wheel_angle_valid"][tick])
    if angle is None or not valid:
        return 0.0 if (angle is None) == (not valid) else float("inf")
    return abs(float(np.float32(angle)) - float(ticks["wheel_angle"][tick]))


def _replay_one(args: tuple) -> dict:
    path, k, policy_path, estimator, frames = args
    policy = None
    if policy_path:
        from ropotter_core.policy.inference import DiffusionPolicy

        policy = DiffusionPolicy.from_checkpoint(policy_path, seed=0)
    return replay_episode(EpisodeStore.open(path, "r"), k, policy=policy, estimator=estimator,
                          frames=frames).as_dict()


def replay_store(path, episodes: list[int] | None = None, policy_path: str | None = None, estimator: bool = True,
                 workers: int = 1, progress: bool = False, frames: bool = True) -> list[dict]:
    """Replay several episodes, one process per episode at a time on ``workers`` cores (episodes are
    independent: each starts from a fresh perception and estimator, so the results do not depend on it)."""
    store = EpisodeStore.open(path, "r")
    eps = list(range(store.n_episodes)) if episodes is None else list(episodes)
    for k in eps:
        store.episode(k)  # ValueError before any work for an index out of range
    jobs = [(str(path), k, policy_path, estimator, frames) for k in eps]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), desc="replay", unit="episode")
    out: dict[int, dict] = {}
    try:
        if workers <= 1 or len(jobs) <= 1:
            for j in jobs:
                out[j[1]] = _replay_one(j)
                if bar is not None:
                    bar.update(1)
        else:
            import multiprocessing as mp

            with mp.get_context("spawn").Pool(min(workers, len(jobs))) as pool:
                for r in pool.imap_unordered(_replay_one, jobs):
                    out[r["episode"]] = r
                    if bar is not None:
                        bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    return [out[k if k >= 0 else k % store.n_episodes] for k in eps]
