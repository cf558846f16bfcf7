import numpy as np
import pytest

from tet_adaptive_ros.errors import InputError
from tet_adaptive_ros.mesh import (box_tets, boundary_faces, fit_to_size, orient_tets,
                                   place_on_ground, surface_from_tets, tet_face_neighbors,
                                   tet_volumes, to_ros_frame)
from tet_adaptive_ros.mesh.topology import face_counts


@pytest.mark.parametrize("per_cell", [6, 5])
def test_box_volume_orientation_conforming(per_cell):
    size, cells = (0.4, 0.1, 0.1), (16, 4, 4)
    v, t = box_tets(size, cells, origin=(1.0, -2.0, 0.5), tets_per_cell=per_cell)
    assert v.dtype == np.float64 and t.dtype == np.int32
    assert v.shape == (17 * 5 * 5, 3) and t.shape == (per_cell * 16 * 16, 4)
    np.testing.assert_allclose(v.min(axis=0), [1.0, -2.0, 0.5])
    np.testing.assert_allclose(v.max(axis=0), [1.4, -1.9, 0.6])
    vol = tet_volumes(v, t)
    assert np.all(vol > 0)
    assert vol.sum() == pytest.approx(np.prod(size), rel=1e-12)
    counts = face_counts(t)
    assert set(np.unique(counts)) == {1, 2}          # every face shared by at most 2 tets
    f = boundary_faces(t)
    x = v[f]
    n = np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0])
    area = 0.5 * np.linalg.norm(n, axis=1).sum()
    a, b, c = size
    assert area == pytest.approx(2 * (a * b + b * c + a * c), rel=1e-12)
    # Outward: the normal points away from the box centre.
    centre = v.mean(axis=0)
    assert np.all(np.einsum("ij,ij->i", n, x.mean(axis=1) - centre) > 0)
    # Interior faces: exactly the ones not on the boundary, each seen from both sides.
    assert (counts == 2).sum() % 2 == 0


def test_neighbors_and_surface():
    v, t = box_tets((1, 1, 1), (2, 2, 2))
    nb = tet_face_neighbors(t)
    assert nb.shape == t.shape and nb.dtype == np.int32
    assert (nb == -1).sum() == len(boundary_faces(t))
    rows, cols = np.nonzero(nb >= 0)
    assert np.all(np.any(nb[nb[rows, cols]] == rows[:, None], axis=1))
    sv, sf, ids = surface_from_tets(v, t)
    assert len(sv) == 26 and len(sf) == 6 * 4 * 2          # 3^3 - 1 surface lattice points
    np.testing.assert_array_equal(sv, v[ids])
    x = sv[sf]
    vol = np.einsum("ij,ij->i", x[:, 0], np.cross(x[:, 1], x[:, 2])).sum() / 6
    assert vol == pytest.approx(1.0)


def test_box_bad_input():
    with pytest.raises(InputError, match="size"):
        box_tets((1, -1, 1))
    with pytest.raises(InputError, match="cells"):
        box_tets(cells=(2, 0, 2))


def test_to_ros_frame_is_proper_rotation():
    p = np.array([[1.0, 2.0, 3.0]])
    np.testing.assert_allclose(to_ros_frame(p, up="y"), [[1.0, -3.0, 2.0]])
    np.testing.assert_allclose(to_ros_frame(p, up="z", scale=2.0), [[2.0, 4.0, 6.0]])
    v, t = box_tets((0.3, 0.2, 0.1), (3, 2, 1))
    assert np.all(tet_volumes(to_ros_frame(v, "y"), t) > 0)   # orientation kept
    with pytest.raises(InputError, match="up axis"):
        to_ros_frame(p, up="x")


def test_fit_and_ground():
    p = np.array([[0.0, 0, 0], [2, 1, 1], [1, 4, -1]])
    q = fit_to_size(p, 0.5)
    assert np.max(q.max(0) - q.min(0)) == pytest.approx(0.5)
    g = place_on_ground(p)
    assert g[:, 2].min() == 0
    np.testing.assert_allclose((g.max(0) + g.min(0))[:2] / 2, 0)


def test_orient_tets():
    v, t = box_tets((1, 1, 1), (2, 2, 2))
    flipped = t[:, [1, 0, 2, 3]]
    v2, t2 = orient_tets(v, flipped)
    assert np.all(tet_volumes(v2, t2) > 0) and t2.dtype == np.int32
    mixed = t.copy()
    mixed[[3, 7]] = mixed[[3, 7]][:, [1, 0, 2, 3]]
    with pytest.raises(InputError, match=r"inverted tets: 2 of 48 have negative volume "
                                         r"\(first: tet 3\)"):
        orient_tets(v, mixed)
    degenerate = t.copy()
    degenerate[5, 3] = degenerate[5, 0]
    with pytest.raises(InputError, match="zero volume"):
        orient_tets(v, degenerate)
    with pytest.raises(InputError, match="out of range"):
        orient_tets(v, t + 100)
    bad = v.copy()
    bad[4, 1] = np.nan
    with pytest.raises(InputError, match="NaN"):
        orient_tets(bad, t)
