"""The tree-file validator: each corruption of issue 9 is a one-line TreeFileError (exit 3).

The message names the member and the index, also when the file's hash was recomputed (a
hand-edited file), and nothing is decompressed before the zip directory and the headers are checked.

Helpers here (``small_tree``, ``read_members``, ``write_members``) are reused by the fuzz tests.
"""

import io
import json
import os
import tracemalloc
import zipfile
from contextlib import redirect_stderr, redirect_stdout
from dataclasses import fields

import numpy as np
import pytest

from tet_adaptive_ros.build import build_tree
from tet_adaptive_ros.cli import main
from tet_adaptive_ros.errors import TreeFileError
from tet_adaptive_ros.scene import scene_from_dict
from tet_adaptive_ros.schema.limits import MAX_LEAVES_ENV
from tet_adaptive_ros.tree import _TRIU, TetTree, load_tree, save_tree

#: 2 x 1 x 1 cubes (12 base tets), 1 level: 108 tets; a stiff region makes coarse C and valid ranges
#: non-trivial, and the simulation block has a handle and a fixed wall
SMALL_SCENE = {
    "name": "small", "levels": 1,
    "body": {"kind": "box", "size": [0.2, 0.1, 0.1], "cells": [2, 1, 1]},
    "stiffness": {"kind": "regions", "youngs": 1e5, "poisson": 0.3, "density": 1000,
                  "regions": [{"name": "hard", "shape": "box", "min": [0.13, -1, -1], "max": [1, 1, 1],
                               "youngs": 1e6}]},
    "simulation": {"fixed": [{"name": "wall", "box": {"min": [-1, -1, -1], "max": [1e-6, 1, 1]}}],
                   "handles": [{"name": "tip", "shape": "sphere", "center": [0.2, 0.05, 0.05], "radius": 0.03}]},
}


def make_small_tree():
    """Build the small tree (a fresh TetTree)."""
    tree, _ = build_tree(scene_from_dict(SMALL_SCENE), progress=False)
    return tree


@pytest.fixture(scope="module")
def small_tree():
    return make_small_tree()


@pytest.fixture(scope="module")
def tree_file(small_tree, tmp_path_factory):
    path = tmp_path_factory.mktemp("tree") / "small.tree.npz"
    save_tree(small_tree, path)
    return path


@pytest.fixture(autouse=True)
def _restore_leaf_limit():
    # the CLI's --max-leaves sets the environment variable for the process: undo it after each test
    before = os.environ.pop(MAX_LEAVES_ENV, None)
    yield
    os.environ.pop(MAX_LEAVES_ENV, None)
    if before is not None:
        os.environ[MAX_LEAVES_ENV] = before


def read_members(path):
    """Every member of a tree file as numpy arrays (meta, stiffness, simulation as 0-d text)."""
    with np.load(path, allow_pickle=False) as npz:
        return {k: npz[k] for k in npz.files}


def rehash(data):
    """Compute the content hash the loader would for these members (None if they make no tree)."""
    try:
        if data["C"].dtype.kind != "f":
            return None
        C = np.empty((len(data["C"]), 6, 6))
        C[:, _TRIU[0], _TRIU[1]] = data["C"]
        C[:, _TRIU[1], _TRIU[0]] = data["C"]
        kw = {f.name: np.ascontiguousarray(data[f.name]) for f in fields(TetTree)
              if f.name not in ("C", "stiffness", "simulation", "content_hash")}
        kw = {k: v.astype(v.dtype.newbyteorder("=")) for k, v in kw.items()}
        tree = TetTree(**kw, C=C, stiffness=str(data["stiffness"]), simulation=str(data.get("simulation", "{}")))
        return tree.compute_hash()
    except Exception:  # noqa: BLE001 - members that cannot make a tree keep the old hash
        return None


