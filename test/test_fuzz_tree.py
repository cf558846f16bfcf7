"""Fuzz tests of the tree-file reader: random corruptions of a small tree file (hypothesis).

The property, for every corrupted file: ``load_tree`` raises a one-line :class:`TreeFileError`
and ``tet-adaptive info`` exits 3 with one line on stderr, or the file loads into a tree
identical to the uncorrupted file's (and ``info`` exits 0). Corruptions: flipped bytes and
truncations of the zip; edited values of the structural members with the hash recomputed (a
hand-edited file); non-physical values (NaN, inf, 1e290, negatives) anywhere; changed dtypes and
shapes; removed, renamed and unknown members; random text in the JSON members.

Repeatable: ``derandomize=True`` and no example database, so CI runs the same examples every
time. The default run takes a few seconds per test; ``pytest -m fuzz_long`` (or
``TET_ADAPTIVE_FUZZ_LONG=1``) runs 25 times as many examples.
"""

import io
import json
import os
import sys
import tempfile
import warnings
from contextlib import redirect_stderr, redirect_stdout
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tet_adaptive_ros.cli import main
from tet_adaptive_ros.errors import TreeFileError
from tet_adaptive_ros.tree import MEMBERS, TetTree, load_tree, save_tree

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_schema_tree import make_small_tree, read_members, write_members  # noqa: E402

LONG = os.environ.get("TET_ADAPTIVE_FUZZ_LONG") == "1" or any("fuzz_long" in a for a in sys.argv)
#: examples per property in the default run and in the long run
EXAMPLES, LONG_EXAMPLES = 40, 1000

#: members whose every change a valid file cannot absorb (index arrays and level bookkeeping; the
#: render mesh must stay closed and consistently wound)
STRUCTURAL = ["tets", "vertex_level", "vertex_parent_edge", "level_offsets", "tet_level", "tet_parent",
              "tet_children", "tet_fine_vertices", "child_diagonal", "render_tet", "render_faces"]
FLOAT_MEMBERS = [k for k, spec in MEMBERS.items() if spec[0] == "float64"]
ARRAY_MEMBERS = [k for k, spec in MEMBERS.items() if spec[0] != "str"]


class _Original:
    """The uncorrupted small tree, its file bytes and its members (built once, on first use)."""

    _cache = None

    @classmethod
    def get(cls):
        if cls._cache is None:
            tree = make_small_tree()
            with tempfile.TemporaryDirectory() as d:
                path = Path(d) / "small.tree.npz"
                save_tree(tree, path)
                cls._cache = (tree, path.read_bytes(), read_members(path))
        return cls._cache


def _identical(a, b):
    for f in fields(TetTree):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            if x.dtype != y.dtype or x.shape != y.shape or not np.array_equal(x, y):
                return False
        elif x != y:
            return False
    return True


def _cli_info(path):
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        code = main(["info", str(path)])
    return code, err.getvalue()


def check_property(path):
    """Error (one line, exit 3) or a tree identical to the original; returns 'error' or 'same'."""
    original = _Original.get()[0]
    try:
        tree = load_tree(path)
        outcome = "same"
    except TreeFileError as exc:
        msg = str(exc)
        assert msg and "\n" not in msg, msg
        outcome = "error"
    code, err = _cli_info(path)
    if outcome == "same":
        assert _identical(tree, original), "a corrupted file loaded as a different tree"
        assert code == 0, err
    else:
        assert code == 3, (code, err)
        assert err.count("\n") == 1 and err.startswith("tet-adaptive: error: "), err
    return outcome


