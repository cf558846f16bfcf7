"""Coarse levels on inhomogeneous bodies (issue 11): the bounds gap, the front rule, and the response.

The reference is always the finest level of the same tree, settled under the same load; the
adaptive default must come within 10 % of it on layered bodies (layers across and along the
load, one and two leaves thick, contrasts 10 and 100) and on a stiff and a soft inclusion, where
uniform coarse levels are far off (their figures are checked too, so that a case which any level
could carry does not pass for a test of the rule).
"""

import numpy as np
import pytest

from tet_adaptive_ros.build import build_tree
from tet_adaptive_ros.estimate import bounds_gap
from tet_adaptive_ros.material import isotropic_C
from tet_adaptive_ros.scene import scene_from_dict
from tet_adaptive_ros.sim import Simulator, sim_config_from_dict
from tet_adaptive_ros.sim.front import descend_to_trusted, trusted_tets
from tet_adaptive_ros.sim.model import build_model

SIZE = 0.1      # m, the cube's edge
CELLS = 2       # cubes per edge at level 0 (6 tets each)
LEVELS = 2      # leaves 12.5 mm
LEAF = SIZE / CELLS / 2 ** LEVELS
SOFT = 1.0e4    # Pa
LOAD = 0.5      # N on the top face: strains ~0.5 %, the linear range
SETTLE = 0.5    # s of simulated time; the mass damping below settles it to ~1e-4


# ------------------------------------------------------------------------ the gap, analytically

def _two_level(E_leaves, E_parent, w=None):
    """Make a 2-level structure by hand: one parent over 8 leaves of isotropic moduli ``E_leaves`` (nu 0.3)."""
    offs = np.array([0, 1, 9])
    parent = np.array([-1] + [0] * 8)
    tets = np.arange(36).reshape(9, 4)  # distinct vertices: the parent's patch is itself
    C = isotropic_C(np.array([E_parent] + list(E_leaves)), np.full(9, 0.3))
    vol = np.ones(9) if w is None else np.concatenate([[np.sum(w)], w])
    return offs, parent, tets, C, vol


def test_gap_of_one_material_is_zero():
    offs, parent, tets, C, vol = _two_level([3e5] * 8, 3e5)
    assert np.all(bounds_gap(offs, parent, tets, C, vol) < 1e-12)


def test_gap_of_two_phases_is_the_voigt_reuss_width_over_the_tet():
    # one Poisson ratio: every C is E times one matrix, so the gap is (E_voigt - E_reuss) / E_parent
    E = np.array([1e4, 1e6, 1e4, 1e4, 1e6, 1e4, 1e4, 1e4])
    w = np.array([1.0, 2.0, 1.0, 3.0, 1.0, 1.0, 2.0, 1.0])
    E_voigt = np.sum(w * E) / w.sum()
    E_reuss = w.sum() / np.sum(w / E)
    for E_parent in (E_reuss, 3e4, E_voigt):
        gap = bounds_gap(*_two_level(E, E_parent, w))
        assert gap[1:].max() == 0.0
        assert gap[0] == pytest.approx((E_voigt - E_reuss) / E_parent, rel=1e-10)


def test_gap_counts_the_vertex_neighbours():
    # two level-0 tets sharing one vertex, each over 8 leaves of one material: each sees the other
    offs = np.array([0, 2, 18])
    parent = np.array([-1, -1] + [0] * 8 + [1] * 8)
    tets = np.concatenate([[[0, 1, 2, 3], [3, 4, 5, 6]], 10 + np.arange(64).reshape(16, 4)])
    E = np.array([1e5, 4e5] + [1e5] * 8 + [4e5] * 8)
    C = isotropic_C(E, np.full(18, 0.3))
    vol = np.array([8.0, 8.0] + [1.0] * 16)
    gap = bounds_gap(offs, parent, tets, C, vol)
    # each gathers itself at its 4 vertices and the other at the shared one: weights 4 : 1
    for me, E_me, other in ((0, 1e5, 4e5), (1, 4e5, 1e5)):
        w, E2 = np.array([4 * 8.0, 8.0]), np.array([E_me, other])
        Ev, Er = np.sum(w * E2) / w.sum(), w.sum() / np.sum(w / E2)
        assert gap[me] == pytest.approx((Ev - Er) / E_me, rel=1e-10)
    assert gap[2:].max() == 0.0