def write_members(path, data, recompute_hash=True):
    """Write members as a tree file; with ``recompute_hash`` the meta's hash matches them (a hand edit)."""
    data = dict(data)
    if recompute_hash and "meta" in data:
        try:
            meta = json.loads(str(data["meta"]))
        except ValueError:
            meta = None
        digest = rehash(data)
        if isinstance(meta, dict) and digest is not None:
            meta["content_hash"] = digest
            data["meta"] = np.array(json.dumps(meta))
    with open(path, "wb") as fh:
        np.savez_compressed(fh, **data)
    return path


def cli(*args):
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        code = main([str(a) for a in args])
    return code, out.getvalue(), err.getvalue()


def expect_tree_error(path, *fragments):
    """load_tree fails with one line holding every fragment; ``tet-adaptive info`` exits 3 with it."""
    with pytest.raises(TreeFileError) as info:
        load_tree(path)
    msg = str(info.value)
    assert "\n" not in msg and "content hash mismatch" not in msg, msg
    for f in fragments:
        assert f in msg, msg
    code, _, err = cli("info", path)
    assert code == 3 and err.count("\n") == 1 and err.startswith("tet-adaptive: error: "), err
    return msg


def edited(tree_file, tmp_path, change, name="edited.npz", recompute_hash=True):
    data = read_members(tree_file)
    change(data)
    return write_members(tmp_path / name, data, recompute_hash)


def _set(member, index, value, dtype=None):
    def change(d):
        a = d[member].copy() if dtype is None else d[member].astype(dtype)
        a[index] = value
        d[member] = a
    return change


# --------------------------------------------------------------------------- the list

def test_round_trip_is_exact_and_the_validator_accepts_it(small_tree, tree_file):
    back = load_tree(tree_file)
    for f in fields(TetTree):
        a, b = getattr(back, f.name), getattr(small_tree, f.name)
        assert (np.array_equal(a, b) and a.dtype == b.dtype) if isinstance(a, np.ndarray) else a == b, f.name
    assert np.isfinite(back.valid_range).any(), "the small tree should have finite valid ranges"


def test_empty_render_mesh(tree_file, tmp_path):
    def change(d):
        L = len(d["level_offsets"]) - 1
        d["render_positions"] = np.zeros((0, 3))
        d["render_faces"] = np.zeros((0, 3), dtype=np.int32)
        d["render_tet"] = np.zeros((0, L), dtype=np.int32)
        d["render_bary"] = np.zeros((0, L, 4))
    expect_tree_error(edited(tree_file, tmp_path, change), "'render_positions'", "the render mesh is empty")


@pytest.mark.parametrize("meta, fragments", [
    (np.array(5), ["missing or unreadable 'meta' record"]),
    (np.array("[1, 2]"), ["'meta': must be a JSON object, got list"]),
    (np.array("{not json"), ["'meta': is not valid JSON"]),
    (np.array(json.dumps({"format": "tet_adaptive_tree", "version": 1, "content_hash": "x" * 64})),
     ["'meta': meta.content_hash: must be 64 lowercase hex digits"]),
    (np.array(json.dumps({"format": "tet_adaptive_tree", "version": True, "content_hash": "0" * 64})),
     ["version True is not supported"]),
    (np.array(json.dumps({"format": "tet_adaptive_tree", "version": 1, "content_hash": "0" * 64, "by": "me"})),
     ["'meta': meta.by: unknown key"]),
    (np.array(json.dumps({"format": "tet_adaptive_tree", "version": 1})), ["'meta': meta.content_hash: is required"]),
])
def test_meta_of_the_wrong_type(tree_file, tmp_path, meta, fragments):
    def change(d):
        d["meta"] = meta
    expect_tree_error(edited(tree_file, tmp_path, change, recompute_hash=False), *fragments)


