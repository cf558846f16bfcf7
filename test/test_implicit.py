"""The implicit integrator (sim/implicit.py): tangent, solver, statics, conservation, guard, scene key, CLI."""

import json
import subprocess

import numpy as np
import pytest
from test_sim import WALL, _kick, _mixed_front, box_tree

from tet_adaptive_ros.errors import InputError
from tet_adaptive_ros.sim import SimConfig, Simulator, sim_config_from_dict
from tet_adaptive_ros.sim import implicit as imp
from tet_adaptive_ros.sim.config import validate_sim_update


@pytest.fixture(scope="module")
def tree_l1():
    return box_tree()


def _implicit(tree, **sim):
    integ = {"type": "implicit"}
    integ.update(sim.pop("integrator", {}))
    return Simulator(tree, {"integrator": integ, **sim})


class _Front:
    """The implicit kernels' inputs for one simulator's front, with plain-numpy entry points."""

    def __init__(self, sim, C_table=None, iso=None):
        lay, m = sim.layout, sim.model
        self.lay, self.sim = lay, sim
        self.C = m.C_table if C_table is None else C_table
        self.Ciso = m.C_lame
        self.iso = m.C_isotropic if iso is None else iso
        self.n = len(lay.active)
        self.nF = len(lay.front_tets)
        self.B, self.vol = imp.front_arrays(m, lay)
        self.fbuf = np.zeros((imp.N_CHUNKS, self.n, 3))
        self.vlo, self.vhi = imp.chunk_ranges(lay.local_tets, self.n, imp.N_CHUNKS)
        self.Fs = np.zeros((self.nF, 9))
        self.Sg = np.zeros((self.nF, 6))
        self.strain = np.zeros((self.nF, 6))

    def forces(self, x, v, beta=0.0, spd=False):
        out = np.zeros((self.n, 3))
        lay = self.lay
        imp.reduced_forces(lay.local_tets, lay.tet_mat, self.B, self.vol, self.C,
                           self.Ciso, self.iso, beta, x, v, lay.hang, lay.hang_a, lay.hang_b, self.fbuf, self.vlo,
                           self.vhi, self.Fs, self.Sg, self.strain, out, 1, spd)
        return out

    def tangent(self, p, a_geo, a_mat):
        out = np.zeros((self.n, 3))
        lay = self.lay
        imp.reduced_tangent(lay.local_tets, lay.tet_mat, self.B, self.vol, self.C,
                            self.Ciso, self.iso, self.Fs, self.Sg, p.copy(), a_geo, a_mat, lay.hang, lay.hang_a,
                            lay.hang_b, self.fbuf, self.vlo, self.vhi, out, 1)
        return out

    def diagonal(self, a_geo, a_mat):
        out = np.zeros((self.n, 3))
        lay = self.lay
        imp.reduced_diagonal(lay.local_tets, lay.tet_mat, self.B, self.vol, self.C,
                             self.Ciso, self.iso, self.Fs, self.Sg, a_geo, a_mat, lay.hang, lay.hang_a, lay.hang_b,
                             self.fbuf, self.vlo, self.vhi, out, 1)
        return out

    def prolong(self, q):
        q = q.copy()
        imp._prolong(q, self.lay.hang, self.lay.hang_a, self.lay.hang_b)
        return q


def _deformed(front, rng, scale=0.03):
    """Return a random deformation (hanging vertices on their edges) of the front's rest state."""
    x = front.sim.front_positions + rng.normal(scale=scale * 0.05, size=front.sim.front_positions.shape)
    return front.prolong(x)


def _spd_anisotropic(rng, M):
    """(M, 6, 6) random SPD elasticity matrices (not isotropic): the general 6x6 path."""
    A = rng.normal(size=(M, 6, 6))
    return 1e6 * (np.einsum("mij,mkj->mik", A, A) + 6 * np.eye(6))


