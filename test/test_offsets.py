"""Stress offsets at coarsening (switching.stress_offset): the coarse tet starts in its children's equilibrium."""

import numpy as np
import pytest

from test_sim import box_tree
from tet_adaptive_ros.sim import Simulator
from tet_adaptive_ros.sim import offsets
from tet_adaptive_ros.sim.model import build_model

RATE = 60.0
WALL = [{"name": "wall", "box": {"min": [-1, -1, -1], "max": [1e-6, 1, 1]}}]


@pytest.fixture(scope="module")
def soft_model():
    """Build a soft 0.4 m cantilever (1e5 Pa, 1 level: 192 level-0 tets over 1536 leaves)."""
    return build_model(box_tree(cells=(8, 2, 2), levels=1, youngs=1e5))


def _config(**extra):
    cfg = {"gravity": [0.0, 0.0, -9.81], "frame_rate": RATE, "fixed": WALL,
           "damping": {"kelvin_voigt": 1e-4, "mass": 30.0}, "mode": "finest"}
    cfg.update(extra)
    return cfg


@pytest.fixture(scope="module")
def sagging(soft_model):
    """Settle the cantilever 2 s at the leaves; return the snapshot."""
    sim = Simulator(soft_model, _config())
    for _ in range(int(2 * RATE)):
        sim.step(1.0 / RATE)
    return sim.snapshot()


def _level(model, lev):
    lo, hi = model.tree.level_offsets[lev], model.tree.level_offsets[lev + 1]
    return np.arange(lo, hi, dtype=np.int32)


def _coarsened(model, sagging, cfg):
    """Return a Simulator with ``cfg`` in the sagging leaf state, its front then set to level 0."""
    sim = Simulator(model, cfg)
    sim.restore(sagging)
    sim.set_front(_level(model, 0))
    return sim


def test_affine_homogeneous_gives_no_offset(soft_model):
    """Children under the parent's own affine map and the same C exert its forces: offsets vanish."""
    m = soft_model
    rng = np.random.default_rng(3)
    F = np.eye(3) + 0.05 * rng.standard_normal((3, 3))
    positions = m.rest_positions @ F.T + np.array([0.01, -0.02, 0.03])
    coarse = _level(m, 0)
    kids = m.tree.tet_children[coarse]
    replaced = kids.reshape(-1)
    out, misfit = offsets.coarsening_offsets(m, coarse, replaced, np.repeat(np.arange(len(coarse)), 8), positions)
    scale = np.abs(offsets.elastic_forces(m, coarse, positions)).max() / m.rest_volume[coarse].max() ** (2 / 3)
    assert np.abs(out[:, :6]).max() < 1e-9 * max(scale, 1.0)
    np.testing.assert_allclose(out[:, 6:], offsets.green_strain(np.broadcast_to(F, (len(coarse), 3, 3))), atol=1e-15)
    assert misfit.max() < 1.0  # a relative misfit of a zero difference: any value < 1 is round-off


def _offsets_numpy(model, coarse, replaced, replaced_by, positions, replaced_offsets):
    """Compute the offsets in numpy from the module's public pieces: the reference for the kernel."""
    fine = offsets.elastic_forces(model, replaced, positions, replaced_offsets)  # (m, 4, 3)
    nodes = model.tets[replaced].reshape(-1)
    owner = np.repeat(replaced_by, 4)
    bary = offsets.rest_barycentric(model, coarse[owner], model.rest_positions[nodes])  # (4m, 4)
    target = np.zeros((len(coarse), 12))
    np.add.at(target, owner, (bary[:, :, None] * fine.reshape(-1, 1, 3)).reshape(-1, 12))
    F = offsets.deformation_gradients(positions[model.tets[coarse]], model.Dm_inv[coarse])
    e = offsets.green_strain(F)
    Dm_inv, vol = model.Dm_inv[coarse], model.rest_volume[coarse]
    own = offsets.elastic_forces(model, coarse, positions).reshape(-1, 12)
    A = np.stack([offsets.stress_forces(F, Dm_inv, vol, np.broadcast_to(np.eye(6)[j], (len(coarse), 6))).reshape(-1, 12)
                  for j in range(6)], axis=2)
    diff = target - own
    sol = np.concatenate([np.linalg.lstsq(A[i], diff[i], rcond=None)[0] for i in range(len(coarse))]).reshape(-1, 6)
    misfit = np.linalg.norm(np.einsum("kij,kj->ki", A, sol) - diff, axis=1) / np.linalg.norm(diff, axis=1)
    return sol, e, misfit


