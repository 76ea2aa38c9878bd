"""Recorder and store: streams at their own rates, commit/discard, labels, flags, crash safety."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from ropotter_core.data import schema
from ropotter_core.data.recorder import Recorder
from ropotter_core.data.store import EpisodeStore
from ropotter_core.types import CameraFrame, CameraIntrinsics, Observation, Pose

K = CameraIntrinsics(8, 6, 10.0, 10.0, 4.0, 3.0)


def _frame(i: int, t: float, cam: str = "top") -> CameraFrame:
    depth = np.full((6, 8), 1000 + i, np.uint16)
    color = np.full((6, 8, 3), i % 255, np.uint8)
    return CameraFrame(cam, depth, 1e-4, color, K, np.eye(4), t, i)


def _obs(t: float, n_mesh: int = 20) -> Observation:
    rng = np.random.default_rng(int(t * 1000))
    return Observation(points=rng.normal(0, 0.02, (schema.N_POINTS, 3)), t=t,
                       cross_section=rng.normal(0, 0.02, (schema.CS_SIZE, 2)),
                       cross_section_mask=np.arange(schema.CS_SIZE) < 100,
                       mesh_vertices=rng.normal(0, 0.02, (n_mesh, 2)), coverage=0.95, n_raw_points=900,
                       flags=("low_coverage",))


def record_episode(rec: Recorder, n: int = 50, t0: float = 0.0, rate: float = 25.0, frames: bool = True,
                   obs_every: int = 8, label: str = "success"):
    rec.start("wide", 0.3, seed=1, source="expert")
    for k in range(n):
        t = t0 + k / rate
        pose = Pose(np.array([0.01 + 1e-4 * k, 0.0, 0.1]))
        cmd = None if k % 10 == 9 else Pose(pose.position + [0, 0, -1e-3])
        obs = _obs(t) if k % obs_every == 4 else None
        frs = [(_frame(k, t), pose), (_frame(k, t, "side"), None)] if frames else []
        rec.record(t, pose, np.zeros(7), cmd, source="expert", t_scheduled=t, wheel_angle=0.5 * k,
                   observation=obs, frames=frs, ground_truth=(0.09, 0.05))
    return rec.stop(label=label)


def test_episode_streams_and_replaybuffer_layout(tmp_path):
    rec = Recorder(tmp_path / "s.zarr")
    info = record_episode(rec, n=50)
    record_episode(rec, n=30, t0=10.0, frames=False, label="failure")
    st = EpisodeStore.open(tmp_path / "s.zarr")
    assert st.n_episodes == 2 and st.episode_ends.tolist() == [50, 80]
    assert info.n_obs == 6 and info.n_frames == 100 and info.rate_hz == pytest.approx(25.0)
    d = st.read_ticks(0)
    assert d["state"].shape == (50, 9) and d["action"].shape == (50, 9)
    assert np.allclose(d["t"], np.arange(50) / 25)
    assert d["obs_fresh"].sum() == 6 and np.all(d["obs_row"][d["obs_fresh"]] == np.arange(6))
    assert not d["action_valid"][9] and d["action_valid"][8]
    assert np.allclose(d["action"][9], d["action"][8])  # held tick: the arm still tracks the last command
    assert (d["source"] == schema.INPUT_SOURCES.index("expert")).all()
    o = st.read_obs(0)
    assert o["points"].shape == (6, schema.N_POINTS, 3) and o["mesh_mask"].sum(1).tolist() == [20] * 6
    assert np.allclose(d["point_cloud"][d["obs_fresh"]], o["points"])
    assert np.all(o["flags"] & (1 << schema.OBS_FLAGS.index("low_coverage")))
    assert st.frame_cameras(0) == ["side", "top"] and st.frame_cameras(1) == []
    f = st.read_frames(0, "top")
    assert f["depth"].shape == (50, 6, 8) and f["depth"].dtype == np.uint16 and f["depth"][7, 0, 0] == 1007
    assert np.isnan(st.read_frames(0, "side", ["finger_pose"])["finger_pose"]).all()
    assert st.episodes[1]["label"] == "failure" and st.root.attrs["labels"] == ["success", "failure"]
    # the policy's reader opens it as is
    from ropotter_core.policy.dataset import load_samples

    s = load_samples(tmp_path / "s.zarr", "2d")  # failures are not demonstrations: episode 1 is left out
    assert len(s) == 6 and s.n_episodes == 1


def test_discard_leaves_nothing_and_relabel_keeps_history(tmp_path):
    p = tmp_path / "s.zarr"
    rec = Recorder(p)
    record_episode(rec, n=20)
    size_before = sorted(str(f.relative_to(p)) for f in p.rglob("*") if "episode_0" not in str(f))
    rec.start("tall", 0.25, source="gamepad")
    for k in range(40):
        rec.record(5 + k / 25, Pose(np.array([0.0, 0.0, 0.1])), np.zeros(7), None,
                   frames=[(_frame(k, 5 + k / 25), None)], observation=_obs(5 + k / 25) if k == 3 else None)
    rec.flush()
    assert (p / "staging").exists()
    rec.discard()
    assert not (p / "staging").exists()
    assert sorted(str(f.relative_to(p)) for f in p.rglob("*") if "episode_0" not in str(f)) == size_before
    st = EpisodeStore.open(p, "a")
    assert st.n_episodes == 1 and st.read_ticks(0, ["t"])["t"].shape == (20,)
    st.relabel(0, "failure", note="rim cracked")
    st2 = EpisodeStore.open(p)
    assert st2.episodes[0]["label"] == "failure" and st2.episodes[0]["notes"][-1]["relabelled_from"] == "success"
    with pytest.raises(ValueError, match="label"):
        st.relabel(0, "meh")
    with pytest.raises(ValueError, match="out of range"):
        st.episode(3)


def test_low_control_rate_is_flagged(tmp_path):
    rec = Recorder(tmp_path / "s.zarr")
    info = record_episode(rec, n=30, rate=20.0, frames=False)  # 80 % of 25 Hz
    assert "low_rate" in info.flags
    ok = record_episode(rec, n=30, t0=5.0, rate=24.0, frames=False)  # 96 %
    assert "low_rate" not in ok.flags


def test_bad_calls_change_nothing(tmp_path):
    rec = Recorder(tmp_path / "s.zarr")
    with pytest.raises(ValueError, match="not recording"):
        rec.stop()
    with pytest.raises(ValueError, match="mass_kg"):
        rec.start("wide", float("nan"))
    with pytest.raises(ValueError, match="source"):
        rec.start("wide", 0.3, source="joystick")
    assert not rec.recording
    rec.start("wide", 0.3)
    with pytest.raises(ValueError, match="already"):
        rec.start("wide", 0.3)
    rec.record(1.0, Pose(np.zeros(3) + 0.1), np.zeros(7), None)
    with pytest.raises(ValueError, match="non-decreasing"):
        rec.record(0.5, Pose(np.zeros(3) + 0.1), np.zeros(7), None)
    assert rec.stop().n_ticks == 1
    with pytest.raises(FileExistsError):
        EpisodeStore.create(tmp_path / "s.zarr")


CHILD = textwrap.dedent("""
    import sys, time
    import numpy as np
    sys.path.insert(0, {root!r})
    from tests.test_recorder import record_episode, _frame, _obs
    from ropotter_core.data.recorder import Recorder
    from ropotter_core.types import Pose
    rec = Recorder({path!r})
    record_episode(rec, n=40)
    record_episode(rec, n=30, t0=10.0, frames=False)
    rec.start("wide", 0.3, seed=9, source="expert")
    print("started", flush=True)
    for k in range(100000):
        t = 20.0 + k / 25
        rec.record(t, Pose(np.array([0.0, 0.0, 0.1])), np.zeros(7), None, frames=[(_frame(k, t), None)],
                   observation=_obs(t) if k % 8 == 0 else None)
        print("tick", k, flush=True)
        time.sleep(0.04)
