"""Quadratic (T10) elements on a pinned level (simulation.element: quadratic, sim/quadratic.py)."""

import dataclasses

import numpy as np
import pytest

from tet_adaptive_ros.analysis.static import quadratic_level, static_solve
from tet_adaptive_ros.errors import InputError
from tet_adaptive_ros.sim import Simulator, quadratic, sim_config_from_dict
from tet_adaptive_ros.sim.front import front_index, front_owner
from test_static import LENGTH, bar_tree

WALL = [{"box": {"min": [-1, -1, -1], "max": [1e-9, 1, 1]}}]
PINNED = {"mode": "level", "level": 0, "element": "quadratic"}


@pytest.fixture(scope="module")
def cantilever():
    return bar_tree(0.3)


def test_settles_to_the_static_t10_solution(cantilever):
    """Heavily damped under gravity, the pinned T10 level settles where the independent static T10 solve puts it."""
    g = np.array([0.0, 0.0, -9.81])
    sim = Simulator(cantilever, sim_config_from_dict(dict(PINNED, gravity=g.tolist(), damping={"mass": 60.0},
                                                          fixed=WALL)))
    for _ in range(120):
        st = sim.step(1.0 / 60.0)
    assert st.tets_per_level == [24, 0, 0] and st.front_tets == 24 and st.guard_events == 0
    u = sim.vertex_positions() - cantilever.rest_positions
    K, mass, nodes, _ = quadratic_level(cantilever, 0, "gauss4")
    ref = static_solve(K, mass[:, None] * g, cantilever.rest_positions[:, 0] <= 1e-9)
    tip = np.isclose(cantilever.rest_positions[:, 0], LENGTH) & (mass > 0)
    # the simulator is geometrically nonlinear (a 9 mm sag on 0.2 m): within 0.5 % of the linear solve
    assert u[tip, 2].mean() == pytest.approx(ref[tip, 2].mean(), rel=5e-3)
    used = np.unique(nodes)
    assert np.abs(u[used] - ref[used]).max() < 0.03 * abs(ref[tip, 2].mean())
    # and sags more than the linear tets on the same vertices (level 1), which lock
    linear = Simulator(cantilever, sim_config_from_dict({"mode": "level", "level": 1, "gravity": g.tolist(),
                                                         "damping": {"mass": 60.0}, "fixed": WALL}))
    for _ in range(120):
        linear.step(1.0 / 60.0)
    assert (linear.vertex_positions() - cantilever.rest_positions)[tip, 2].mean() > 1.1 * u[tip, 2].mean()


def test_keeps_momentum_and_energy_undamped(cantilever):
    """Free, undamped, no gravity: momentum exact under a random velocity field, energy kept in a bending swing."""
    free = dict(PINNED, gravity=[0.0, 0.0, 0.0], damping={"kelvin_voigt": 0.0, "mass": 0.0})
    sim = Simulator(cantilever, sim_config_from_dict(free))
    rng = np.random.default_rng(1)
    sim.set_state(velocities=0.05 * rng.standard_normal(cantilever.rest_positions.shape))
    p0 = sim.momentum()
    for _ in range(30):
        sim.step(1.0 / 60.0)
    np.testing.assert_allclose(sim.momentum(), p0, atol=1e-12 * np.abs(p0).max() + 1e-15)
    # a smooth swing (the energy of rough fields wobbles by (omega dt)^2 at the step bound, bounded)
    sim = Simulator(cantilever, sim_config_from_dict(free))
    X = cantilever.rest_positions
    sim.set_state(velocities=np.stack([0 * X[:, 0], 0 * X[:, 0], 0.05 * np.sin(np.pi * X[:, 0] / LENGTH)], axis=1))
    e0 = sim.energy()["total"]
    energies = []
    for _ in range(60):
        sim.step(1.0 / 60.0)
        energies.append(sim.energy()["total"])
    assert max(abs(e - e0) for e in energies) < 0.01 * e0
    assert sim.energy()["elastic"] > 0.0


