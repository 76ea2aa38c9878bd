"""The optimised cell renderer gives the frames recorded before optimising, bit for bit.

Golden data: ``tests/data/cell_golden_frames.npz`` from ``tests/data/make_cell_golden.py`` (a
fixed-seed 5 s bowl session, depth noise on, both cameras at 25 Hz).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

DATA = Path(__file__).parent / "data"


def _maker():
    spec = importlib.util.spec_from_file_location("make_cell_golden", DATA / "make_cell_golden.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_session_frames_match_golden_bit_for_bit():
    mk = _maker()
    gold = np.load(DATA / "cell_golden_frames.npz")
    frames, builds = mk.session_frames()
    assert builds > 10  # the session does reshape the clay, so the clay's scene really changes
    assert [f[0] for f in frames] == list(gold["camera_id"])
    assert [f[1] for f in frames] == list(gold["index"])
    # the kept whole frames first: on a mismatch this says how far off the depth is
    for j, k in enumerate(gold["kept"]):
        d_new = frames[k][2].astype(np.int32)
        d_old = gold["depth"][j].astype(np.int32)
        diff = np.abs(d_new - d_old)
        assert diff.max() == 0, f"frame {k}: {np.mean(diff > 0):.2%} of depth pixels differ, max {diff.max()}"
        assert np.array_equal(frames[k][3], gold["color"][j]), f"frame {k}: colour differs"
    bad_d = [k for k, f in enumerate(frames) if mk.digest(f[2]) != gold["depth_sha"][k]]
    bad_c = [k for k, f in enumerate(frames) if mk.digest(f[3]) != gold["color_sha"][k]]
    assert not bad_d and not bad_c, f"depth differs in frames {bad_d[:10]}, colour in {bad_c[:10]}"