def _fuzz(prop, examples):
    @settings(max_examples=examples, derandomize=True, database=None, deadline=None,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
    @given(st.data())
    def test(data):
        with tempfile.TemporaryDirectory() as d:
            prop(data, Path(d))
    return test


def _long(prop):
    return pytest.mark.fuzz_long(pytest.mark.skipif(not LONG, reason="long fuzz run: pytest -m fuzz_long")(
        _fuzz(prop, LONG_EXAMPLES)))


# ------------------------------------------------------------------------------ corruptions

def prop_bytes(data, d):
    raw = bytearray(_Original.get()[1])
    edits = data.draw(st.lists(st.tuples(st.integers(0, len(raw) - 1), st.integers(0, 255)), min_size=1, max_size=6))
    for pos, value in edits:
        raw[pos] = value
    path = d / "bytes.npz"
    path.write_bytes(bytes(raw))
    check_property(path)


def prop_truncate(data, d):
    raw = _Original.get()[1]
    cut = data.draw(st.integers(0, len(raw) - 1))
    tail = data.draw(st.binary(max_size=64))
    path = d / "cut.npz"
    path.write_bytes(raw[:cut] + tail)  # may rebuild the very same bytes (then it must load the same)
    check_property(path)


def _edit_value(data, members, name):
    a = members[name].copy()
    if a.size == 0:
        return a
    i = data.draw(st.integers(0, a.size - 1))
    if a.dtype.kind == "i":
        info = np.iinfo(a.dtype)
        value = data.draw(st.one_of(st.sampled_from([-1, 0, 1, -2, int(info.max), int(info.min)]),
                                    st.integers(int(info.min), int(info.max)),
                                    st.integers(-3, int(a.max()) + 3).filter(lambda v: info.min <= v <= info.max)))
    else:
        value = data.draw(st.sampled_from([np.nan, np.inf, -np.inf, 1e290, -1e290]))
    a.flat[i] = value
    return a


def prop_structural_edit(data, d):
    """Edit a structural member by hand (hash recomputed): caught, or nothing changed."""
    members = dict(_Original.get()[2])
    for name in data.draw(st.lists(st.sampled_from(STRUCTURAL), min_size=1, max_size=3, unique=True)):
        members[name] = _edit_value(data, members, name)
    check_property(write_members(d / "edit.npz", members, recompute_hash=True))


def prop_nonphysical_value(data, d):
    """NaN, inf, +-1e290 in any float member (hash recomputed): always an error."""
    members = dict(_Original.get()[2])
    name = data.draw(st.sampled_from(FLOAT_MEMBERS))
    members[name] = _edit_value(data, members, name)
    if name == "valid_range" and not np.isnan(members[name]).any() and not (np.abs(members[name]) == 1e290).any():
        return  # +-inf is a valid bound (an unbounded side)
    assert check_property(write_members(d / "phys.npz", members, recompute_hash=True)) == "error"


_DTYPES = ["float16", "float32", "float64", "int8", "int16", "int32", "int64", "uint8", "uint32", "uint64",
           "complex128", "bool", "<U8"]


def prop_dtype_or_shape(data, d):
    members = dict(_Original.get()[2])
    name = data.draw(st.sampled_from(ARRAY_MEMBERS))
    a = members[name]
    how = data.draw(st.sampled_from(["dtype", "drop_row", "add_row", "flatten", "scalar", "empty", "transpose"]))
    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore")
        if how == "dtype":
            dtype = data.draw(st.sampled_from([t for t in _DTYPES if np.dtype(t) != a.dtype]))
            b = a.astype(dtype)
        elif how == "drop_row":
            b = a[:-1]
        elif how == "add_row":
            b = np.concatenate([a, a[-1:]])
        elif how == "flatten":
            b = a.ravel() if a.ndim > 1 else a.reshape(-1, 1)
        elif how == "scalar":
            b = np.array(a.ravel()[0])
        elif how == "empty":
            b = a[:0]
        else:
            b = a.T if a.ndim > 1 and a.shape[0] != a.shape[-1] else a[:, None]
    members[name] = b
    assert check_property(write_members(d / "shape.npz", members, recompute_hash=True)) == "error"


def prop_members(data, d):
    members = dict(_Original.get()[2])
    how = data.draw(st.sampled_from(["remove", "rename", "add"]))
    name = data.draw(st.sampled_from(sorted(members)))
    if how == "remove":
        del members[name]
    elif how == "rename":
        members[name + data.draw(st.sampled_from(["_", "2", ".bak", "X"]))] = members.pop(name)
    else:
        extra = data.draw(st.text(alphabet="abcdefghij_", min_size=1, max_size=8).filter(lambda s: s not in MEMBERS))
        members[extra] = np.zeros(data.draw(st.integers(0, 1000)), dtype=np.uint8)
    assert check_property(write_members(d / "members.npz", members, recompute_hash=False)) == "error"


_JSON = st.recursive(st.none() | st.booleans() | st.integers(-2 ** 64, 2 ** 64) | st.floats() | st.text(max_size=8),
                     lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=8), kids, max_size=4),
                     max_leaves=12)


def prop_json_members(data, d):
    members = dict(_Original.get()[2])
    name = data.draw(st.sampled_from(["meta", "stiffness", "simulation"]))
    original = json.loads(str(members[name]))
    how = data.draw(st.sampled_from(["random", "mutate", "text"]))
    if how == "random":
        text = json.dumps(data.draw(_JSON))
    elif how == "text":
        text = data.draw(st.text(max_size=40))
    else:
        doc = dict(original)
        key = data.draw(st.sampled_from(sorted(doc) + ["bogus"])) if doc else "bogus"
        doc[key] = data.draw(_JSON)
        text = json.dumps(doc)
    members[name] = np.array(text)
    # stiffness: the hash is recomputed (a hand edit), so the schema and the material consistency
    # must catch it; another valid simulation block is a legitimate edit, which only the hash can tell
    check_property(write_members(d / "json.npz", members, recompute_hash=name == "stiffness"))


def prop_unknown_key_in_blocks(data, d):
    """Add an unknown key at any depth of the stiffness or simulation block (hash recomputed): an error."""
    members = dict(_Original.get()[2])
    name = data.draw(st.sampled_from(["stiffness", "simulation"]))
    doc = json.loads(str(members[name]))
    mappings = []

    def walk(node):
        if isinstance(node, dict):
            mappings.append(node)
            for v in node.values():
                walk(v)
        elif isinstance(node, list):
            for v in node:
                walk(v)
    walk(doc)
    target = data.draw(st.sampled_from(mappings))
    target[data.draw(st.sampled_from(["T4", "t3", "colour", "Radius", "extra"]))] = data.draw(_JSON)
    members[name] = np.array(json.dumps(doc))
    assert check_property(write_members(d / "key.npz", members, recompute_hash=True)) == "error"


PROPS = {"bytes": prop_bytes, "truncate": prop_truncate, "structural_edit": prop_structural_edit,
         "nonphysical_value": prop_nonphysical_value, "dtype_or_shape": prop_dtype_or_shape,
         "members": prop_members, "json_members": prop_json_members,
         "unknown_key_in_blocks": prop_unknown_key_in_blocks}

for _name, _prop in PROPS.items():
    globals()[f"test_fuzz_tree_{_name}"] = _fuzz(_prop, EXAMPLES)
    globals()[f"test_fuzz_tree_{_name}_long"] = _long(_prop)
del _name, _prop


def test_the_uncorrupted_file_loads_identical():
    tree, raw, _ = _Original.get()
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "same.npz"
        path.write_bytes(raw)
        assert check_property(path) == "same"
