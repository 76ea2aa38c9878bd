"""The CLIP path for real: voxelise a cloud, path trace it with mitsuba (CPU), embed it with an open_clip
model (small, randomly initialised, loaded from a folder exactly like real weights)."""

import numpy as np
import pytest

from ropotter_core.eval.clip_backend import ClipEmbedder, ClipUnavailable, make_random_model, resolve_weights
from ropotter_core.eval.voxel_render import RenderConfig, render_cloud, voxel_surface, voxelize

SMALL = RenderConfig(width=40, height=40, spp=2)


def bowl(od, h, n=1024, seed=0):
    rng = np.random.default_rng(seed)
    th = rng.uniform(0, 2 * np.pi, n)
    z = rng.uniform(0, h, n)
    r = 0.5 * od * (0.7 + 0.3 * z / h)
    return np.column_stack([r * np.cos(th), r * np.sin(th), z])


@pytest.fixture(scope="module")
def tiny_clip(tmp_path_factory):
    return make_random_model(tmp_path_factory.mktemp("clip") / "tiny", seed=0)


def test_voxel_surface_keeps_only_boundary_faces():
    v, f = voxel_surface(np.array([[0, 0, 0]]), 0.01)
    assert f.shape == (12, 3) and v.shape == (24, 3)
    assert np.allclose(v.min(0), 0) and np.allclose(v.max(0), 0.01)
    v2, f2 = voxel_surface(np.array([[0, 0, 0], [1, 0, 0]]), 0.01)
    assert f2.shape == (20, 3)  # the shared face is inside the solid on both sides
    ijk = voxelize(np.array([[0.0001, 0, 0], [0.0002, 0, 0], [0.011, 0, 0]]), 0.01)
    assert ijk.tolist() == [[0, 0, 0], [1, 0, 0]]


@pytest.mark.parametrize("pts", [np.zeros((0, 3)), np.zeros((4, 2)), np.array([[np.nan, 0, 0]])])
def test_voxelize_refuses_bad_clouds(pts):
    with pytest.raises(ValueError):
        voxelize(pts, 0.004)


def test_render_config_refuses_bad_values():
    with pytest.raises(ValueError, match="voxel"):
        RenderConfig(voxel=0.0)
    with pytest.raises(ValueError, match="variant"):
        RenderConfig(variant="cuda_ad_rgb")


def test_render_is_deterministic_and_shows_the_shape():
    a = render_cloud(bowl(0.10, 0.06), SMALL)
    assert a.shape == (40, 40, 3) and a.dtype == np.uint8
    assert np.array_equal(a, render_cloud(bowl(0.10, 0.06), SMALL))
    b = render_cloud(bowl(0.07, 0.07), SMALL)
    assert np.abs(a.astype(int) - b.astype(int)).mean() > 1.0  # a different bowl, a different picture
    assert a.std() > 5  # not a blank frame


def test_clip_embeds_renders_from_a_weights_folder(tiny_clip):
    emb = ClipEmbedder(tiny_clip)
    assert emb.info.embed_dim == 32 and emb.info.weights == str(tiny_clip) and len(emb.info.sha256_16) == 16
    imgs = [render_cloud(bowl(0.10, 0.06), SMALL), render_cloud(bowl(0.07, 0.07), SMALL)]
    f = emb.embed(imgs + imgs[:1])
    assert f.shape == (3, 32)
    assert np.allclose(np.linalg.norm(f, axis=1), 1.0, atol=1e-5)
    assert f[0] @ f[2] == pytest.approx(1.0, abs=1e-5) and f[0] @ f[1] < 1.0 - 1e-6
    # the same folder loads to the same weights (nothing random at load time)
    assert np.allclose(ClipEmbedder(tiny_clip).embed(imgs[:1]), f[:1], atol=1e-6)
    with pytest.raises(ValueError, match="uint8"):
        emb.embed([np.zeros((8, 8, 3), np.float32)])


def test_missing_or_bad_weights_are_a_clear_message(tmp_path, monkeypatch):
    with pytest.raises(ClipUnavailable, match="do not exist"):
        ClipEmbedder(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ClipUnavailable, match="open_clip_config.json"):
        ClipEmbedder(tmp_path / "empty")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(ClipUnavailable, match="could not be loaded"):
        ClipEmbedder(junk, model="ViT-B-32")
    monkeypatch.delenv("ROPOTTER_CLIP_WEIGHTS", raising=False)
    assert resolve_weights(None) is None
    monkeypatch.setenv("ROPOTTER_CLIP_WEIGHTS", "/some/where")
    assert resolve_weights(None) == "/some/where" and resolve_weights("/flag") == "/flag"
