"""The residual indicator (switching.indicator: residual): the finer level's unbalanced force at the midpoints."""

import numpy as np
import pytest

from test_sim import box_tree
from tet_adaptive_ros.sim import Simulator, sim_config_from_dict
from tet_adaptive_ros.sim.front import build_layout, tet_strain, update_front
from tet_adaptive_ros.sim.model import build_model
from tet_adaptive_ros.sim.offsets import elastic_forces
from tet_adaptive_ros.sim.residual import ResidualWork, residual_indicator
from tet_adaptive_ros.tree import LOCAL_EDGES

G = np.array([0.0, 0.0, -9.81])


@pytest.fixture(scope="module")
def graded():
    """Build a 0.4 m bar, 3 levels, Young's modulus rising 10x along it (every tet its own C)."""
    stiffness = {"kind": "gradient", "axis": "x", "youngs_start": 1e5, "youngs_end": 1e6, "poisson": 0.3}
    return build_model(box_tree(cells=(4, 1, 1), levels=2, stiffness=stiffness))


@pytest.fixture(scope="module")
def homogeneous():
    """Build a 0.4 x 0.2 x 0.2 m bar, 3 levels, one material."""
    return build_model(box_tree(cells=(4, 2, 2), levels=2, size=(0.4, 0.2, 0.2)))


def _mixed_front(m):
    """Level 0 at x < 0.1, level 1 up to 0.3 with one level-1 tet refined to its leaves, beyond that leaves.

    The x = 0.1 face joins level 0 to level 1 (its level-1 midpoints hang on the front) and the
    x = 0.3 face level 1 to the leaves (the refined front's level-2 midpoints hang there).
    """
    t = m.tree
    centre = m.rest_positions[m.tets].mean(axis=1)[:, 0]
    l0, l1, l2 = (np.arange(t.level_offsets[k], t.level_offsets[k + 1]) for k in range(3))
    level1 = l1[(centre[l1] > 0.1) & (centre[l1] < 0.3)]
    split = level1[:1]
    front = np.concatenate([l0[centre[l0] < 0.1], np.setdiff1d(level1, split), t.tet_children[split].ravel(),
                            l2[centre[l2] > 0.3]])
    return np.sort(front).astype(np.int32)


def _on_front_positions(m, front, positions):
    """Return ``positions`` with the front's hanging vertices on their edges' midpoints, as stepping keeps them."""
    x = positions.copy()
    lay = build_layout(m, front, np.zeros(len(x), dtype=bool))
    hang = lay.active[lay.hang]
    ends = m.tree.vertex_parent_edge[hang]
    for k in np.argsort(m.tree.vertex_level[hang], kind="stable"):
        x[hang[k]] = 0.5 * (x[ends[k, 0]] + x[ends[k, 1]])
    return x


def _deformed(m, seed=0):
    """Deform the rest pool smoothly and by much (bend, twist, stretch), plus noise."""
    X = m.rest_positions
    rng = np.random.default_rng(seed)
    x = X.copy()
    x[:, 2] += 0.05 * (X[:, 0] / 0.4) ** 2
    x[:, 1] += 0.02 * np.sin(3 * X[:, 0]) * (X[:, 2] - 0.05)
    x[:, 0] *= 1.03
    return x + 2e-4 * rng.standard_normal(X.shape)


