"""Simulator physics: cantilever vs an independent FEM solve, conservation laws, switching."""

import hypothesis.extra.numpy as st_np
import hypothesis.strategies as st_hyp
import numpy as np
import pytest
from hypothesis import given, settings

from tet_adaptive_ros.build import build_tree
from tet_adaptive_ros.scene import scene_from_dict
from tet_adaptive_ros.sim import Simulator
from tet_adaptive_ros.sim.front import rate_classes, update_front

WALL = [{"shape": "box", "min": [-1, -1, -1], "max": [1e-6, 1, 1]}]


def box_tree(cells=(8, 2, 2), levels=1, youngs=1e6, size=(0.4, 0.1, 0.1), stiffness=None):
    cfg = scene_from_dict({"body": {"kind": "box", "size": list(size), "cells": list(cells)},
                           "levels": levels,
                           "stiffness": stiffness or {"kind": "constant", "youngs": youngs, "poisson": 0.3}})
    return build_tree(cfg, progress=False)[0]


@pytest.fixture(scope="module")
def tree_l1():
    return box_tree()


@pytest.fixture(scope="module")
def stiff_tree():
    return box_tree(youngs=2e7)


def _skfem_tip_deflection(tree, youngs, nu, rho, g):
    """Solve the leaf mesh statically, linear-elastic P1 (scikit-fem, independent of our code)."""
    skfem = pytest.importorskip("skfem")
    from skfem.models.elasticity import lame_parameters, linear_elasticity

    leaf = tree.level_tets(tree.n_levels - 1)
    used = np.unique(leaf)
    remap = np.full(len(tree.rest_positions), -1)
    remap[used] = np.arange(len(used))
    mesh = skfem.MeshTet(tree.rest_positions[used].T.copy(), remap[leaf].T.copy())
    basis = skfem.Basis(mesh, skfem.ElementVector(skfem.ElementTetP1()))
    K = skfem.asm(linear_elasticity(*lame_parameters(youngs, nu)), basis)

    @skfem.LinearForm
    def gravity(v, w):
        return rho * (-g) * v[2]

    f = skfem.asm(gravity, basis)
    wall = basis.get_dofs(lambda x: x[0] < 1e-6)
    u = skfem.solve(*skfem.condense(K, f, D=wall))
    uz = u[basis.nodal_dofs[2]]
    tip = mesh.p[0] > 0.4 - 1e-9
    return uz[tip].mean(), remap


def test_cantilever_matches_independent_fem(stiff_tree):
    """Full resolution box under gravity, damped to rest: tip deflection within 2 % of scikit-fem."""
    youngs = 2e7
    ref, remap = _skfem_tip_deflection(stiff_tree, youngs, 0.3, 1000.0, 9.81)
    sim = Simulator(stiff_tree, {"mode": "finest", "fixed": WALL, "damping": {"mass": 150.0}})
    for _ in range(40):
        sim.step(1 / 40)
    x = sim.vertex_positions()
    tip = sim.model.rest_positions[:, 0] > 0.4 - 1e-9
    tip &= remap >= 0
    ours = (x[tip, 2] - sim.model.rest_positions[tip, 2]).mean()
    assert ref < 0
    assert abs(ours - ref) / abs(ref) < 0.02, (ours, ref)
    assert np.abs(sim.velocities[sim.layout.active]).max() < 1e-3 * abs(ref) * 40


