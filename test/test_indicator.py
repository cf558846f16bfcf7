"""The refinement indicator's two measures: strain jumps and stress-traction jumps (switching.indicator)."""

import numpy as np
import pytest

from test_sim import box_tree
from tet_adaptive_ros.sim.config import sim_config_from_dict
from tet_adaptive_ros.sim.front import jump_measure, tet_strain, update_front
from tet_adaptive_ros.sim.model import build_model

SOFT, STIFF = 1e5, 1e6


@pytest.fixture(scope="module")
def two_material_bar():
    """Build a 0.4 m bar, stiff for x < 0.2 and soft beyond, Poisson 0 (the interface on level-0 faces)."""
    stiffness = {"kind": "regions", "youngs": SOFT, "poisson": 0.0,
                 "regions": [{"shape": "box", "min": [-1, -1, -1], "max": [0.2, 1, 1], "youngs": STIFF}]}
    return build_model(box_tree(cells=(8, 2, 2), levels=1, stiffness=stiffness))


def _stretched(model, stress):
    """Exact uniaxial stress state (Poisson 0): strain stress / E on each side, displacements continuous."""
    x = model.rest_positions[:, 0]
    e_stiff, e_soft = stress / STIFF, stress / SOFT
    u = np.where(x < 0.2, e_stiff * x, e_stiff * 0.2 + e_soft * (x - 0.2))
    out = model.rest_positions.copy()
    out[:, 0] += u
    return out


def _cfg(indicator):
    # the bounds-gap rule off and no floor: what the indicator alone says, at any load size
    return sim_config_from_dict({"switching": {"indicator": indicator, "max_bounds_gap": 1e6, "strain_floor": 0.0}})


def test_traction_measure_is_the_stress(two_material_bar):
    m = two_material_bar
    ids = np.arange(*m.tree.level_offsets[:2])
    strain = tet_strain(m, ids, _stretched(m, 10.0))
    q = jump_measure(m, ids, strain, "traction")
    # uniaxial stress 10 Pa on both sides (to the tiny Green strain's square)
    np.testing.assert_allclose(q[:, 0], 10.0, rtol=1e-3)
    np.testing.assert_allclose(q[:, 1:], 0.0, atol=1e-9 * 10.0)
    np.testing.assert_array_equal(jump_measure(m, ids, strain, "strain"), strain)


@pytest.mark.parametrize("indicator, refines", [("strain", True), ("traction", False)])
def test_resolved_interface_refines_only_on_strain_jumps(two_material_bar, indicator, refines):
    """Level 0 holds the exact solution of a bar stretched across its interface.

    Its strain jumps 10x there (the stiffness ratio) while the traction is continuous: the strain
    indicator refines the interface tets for nothing, the traction indicator leaves them.
    """
    m = two_material_bar
    front = np.arange(*m.tree.level_offsets[:2]).astype(np.int32)
    positions = _stretched(m, 10.0)
    res = update_front(m, front, tet_strain(m, front, positions), positions, _cfg(indicator))
    assert (res.refined > 0) == refines, res


@pytest.mark.parametrize("indicator", ["strain", "traction"])
def test_bending_on_coarse_tets_refines_with_either(indicator):
    """A homogeneous cantilever bent on level 0: the jumps between its tets flag it with both measures."""
    m = build_model(box_tree(cells=(8, 2, 2), levels=1))
    front = np.arange(*m.tree.level_offsets[:2]).astype(np.int32)
    rest = m.rest_positions
    bent = rest.copy()
    bent[:, 2] += 0.02 * (rest[:, 0] / 0.4) ** 2
    bent[:, 0] -= 0.1 * (rest[:, 2] - 0.05) * (rest[:, 0] / 0.4)  # plane sections turn with the bend
    res = update_front(m, front, tet_strain(m, front, bent), bent, _cfg(indicator))
    assert res.refined > 0


