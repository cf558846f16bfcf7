"""Quadratic (T10) elements on a pinned level (simulation.element: quadratic, sim/quadratic.py)."""

import dataclasses

import numpy as np
import pytest

from tet_adaptive_ros.analysis.static import quadratic_level, static_solve
from tet_adaptive_ros.errors import InputError
from tet_adaptive_ros.sim import Simulator, quadratic, sim_config_from_dict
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
    ({"mode": "adaptive", "element": "quadratic"}, "element: quadratic elements need mode: level"),
    ({"mode": "level", "element": "quadratic", "integrator": "implicit"}, "explicit integrator"),
])
def test_refuses_what_it_does_not_do(simulation, match):
    with pytest.raises(InputError, match=match):
        sim_config_from_dict(simulation)


def test_refuses_the_finest_level_and_set_front(cantilever):
    with pytest.raises(InputError, match="no finer vertices"):
        Simulator(cantilever, sim_config_from_dict(dict(PINNED, level=2)))
    sim = Simulator(cantilever, sim_config_from_dict(PINNED))
    with pytest.raises(InputError, match="set_front"):
        sim.set_front(sim.front_tets)


def test_forces_are_minus_the_energy_gradient_at_large_deformation(cantilever):
    """The kernel's forces (corner sums) against finite differences of elastic_energy (full shape gradients)."""
    sim = Simulator(cantilever, sim_config_from_dict(PINNED))
    el, lay = sim.quadratic_elements, sim.layout
    rng = np.random.default_rng(7)
    angle = 0.6
    R = np.array([[np.cos(angle), -np.sin(angle), 0.0], [np.sin(angle), np.cos(angle), 0.0], [0.0, 0.0, 1.0]])
    x = lay.rest @ (R @ np.diag([1.1, 0.95, 1.0])).T + 2e-3 * rng.standard_normal(lay.rest.shape)
    f = quadratic.elastic_forces(el, x)
    h = 1e-7
    for k in rng.choice(len(x), size=6, replace=False):
        for d in range(3):
            xp, xm = x.copy(), x.copy()
            xp[k, d] += h
            xm[k, d] -= h
            grad = (quadratic.elastic_energy(el.nodes, el.grads, el.weights, el.C, xp)
                    - quadratic.elastic_energy(el.nodes, el.grads, el.weights, el.C, xm)) / (2 * h)
            assert f[k, d] == pytest.approx(-grad, rel=1e-5, abs=1e-6 * np.abs(f).max())
    # the isotropic path streams Lame's two constants: the general path gives the same forces
    v = 0.1 * rng.standard_normal(x.shape)
    general = dataclasses.replace(el, isotropic=np.zeros(len(el.nodes), dtype=bool))
    np.testing.assert_allclose(quadratic.elastic_forces(general, x, v, beta=1e-3),
                               quadratic.elastic_forces(el, x, v, beta=1e-3), rtol=1e-9, atol=1e-9 * np.abs(f).max())
    assert el.isotropic.all()


def test_same_bits_on_one_and_two_threads(cantilever):
    """Fixed element chunks, each with its own buffer, reduced in chunk order: the thread count changes no bit."""
    sim = Simulator(cantilever, sim_config_from_dict(dict(PINNED, fixed=WALL)))
    el, lay = sim.quadratic_elements, sim.layout
    rng = np.random.default_rng(3)
    x0 = lay.rest + 1e-3 * rng.standard_normal(lay.rest.shape)
    v0 = 0.01 * rng.standard_normal(lay.rest.shape)
    out = []
    for threads in (1, 2):
        x, v = x0.copy(), v0.copy()
        fbuf = np.zeros((8,) + x.shape)
        done, _ = quadratic.advance(20, 1e-5, el.nodes, el.corner_grads, el.weights, el.C, el.lame, el.isotropic,
                                    1e-4, x, v, np.zeros_like(x), lay.inv_mass, lay.free, np.array([0.0, 0.0, -9.81]),
                                    1.0, 0.0, 0.0, False, fbuf, np.zeros((len(el.nodes), 6)), 1.0, threads)
        assert done == 20 and not fbuf.any()
        out.append((x, v))
    assert np.array_equal(out[0][0], out[1][0]) and np.array_equal(out[0][1], out[1][1])
