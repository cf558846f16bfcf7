"""The explicit step against exact linear bounds: h / c per tet, the front's eigenvalue bound, stability at it."""

import numpy as np
import pytest

from test_sim import box_tree
from tet_adaptive_ros.analysis.step_bound import element_bounds, element_stiffness, front_bound
from tet_adaptive_ros.sim import Simulator
from tet_adaptive_ros.sim.model import build_model


@pytest.fixture(scope="module")
def model():
    return build_model(box_tree())  # 0.4 x 0.1 x 0.1 m, 1 MPa, nu 0.3, levels 0 and 1


def test_element_stiffness_matches_an_independent_assembly(model):
    """One tet's 12x12 stiffness has the spectrum scikit-fem assembles for it (linear elasticity, P1)."""
    skfem = pytest.importorskip("skfem")
    from skfem.models.elasticity import lame_parameters, linear_elasticity

    t = 5
    mesh = skfem.MeshTet(model.rest_positions[model.tets[t]].T.copy(), np.arange(4)[:, None])
    basis = skfem.Basis(mesh, skfem.ElementVector(skfem.ElementTetP1()))
    K_ref = skfem.asm(linear_elasticity(*lame_parameters(1e6, 0.3)), basis).toarray()
    ours = np.linalg.eigvalsh(element_stiffness(model, [t])[0])
    np.testing.assert_allclose(ours, np.linalg.eigvalsh(K_ref), rtol=1e-9, atol=1e-9 * ours.max())
    assert np.sum(ours < 1e-9 * ours.max()) == 6  # the six rigid motions


def test_simulator_bound_is_each_tets_own_and_below_the_fronts(model):
    """Every tet's h / c is within 6 % of its exact bound; the whole level's is the element theorem's or more."""
    leaves = np.arange(*model.tree.level_offsets[1:3])
    h_over_c = model.min_altitude[leaves] / model.wave_speed[leaves]
    own = element_bounds(model, leaves)
    assert np.all(np.abs(own / h_over_c - 1.0) < 0.06), (own / h_over_c).min()
    level = front_bound(model, leaves)
    assert level >= own.min()
    assert 1.2 < level / h_over_c.min() < 1.4  # the margin README "Substeps" quotes for cube-split tets


@pytest.mark.parametrize("over, stable", [(0.93, True), (1.1, False)])
def test_symplectic_euler_is_stable_just_below_the_fronts_bound_and_not_above(model, over, stable):
    """Linear regime (a tiny kick), no damping, one rate: the front's exact bound is where it turns unstable."""
    leaves = np.arange(*model.tree.level_offsets[1:3])
    bound = front_bound(model, leaves)
    cfl = over * bound / (model.min_altitude[leaves] / model.wave_speed[leaves]).min()
    sim = Simulator(model, {"mode": "finest", "gravity": [0, 0, 0], "cfl": cfl, "multirate": False,
                            "damping": {"kelvin_voigt": 0.0, "mass": 0.0}, "guard": {"max_retries": 0}})
    rng = np.random.default_rng(1)
    x = sim.vertex_positions()
    sim.set_state(positions=x + rng.normal(scale=1e-9, size=x.shape), velocities=rng.normal(scale=1e-6, size=x.shape))
    e0 = sim.energy()["total"]
    growth, guard = [], 0
    for _ in range(20):
        st = sim.step(1 / 100)
        guard += st.guard_events
        growth.append(sim.energy()["total"] / e0)
    ratio = st.dt / bound  # the step asked for, less the frame's rounding to whole substeps
    assert over * 0.9 < ratio <= over
    if stable:
        assert guard == 0 and max(growth) < 3.0, max(growth)
    else:
        assert ratio > 1.02
        assert guard > 0 or max(growth) > 1e6, max(growth)