@pytest.mark.parametrize("member, value, fragments", [
    ("stiffness", np.array("[1, 2]"), ["'stiffness': must be a JSON object, got list"]),
    ("stiffness", np.arange(3), ["'stiffness': must be a text scalar, got dtype int64 shape (3,)"]),
    ("stiffness", np.array(json.dumps({"kind": "constant", "youngs": "soft"})),
     ["'stiffness': stiffness.youngs: must be a number in [1, 1e12] (Pa), got 'soft'"]),
    ("stiffness", np.array(json.dumps({"kind": "regions", "regions": [
        {"shape": "sphere", "center": [0, 0, 0], "radius": -1, "youngs": 1e5}]})),
     ["'stiffness': stiffness.regions[0].radius: must be a number in (0, 10000] (m), got -1"]),
    ("stiffness", np.array("[" * 100000 + "]" * 100000), ["'stiffness': is not valid JSON"]),
    ("simulation", np.array(json.dumps({"switching": {"T4": 0.1}})),
     ["'simulation': simulation.switching.T4: unknown key"]),
    ("simulation", np.array(json.dumps({"handles": [{"name": "tip", "shape": "sphere", "center": [0, 0, 0],
                                                     "radius": -0.01}]})),
     ["'simulation': simulation.handles[0].radius: must be a number in (0, 10000] (m), got -0.01"]),
    ("simulation", np.array('{"gravity": [0, 0, NaN]}'), ["'simulation': simulation.gravity[2]: must be a number"]),
])
def test_embedded_descriptions_are_validated_by_the_scene_schema(tree_file, tmp_path, member, value, fragments):
    def change(d):
        d[member] = value
    expect_tree_error(edited(tree_file, tmp_path, change), *fragments)


def test_out_of_range_fine_vertices_and_levels(small_tree, tree_file, tmp_path):
    V = len(small_tree.rest_positions)
    expect_tree_error(edited(tree_file, tmp_path, _set("tet_fine_vertices", (3, 6), V + 7)),
                      "'tet_fine_vertices'[3, 6]", f"vertex id {V + 7} is outside [0, {V})")
    expect_tree_error(edited(tree_file, tmp_path, _set("tet_fine_vertices", (3, 6), 2)),
                      "'tet_fine_vertices'[3, 6]", "is not the level-1 midpoint of edge")
    expect_tree_error(edited(tree_file, tmp_path, _set("tet_level", 50, 7)), "'tet_level'[50]",
                      "is 7, but level_offsets put tet 50 in level 1")
    expect_tree_error(edited(tree_file, tmp_path, _set("tet_level", 50, -3)), "'tet_level'[50]")


def test_huge_C_and_tiny_density(tree_file, tmp_path):
    expect_tree_error(edited(tree_file, tmp_path, _set("C", (4, 0), 1e30)), "'C'[4, 0, 0]",
                      "1e+30 is non-finite or outside +-1e+16 Pa")
    expect_tree_error(edited(tree_file, tmp_path, _set("density", 9, 1e-30)), "'density'[9]",
                      "1e-30 is outside [1, 100000] kg/m^3")
    expect_tree_error(edited(tree_file, tmp_path, _set("density", 9, 0.0)), "'density'[9]")


@pytest.mark.parametrize("member, dtype, fragment", [
    ("rest_positions", np.float16, "'rest_positions': has dtype float16, expected float64"),
    ("rest_positions", np.float32, "'rest_positions': has dtype float32, expected float64"),
    ("level_offsets", np.uint64, "'level_offsets': has dtype uint64, expected int64"),
    ("tets", np.int64, "'tets': has dtype int64, expected int32"),
    ("C", np.complex128, "'C': has dtype complex128, expected float64"),
    ("C", "<U24", "'C': has dtype <U24, expected float64"),
    ("youngs", bool, "'youngs': has dtype bool, expected float64"),
])
def test_wrong_dtypes_are_refused_from_the_header(tree_file, tmp_path, member, dtype, fragment):
    def change(d):
        d[member] = d[member].astype(dtype)
    expect_tree_error(edited(tree_file, tmp_path, change), fragment)


def test_big_endian_members_are_the_one_stated_cast(small_tree, tree_file, tmp_path):
    def change(d):
        for k in ("rest_positions", "tets", "C", "level_offsets"):
            d[k] = d[k].astype(d[k].dtype.newbyteorder(">"))
    back = load_tree(edited(tree_file, tmp_path, change, recompute_hash=False))
    assert back.content_hash == small_tree.content_hash
    assert back.rest_positions.dtype == np.float64 and back.rest_positions.dtype.isnative
    assert np.array_equal(back.C, small_tree.C) and np.array_equal(back.tets, small_tree.tets)