# ------------------------------------------------------------------------ bodies

def layered(axis, thick, contrast):
    """Return the cube's stiffness in layers ``thick`` leaves thick across ``axis``, stiff ones ``contrast`` x soft."""
    n = int(round(SIZE / (LEAF * thick)))
    regions = []
    for k in range(0, n, 2):
        lo, hi = [-1.0] * 3, [1.0] * 3
        lo[axis], hi[axis] = k * LEAF * thick, (k + 1) * LEAF * thick
        regions.append({"shape": "box", "min": lo, "max": hi, "youngs": SOFT * contrast})
    return {"kind": "regions", "youngs": SOFT, "poisson": 0.3, "density": 1000.0, "regions": regions}


def inclusion(matrix, inside):
    """Return the cube's stiffness with a sphere of radius a quarter of its edge at its centre."""
    return {"kind": "regions", "youngs": matrix, "poisson": 0.3, "density": 1000.0,
            "regions": [{"shape": "sphere", "center": [SIZE / 2] * 3, "radius": SIZE / 4, "youngs": inside}]}


def cube_tree(stiffness):
    scene = {"name": "cube", "body": {"kind": "box", "size": [SIZE] * 3, "cells": [CELLS] * 3},
             "levels": LEVELS, "stiffness": stiffness}
    tree, _ = build_tree(scene_from_dict(scene), progress=False)
    return tree


LOADED = {"gravity": [0.0, 0.0, 0.0], "damping": {"mass": 40.0},
          "fixed": [{"box": {"min": [-1, -1, -1], "max": [1, 1, 1e-6]}}],
          "handles": [{"name": "top", "box": {"min": [-1, -1, SIZE - 1e-6], "max": [1, 1, 1]},
                       "force": [0.0, 0.0, -LOAD]}]}


def settled_top(model, **simulation):
    """Mean z displacement (m) of the top face after SETTLE s, and the final front's tets per level."""
    sim = Simulator(model, sim_config_from_dict({**LOADED, **simulation}))
    for _ in range(int(round(SETTLE * 60))):
        st = sim.step(1.0 / 60.0)
    top = model.rest_positions[:, 2] > SIZE - 1e-6
    return float((sim.vertex_positions()[top, 2] - model.rest_positions[top, 2]).mean()), st.tets_per_level


# (stiffness, how far uniform level 0 is from the finest level at least)
CASES = {
    "layers across, 1 leaf, x100": (layered(2, 1, 100.0), 0.5),
    "layers across, 2 leaves, x100": (layered(2, 2, 100.0), 0.5),
    "layers across, 1 leaf, x10": (layered(2, 1, 10.0), 0.3),
    "layers along, 1 leaf, x100": (layered(0, 1, 100.0), 0.3),
    "layers along, 2 leaves, x10": (layered(0, 2, 10.0), 0.15),
    "layers along, 2 leaves, x100": (layered(0, 2, 100.0), 0.5),
    "stiff inclusion": (inclusion(SOFT, 100.0 * SOFT), 0.15),
    "soft inclusion": (inclusion(100.0 * SOFT, SOFT), 0.03),
}


@pytest.mark.parametrize("name", list(CASES))
def test_adaptive_default_matches_the_finest_level(name):
    stiffness, level0_off = CASES[name]
    model = build_model(cube_tree(stiffness))
    finest, _ = settled_top(model, mode="finest")
    adaptive, front = settled_top(model)
    level0, _ = settled_top(model, mode="level", level=0)
    assert finest < 0.0
    assert abs(adaptive / finest - 1.0) < 0.10, (adaptive / finest, front)
    # the case is one a uniform coarse level cannot carry: the rule, not luck, gives the answer
    assert abs(level0 / finest - 1.0) > level0_off, level0 / finest
    # and switched off, the front stays coarse and is as wrong as the coarse levels
    if level0_off >= 0.3:
        off, _ = settled_top(model, switching={"max_bounds_gap": 1e6})
        assert abs(off / finest - 1.0) > 0.25, off / finest


