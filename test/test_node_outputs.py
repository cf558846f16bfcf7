"""The node's ~/mesh and ~/front bytes, decoded by rclpy, equal Markers built the slow way."""

import numpy as np
import pytest

from tet_adaptive_ros.bodies import resolve_body
from tet_adaptive_ros.msgs import MarkerEncoder, time_to_ns
from tet_adaptive_ros.msgs.cdr import LINE_LIST, TRIANGLE_LIST
from tet_adaptive_ros.render import FrontWireframeBuilder, MeshMarkerBuilder
from tet_adaptive_ros.sim import Simulator, sim_config_from_dict

pytestmark = pytest.mark.ros


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    body = resolve_body(cache=tmp_path_factory.mktemp("cache"))
    sim = Simulator(body.tree, sim_config_from_dict(body.simulation))
    sim.set_handle_force("tip", force=[0, 2.0, -3.0])
    for _ in range(20):
        sim.step(1 / 60)
    return sim


def _slow_marker(kind, frame_id, ns, mid, stamp_ns, points, colors, scale):
    from builtin_interfaces.msg import Time
    from geometry_msgs.msg import Point
    from std_msgs.msg import ColorRGBA
    from visualization_msgs.msg import Marker

    m = Marker()
    m.header.frame_id = frame_id
    m.header.stamp = Time(sec=stamp_ns // 10 ** 9, nanosec=stamp_ns % 10 ** 9)
    m.ns, m.id, m.type, m.action = ns, mid, kind, Marker.ADD
    m.pose.orientation.w = 1.0
    m.scale.x, m.scale.y, m.scale.z = scale
    m.color.r = m.color.g = m.color.b = m.color.a = 1.0
    m.frame_locked = False
    m.points = [Point(x=float(x), y=float(y), z=float(z)) for x, y, z in points]
    m.colors = [ColorRGBA(r=float(r), g=float(g), b=float(b), a=float(a)) for r, g, b, a in colors]
    return m


def _fields(m):
    return (m.header.frame_id, m.header.stamp.sec, m.header.stamp.nanosec, m.ns, m.id, m.type, m.action,
            m.pose.position.x, m.pose.orientation.w, m.scale.x, m.scale.y, m.scale.z, m.color.a, m.frame_locked,
            m.lifetime.sec, m.lifetime.nanosec, m.text, m.mesh_resource, m.mesh_use_embedded_materials)


@pytest.mark.parametrize("color_by", ["youngs", "level", "strain"])
def test_mesh_bytes_decode_to_the_slow_marker(sim, color_by):
    from rclpy.serialization import deserialize_message, serialize_message
    from visualization_msgs.msg import Marker

    builder = MeshMarkerBuilder.for_simulator(sim, color_by=color_by)
    points, colors = builder.from_simulator(sim)
    tree = sim.model.tree
    assert len(points) == 3 * len(tree.render_faces) and len(colors) == len(points)
    np.testing.assert_array_equal(points, sim.render_positions()[tree.render_faces.reshape(-1)])
    stamp = time_to_ns(sim.time)
    data = MarkerEncoder(frame_id="world", ns="mesh", id=0, type=TRIANGLE_LIST).encode(stamp, points, colors)
    fast = deserialize_message(data, Marker)
    slow = _slow_marker(Marker.TRIANGLE_LIST, "world", "mesh", 0, stamp, points, colors, (1.0, 1.0, 1.0))
    assert _fields(fast) == _fields(slow)
    got = np.array([[p.x, p.y, p.z] for p in fast.points])
    np.testing.assert_array_equal(got, points)
    got_c = np.array([[c.r, c.g, c.b, c.a] for c in fast.colors], dtype=np.float32)
    np.testing.assert_array_equal(got_c, colors)
    # (not bytes == serialize_message(slow): Fast CDR leaves its alignment padding unset)
    assert len(data) == len(serialize_message(slow))


def test_front_wireframe_bytes_and_geometry(sim):
    from rclpy.serialization import deserialize_message, serialize_message
    from visualization_msgs.msg import Marker

    points, colors = FrontWireframeBuilder(sim.model.n_levels).from_simulator(sim)
    front = sim.front_tets
    edges = {tuple(sorted((a, b))) for t in sim.model.tets[front] for a, b in
             ((t[0], t[1]), (t[0], t[2]), (t[0], t[3]), (t[1], t[2]), (t[1], t[3]), (t[2], t[3]))}
    assert len(points) == 2 * len(edges)  # every edge of the front once
    x = sim.vertex_positions()
    ends = {tuple(np.round(x[a], 12)) for a, _ in edges} | {tuple(np.round(x[b], 12)) for _, b in edges}
    assert {tuple(np.round(p, 12)) for p in points} == ends
    enc = MarkerEncoder(frame_id="world", ns="front", id=1, type=LINE_LIST, scale=(0.0015, 0.0, 0.0))
    data = enc.encode(7, points, colors)
    slow = _slow_marker(Marker.LINE_LIST, "world", "front", 1, 7, points, colors, (0.0015, 0.0, 0.0))
    assert len(data) == len(serialize_message(slow))
    fast = deserialize_message(data, Marker)
    assert _fields(fast) == _fields(slow)
    np.testing.assert_array_equal(np.array([[p.x, p.y, p.z] for p in fast.points]), points)