@pytest.mark.parametrize("material", ["isotropic", "anisotropic"])
def test_tangent_equals_finite_difference_of_the_force_on_a_mixed_front(tree_l1, material):
    """Assembled (hanging vertices eliminated) and per tet: K p = -(f(x + e p) - f(x - e p)) / 2e."""
    sim = _implicit(tree_l1, mode="level", fixed=WALL)
    sim.set_front(_mixed_front(tree_l1))
    assert len(sim.layout.hang) > 0
    rng = np.random.default_rng(3)
    kw = {}
    if material == "anisotropic":
        C = _spd_anisotropic(rng, len(sim.model.C_table))
        kw = {"C_table": C, "iso": np.zeros(len(C), dtype=bool)}
    front = _Front(sim, **kw)
    x = _deformed(front, rng)
    v = np.zeros_like(x)
    is_hang = np.zeros(front.n, dtype=bool)
    is_hang[sim.layout.hang] = True
    for trial in range(3):
        p = front.prolong(rng.normal(size=x.shape))
        eps = 1e-6
        fd = -(front.forces(x + eps * p, v) - front.forces(x - eps * p, v)) / (2 * eps)
        front.forces(x, v)
        kp = front.tangent(p, 1.0, 1.0)
        assert np.abs(kp[is_hang]).max() == 0.0  # eliminated: handed to the edge ends
        assert np.abs(kp - fd).max() < 1e-6 * np.abs(fd).max(), np.abs(kp - fd).max() / np.abs(fd).max()
    # per tet: a direction on the nodes of one tet only (none hanging) against its own forces
    lay = sim.layout
    t = int(np.flatnonzero(~is_hang[lay.local_tets].any(axis=1))[0])
    p = np.zeros_like(x)
    p[lay.local_tets[t]] = rng.normal(size=(4, 3))
    one = _Front(sim, **kw)
    one.lay = type(lay)(**{**lay.__dict__, "local_tets": lay.local_tets[t:t + 1], "tet_mat": lay.tet_mat[t:t + 1],
                           "hang": lay.hang[:0], "hang_a": lay.hang_a[:0], "hang_b": lay.hang_b[:0]})
    one.nF = 1
    one.Fs, one.Sg, one.strain = np.zeros((1, 9)), np.zeros((1, 6)), np.zeros((1, 6))
    one.vlo, one.vhi = imp.chunk_ranges(one.lay.local_tets, one.n, imp.N_CHUNKS)
    one.B, one.vol = one.B[t:t + 1], one.vol[t:t + 1]
    fd = -(one.forces(x + 1e-6 * p, v) - one.forces(x - 1e-6 * p, v)) / 2e-6
    one.forces(x, v)
    kp = one.tangent(p, 1.0, 1.0)
    assert np.abs(kp - fd).max() < 1e-6 * np.abs(fd).max()
    # the diagonal is the tangent's: e_i.K e_i for each of the tet's 12 entries
    diag = one.diagonal(1.0, 1.0)
    for node in lay.local_tets[t]:
        for d in range(3):
            e = np.zeros_like(x)
            e[node, d] = 1.0
            assert one.tangent(e, 1.0, 1.0)[node, d] == pytest.approx(diag[node, d], rel=1e-10)


def test_damping_tangent_equals_finite_difference_in_velocity(tree_l1):
    """The Kelvin-Voigt term of J: -(df/dv) p = beta F C sym(F^T dF_p)."""
    sim = _implicit(tree_l1, mode="level", fixed=WALL)
    sim.set_front(_mixed_front(tree_l1))
    front = _Front(sim)
    rng = np.random.default_rng(5)
    x = _deformed(front, rng)
    v = front.prolong(rng.normal(scale=0.1, size=x.shape))
    p = front.prolong(rng.normal(size=x.shape))
    beta = 2e-3
    fd = -(front.forces(x, v + 1e-4 * p, beta) - front.forces(x, v - 1e-4 * p, beta)) / 2e-4
    front.forces(x, v, beta)
    kp = front.tangent(p, 0.0, beta)
    assert np.abs(kp - fd).max() < 1e-8 * np.abs(fd).max()


