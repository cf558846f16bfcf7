"""tet_adaptive_ros.msgs: CDR bytes and schema texts checked against independent implementations.

- rclpy (``@pytest.mark.ros``): our bytes decode with ``deserialize_message`` into the real class,
  equal field by field to a message built the slow way, and equal ``serialize_message`` of that
  message in every byte but padding (Fast CDR leaves padding uninitialized, we write zeros);
- rosbags (ROS-free): our bytes equal its CDR serializer's exactly (it zero-pads too);
- mcap_ros2 (ROS-free): a decoder generated from :func:`schema_text` reads our bytes back, so the
  schema texts are verified along with the bytes;
- rosbag2: the layout of :func:`schema_text` equals that of schemas rosbag2 itself wrote
  (test/data/rosbag2_only_topics.mcap, from ros2/rosbag2's test bags, Apache-2.0).
"""

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.records import Schema
from mcap_ros2.decoder import DecoderFactory
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from tet_adaptive_ros.msgs import (
    MarkerEncoder, ROOT_TYPES, decode_point_stamped, decode_wrench_stamped, encode_clock,
    encode_diagnostic_array, encode_front_stats, encode_point_stamped, encode_wrench_stamped,
    front_stats_fields, msg_text, ns_to_stamp, schema_text, stamp, stamp_to_ns, time_to_ns)
from tet_adaptive_ros.msgs import schema as schema_mod
from tet_adaptive_ros.msgs.cdr import LINE_LIST, TRIANGLE_LIST
from tet_adaptive_ros.sim.simulator import FrameStats

DATA = Path(__file__).parent / "data"
MSG_DEFS = Path(schema_mod.__file__).resolve().parents[1] / "msg_defs"
FRONT_STATS = "tet_adaptive_ros/msg/FrontStats"

# strings whose lengths (with the NUL) leave each remainder mod 4 and mod 8 before the next field
STRINGS = ["", "a", "ab", "abc", "abcd", "world", "frame_7", "tet_adaptive_sim"]


@pytest.fixture(scope="module")
def typestore():
    """Return rosbags' Jazzy types plus our FrontStats from its shipped text."""
    ts = get_typestore(Stores.ROS2_JAZZY)
    ts.register(get_types_from_msg(msg_text(FRONT_STATS), FRONT_STATS))
    return ts


def mcap_decode(type_name, data):
    """Decode CDR ``data`` with mcap_ros2's decoder generated from our schema text."""
    schema = Schema(id=1, name=type_name, encoding="ros2msg", data=schema_text(type_name).encode())
    return DecoderFactory().decoder_for("cdr", schema)(data)


# --- definitions and schema texts -----------------------------------------------------------------

def test_front_stats_msg_has_every_frame_stats_field():
    msg_fields = [name for name, _, _ in front_stats_fields()]
    stats_fields = [f.name for f in dataclasses.fields(FrameStats)]
    missing = sorted(set(stats_fields) - set(msg_fields))
    assert not missing, f"FrontStats.msg lacks FrameStats fields {missing}"
    assert msg_fields == stats_fields, "FrontStats.msg lists the FrameStats fields in another order"
    assert msg_text(FRONT_STATS).splitlines()[4].startswith("std_msgs/Header header")


def test_shipped_definitions_are_jazzys():
    """Every shipped standard .msg is byte-equal to the installed Jazzy one (where installed)."""
    share = Path(sys.prefix) / "share"
    checked = 0
    for path in MSG_DEFS.glob("*/msg/*.msg"):
        pkg = path.parts[-3]
        installed = share / pkg / "msg" / path.name
        if pkg == "tet_adaptive_ros" or not installed.is_file():
            continue
        assert path.read_bytes() == installed.read_bytes(), f"{pkg}/{path.name} differs from Jazzy's"
        checked += 1
    if not checked:
        pytest.skip("no Jazzy message packages installed next to this interpreter")