def test_outputs_read_the_children(cantilever):
    """Render, vertex positions and per-tet strains come from the children layout the elements move."""
    sim = Simulator(cantilever, sim_config_from_dict(dict(PINNED, fixed=WALL)))
    np.testing.assert_allclose(sim.render_positions(), cantilever.render_positions, atol=1e-12)
    for _ in range(10):
        sim.step(1.0 / 60.0)
    assert np.isfinite(sim.vertex_positions()).all()
    fields = sim.render_fields()
    assert fields["strain"].max() > 0.0 and np.all(fields["level"] == 1)


@pytest.mark.parametrize("simulation, match", [
    ({"mode": "finest", "element": "quadratic"}, "element: quadratic elements need mode: level or adaptive"),
    ({"element": "quadratic", "switching": {"indicator": "residual"}}, "indicator residual is for linear tets"),
    ({"element": "quadratic", "switching": {"stress_offset": True}}, "stress offsets are taken for linear"),
    ({"mode": "level", "element": "quadratic", "integrator": "implicit"}, "explicit integrator"),
])
def test_refuses_what_it_does_not_do(simulation, match):
    with pytest.raises(InputError, match=match):
        sim_config_from_dict(simulation)


def test_refuses_the_finest_level_and_leaves_as_elements(cantilever):
    with pytest.raises(InputError, match="no finer vertices"):
        Simulator(cantilever, sim_config_from_dict(dict(PINNED, level=2)))
    sim = Simulator(cantilever, sim_config_from_dict(PINNED))
    with pytest.raises(InputError, match="the leaves have none"):
        sim.set_front(np.arange(cantilever.level_offsets[2], cantilever.level_offsets[3]))
    with pytest.raises(InputError, match="exactly once"):
        sim.set_front(sim.quadratic_elements.element_tets[:-1])


def mixed_front(tree):
    """Elements of levels 0 and 1: the first two level-0 tets refined (their children are elements)."""
    level0 = np.arange(tree.level_offsets[0], tree.level_offsets[1])
    return np.sort(np.concatenate([level0[2:], tree.tet_children[level0[:2]].ravel()]))


def quadratic_field(X):
    """Return positions (k, 3) of rest points X (k, 3) [m] under a smooth quadratic displacement field."""
    x, y, z = X[:, 0], X[:, 1], X[:, 2]
    return X + np.stack([0.3 * x * z + 0.1 * y * y, -0.2 * x * x + 0.4 * y * z, 0.5 * x * x - 0.3 * z * y + 0.01],
                        axis=1)


def test_a_mixed_front_holds_a_quadratic_field_without_gaps(cantilever):
    """Hanging vertices sit on the coarse elements' quadratic faces: a quadratic field passes every level change.

    Placed from the coarse side's nodes, each hanging vertex takes the field's exact value (the linear
    layout's edge midpoints would miss it by the field's curvature), the elements' strains agree across
    every face, and a coarsening candidate's children sit on its own field: all three exactly.
    """
    sim = Simulator(cantilever, sim_config_from_dict(dict(PINNED, mode="adaptive")))
    tree = cantilever
    sim.set_front(mixed_front(tree))
    el, lay = sim.quadratic_elements, sim.layout
    assert sorted(np.unique(tree.tet_level[el.element_tets])) == [0, 1] and len(lay.hang) > 0
    exact = quadratic_field(lay.rest)
    x, v = exact.copy(), np.zeros_like(exact)
    x[lay.hang] = 0.0
    nodes, weights = quadratic.hanging_weights(sim.model, lay)
    quadratic.place_hanging(x, v, lay.hang, nodes, weights)
    np.testing.assert_allclose(x[lay.hang], exact[lay.hang], atol=1e-14)
    linear = 0.5 * (exact[lay.hang_a] + exact[lay.hang_b])
    assert np.abs(linear - exact[lay.hang]).max() > 1e-5  # the field is curved there
    index = front_index(sim.model, el.element_tets)
    owner = front_owner(sim.model, el.element_tets)
    assert quadratic.face_jumps(sim.model, el, exact, owner, index.pos_of).max() < 1e-12
    cubic = exact + 5.0 * lay.rest[:, :1] ** 3
    assert quadratic.face_jumps(sim.model, el, cubic, owner, index.pos_of).max() > 1e-3
    pool = quadratic_field(tree.rest_positions)
    refined = tree.level_offsets[0] + np.arange(2)
    assert quadratic.quadratic_bend(sim.model, refined, pool).max() < 1e-14
    pool[:, 0] += 5.0 * tree.rest_positions[:, 0] ** 3
    assert quadratic.quadratic_bend(sim.model, refined, pool).min() > 1e-6