def test_fifo_and_other_non_files(tmp_path):
    fifo = tmp_path / "tree.npz"
    os.mkfifo(fifo)
    expect_tree_error(fifo, "is a FIFO (named pipe), not a regular tree file")
    expect_tree_error("/dev/zero", "is a character device, not a regular tree file")
    expect_tree_error(tmp_path, "is a directory, not a regular tree file")
    code, _, err = cli("run", fifo)
    assert code == 3 and "FIFO" in err


def test_children_that_are_not_a_tree(small_tree, tree_file, tmp_path):
    kids = small_tree.tet_children

    def swap(d):
        a = d["tet_children"].copy()
        a[0, 0], a[1, 0] = kids[1, 0], kids[0, 0]  # two parents exchange a child: parent links disagree
        d["tet_children"] = a
    expect_tree_error(edited(tree_file, tmp_path, swap), "'tet_children'[0, 0]", "names 1 as its parent, not 0")

    def twice(d):
        a, p = d["tet_children"].copy(), d["tet_parent"].copy()
        a[0, 1] = a[0, 0]  # one child listed twice, another orphaned
        p[kids[0, 1]] = 5
        d["tet_children"], d["tet_parent"] = a, p
    expect_tree_error(edited(tree_file, tmp_path, twice), "'tet_")

    def leaf_kids(d):
        a = d["tet_children"].copy()
        a[100, 3] = 20
        d["tet_children"] = a
    expect_tree_error(edited(tree_file, tmp_path, leaf_kids), "'tet_children'[100, 3]", "a leaf has no children")

    def wrong_split(d):
        c = d["child_diagonal"].copy()
        c[2] = (c[2] + 1) % 3
        d["child_diagonal"] = c
    expect_tree_error(edited(tree_file, tmp_path, wrong_split), "'tet_children'[2, 4]", "not the split")


def test_parent_links_to_nowhere(tree_file, tmp_path):
    expect_tree_error(edited(tree_file, tmp_path, _set("tet_parent", 17, 99999)), "'tet_parent'[17]",
                      "is 99999; a level-1 tet's parent is a level-0 tet in [0, 12)")
    expect_tree_error(edited(tree_file, tmp_path, _set("tet_parent", 3, 0)), "'tet_parent'[3]",
                      "a level-0 tet's parent is -1")
    expect_tree_error(edited(tree_file, tmp_path, _set("tet_parent", 17, 30)), "'tet_parent'[17]")


def test_vertex_parent_edges_out_of_range_and_vertices_off_their_edges(small_tree, tree_file, tmp_path):
    V = len(small_tree.rest_positions)
    v = int(np.flatnonzero(small_tree.vertex_level == 1)[0])
    expect_tree_error(edited(tree_file, tmp_path, _set("vertex_parent_edge", (v, 0), V + 5)),
                      f"'vertex_parent_edge'[{v}]", "is not an edge of two distinct vertices")
    expect_tree_error(edited(tree_file, tmp_path, _set("vertex_parent_edge", (v, 0), -4)),
                      f"'vertex_parent_edge'[{v}]")
    expect_tree_error(edited(tree_file, tmp_path, _set("vertex_parent_edge", (0, 0), 3)),
                      "'vertex_parent_edge'[0, 0]", "a level-0 vertex has no parent edge")
    expect_tree_error(edited(tree_file, tmp_path, _set("rest_positions", (v, 2), 0.5)),
                      f"'rest_positions'[{v}]", "is not the midpoint of its parent edge")
    expect_tree_error(edited(tree_file, tmp_path, _set("vertex_level", 0, 1)), "'vertex_level'[")


