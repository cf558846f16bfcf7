"""The node's parameters: one table, config/params.yaml and the README generated from it."""

from pathlib import Path

import yaml

from tet_adaptive_ros.node_params import BY_NAME, PARAMETERS, check_change, markdown_table, params_yaml

ROOT = Path(__file__).resolve().parents[1]


def test_params_yaml_is_generated_from_the_table():
    text = (ROOT / "config" / "params.yaml").read_text()
    assert text == params_yaml(), "run: python -m tet_adaptive_ros.node_params > config/params.yaml"
    values = yaml.safe_load(text)["tet_adaptive_sim"]["ros__parameters"]
    assert values == {p.name: p.default for p in PARAMETERS}


def test_readme_holds_the_table():
    assert markdown_table() in (ROOT / "README.md").read_text()


def test_the_issue_s_parameters_exist_with_their_defaults():
    expected = {"publish_rate_hz": 30.0, "sim_rate_hz": 60.0, "frame_id": "world", "command_timeout_s": 0.5,
                "front_wireframe_rate_hz": 2.0, "publish_clock": False, "color_by": "youngs"}
    for name, default in expected.items():
        assert BY_NAME[name].default == default
    for name in ("T3", "max_force_n", "poke_radius", "poke_force_n", "poke_duration_s", "tree_file",
                 "scene_file", "mesh", "numba_threads", "record", "record_path", "record_mesh_rate_hz"):
        assert name in BY_NAME
    runtime = {p.name for p in PARAMETERS if p.runtime}
    assert {"T3", "color_by", "publish_rate_hz", "sim_rate_hz", "front_wireframe_rate_hz", "max_force_n"} <= runtime
    assert not {"tree_file", "scene_file", "mesh", "frame_id"} & runtime


def test_check_rejects_with_reasons():
    assert BY_NAME["publish_rate_hz"].check(1e6).startswith("publish_rate_hz: must be a number in [0.5, 240]")
    assert "got nan" in BY_NAME["T3"].check(float("nan"))
    assert "one of" in BY_NAME["color_by"].check("rainbow")
    assert "true or false" in BY_NAME["publish_clock"].check(1)
    assert BY_NAME["sim_rate_hz"].check(120) is None  # an int is a fine double
    assert "integer" in BY_NAME["numba_threads"].check(True)
    defaults = {p.name: p.default for p in PARAMETERS}
    assert check_change(defaults, {"T3": 0.2}) is None
    assert check_change(defaults, {"T3": -1.0}) is None
    assert "must be -1 (the body's own)" in check_change(defaults, {"T3": -0.5})  # it read as the body's own
    assert "restart the node" in check_change(defaults, {"tree_file": "other.npz"})
    assert check_change(defaults, {"tree_file": ""}) is None  # unchanged is fine


def test_descriptors_come_from_the_schema():
    from tet_adaptive_ros.schema.node import NodeParams

    assert [p.name for p in PARAMETERS] == list(NodeParams.__fields__)
    rate = BY_NAME["publish_rate_hz"]
    assert (rate.kind, rate.lo, rate.hi, rate.unit, rate.runtime) == ("double", 0.5, 240.0, "Hz", True)
    assert BY_NAME["color_by"].choices == ("youngs", "level", "strain")
