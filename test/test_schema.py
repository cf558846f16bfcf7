"""The declarative schemas: scene files, the simulation block, SimConfig, node parameters, the docs.

Every bad scene listed in issue 9 is here, each a one-line InputError naming the key's path
(through the library and through the CLI, exit 2); unknown keys are refused at every depth of
documents that use every block; SimConfig's defaults are the schema's and every assignment is
validated; the generated documentation is what the README shows.
"""

import copy
import io
import json
import math
import os
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

import numpy as np
import pytest

from tet_adaptive_ros.cli import main
from tet_adaptive_ros.errors import InputError
from tet_adaptive_ros.scene import load_scene, scene_from_dict
from tet_adaptive_ros.schema.command import readme_section
from tet_adaptive_ros.schema.docs import sections
from tet_adaptive_ros.schema.limits import MAX_LEAVES_ENV
from tet_adaptive_ros.schema.node import NodeParams, node_params, parameter_table, update_params
from tet_adaptive_ros.sim.config import (FLAT_FIELDS, RegionSpec, SimConfig, check_wrench, sim_config_from_dict,
                                         validate_sim_update)

REPO = Path(__file__).resolve().parents[1]
SCENES = REPO / "config" / "scenes"
INF, NAN = float("inf"), float("nan")


def cli(*args):
    """Run ``tet-adaptive`` in this process: (exit code, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        code = main([str(a) for a in args])
    return code, out.getvalue(), err.getvalue()


def assert_one_line_error(code, err, want_code, *fragments):
    assert code == want_code, err
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("tet-adaptive: error: "), err
    for f in fragments:
        assert f in lines[0], lines[0]
    return lines[0]


def expect(doc, message):
    """scene_from_dict(doc) raises InputError whose (single-line) text starts with ``message``."""
    with pytest.raises(InputError) as info:
        scene_from_dict(doc)
    text = str(info.value)
    assert "\n" not in text
    assert text.startswith(message), text
    return text


@pytest.fixture(autouse=True)
def _restore_leaf_limit():
    # the CLI's --max-leaves sets the environment variable for the process: undo it after each test
    before = os.environ.pop(MAX_LEAVES_ENV, None)
    yield
    os.environ.pop(MAX_LEAVES_ENV, None)
    if before is not None:
        os.environ[MAX_LEAVES_ENV] = before


# --------------------------------------------------------------------- the issue's scene cases

SPHERE = {"shape": "sphere", "center": [0.4, 0.05, 0.05], "radius": 0.03}

ISSUE_CASES = [
    ({"simulation": {"damping": 0.1}}, "simulation.damping: must be a mapping, got 0.1"),
    ({"simulation": {"fixed": 5}}, "simulation.fixed: must be a list of 0..1000 mappings, got 5"),
    ({"simulation": {"gravity": "down"}}, "simulation.gravity: must be a list of 3 numbers, got 'down'"),
    ({"simulation": {"handles": [dict(SPHERE, name="tip", force="down")]}},
     "simulation.handles[0].force: must be a list of 3 numbers, got 'down'"),
    ({"simulation": {"fixed": [{"vertices": ["a", "b"]}]}},
     "simulation.fixed[0].vertices[0]: must be an integer in [0, 2147483647], got 'a'"),
    ({"simulation": {"level": INF}}, "simulation.level: must be an integer in [0, 4], got inf"),
    ({"body": {"kind": "box", "cells": [INF, 1, 1]}}, "body.cells[0]: must be an integer in [1, 100000], got inf"),
    ({"body": {"kind": "box", "cells": [NAN, 1, 1]}}, "body.cells[0]: must be an integer in [1, 100000], got nan"),
    ({"body": {"kind": "box", "cells": [2000, 2000, 2000]}},
     "scene: 48000000000 base tets x 8^2 = 3072000000000 leaves"),
    ({"simulation": {"switching": {"update_every": INF}}},
     "simulation.switching.update_every: must be an integer in [1, 1000000] (frames), got inf"),
    ({"simulation": {"switching": {"T4": 0.2}}}, "simulation.switching.T4: unknown key (known: T3, "),
    ({"simulation": {"damping": {"t3": 1e-3}}}, "simulation.damping.t3: unknown key (known: kelvin_voigt, mass)"),
    ({"simulation": {"handles": [dict(SPHERE, name="tip", radius=-0.01)]}},
     "simulation.handles[0].radius: must be a number in (0, 10000] (m), got -0.01"),
]


@pytest.mark.parametrize("doc, message", ISSUE_CASES)
def test_issue_scene_cases_are_one_line_errors_naming_the_path(doc, message):
    expect(doc, message)


@pytest.mark.parametrize("doc, message", ISSUE_CASES[:4] + ISSUE_CASES[8:])
def test_issue_scene_cases_through_the_cli_exit_2(tmp_path, doc, message):
    import yaml
    scene = tmp_path / "bad.yaml"
    scene.write_text(yaml.safe_dump(doc))
    for args in (("schema", "--check", scene), ("build", scene, "--out", tmp_path / "x.npz", "--no-progress"),
                 ("run", scene, "--no-progress")):
        code, out, err = cli(*args)
        assert_one_line_error(code, err, 2, f"{scene}: {message.removeprefix('scene: ')}")
    assert not (tmp_path / "x.npz").exists()


def test_ground_true_and_multirate_false_are_short_forms():
    cfg = sim_config_from_dict({"ground": True, "multirate": False})
    assert cfg.ground_enabled is True and cfg.ground_z is None and cfg.friction == 0.5
    assert cfg.multirate is False and cfg.max_rate_ratio == 8
    assert sim_config_from_dict({"ground": False}).ground_enabled is False
    # a ground block that sets a key turns the plane on, as it always did; {} and null leave it off
    assert sim_config_from_dict({"ground": {"friction": 0.6}}).ground_enabled is True
    assert sim_config_from_dict({"ground": {}}).ground_enabled is False
    assert sim_config_from_dict({"ground": None, "damping": None, "fixed": None}).ground_enabled is False
    assert sim_config_from_dict({"ground": {"friction": 0.6, "enabled": False}}).ground_enabled is False


@pytest.mark.parametrize("doc, message", [
    ({"levels": True}, "levels: must be an integer in [0, 4], got True"),
    ({"levels": 2.5}, "levels: must be an integer in [0, 4], got 2.5"),
    ({"levels": "2"}, "levels: must be an integer in [0, 4], got '2'"),
    ({"body": {"kind": "box", "size": [0.4, 0.1, 10 ** 400]}}, "body.size[2]: must be a number in (0, 10000] (m)"),
    ({"body": {"kind": "sphere"}}, "body.kind: must be one of box, mesh, tetmesh, got 'sphere'"),
    ({"body": {"kind": "mesh"}}, "body.path: is required"),
    ({"body": 5}, "body: must be a mapping (with 'kind': box, mesh, tetmesh), got 5"),
    ({"stiffness": {"kind": "constant", "youngs": -1}}, "stiffness.youngs: must be a number in [1, 1e12] (Pa), got -1"),
    ({"stiffness": {"kind": "constant", "youngs": "1e5"}}, "stiffness.youngs: must be a number"),
    ({"stiffness": {"kind": "constant", "density": 1e-9}}, "stiffness.density: must be a number in [1, 100000]"),
    ({"stiffness": {"kind": "gradient", "youngs_start": 1e5}}, "stiffness.youngs_end: is required"),
    ({"stiffness": {"kind": "gradient", "youngs_start": 1e5, "youngs_end": 1e4, "start": 0.1, "end": 0.1}},
     "stiffness.end: must differ from start"),
    ({"stiffness": {"kind": "regions", "regions": [{"shape": "cone", "youngs": 5}]}},
     "stiffness.regions[0].shape: must be one of box, sphere, capsule, tube, got 'cone'"),
    ({"stiffness": {"kind": "regions", "regions": [{"shape": "sphere", "center": [0, 0, 0], "radius": 1,
                                                    "youngs": 1e5, "min": [0, 0, 0]}]}},
     "stiffness.regions[0].min: unknown key"),
    ({"stiffness": {"kind": "voxel", "file": "a.npy", "bounds": [[0, 0, 0], [0, 1, 1]]}},
     "stiffness.bounds: needs max > min on every axis"),
    ({"stiffness": {"kind": "nonsense"}}, "stiffness.kind: must be one of constant, gradient, regions, voxel"),
    ({"estimation": {"alphas": [0.1, 0.1]}}, "estimation.alphas[1]: repeats 0.1"),
    ({"estimation": {"alphas": [0.1, 0.0]}}, "estimation.alphas[1]: must not be 0"),
    ({"estimation": {"alphas": [0.1, -0.7]}}, "estimation.alphas[1]: must be a number in (-0.5, 1)"),
    ({"simulation": {"mode": "fastest"}}, "simulation.mode: must be one of adaptive, finest, level, got 'fastest'"),
    ({"simulation": {"gravity": [0, 0]}}, "simulation.gravity: must be a list of 3 numbers, got 2: [0, 0]"),
    ({"simulation": {"multirate": {"max_ratio": 3}}}, "simulation.multirate.max_ratio: must be an integer power of 2"),
    ({"simulation": {"ground": {"z": "floor"}}}, "simulation.ground.z: must be auto or a number"),
    ({"simulation": {"fixed": [{"name": "w"}]}}, "simulation.fixed[0]: a fixed region needs 'shape'"),
    ({"simulation": {"fixed": [dict(SPHERE, force=[0, 0, 1])]}},
     "simulation.fixed[0].force: is only for handles"),
    ({"simulation": {"fixed": [{"box": {"min": [0, 0, 0], "max": [-1, 1, 1]}}]}},
     "simulation.fixed[0].box.max: must be >= min on every axis"),
    ({"simulation": {"fixed": [{"sphere": {"center": [0, 0, 0], "radius": 1},
                                "box": {"min": [0, 0, 0], "max": [1, 1, 1]}}]}},
     "simulation.fixed[0]: needs exactly one of box, sphere, capsule, tube; got box, sphere"),
    ({"simulation": {"handles": [dict(SPHERE, name="a"), dict(SPHERE, name="a")]}},
     "simulation.handles[1].name: duplicate handle name 'a' (also handles[0])"),
    ({"simulation": {"handles": [dict(SPHERE, force=[0, 0, 1e9])]}},
     "simulation.handles[0].force[2]: must be a number in [-1e6, 1e6], got 1000000000.0"),
    ({1: 2}, "1: unknown key"),
])
def test_more_bad_values_are_named(doc, message):
    expect(doc, message)


def test_a_scene_must_be_a_mapping_and_null_blocks_mean_defaults():
    with pytest.raises(InputError, match="a scene must be a mapping"):
        scene_from_dict(["body"])
    cfg = scene_from_dict({"body": None, "stiffness": None, "estimation": None, "simulation": None, "levels": 0})
    assert cfg.body.cells == (16, 4, 4) and cfg.stiffness["kind"] == "constant" and cfg.simulation == {}


# ----------------------------------------------------------------- unknown keys at every depth

FULL_DOCS = [
    {"name": "full", "description": "every block", "levels": 1,
     "body": {"kind": "box", "size": [0.4, 0.1, 0.1], "cells": [2, 1, 1], "origin": [0, 0, 0]},
     "stiffness": {"kind": "regions", "youngs": 1e5, "poisson": 0.3, "density": 1000, "regions": [
         {"name": "r", "shape": "box", "min": [0, 0, 0], "max": [0.1, 0.1, 0.1], "youngs": 1e6},
         {"shape": "sphere", "center": [0, 0, 0], "radius": 0.1, "youngs": 1e6, "poisson": 0.4},
         {"shape": "tube", "a": [0, 0, 0], "b": [0.1, 0, 0], "radius": 0.01, "youngs": 1e6}]},
     "estimation": {"T1": 1e-2, "T2": 1e-4, "alphas": [-1e-3, 1e-3]},
     "simulation": {"mode": "adaptive", "level": 0, "frame_rate": 60, "duration": 1.0, "gravity": [0, 0, -9.81],
                    "damping": {"kelvin_voigt": 1e-4, "mass": 0.0}, "cfl": 0.5,
                    "multirate": {"enabled": True, "max_ratio": 8},
                    "fixed": [{"name": "wall", "box": {"min": [-1, -1, -1], "max": [1e-6, 1, 1]}},
                              {"shape": "capsule", "a": [0, 0, 0], "b": [0, 0, 1], "radius": 0.01},
                              {"name": "ids", "vertices": [0, 1]},
                              {"tube": {"a": [0, 0, 0], "b": [0, 0, 1], "radius": 0.01}}],
                    "ground": {"enabled": False, "z": "auto", "friction": 0.5},
                    "handles": [dict(SPHERE, name="tip", force=[0, 0, -1], torque=[0, 0, 0]),
                                {"name": "h2", "sphere": {"center": [0, 0, 0], "radius": 0.1}},
                                {"name": "h3", "vertices": [3]},
                                {"name": "h4", "shape": "box", "min": [0, 0, 0], "max": [1, 1, 1]}],
                    "switching": {"T3": 0.1, "strain_floor": 0.05, "size_exponent": 2, "coarsen_hysteresis": 0.8,
                                  "coarsen_indicator": 0.3, "coarsen_midpoint_tol": 1.5e-4, "update_every": 1,
                                  "min_dwell": 10},
                    "guard": {"strain_limit": 1.0, "max_retries": 4}}},
    {"body": {"kind": "mesh", "path": "m.obj", "up": "y", "scale": 1.0, "fit_size": 0.2, "on_ground": True,
              "cells_along_longest": 8},
     "stiffness": {"kind": "gradient", "axis": "x", "start": 0.0, "end": 0.2, "youngs_start": 1e4,
                   "youngs_end": 1e5, "poisson": 0.35, "interpolation": "log", "density": 1000}},
]


def _mapping_paths(node, path=()):
    if isinstance(node, dict):
        yield path
        for k, v in node.items():
            yield from _mapping_paths(v, path + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _mapping_paths(v, path + (i,))


def _dotted(path):
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else ("." if out else "") + p
    return out


@pytest.mark.parametrize("doc", FULL_DOCS, ids=["box-regions-everything", "mesh-gradient"])
def test_unknown_keys_are_refused_at_every_depth_with_their_path(doc):
    scene_from_dict(copy.deepcopy(doc))  # the document itself is valid
    paths = list(_mapping_paths(doc))
    assert len(paths) > 20 or doc is FULL_DOCS[1]
    for path in paths:
        bad = copy.deepcopy(doc)
        node = bad
        for p in path:
            node = node[p]
        node["bogus_key"] = 1
        key = _dotted(path + ("bogus_key",))
        expect(bad, f"{key}: unknown key (known: ")


def test_duplicate_keys_are_refused(tmp_path):
    scene = tmp_path / "dup.yaml"
    scene.write_text("simulation:\n  switching: {T3: 0.1}\n  switching: {T3: 0.5}\n")
    with pytest.raises(InputError, match=r"line 3: duplicate key 'switching' \(first on line 2\)"):
        load_scene(scene)
    scene.write_text("levels: 1\n1: a\n1.0: b\n")  # equal keys written differently
    with pytest.raises(InputError, match="duplicate key 1.0"):
        load_scene(scene)
    # YAML merge keys may be overridden: that is what they are for
    scene.write_text("body:\n  <<: {kind: box, cells: [2, 1, 1]}\n  cells: [3, 1, 1]\nlevels: 0\n")
    assert load_scene(scene).body.cells == (3, 1, 1)


# --------------------------------------------------------------------------------- YAML safety

def test_alias_bomb_under_an_accepted_key_is_refused(tmp_path):
    # each anchor holds 9 copies of the one before: 9^9 numbers under simulation.fixed[8].vertices
    text = "simulation:\n  fixed:\n    - vertices: &v0 [0, 0, 0, 0, 0, 0, 0, 0, 0]\n"
    text += "".join(f"    - vertices: &v{i + 1} [{', '.join(['*v' + str(i)] * 9)}]\n" for i in range(8))
    scene = tmp_path / "bomb.yaml"
    scene.write_text(text)
    with pytest.raises(InputError, match=r"refused: line \d+: the document expands \(aliases followed\) to more "
                                         r"than 200000 nodes"):
        load_scene(scene)
    code, _, err = cli("schema", "--check", scene)
    assert_one_line_error(code, err, 2, "refused")


@pytest.mark.parametrize("text, fragment", [
    ("simulation: &s {damping: *s}\n", "a recursive alias"),
    ("a: &x [*x]\n", "a recursive alias"),
    ("simulation: " + "[" * 3000 + "]" * 3000 + "\n", "nested deeper than 32 levels"),
    ("simulation:\n  fixed: [" + ", ".join(["*a"] * 3) + "]\n", "not valid YAML"),
    ("body: [unclosed\n", "not valid YAML: line 2, column 1: expected ',' or ']'"),
    ("body:\n  kind: box\n size: [1, 1, 1]\n", "not valid YAML: line 3"),
    ("simulation: !!python/object:os.system {}\n", "not valid YAML"),
    ("? [a, b]\n: 1\n", "a mapping key must be a plain word or number"),
    ("levels: !!float body\n", "not valid YAML: a value cannot be read (could not convert string to float"),
    ("levels: !!int two\n", "not valid YAML"),
    ("? !!float key\n: 1\n", "not valid YAML"),
    ("body: !!binary '@@@'\n", "body: must be a mapping"),
    ("when: !!timestamp 2024-13-45\n", "not valid YAML"),
    ("when: !!timestamp body\n", "not valid YAML: a value cannot be read"),
])
def test_bad_yaml_is_refused_on_one_line(tmp_path, text, fragment):
    scene = tmp_path / "s.yaml"
    scene.write_text(text)
    with pytest.raises(InputError) as info:
        load_scene(scene)
    assert fragment in str(info.value) and "\n" not in str(info.value), str(info.value)


def test_yaml_numbers_like_1e6_are_floats_and_text_is_not_a_number(tmp_path):
    scene = tmp_path / "s.yaml"
    scene.write_text("stiffness: {kind: constant, youngs: 1e6}\nlevels: 0\nbody: {cells: [1, 1, 1]}\n")
    assert load_scene(scene).stiffness["youngs"] == 1e6
    scene.write_text("stiffness: {kind: constant, youngs: '1e6'}\n")
    with pytest.raises(InputError, match=r"stiffness\.youngs: must be a number .*got '1e6'"):
        load_scene(scene)


def test_only_regular_files_are_opened(tmp_path):
    import os
    fifo = tmp_path / "scene.yaml"
    os.mkfifo(fifo)  # opening it for reading would wait for a writer forever
    with pytest.raises(InputError, match=r"is a FIFO \(named pipe\), not a regular scene file"):
        load_scene(fifo)
    with pytest.raises(InputError, match="is a character device, not a regular scene file"):
        load_scene("/dev/null")
    with pytest.raises(InputError, match="is a directory, not a regular scene file"):
        load_scene(tmp_path)
    with pytest.raises(InputError, match="no such scene file"):
        load_scene(tmp_path / "none.yaml")
    code, _, err = cli("build", "--box", "--stiffness", fifo.with_name("stiff.yaml"), "--out", tmp_path / "x.npz")
    assert_one_line_error(code, err, 2, "no such stiffness file")
    os.mkfifo(tmp_path / "stiff.yaml")
    code, _, err = cli("build", "--box", "--stiffness", tmp_path / "stiff.yaml", "--out", tmp_path / "x.npz")
    assert_one_line_error(code, err, 2, "is a FIFO (named pipe), not a regular stiffness file")
    os.mkfifo(tmp_path / "mesh.obj")
    scene = tmp_path / "m.yaml"
    scene.write_text("body: {kind: mesh, path: mesh.obj}\nlevels: 0\n")
    with pytest.raises(InputError, match=r"body\.path: .*mesh\.obj is a FIFO \(named pipe\), not a regular mesh file"):
        load_scene(scene)


def test_oversized_and_binary_scene_files_are_refused(tmp_path):
    big = tmp_path / "big.yaml"
    with open(big, "wb") as fh:
        fh.truncate((4 << 20) + 1)  # sparse: nothing is written, and nothing must be read
    with pytest.raises(InputError, match=r"the scene file is 4194305 bytes; the limit is 4194304"):
        load_scene(big)
    binary = tmp_path / "bin.yaml"
    binary.write_bytes(b"levels: 1\n\xff\xfe\n")
    with pytest.raises(InputError, match=r"the scene file is not UTF-8 text \(byte 10\)"):
        load_scene(binary)
    empty = tmp_path / "empty.yaml"
    empty.write_text("# nothing\n")
    with pytest.raises(InputError, match="the scene file is empty"):
        load_scene(empty)


# ------------------------------------------------------------------------- resource limits

def test_box_leaf_limit_before_any_work_and_raising_it(monkeypatch):
    doc = {"body": {"kind": "box", "cells": [20, 20, 20]}, "levels": 2}  # 3.07M leaves
    msg = expect(doc, "scene: 48000 base tets x 8^2 = 3072000 leaves (~")
    assert "is above the limit of 2000000 leaves" in msg and "--max-leaves N" in msg and "GB" in msg
    assert scene_from_dict(doc, max_leaves=4_000_000).levels == 2
    monkeypatch.setenv(MAX_LEAVES_ENV, "4000000")
    assert scene_from_dict(doc).levels == 2
    monkeypatch.setenv(MAX_LEAVES_ENV, "many")
    expect(doc, f"${MAX_LEAVES_ENV} must be a positive integer, got 'many'")


def test_memory_above_the_machine_is_refused_even_with_a_raised_limit():
    doc = {"body": {"kind": "box", "cells": [2000, 2000, 2000]}, "levels": 2}
    with pytest.raises(InputError, match="needs more memory than this machine has"):
        scene_from_dict(doc, max_leaves=10 ** 15)


def test_cli_max_leaves_flag(tmp_path, monkeypatch):
    scene = tmp_path / "big.yaml"
    scene.write_text("body: {kind: box, cells: [20, 20, 20]}\nlevels: 2\n")
    code, _, err = cli("build", "--box", "--box-cells", 20, 20, 20, "--levels", 2, "--out", tmp_path / "x.npz")
    assert_one_line_error(code, err, 2, "above the limit of 2000000 leaves")
    code, _, err = cli("schema", "--check", scene)
    assert_one_line_error(code, err, 2, "3072000 leaves", "above the limit of 2000000 leaves")
    code, out, err = cli("schema", "--check", scene, "--max-leaves", 4000000)
    assert code == 0 and "valid scene 'big' (48000 base tets x 8^2 = 3072000 leaves" in out, err
    code, _, err = cli("schema", "--check", scene, "--max-leaves", 0)
    assert_one_line_error(code, err, 2, "--max-leaves must be a positive integer, got 0")


def test_voxel_grid_bounded_before_voxelising_and_tet_meshes_counted_before_subdividing(tmp_path, models_dir):
    doc = {"body": {"kind": "mesh", "path": str(models_dir / "bunny_6.6k.obj"), "cells_along_longest": 1024},
           "levels": 0}
    expect(doc, "scene: body.cells_along_longest: a voxel grid of up to 1024^3 = 1073741824 cells is above the limit")
    from tet_adaptive_ros.build import build_tree
    cfg = scene_from_dict({"body": {"kind": "tetmesh", "path": str(models_dir / "liver_sofa_tet596.msh")},
                           "levels": 1}, max_leaves=1000)
    with pytest.raises(InputError, match=r"^scene: \d+ base tets x 8\^1 = \d+ leaves .* above the limit of 1000"):
        build_tree(cfg, progress=False)


# ------------------------------------------------------------------------------- SimConfig

def test_simconfig_defaults_are_the_schemas():
    cfg, from_block = SimConfig(), sim_config_from_dict({})
    from tet_adaptive_ros.schema.simulation import Simulation
    default = Simulation()
    for attr, (_, _, path) in FLAT_FIELDS.items():
        value = default
        for key in path:
            value = getattr(value, key)
        if attr == "ground_enabled":
            value = False
        got, got2 = getattr(cfg, attr), getattr(from_block, attr)
        if attr == "gravity":
            assert np.array_equal(got, value) and np.array_equal(got2, value)
        else:
            assert got == value == got2, attr
    assert cfg.T3 == 0.1 and cfg.kelvin_voigt == 1e-4 and cfg.max_rate_ratio == 8 and cfg.min_dwell == 10


def test_shipped_simulation_blocks():
    box = sim_config_from_dict(load_scene(SCENES / "box.yaml").simulation)
    assert [f.name for f in box.fixed] == ["wall"] and box.fixed[0].region.shape == "box"
    assert box.fixed[0].region.params == {"min": [-1.0, -1.0, -1.0], "max": [1e-6, 1.0, 1.0]}
    assert np.array_equal(box.gravity, [0.0, 0.0, -9.81]) and box.gravity.dtype == np.float64
    bunny = sim_config_from_dict(load_scene(SCENES / "bunny.yaml", variables={"mesh": "b.obj"}).simulation)
    assert bunny.ground_enabled and bunny.ground_z is None and bunny.friction == 0.6
    arm = sim_config_from_dict(load_scene(SCENES / "armadillo.yaml", variables={"mesh": "a.obj"}).simulation)
    assert [h.name for h in arm.handles] == ["left_hand", "right_hand"]
    assert arm.handles[0].region.params == {"center": [-0.074, -0.030, 0.164], "radius": 0.015}
    assert arm.handles[0].force.tolist() == [-0.5, 0.0, 0.0] and arm.handles[1].torque.tolist() == [0.0, 0.0, 0.0]
    liver = sim_config_from_dict(load_scene(SCENES / "liver.yaml", variables={"mesh": "l.msh"}).simulation)
    assert liver.fixed[0].region.shape == "box" and liver.fixed[0].region.params["min"] == [-1.0, -1.0, 0.13]
    assert liver.ground_enabled and [h.name for h in liver.handles] == ["probe"]
    # unnamed regions are named by their place, as before
    cfg = sim_config_from_dict({"fixed": [{"vertices": [0]}], "handles": [SPHERE]})
    assert cfg.fixed[0].name == "fixed0" and cfg.handles[0].name == "handles0"
    assert cfg.fixed[0].vertices.dtype == np.int64


def test_every_simconfig_assignment_is_validated():
    cfg = SimConfig()
    cfg.mass_damping = 40.0
    cfg.T3 = 0.25
    cfg.gravity = [0, 0, -1]
    assert cfg.mass_damping == 40.0 and cfg.T3 == 0.25 and isinstance(cfg.gravity, np.ndarray)
    for attr, value, message in [
        ("T3", -1, "simulation.switching.T3: must be a number in [0, 1e6], got -1"),
        ("mass_damping", NAN, "simulation.damping.mass: must be a number"),
        ("max_rate_ratio", 6, "simulation.multirate.max_ratio: must be an integer power of 2"),
        ("multirate", "yes", "simulation.multirate.enabled: must be true or false, got 'yes'"),
        ("ground_enabled", 1, "simulation.ground.enabled: must be true or false, got 1"),
        ("gravity", [0, 0], "simulation.gravity: must be a list of 3 numbers"),
        ("mode", "fast", "simulation.mode: must be one of adaptive, finest, level"),
        ("handles", [5], "simulation.handles[0]: must be a RegionSpec, got 5"),
    ]:
        with pytest.raises(InputError) as info:
            setattr(cfg, attr, value)
        assert str(info.value).startswith(message), str(info.value)
    with pytest.raises(InputError, match="duplicate handle name 'a'"):
        cfg.handles = [RegionSpec("a", vertices=np.array([0])), RegionSpec("a", vertices=np.array([1]))]
    with pytest.raises(InputError, match="simulation.switching.T3"):
        SimConfig(T3=INF)
    with pytest.raises(AttributeError):
        cfg.T4 = 1.0


def test_to_dict_round_trips():
    block = copy.deepcopy(FULL_DOCS[0]["simulation"])
    cfg = sim_config_from_dict(block)
    again = sim_config_from_dict(json.loads(json.dumps(cfg.to_dict())))
    for attr in FLAT_FIELDS:
        a, b = getattr(cfg, attr), getattr(again, attr)
        assert np.array_equal(a, b) if isinstance(a, np.ndarray) else a == b, attr
    for name in ("fixed", "handles"):
        for r1, r2 in zip(getattr(cfg, name), getattr(again, name)):
            assert r1.name == r2.name and np.array_equal(r1.force, r2.force)
            assert (r1.region is None and np.array_equal(r1.vertices, r2.vertices)
                    or r1.region.shape == r2.region.shape and r1.region.params == r2.region.params)


def test_validate_sim_update_for_run_time_changes():
    cfg = sim_config_from_dict({"switching": {"T3": 0.1, "min_dwell": 5}, "handles": [dict(SPHERE, name="tip")]})
    new = validate_sim_update(cfg, {"switching": {"T3": 0.3}})
    assert new.T3 == 0.3 and new.min_dwell == 5 and [h.name for h in new.handles] == ["tip"]
    assert cfg.T3 == 0.1  # the current config is untouched
    assert validate_sim_update({"cfl": 0.4}, {"guard": {"max_retries": 2}}).max_retries == 2
    for change, message in [({"switching": {"T3": -0.1}}, "simulation.switching.T3: must be a number"),
                            ({"switching": {"T4": 1}}, "simulation.switching.T4: unknown key"),
                            ({"switching": 0.3}, "simulation.switching: must be a mapping, got 0.3"),
                            (["T3"], "simulation: a change must be a mapping")]:
        with pytest.raises(InputError) as info:
            validate_sim_update(cfg, change)
        assert str(info.value).startswith(message), str(info.value)


def test_check_wrench():
    f, t = check_wrench([1, 2, 3])
    assert f.dtype == np.float64 and f.tolist() == [1, 2, 3] and t.tolist() == [0, 0, 0]
    for force, message in [("down", "handle.force: must be three"), ([1, 2], "must be three finite numbers"),
                           ([1, NAN, 0], "must be three finite numbers"), ([[1, 2, 3]], "must be three finite")]:
        with pytest.raises(InputError, match=message):
            check_wrench(force)
    with pytest.raises(InputError, match=r"handle\.force: magnitude 1e\+07 is above the limit 1e\+06"):
        check_wrench([1e7, 0, 0], max_force=1e6)
    with pytest.raises(InputError, match=r"tip\.torque: magnitude 5 is above the limit 4"):
        check_wrench([0, 0, 1], [3, 4, 0], max_force=4, where="tip")


def test_the_simulator_takes_only_validated_settings():
    from tet_adaptive_ros.build import build_tree
    from tet_adaptive_ros.sim import Simulator
    tree, _ = build_tree(scene_from_dict({"body": {"kind": "box", "cells": [2, 1, 1]}, "levels": 0}), progress=False)
    with pytest.raises(InputError, match=r"^simulation\.switching\.T4: unknown key"):
        Simulator(tree, {"switching": {"T4": 1.0}})
    sim = Simulator(tree, {"fixed": [{"box": {"min": [-1, -1, -1], "max": [1e-6, 1, 1]}}],
                           "handles": [{"name": "tip", "shape": "sphere", "center": [0.4, 0.05, 0.05], "radius": 0.1}]})
    with pytest.raises(InputError, match="simulation.switching.T3"):
        sim.config.T3 = NAN
    # handle commands: the same check as the node's (three finite numbers), one line, no traceback
    for force, message in [("down", "handle 'tip'.force: must be three numbers, got 'down'"),
                           ([0, 1], "handle 'tip'.force: must be three finite numbers, got [0, 1]"),
                           ([0, NAN, 1], "handle 'tip'.force: must be three finite numbers")]:
        with pytest.raises(InputError) as info:
            sim.set_handle_force("tip", force)
        assert str(info.value).startswith(message), str(info.value)
    with pytest.raises(InputError, match=r"^handle 'tip'\.torque: must be three finite numbers"):
        sim.set_handle_force("tip", [0, 0, 1], torque=[INF, 0, 0])
    sim.set_handle_force("tip", [0, 0, -1.0])


# ------------------------------------------------------------------------------ node params

def test_node_params_schema():
    p = node_params({})
    assert (p.publish_rate_hz, p.sim_rate_hz, p.frame_id, p.color_by, p.command_timeout_s,
            p.front_wireframe_rate_hz, p.record_mesh_rate_hz) == (30.0, 60.0, "world", "youngs", 0.5, 2.0, 10.0)
    table = {r["name"]: r for r in parameter_table()}
    assert table["publish_rate_hz"]["type"] == "double" and table["publish_rate_hz"]["runtime"]
    assert table["tree_file"]["type"] == "string" and not table["tree_file"]["runtime"]
    assert table["color_by"]["choices"] == ["youngs", "level", "strain"]
    assert table["numba_threads"]["type"] == "integer" and table["publish_clock"]["type"] == "bool"
    assert update_params(p, {"T3": 0.2, "color_by": "strain"}).color_by == "strain"
    with pytest.raises(InputError, match="tree_file: cannot change while the node runs"):
        update_params(p, {"tree_file": "other.npz"})
    with pytest.raises(InputError, match=r"^publish_rate_hz: must be a number in \[0.5, 240\] \(Hz\), got 1000"):
        update_params(p, {"publish_rate_hz": 1000})
    with pytest.raises(InputError, match="colour_by: unknown parameter"):
        update_params(p, {"colour_by": "level"})
    with pytest.raises(InputError, match=r"^color_by: must be one of youngs, level, strain"):
        node_params({"color_by": "red"})


def test_node_params_agree_with_the_nodes_table():
    node_params_module = pytest.importorskip("tet_adaptive_ros.node_params")
    theirs = {p.name: p for p in node_params_module.PARAMETERS}
    mine = {r["name"]: r for r in parameter_table()}
    assert set(theirs) == set(mine)
    kinds = {"double": "double", "int": "integer", "bool": "bool", "string": "string"}
    for name, p in theirs.items():
        r = mine[name]
        assert (kinds[p.kind], p.default, p.runtime) == (r["type"], r["default"], r["runtime"]), name
        if p.lo is not None:
            assert (p.lo, p.hi) == (r["min"], r["max"]), name
        if p.choices:
            assert list(p.choices) == r["choices"], name


# ------------------------------------------------------------------------------------ docs

def test_docs_come_from_the_declarations():
    rows = sections()
    sim = {r.key: r for r in rows["simulation"]}
    t3 = sim["simulation.switching.T3"]
    assert (t3.type, t3.range, t3.default) == ("number", "in [0, 1e6]", "0.1")
    assert sim["simulation.damping.kelvin_voigt"].unit == "s"
    assert sim["simulation.handles[].radius"].unit == "m"
    assert sim["simulation.handles[].force"].default == "[0, 0, 0]"
    assert sim["simulation.mode"].type == "adaptive | finest | level"
    scene = {r.key: r for r in rows["scene"]}
    assert scene["body.cells"].default == "[16, 4, 4]" and "kind: box" in scene["body.cells"].description
    assert scene["stiffness.youngs_start"].default == "required"
    assert {"rest_positions", "C", "meta"} <= {r.key for r in rows["tree"]}
    node = {r.key for r in rows["node"]}
    assert set(NodeParams.__fields__) == node
    # every documented default is the one SimConfig uses
    cfg = SimConfig()
    for attr, (_, _, path) in FLAT_FIELDS.items():
        key = "simulation." + ".".join(path)
        if attr in ("ground_enabled", "ground_z", "duration", "gravity"):
            continue
        from tet_adaptive_ros.schema.types import fmt_number
        value = getattr(cfg, attr)
        want = str(value).lower() if isinstance(value, bool) else value if isinstance(value, str) else fmt_number(value)
        assert sim[key].default == want, key


def test_readme_holds_the_generated_tables():
    text = (REPO / "README.md").read_text(encoding="utf-8")
    begin, end = "<!-- schema:begin (tet-adaptive schema --readme) -->", "<!-- schema:end -->"
    assert begin in text and end in text
    shown = text.split(begin)[1].split(end)[0].strip()
    assert shown == readme_section().strip(), "README schema tables are stale: paste `tet-adaptive schema --readme`"


def test_schema_command_formats(tmp_path):
    code, out, err = cli("schema")
    assert code == 0 and "simulation.switching.T3: number, in [0, 1e6], default 0.1" in out
    assert "# Tree file members (.npz)" in out and "publish_rate_hz" in out
    code, out, _ = cli("schema", "simulation", "--format", "json")
    data = json.loads(out)
    assert list(data) == ["simulation"] and any(r["key"] == "simulation.cfl" for r in data["simulation"])
    code, out, _ = cli("schema", "scene", "--format", "markdown")
    assert out.startswith("## Scene file") and "| `levels` | integer | in [0, 4] |  | 2 |" in out
    code, _, err = cli("schema", "scenery")
    assert_one_line_error(code, err, 2, "schema: unknown section 'scenery'")
    code, out, _ = cli("schema", "--readme")
    assert code == 0 and out.strip() == readme_section().strip()
    assert math.isfinite(len(out))


def test_schema_refuses_options_its_output_does_not_take(tmp_path):
    """``--readme --format json`` printed the markdown tables; every option the chosen output ignores is refused."""
    code, out, err = cli("schema", "--readme", "--format", "json")
    assert_one_line_error(code, err, 2, "--readme prints the README's markdown tables", "--format json",
                          "tet-adaptive schema --format json")
    assert out == ""
    code, out, _ = cli("schema", "--readme", "--format", "markdown")   # what it prints anyway: fine
    assert code == 0 and out.strip() == readme_section().strip()
    scene = tmp_path / "s.yaml"
    scene.write_text("body: {kind: box, cells: [1, 1, 1]}\nlevels: 0\n")
    for args, text in ((("--readme", "scene"), "it takes no SECTION (got scene)"),
                       (("--check", scene, "--format", "json"), "--check prints one line: it takes no --format json"),
                       (("--check", scene, "simulation"), "it takes no SECTION"),
                       (("--check", scene, "--readme"), "not both"),
                       (("--mesh", scene), "--mesh fills ${mesh} in a scene given to --check")):
        code, out, err = cli("schema", *args)
        assert_one_line_error(code, err, 2, text)
        assert out == ""


def test_damaged_voxel_stiffness_files_are_one_line_errors(tmp_path):
    from tet_adaptive_ros.material import stiffness_from_dict
    np.save(tmp_path / "v.npy", np.full((3, 3, 3), 1e5))
    raw = (tmp_path / "v.npy").read_bytes()
    rng = np.random.default_rng(1)
    cases = [raw[:n] for n in (0, 5, 40, 100, len(raw) - 8)]
    for _ in range(40):
        b = bytearray(raw)
        i = int(rng.integers(8, 128))
        b[i:i + 4] = bytes(rng.integers(0, 256, 4).tolist())
        cases.append(bytes(b))
    cases.append(raw.replace(b"'descr': '<f8'", b"'descr': '|O' "))
    for data in cases:
        (tmp_path / "bad.npy").write_bytes(data)
        try:
            stiffness_from_dict({"kind": "voxel", "file": str(tmp_path / "bad.npy"), "bounds": [[0, 0, 0], [1, 1, 1]]})
        except InputError as exc:
            assert "\n" not in str(exc) and "voxel stiffness file" in str(exc), str(exc)
    big = tmp_path / "big.npy"
    with open(big, "wb") as fh:
        np.lib.format.write_array_header_1_0(fh, {"descr": "<f8", "fortran_order": False, "shape": (512, 512, 512)})
    with pytest.raises(InputError, match="has 134217728 cells; 1..16777216 are read"):
        stiffness_from_dict({"kind": "voxel", "file": str(big), "bounds": [[0, 0, 0], [1, 1, 1]]})


def test_check_of_a_scene_whose_mesh_does_not_exist_is_an_error_as_build_gives(tmp_path):
    """A scene with a missing mesh was a 'valid scene' to schema --check (exit 0); build refused it."""
    scenes = Path(__file__).resolve().parents[1] / "config" / "scenes"
    missing = tmp_path / "nonexistent.obj"
    for args in (("schema", "--check", scenes / "bunny.yaml", "--mesh", missing),
                 ("build", scenes / "bunny.yaml", "--mesh", missing, "--out", tmp_path / "x.npz", "--no-progress")):
        code, out, err = cli(*args)
        assert_one_line_error(code, err, 2, f"{missing}: no such mesh file")
        assert out == ""


def test_settings_without_effect_are_named_only_where_set():
    """Implicit-only keys under explicit, level with mode finest, ...: valid, ignored, and said by no one."""
    from tet_adaptive_ros.sim.config import ineffective_settings

    implicit_keys = {"steps_per_frame": 4, "newton_iterations": 7, "newton_tolerance": 1e-4, "cg_tolerance": 1e-4,
                     "cg_max_iterations": 50}
    found = ineffective_settings({"integrator": {"type": "explicit", **implicit_keys}, "mode": "finest", "level": 1})
    assert [t.split(":")[0] for t in found] == [f"simulation.integrator.{k}" for k in implicit_keys] + [
        "simulation.level"]
    assert found[0] == ("simulation.integrator.steps_per_frame: has no effect with integrator.type explicit "
                        "(the implicit integrator's setting)")
    assert "mode finest" in found[-1]
    assert ineffective_settings({"integrator": {"steps_per_frame": 4}})[0].startswith(
        "simulation.integrator.steps_per_frame: ")   # explicit by default
    # the same keys where they act, and defaults never
    for doc in ({}, None, {"integrator": {"type": "implicit", **implicit_keys}}, {"mode": "level", "level": 1},
                {"mode": "adaptive", "level": 1}, {"mode": "finest"}, {"integrator": "implicit", "multirate": False},
                {"switching": {"indicator": "residual", "residual_tol": 1e-3}}, {"ground": {"z": 0.0}},
                {"ground": False}, {"mode": "finest", "switching": {"max_bounds_gap": 0.2, "stress_offset": False}}):
        assert ineffective_settings(doc) == [], doc
    assert ineffective_settings({"integrator": "implicit", "multirate": {"max_ratio": 4}}) == [
        "simulation.multirate.max_ratio: has no effect with integrator.type implicit (every tet takes every step)"]
    assert ineffective_settings({"mode": "level", "switching": {"T3": 0.2, "min_dwell": 3}}) == [
        f"simulation.switching.{k}: has no effect with mode level (the front is pinned; switching acts in mode "
        f"adaptive)" for k in ("T3", "min_dwell")]
    assert ineffective_settings({"switching": {"residual_tol": 1e-3}})[0].startswith(
        "simulation.switching.residual_tol: has no effect with switching.indicator strain")
    assert ineffective_settings({"ground": {"enabled": False, "friction": 0.2}}) == [
        "simulation.ground.friction: has no effect with ground.enabled false (there is no ground plane)"]
    with pytest.raises(InputError, match="simulation.level"):
        ineffective_settings({"level": -1})


def test_schema_check_warns_about_settings_without_effect(tmp_path):
    from tet_adaptive_ros.sim.config import ineffective_settings

    scene = tmp_path / "explicit.yaml"
    scene.write_text("body: {kind: box, size: [0.2, 0.05, 0.05], cells: [4, 1, 1]}\nlevels: 1\n"
                     "simulation:\n  integrator: {type: explicit, steps_per_frame: 4, newton_iterations: 7}\n"
                     "  mode: finest\n  level: 1\n")
    code, out, err = cli("schema", "--check", scene)
    assert code == 0 and "valid scene" in out, err
    assert err.splitlines() == ["tet-adaptive: warning: " + t for t in ineffective_settings(
        {"integrator": {"type": "explicit", "steps_per_frame": 4, "newton_iterations": 7}, "mode": "finest",
         "level": 1})], err
    assert len(err.splitlines()) == 3
    scene.write_text("body: {kind: box, size: [0.2, 0.05, 0.05], cells: [4, 1, 1]}\nlevels: 1\n"
                     "simulation: {integrator: {type: implicit, steps_per_frame: 4}, mode: level, level: 1}\n")
    code, out, err = cli("schema", "--check", scene)
    assert code == 0 and err == "", err