def test_every_root_type_resolves():
    for type_name in ROOT_TYPES:
        text = schema_text(type_name)
        assert text.startswith(msg_text(type_name))
        # rosbags parses the whole text as a ros2msg definition with its dependencies
        get_types_from_msg(text, type_name)


def test_marker_schema_lists_dependencies_depth_first_in_sorted_order():
    names = [line[5:] for line in schema_text("visualization_msgs/msg/Marker").splitlines()
             if line.startswith("MSG: ")]
    assert names == [
        "builtin_interfaces/Duration",
        "geometry_msgs/Point", "geometry_msgs/Pose", "geometry_msgs/Quaternion",
        "geometry_msgs/Vector3",
        "sensor_msgs/CompressedImage", "std_msgs/Header", "builtin_interfaces/Time",
        "std_msgs/ColorRGBA",
        "visualization_msgs/MeshFile", "visualization_msgs/UVCoordinate",
    ]


def test_clock_schema_text_exactly():
    assert schema_text("rosgraph_msgs/msg/Clock") == (
        msg_text("rosgraph_msgs/msg/Clock") + "\n" + "=" * 80 + "\n"
        + "MSG: builtin_interfaces/Time\n" + msg_text("builtin_interfaces/msg/Time"))


def split_schema(text):
    """{type name: text} of a rosbag2 ros2msg schema (the first part under ``root``)."""
    delim = "\n" + "=" * 80 + "\nMSG: "
    parts = text.split(delim)
    out = {"root": parts[0]}
    for part in parts[1:]:
        name, _, body = part.partition("\n")
        out[name] = body
    return out


def test_schema_layout_equals_rosbag2s(monkeypatch):
    """Rebuild the schemas of a bag rosbag2 wrote, from their own parts, with our algorithm."""
    with open(DATA / "rosbag2_only_topics.mcap", "rb") as f:
        schemas = list(make_reader(f).get_summary().schemas.values())
    assert schemas
    for schema in schemas:
        theirs = schema.data.decode()
        parts = split_schema(theirs)

        def load(name, parts=parts, root=schema.name):
            return parts["root"] if name == root else parts[name]

        monkeypatch.setattr(schema_mod, "msg_text", load)
        assert schema_mod.schema_text.__wrapped__(schema.name) == theirs, schema.name


# --- time ---------------------------------------------------------------------------------------

def test_stamps():
    assert stamp(0.0) == (0, 0)
    assert stamp(1.5) == (1, 500_000_000)
    assert stamp(1 / 60 * 61) == (1, 16_666_667)
    assert time_to_ns(2.000000001) == 2_000_000_001
    assert ns_to_stamp(-1) == (-1, 999_999_999)
    assert stamp_to_ns(*ns_to_stamp(123_456_789_012)) == 123_456_789_012


# --- Marker ---------------------------------------------------------------------------------------

def marker_case(n, frame_id, ns, with_colors, type_=TRIANGLE_LIST, seed=0):
    rng = np.random.default_rng(seed)
    points = rng.normal(size=(n, 3))
    colors = rng.random((n, 4), dtype=np.float32) if with_colors else None
    kw = dict(frame_id=frame_id, ns=ns, id=7, type=type_, pose=(0.1, 0.2, 0.3, 0.0, 0.0, 0.6, 0.8),
              scale=(0.01, 1.0, 1.0), color=(0.2, 0.4, 0.6, 1.0), lifetime_ns=1_250_000_000)
    return kw, points, colors, 3_000_000_123


MARKER_CASES = [(n, fid, ns, c) for n in (0, 1, 2, 5) for fid, ns in
                [("", ""), ("a", "abc"), ("world", "ab"), ("frame_7", "abcd"), ("abc", "tet_adaptive_sim")]
                for c in (False, True)]