@pytest.mark.parametrize("member, index, value, fragment", [
    ("tets", (5, 0), -1, "'tets'[5, 0]: vertex id -1 is outside"),
    ("tets", (5, 0), -3, "'tets'[5, 0]: vertex id -3 is outside"),
    ("tet_children", (0, 0), -20, "'tet_children'[0, 0]: -20 is outside level 1"),
    ("render_tet", (0, 1), -1, "'render_tet'[0, 1]: is -1, not a level-1 tet"),
    ("render_faces", (0, 0), -1, "'render_faces'[0, 0]: vertex id -1 is outside"),
    ("tet_fine_vertices", (0, 5), -2, "'tet_fine_vertices'[0, 5]: vertex id -2 is outside"),
])
def test_negative_indices_do_not_wrap_around(tree_file, tmp_path, member, index, value, fragment):
    expect_tree_error(edited(tree_file, tmp_path, _set(member, index, value)), fragment)


def test_valid_range_order_and_magnitudes(tree_file, tmp_path):
    expect_tree_error(edited(tree_file, tmp_path, _set("valid_range", (1, 2), [0.5, -0.5])),
                      "'valid_range'[1, 2]: [0.5, -0.5]",
                      "must satisfy lo <= 0 <= hi")
    expect_tree_error(edited(tree_file, tmp_path, _set("valid_range", (1, 2, 1), 1e290)), "'valid_range'[1, 2, 1]",
                      "1e+290 is outside [-1, 1]")
    expect_tree_error(edited(tree_file, tmp_path, _set("valid_range", (1, 2, 1), np.nan)), "'valid_range'[1, 2, 1]",
                      "is NaN")


@pytest.mark.parametrize("member, index, value, fragment", [
    ("youngs", 4, -1e5, "'youngs'[4]: -100000.0 is outside [1, 1e+12] Pa"),
    ("youngs", 4, np.inf, "'youngs'[4]: inf is outside"),
    ("rest_positions", (2, 1), 1e290, "'rest_positions'[2, 1]: 1e+290 is non-finite or outside +-10000 m"),
    ("render_positions", (2, 1), 1e290, "'render_positions'[2, 1]: 1e+290 is non-finite or outside"),
    ("render_bary", (3, 0, 0), 1e290, "'render_bary'[3, 0]: sums to"),
    ("C", (7, 3), np.nan, "'C'[7, 0, 3]: nan is non-finite"),
])
def test_negative_youngs_and_absurd_magnitudes(tree_file, tmp_path, member, index, value, fragment):
    expect_tree_error(edited(tree_file, tmp_path, _set(member, index, value)), fragment)


def test_C_must_be_positive_definite(small_tree, tree_file, tmp_path):
    def negate(d):
        a = d["C"].copy()
        a[7] = -a[7]
        d["C"] = a
    expect_tree_error(edited(tree_file, tmp_path, negate), "'C'[7]", "tet 7 is not positive definite")


def test_render_embedding_must_hold_each_vertex(small_tree, tree_file, tmp_path):
    tree = small_tree
    expect_tree_error(edited(tree_file, tmp_path, _set("render_positions", (0, 0), tree.render_positions[0, 0] + 0.05)),
                      "'render_bary'[0, 0]", "does not reproduce render vertex 0")
    # barycentrics and position consistent, but the vertex outside the tet that claims it
    x = tree.rest_positions[tree.tets[tree.render_tet[0, 1]]]
    bary = np.array([-0.5, 0.5, 0.5, 0.5])

    def outside(d):
        b, p = d["render_bary"].copy(), d["render_positions"].copy()
        b[0, 1] = bary
        p[0] = bary @ x
        b[0, 0] = _bary_in(tree.rest_positions[tree.tets[tree.render_tet[0, 0]]], p[0])
        d["render_bary"], d["render_positions"] = b, p
    expect_tree_error(edited(tree_file, tmp_path, outside), "'render_tet'[0, ", "outside the level-")
    # a level-1 tet that is not a child of the vertex's level-0 tet
    other = int(np.flatnonzero(tree.tet_parent != tree.render_tet[0, 0])[-1])
    expect_tree_error(edited(tree_file, tmp_path, _set("render_tet", (0, 1), other)), "'render_tet'[0, 1]",
                      "is not a child of the level-0 tet")


