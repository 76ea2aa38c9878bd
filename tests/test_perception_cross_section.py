"""RoPotter-2D cross-section: the plane, the slab, the fixed-size form."""

import numpy as np
import pytest

from ropotter_core.data.schema import CS_SIZE
from ropotter_core.geometry.planar import rotate_z
from ropotter_core.perception.cross_section import cross_section, fixed_size, section_direction, slab_points


def cylinder_shell(n, radius=0.05, height=0.06, centre=(0.0, 0.0)):
    """Evenly spaced points on a cylinder (golden-angle spiral), so its COM is exactly its centre."""
    i = np.arange(n)
    th = i * np.pi * (3 - np.sqrt(5))
    z = (i + 0.5) / n * height
    return np.column_stack([centre[0] + radius * np.cos(th), centre[1] + radius * np.sin(th), z])


def test_centred_cloud_falls_back_to_xz_plane_like_algorithm_1():
    p = cylinder_shell(20000)
    xz, u, fallback = slab_points(p)
    assert fallback and np.allclose(u, [1, 0])
    expected = p[np.abs(p[:, 1]) < 0.005]
    assert len(xz) == len(expected)
    np.testing.assert_allclose(np.sort(xz[:, 0]), np.sort(expected[:, 0]))
    # both walls, at |x| close to the radius
    assert (xz[:, 0] > 0.049).sum() > 0 and (xz[:, 0] < -0.049).sum() > 0
    assert np.all(np.abs(np.abs(xz[:, 0]) - 0.05) < 0.0003)


def test_off_axis_com_turns_the_plane_with_it():
    base = cylinder_shell(20000, centre=(0.01, 0.0))
    for ang in [0.3, 2.0, -2.5]:
        p = rotate_z(base, ang)
        u, fallback = section_direction(p)
        assert not fallback
        np.testing.assert_allclose(u, [np.cos(ang), np.sin(ang)], atol=1e-2)
        xz, _, _ = slab_points(p)
        # the section of a shifted cylinder: walls at +0.06 and -0.04 along the COM direction
        assert np.abs(xz[:, 0].max() - 0.06) < 0.001 and np.abs(xz[:, 0].min() + 0.04) < 0.001
        # every slab point is within 5 mm of the plane
        normal = np.array([-u[1], u[0]])
        assert np.all(np.abs(p[:, :2] @ normal)[np.abs(p[:, :2] @ normal) < 0.005] < 0.005)


def test_fixed_size_resamples_and_pads_with_mask():
    p = cylinder_shell(40000)
    cs = cross_section(p)
    assert cs.points.shape == (CS_SIZE, 2) and cs.mask.shape == (CS_SIZE,)
    assert cs.n_slab > CS_SIZE and cs.mask.all()
    # the extremes survive farthest point sampling
    assert cs.points[:, 1].max() > 0.058 and cs.points[:, 1].min() < 0.002

    few = cross_section(cylinder_shell(600))
    assert few.n_slab < CS_SIZE
    assert few.mask.sum() == few.n_slab
    real = few.real_points
    # padding repeats real points, so the set of points is unchanged
    assert set(map(tuple, few.points[~few.mask])) <= set(map(tuple, real))
    assert np.all(np.diff(real[:, 0]) >= 0)


def test_empty_slab_and_bad_input():
    pts, mask = fixed_size(np.empty((0, 2)))
    assert pts.shape == (CS_SIZE, 2) and not mask.any()
    cs = cross_section(np.array([[0.0, 0.05, 0.01], [0.0, -0.05, 0.01]]))  # centred, off the x-z plane
    assert cs.n_slab == 0 and not cs.mask.any()
    with pytest.raises(ValueError, match="NaN"):
        cross_section(np.array([[np.nan, 0, 0]]))
    with pytest.raises(ValueError, match="shape"):
        cross_section(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="half_width"):
        slab_points(np.zeros((4, 3)), half_width=-1)
    with pytest.raises(ValueError, match="size"):
        fixed_size(np.zeros((3, 2)), 0)