def rosbags_marker(ts, kw, points, colors, stamp_ns):
    T = ts.types
    sec, nanosec = ns_to_stamp(stamp_ns)
    hdr = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec),
                                   frame_id=kw["frame_id"])
    P, Q, V, C = (T["geometry_msgs/msg/Point"], T["geometry_msgs/msg/Quaternion"],
                  T["geometry_msgs/msg/Vector3"], T["std_msgs/msg/ColorRGBA"])
    pose = kw["pose"]
    empty_hdr = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id="")
    return T["visualization_msgs/msg/Marker"](
        header=hdr, ns=kw["ns"], id=kw["id"], type=kw["type"], action=0,
        pose=T["geometry_msgs/msg/Pose"](position=P(*pose[:3]), orientation=Q(*pose[3:])),
        scale=V(*kw["scale"]), color=C(*kw["color"]),
        lifetime=T["builtin_interfaces/msg/Duration"](sec=1, nanosec=250_000_000),
        frame_locked=False, points=[P(*map(float, p)) for p in points],
        colors=[] if colors is None else [C(*map(float, c)) for c in colors],
        texture_resource="", texture=T["sensor_msgs/msg/CompressedImage"](
            header=empty_hdr, format="", data=np.zeros(0, np.uint8)),
        uv_coordinates=[], text="", mesh_resource="",
        mesh_file=T["visualization_msgs/msg/MeshFile"](filename="", data=np.zeros(0, np.uint8)),
        mesh_use_embedded_materials=False)


@pytest.mark.parametrize("n,frame_id,ns,with_colors", MARKER_CASES)
def test_marker_bytes_equal_rosbags(typestore, n, frame_id, ns, with_colors):
    kw, points, colors, t = marker_case(n, frame_id, ns, with_colors)
    enc = MarkerEncoder(**kw)
    data = enc.encode(t, points, colors)
    assert len(data) == enc.size(n, with_colors)
    assert data == typestore.serialize_cdr(rosbags_marker(typestore, kw, points, colors, t),
                                           "visualization_msgs/msg/Marker")


@pytest.mark.parametrize("n,with_colors", [(0, False), (1, True), (3, False), (4, True)])
def test_marker_decodes_with_mcap_ros2_from_schema(n, with_colors):
    kw, points, colors, t = marker_case(n, "world", "mesh", with_colors, type_=LINE_LIST)
    m = mcap_decode("visualization_msgs/msg/Marker", MarkerEncoder(**kw).encode(t, points, colors))
    assert (m.header.stamp.sec, m.header.stamp.nanosec) == ns_to_stamp(t)
    assert (m.header.frame_id, m.ns, m.id, m.type, m.action) == ("world", "mesh", 7, LINE_LIST, 0)
    assert [m.pose.position.x, m.pose.orientation.z, m.pose.orientation.w] == [0.1, 0.6, 0.8]
    assert m.scale.x == 0.01 and (m.lifetime.sec, m.lifetime.nanosec) == (1, 250_000_000)
    np.testing.assert_array_equal(np.array([[p.x, p.y, p.z] for p in m.points]).reshape(-1, 3), points)
    got_colors = np.array([[c.r, c.g, c.b, c.a] for c in m.colors], np.float32).reshape(-1, 4)
    np.testing.assert_array_equal(got_colors, colors if with_colors else np.zeros((0, 4), np.float32))
    assert m.texture_resource == "" and m.mesh_file.filename == "" and not m.mesh_use_embedded_materials


def test_marker_encoder_reuses_buffer_for_each_size():
    enc = MarkerEncoder(frame_id="world")
    a = enc.encode(1, np.ones((4, 3)), np.ones((4, 4), np.float32))
    b = enc.encode(2, np.zeros((2, 3)))
    c = enc.encode(1, np.ones((4, 3)), np.ones((4, 4), np.float32))
    assert a == c and len(b) == enc.size(2, False)
    with pytest.raises(ValueError):
        enc.encode(0, np.ones((4, 3)), np.ones((3, 4), np.float32))
    with pytest.raises(ValueError):
        enc.encode(0, np.ones((4, 2)))


# --- small messages -----------------------------------------------------------------------------------