def _bary_in(x, p):
    T = np.column_stack([x[1] - x[0], x[2] - x[0], x[3] - x[0]])
    l123 = np.linalg.solve(T, p - x[0])
    return np.concatenate([[1 - l123.sum()], l123])


def test_render_mesh_must_stay_closed(tree_file, tmp_path):
    def drop(d):
        d["render_faces"] = d["render_faces"][:-1]
    expect_tree_error(edited(tree_file, tmp_path, drop), "'render_faces'[", "the render mesh is not closed")

    def flip(d):
        f = d["render_faces"].copy()
        f[3] = f[3][[0, 2, 1]]
        d["render_faces"] = f
    expect_tree_error(edited(tree_file, tmp_path, flip), "'render_faces'[", "the render mesh is not closed")


def test_levels_must_be_eight_fold(tree_file, tmp_path):
    expect_tree_error(edited(tree_file, tmp_path, _set("level_offsets", 1, 13)), "'level_offsets'")


# ---------------------------------------------------------------------- the zip directory

def test_unknown_members_are_refused_before_decompressing(tree_file, tmp_path):
    data = read_members(tree_file)
    data["junk"] = np.zeros(80_000_000, dtype=np.uint8)  # 80 MB of zeros: ~80 KB compressed
    bomb = write_members(tmp_path / "bomb.npz", data, recompute_hash=False)
    assert bomb.stat().st_size < 2_000_000
    tracemalloc.start()
    try:
        with pytest.raises(TreeFileError, match=r"unknown member 'junk.npy'"):
            load_tree(bomb)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 20_000_000, f"{peak} bytes allocated for a file that should not be read"


def test_inflated_known_member_is_refused_from_the_headers(small_tree, tree_file, tmp_path):
    data = read_members(tree_file)
    data["youngs"] = np.zeros(50_000_000)  # 400 MB that compress to ~400 KB, inconsistent with T
    bomb = write_members(tmp_path / "bomb.npz", data, recompute_hash=False)
    tracemalloc.start()
    try:
        with pytest.raises(TreeFileError, match=r"'youngs': has shape \(50000000,\), expected \(108\)"):
            load_tree(bomb)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 20_000_000


def test_directory_sizes_must_match_the_headers(tree_file, tmp_path):
    bad = tmp_path / "sizes.npz"
    with zipfile.ZipFile(tree_file) as src, zipfile.ZipFile(bad, "w", zipfile.ZIP_DEFLATED) as dst:
        for info in src.infolist():
            raw = src.read(info)
            dst.writestr(info.filename, raw + b"\0" * 64 if info.filename == "density.npy" else raw)
    with pytest.raises(TreeFileError, match=r"'density': the zip directory says \d+ bytes, its header .* means \d+"):
        load_tree(bad)


def test_missing_duplicate_and_pickled_members(tree_file, tmp_path):
    data = read_members(tree_file)
    del data["tet_parent"]
    with pytest.raises(TreeFileError, match=r"missing arrays \['tet_parent'\]"):
        load_tree(write_members(tmp_path / "missing.npz", data, recompute_hash=False))
    dup = tmp_path / "dup.npz"
    with zipfile.ZipFile(tree_file) as src, zipfile.ZipFile(dup, "w") as dst:
        for info in src.infolist():
            dst.writestr(info.filename, src.read(info))
        import warnings
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            dst.writestr("youngs.npy", src.read("youngs.npy"))
    with pytest.raises(TreeFileError, match=r"member 'youngs.npy' appears twice"):
        load_tree(dup)
    data = read_members(tree_file)
    data["youngs"] = np.array([object()] * len(data["youngs"]), dtype=object)
    with open(tmp_path / "pickle.npz", "wb") as fh:
        np.savez(fh, **data)  # np.savez pickles object arrays
    with pytest.raises(TreeFileError, match="'youngs': holds Python objects"):
        load_tree(tmp_path / "pickle.npz")


