"""The offline pipeline and the scene files: box embedding, the four scenes, scene validation."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from tet_adaptive_ros.build import LEAF_SAMPLE_BARY, build_and_save, build_tree
from tet_adaptive_ros.errors import InputError
from tet_adaptive_ros.material import isotropic_C
from tet_adaptive_ros.scene import (BoxBody, MeshBody, default_box_scene, load_scene,
                                    scene_from_dict)
from tet_adaptive_ros.schema.geometry import DENSITY_MAX, YOUNGS_MAX_PA
from tet_adaptive_ros.tree import load_tree

SCENES = Path(__file__).resolve().parents[1] / "config" / "scenes"


def _check_embedding(tree):
    R, L = tree.render_tet.shape
    assert R == len(tree.render_positions) and L == tree.n_levels
    for lev in range(L):
        ids = tree.render_tet[:, lev]
        assert np.all((ids >= tree.level_offsets[lev]) & (ids < tree.level_offsets[lev + 1]))
        b = tree.render_bary[:, lev]
        assert b.min() >= -1e-9, f"level {lev}: a render vertex outside its tet ({b.min():.3g})"
        np.testing.assert_allclose(b.sum(axis=1), 1.0, atol=1e-12)
        x = np.einsum("rk,rkd->rd", b, tree.rest_positions[tree.tets[ids]])
        np.testing.assert_allclose(x, tree.render_positions, rtol=0, atol=1e-12)


@pytest.fixture(scope="module")
def small_box():
    cfg = default_box_scene().with_overrides(body=BoxBody(size=(0.2, 0.05, 0.05), cells=(4, 1, 1)),
                                             levels=2)
    return build_tree(cfg, progress=False)


def test_box_small_embedding(small_box):
    tree, summary = small_box
    assert summary["tets_per_level"] == [24, 192, 1536]
    _check_embedding(tree)
    assert len(tree.render_positions) > 0 and tree.render_faces.max() < len(tree.render_positions)


def test_box_homogeneous_material(small_box):
    tree, summary = small_box
    C0 = isotropic_C(1e6, 0.3)
    np.testing.assert_allclose(tree.C[tree.level_range(2)], np.broadcast_to(C0, (1536, 6, 6)), rtol=1e-12)
    # one isotropic material gives back its C at every coarse level
    err = np.abs(tree.C - C0).max() / np.abs(C0).max()
    assert err < 1e-6
    assert np.all(tree.density == 1000.0) and np.allclose(tree.youngs, 1e6)
    leaves = tree.level_range(2)
    assert np.all(np.isinf(tree.valid_range[leaves]))
    for key in ("estimation_seconds", "total_seconds", "vertices", "render_vertices", "quality"):
        assert key in summary


def test_gradient_defaults_to_bounds_and_averages(tmp_path):
    cfg = default_box_scene().with_overrides(
        body=BoxBody(size=(0.2, 0.05, 0.05), cells=(4, 1, 1), origin=(0.1, 0, 0)), levels=1,
        stiffness={"kind": "gradient", "axis": "x", "youngs_start": 1e6, "youngs_end": 1e5,
                   "density": 1200.0})
    tree, summary = build_and_save(cfg, tmp_path / "g.npz", progress=False)
    desc = tree.stiffness_description()
    assert desc["start"] == pytest.approx(0.1) and desc["end"] == pytest.approx(0.3)
    leaves = np.arange(tree.level_offsets[1], tree.level_offsets[2])
    x = tree.rest_positions[tree.tets[leaves]]
    pts = np.einsum("qk,tkd->tqd", LEAF_SAMPLE_BARY, x)
    expect = (1e6 + (1e5 - 1e6) * (pts[..., 0] - 0.1) / 0.2).mean(axis=1)
    np.testing.assert_allclose(tree.youngs[leaves], expect, rtol=1e-12)
    # coarse youngs = volume average of the children
    vol = tree.rest_volumes()
    kids = tree.tet_children[tree.level_range(0)]
    np.testing.assert_allclose(tree.youngs[tree.level_range(0)],
                               (vol[kids] * tree.youngs[kids]).sum(1) / vol[kids].sum(1), rtol=1e-12)
    np.testing.assert_allclose(tree.density, 1200.0, rtol=1e-14)
    assert summary["file_bytes"] > 0 and summary["bytes_per_leaf"] < 1024
    load_tree(tmp_path / "g.npz")  # validates


@pytest.mark.parametrize("youngs, density", [(YOUNGS_MAX_PA, 1000.0), (1e6, DENSITY_MAX)])
def test_materials_at_the_schemas_bounds_build_a_tree_that_loads(tmp_path, youngs, density):
    """The coarse levels' volume averages stay within their children's values: at a bound, one ulp past it.

    A mean of equal values can round above them; the loader checks the bounds exactly and refused the
    tree that build had just written (1000000000000.0001 is outside [1, 1e+12] Pa).
    """
    cfg = default_box_scene().with_overrides(
        body=BoxBody(size=(0.3, 0.07, 0.05), cells=(3, 1, 1)), levels=2,
        stiffness={"kind": "constant", "youngs": youngs, "density": density, "poisson": 0.3})
    tree, _ = build_and_save(cfg, tmp_path / "bound.npz", progress=False)
    assert tree.youngs.max() <= youngs and tree.density.max() <= density
    load_tree(tmp_path / "bound.npz")  # validates


MESHES = {"box": None, "bunny": "bunny_6.6k.obj", "armadillo": "armadillo_7k.obj",
          "liver": "liver_sofa_5k_remeshed.obj"}


@pytest.mark.parametrize("name", list(MESHES))
def test_scene_builds_small(name, models_dir):
    mesh = MESHES[name]
    cfg = load_scene(SCENES / f"{name}.yaml",
                     variables={"mesh": str(models_dir / mesh) if mesh else None})
    body = cfg.body
    if isinstance(body, BoxBody):
        body = replace(body, cells=(4, 1, 1))
    else:
        body = replace(body, cells_along_longest=4)
    tree, summary = build_tree(cfg.with_overrides(body=body, levels=1), progress=False)
    assert summary["levels"] == 2 and summary["leaves"] == 8 * summary["tets_per_level"][0]
    _check_embedding(tree)
    assert np.all(tree.rest_volumes() > 0)
    assert isinstance(cfg.simulation, dict) and cfg.simulation
    if isinstance(body, MeshBody):
        lo, hi = tree.render_positions.min(0), tree.render_positions.max(0)
        assert lo[2] == pytest.approx(0.0, abs=1e-9)          # on the ground, z up
        assert 0.1 < (hi - lo).max() < 0.25                  # physical size, m
        assert tree.youngs.max() > 2 * tree.youngs.min()     # inhomogeneous


def test_liver_takes_a_surface_mesh(models_dir):
    cfg = load_scene(SCENES / "liver.yaml", variables={"mesh": str(models_dir / "liver_sofa_5k_remeshed.obj")})
    assert cfg.body.kind == "mesh"  # voxelised (a tet mesh file switches the kind, test_realtime_speed.py)
    cfg = cfg.with_overrides(body=replace(cfg.body, cells_along_longest=4), levels=1)
    tree, _ = build_tree(cfg, progress=False)
    _check_embedding(tree)
    assert len(tree.render_positions) == 2562


# --------------------------------------------------------------------------- scene files

def test_scene_unknown_keys_named():
    with pytest.raises(InputError, match=r"^colour: unknown key"):
        scene_from_dict({"body": {"kind": "box"}, "colour": "red"})
    with pytest.raises(InputError, match=r"^body\.sise: unknown key"):
        scene_from_dict({"body": {"kind": "box", "sise": [1, 1, 1]}})
    with pytest.raises(InputError, match=r"^stiffness\.young: unknown key"):
        scene_from_dict({"stiffness": {"kind": "constant", "young": 1e5}})
    with pytest.raises(InputError, match=r"^estimation\.T3: unknown key"):
        scene_from_dict({"estimation": {"T3": 1}})
    with pytest.raises(InputError, match=r"^stiffness\.regions\[0\]\.centre: unknown key"):
        scene_from_dict({"stiffness": {"kind": "regions", "regions": [
            {"shape": "sphere", "centre": [0, 0, 0], "radius": 1, "youngs": 1}]}})


def test_scene_values_checked():
    with pytest.raises(InputError, match="levels"):
        scene_from_dict({"levels": 9})
    with pytest.raises(InputError, match="body.cells"):
        scene_from_dict({"body": {"kind": "box", "cells": [0, 1, 1]}})
    with pytest.raises(InputError, match="body.up"):
        scene_from_dict({"body": {"kind": "mesh", "path": "x.obj", "up": "x"}})
    with pytest.raises(InputError, match="youngs"):
        scene_from_dict({"stiffness": {"kind": "constant", "youngs": -1}})


def test_scene_mesh_placeholder(tmp_path):
    scene = tmp_path / "s.yaml"
    scene.write_text("body: {kind: mesh, path: '${mesh}', up: y}\nlevels: 1\n")
    with pytest.raises(InputError, match="--mesh") as err:
        load_scene(scene)
    # the file, then the key, as every other scene error says them
    assert str(err.value) == f"{scene}: body.path needs a value for ${{mesh}} (pass --mesh PATH)"
    cfg = load_scene(scene, variables={"mesh": "models/m.obj"})
    assert cfg.body.path == tmp_path / "models" / "m.obj"  # relative to the scene's folder
    scene.write_text("body: {kind: mesh, path: '${mesh:-d.obj}'}\n")
    assert load_scene(scene).body.path == tmp_path / "d.obj"


def test_scene_bad_yaml(tmp_path):
    scene = tmp_path / "bad.yaml"
    scene.write_text("body: [unclosed\n")
    with pytest.raises(InputError, match="not valid YAML"):
        load_scene(scene)
    with pytest.raises(InputError, match="no such scene file"):
        load_scene(tmp_path / "none.yaml")


def test_box_scene_is_the_paper_cantilever():
    cfg = load_scene(SCENES / "box.yaml")
    assert cfg.body == BoxBody(size=(0.4, 0.1, 0.1), cells=(16, 4, 4), origin=(0.0, 0.0, 0.0))
    assert cfg.levels == 2 and cfg.stiffness["youngs"] == 1e6
    assert cfg.simulation["gravity"] == [0.0, 0.0, -9.81]


def _box_obj(path, size):
    """Write a closed, outward-wound box surface of ``size`` (m) as OBJ."""
    from tet_adaptive_ros.mesh.box import box_tets
    from tet_adaptive_ros.mesh.topology import surface_from_tets
    from tet_adaptive_ros.mesh.transform import orient_tets

    v, t = orient_tets(*box_tets(size=size, cells=(1, 1, 1)))
    sv, sf, _ = surface_from_tets(v, t)
    path.write_text("".join(f"v {x:.17g} {y:.17g} {z:.17g}\n" for x, y, z in sv) + "".join(
        f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in sf))
    return path


def test_a_thin_mesh_voxelised_far_bigger_than_itself_is_warned_about(tmp_path):
    """A 4 mm plate at 8 cells is a body 8x its volume: say so, with both volumes and the --cells that fixes it."""
    from tet_adaptive_ros.mesh.voxel import COVER_WARN_RATIO

    plate = _box_obj(tmp_path / "plate.obj", (0.2, 0.2, 0.004))
    said = []
    _, summary = build_tree(scene_from_dict({"body": {"kind": "mesh", "path": str(plate)}, "levels": 0}),
                            progress=False, warn=said.append)
    assert summary["cover_ratio"] > COVER_WARN_RATIO and summary["surface_volume_m3"] == pytest.approx(1.6e-4)
    assert len(said) == 1 and summary["warnings"] == said
    assert f"is {summary['cover_ratio']:.1f}x the mesh's volume" in said[0]
    assert "0.00016 m^3 enclosed" in said[0] and "thinnest extent 0.004 m" in said[0]
    assert "use --cells 150" in said[0], said[0]
    from tet_adaptive_ros.cli import format_summary
    assert f"({summary['cover_ratio']:.2f}x the render surface's 0.00016)" in format_summary(summary)
    # the same mesh thick enough: no warning, a ratio near 1
    cube = _box_obj(tmp_path / "cube.obj", (0.2, 0.2, 0.2))
    said.clear()
    _, summary = build_tree(scene_from_dict({"body": {"kind": "mesh", "path": str(cube)}, "levels": 0}),
                            progress=False, warn=said.append)
    assert said == [] and summary["warnings"] == [] and 1.0 <= summary["cover_ratio"] < 1.6


def test_a_voxel_stiffness_grid_that_covers_part_of_the_body_is_warned_about(tmp_path):
    """Vertices beyond the grid took its edge cells' modulus without a word (material._voxel_lookup)."""
    np.save(tmp_path / "grid.npy", np.full((4, 2, 2), 5e4))
    body = {"kind": "box", "size": [0.2, 0.05, 0.05], "cells": [4, 1, 1]}   # from the origin

    def build(bounds):
        said = []
        scene = scene_from_dict({"body": body, "levels": 0, "stiffness": {
            "kind": "voxel", "file": str(tmp_path / "grid.npy"), "bounds": bounds}})
        _, summary = build_tree(scene, progress=False, warn=said.append)
        assert summary["warnings"] == said
        return said

    said = build([[0, 0, 0], [0.1, 0.05, 0.05]])   # half the box
    assert len(said) == 1 and "the voxel stiffness grid covers [0, 0, 0] .. [0.1, 0.05, 0.05] m" in said[0]
    assert "but the body spans [0, 0, 0] .. [0.2, 0.05, 0.05] m" in said[0]
    assert "8 of 20 vertices (40 %) lie more than half a cell outside it" in said[0], said[0]
    assert build([[0, 0, 0], [0.2, 0.05, 0.05]]) == []                 # the body's own bounds
    assert build([[0.01, 0.005, 0.005], [0.19, 0.045, 0.045]]) == []   # within half a cell of its edges