def test_spd_shift_keeps_the_operator_positive_and_is_exact_without_compression(tree_l1):
    sim = _implicit(tree_l1, mode="level", fixed=WALL)
    sim.set_front(_mixed_front(tree_l1))
    front = _Front(sim)
    rng = np.random.default_rng(7)
    free = sim.layout.free
    # a strongly compressed state: the exact geometric stiffness is indefinite there
    x = front.prolong(sim.front_positions * 0.6 + rng.normal(scale=2e-3, size=sim.front_positions.shape))
    front.forces(x, np.zeros_like(x), spd=False)
    exact_min = min(np.sum(p * front.tangent(p, 1.0, 0.0)) for p in
                    (front.prolong(np.where(free[:, None], rng.normal(size=x.shape), 0.0)) for _ in range(20)))
    assert exact_min < 0  # the geometric term alone goes negative under compression
    front.forces(x, np.zeros_like(x), spd=True)
    for _ in range(20):
        p = front.prolong(np.where(free[:, None], rng.normal(size=x.shape), 0.0))
        assert np.sum(p * front.tangent(p, 1.0, 0.0)) >= 0.0
        assert np.sum(p * front.tangent(p, 1.0, 1.0)) > 0.0
    assert np.all(front.diagonal(1.0, 1.0)[free] > 0)
    # uniform stretch: S is positive, no shift, the SPD tangent is the exact one
    x = front.prolong(sim.front_positions * np.array([1.02, 1.01, 1.03]))
    front.forces(x, np.zeros_like(x), spd=False)
    p = front.prolong(rng.normal(size=x.shape))
    exact = front.tangent(p, 1.0, 1.0)
    front.forces(x, np.zeros_like(x), spd=True)
    assert np.array_equal(front.tangent(p, 1.0, 1.0), exact)


def test_cg_reaches_its_tolerance_on_the_newton_system(tree_l1):
    """One step, one Newton iteration: the solved dv meets ||J dv + R|| <= cg_tolerance ||R||."""
    for tol in (1e-3, 1e-8):
        sim = _implicit(tree_l1, mode="level", fixed=WALL, damping={"kelvin_voigt": 1e-3, "mass": 2.0},
                        integrator={"cg_tolerance": tol, "cg_max_iterations": 5000})
        sim.set_front(_mixed_front(tree_l1))
        _kick(sim)
        front = _Front(sim)
        cfg, lay = sim.config, sim.layout
        x0, v0 = sim.front_positions.copy(), sim.front_velocities.copy()
        h = 1 / 60
        sim.step(h)
        assert sim.implicit_stats[imp.STAT_CG_UNCONVERGED] == 0 and sim.implicit_stats[imp.STAT_CG_BREAKDOWN] == 0
        dv = sim.implicit_warm_start
        fint = front.forces(x0 + h * v0, v0, cfg.kelvin_voigt, spd=True)
        mass, free, c = lay.mass[:, None], lay.free[:, None], cfg.mass_damping
        R = np.where(free, -h * (fint + mass * cfg.gravity) + h * c * mass * v0, 0.0)
        J = mass * (1 + h * c) * dv + h * front.tangent(dv, h, h + cfg.kelvin_voigt)
        res = np.where(free, J + R, 0.0)
        rel = np.linalg.norm(res) / np.linalg.norm(R)
        assert rel <= tol, (tol, rel)
        assert rel > tol * 1e-3 or tol == 1e-8  # it stopped at the tolerance, not far below it


@pytest.mark.slow
def test_implicit_cantilever_settles_to_the_explicit_sag():
    """Static equilibrium: the settled implicit sag matches the settled explicit sag (same discrete statics)."""
    tree = box_tree(youngs=2e7)
    tip = tree.rest_positions[:, 0] > 0.4 - 1e-9
    common = {"mode": "finest", "fixed": WALL, "damping": {"mass": 150.0}}
    ex = Simulator(tree, common)
    for _ in range(40):
        ex.step(1 / 40)
    sag_ex = (ex.vertex_positions() - tree.rest_positions)[tip, 2].mean()
    im = Simulator(tree, {**common, "integrator": "implicit"})  # the defaults: one Newton iteration, CG 1e-3
    for _ in range(40):
        im.step(1 / 40)
    sag_im = (im.vertex_positions() - tree.rest_positions)[tip, 2].mean()
    assert sag_ex < 0
    # both reach the same discrete static equilibrium (measured: 1.3e-8 relative, what the
    # explicit kernel's float32 force pass holds forces to; 3e-12 when it computed in float64;
    # scikit-fem's independent linear solve of the same mesh, test_sim, is 1e-4 away)
    assert abs(sag_im - sag_ex) < 1e-6 * abs(sag_ex), (sag_im, sag_ex)
    assert np.abs(im.vertex_velocities()).max() < 1e-3 * abs(sag_ex)