def test_tree_larger_than_the_leaf_limit_is_refused_from_the_headers(tree_file):
    """The leaves are counted against the limit: tets were, against twice it (108 tets passed --max-leaves 54)."""
    with pytest.raises(TreeFileError, match=r"'tets': holds 108 tets over 2 levels, 96 of them leaves; the leaf "
                                            r"limit is 10 \(--max-leaves N"):
        load_tree(tree_file, max_leaves=10)
    code, _, err = cli("info", tree_file, "--max-leaves", 10)
    assert code == 3 and "96 of them leaves" in err
    with pytest.raises(TreeFileError, match="96 of them leaves; the leaf limit is 95"):
        load_tree(tree_file, max_leaves=95)
    assert len(load_tree(tree_file, max_leaves=96).tets) == 108


def test_corrupted_files_simulate_nothing(tree_file, tmp_path):
    bad = edited(tree_file, tmp_path, _set("tet_parent", 17, 99999))
    code, out, err = cli("run", bad, "--duration", 0.1)
    assert code == 3 and out == "" and "'tet_parent'[17]" in err


def test_files_without_a_simulation_member_still_load(small_tree, tree_file, tmp_path):
    def change(d):  # tree files written before the simulation block was stored
        del d["simulation"]
    back = load_tree(edited(tree_file, tmp_path, change))
    assert back.simulation == "{}" and np.array_equal(back.C, small_tree.C)


# --------------------------------------------------------------------------- format 2: the bounds gap

def _as_version_1(data):
    """Members of the same tree as format version 1 wrote it: no C_bounds_gap, hash taken without it."""
    data = {k: v for k, v in data.items() if k != "C_bounds_gap"}
    meta = json.loads(str(data["meta"]))
    C = np.empty((len(data["C"]), 6, 6))
    C[:, _TRIU[0], _TRIU[1]] = data["C"]
    C[:, _TRIU[1], _TRIU[0]] = data["C"]
    kw = {f.name: np.ascontiguousarray(data[f.name]) for f in fields(TetTree)
          if f.name not in ("C", "stiffness", "simulation", "content_hash", "C_bounds_gap")}
    tree = TetTree(**kw, C=C, C_bounds_gap=np.zeros(len(C)), stiffness=str(data["stiffness"]),
                   simulation=str(data["simulation"]))
    meta.update(version=1, content_hash=tree.compute_hash(without=("C_bounds_gap",)))
    data["meta"] = np.array(json.dumps(meta))
    return data


def test_a_version_1_file_is_read_and_its_bounds_gap_derived(small_tree, tree_file, tmp_path):
    path = write_members(tmp_path / "v1.npz", _as_version_1(read_members(tree_file)), recompute_hash=False)
    for validate in (True, False):
        back = load_tree(path, validate=validate)
        np.testing.assert_array_equal(back.C_bounds_gap, small_tree.C_bounds_gap)
    # its hash is still checked (over what a version-1 file holds)
    data = _as_version_1(read_members(tree_file))
    data["simulation"] = np.array(json.dumps({"frame_rate": 30.0}))  # valid: only the hash can tell
    bad = write_members(tmp_path / "v1_edit.npz", data, recompute_hash=False)
    with pytest.raises(TreeFileError, match="content hash mismatch"):
        load_tree(bad)


def test_bounds_gap_member_is_checked(tree_file, tmp_path):
    def change(d):
        g = d["C_bounds_gap"].copy()
        g[0] += 0.5
        d["C_bounds_gap"] = g
    expect_tree_error(edited(tree_file, tmp_path, change), "'C_bounds_gap'[0]", "Voigt-Reuss gap")
    gone = edited(tree_file, tmp_path, lambda d: d.pop("C_bounds_gap"), name="gone.npz")
    expect_tree_error(gone, "missing arrays", "C_bounds_gap")

    def old_with_new(d):
        v1 = _as_version_1(d)
        d.clear()
        d.update(v1, C_bounds_gap=read_members(tree_file)["C_bounds_gap"])
    expect_tree_error(edited(tree_file, tmp_path, old_with_new, name="mixed.npz", recompute_hash=False),
                      "version-1 tree file cannot hold", "C_bounds_gap")