def test_a_build_says_when_it_compiles_the_estimation_kernels(monkeypatch, capsys):
    """A first build compiled the estimation kernels (about 40 s here) without a word."""
    from tet_adaptive_ros import build as B
    scene = scene_from_dict({"body": {"kind": "box", "size": [0.1, 0.1, 0.1], "cells": [1, 1, 1]}, "levels": 1})
    for warm, said in ((False, True), (True, False), (None, False)):
        monkeypatch.setattr(B, "estimation_cache_is_warm", lambda warm=warm: warm)
        build_tree(scene, progress=True)
        assert (B.ESTIMATION_COMPILE_NOTICE in capsys.readouterr().err) is said
    monkeypatch.setattr(B, "estimation_cache_is_warm", lambda: False)
    build_tree(scene, progress=False)   # --no-progress: quiet
    assert capsys.readouterr().err == ""


def test_a_build_on_a_terminal_names_every_phase(tmp_path):
    """On a terminal the bar showed only the estimation; the seconds before and after it were silent."""
    import os
    import pty
    import select
    import subprocess
    import sys
    out = tmp_path / "t.npz"
    env = {k: v for k, v in os.environ.items() if k != "CI"}
    import fcntl
    import struct
    import termios
    primary, secondary = pty.openpty()
    fcntl.ioctl(secondary, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 160, 0, 0))   # a terminal's size
    proc = subprocess.Popen([sys.executable, "-m", "tet_adaptive_ros.cli", "build", "--box", "--box-cells", "2", "1",
                             "1", "--levels", "2", "--out", str(out)], stdin=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL, stderr=secondary, env=env)
    os.close(secondary)
    seen = b""
    while True:
        ready, _, _ = select.select([primary], [], [], 120)
        if not ready:
            break
        try:
            chunk = os.read(primary, 65536)
        except OSError:   # the child closed the terminal
            break
        if not chunk:
            break
        seen += chunk
    os.close(primary)
    assert proc.wait(timeout=120) == 0 and out.is_file()
    text = seen.decode(errors="replace")
    for phase in ("subdividing 12 base tets to level 2", "sampling the stiffness of 768 leaves",
                  "estimating C, level 1", "estimating C, level 0", "embedding the surface",
                  "Voigt-Reuss gap", "hashing, quality per level", "saving t.npz"):
        assert phase in text, (phase, text[-2000:])