def diag_case(stamp_ns=5_000_000_000, frame_id="world"):
    statuses = [
        {"level": 0, "name": "tet_adaptive_sim: front", "message": "ok", "hardware_id": "",
         "values": [("frame", "12"), ("dt", 0.00125), ("tets_per_level", [3, 40, 0]), ("", "")]},
        (2, "x", "", "hw1", []),
        {"level": 3, "name": "abc", "message": "abcd", "values": [("a", "b")]},
    ]
    return stamp_ns, frame_id, statuses


def front_stats_case():
    return dict(frame=61, time=61 / 60, tets_per_level=[1, 8, 0, 64], front_tets=73, refinements=2,
                coarsenings=1, hanging=5, substeps=12, dt=1 / 720, tets_per_rate=[40, 33],
                tet_updates=2 ** 33 + 5, wall_time=0.0123, step_time=0.011, max_strain=0.031,
                guard_events=0, guard_resets=0)


def test_small_messages_equal_rosbags(typestore):
    T = typestore.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
    V3, P = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Point"]

    def hdr(t, fid):
        return Header(stamp=Time(*ns_to_stamp(t)), frame_id=fid)

    for fid in STRINGS:
        t = 1_234_567_890_123
        assert encode_clock(t) == typestore.serialize_cdr(T["rosgraph_msgs/msg/Clock"](clock=Time(*ns_to_stamp(t))),
                                                          "rosgraph_msgs/msg/Clock")
        w = T["geometry_msgs/msg/WrenchStamped"](header=hdr(t, fid), wrench=T["geometry_msgs/msg/Wrench"](
            force=V3(1.0, -2.0, 3.5), torque=V3(0.0, 0.25, -0.5)))
        assert encode_wrench_stamped(t, fid, [1, -2, 3.5], [0, 0.25, -0.5]) == typestore.serialize_cdr(
            w, "geometry_msgs/msg/WrenchStamped")
        p = T["geometry_msgs/msg/PointStamped"](header=hdr(t, fid), point=P(0.1, 0.2, -0.3))
        assert encode_point_stamped(t, fid, [0.1, 0.2, -0.3]) == typestore.serialize_cdr(
            p, "geometry_msgs/msg/PointStamped")

        t, _, statuses = diag_case()
        KV, DS = T["diagnostic_msgs/msg/KeyValue"], T["diagnostic_msgs/msg/DiagnosticStatus"]
        arr = T["diagnostic_msgs/msg/DiagnosticArray"](header=hdr(t, fid), status=[
            DS(level=0, name="tet_adaptive_sim: front", message="ok", hardware_id="",
               values=[KV("frame", "12"), KV("dt", "0.00125"), KV("tets_per_level", "3 40 0"), KV("", "")]),
            DS(level=2, name="x", message="", hardware_id="hw1", values=[]),
            DS(level=3, name="abc", message="abcd", hardware_id="", values=[KV("a", "b")])])
        assert encode_diagnostic_array(t, fid, statuses) == typestore.serialize_cdr(
            arr, "diagnostic_msgs/msg/DiagnosticArray")

        s = front_stats_case()
        fs = T[FRONT_STATS](header=hdr(t, fid), **{
            k: (np.asarray(v, np.uint32) if isinstance(v, list) else v) for k, v in s.items()})
        assert encode_front_stats(t, fid, s) == typestore.serialize_cdr(fs, FRONT_STATS)
    assert encode_diagnostic_array(0, "", []) == typestore.serialize_cdr(
        T["diagnostic_msgs/msg/DiagnosticArray"](header=hdr(0, ""), status=[]), "diagnostic_msgs/msg/DiagnosticArray")