@pytest.mark.slow
def test_free_vibration_energy_never_increases(tree_l1):
    """Backward Euler dissipates: with no damping at all the energy still only falls."""
    sim = _implicit(tree_l1, mode="finest", gravity=[0, 0, 0], damping={"kelvin_voigt": 0.0},
                    integrator={"steps_per_frame": 2, "newton_iterations": 4, "newton_tolerance": 1e-9,
                                "cg_tolerance": 1e-10, "cg_max_iterations": 5000})
    _kick(sim, seed=1)
    e = [sim.energy()["total"]]
    for _ in range(30):
        sim.step(1 / 100)
        e.append(sim.energy()["total"])
    e = np.array(e)
    assert np.all(np.diff(e) <= 1e-9 * e[0]), np.diff(e).max() / e[0]
    assert e[-1] < 0.9 * e[0]  # and it does dissipate (numerically)


def _tip_series(tree, frames, frame_dt, **sim):
    s = Simulator(tree, sim)
    tip = tree.rest_positions[:, 0] > 0.4 - 1e-9
    out = []
    for _ in range(frames):
        s.step(frame_dt)
        out.append((s.vertex_positions() - tree.rest_positions)[tip, 2].mean())
    return np.array(out)


def test_converges_to_the_explicit_trajectory_at_first_order():
    """Tip sag of a swinging cantilever: the error against a fine explicit run halves as the step halves.

    The reference is explicit at a tenth of the default CFL fraction (its own error, ~1e-4 of the
    sag here, is well below the implicit runs' errors).
    """
    tree = box_tree(cells=(4, 1, 1), levels=1, youngs=1e6)
    common = {"mode": "level", "level": 0, "fixed": WALL}
    ref = _tip_series(tree, 12, 1 / 60, **common, cfl=0.05, multirate=False)
    errs = []
    for k in (8, 16, 32, 64):
        z = _tip_series(tree, 12, 1 / 60, **common, integrator={
            "type": "implicit", "steps_per_frame": k, "newton_iterations": 4, "newton_tolerance": 1e-10,
            "cg_tolerance": 1e-10, "cg_max_iterations": 5000})
        errs.append(np.abs(z - ref).max() / np.abs(ref).max())
    errs = np.array(errs)
    order = np.log2(errs[:-1] / errs[1:])
    # first order once asymptotic (2 steps per frame: 25 %, 4: 16 %, 8: 9 % of the sag)
    assert np.all(order > 0.8) and np.all(order < 1.2) and order[-1] > 0.9, (errs, order)
    assert errs[-1] < 0.02, errs


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")  # NaN strains, on purpose
def test_guard_retries_with_more_steps_then_resets():
    """Strain over the limit: the frame is retried max_retries times, then the last good state is kept at rest."""
    tree = box_tree(youngs=1e5)
    cfg = {"mode": "adaptive", "fixed": WALL, "guard": {"strain_limit": 0.05, "max_retries": 2},
           "handles": [{"name": "tip", "shape": "sphere", "center": [0.4, 0.05, 0.05], "radius": 0.03}]}
    sim = _implicit(tree, **cfg)
    sim.step(1 / 30)  # gravity alone: within the limit
    assert sim.last_stats.guard_events == 0
    before = sim.vertex_positions()
    sim.set_handle_force("tip", force=[0, 0, -200.0])
    refined = sim.totals["refinements"]
    st = sim.step(1 / 30)
    assert (st.guard_events, st.guard_resets) == (3, 1)
    assert sim.totals["refinements"] > refined  # the retries refined the over-strained tets
    assert np.all(np.isfinite(sim.vertex_positions())) and np.all(sim.vertex_velocities() == 0.0)
    assert np.allclose(sim.vertex_positions(), before, atol=1e-12)
    assert not np.isnan(sim.energy()["total"])
    # NaN from a non-finite state is caught the same way
    sim = _implicit(tree, **cfg)
    sim.front_positions[sim.layout.free.nonzero()[0][0]] = np.nan
    st = sim.step(1 / 30)
    assert st.guard_events > 0 and st.guard_resets == 1