def test_offsets_kernel_matches_the_numpy_least_squares(soft_model):
    """Random large deformation, replaced tets with their own offsets, parents in shuffled order."""
    m = soft_model
    rng = np.random.default_rng(11)
    positions = m.rest_positions @ (np.eye(3) + 0.1 * rng.standard_normal((3, 3))).T
    positions += 0.004 * rng.standard_normal(positions.shape)  # and non-affine: a real force difference
    coarse = rng.permutation(_level(m, 0))[:40]
    kids = m.tree.tet_children[coarse]
    order = rng.permutation(8 * len(coarse))
    replaced, replaced_by = kids.reshape(-1)[order], np.repeat(np.arange(len(coarse)), 8)[order]
    extra = 2e3 * rng.standard_normal((len(replaced), 6))
    out, misfit = offsets.coarsening_offsets(m, coarse, replaced, replaced_by, positions, extra)
    want, e, want_misfit = _offsets_numpy(m, coarse, replaced, replaced_by, positions, extra)
    assert np.abs(want).max() > 1e3  # a real offset, not round-off
    np.testing.assert_allclose(out[:, :6], want, rtol=0, atol=1e-9 * np.abs(want).max())
    np.testing.assert_allclose(out[:, 6:], e, rtol=0, atol=1e-14)
    np.testing.assert_allclose(misfit, want_misfit, rtol=1e-7)  # the random part the 6 stresses cannot carry
    # a degenerate coarse tet (all corners in one point) keeps no offset
    flat = positions.copy()
    flat[m.tets[coarse[0]]] = flat[m.tets[coarse[0], 0]]
    out, _ = offsets.coarsening_offsets(m, coarse[:1], kids[0], np.zeros(8, dtype=np.int64), flat)
    assert np.all(out[0, :6] == 0.0) and np.all(np.isfinite(out))


def test_prestress_forces_are_the_gradient_of_its_work(soft_model):
    """Forces of an offset are -d(V S_off . e)/dx (finite differences), with no net force or torque."""
    m = soft_model
    rng = np.random.default_rng(5)
    ids = _level(m, 0)[:6]
    positions = m.rest_positions + 0.003 * rng.standard_normal(m.rest_positions.shape)
    S = 1e3 * rng.standard_normal((len(ids), 6))
    rows = np.concatenate([S, np.zeros((len(ids), 6))], axis=1)  # taken at rest: acting in full
    corners = positions[m.tets[ids]]
    f = offsets.stress_forces(offsets.deformation_gradients(corners, m.Dm_inv[ids]), m.Dm_inv[ids],
                              m.rest_volume[ids], S)

    def work(c):
        return offsets.prestress_energy(offsets.deformation_gradients(c, m.Dm_inv[ids]), m.rest_volume[ids], rows)

    h = 1e-7
    for node in range(4):
        for d in range(3):
            cp, cm = corners.copy(), corners.copy()
            cp[:, node, d] += h
            cm[:, node, d] -= h
            grad = (work(cp) - work(cm)) / (2 * h)
            np.testing.assert_allclose(f[:, node, d], -grad, rtol=1e-5, atol=1e-9 * np.abs(f).max())
    np.testing.assert_allclose(f.sum(axis=1), 0.0, atol=1e-12 * np.abs(f).max())
    torque = np.cross(corners, f).sum(axis=1)
    np.testing.assert_allclose(torque, 0.0, atol=1e-10 * np.abs(f).max())