def _mixed_front(tree):
    """Half of the base tets refined: a front with hanging vertices."""
    base = np.arange(tree.level_offsets[0], tree.level_offsets[1])
    refine = base[: len(base) // 2]
    keep = base[len(base) // 2:]
    return np.sort(np.concatenate([keep, tree.tet_children[refine].reshape(-1)])).astype(np.int32)


def _kick(sim, seed=0):
    rng = np.random.default_rng(seed)
    x = sim.vertex_positions()
    sim.set_state(positions=x + rng.normal(scale=1e-3, size=x.shape),
                  velocities=rng.normal(scale=0.05, size=x.shape))


# implicit: to the solver's tolerance, so solved tightly
INTEGRATORS = {"explicit": {"type": "explicit"},
               "implicit": {"type": "implicit", "cg_tolerance": 1e-12, "cg_max_iterations": 5000,
                            "newton_iterations": 2}}


@pytest.mark.parametrize("integrator", list(INTEGRATORS))
@pytest.mark.parametrize("front", ["finest", "mixed"])
def test_momentum_conserved_without_external_force(tree_l1, front, integrator):
    sim = Simulator(tree_l1, {"mode": "level", "level": 0, "gravity": [0, 0, 0],
                              "integrator": INTEGRATORS[integrator]})
    if front == "mixed":
        sim.set_front(_mixed_front(tree_l1))
        assert len(sim.layout.hang) > 0
        if integrator == "explicit":
            assert len(sim.layout.rate_offsets) == 3  # two rate classes: the multi-rate impulses too
    else:
        sim.set_front(np.arange(*tree_l1.level_offsets[1:3]).astype(np.int32))
    _kick(sim)
    p0 = sim.momentum()
    scale = np.sum(sim.layout.mass * np.linalg.norm(sim.vertex_velocities()[sim.layout.active], axis=1))
    for _ in range(10):
        sim.step(1 / 60)
    assert np.abs(sim.momentum() - p0).max() < 1e-12 * scale * 1e3


def test_energy_damped_never_increases_and_undamped_bounded(tree_l1):
    damped = Simulator(tree_l1, {"mode": "finest", "gravity": [0, 0, 0], "damping": {"kelvin_voigt": 2e-3}})
    _kick(damped, seed=1)
    energies = [damped.energy()["total"]]
    for _ in range(30):
        damped.step(1 / 100)
        energies.append(damped.energy()["total"])
    e = np.array(energies)
    assert np.all(np.diff(e) <= 1e-9 * e[0]), np.diff(e).max()
    assert e[-1] < 0.5 * e[0]

    free = Simulator(tree_l1, {"mode": "finest", "gravity": [0, 0, 0], "damping": {"kelvin_voigt": 0.0}})
    _kick(free, seed=2)
    e0 = free.energy()["total"]
    steps = 0
    series = []
    while steps < 10_000:
        st = free.step(1 / 100)
        steps += st.substeps
        series.append(free.energy()["total"] / e0 - 1.0)
    series = np.array(series)
    # symplectic Euler: the energy read at whole steps oscillates but does not drift; read there it
    # is off by O((omega dt)^2) in the kick's fastest modes (0.10 at cfl 0.5, 0.19 at the default 0.7).
    # At cfl 0.8 the energy drifts (+0.05 over the run: a step resonance of the nonlinear body), at 0.9
    # it grows until the guard steps in: the drift check below is what holds the default down.
    assert np.abs(series).max() < 0.25, np.abs(series).max()
    assert abs(series[-20:].mean() - series[:20].mean()) < 0.02, (series[:20].mean(), series[-20:].mean())


def test_refine_then_coarsen_at_rest_does_not_move(tree_l1):
    sim = Simulator(tree_l1, {"mode": "adaptive", "gravity": [0, 0, 0]})
    rest = sim.model.rest_positions.copy()
    force = np.ones(len(sim.front_tets), dtype=bool)
    res = update_front(sim.model, sim.front_tets, np.zeros((len(sim.front_tets), 6)), sim.vertex_positions(),
                       sim.config, force_refine=force)
    sim.set_front(res.front_tets)
    assert np.all(sim.model.tree.tet_level[sim.front_tets] == 1)
    stats = sim.step(1 / 60)  # at rest every child agrees with its parent: all coarsen back
    assert stats.coarsenings == len(tree_l1.level_tets(0))
    assert np.all(sim.model.tree.tet_level[sim.front_tets] == 0)
    for _ in range(3):
        sim.step(1 / 60)
    x = sim.vertex_positions()
    # only round-off of F = Ds Dm^-1 at rest moves it (1e-17 m on a 0.4 m body)
    assert np.abs(x[sim.layout.active] - rest[sim.layout.active]).max() < 1e-12


def _one_parent_refined(tree):
    """(model, front with the first level-0 tet's 8 children in its place, a config) at rest."""
    from tet_adaptive_ros.sim.config import sim_config_from_dict
    model = Simulator(tree, {}).model
    coarse = tree.level_tets(0)
    first = tree.level_offsets[0]
    front = np.sort(np.concatenate([np.arange(first + 1, first + len(coarse)),
                                    tree.tet_children[first]]).astype(np.int32))
    return model, front, sim_config_from_dict


def test_a_lone_small_coarsening_waits_for_coarsen_batch(tree_l1):
    """Coarsening 8 children removes 7 tets: alone it waits until that is coarsen_batch of the front."""
    model, front, cfg_of = _one_parent_refined(tree_l1)
    rest, zero = model.rest_positions, np.zeros((len(front), 6))
    share = 7 / len(front)
    for batch, expect in ((0.0, 1), (share * 0.99, 1), (share * 1.01, 0), (1.0, 0)):
        res = update_front(model, front, zero, rest, cfg_of({"switching": {"coarsen_batch": batch}}))
        assert (res.refined, res.coarsened) == (0, expect), batch
        if expect == 0:
            assert np.array_equal(res.front_tets, front)  # nothing lost: the same front, no rebuild


def test_waiting_coarsenings_ride_along_with_a_refinement(tree_l1):
    """A refinement rebuilds the front anyway: the coarsenings that waited are applied with it."""
    model, front, cfg_of = _one_parent_refined(tree_l1)
    force = np.zeros(len(front), dtype=bool)
    force[np.flatnonzero(model.tree.tet_level[front] == 0)[-1]] = True
    res = update_front(model, front, np.zeros((len(front), 6)), model.rest_positions,
                       cfg_of({"switching": {"coarsen_batch": 1.0}}), force_refine=force)
    assert (res.refined, res.coarsened) == (1, 1)
    assert np.sort(model.tree.tet_level[res.front_tets]).tolist() == [0] * (len(front) - 8) + [1] * 8


def test_handle_force_moves_handle_in_force_direction(tree_l1):
    cfg = {"mode": "adaptive", "gravity": [0, 0, 0], "fixed": WALL, "damping": {"mass": 20.0},
           "handles": [{"name": "tip", "shape": "sphere", "center": [0.4, 0.05, 0.05], "radius": 0.03}]}
    sim = Simulator(tree_l1, cfg)
    sim.set_handle_force("tip", force=[0.0, 2.0, 0.0])
    for _ in range(30):
        sim.step(1 / 60)
    x = sim.vertex_positions()
    ids = sim.handle_vertices("tip")
    disp = (x[ids] - sim.model.rest_positions[ids]).mean(axis=0)
    assert disp[1] > 1e-4
    assert abs(disp[0]) < 0.2 * disp[1] and abs(disp[2]) < 0.2 * disp[1]


def test_deterministic_and_snapshot_restore(tree_l1):
    cfg = {"mode": "adaptive", "fixed": WALL}
    a, b = Simulator(tree_l1, cfg), Simulator(tree_l1, cfg)
    b.warm_up()  # a start-up step that is taken back leaves no trace
    assert b.frame == 0 and b.time == 0.0 and b.totals["substeps"] == 0
    for _ in range(10):
        a.step(1 / 60)
        b.step(1 / 60)
    assert np.array_equal(a.vertex_positions(), b.vertex_positions())
    snap = a.snapshot()
    for _ in range(5):
        a.step(1 / 60)
    after = a.vertex_positions().copy()
    b.restore(snap)
    for _ in range(5):
        b.step(1 / 60)
    assert np.array_equal(after, b.vertex_positions())
    assert np.array_equal(a.front_tets, b.front_tets)


def test_step_advances_exactly_frame_dt_and_substeps_follow_front(tree_l1):
    coarse = Simulator(tree_l1, {"mode": "level", "level": 0, "fixed": WALL})
    fine = Simulator(tree_l1, {"mode": "finest", "fixed": WALL})
    sc, sf = coarse.step(0.01), fine.step(0.01)
    assert sc.substeps * sc.dt == pytest.approx(0.01, rel=1e-12)
    assert sf.substeps * sf.dt == pytest.approx(0.01, rel=1e-12)
    assert sc.substeps < sf.substeps  # a coarse front takes larger substeps


def test_adversarial_inputs_stay_finite_and_are_counted():
    stiffness = {"kind": "regions", "youngs": 1e4, "poisson": 0.3,
                 "regions": [{"name": "hard", "shape": "box", "min": [0.2, -1, -1], "max": [1, 1, 1],
                              "youngs": 1e8}]}
    tree = box_tree(stiffness=stiffness)
    sim = Simulator(tree, {"mode": "adaptive", "fixed": WALL,
                           "handles": [{"name": "tip", "shape": "sphere", "center": [0.4, 0.05, 0.05],
                                        "radius": 0.03}]})
    mass = tree.density[0] * 0.4 * 0.1 * 0.1
    sim.set_handle_force("tip", force=[0, 0, -1e6 * 9.81 * mass])
    for _ in range(3):
        st = sim.step(1.0)
        x = sim.vertex_positions()[sim.layout.active]
        assert np.all(np.isfinite(x)) and np.all(np.isfinite(sim.velocities[sim.layout.active]))
    assert sim.totals["guard_events"] > 0
    assert st.substeps > 0


def test_minimum_dwell_holds_refined_tets_for_that_many_frames(tree_l1):
    """In a vibrating, undamped cantilever no parent coarsens within min_dwell frames of its refinement."""
    dwell = 5
    sim = Simulator(tree_l1, {"mode": "adaptive", "fixed": WALL, "damping": {"kelvin_voigt": 0.0},
                              # thresholds that switch a lot on this small beam
                              "switching": {"min_dwell": dwell, "T3": 0.12, "strain_floor": 2e-3,
                                            "size_exponent": 0, "coarsen_indicator": 0.5}})
    T = len(tree_l1.tets)
    on = [np.isin(np.arange(T), sim.front_tets)]
    for _ in range(60):
        sim.step(1 / 60)
        on.append(np.isin(np.arange(T), sim.front_tets))
    on = np.array(on)  # (frames + 1, T)
    refined = on[:-1] & ~on[1:]      # left the front at frame k+1 (refined or coarsened away)
    returned = ~on[:-1] & on[1:]
    parents = np.arange(tree_l1.level_offsets[1])
    assert sim.totals["coarsenings"] > 0 and sim.totals["refinements"] > 0
    for p in parents:
        r_frames = np.flatnonzero(refined[:, p]) + 1
        c_frames = np.flatnonzero(returned[:, p]) + 1
        for c in c_frames:
            earlier = r_frames[r_frames < c]
            if len(earlier):
                assert c - earlier.max() >= dwell, (p, earlier.max(), c)
    snap = sim.snapshot()
    sim.step(1 / 60)
    after = sim.vertex_positions().copy()
    sim.restore(snap)
    sim.step(1 / 60)
    assert np.array_equal(after, sim.vertex_positions())  # the dwell state is in the snapshot


def test_a_finer_initial_front_is_held_min_dwell_frames_then_coarsens_at_rest(tree_l1):
    """Adaptive from level 1: a body at rest keeps its leaves min_dwell frames, then coarsens; level 0 is as before."""
    dwell = 4
    leaves = np.arange(tree_l1.level_offsets[1], tree_l1.level_offsets[2])
    sim = Simulator(tree_l1, {"mode": "adaptive", "level": 1, "gravity": [0.0, 0.0, 0.0],
                              "switching": {"min_dwell": dwell}})
    held = []
    for _ in range(dwell + 2):
        sim.step(1 / 60)
        held.append(np.array_equal(sim.front_tets, leaves))
    # frames 1..dwell-1 keep every leaf; the update of frame dwell may coarsen, and at rest it does
    assert held[:dwell - 1] == [True] * (dwell - 1) and not held[-1], held
    assert sim.front_tets.max() < tree_l1.level_offsets[1]  # back to level 0 everywhere
    sim.reset()
    assert np.array_equal(sim.front_tets, leaves)
    sim.step(1 / 60)
    assert np.array_equal(sim.front_tets, leaves)  # reset restores the hold too
    coarse = Simulator(tree_l1, {"mode": "adaptive", "gravity": [0.0, 0.0, 0.0], "switching": {"min_dwell": dwell}})
    assert coarse.front_tets.max() < tree_l1.level_offsets[1]


def _pinned(tree, front, **cfg):
    """Return a simulator pinned (mode=level, no switching) to a given front."""
    sim = Simulator(tree, dict({"mode": "level", "level": 0}, **cfg))
    sim.set_front(front)
    return sim


def test_multirate_classes_respect_every_tets_own_cfl_bound(tree_l1):
    sim = _pinned(tree_l1, _mixed_front(tree_l1), fixed=WALL)
    lay = sim.layout
    st = sim.step(1 / 60)
    rate = np.repeat(np.arange(len(lay.rate_offsets) - 1), np.diff(lay.rate_offsets))
    level = tree_l1.tet_level[lay.front_tets]
    # the coarse tets step twice the leaves' step, and no tet steps beyond its own bound
    assert np.all(rate[level == 0] == 1) and np.all(rate[level == 1] == 0)
    own = sim.stable_dt()
    assert np.all((2.0 ** rate) * st.dt <= own * (1 + 1e-9))
    # a vertex steps at least as often as each of its tets and as each hanging vertex it carries
    vr = lay.vert_rate.astype(int)
    assert np.all(vr[lay.local_tets] <= rate[:, None])
    assert np.all(vr[lay.hang_a] <= vr[lay.hang]) and np.all(vr[lay.hang_b] <= vr[lay.hang])
    assert np.all(np.diff(vr) >= 0)  # the vertices that step at a fine substep are a prefix
    single = _pinned(tree_l1, _mixed_front(tree_l1), fixed=WALL, multirate=False)
    ss = single.step(1 / 60)
    n_fine, n_coarse = np.diff(lay.rate_offsets)
    assert st.substeps % 2 == 0
    assert st.tet_updates == st.substeps * n_fine + st.substeps // 2 * n_coarse < ss.tet_updates
    assert ss.tets_per_rate == [len(lay.front_tets)]


def test_multirate_agrees_with_single_rate_in_motion_and_at_rest(tree_l1):
    """Same mixed front, with and without multi-rate: close while it swings.

    At rest the asynchronous impulses leave an offset that shrinks with the step (consistent).
    """
    def sag(multirate, cfl):
        sim = _pinned(tree_l1, _mixed_front(tree_l1), fixed=WALL, multirate=multirate, cfl=cfl)
        rest = sim.model.rest_positions
        swing = []
        for _ in range(12):
            sim.step(1 / 60)
            swing.append(sim.vertex_positions() - rest)
        sim.config.mass_damping = 40.0  # then settle to the static sag (about critical for the sway)
        for _ in range(90):
            sim.step(1 / 60)
        on = np.sort(sim.layout.active)
        return np.array(swing)[:, on], (sim.vertex_positions() - rest)[on]

    (sw_m, st_m), (sw_s, st_s) = sag(True, 0.5), sag(False, 0.5)
    scale = np.abs(sw_s).max()
    assert scale > 1e-3
    assert np.abs(sw_m - sw_s).max() < 0.03 * scale
    offset = np.abs(st_m - st_s).max()
    assert offset < 1e-3 * np.abs(st_s).max()
    (_, st_m2), (_, st_s2) = sag(True, 0.25), sag(False, 0.25)
    assert np.abs(st_m2 - st_s2).max() < 0.6 * offset


def test_multirate_undamped_energy_bounded_on_a_mixed_front(tree_l1):
    sim = _pinned(tree_l1, _mixed_front(tree_l1), gravity=[0, 0, 0], damping={"kelvin_voigt": 0.0})
    _kick(sim, seed=3)
    e0 = sim.energy()["total"]
    steps, series = 0, []
    while steps < 10_000:
        st = sim.step(1 / 100)
        steps += st.substeps
        series.append(sim.energy()["total"] / e0 - 1.0)
    series = np.array(series)
    assert len(sim.layout.rate_offsets) == 3
    assert np.abs(series).max() < 0.25, np.abs(series).max()  # at whole steps: see the single-rate test
    assert abs(series[-20:].mean() - series[:20].mean()) < 0.02, (series[:20].mean(), series[-20:].mean())


def test_coarsening_waits_while_it_would_move_the_body(tree_l1):
    """A bent body: the children coarsen only where they lie close to the parents' straight edges.

    Close: their edge midpoints lie within coarsen_midpoint_tol of those edges.
    """
    from tet_adaptive_ros.sim.config import sim_config_from_dict
    from tet_adaptive_ros.sim.front import tet_strain
    model = Simulator(tree_l1, {}).model
    rest = model.rest_positions
    bent = rest + np.stack([np.zeros(len(rest)), np.zeros(len(rest)), 0.02 * (rest[:, 0] / 0.4) ** 2], axis=1)
    children = np.arange(*tree_l1.level_offsets[1:3]).astype(np.int32)
    strain = tet_strain(model, children, bent)
    # a bend of 2 cm over 0.4 m: midpoints leave the parents' edges by up to ~1e-4 of the length
    for tol, expect in ((1e-6, 0), (1e-2, len(tree_l1.level_tets(0)))):
        cfg = sim_config_from_dict({"switching": {"coarsen_midpoint_tol": tol, "coarsen_indicator": 1.0, "T3": 10.0}})
        res = update_front(model, children, strain, bent, cfg)
        assert res.refined == 0 and res.coarsened == expect, (tol, res.coarsened)


def test_isotropic_material_path_matches_the_general_one():
    """Leaves of a graded body each have their own isotropic C.

    The kernel streams (lambda, mu) for them; forcing the general 21-entry path gives the same
    motion to the rounding of its float32 C (each entry to a relative 6e-8).
    """
    from tet_adaptive_ros.material import isotropic_C
    from tet_adaptive_ros.sim import kernels
    E, nu = 3e5, 0.3
    Cp, lame, iso = kernels.pack_materials(np.stack([isotropic_C(E, nu),
                                                     isotropic_C(E, nu) + np.diag([0, 0, 0, 1e3, 0, 0])]))
    assert iso.tolist() == [True, False]
    assert lame[0] == pytest.approx([E * nu / ((1 + nu) * (1 - 2 * nu)), E / (2 * (1 + nu))], rel=1e-12)
    tree = box_tree(stiffness={"kind": "gradient", "axis": "x", "start": 0.0, "end": 0.4,
                               "youngs_start": 1e6, "youngs_end": 1e5, "poisson": 0.3})
    runs = []
    for force_general in (False, True):
        sim = Simulator(tree, {"mode": "finest", "fixed": WALL})
        if force_general:
            sim.model.C_isotropic = np.zeros_like(sim.model.C_isotropic)
        else:
            assert sim.model.C_isotropic[sim.layout.tet_mat].all() and len(sim.model.C_table) > 100
        for _ in range(6):
            sim.step(1 / 60)
        runs.append(sim.vertex_positions().copy())
    disp = np.abs(runs[1] - tree.rest_positions).max()
    assert disp > 1e-4
    assert np.abs(runs[0] - runs[1]).max() < 1e-7 * disp


def _kernel_forces(sim, x, C_table):
    """Elastic nodal forces (n, 3) [N] of the explicit kernel at compact positions x, no damping."""
    from tet_adaptive_ros.sim import kernels
    lay = sim.layout
    n = len(lay.active)
    assert len(lay.rate_offsets) == 2 and len(lay.hang) == 0  # one class: every vertex reduced
    fbuf = np.zeros((kernels.N_CHUNKS, n, 3))
    vlo, vhi = kernels.chunk_vertex_ranges(lay.rate_offsets, lay.local_tets, n, kernels.N_CHUNKS)
    f = np.zeros((n, 3))
    v = np.zeros((n, 3))
    kernels.advance(1, 1e-9, lay.rate_offsets, lay.vert_offsets, lay.vert_rate, lay.local_tets, lay.rest_shape,
                    lay.tet_mat, kernels.make_state(lay.rest, x, v), x.copy(), v, lay.rest, C_table,
                    *kernels.pack_materials(C_table), 0.0,
                    fbuf, vlo, vhi, f, np.zeros((n, 3)), lay.inv_mass, lay.free, lay.hang, lay.hang_a,
                    lay.hang_b, np.zeros(3), 0.0, 0.0, 0.0, False, np.zeros((len(lay.front_tets), 6)), 10.0, 1)
    assert not fbuf.any()  # the call leaves its buffers zero
    return f


def _reference_forces(lay, x, C_table):
    """St. Venant-Kirchhoff nodal forces in float64 numpy, written independently of the kernel."""
    X = lay.rest[lay.local_tets]                       # (nF, 4, 3)
    Dm = np.swapaxes(X[:, 1:] - X[:, :1], 1, 2)        # columns are the rest edges
    Ds = np.swapaxes(x[lay.local_tets][:, 1:] - x[lay.local_tets][:, :1], 1, 2)
    Dm_inv = np.linalg.inv(Dm)
    F = Ds @ Dm_inv
    E = 0.5 * (np.swapaxes(F, 1, 2) @ F - np.eye(3))
    e = np.stack([E[:, 0, 0], E[:, 1, 1], E[:, 2, 2], 2 * E[:, 1, 2], 2 * E[:, 0, 2], 2 * E[:, 0, 1]], axis=1)
    s = np.einsum("kij,kj->ki", C_table[lay.tet_mat], e)
    S = np.stack([[s[:, 0], s[:, 5], s[:, 4]], [s[:, 5], s[:, 1], s[:, 3]], [s[:, 4], s[:, 3], s[:, 2]]])
    S = np.moveaxis(S, 2, 0)
    H = -(np.abs(np.linalg.det(Dm)) / 6.0)[:, None, None] * (F @ S @ np.swapaxes(Dm_inv, 1, 2))
    forces = np.zeros_like(x)
    for k in range(3):
        np.add.at(forces, lay.local_tets[:, k + 1], H[:, :, k])
        np.add.at(forces, lay.local_tets[:, 0], -H[:, :, k])
    return forces


@pytest.mark.parametrize("strain", [1e-6, 1e-3, 0.2])
@pytest.mark.parametrize("rotated", [False, True])
def test_kernel_forces_match_a_float64_reference(tree_l1, strain, rotated):
    """The float32 force pass against float64 numpy, from strains of 1e-6 to 0.2, rotated or not.

    The kernel takes Green's strain from the displacement gradient, so small strains keep their
    relative digits; under a large rotation the float32 gradient holds strains to an absolute
    ~1e-7, which the bound allows at the smallest strain.
    """
    sim = Simulator(tree_l1, {"mode": "finest", "fixed": WALL})
    lay = sim.layout
    rng = np.random.default_rng(1)
    # an affine stretch of the given size plus a random perturbation of a tenth of it
    A = np.eye(3) + strain * rng.uniform(-1, 1, (3, 3))
    x = lay.rest @ A.T + 0.1 * strain * 0.0125 * rng.uniform(-1, 1, lay.rest.shape)
    if rotated:
        ax = np.array([1.0, 2.0, 3.0]) / np.sqrt(14.0)
        K = np.array([[0, -ax[2], ax[1]], [ax[2], 0, -ax[0]], [-ax[1], ax[0], 0]])
        R = np.eye(3) + np.sin(1.2) * K + (1 - np.cos(1.2)) * K @ K
        x = x @ R.T + np.array([0.3, -0.2, 0.1])
    C = sim.model.C_table
    got, want = _kernel_forces(sim, x, C), _reference_forces(lay, x, C)
    scale = np.abs(want).max()
    assert scale > 0
    # the force of a unit strain on a tet's vertex: what an absolute strain error costs
    unit = C[lay.tet_mat[0], 0, 0] * (6.0 * sim.model.rest_volume[lay.front_tets].mean()) ** (2 / 3)
    err = np.abs(got - want).max()
    assert err < 3e-6 * scale + (3e-7 * unit if rotated else 0.0)
    if rotated:  # a rigid motion alone: no force but that of the float32 strain's rounding
        rigid = np.abs(_kernel_forces(sim, lay.rest @ R.T + 0.05, C)).max()
        assert rigid < 3e-7 * unit


@pytest.mark.parametrize("mode", ["level", "finest"])
def test_kernel_forces_match_on_blocks_that_are_not_whole_vectors(mode):
    """Lanes past a block's last tet never reach a force.

    84 and 672 tets over 8 chunks: blocks of 10-11 tets, and of 64 then 20, so the compute loop
    runs lanes past the last tet of a block (on zeros, or on the chunk's previous block).
    """
    tree = box_tree(cells=(7, 2, 1), size=(0.35, 0.1, 0.05))
    sim = Simulator(tree, {"mode": mode, "level": 0, "fixed": WALL, "multirate": False})
    lay = sim.layout
    n = len(lay.front_tets)
    assert all((n * (c + 1) // 8 - n * c // 8) % 8 for c in range(8))  # no chunk is whole 8-lane vectors
    rng = np.random.default_rng(3)
    x = lay.rest @ (np.eye(3) + 1e-2 * rng.uniform(-1, 1, (3, 3))).T + 1e-5 * rng.uniform(-1, 1, lay.rest.shape)
    C = sim.model.C_table
    got, want = _kernel_forces(sim, x, C), _reference_forces(lay, x, C)
    assert np.abs(got - want).max() < 3e-6 * np.abs(want).max()


def test_kernel_state_holds_displacements_in_aligned_rows(tree_l1):
    """The explicit kernel's inputs: displacement rows on cache-line boundaries, and rest_shape (Dm^-1, volume)."""
    from tet_adaptive_ros.sim import kernels
    sim = Simulator(tree_l1, {"mode": "finest", "fixed": WALL})
    lay, m = sim.layout, sim.model
    rng = np.random.default_rng(3)
    x = lay.rest + 1e-3 * rng.standard_normal(lay.rest.shape)
    v = rng.standard_normal(lay.rest.shape)
    state = kernels.make_state(lay.rest, x, v)
    assert state.shape == (len(x), kernels.STATE_COLS) and state.flags.c_contiguous
    assert state.ctypes.data % 64 == 0 and state.strides[0] == 64
    assert np.array_equal(state[:, 0:3], x - lay.rest) and np.array_equal(state[:, 3:6], v)
    assert np.array_equal(state[:, 6], lay.rest[:, 2]) and not state[:, 7].any()
    kernels.pack_state(lay.rest, lay.rest, np.zeros_like(v), state)  # refilled in place
    assert not state[:, :6].any()
    # the layout's rest_shape: the model's float64 Dm^-1 and volumes, rounded once to float32
    ft = lay.front_tets
    assert lay.rest_shape.dtype == np.float32 and lay.rest_shape.shape == (len(ft), 10)
    assert lay.rest_shape.flags.c_contiguous  # one row a tet: a block reads one stream
    assert np.array_equal(lay.rest_shape[:, :9], m.Dm_inv[ft].reshape(-1, 9).astype(np.float32))
    assert np.array_equal(lay.rest_shape[:, 9], m.rest_volume[ft].astype(np.float32))
    # Dm^-1 maps the rest edges to the identity
    X = lay.rest[lay.local_tets]
    Dm = np.swapaxes(X[:, 1:] - X[:, :1], 1, 2)
    ident = Dm @ lay.rest_shape[:, :9].reshape(-1, 3, 3).astype(np.float64)
    assert np.abs(ident - np.eye(3)).max() < 1e-6


def test_warm_up_says_when_it_will_compile(tree_l1, monkeypatch):
    from tet_adaptive_ros.sim import kernels

    sim = Simulator(tree_l1, {"mode": "adaptive", "fixed": WALL})
    sim.warm_up()  # compiles what the cache lacks (cache=True writes the index files)
    assert kernels.cache_is_warm() is True
    said = []
    sim.warm_up(log=said.append)
    assert said == []
    monkeypatch.setattr(kernels, "cache_is_warm", lambda: False)  # what a fresh install sees
    sim.warm_up(log=said.append)
    assert len(said) == 1 and "compiling" in said[0] and "minutes" in said[0]
    monkeypatch.setattr(kernels, "cache_is_warm", lambda: None)  # unknown: no claim either way
    sim.warm_up(log=said.append)
    assert len(said) == 1


def test_warm_up_says_when_nothing_holds_the_body(tree_l1):
    """A bare tree (no fixed region, no ground) is told it falls, and it does: at g, as one rigid body."""
    said, warned = [], []
    free = Simulator(tree_l1, {"mode": "finest"})
    free.warm_up(log=said.append)
    assert any("falls freely" in m for m in said), said
    free.warm_up(log=said.append, warn=warned.append)  # a node's warning level
    assert any("falls freely" in m for m in warned) and sum("falls freely" in m for m in said) == 1
    z0 = free.vertex_positions()[:, 2]
    n = [free.step(1 / 60).substeps for _ in range(6)]
    drop = z0 - free.vertex_positions()[:, 2]
    steps = sum(n)  # symplectic Euler: v kicks first, so N equal steps drop g T^2 (1 + 1/N) / 2
    assert len(set(n)) == 1 and drop.mean() == pytest.approx(0.5 * 9.81 * 0.1 ** 2 * (1 + 1 / steps), rel=1e-9)
    assert np.ptp(drop) < 1e-9
    for held in ({"fixed": WALL}, {"ground": {"enabled": True}}, {"gravity": [0.0, 0.0, 0.0]}):
        said = []
        Simulator(tree_l1, dict(held, mode="finest")).warm_up(log=said.append)
        assert not any("falls freely" in m for m in said), (held, said)


_NO_COMPILE_AFTER_WARM_UP = r"""
import sys
import numpy as np
from numba.core.registry import CPUDispatcher
from tet_adaptive_ros.build import build_tree
from tet_adaptive_ros.scene import scene_from_dict
from tet_adaptive_ros.sim import Simulator, front, implicit, kernels, offsets

def loaded():
    return {(m.__name__, k): len(d.signatures) for m in (front, kernels, offsets, implicit)
            for k, d in vars(m).items() if isinstance(d, CPUDispatcher)}

cfg = scene_from_dict({"body": {"kind": "box", "size": [0.4, 0.1, 0.1], "cells": [8, 2, 2]}, "levels": 1,
                       "stiffness": {"kind": "constant", "youngs": 1e5, "poisson": 0.3}})
tree = build_tree(cfg, progress=False)[0]
sim = Simulator(tree, {"mode": "adaptive", "fixed": [{"box": {"min": [-1, -1, -1], "max": [1e-6, 1, 1]}}],
                       "handles": [{"name": "tip", "box": {"min": [0.39, -1, -1], "max": [1, 1, 1]}}]})
assert set(sim.model.tree.tet_level[sim.front_tets].tolist()) == {0}, "starts at its coarsest level"
said_cold = kernels.cache_is_warm() is False
sim.warm_up()
compiled = sorted(k for m in (front, kernels, offsets, implicit) for k, d in vars(m).items()
                  if isinstance(d, CPUDispatcher) and sum(d.stats.cache_misses.values()))
# what warm_up's log says must be what happens: cold exactly when something compiles
assert said_cold == bool(compiled), (said_cold, compiled)
before = loaded()
refined = coarsened = 0
for k in range(60):
    sim.set_handle_force("tip", force=[0.0, 0.0, -3.0 if k < 30 else 0.0])
    st = sim.step(1 / 60)
    refined += st.refinements
    coarsened += st.coarsenings
after = loaded()
grew = sorted(k for k in after if after[k] > before.get(k, 0))
print(refined, coarsened, grew)
"""


def test_no_kernel_compiles_in_a_frame_after_warm_up():
    """A body that starts at its coarsest level loads every switching kernel in warm_up, not in its first refinement.

    In a fresh process (a dispatcher's loaded signatures are per process): after warm_up, frames that
    refine and coarsen add no compiled or loaded kernel version, so none can stall a running frame;
    and ``kernels.cache_is_warm()`` said cold exactly when warm_up compiled something.
    """
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", _NO_COMPILE_AFTER_WARM_UP], capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stderr
    refined, coarsened, grew = out.stdout.strip().splitlines()[-1].split(" ", 2)
    assert int(refined) > 0 and int(coarsened) > 0
    assert grew == "[]"


def _updates_per_second(dt_fine, rate):
    return float((2.0 ** -rate.astype(float)).sum() / dt_fine)


def test_rate_classes_put_the_bulk_at_its_own_step():
    """A few stiff tets at a third of the bulk's step: the bulk takes all of its own, they the rest."""
    dt = np.concatenate([np.full(10, 1.0), np.full(1000, 3.09)])
    dt_fine, rate = rate_classes(dt, max_ratio=8)
    assert dt_fine == pytest.approx(3.09 / 4)  # the bulk steps 4 fine substeps, exactly its bound
    assert np.all(rate[:10] == 0) and np.all(rate[10:] == 2)
    # quantised from the stiffest tet the bulk would step 2 x 1.0, two thirds of its own bound
    assert _updates_per_second(dt_fine, rate) < 0.7 * (10 + 1000 / 2)
    # one step everywhere: nothing to gain, the stiffest tet's own step
    dt_fine, rate = rate_classes(np.full(50, 0.3), max_ratio=8)
    assert dt_fine == pytest.approx(0.3, rel=1e-8) and np.all(rate == 0)
    # exact powers of two stay exact (a level-0 tet's 4x the leaves' step)
    dt_fine, rate = rate_classes(np.array([1.0, 2.0, 4.0, 4.0]), max_ratio=8)
    assert dt_fine == pytest.approx(1.0, rel=1e-8) and rate.tolist() == [0, 1, 2, 2]
    # no multi-rate beyond the cap: 1 and 100 with a ratio cap of 4
    dt_fine, rate = rate_classes(np.array([1.0, 100.0]), max_ratio=4)
    assert dt_fine == pytest.approx(1.0, rel=1e-8) and rate.tolist() == [0, 2]


def _rate_classes_numpy(dt, max_ratio):
    """Compute rate_classes in numpy (its earlier form): the reference for the kernel."""
    cap = int(round(np.log2(max_ratio)))
    dt_min = float(dt.min())
    ratio = dt / dt_min * (1.0 + 1e-9)
    below = np.floor(np.log2(ratio)).astype(np.int64)
    fold = np.ldexp(ratio, -below)
    weight = np.ldexp(1.0, -np.minimum(below, cap))
    gain = np.where(below < cap, 0.5 * weight, 0.0)
    order = np.argsort(-fold, kind="stable")
    s = np.concatenate([[1.0], fold[order] / 2.0])
    cost = (weight.sum() - np.concatenate([[0.0], np.cumsum(gain[order])])) / s
    cost[1:][s[1:] <= 0.5 * (1.0 + 1e-6)] = np.inf
    best = int(np.argmin(cost))
    if cost[best] >= cost[0] * (1.0 - 1e-6):
        best = 0
    lifted = fold >= 2.0 * s[best] if best else np.zeros(len(dt), dtype=bool)
    return dt_min * s[best] / (1.0 + 1e-9), np.clip(below + lifted, 0, cap)


@given(st_np.arrays(np.float64, st_hyp.integers(1, 300), elements=st_hyp.sampled_from(
    [1e-4, 1.5e-4, 2e-4, 2.5e-4, 3.1e-4, 4e-4, 8e-4, 1.2e-3, 3e-3])), st_hyp.sampled_from([1, 2, 8, 64]))
@settings(max_examples=200, deadline=None)
def test_rate_classes_kernel_gives_the_numpy_answer(dt, max_ratio):
    """The kernel's classes and fine step are the numpy form's, bit for bit, on fronts with many tied steps."""
    dt = dt * (1.0 + 1e-3 * (np.arange(len(dt)) % 3))  # ties and near ties, as a front of congruent tets has
    got, want = rate_classes(dt, max_ratio), _rate_classes_numpy(dt, max_ratio)
    assert got[0] == want[0] and np.array_equal(got[1], want[1])


@given(st_np.arrays(np.float64, st_hyp.integers(1, 60), elements=st_hyp.floats(1e-6, 1e-2)),
       st_hyp.sampled_from([1, 2, 8, 64]))
@settings(max_examples=200, deadline=None)
def test_rate_classes_are_stable_and_never_dearer(dt, max_ratio):
    """Every tet steps within its bound, no class above the cap, and no fine step in [dt_min/2, dt_min] is cheaper."""
    dt_fine, rate = rate_classes(dt, max_ratio)
    assert np.all(2.0 ** rate * dt_fine <= dt * (1 + 1e-9)) and rate.min() == 0
    assert rate.max() <= np.log2(max_ratio)
    cost = _updates_per_second(dt_fine, rate)
    cap = int(round(np.log2(max_ratio)))
    for s in np.linspace(0.5 + 1e-6, 1.0, 200):  # a brute-force scan of the fine step
        r = np.clip(np.floor(np.log2(dt / (s * dt.min()) * (1 + 1e-9))), 0, cap)
        assert cost <= _updates_per_second(s * dt.min(), r) * (1 + 1e-6)