def test_adaptive_snapshot_restore_and_handles_with_implicit(tree_l1):
    cfg = {"mode": "adaptive", "fixed": WALL, "switching": {"T3": 0.05},
           "handles": [{"name": "tip", "shape": "sphere", "center": [0.4, 0.05, 0.05], "radius": 0.03}]}
    sim = _implicit(tree_l1, **cfg)
    sim.set_handle_force("tip", force=[0, 0, -5.0])
    for _ in range(5):
        sim.step(1 / 60)
    snap = sim.snapshot()
    a = [sim.step(1 / 60) for _ in range(10)]
    xa = sim.vertex_positions()
    sim.restore(snap)
    b = [sim.step(1 / 60) for _ in range(10)]
    assert np.array_equal(sim.vertex_positions(), xa)  # bitwise: the warm start is part of the snapshot
    assert [s.front_tets for s in a] == [s.front_tets for s in b]
    assert sum(s.refinements for s in a) > 0  # the front did switch under the implicit steps
    for s in a:
        assert s.substeps == 1 and len(s.tets_per_rate) == 1 and s.tet_updates > 3 * s.tets_per_rate[0]
    tip = sim.handle_vertices("tip")
    assert (sim.vertex_positions() - tree_l1.rest_positions)[tip, 2].mean() < 0
    sim.reset()
    assert np.allclose(sim.vertex_positions(), tree_l1.rest_positions, rtol=0, atol=1e-15)
    assert not sim.implicit_warm_start.any()
    # switching the integrator at run time rebuilds the rate classes
    sim.config = validate_sim_update(sim.config, {"integrator": "explicit"})
    sim.set_handle_force("tip", force=[0, 0, -5.0])
    sim.step(1 / 60)
    sim.step(1 / 60)
    ref = Simulator(tree_l1, cfg)
    ref.set_handle_force("tip", force=[0, 0, -5.0])
    ref.step(1 / 60)
    st = ref.step(1 / 60)
    assert st.substeps > 1 and len(st.tets_per_rate) > 1  # the refined front has two rate classes
    assert np.array_equal(sim.vertex_positions(), ref.vertex_positions())


def test_ground_contact_is_projected(tree_l1):
    sim = _implicit(tree_l1, mode="level", level=1, ground={"z": 0.0, "friction": 0.5},
                    integrator={"steps_per_frame": 2})
    for _ in range(30):
        sim.step(1 / 60)
    z = sim.vertex_positions()[:, 2]
    assert z.min() >= -1e-12
    assert abs(sim.momentum()[2]) < 0.05 * sim.layout.mass.sum() * 9.81 * 0.5


def _resting_block():
    """Return a soft 0.2 x 0.05 x 0.05 m block (E 1e5 Pa) and its scene: on the ground at z = 0, level 1 pinned."""
    from tet_adaptive_ros.build import build_tree
    from tet_adaptive_ros.scene import scene_from_dict
    tree, _ = build_tree(scene_from_dict({"body": {"kind": "box", "size": [0.2, 0.05, 0.05], "cells": [4, 1, 1]},
                                          "levels": 1, "stiffness": {"kind": "constant", "youngs": 1e5,
                                                                     "poisson": 0.3}}), progress=False)
    return tree, {"ground": {"z": 0.0, "friction": 0.5}, "damping": {"mass": 5.0}, "mode": "level", "level": 1}