def test_small_messages_decode_with_mcap_ros2_from_schema():
    t = 7_000_000_001
    assert mcap_decode("rosgraph_msgs/msg/Clock", encode_clock(t)).clock.nanosec == 1
    w = mcap_decode("geometry_msgs/msg/WrenchStamped", encode_wrench_stamped(t, "tip", [1, 2, 3], [4, 5, 6]))
    assert w.header.frame_id == "tip" and [w.wrench.force.z, w.wrench.torque.x] == [3, 4]
    p = mcap_decode("geometry_msgs/msg/PointStamped", encode_point_stamped(t, "ab", [1, 2, 3]))
    assert p.header.frame_id == "ab" and [p.point.x, p.point.y, p.point.z] == [1, 2, 3]
    d = mcap_decode("diagnostic_msgs/msg/DiagnosticArray", encode_diagnostic_array(*diag_case()))
    assert [s.level for s in d.status] == [0, 2, 3]
    assert [(kv.key, kv.value) for kv in d.status[0].values][:3] == [
        ("frame", "12"), ("dt", "0.00125"), ("tets_per_level", "3 40 0")]
    assert d.status[1].hardware_id == "hw1"
    s = front_stats_case()
    f = mcap_decode(FRONT_STATS, encode_front_stats(t, "world", s))
    for name, _, _ in front_stats_fields():
        got = getattr(f, name)
        assert (list(got) if isinstance(s[name], list) else got) == s[name], name


def test_decoders_round_trip():
    for fid in STRINGS:
        t, f, force, torque = decode_wrench_stamped(encode_wrench_stamped(99, fid, [1, 2, 3], [-1, -2, -3]))
        assert (t, f, force.tolist(), torque.tolist()) == (99, fid, [1, 2, 3], [-1, -2, -3])
        t, f, point = decode_point_stamped(encode_point_stamped(-5, fid, [0.5, 0, 1]))
        assert (t, f, point.tolist()) == (-5, fid, [0.5, 0, 1])
    with pytest.raises(ValueError):
        decode_wrench_stamped(encode_wrench_stamped(1, "tip", [1, 2, 3], [0, 0, 0])[:-8])
    with pytest.raises(ValueError):
        decode_point_stamped(b"\x01\x02")


def test_front_stats_of_a_real_frame(typestore):
    stats = FrameStats(frame=3, time=0.05, tets_per_level=[1, 0], front_tets=1, refinements=0,
                       coarsenings=0, hanging=0, substeps=4, dt=0.0125 / 3, tets_per_rate=[1],
                       tet_updates=4, wall_time=0.001, step_time=0.0009, max_strain=0.0,
                       guard_events=0, guard_resets=0)
    data = encode_front_stats(time_to_ns(stats.time), "world", stats.as_dict())
    msg = typestore.deserialize_cdr(data, FRONT_STATS)
    assert msg.dt == stats.dt and list(msg.tets_per_level) == [1, 0] and msg.frame == 3
    with pytest.raises(KeyError):
        encode_front_stats(0, "world", {"frame": 1})


# --- rclpy: real message classes ------------------------------------------------------------------------

def assert_same_but_padding(ours, theirs):
    """Assert equal length, and that every byte where rclpy's differs is a zero of ours.

    Those are padding, which Fast CDR leaves uninitialized. The exact bytes are pinned by the
    rosbags tests above.
    """
    assert len(ours) == len(theirs)
    a, b = np.frombuffer(ours, np.uint8), np.frombuffer(theirs, np.uint8)
    assert not np.any(a[a != b]), "bytes differ outside padding"