def test_refining_puts_new_vertices_on_the_field_and_keeps_momentum(cantilever):
    """New nodes take the T10 field that held them (no jolt on refining); a mixed front keeps momentum."""
    free = dict(PINNED, gravity=[0.0, 0.0, 0.0], damping={"kelvin_voigt": 0.0, "mass": 0.0})  # pinned: no switch
    sim = Simulator(cantilever, sim_config_from_dict(free))
    pool = quadratic_field(cantilever.rest_positions)
    sim.set_state(positions=pool)
    sim.set_front(mixed_front(cantilever))
    np.testing.assert_allclose(sim.front_positions, pool[sim.layout.active], atol=1e-14)
    rng = np.random.default_rng(5)
    sim.set_state(positions=cantilever.rest_positions,
                  velocities=0.05 * rng.standard_normal(cantilever.rest_positions.shape))
    p0 = sim.momentum()
    for _ in range(20):
        st = sim.step(1.0 / 60.0)
    assert st.hanging > 0 and st.tets_per_level == [22, 16, 0] and st.guard_events == 0
    np.testing.assert_allclose(sim.momentum(), p0, atol=1e-12 * np.abs(p0).max() + 1e-15)


def test_forces_are_minus_the_energy_gradient_at_large_deformation(cantilever):
    """The kernel's forces (corner sums) against finite differences of elastic_energy (full shape gradients)."""
    sim = Simulator(cantilever, sim_config_from_dict(PINNED))
    el, lay = sim.quadratic_elements, sim.layout
    rng = np.random.default_rng(7)
    angle = 0.6
    R = np.array([[np.cos(angle), -np.sin(angle), 0.0], [np.sin(angle), np.cos(angle), 0.0], [0.0, 0.0, 1.0]])
    x = lay.rest @ (R @ np.diag([1.1, 0.95, 1.0])).T + 2e-3 * rng.standard_normal(lay.rest.shape)
    f = quadratic.elastic_forces(el, x, lay.rest)
    h = 1e-7
    for k in rng.choice(len(x), size=6, replace=False):
        for d in range(3):
            xp, xm = x.copy(), x.copy()
            xp[k, d] += h
            xm[k, d] -= h
            grad = (quadratic.elastic_energy(el.nodes, el.grads, el.weights, el.C, xp)
                    - quadratic.elastic_energy(el.nodes, el.grads, el.weights, el.C, xm)) / (2 * h)
            assert f[k, d] == pytest.approx(-grad, rel=1e-5, abs=1e-6 * np.abs(f).max())
    # the isotropic path (vectorized, float32) streams Lame's two constants: the general (scalar) path agrees
    v = 0.1 * rng.standard_normal(x.shape)
    general = dataclasses.replace(el, isotropic=np.zeros(len(el.nodes), dtype=bool))
    np.testing.assert_allclose(quadratic.elastic_forces(general, x, lay.rest, v, beta=1e-3),
                               quadratic.elastic_forces(el, x, lay.rest, v, beta=1e-3),
                               rtol=0, atol=2e-6 * np.abs(f).max())
    assert el.isotropic.all()