""")


def test_sigkill_mid_episode_loses_at_most_a_second(tmp_path):
    p = tmp_path / "s.zarr"
    root = str(Path(__file__).resolve().parents[1])
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-c", CHILD.format(root=root, path=str(p))], stdout=subprocess.PIPE,
                            text=True, env=env, cwd=root)
    last = -1
    try:
        for line in proc.stdout:
            if line.startswith("tick"):
                last = int(line.split()[1])
                if last >= 70:  # a few seconds into the take
                    break
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    assert last >= 70
    ro = EpisodeStore.open(p, "r")  # read-only: the committed part is intact, the take is in staging
    assert ro.n_episodes == 2 and ro.episode_ends.tolist() == [40, 70]
    st = EpisodeStore.open(p, "a")  # repair: the interrupted take becomes episode 2
    assert st.n_episodes == 3 and any("interrupted" in n for n in st.repair_notes)
    ep = st.episodes[2]
    assert "interrupted" in ep["flags"] and ep["label"] == "unknown"
    n = st.episode(2).n_ticks
    assert last + 1 - 25 <= n <= last + 1  # at most one second (25 ticks at 25 Hz) lost
    t = st.read_ticks(2, ["t"])["t"]
    assert np.allclose(t, 20.0 + np.arange(n) / 25)
    frames = st.read_frames(2, "top", ["index", "depth"])
    assert len(frames["index"]) >= last + 1 - 25 and np.array_equal(frames["index"], np.arange(len(frames["index"])))
    assert st.read_ticks(0, ["t"])["t"].shape == (40,) and st.read_frames(0, "top", ["t"])["t"].shape == (40,)