@pytest.mark.ros
@pytest.mark.parametrize("n,frame_id,ns,with_colors", MARKER_CASES)
def test_marker_against_rclpy(n, frame_id, ns, with_colors):
    from builtin_interfaces.msg import Duration
    from geometry_msgs.msg import Point
    from rclpy.serialization import deserialize_message, serialize_message
    from std_msgs.msg import ColorRGBA
    from visualization_msgs.msg import Marker

    kw, points, colors, t = marker_case(n, frame_id, ns, with_colors)
    ours = MarkerEncoder(**kw).encode(t, points, colors)
    slow = Marker()
    slow.header.stamp.sec, slow.header.stamp.nanosec = ns_to_stamp(t)
    slow.header.frame_id, slow.ns, slow.id, slow.type = frame_id, ns, 7, TRIANGLE_LIST
    (slow.pose.position.x, slow.pose.position.y, slow.pose.position.z, slow.pose.orientation.x,
     slow.pose.orientation.y, slow.pose.orientation.z, slow.pose.orientation.w) = kw["pose"]
    slow.scale.x, slow.scale.y, slow.scale.z = kw["scale"]
    r, g, b, a = (float(v) for v in np.float32(kw["color"]))  # float32 fields hold float32 values
    slow.color = ColorRGBA(r=r, g=g, b=b, a=a)
    slow.lifetime = Duration(sec=1, nanosec=250_000_000)
    slow.points = [Point(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in points]
    if with_colors:
        slow.colors = [ColorRGBA(r=float(c[0]), g=float(c[1]), b=float(c[2]), a=float(c[3])) for c in colors]
    got = deserialize_message(ours, Marker)
    for field in Marker.get_fields_and_field_types():
        assert getattr(got, field) == getattr(slow, field), field
    assert got == slow
    assert_same_but_padding(ours, serialize_message(slow))


@pytest.mark.ros
def test_small_messages_against_rclpy():
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from geometry_msgs.msg import PointStamped, WrenchStamped
    from rclpy.serialization import deserialize_message, serialize_message
    from rosgraph_msgs.msg import Clock

    t = 86_400_123_456_789
    sec, nanosec = ns_to_stamp(t)
    for fid in STRINGS:
        clock = Clock()
        clock.clock.sec, clock.clock.nanosec = sec, nanosec
        w = WrenchStamped()
        w.header.stamp.sec, w.header.stamp.nanosec, w.header.frame_id = sec, nanosec, fid
        w.wrench.force.x, w.wrench.force.y, w.wrench.force.z = 1.0, -2.0, 3.5
        w.wrench.torque.y = 0.25
        p = PointStamped()
        p.header.stamp.sec, p.header.stamp.nanosec, p.header.frame_id = sec, nanosec, fid
        p.point.x, p.point.z = 0.1, -0.3
        _, _, statuses = diag_case()
        d = DiagnosticArray()
        d.header.stamp.sec, d.header.stamp.nanosec, d.header.frame_id = sec, nanosec, fid
        d.status = [
            DiagnosticStatus(level=b"\x00", name="tet_adaptive_sim: front", message="ok", values=[
                KeyValue(key="frame", value="12"), KeyValue(key="dt", value="0.00125"),
                KeyValue(key="tets_per_level", value="3 40 0"), KeyValue(key="", value="")]),
            DiagnosticStatus(level=b"\x02", name="x", message="", hardware_id="hw1"),
            DiagnosticStatus(level=b"\x03", name="abc", message="abcd", values=[KeyValue(key="a", value="b")])]
        cases = [(encode_clock(t), clock), (encode_wrench_stamped(t, fid, [1, -2, 3.5], [0, 0.25, 0]), w),
                 (encode_point_stamped(t, fid, [0.1, 0, -0.3]), p),
                 (encode_diagnostic_array(t, fid, statuses), d)]
        for ours, slow in cases:
            assert deserialize_message(ours, type(slow)) == slow, type(slow).__name__
            assert_same_but_padding(ours, serialize_message(slow))
        # and our decoders read what rclpy serializes
        assert decode_wrench_stamped(serialize_message(w))[1] == fid
        assert decode_point_stamped(serialize_message(p))[2].tolist() == [0.1, 0.0, -0.3]


def test_type_hashes_are_jazzys_and_front_stats_current():
    from tet_adaptive_ros.msgs.schema import TYPE_HASHES

    ts = get_typestore(Stores.ROS2_JAZZY)
    ts.register(get_types_from_msg(msg_text(FRONT_STATS), FRONT_STATS))
    assert set(TYPE_HASHES) == set(ROOT_TYPES)
    for type_name, value in TYPE_HASHES.items():
        assert ts.hash_rihs01(type_name) == value, f"{type_name}: update TYPE_HASHES (msgs/schema.py)"
        pkg, _, typ = type_name.split("/")
        installed = Path(sys.prefix) / "share" / pkg / "msg" / f"{typ}.json"
        if installed.is_file():
            import json
            assert json.loads(installed.read_text())["type_hashes"][0]["hash_string"] == value
