import numpy as np
import pytest
import trimesh

from tet_adaptive_ros.embedding import locate_points
from tet_adaptive_ros.errors import InputError
from tet_adaptive_ros.mesh import (read_surface_mesh, tet_volumes, to_ros_frame,
                                   voxelize_surface, winding_numbers)
from tet_adaptive_ros.mesh.topology import face_counts


def test_winding_numbers_box():
    m = trimesh.creation.box(extents=(1, 1, 1))
    w = winding_numbers([[0, 0, 0], [0.4, -0.3, 0.2], [2, 0, 0], [0, 0, -0.8]],
                        m.vertices, m.faces)
    np.testing.assert_allclose(w, [1, 1, 0, 0], atol=1e-9)


def test_bunny_covered(models_dir):
    sv, sf = read_surface_mesh(models_dir / "bunny_6.6k.obj")
    sv = to_ros_frame(sv, up="y")
    tv, tt = voxelize_surface(sv, sf, cells_along_longest=8)
    assert tv.dtype == np.float64 and tt.dtype == np.int32
    vol = tet_volumes(tv, tt)
    assert np.all(vol > 0)
    assert set(np.unique(face_counts(tt))) <= {1, 2}        # conforming
    assert vol.sum() >= trimesh.Trimesh(sv, sf).volume
    # Every surface vertex is inside the solid.
    tid, bary = locate_points(sv, tv, tt)
    assert bary.min() >= -1e-9
    np.testing.assert_allclose(np.einsum("ri,rid->rd", bary, tv[tt[tid]]), sv, atol=1e-12)
    # the cover rests where the surface does: its lowest vertices at the surface's lowest point
    # (the default ground plane), with the x, y sides and the top still padded
    assert tv[:, 2].min() == sv[:, 2].min()
    assert np.all(tv.min(axis=0)[:2] < sv.min(axis=0)[:2]) and np.all(tv.max(axis=0) > sv.max(axis=0))


def test_sphere_five_tets_and_interior():
    m = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    tv, tt = voxelize_surface(m.vertices, m.faces, cells_along_longest=6, tets_per_cell=5)
    assert np.all(tet_volumes(tv, tt) > 0)
    locate_points(np.vstack([m.vertices, [[0, 0, 0]]]), tv, tt)
    assert tet_volumes(tv, tt).sum() >= m.volume


def test_bad_input():
    m = trimesh.creation.box()
    with pytest.raises(InputError, match="cells_along_longest"):
        voxelize_surface(m.vertices, m.faces, cells_along_longest=0)
    with pytest.raises(InputError, match="tets_per_cell"):
        voxelize_surface(m.vertices, m.faces, tets_per_cell=7)


def test_region_inside_test_matches_per_cell(models_dir):
    from tet_adaptive_ros.mesh import voxel

    sv, sf = read_surface_mesh(models_dir / "bunny_6.6k.obj")
    sv = to_ros_frame(sv)
    h = float(np.max(sv.max(0) - sv.min(0))) / 10
    dims = np.ceil((sv.max(0) - sv.min(0)) / h + 0.5).astype(np.int64)
    origin = (sv.max(0) + sv.min(0)) / 2 - dims * h / 2
    samples = voxel._surface_samples(sv, sf.astype(np.int64), h / 4)
    ijk = np.floor((samples - origin) / h).astype(np.int64)
    hit = np.zeros(int(np.prod(dims)), bool)
    hit[ijk[:, 0] + dims[0] * (ijk[:, 1] + dims[1] * ijk[:, 2])] = True
    fast = voxel._inside_cells(hit, dims, origin, h, sv, sf)
    ids = np.flatnonzero(~hit)
    ijk = np.stack([ids % dims[0], (ids // dims[0]) % dims[1], ids // (dims[0] * dims[1])], 1)
    slow = np.zeros_like(hit)
    slow[ids] = winding_numbers(origin + (ijk + 0.5) * h, sv, sf) > 0.5
    assert fast.any()
    np.testing.assert_array_equal(fast, slow)


@pytest.mark.parametrize("shift", [(0.0, 0.0, 0.0), (5000.0, 0.0, 0.0), (0.0, 0.0, 0.003)])
@pytest.mark.parametrize("cells, ratio", [(4, 1.875), (8, 1.40625)])
def test_a_flat_top_on_a_cell_boundary_keeps_no_layer_above_it(shift, cells, ratio):
    """A box whose height is a whole number of cells kept a layer of cells above it (1.76x instead of 1.41x at 8).

    Samples on its top face and on the side faces' top edges lay exactly on the plane between two
    cells and fell in the one above; moved 5 km along x, rounding put them below.
    """
    m = trimesh.creation.box(extents=(0.1, 0.05, 0.05))
    m.apply_translation(shift)
    tv, tt = voxelize_surface(m.vertices, m.faces, cells_along_longest=cells)
    assert tv[:, 2].max() == pytest.approx(m.vertices[:, 2].max(), abs=1e-12)   # no cells above the top
    assert tet_volumes(tv, tt).sum() / m.volume == pytest.approx(ratio, rel=1e-9)
    tid, bary = locate_points(m.vertices, tv, tt)   # every surface vertex still inside, on the cover's top face
    assert bary.min() >= -1e-9


def test_enclosed_volume_far_from_the_origin():
    """Triple products about the origin cancelled away: the bunny 1e5 m out came out 770x its volume."""
    from tet_adaptive_ros.mesh.voxel import enclosed_volume
    m = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    for offset in (0.0, 1e4, 1e5, 1e6):
        assert enclosed_volume(m.vertices + offset, m.faces) == pytest.approx(m.volume, rel=1e-6)
    assert enclosed_volume(np.zeros((0, 3)), np.zeros((0, 3), dtype=int)) == 0.0
