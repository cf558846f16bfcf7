"""topics.py (names, types, QoS as rosbag2 writes them) and render.py (the mesh marker arrays)."""

from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader

from tet_adaptive_ros import topics
from tet_adaptive_ros.build import build_tree
from tet_adaptive_ros.errors import InputError
from tet_adaptive_ros.msgs import schema_text
from tet_adaptive_ros.render import MeshMarkerBuilder, colormap_lut
from tet_adaptive_ros.scene import scene_from_dict
from tet_adaptive_ros.sim import Simulator

DATA = Path(__file__).parent / "data"


def test_resolve_names():
    assert topics.MESH.resolved() == "/tet_adaptive_sim/mesh"
    assert topics.MESH.resolved("body", "/lab/") == "/lab/body/mesh"
    assert topics.CLOCK.resolved("body", "/lab") == "/clock"
    assert topics.resolve("chatter", "n", "/ns") == "/ns/chatter"
    assert topics.resolve("chatter") == "/chatter"


def test_every_topic_type_has_a_schema():
    for spec in topics.ALL:
        assert schema_text(spec.type)
    assert len({t.key for t in topics.ALL}) == len(topics.ALL)
    assert all(t.direction in ("in", "out") for t in topics.ALL)


def test_qos_yaml_has_rosbag2s_layout():
    """Same keys and nesting as a profile rosbag2 wrote; values as Jazzy's metadata v9 names them."""
    with open(DATA / "rosbag2_only_topics.mcap", "rb") as f:
        chan = next(iter(make_reader(f).get_summary().channels.values()))
    theirs = yaml.safe_load(chan.metadata["offered_qos_profiles"])[0]
    text = topics.offered_qos_profiles_yaml([topics.LATCHED, topics.DEFAULT])
    ours = yaml.safe_load(text)
    assert [list(p) for p in ours] == [list(theirs)] * 2
    assert ours[0]["deadline"] == theirs["deadline"]  # rmw's infinite duration
    assert (ours[0]["history"], ours[0]["depth"], ours[0]["reliability"], ours[0]["durability"],
            ours[0]["liveliness"]) == ("keep_last", 1, "reliable", "transient_local", "automatic")
    assert text.splitlines()[0] == "- history: keep_last"


@pytest.mark.ros
def test_qos_to_rclpy():
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
    q = topics.MESH.qos.to_rclpy()
    assert q.depth == 1 and q.durability == DurabilityPolicy.TRANSIENT_LOCAL
    assert topics.WRENCH.qos.to_rclpy().reliability == ReliabilityPolicy.BEST_EFFORT


@pytest.fixture(scope="module")
def sim():
    cfg = scene_from_dict({"body": {"kind": "box", "size": [0.2, 0.05, 0.05], "cells": [4, 1, 1]}, "levels": 2,
                           "stiffness": {"kind": "gradient", "axis": "x", "youngs_start": 1e5, "youngs_end": 1e6}})
    return Simulator(build_tree(cfg, progress=False)[0], {"fixed": [{"shape": "box", "min": [-1, -1, -1],
                                                                     "max": [1e-6, 1, 1]}]})


def test_mesh_marker_arrays(sim):
    b = MeshMarkerBuilder.for_simulator(sim, color_by="youngs")
    points, colors = b.from_simulator(sim)
    faces = sim.model.tree.render_faces
    assert points.shape == (3 * len(faces), 3) and colors.shape == (3 * len(faces), 4)
    assert colors.dtype == np.float32
    np.testing.assert_array_equal(points[:3], sim.render_positions()[faces[0]])
    lut = colormap_lut()
    # the stiffest render vertex takes the top of the map, the softest the bottom
    youngs = sim.render_fields()["youngs"][faces.reshape(-1)]
    np.testing.assert_array_equal(colors[np.argmax(youngs)], lut[-1])
    np.testing.assert_array_equal(colors[np.argmin(youngs)], lut[0])
    b.set_color_by("level")
    assert b.from_simulator(sim)[1].shape == colors.shape
    with pytest.raises(InputError):
        b.set_color_by("pressure")