def _reference(m, front, x, fixed, gravity, ext):
    """Compute the indicator in plain numpy: refined front, numpy forces, dense stiffness blocks, hanging eliminated."""
    t = m.tree
    coarse = front[t.tet_children[front, 0] >= 0]
    leaves = front[t.tet_children[front, 0] < 0]
    xr = x.copy()
    fine = t.tet_fine_vertices[coarse]
    for q, (a, b) in enumerate(LOCAL_EDGES):
        xr[fine[:, 4 + q]] = 0.5 * (x[fine[:, a]] + x[fine[:, b]])
    refined = np.concatenate([t.tet_children[coarse].ravel(), leaves])
    V = len(x)
    nodes = m.tets[refined]
    force = np.zeros((V, 3))
    np.add.at(force, nodes, elastic_forces(m, refined, xr))
    mass = np.zeros(V)
    np.add.at(mass, nodes, np.repeat(m.lumped_mass[refined], 4).reshape(-1, 4))
    # stiffness blocks V B^T C B of every node, B (6, 3) from the shape-function gradients
    Dinv = m.Dm_inv[refined]
    grads = np.concatenate([-Dinv.sum(axis=1, keepdims=True), Dinv], axis=1)  # (k, 4, 3): rows of Dm^-1
    B = np.zeros((len(refined), 4, 6, 3))
    for r in range(3):
        B[:, :, r, r] = grads[:, :, r]
    B[:, :, 3, 1], B[:, :, 3, 2] = grads[:, :, 2], grads[:, :, 1]
    B[:, :, 4, 0], B[:, :, 4, 2] = grads[:, :, 2], grads[:, :, 0]
    B[:, :, 5, 0], B[:, :, 5, 1] = grads[:, :, 1], grads[:, :, 0]
    C = m.C_table[m.material_index[refined]]
    K = np.einsum("k,knsi,kst,kntj->knij", m.rest_volume[refined], B, C, B)
    stiffness = np.zeros(V)
    np.add.at(stiffness, nodes, np.trace(K, axis1=2, axis2=3) / 3.0)
    lowest = np.full(V, 127)
    lev = t.tet_level[front]
    np.minimum.at(lowest, m.tets[front], np.repeat(lev, 4).reshape(-1, 4))
    for i, tet in enumerate(front):
        bv = m.boundary_vertices[m.boundary_ptr[tet]:m.boundary_ptr[tet + 1]]
        np.minimum.at(lowest, bv, lev[i])
    whole = lowest >= t.vertex_level.astype(int) - 1
    used = np.unique(nodes)
    hang = used[~whole[used]]
    for h in hang[np.argsort(-t.vertex_level[hang].astype(int), kind="stable")]:  # finest first
        a, b = t.vertex_parent_edge[h]
        force[[a, b]] += 0.5 * force[h]
        mass[[a, b]] += 0.5 * mass[h]
        force[h], mass[h] = 0.0, 0.0
    acc = np.where(fixed[:, None] | (mass[:, None] <= 0), 0.0,
                   force / np.where(mass > 0, mass, 1.0)[:, None] + gravity + ext)
    out = np.zeros(len(front))
    moves = np.zeros(V)
    row = {tet: i for i, tet in enumerate(front)}
    for tet, f10 in zip(coarse, fine):
        for q, (a, b) in enumerate(LOCAL_EDGES):
            j, va, vb = f10[4 + q], f10[a], f10[b]
            if fixed[j] or not (whole[j] and whole[va] and whole[vb]):
                continue
            move = mass[j] * np.linalg.norm(acc[j] - 0.5 * (acc[va] + acc[vb])) / stiffness[j] / m.body_size
            moves[j] = move
            out[row[tet]] = max(out[row[tet]], move)
    return out, moves


def test_residual_matches_a_numpy_assembly_of_the_refined_front(graded):
    m = graded
    front = _mixed_front(m)
    x = _on_front_positions(m, front, _deformed(m))
    fixed = m.rest_positions[:, 0] < 1e-9
    ext = np.zeros_like(x)
    ext[m.rest_positions[:, 0] > 0.35] = [0.0, 3.0, -1.0]  # a handle's load at the free end
    moves = np.zeros(len(x))
    work = ResidualWork(m)
    got = residual_indicator(m, front, x, fixed, G, ext, work=work, vertex_moves=moves)
    want, want_moves = _reference(m, front, x, fixed, G, ext)
    assert (want > 0).sum() > 20  # most coarse tets judged, across both level interfaces
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(moves, want_moves, rtol=1e-9, atol=1e-15)
    assert np.all(got[m.tree.tet_children[front, 0] < 0] == 0.0)  # leaves cannot refine
    # the scratch arrays come back clear: the same answer again, and on another front
    np.testing.assert_array_equal(residual_indicator(m, front, x, fixed, G, ext, work=work), got)
    level1 = np.arange(*m.tree.level_offsets[1:3]).astype(np.int32)
    np.testing.assert_allclose(residual_indicator(m, level1, x, fixed, G, ext, work=work),
                               _reference(m, level1, x, fixed, G, ext)[0], rtol=1e-9, atol=1e-15)
    assert not work.force.any() and not work.mass.any() and not work.stiffness.any()
    assert np.all(work.min_level == 127) and not work.converted.any() and not work.listed.any()


def test_rigid_motion_and_free_fall_give_no_residual(graded):
    """Turned and moved rigidly, with gravity and nothing held, the finer level has no unbalanced force."""
    m = graded
    front = _mixed_front(m)
    c, s = np.cos(0.7), np.sin(0.7)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])
    x = m.rest_positions @ R.T + [0.3, -0.2, 1.0]
    got = residual_indicator(m, front, x, np.zeros(len(x), dtype=bool), G)
    assert got.max() < 1e-12


def test_a_homogeneous_strain_unbalances_only_the_surface(homogeneous):
    """An affine deformation of a homogeneous body is in equilibrium inside, not at its free surface.

    A judged midpoint whose star and edge lie inside (across both level interfaces of the mixed
    front) has no residual to round-off; where the free surface's traction is not zero, the
    finer level would move them. A midpoint judged with part of its star missing would show a
    force inside.
    """
    m = homogeneous
    front = _mixed_front(m)
    A = np.array([[1.02, 0.01, 0.0], [0.0, 0.99, 0.015], [0.005, 0.0, 1.01]])
    x = _on_front_positions(m, front, m.rest_positions @ A.T)
    moves = np.full(len(x), -1.0)
    residual_indicator(m, front, x, np.zeros(len(x), dtype=bool), np.zeros(3), vertex_moves=moves)
    X = m.rest_positions
    size = np.ptp(X, axis=0)
    near = np.any((X < 1e-9) | (X > size - 1e-9), axis=1)  # on the free surface
    ends = m.tree.vertex_parent_edge
    judged = moves >= 0
    deep = judged & ~near & ~near[ends[:, 0]] & ~near[ends[:, 1]]  # the midpoint and its edge inside
    assert deep.sum() >= 10 and (judged & near).any()
    assert moves[deep].max() < 1e-9 * moves[judged].max()