def test_blocked_force_pass_matches_the_scalar_loop(cantilever):
    """The vectorized blocks (and their remainders, and a block falling back to the scalar loop) give its forces."""
    sim = Simulator(cantilever, sim_config_from_dict(PINNED))
    sim.set_front(mixed_front(cantilever))
    el, lay = sim.quadratic_elements, sim.layout
    nE = len(el.nodes)
    assert nE > quadratic.QB  # a full block and a remainder
    rng = np.random.default_rng(11)
    x = quadratic_field(lay.rest) + 1e-3 * rng.standard_normal(lay.rest.shape)
    v = 0.1 * rng.standard_normal(x.shape)
    iso = el.isotropic.copy()
    iso[nE - 3] = False  # the last block runs the scalar loop (the general C path)

    def run(lo, hi, beta, blocked):
        buf, strain = np.zeros_like(x), np.full((nE, 6), 7.0)
        head = (lo, hi, el.nodes, el.corner_grads, el.weights, el.C, el.lame, iso, beta, x)
        if blocked:
            scratch = np.zeros(quadratic.QROWS * quadratic.QB, dtype=np.float32)
            peak = quadratic._chunk_forces_blocked(*head, lay.rest, v, buf, strain, 2.0, scratch)
        else:
            peak = quadratic._chunk_forces(*head, v, buf, strain, 2.0)
        return buf, strain, peak

    for lo, hi in ((0, nE), (3, nE - 1), (1, 6)):
        for beta in (0.0, 1e-3):
            ref = run(lo, hi, beta, False)
            got = run(lo, hi, beta, True)
            scale = np.abs(ref[0]).max()
            assert scale > 0
            # float32 arithmetic on float64 displacement differences: float32's rounding of the largest
            np.testing.assert_allclose(got[0], ref[0], rtol=0, atol=2e-6 * scale)
            np.testing.assert_allclose(got[1], ref[1], rtol=0, atol=2e-6 * np.abs(ref[1]).max())
            assert got[2] == pytest.approx(ref[2], rel=1e-6) and ref[2] > 0.01
            # the block holding the anisotropic element runs the scalar loop: its strains are the same bits
            last = lo + (hi - 1 - lo) // quadratic.QB * quadratic.QB
            if last <= nE - 3 < hi:
                np.testing.assert_array_equal(got[1][last:hi], ref[1][last:hi])
    # a NaN position: the peak is inf on both paths (the guard's signal)
    x[el.nodes[4, 7]] = np.nan
    assert run(0, nE, 0.0, True)[2] == np.inf
    assert run(0, nE, 0.0, False)[2] == np.inf


def _mixed_advance(cantilever):
    """Return a mixed front's layout, a call ``run(n_sub, x, v, limit, threads, offsets)`` of advance, its rates."""
    sim = Simulator(cantilever, sim_config_from_dict(dict(PINNED, fixed=WALL)))
    sim.set_front(mixed_front(cantilever))  # with hanging vertices, whose forces pass to their nodes serially
    st = sim.step(1.0 / 60.0)
    el, lay = sim.quadratic_elements, sim.layout
    hang_nodes, hang_w = quadratic.hanging_weights(sim.model, lay)
    assert len(lay.hang) and st.tets_per_rate == [16, 22]
    classes = np.concatenate([[0], np.cumsum(st.tets_per_rate)])  # the elements are ordered by class

    def run(n_sub, x, v, limit, threads, offsets):
        fbuf = np.zeros((8,) + x.shape)
        done, peak = quadratic.advance(n_sub, 1e-5, offsets, el.nodes, el.corner_grads, el.weights, el.C, el.lame,
                                       el.isotropic, 1e-4, x, lay.rest, v, np.zeros_like(x), lay.inv_mass, lay.free,
                                       np.array([0.0, 0.0, -9.81]), 1.0, 0.0, 0.0, False, lay.hang, hang_nodes,
                                       hang_w, fbuf, np.zeros_like(x), np.zeros((len(el.nodes), 6)), limit, threads)
        assert not fbuf.any()  # left zero, whether the call ended or the guard stopped it
        return done, peak

    return lay, run, {"one rate": np.array([0, len(el.nodes)]), "two classes": classes}


@pytest.mark.parametrize("rates", ["one rate", "two classes"])
def test_same_bits_on_one_and_two_threads(cantilever, rates):
    """Fixed element chunks, each with its own buffer, reduced in chunk order: the thread count changes no bit.

    Two threads run the call as one parallel region whose passes are claimed tasks (the force pass
    of the 38 elements split in 8 chunks), one thread the same schedule on the caller.
    """
    lay, run, offsets = _mixed_advance(cantilever)
    rng = np.random.default_rng(3)
    x0 = lay.rest + 1e-3 * rng.standard_normal(lay.rest.shape)
    v0 = 0.01 * rng.standard_normal(lay.rest.shape)
    out = []
    for threads in (1, 2):
        x, v = x0.copy(), v0.copy()
        assert run(20, x, v, 1.0, threads, offsets[rates])[0] == 20
        out.append((x, v))
    assert np.array_equal(out[0][0], out[1][0]) and np.array_equal(out[0][1], out[1][1])