def test_an_offset_tet_refines_when_it_unloads():
    e0 = np.array([[1e-2, 0, 0, 0, 0, 2e-2]] * 6)
    rows = np.concatenate([np.ones((6, 6)), e0], axis=1)
    e = np.array([[1e-2, 0, 0, 0, 0, 2e-2],      # where it was
                  [0] * 6,                        # at rest: unloaded
                  [0.05e-2, 0, 0, 0, 0, 0.1e-2],  # nearly unloaded
                  [3e-2, 0, 0, 0, 0, 6e-2],      # loaded on: the indicator's business
                  [1e-2, 0, 0, 5e-2, 0, 2e-2],   # loaded across
                  [0.5e-2, 0, 0, 0, 0, 1e-2]])   # half unloaded: still its state
    np.testing.assert_array_equal(offsets.departed(e, rows), [False, True, True, False, False, False])
    # an offset taken near rest (below the floor strain) stays whatever the strain does
    tiny = np.concatenate([np.ones((2, 6)), np.full((2, 6), 1e-7)], axis=1)
    np.testing.assert_array_equal(offsets.departed(np.zeros((2, 6)), tiny), [False, False])


def test_a_body_coarsened_under_load_comes_back_to_rest(soft_model, sagging):
    """Coarsened while sagging, then gravity off: the offset tets refine as they straighten, and the body is at rest.

    (A kept offset would hold it bent by about the springback it prevented, tens of mm.)
    """
    m = soft_model
    sag = np.abs(sagging["positions"] - m.rest_positions).max()  # the leaves hold every vertex
    sim = _coarsened(m, sagging, _config(mode="adaptive", switching={"stress_offset": True}))
    assert len(sim.stress_offsets()[0]) == len(_level(m, 0))
    sim.config.gravity = [0.0, 0.0, 0.0]
    for _ in range(int(3 * RATE)):
        sim.step(1.0 / RATE)
    assert sag > 0.1  # m
    assert sim.totals["refinements"] > 0
    assert np.abs(sim.vertex_positions() - m.rest_positions).max() < 0.01 * sag