def _reference_indicator(m, front, q, traction):
    """Compute the face-jump indicator in plain numpy, over (nF, 4, 6) arrays (what the kernel replaced)."""
    from tet_adaptive_ros.mesh.topology import tet_face_normals
    from tet_adaptive_ros.sim.front import front_owner
    from tet_adaptive_ros.sim.offsets import stress_tensor

    T = len(m.tets)
    pos_of = np.full(T, -1)
    pos_of[front] = np.arange(len(front))
    owner = front_owner(m, front)
    nbr = m.face_neighbors[front]
    own = np.where(nbr >= 0, owner[np.maximum(nbr, 0)], -1)
    has = own >= 0
    other = np.maximum(own, 0)
    diff = q[:, None, :] - q[pos_of[other]]
    if traction:
        n = tet_face_normals(m.rest_positions, m.tets[front])
        n /= np.linalg.norm(n, axis=2, keepdims=True)
        size = np.linalg.norm(np.einsum("kfij,kfj->kfi", stress_tensor(diff.reshape(-1, 6)).reshape(-1, 4, 3, 3), n),
                              axis=2)
        size /= np.minimum(m.tet_modulus[front][:, None], m.tet_modulus[other])
    else:
        size = np.sqrt((diff ** 2).sum(axis=2))
    size = np.where(has, size, 0.0)
    out = np.zeros(T)
    out[front] = size.max(axis=1)
    np.maximum.at(out, own[has], size[has])
    return out


@pytest.mark.parametrize("indicator", ["strain", "traction"])
def test_face_jump_kernel_matches_numpy(two_material_bar, indicator):
    """The indicator's one-pass kernel gives the plain numpy jumps on a front of two levels (hanging faces)."""
    from tet_adaptive_ros.sim.front import _face_jump_indicator, _face_normals, front_owner

    m = two_material_bar
    level0 = np.arange(*m.tree.level_offsets[:2])
    refined = level0[::3]
    front = np.sort(np.concatenate([np.setdiff1d(level0, refined), m.tree.tet_children[refined].reshape(-1)]))
    front = front.astype(np.int32)
    rng = np.random.default_rng(3)
    positions = m.rest_positions + 0.01 * rng.standard_normal(m.rest_positions.shape)
    q = jump_measure(m, front, tet_strain(m, front, positions), indicator)
    pos_of = np.full(len(m.tets), -1, dtype=np.int32)
    pos_of[front] = np.arange(len(front), dtype=np.int32)
    traction = indicator == "traction"
    normals = _face_normals(m, front) if traction else np.empty((0, 4, 3))
    got = np.zeros(len(front))  # front rows
    _face_jump_indicator(front, q, pos_of, front_owner(m, front), m.face_neighbors, normals, m.tet_modulus, traction,
                         1.0, got)
    want = _reference_indicator(m, front, q, traction)  # (T,), by global id
    assert np.count_nonzero(want) > len(front) // 2 and np.count_nonzero(want) == np.count_nonzero(want[front])
    np.testing.assert_allclose(got, want[front], rtol=1e-12, atol=1e-300)