@pytest.mark.parametrize("threads", [1, 2])
def test_the_guard_stops_at_the_substep_that_trips_it(cantilever, threads):
    """A strain over the limit ends the call at that substep: the state is the last good one, its forces unapplied.

    The bar is stretched at a steady rate, so its strain grows every substep: a limit at the
    largest strain of the first 10 substeps trips at the 11th force pass, and the call returns
    the state of a 10-substep call, bit for bit, with its buffers cleared.
    """
    lay, run, offsets = _mixed_advance(cantilever)
    stretch = np.zeros_like(lay.rest)
    stretch[:, 0] = 5.0 * (lay.rest[:, 0] - lay.rest[:, 0].min())  # 5 /s along the bar
    x10, v10 = lay.rest.copy(), stretch.copy()
    done, peak10 = run(10, x10, v10, np.inf, threads, offsets["two classes"])
    assert done == 10 and peak10 > 0
    x, v = lay.rest.copy(), stretch.copy()
    done, peak = run(40, x, v, peak10, threads, offsets["two classes"])
    assert done == 10 and peak > peak10
    assert np.array_equal(x, x10) and np.array_equal(v, v10)


def test_multirate_elements_step_like_one_rate(cantilever):
    """On a mixed front the coarse elements step twice the fine step (rate classes), and sag as with one rate."""
    g = dict(PINNED, gravity=[0.0, 0.0, -9.81], damping={"mass": 30.0}, fixed=WALL)
    runs = {}
    for multirate in (True, False):
        sim = Simulator(cantilever, sim_config_from_dict(dict(g, multirate=multirate)))
        sim.set_front(mixed_front(cantilever))
        for _ in range(40):
            st = sim.step(1.0 / 60.0)
        runs[multirate] = (sim.vertex_positions() - cantilever.rest_positions, st)
    (u_multi, st_multi), (u_one, st_one) = runs[True], runs[False]
    assert st_multi.tets_per_rate == [16, 22] and st_one.tets_per_rate == [38]
    assert st_multi.tet_updates < 0.75 * st_one.tet_updates and st_multi.substeps == st_one.substeps
    sag = np.abs(u_one[:, 2]).max()
    assert sag > 1e-3 and np.abs(u_multi - u_one).max() < 0.01 * sag


def test_vertices_step_with_their_fastest_element(cantilever):
    """Vertex classes: no slower than any element they are a node of, nor than a hanging vertex they place."""
    sim = Simulator(cantilever, sim_config_from_dict(dict(PINNED, fixed=WALL)))
    sim.set_front(mixed_front(cantilever))
    st = sim.step(1.0 / 60.0)
    el, lay = sim.quadratic_elements, sim.layout
    offsets = np.concatenate([[0], np.cumsum(st.tets_per_rate)])  # the elements are ordered by class
    assert st.tets_per_rate == [16, 22]
    n = len(lay.active)
    hang_nodes, _ = quadratic.hanging_weights(sim.model, lay)
    vclass, order, voff = quadratic._vertex_classes(offsets, el.nodes, n, lay.hang, hang_nodes)
    for r in range(len(offsets) - 1):
        assert (vclass[el.nodes[offsets[r]:offsets[r + 1]]] <= r).all()
    assert (vclass[hang_nodes] <= vclass[lay.hang][:, None]).all()
    # the coarse elements' own vertices step at their rate: a fine substep skips them
    assert 0 < voff[1] < n and voff[-1] == n
    assert np.array_equal(np.sort(order), np.arange(n))
    assert (np.diff(vclass[order]) >= 0).all() and (vclass[order[voff[1]:]] == 1).all()


def test_warm_up_builds_every_level_an_adaptive_front_can_reach(cantilever, monkeypatch):
    """After warm_up, a switch into a level the front has not used yet builds nothing inside the frame."""
    sim = Simulator(cantilever, sim_config_from_dict(dict(PINNED, mode="adaptive", fixed=WALL)))
    x0 = sim.vertex_positions().copy()
    sim.warm_up()
    np.testing.assert_array_equal(sim.vertex_positions(), x0)

    def no_build(model, level):
        raise AssertionError(f"level {level}'s element table built after warm_up")

    monkeypatch.setattr(quadratic, "level_table", no_build)
    sim.set_front(mixed_front(cantilever))  # level-1 elements: their table was built by warm_up
    assert sim.step(1.0 / 60.0).tets_per_level[1] == 16
