"""Fuzz tests of scene files (hypothesis): random documents, mutated valid scenes, mangled YAML text.

The property, for every document: ``tet-adaptive schema --check FILE`` exits 2 with exactly one
line ``tet-adaptive: error: FILE: ...`` on stderr, or exits 0; then the scene loads, its
``simulation:`` block gives a SimConfig, and that SimConfig survives a round trip through
``to_dict()``; a document equal to a valid one gives the same SceneConfig. Nothing else may
escape: no traceback, no hang, no MemoryError.

Repeatable (``derandomize=True``, no example database); a few seconds in the default run,
``pytest -m fuzz_long`` (or ``TET_ADAPTIVE_FUZZ_LONG=1``) runs 25 times as many examples.
"""

import copy
import io
import os
import sys
import tempfile
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tet_adaptive_ros.cli import main
from tet_adaptive_ros.scene import load_scene, read_yaml
from tet_adaptive_ros.sim.config import FLAT_FIELDS, sim_config_from_dict

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_schema import FULL_DOCS  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
LONG = os.environ.get("TET_ADAPTIVE_FUZZ_LONG") == "1" or any("fuzz_long" in a for a in sys.argv)
EXAMPLES, LONG_EXAMPLES = 40, 1000

BASES = [copy.deepcopy(d) for d in FULL_DOCS] + [
    read_yaml((REPO / "config" / "scenes" / f"{n}.yaml").read_text().replace("${mesh}", "m.obj"))
    for n in ("box", "bunny", "armadillo", "liver")]

NASTY = st.one_of(
    st.none(), st.booleans(), st.integers(-2 ** 70, 2 ** 70), st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0, -1, 1, 0.5, 1e300, -1e-300, float("nan"), float("inf"), "auto", "${mesh}", "${x:-1}",
                     "box", "sphere", "adaptive", "", [], {}, [0, 0], [0, 0, 0], [1e9, 0, 0], [[0, 0, 0], [1, 1, 1]]]),
    st.text(max_size=12), st.lists(st.integers(-5, 5), max_size=4),
    st.dictionaries(st.sampled_from(["min", "max", "center", "radius", "kind", "T3", "x"]), st.integers(-2, 2),
                    max_size=3))

RANDOM_DOC = st.recursive(
    st.none() | st.booleans() | st.integers(-10 ** 6, 10 ** 6) | st.floats() | st.text(max_size=6),
    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(
        st.sampled_from(["body", "levels", "stiffness", "simulation", "kind", "handles", "fixed", "name",
                         "switching", "T3", "cells", "size", "regions", "shape", "radius", "junk"]), kids, max_size=5),
    max_leaves=25)


def _check(path):
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        code = main(["schema", "--check", str(path)])
    err = err.getvalue()
    assert code in (0, 2), (code, err)
    if code == 2:
        assert err.count("\n") == 1 and err.startswith(f"tet-adaptive: error: {path}"), err
        return None
    # a valid scene is quiet but for warnings (settings that have no effect: sim.config.ineffective_settings)
    assert all(line.startswith("tet-adaptive: warning: ") for line in err.splitlines()), err
    scene = load_scene(path)
    cfg = sim_config_from_dict(scene.simulation)
    again = sim_config_from_dict(cfg.to_dict())
    for attr in FLAT_FIELDS:
        a, b = getattr(cfg, attr), getattr(again, attr)
        assert np.array_equal(a, b) if isinstance(a, np.ndarray) else a == b, attr
    assert [h.name for h in cfg.handles] == [h.name for h in again.handles]
    return scene


def _nodes(doc, path=()):
    yield path
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield from _nodes(v, path + (k,))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            yield from _nodes(v, path + (i,))