def test_front_is_graded_around_an_interface_and_stays_coarse_away_from_it():
    # two layers, 4 leaves thick each: one interface at mid-height; level-1 tets a tet width away stay
    tree = cube_tree(layered(2, 4, 100.0))
    model = build_model(tree)
    trusted = trusted_tets(model, sim_config_from_dict({}).max_bounds_gap)
    front = descend_to_trusted(model, np.arange(*tree.level_offsets[:2]), trusted)
    levels = tree.tet_level[front]
    assert set(np.unique(levels)) == {1, 2}, np.bincount(levels)
    centroid_z = tree.rest_positions[tree.tets[front]].mean(axis=1)[:, 2]
    # every leaf lies within one level-1 tet width (25 mm) of the interface, every coarse tet beyond a leaf's
    assert np.all(np.abs(centroid_z[levels == 2] - SIZE / 2) < 2 * LEAF + 1e-9)
    assert np.all(np.abs(centroid_z[levels == 1] - SIZE / 2) > LEAF)
    sim = Simulator(model, sim_config_from_dict(LOADED))
    np.testing.assert_array_equal(np.sort(sim.front_tets), np.sort(front))
    held = sim.untrusted_coarse_tets()
    assert held["tets"] == int((~trusted).sum()) > 0 and held["on_front"] == 0
    assert held["volume_fraction"] == pytest.approx(1.0)  # every level-0 cell of this cube touches the interface
    said = []
    sim.warm_up(log=said.append)
    assert any("keeps them finer" in m and f"{held['tets']} coarse tets" in m for m in said), said
    pinned = Simulator(model, sim_config_from_dict({**LOADED, "mode": "level", "level": 0}))
    said = []
    pinned.warm_up(log=said.append)
    assert pinned.untrusted_coarse_tets()["on_front"] > 0 and any("pinned level 0" in m for m in said), said
    for _ in range(30):  # coarsening never puts an untrusted tet back, whatever the strain
        sim.step(1.0 / 60.0)
        assert trusted[sim.front_tets].all()


def test_start_notice_names_the_front_that_runs():
    # finest mode and a pinned level of leaves hold none of the untrusted coarse tets: no
    # "pinned level 0 ... may be off" for them, only for a pinned level that holds some
    scene = {"name": "two", "body": {"kind": "box", "size": [SIZE] * 3, "cells": [1, 1, 1]}, "levels": 1,
             "stiffness": {"kind": "regions", "youngs": SOFT, "regions": [
                 {"shape": "box", "min": [-1, -1, -1], "max": [1, 1, SIZE / 2], "youngs": 100.0 * SOFT}]}}
    model = build_model(build_tree(scene_from_dict(scene), progress=False)[0])
    said = {}
    for key, simulation in (("finest", {"mode": "finest"}), ("leaves", {"mode": "level", "level": 1}),
                            ("coarse", {"mode": "level", "level": 0})):
        sim = Simulator(model, sim_config_from_dict({**LOADED, **simulation}))
        assert sim.untrusted_coarse_tets()["tets"] > 0
        said[key] = []
        sim.warm_up(log=said[key].append)
        said[key] = [m for m in said[key] if "coarse tets" in m]
        assert len(said[key]) == 1, said
    assert "the finest front holds none of them" in said["finest"][0], said
    assert "the pinned level 1 holds none of them" in said["leaves"][0], said
    assert "the pinned level 0 holds 6 of them: its stiffness there may be off" in said["coarse"][0], said


def test_smooth_gradients_and_one_material_keep_their_coarse_front():
    # the rule must not cost the bodies it is not about: a log gradient of 50x along a cantilever
    scene = {"name": "grad", "body": {"kind": "box", "size": [0.4, 0.1, 0.1], "cells": [16, 4, 4]}, "levels": 1,
             "stiffness": {"kind": "gradient", "axis": "x", "youngs_start": 1e6, "youngs_end": 2e4,
                           "interpolation": "log"}}
    tree, _ = build_tree(scene_from_dict(scene), progress=False)
    level0 = tree.C_bounds_gap[tree.level_range(0).start:tree.level_range(0).stop]
    assert 0.0 < level0.max() < 0.5 * sim_config_from_dict({}).max_bounds_gap  # 0.029 measured
    assert np.all(trusted_tets(build_model(tree), sim_config_from_dict({}).max_bounds_gap))
