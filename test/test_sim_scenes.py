"""The paper's inhomogeneous examples: the bunny stands on stiff feet, the armadillo's soft arm stretches."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from tet_adaptive_ros.build import build_tree
from tet_adaptive_ros.scene import load_scene
from tet_adaptive_ros.sim import Simulator

ROOT = Path(__file__).resolve().parents[1]
MODELS = ROOT.parent / "shared" / "data" / "models"
SCENES = ROOT / "config" / "scenes"

pytestmark = pytest.mark.skipif(not MODELS.is_dir(), reason="needs ../shared/data/models")


def _scene(name, mesh, **body):
    scene = load_scene(SCENES / f"{name}.yaml", variables={"mesh": str(MODELS / mesh)})
    return scene.with_overrides(body=replace(scene.body, **body)) if body else scene


def _settle(tree, simulation, seconds, rate=60):
    sim = Simulator(tree, simulation)
    for _ in range(int(seconds * rate)):
        sim.step(1.0 / rate)
    return sim


def test_inhomogeneous_bunny_stands_and_its_top_sags_more():
    scene = _scene("bunny", "bunny_6.6k.obj", cells_along_longest=6)
    soft_top, _ = build_tree(scene, progress=False)
    stiff = dict(scene.stiffness, kind="constant", youngs=scene.stiffness["youngs_start"])
    for key in ("axis", "start", "end", "youngs_start", "youngs_end", "interpolation"):
        stiff.pop(key, None)
    homogeneous, _ = build_tree(scene.with_overrides(stiffness=stiff), progress=False)
    simulation = dict(scene.simulation, damping={"kelvin_voigt": 1e-4, "mass": 8.0})

    def sag(tree):
        sim = _settle(tree, simulation, 1.0)
        rest = tree.render_positions
        disp = sim.render_positions() - rest
        z = rest[:, 2]
        top = z > z.min() + 0.85 * np.ptp(z)
        base = z < z.min() + 0.05 * np.ptp(z)
        assert np.all(np.isfinite(disp))
        return -disp[top, 2].mean(), np.abs(disp[base]).max(), sim

    sag_inh, base_inh, sim = sag(soft_top)
    sag_hom, base_hom, _ = sag(homogeneous)
    height = np.ptp(soft_top.render_positions[:, 2])
    assert base_inh < 0.03 * height     # the stiff feet stay put on the ground
    assert sag_inh > 1.5 * sag_hom      # the soft top droops more than a bunny as stiff as its feet
    assert sag_inh < 0.5 * height       # ...but it stands
    # resting on the plane: nothing sinks through it
    assert sim.vertex_positions()[sim.layout.active, 2].min() > sim.ground_z - 1e-6


def test_equal_forces_stretch_the_softer_armadillo_arm_more():
    scene = _scene("armadillo", "armadillo_7k.obj", cells_along_longest=8)
    tree, _ = build_tree(scene, progress=False)
    simulation = dict(scene.simulation, damping={"kelvin_voigt": 1e-4, "mass": 10.0})
    sim = _settle(tree, simulation, 1.0)
    x = sim.vertex_positions()
    stretch = {}
    for name in sim.handle_names:
        ids = sim.handle_vertices(name)
        stretch[name] = np.linalg.norm((x[ids] - sim.model.rest_positions[ids]).mean(axis=0))
    soft, hard = ("left_hand", "right_hand")
    assert tree.youngs[tree.render_tet[:, -1]].min() < tree.youngs[tree.render_tet[:, -1]].max()
    assert stretch[soft] > 1.2 * stretch[hard], stretch