def _mutate(data, doc):
    paths = list(_nodes(doc))
    for _ in range(data.draw(st.integers(1, 3))):
        path = data.draw(st.sampled_from(paths))
        if not path:
            continue
        parent = doc
        try:
            for p in path[:-1]:
                parent = parent[p]
            key = path[-1]
            op = data.draw(st.sampled_from(["replace", "delete", "add_key", "wrap"]))
            if op == "replace":
                parent[key] = data.draw(NASTY)
            elif op == "delete":
                del parent[key]
            elif op == "add_key" and isinstance(parent, dict):
                parent[data.draw(st.sampled_from(["T4", "t3", "colour", "radius", "enabled", "vertices"]))] = \
                    data.draw(NASTY)
            elif op == "wrap":
                parent[key] = [parent[key]]
        except (KeyError, IndexError, TypeError):
            continue  # the path went away with an earlier mutation
    return doc


#: the mesh the mesh scenes' bases name (``m.obj`` beside the scene): schema --check needs it to exist
_CUBE_OBJ = ("".join(f"v {x} {y} {z}\n" for x in (0, 1) for y in (0, 1) for z in (0, 1))
             + "f 1 3 4 2\nf 5 6 8 7\nf 1 2 6 5\nf 3 7 8 4\nf 1 5 7 3\nf 2 4 8 6\n")


def _write(d, text):
    path = d / "scene.yaml"
    if not (d / "m.obj").exists():
        (d / "m.obj").write_text(_CUBE_OBJ)
    path.write_bytes(text if isinstance(text, bytes) else text.encode("utf-8", "surrogatepass"))
    return path


def prop_mutated_scene(data, d):
    base = data.draw(st.sampled_from(range(len(BASES))))
    doc = _mutate(data, copy.deepcopy(BASES[base]))
    try:
        text = yaml.safe_dump(doc)
    except yaml.YAMLError:
        return
    scene = _check(_write(d, text))
    if scene is not None and doc == BASES[base]:
        same = _check(_write(d, yaml.safe_dump(BASES[base])))
        assert (same.body, same.levels, same.stiffness, same.simulation) == \
            (scene.body, scene.levels, scene.stiffness, scene.simulation)


def prop_random_document(data, d):
    _check(_write(d, yaml.safe_dump(data.draw(RANDOM_DOC))))


_YAML_BITS = [":", " ", "\n", "\t", "{", "}", "[", "]", ",", "&a ", "*a", "<<: ", "!!str ", "!!float ", "- ",
              "!!int ", "!!binary ", "!!timestamp ", "!!set ", "!!omap ", "!!pairs ", "!!python/name:os.system ",
              "'", '"', "#", "%YAML 1.1\n", "---\n", "? ", "|", ">", "\x00", "\\", "${", "1e999", ".nan", "~"]


def prop_mangled_text(data, d):
    base = data.draw(st.sampled_from(range(len(BASES))))
    text = yaml.safe_dump(BASES[base])
    for _ in range(data.draw(st.integers(1, 4))):
        pos = data.draw(st.integers(0, len(text)))
        cut = data.draw(st.integers(0, 3))
        text = text[:pos] + data.draw(st.sampled_from(_YAML_BITS) | st.text(max_size=3)) + text[pos + cut:]
    raw = text.encode("utf-8", "surrogatepass")
    if data.draw(st.booleans()):
        pos = data.draw(st.integers(0, len(raw)))
        raw = raw[:pos] + data.draw(st.binary(min_size=1, max_size=3)) + raw[pos:]
    _check(_write(d, raw))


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


PROPS = {"mutated_scene": prop_mutated_scene, "random_document": prop_random_document,
         "mangled_text": prop_mangled_text}

for _name, _prop in PROPS.items():
    globals()[f"test_fuzz_scene_{_name}"] = _fuzz(_prop, EXAMPLES)
    globals()[f"test_fuzz_scene_{_name}_long"] = _long(_prop)
del _name, _prop


def test_the_bases_are_valid_scenes():
    with tempfile.TemporaryDirectory() as d:
        for doc in BASES:
            assert _check(_write(Path(d), yaml.safe_dump(doc))) is not None