def test_the_residual_front_refines_a_loaded_cantilever_and_not_a_falling_body(homogeneous):
    """End to end: the simulator's residual indicator refines where the bent cantilever is wrong, only there.

    Held at x = 0 under gravity, the level-0 cantilever refines; the same body falling freely
    (nothing holds it) keeps its level-0 front: rigid motion is no error.
    """
    held = {"fixed": [{"name": "wall", "box": {"min": [-1, -1, -1], "max": [1e-6, 1, 1]}}],
            "switching": {"indicator": "residual", "residual_tol": 1e-4}, "gravity": [0, 0, -9.81]}
    sim = Simulator(homogeneous, sim_config_from_dict(held))
    for _ in range(20):
        sim.step(1 / 60)
    levels = np.bincount(homogeneous.tree.tet_level[sim.front_tets], minlength=3)
    assert sim.totals["refinements"] > 0 and levels[1:].sum() > 0
    r = sim.front_residual()
    leaf = homogeneous.tree.tet_children[sim.front_tets, 0] < 0
    assert r.shape == (len(sim.front_tets),) and np.all(r >= 0) and np.all(r[leaf] == 0)
    free = Simulator(homogeneous, sim_config_from_dict(dict(held, fixed=[])))
    for _ in range(20):
        free.step(1 / 60)
    assert free.totals["refinements"] == 0
    assert np.array_equal(np.sort(free.front_tets), np.arange(*homogeneous.tree.level_offsets[:2]))


def test_update_front_asks_for_the_residual(homogeneous):
    m = homogeneous
    front = np.arange(*m.tree.level_offsets[:2]).astype(np.int32)
    cfg = sim_config_from_dict({"switching": {"indicator": "residual"}})
    strain = np.zeros((len(front), 6))
    with pytest.raises(ValueError, match="residual"):
        update_front(m, front, strain, m.rest_positions, cfg)
    # above residual_tol on one tet: that tet refines, nothing else
    r = np.zeros(len(front))
    r[3] = 2 * cfg.residual_tol
    res = update_front(m, front, strain, m.rest_positions, cfg, residual=r)
    assert res.refined == 1 and np.isin(m.tree.tet_children[front[3]], res.front_tets).all()


def test_arrays_of_another_shape_are_refused(homogeneous):
    """The kernel reads without bounds checks: a wrong shape is a ValueError, not a read past an array."""
    m = homogeneous
    front = np.arange(*m.tree.level_offsets[:2]).astype(np.int32)
    V = len(m.rest_positions)
    X, held = m.rest_positions, np.zeros(V, dtype=bool)
    bad = [dict(positions=X[:-1]), dict(fixed=held[:-1]), dict(external_acceleration=np.zeros((V - 1, 3))),
           dict(front_tets=np.array([len(m.tets)], dtype=np.int32)), dict(vertex_moves=np.zeros(3))]
    for case in bad:
        args = dict(front_tets=front, positions=X, fixed=held, gravity=G)
        args.update(case)
        with pytest.raises(ValueError, match="vertex_moves|pool|tet ids"):
            residual_indicator(m, **args)


@pytest.mark.parametrize("indicator, coarsens", [("strain", True), ("residual", False)])
def test_the_residual_front_keeps_a_hysteresis(homogeneous, indicator, coarsens):
    """Children whose midpoints lie 1e-4 of the body off their parents' edges: coarsen on strain, not on residual.

    With ``residual_tol`` 1e-4 a coarse tet refines when its midpoints would move 1e-4 of the body
    size; if its children coarsened again at the strain path's ``coarsen_midpoint_tol`` (2e-4), a
    tet would refine and coarsen by turns. The residual path coarsens below ``coarsen_indicator *
    residual_tol`` (3e-5) instead.
    """
    m = homogeneous
    front = np.arange(*m.tree.level_offsets[1:3]).astype(np.int32)
    x = m.rest_positions.copy()
    x[m.tree.vertex_level == 1, 2] += 1e-4 * m.body_size
    cfg = sim_config_from_dict({"switching": {"indicator": indicator, "residual_tol": 1e-4}})
    res = update_front(m, front, tet_strain(m, front, x), x, cfg, residual=np.zeros(len(front)))
    assert res.refined == 0
    assert (res.coarsened > 0) == coarsens, res