def test_a_block_on_the_ground_rests_at_the_explicit_height_whatever_the_step():
    """Contact projected after the solve let the block's upper vertices fall g h^2 a step: it rested squashed.

    At one step a frame it stood 42.6 mm of 50 with a peak strain of 0.31 (explicit: 49.91 mm,
    0.0035), at four 49.50 mm: the rest state depended on the step.
    """
    tree, cfg = _resting_block()
    explicit = Simulator(tree, cfg)
    for _ in range(120):
        explicit.step(1 / 60)
    top = explicit.vertex_positions()[:, 2].max()
    assert 0.0499 < top < 0.05
    for steps in (1, 4):
        sim = Simulator(tree, {**cfg, "integrator": {"type": "implicit", "steps_per_frame": steps}})
        for _ in range(120):
            st = sim.step(1 / 60)
        x = sim.vertex_positions()
        assert x[:, 2].min() >= -1e-12
        assert abs(x[:, 2].max() - top) < 2e-5, (steps, x[:, 2].max(), top)   # 7 mm off before
        assert st.max_strain < 0.01 and st.guard_events == 0
        assert sim.energy()["kinetic"] < 1e-9


def test_the_ground_lets_go_of_a_lifted_block_and_holds_a_gently_pushed_one():
    """A contact the ground would have to pull is released; friction holds below mu m g, slides above it.

    With the contact projected after the solve, half the push friction bears made the block
    creep 88 mm in 0.5 s at one step a frame (explicit: 0.05 mm).
    """
    tree, cfg = _resting_block()
    cfg = {**cfg, "damping": {"mass": 0.0}}
    weight = float(Simulator(tree, cfg).layout.mass.sum()) * 9.81
    everything = [{"name": "all", "box": {"min": [-1, -1, -1], "max": [1, 1, 1]}}]
    moved = {}
    for name, integ in (("explicit", {}), ("implicit", {"integrator": {"type": "implicit"}}),
                        ("implicit 8", {"integrator": {"type": "implicit", "steps_per_frame": 8}})):
        for case, force in (("lift", [0, 0, 2 * weight]), ("hold", [0.5 * 0.5 * weight, 0, 0]),
                            ("slide", [2 * 0.5 * weight, 0, 0])):
            sim = Simulator(tree, {**cfg, **integ, "handles": everything})
            for _ in range(30):   # settle
                sim.step(1 / 60)
            before = sim.vertex_positions().copy()
            sim.set_handle_force("all", force=force)
            for _ in range(30):
                sim.step(1 / 60)
            moved[(name, case)] = (sim.vertex_positions() - before).mean(axis=0)
    coulomb = 0.5 * (9.81 - 0.5 * 9.81) * 0.5 ** 2   # 0.5 s at the push less friction, from rest
    for name in ("explicit", "implicit", "implicit 8"):
        assert moved[(name, "lift")][2] == pytest.approx(0.5 * 9.81 * 0.25, rel=0.1)   # 0.5 s at g up
        assert abs(moved[(name, "hold")][0]) < 2e-3, (name, moved[(name, "hold")])
        assert moved[(name, "slide")][0] > 0.6 * coulomb
    assert moved[("explicit", "slide")][0] == pytest.approx(coulomb, rel=0.02)
    assert moved[("implicit 8", "slide")][0] == pytest.approx(coulomb, rel=0.02)


def test_scene_key_is_validated():
    assert SimConfig().integrator == "explicit" and sim_config_from_dict({}).integrator == "explicit"
    cfg = sim_config_from_dict({"integrator": "implicit"})
    assert cfg.integrator == "implicit" and cfg.steps_per_frame == 1
    cfg = sim_config_from_dict({"integrator": {"type": "implicit", "steps_per_frame": 4, "cg_tolerance": 1e-6}})
    assert (cfg.steps_per_frame, cfg.cg_tolerance) == (4, 1e-6)
    assert sim_config_from_dict(cfg.to_dict()).to_dict() == cfg.to_dict()
    bad = [({"integrator": "verlet"}, "simulation.integrator.type"),
           ({"integrator": {"type": "implicit", "steps_per_frame": 0}}, "simulation.integrator.steps_per_frame"),
           ({"integrator": {"cg_tolerance": 0.0}}, "simulation.integrator.cg_tolerance"),
           ({"integrator": {"cg_tolerance": "small"}}, "simulation.integrator.cg_tolerance"),
           ({"integrator": {"newton_iterations": 1.5}}, "simulation.integrator.newton_iterations"),
           ({"integrator": {"cg_max_iterations": -1}}, "simulation.integrator.cg_max_iterations"),
           ({"integrator": {"substeps": 3}}, "simulation.integrator.substeps")]
    for block, where in bad:
        with pytest.raises(InputError, match=where.replace(".", r"\.")):
            sim_config_from_dict(block)
    with pytest.raises(InputError, match="simulation.integrator"):
        SimConfig().integrator = "rk4"