def test_coarsening_a_sagging_body_does_not_spring_back(soft_model, sagging):
    """Pinned to level 0 from a settled leaf state, the offset front goes on as the leaves do.

    Without offsets the coarse front (stiffer in bending, its edges straightened) springs up by
    tens of millimetres; with them its corners follow the leaf run's continuation.
    """
    m = soft_model
    corners = np.unique(m.tets[_level(m, 0)])
    moved = {}
    for label, cfg in (("leaves", _config()), ("plain", _config(switching={"stress_offset": False})),
                       ("offset", _config(switching={"stress_offset": True}))):
        sim = Simulator(m, cfg)
        sim.restore(sagging)
        start = sim.vertex_positions()[corners]
        if label != "leaves":
            sim.set_front(_level(m, 0))
        for _ in range(int(RATE // 2)):
            sim.step(1.0 / RATE)
        moved[label] = np.abs(sim.vertex_positions()[corners] - start).max()
        if label == "offset":
            ids, values, _ = sim.stress_offsets()
            np.testing.assert_array_equal(ids, _level(m, 0))
            assert np.all(np.isfinite(values)) and np.abs(values).max() > 0
    assert moved["plain"] > 10 * moved["leaves"]
    assert abs(moved["offset"] - moved["leaves"]) < 0.5 * moved["leaves"] + 1e-4


def test_offsets_drop_on_refinement_and_survive_snapshots(soft_model, sagging):
    """Refined tets lose their offset; snapshot / restore carries the offsets bitwise."""
    m = soft_model
    sim = _coarsened(m, sagging, _config(switching={"stress_offset": True}))
    sim.step(1.0 / RATE)
    snap = sim.snapshot()
    after = [sim.step(1.0 / RATE) and sim.vertex_positions() for _ in range(3)][-1]
    sim.restore(snap)
    again = [sim.step(1.0 / RATE) and sim.vertex_positions() for _ in range(3)][-1]
    np.testing.assert_array_equal(after, again)
    # refine the first 10 level-0 tets: their offsets go, the others stay
    lvl0 = _level(m, 0)
    front = np.concatenate([lvl0[10:], m.tree.tet_children[lvl0[:10]].reshape(-1)])
    sim.set_front(front)
    ids = sim.stress_offsets()[0]
    np.testing.assert_array_equal(ids, lvl0[10:])
    # coarsening tets that hold offsets hands theirs on through their forces: back to level 0
    # (the 10 refined ones get new offsets from their children, the others keep theirs)
    before = dict(zip(*sim.stress_offsets()[:2]))
    sim.set_front(lvl0)
    ids, values, _ = sim.stress_offsets()
    np.testing.assert_array_equal(ids, lvl0)
    for t, v in zip(ids[10:], values[10:]):
        np.testing.assert_array_equal(v, before[t])


def test_prestressed_front_conserves_energy(soft_model, sagging):
    """Undamped, without gravity, the offset front's energy (the prestress's work counted) is conserved.

    The body swings up (the gravity it was balanced against is gone): as well as the plain front
    does at the same step, at frames short enough for the prestress, held over each frame, to
    follow the swing (600 Hz here: at 60 Hz such a swing keeps 3 %). Pinned: the offsets stay.
    """
    m = soft_model
    spread = {}
    for off in (False, True):
        cfg = _config(gravity=[0.0, 0.0, 0.0], damping={"kelvin_voigt": 0.0, "mass": 0.0}, frame_rate=600.0,
                      switching={"stress_offset": off}, multirate={"enabled": False})
        sim = _coarsened(m, sagging, cfg)
        energies = []
        for _ in range(300):
            sim.step(1.0 / 600.0)
            energies.append(sim.energy())
        total = np.array([e["total"] for e in energies])
        kinetic = np.array([e["kinetic"] for e in energies])
        assert kinetic.max() > 0.1  # J: it swings
        spread[off] = np.ptp(total) / kinetic.max()
    assert spread[True] < 0.015
    assert spread[True] < 1.5 * spread[False]


def test_refining_puts_the_vertices_back_where_they_left(soft_model, sagging):
    """Coarsen a bent leaf front to level 0 and refine it at once: every vertex is back (round-off).

    The left vertices keep their offset from their edge midpoints in the coarse tet's rest
    space; without stress_offset they come back on the straight edges.
    """
    m = soft_model
    leaves = _level(m, 1)
    for off in (True, False):
        sim = Simulator(m, _config(switching={"stress_offset": off}))
        sim.restore(sagging)
        before = sim.vertex_positions()
        sim.set_front(_level(m, 0))
        sim.set_front(leaves)
        gap = np.abs(sim.vertex_positions() - before).max()
        if off:
            assert gap < 1e-12
        else:
            assert gap > 1e-5  # m: the sag bends the edges by tens of micrometres


def test_recorded_snapshot_keeps_offsets_and_details(soft_model, sagging):
    """A snapshot through record/state.py (a recording's initial state) keeps both tables: replays stay bitwise."""
    from tet_adaptive_ros.record.state import snapshot_from_bytes, snapshot_to_bytes

    m = soft_model
    sim = _coarsened(m, sagging, _config(switching={"stress_offset": True}))
    sim.step(1.0 / RATE)
    data = snapshot_to_bytes(sim.snapshot())
    leaves = _level(m, 1)
    sim.step(1.0 / RATE)
    sim.set_front(leaves)  # the kept details come back here
    sim.step(1.0 / RATE)
    expected = sim.vertex_positions()
    sim.restore(snapshot_from_bytes(data))
    assert len(sim.stress_offsets()[0]) == len(_level(m, 0))
    sim.step(1.0 / RATE)
    sim.set_front(leaves)
    sim.step(1.0 / RATE)
    np.testing.assert_array_equal(sim.vertex_positions(), expected)


def _lookup_numpy(ids, values, query):
    out = np.zeros((len(query),) + values.shape[1:])
    if len(ids) == 0 or len(query) == 0:
        return out, np.zeros(len(query), dtype=bool)
    at = np.minimum(np.searchsorted(ids, query), len(ids) - 1)
    found = ids[at] == query
    out[found] = values[at[found]]
    return out, found


def _merge_numpy(ids, values, new_ids, new_values):
    keep = ~np.isin(ids, new_ids)
    ids = np.concatenate([ids[keep], np.asarray(new_ids, dtype=ids.dtype)])
    values = np.concatenate([values[keep], new_values])
    order = np.argsort(ids, kind="stable")
    return ids[order], np.ascontiguousarray(values[order])


def test_sparse_table_kernels_give_the_numpy_answer():
    """lookup, merge and unique_holders against isin/searchsorted/unique, empty tables and queries included."""
    rng = np.random.default_rng(21)
    for k, q, width in ((0, 5, 12), (7, 0, 3), (1, 4, 3), (40, 30, 12), (300, 120, 3), (50, 20, ())):
        ids = np.sort(rng.choice(1000, k, replace=False)).astype(np.int32)
        values = rng.standard_normal((k,) + ((width,) if width != () else ()))
        query = rng.choice(1000, q).astype(rng.choice([np.int32, np.int64]))
        query[: q // 2] = rng.choice(ids, q // 2) if k else query[: q // 2]
        for got, want in zip(offsets.lookup(ids, values, query), _lookup_numpy(ids, values, query)):
            assert got.dtype == want.dtype and got.shape == want.shape
            np.testing.assert_array_equal(got, want)
        new_ids = rng.choice(1000, q, replace=False).astype(np.int32)
        new_ids[: q // 3] = rng.choice(ids, q // 3, replace=False) if k >= q // 3 else new_ids[: q // 3]
        new_values = rng.standard_normal((q,) + values.shape[1:])
        for got, want in zip(offsets.merge(ids, values, new_ids, new_values),
                             _merge_numpy(ids, values, new_ids, new_values)):
            assert got.dtype == want.dtype and got.shape == want.shape and got.flags.c_contiguous
            np.testing.assert_array_equal(got, want)
    for n_old in (0, 1, 50, 400):
        old = rng.choice(600, n_old, replace=False).astype(np.int32)
        new_owner = rng.integers(-1, 600, 600).astype(np.int32)
        new_owner[old[::3]] = old[::3]  # still on the front
        holder = new_owner[old]
        moved = (holder >= 0) & (holder != old)
        coarse, replaced_by = np.unique(holder[moved], return_inverse=True)
        got = offsets.unique_holders(old, new_owner)
        for a, b in zip(got, (old[moved], coarse, replaced_by.reshape(-1))):
            assert a.dtype == b.dtype
            np.testing.assert_array_equal(a, b)


def test_merge_of_an_unsorted_table_and_drop_give_the_numpy_answer():
    """An unsorted table takes merge's argsort path; drop is the rows not in the dropped ids (isin)."""
    rng = np.random.default_rng(22)
    for k, m in ((0, 0), (0, 6), (30, 0), (30, 12)):
        ids = rng.choice(200, k, replace=False).astype(np.int32)  # not sorted
        values = rng.standard_normal((k, 3))
        new_ids = ids[:m // 2]
        new_ids = np.concatenate([new_ids, rng.choice(np.arange(200, 300), m - len(new_ids))]).astype(np.int64)
        new_values = rng.standard_normal((m, 3))
        for got, want in zip(offsets.merge(ids, values, new_ids, new_values),
                             _merge_numpy(ids, values, new_ids, new_values)):
            np.testing.assert_array_equal(got, want)
        gone = np.isin(ids, new_ids)
        for got, want in zip(offsets.drop(ids, values, new_ids), (ids[~gone], values[~gone])):
            assert got.dtype == want.dtype
            np.testing.assert_array_equal(got, want)