def test_front_index_and_kernels_give_update_front_its_old_answer(two_material_bar):
    """The per-front index and the two kernels say what the numpy expressions they replace say."""
    from tet_adaptive_ros.sim.front import _EDGE_A, _EDGE_B, _midpoint_bend, _out_of_range, front_index

    m = two_material_bar
    tree = m.tree
    rng = np.random.default_rng(4)
    leaves = np.arange(*tree.level_offsets[1:3]).astype(np.int32)
    pos = m.rest_positions + rng.normal(scale=2e-3, size=m.rest_positions.shape)
    # midpoint distances from the straight edges, NaN kept where a vertex is NaN
    parents = np.arange(*tree.level_offsets[:2])
    fine = np.ascontiguousarray(tree.tet_fine_vertices[parents])
    bad = pos.copy()
    bad[fine[3, 7]] = np.nan
    for p in (pos, bad):
        corners = p[fine[:, :4]]
        straight = 0.5 * (corners[:, _EDGE_A] + corners[:, _EDGE_B])
        want = np.sqrt(((p[fine[:, 4:]] - straight) ** 2).sum(axis=2)).max(axis=1)
        got = np.empty(len(parents))
        _midpoint_bend(p, fine, got)
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(np.isnan(got), np.any(fine == fine[3, 7], axis=1))  # the parents it is on
    # out of range: at or beyond either end of any component; NaN is not out of range
    eps = rng.normal(scale=0.3, size=(len(leaves), 6))
    eps[5, 2] = np.nan
    vr = tree.valid_range[leaves]
    eps[::7, 1] = vr[::7, 1, 1]  # at the upper end: out
    eps[3::7, 4] = vr[3::7, 4, 0] - 1.0  # below the lower end: out
    got = np.empty(len(leaves), dtype=bool)
    _out_of_range(eps, tree.valid_range, leaves, got)
    np.testing.assert_array_equal(got, np.any((eps <= vr[:, :, 0]) | (eps >= vr[:, :, 1]), axis=1))
    assert 0 < got.sum() < len(got)
    # an index passed in, one for another front (ignored) and none give the same switch
    cfg = _cfg("strain")
    pos = m.rest_positions * [1.001, 1.0, 1.0]  # a uniform stretch: every parent may coarsen
    strain = tet_strain(m, leaves, pos)
    plain = update_front(m, leaves, strain, pos, cfg)
    for index in (front_index(m, leaves), front_index(m, parents)):
        res = update_front(m, leaves, strain, pos, cfg, index=index)
        np.testing.assert_array_equal(res.front_tets, plain.front_tets)
        assert (res.refined, res.coarsened) == (plain.refined, plain.coarsened)
    assert plain.coarsened > 0  # the candidates were judged


def test_layout_kernels_give_build_layout_its_old_answer(two_material_bar):
    """The layout's packed-key order, hanging set and corner sums say what lexsort, flatnonzero and bincount say."""
    from tet_adaptive_ros.sim.front import _front_arrays, _hanging_vertices, _layout_order, build_layout

    m = two_material_bar
    rng = np.random.default_rng(6)
    level0 = np.arange(*m.tree.level_offsets[:2])
    refined = level0[rng.random(len(level0)) < 0.4]
    front = np.concatenate([np.setdiff1d(level0, refined), m.tree.tet_children[refined].reshape(-1)])
    front = rng.permutation(front).astype(np.int64)
    mat = m.material_index[front].astype(np.int64)
    rate = rng.integers(0, 4, len(front))
    want = np.lexsort((front, mat, front // 2048, rate))
    np.testing.assert_array_equal(_layout_order(front, mat, rate, len(m.tets), len(m.C_table)), want)
    np.testing.assert_array_equal(_layout_order(front, mat, rate, 2 ** 40, 2 ** 20), want)  # lexsort fallback
    on_front = np.zeros(len(m.rest_positions), dtype=bool)
    on_front[m.tets[front].reshape(-1)] = True
    covered = np.zeros(len(m.rest_positions), dtype=bool)
    for t in front:
        covered[m.boundary_vertices[m.boundary_ptr[t]:m.boundary_ptr[t + 1]]] = True
    hanging = _hanging_vertices(m.boundary_ptr, m.boundary_vertices, front.astype(np.int32), on_front)
    np.testing.assert_array_equal(hanging, np.flatnonzero(covered & on_front))
    assert len(hanging) > 0
    lay = build_layout(m, front, np.zeros(len(m.rest_positions), dtype=bool))
    local, mass, shape = _front_arrays(m.tets, lay.local_of, m.lumped_mass, m.rest_shape, lay.front_tets,
                                       len(lay.active))
    np.testing.assert_array_equal(local, lay.local_of[m.tets[lay.front_tets]])
    np.testing.assert_array_equal(mass, np.bincount(local.reshape(-1), minlength=len(lay.active),
                                                    weights=np.repeat(m.lumped_mass[lay.front_tets], 4)))
    np.testing.assert_array_equal(shape, m.rest_shape[lay.front_tets])
    assert np.isclose(lay.mass.sum(), 4 * m.lumped_mass[front].sum())  # a quarter a corner; the elimination keeps it