def test_cli_runs_a_scene_with_the_implicit_integrator(tet_adaptive_exe, tmp_path):
    scene = tmp_path / "implicit.yaml"
    scene.write_text("body: {kind: box, size: [0.2, 0.05, 0.05], cells: [4, 1, 1]}\nlevels: 1\n"
                     "simulation:\n  gravity: [0, 0, -9.81]\n"
                     "  integrator: {type: implicit, steps_per_frame: 2}\n"
                     "  fixed: [{box: {min: [-1, -1, -1], max: [1.0e-6, 1, 1]}}]\n")
    out = tmp_path / "run.json"
    proc = subprocess.run([tet_adaptive_exe, "run", str(scene), "--duration", "0.5", "--no-progress",
                           "--json", str(out)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    frames = json.loads(out.read_text())["frames"]
    assert all(f["substeps"] == 2 for f in frames)
    assert frames[-1]["max_strain"] > 0
    bad = tmp_path / "bad.yaml"
    bad.write_text(scene.read_text().replace("steps_per_frame: 2", "steps_per_frame: -2"))
    proc = subprocess.run([tet_adaptive_exe, "run", str(bad), "--duration", "0.1"], capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode != 0 and "simulation.integrator.steps_per_frame" in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr


def test_recorded_snapshot_keeps_the_warm_start(tree_l1):
    """A snapshot through record/state.py's bytes restores the CG warm start: replays stay bitwise."""
    from tet_adaptive_ros.record.state import snapshot_from_bytes, snapshot_to_bytes

    sim = _implicit(tree_l1, mode="level", fixed=WALL)
    sim.set_front(_mixed_front(tree_l1))
    for _ in range(3):
        sim.step(1 / 60)
    assert sim.implicit_warm_start.any()
    data = snapshot_to_bytes(sim.snapshot())
    sim.step(1 / 60)
    x = sim.vertex_positions()
    sim.restore(snapshot_from_bytes(data))
    sim.step(1 / 60)
    assert np.array_equal(sim.vertex_positions(), x)


def test_warm_up_says_when_the_implicit_kernels_will_compile(tree_l1, monkeypatch):
    sim = _implicit(tree_l1, mode="level", fixed=WALL)
    sim.step(1 / 60)
    assert imp.cache_is_warm() is True
    said = []
    monkeypatch.setattr(imp, "cache_is_warm", lambda: False)
    sim.warm_up(log=said.append)
    assert len(said) == 1 and "compiling" in said[0]
    explicit = Simulator(tree_l1, {"mode": "level", "fixed": WALL})
    said.clear()
    explicit.warm_up(log=said.append)  # an explicit scene does not wait for the implicit kernels
    assert said == []


def test_bitwise_the_same_on_one_and_two_threads():
    """A front above implicit.PARALLEL_MIN_TETS: the parallel passes sum in the same chunk order."""
    import numba
    if numba.config.NUMBA_NUM_THREADS < 2:
        pytest.skip("numba has one thread here")
    tree = box_tree(cells=(16, 4, 4), levels=1)
    out = []
    for threads in (1, 2):
        sim = _implicit(tree, mode="finest", fixed=WALL)
        assert len(sim.layout.front_tets) >= imp.PARALLEL_MIN_TETS
        sim.set_threads(threads)
        for _ in range(2):
            sim.step(1 / 60)
        out.append(sim.vertex_positions())
    assert np.array_equal(out[0], out[1])
    assert not np.array_equal(out[0], tree.rest_positions)
