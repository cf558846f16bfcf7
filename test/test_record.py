"""Recording, crash safety, recover, replay and report of sessions (issue 8), ROS-free.

Recordings are read back by two independent readers, rosbags' AnyReader and the mcap reader
with mcap_ros2's decoder, and compared with what was sent. The CLI is run as a user runs it.
"""

import json
import os
import re
import signal
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from mcap.writer import Writer
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from tet_adaptive_ros import topics
from tet_adaptive_ros.analysis.replay import load_replay_source, parse_compare, replay
from tet_adaptive_ros.build import build_tree
from tet_adaptive_ros.commands import CommandSettings, event_from_status, parse_commands
from tet_adaptive_ros.errors import InputError, RecordingError, RecordingExistsError
from tet_adaptive_ros.msgs import (
    decode_diagnostic_array, decode_front_stats, encode_clock, encode_wrench_stamped, schema_text)
from tet_adaptive_ros.record.reader import open_recording, recover
from tet_adaptive_ros.record.writer import SessionRecorder, recording_exists
from tet_adaptive_ros.scene import scene_from_dict
from tet_adaptive_ros.session import run_session, session_metadata
from tet_adaptive_ros.sim import Simulator, sim_config_from_dict
from tet_adaptive_ros.tree import save_tree

SIM = {"fixed": [{"shape": "box", "min": [-1, -1, -1], "max": [1e-6, 1, 1]}],
       "handles": [{"name": "tip", "shape": "sphere", "center": [0.2, 0.025, 0.025], "radius": 0.02}]}
ENV = dict(os.environ, NUMBA_NUM_THREADS="1")


@pytest.fixture(scope="module")
def tree_file(tmp_path_factory):
    cfg = scene_from_dict({"body": {"kind": "box", "size": [0.2, 0.05, 0.05], "cells": [4, 1, 1]}, "levels": 2,
                           "stiffness": {"kind": "constant", "youngs": 1e6, "poisson": 0.3}, "simulation": SIM})
    tree = build_tree(cfg, progress=False)[0]
    path = tmp_path_factory.mktemp("tree") / "box.npz"
    save_tree(tree, path)
    return path


def top_point(tree_file):
    """Return a point on the body's top face, where a poke lands."""
    from tet_adaptive_ros.tree import load_tree
    rest = load_tree(tree_file).render_positions
    top = rest[rest[:, 2] > rest[:, 2].max() - 1e-9]
    return top[np.argmin(np.abs(top[:, 0] - 0.06))].tolist()


def script_for(tree_file):
    return parse_commands({"commands": [
        {"at": 0.05, "wrench": {"handle": "tip", "force": [0, 0, -3]}},
        {"at": 0.1, "poke": {"point": top_point(tree_file)}},
        {"at": 0.15, "wrench": {"handle": "nope", "force": [0, 0, -1]}},
        {"at": 0.2, "poke": {"point": [5.0, 5.0, 5.0]}},
        {"at": 0.3, "wrench": {"handle": "tip", "force": [0, 0, 0]}}]})


class Tee:
    """A recorder that also keeps what it was given (to compare with what readers decode)."""

    def __init__(self, recorder):
        self.recorder = recorder
        self.sent = []

    def write(self, key, stamp_ns, data):
        self.sent.append((self.recorder.channel_name(key), stamp_ns, data))
        return self.recorder.write(key, stamp_ns, data)


def record_session(tree_file, path, duration=0.5, script=None, **kw):
    from tet_adaptive_ros.tree import load_tree
    tree = load_tree(tree_file)
    sim = Simulator(tree, sim_config_from_dict(SIM))
    settings = CommandSettings()
    rec = SessionRecorder(path, tree=tree_file, settings=dict(SIM, frame_rate=60.0), tree_hash=tree.content_hash,
                          frame_rate=60.0, block_when_full=True, metadata=session_metadata(settings), **kw)
    tee = Tee(rec)
    summary = run_session(sim, duration, script_for(tree_file) if script is None else script, tee, settings)
    stats = rec.close()
    return tee.sent, summary, stats


@pytest.fixture(scope="module")
def session(tree_file, tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "session.mcap"
    sent, summary, stats = record_session(tree_file, path)
    return path, sent, summary, stats


# --- what is in the file ------------------------------------------------------------------------

def test_session_ran_the_script(session):
    _, _, summary, stats = session
    assert [(e.kind, e.accepted, e.reason) for e in summary.events if e.kind in ("wrench", "poke")] == [
        ("wrench", True, ""), ("poke", True, ""), ("wrench", False, "unknown_handle"),
        ("poke", False, "far_from_body"), ("wrench", True, "")]
    assert any(e.kind == "poke_end" for e in summary.events)
    assert stats.error is None and stats.dropped == 0
    assert stats.messages[topics.FRONT_STATS_TYPED.resolved()] == 30
    assert stats.messages[topics.MESH.resolved()] == 6  # t = 0, 0.1, ..., 0.5 at 10 Hz


def test_layout_as_rosbag2_writes_it(session):
    path = session[0]
    with open(path, "rb") as f:
        r = make_reader(f)
        assert r.get_header().profile == "ros2"
        s = r.get_summary()
        assert s.statistics.message_count == sum(session[3].messages.values())
        assert s.chunk_indexes and all(c.compression == "zstd" for c in s.chunk_indexes)
        assert all(c.message_index_offsets for c in s.chunk_indexes)
        names = {c.topic: s.schemas[c.schema_id].name for c in s.channels.values()}
        assert names == {t.resolved(): t.type for t in topics.RECORDED}
        for ch in s.channels.values():
            schema = s.schemas[ch.schema_id]
            assert ch.message_encoding == "cdr" and schema.encoding == "ros2msg"
            assert ch.metadata["topic_type_hash"].startswith("RIHS01_")
            assert schema.data.decode() == schema_text(schema.name)
            qos = yaml.safe_load(ch.metadata["offered_qos_profiles"])
            assert isinstance(qos, list) and {"history", "depth", "reliability", "durability"} <= set(qos[0])
        assert yaml.safe_load(s.channels[next(k for k, c in s.channels.items() if c.topic.endswith("/mesh"))]
                              .metadata["offered_qos_profiles"])[0]["durability"] == "transient_local"
        meta = {m.name: m.metadata for m in r.iter_metadata()}
        assert json.loads(meta["tet_adaptive_ros"]["settings"])["handles"][0]["name"] == "tip"
        # rosbag2's MCAP storage reads ROS_DISTRO from the first 'rosbag2' record (the one written at open)
        assert [m.metadata.get("ROS_DISTRO") for m in r.iter_metadata() if m.name == "rosbag2"] == ["jazzy", "jazzy"]
        bag = yaml.safe_load(meta["rosbag2"]["serialized_metadata"])
        assert bag["version"] == 9 and bag["message_count"] == s.statistics.message_count
        attachments = list(r.iter_attachments())
        assert [a.name for a in attachments] == ["tree.npz"]


def test_every_message_reads_back_with_two_readers(session):
    path, sent, summary, _ = session
    # mcap + mcap_ros2: bytes as sent, in order per topic, decoded from the schema text
    got = {}
    factory = DecoderFactory()
    with open(path, "rb") as f:
        for schema, channel, msg in make_reader(f).iter_messages(log_time_order=False):
            got.setdefault(channel.topic, []).append((msg.log_time, msg.data))
            factory.decoder_for("cdr", schema)(msg.data)
    want = {}
    for topic, stamp, data in sent:
        want.setdefault(topic, []).append((stamp, data))
    assert got == want
    # rosbags AnyReader: every message deserializes (FrontStats from the file's own schema)
    ts = get_typestore(Stores.ROS2_JAZZY)
    frames = iter(summary.frames)
    n = 0
    with AnyReader([Path(path)], default_typestore=ts) as reader:
        assert {c.topic: c.msgtype for c in reader.connections} == {t.resolved(): t.type for t in topics.RECORDED}
        for conn, t, raw in reader.messages():
            m = reader.deserialize(raw, conn.msgtype)
            n += 1
            if conn.msgtype == "tet_adaptive_ros/msg/FrontStats":
                f = next(frames)
                assert (m.frame, m.time, list(m.tets_per_level), m.tet_updates, m.wall_time) == (
                    f["frame"], f["time"], f["tets_per_level"], f["tet_updates"], f["wall_time"])
            elif conn.msgtype == "geometry_msgs/msg/WrenchStamped":
                assert m.header.frame_id in ("tip", "nope")
            elif conn.msgtype == "visualization_msgs/msg/Marker":
                assert len(m.points) == len(m.colors) and len(m.points) % 3 == 0 and m.type == 11
    assert n == len(sent)


def test_command_log_says_what_happened(session):
    path, _, summary, _ = session
    rec = open_recording(path)
    events = [event_from_status(st) for m in rec.messages([topics.COMMAND_LOG.resolved()])
              for st in decode_diagnostic_array(m.data)[2]]
    assert [(e.kind, e.accepted, e.frame, e.reason) for e in events] == [
        (e.kind, e.accepted, e.frame, e.reason) for e in summary.events]
    assert events[0].force == (0.0, 0.0, -3.0) and events[0].frame == 3


# --- replay ---------------------------------------------------------------------------------------

def test_replay_check_is_bitwise_and_rerecording_reproduces(session, tmp_path):
    path = session[0]
    source = load_replay_source(path)
    assert source.deterministic and not source.stock and source.n_frames == 30
    out = tmp_path / "again.mcap"
    rec = SessionRecorder(out, tree=source.recording.tree_bytes, settings=source.settings,
                          tree_hash=source.tree.content_hash, frame_rate=source.frame_rate, block_when_full=True,
                          metadata=session_metadata(source.command_settings))
    result = replay(source, check=True, recorder=rec)
    rec.close()
    assert result.check.ok, result.check.first_difference
    assert result.check.compared == 36 and result.check.mode == "bitwise"
    again = replay(load_replay_source(out), check=True)
    assert again.check.ok, again.check.first_difference

    def payloads(p, topic):
        return [m.data for m in open_recording(p).messages([topic])]
    for t in (topics.MESH, topics.COMMAND_LOG, topics.WRENCH, topics.CLICKED_POINT, topics.CLOCK):
        assert payloads(out, t.resolved()) == payloads(path, t.resolved()), t.key


def test_replay_check_says_where_it_first_differs(session):
    source = load_replay_source(session[0])
    source.events[3][0].force = (0.0, 0.0, -2.5)    # as if the command had been another
    result = replay(source, check=True)
    assert not result.check.ok
    assert "t = 0.066667 s" in result.check.first_difference   # the first frame after frame 3


# a force the tiny body cannot take: the guard resets it, and that frame's max_strain is NaN
BIG_PUSH = {"commands": [{"at": 0.05, "wrench": {"handle": "tip", "force": [-100, 0, 0]}}]}


def recorded_stats(path):
    typed = topics.FRONT_STATS_TYPED.resolved()
    return [decode_front_stats(m.data)[2] for m in open_recording(path).messages([typed])]


def test_replay_check_passes_with_a_guard_reset(tree_file, tmp_path):
    path = tmp_path / "big.mcap"
    record_session(tree_file, path, duration=0.3, script=parse_commands(BIG_PUSH))
    stats = recorded_stats(path)
    assert any(f["guard_resets"] for f in stats) and any(np.isnan(f["max_strain"]) for f in stats)
    result = replay(load_replay_source(path), check=True)
    assert result.check.ok, result.check.first_difference
    assert result.check.compared == 18 + 4 and result.check.mode == "bitwise"
    # a genuinely different session still fails
    source = load_replay_source(path)
    source.events[3][0].force = (-90.0, 0.0, 0.0)
    result = replay(source, check=True)
    assert not result.check.ok and "t = 0.066667 s" in result.check.first_difference


def test_node_recording_with_a_guard_reset_replays(tree_file, tmp_path):
    from types import SimpleNamespace

    from tet_adaptive_ros.commands import CommandProcessor
    from tet_adaptive_ros.record.node_session import NodeRecording
    from tet_adaptive_ros.tree import load_tree

    tree = load_tree(tree_file)
    body = SimpleNamespace(tree=tree, simulation=SIM, tree_path=tree_file)
    sim = Simulator(tree, sim_config_from_dict(SIM))
    dt = 1.0 / 60.0
    proc = CommandProcessor(sim, CommandSettings())
    runner = SimpleNamespace(frame_dt=dt, mesh_builder=SimpleNamespace(color_by="youngs"), commands=proc)
    path = tmp_path / "node_big.mcap"
    rec = NodeRecording(path, body, sim, runner, {"record_mesh_rate_hz": 10.0, "frame_id": "world"})
    for i in range(18):
        events = proc.before_frame()
        if i == 3:
            events.append(proc.wrench("tip", (-100.0, 0.0, 0.0)))
        rec.after_frame(sim.step(dt), events)
    assert rec.close().error is None
    stats = recorded_stats(path)
    assert any(np.isnan(f["max_strain"]) for f in stats)
    source = load_replay_source(path)
    assert not source.deterministic
    result = replay(source, check=True)
    assert result.check.ok, result.check.first_difference
    assert result.check.mode.startswith("mesh points within")


@pytest.mark.parametrize("record_tree", [True, False])
def test_node_recording_attaches_the_tree_unless_record_tree_is_false(tree_file, tmp_path, record_tree):
    """The node's record_tree parameter (documented, read by NodeRecording, and now declared by the node)."""
    from types import SimpleNamespace

    from tet_adaptive_ros.commands import CommandProcessor
    from tet_adaptive_ros.node_params import BY_NAME
    from tet_adaptive_ros.record.node_session import NodeRecording
    from tet_adaptive_ros.tree import load_tree

    assert BY_NAME["record_tree"].default is True and BY_NAME["record_tree"].runtime
    tree = load_tree(tree_file)
    body = SimpleNamespace(tree=tree, simulation=SIM, tree_path=tree_file)
    sim = Simulator(tree, sim_config_from_dict(SIM))
    runner = SimpleNamespace(frame_dt=1 / 60, mesh_builder=SimpleNamespace(color_by="youngs"),
                             commands=CommandProcessor(sim, CommandSettings()))
    path = tmp_path / "node.mcap"
    rec = NodeRecording(path, body, sim, runner, {"record_mesh_rate_hz": 10.0, "frame_id": "world",
                                                  "record_tree": record_tree})
    for _ in range(3):
        rec.after_frame(sim.step(1 / 60), [])
    assert rec.close().error is None
    recording = open_recording(path)
    assert (recording.tree_bytes is not None) == record_tree
    assert recording.metadata["tree_content_hash"] == tree.content_hash  # replay's check of a --tree it is given


def test_replay_of_a_recording_without_frames_says_so(tree_file, tmp_path, capsys):
    """~/record on and off at once: no frame. replay said 'outputs differ ... no more messages', now what it is."""
    from types import SimpleNamespace

    from tet_adaptive_ros.commands import CommandProcessor
    from tet_adaptive_ros.record.node_session import NodeRecording
    from tet_adaptive_ros.tree import load_tree

    tree = load_tree(tree_file)
    sim = Simulator(tree, sim_config_from_dict(SIM))
    runner = SimpleNamespace(frame_dt=1 / 60, mesh_builder=SimpleNamespace(color_by="youngs"),
                             commands=CommandProcessor(sim, CommandSettings()))
    path = tmp_path / "empty.mcap"
    rec = NodeRecording(path, SimpleNamespace(tree=tree, simulation=SIM, tree_path=tree_file), sim, runner,
                        {"record_mesh_rate_hz": 10.0, "frame_id": "world"})
    assert rec.close().error is None
    from tet_adaptive_ros.cli import main
    assert main(["replay", str(path), "--check"]) == 1
    err = capsys.readouterr().err
    assert "holds no frame: nothing to replay or check" in err and "differ" not in err


def test_check_compares_nan_as_equal_and_numbers_as_numbers():
    from tet_adaptive_ros.analysis.replay import first_stats_difference, point_differences
    nan = float("nan")
    base = {"frame": 3, "time": 0.05, "tets_per_level": [4, 0], "max_strain": nan, "wall_time": 0.1}
    for bitwise in (True, False):
        assert first_stats_difference(base, dict(base, wall_time=nan), bitwise) is None
        assert first_stats_difference(base, dict(base, max_strain=0.5), bitwise) == "max_strain"
        assert first_stats_difference(dict(base, max_strain=0.5), base, bitwise) == "max_strain"
        assert first_stats_difference(base, dict(base, tets_per_level=[4, 1]), bitwise) == "tets_per_level"
        assert first_stats_difference(base, dict(base, frame=4), bitwise) == "frame"
        assert first_stats_difference(dict(base, dt=[nan, 1.0]), dict(base, dt=[nan, 1.0]), bitwise) is None
        assert first_stats_difference(dict(base, dt=[nan, 1.0]), dict(base, dt=[1.0, 1.0]), bitwise) == "dt"
    near = dict(base, time=0.05 * (1 + 1e-9))
    assert first_stats_difference(base, near, True) == "time"
    assert first_stats_difference(base, near, False) is None
    p = np.array([[0.0, 0.0, 0.0], [1.0, nan, 2.0]])
    assert point_differences(p, p.copy()).tolist() == [0.0, 0.0]
    q = p.copy()
    q[1, 1] = 3.0
    assert point_differences(p, q).tolist() == [0.0, np.inf]   # NaN against a number: beyond any tolerance


def test_compare_full_writes_the_figures(session, tmp_path):
    from tet_adaptive_ros.analysis.report import compare_figures
    source = load_replay_source(session[0])
    a = replay(source, keep_positions=True)
    b = replay(source, overrides=parse_compare("full"), keep_positions=True)
    assert all(f["tets_per_level"][:-1] == [0, 0] for f in b.frames)
    summary, paths = compare_figures("adaptive", a, "full", b, 1 / 60, tmp_path)
    assert all(p.exists() and p.stat().st_size > 0 for p in paths)
    assert 0 < summary["error_mean_m"] <= summary["error_max_m"] < 0.01
    with pytest.raises(InputError):
        parse_compare("level:x")
    assert parse_compare("T3:0.2") == {"switching": {"T3": 0.2}}
    # out of range: said before anything is replayed
    with pytest.raises(InputError, match=r"--compare 'T3:nan': .*T3"):
        parse_compare("T3:nan")
    with pytest.raises(InputError, match=r"--compare 'level:-1': .*level"):
        parse_compare("level:-1")
    with pytest.raises(InputError, match=rf"the tree has levels 0 to {source.tree.n_levels - 1}"):
        parse_compare(f"level:{source.tree.n_levels}", source.tree)
    assert parse_compare("level:1", source.tree) == {"mode": "level", "level": 1}


def write_stock_bag(path):
    """Write a bag as ``ros2 bag record /tet_adaptive_sim/wrench`` does: wall log times, no tree, 3 wrenches."""
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="libmcap 1.1.0")
        sid = w.register_schema("geometry_msgs/msg/WrenchStamped", "ros2msg",
                                schema_text("geometry_msgs/msg/WrenchStamped").encode())
        cid = w.register_channel(topics.WRENCH.resolved(), "cdr", sid,
                                 {"offered_qos_profiles": topics.offered_qos_profiles_yaml([topics.DEFAULT])})
        t0 = 1_700_000_000_000_000_000
        for k, fz in enumerate([-3.0, -3.0, 0.0]):
            t = t0 + k * 100_000_000
            w.add_message(cid, t, encode_wrench_stamped(t, "tip", [0, 0, fz], [0, 0, 0]), t)
        w.finish()
    return path


def test_stock_ros2_bag_replays_with_tree(tree_file, tmp_path):
    """A bag as ``ros2 bag record /tet_adaptive_sim/wrench`` writes it: wall log times, no tree."""
    path = write_stock_bag(tmp_path / "stock.mcap")
    with pytest.raises(RecordingError, match="--tree"):
        load_replay_source(path)
    source = load_replay_source(path, tree_path=tree_file)
    assert source.stock and sorted(source.events) == [0, 6, 12]
    result = replay(source)
    assert len(result.frames) == source.n_frames == 13


def foreign_recording(path, messages):
    """Write ``messages`` [(topic, type, dict)] as another tool does (mcap_ros2's writer), 10 ms apart."""
    from mcap_ros2.writer import Writer as Ros2Writer
    t0 = 1_700_000_000_000_000_000
    with open(path, "wb") as f:
        w = Ros2Writer(f)
        schemas = {}
        for i, (topic, type_, msg) in enumerate(messages):
            if type_ not in schemas:
                schemas[type_] = w.register_msgdef(type_, schema_text(type_))
            w.write_message(topic, schemas[type_], msg, log_time=t0 + i * 10_000_000, publish_time=t0 + i * 10_000_000)
        w.finish()
    return open_recording(path)


def test_report_skips_front_stats_it_cannot_read_and_says_so(tmp_path):
    """Another publisher's ``~/front_stats`` (no status; values not numbers) was an IndexError or ValueError."""
    from tet_adaptive_ros.analysis.report import format_summary, report
    diag, topic = "diagnostic_msgs/msg/DiagnosticArray", topics.FRONT_STATS.resolved()

    def status(values):
        return {"header": {"frame_id": ""}, "status": [{"level": 0, "name": "x", "message": "", "hardware_id": "",
                                                        "values": [{"key": k, "value": v} for k, v in values]}]}
    good = status([("time", "0.1"), ("front_tets", "8"), ("tets_per_level", "5 3"), ("substeps", "4"),
                   ("wall_time", "0.002"), ("dt", "0.004"), ("mode", "adaptive")])
    rec = foreign_recording(tmp_path / "diag.mcap", [
        (topic, diag, {"header": {"frame_id": ""}, "status": []}),
        (topic, diag, status([("time", "soon"), ("front_tets", "n/a")])),
        (topic, diag, status([("time", "0.05"), ("tets_per_level", "five")])),
        (topic, diag, good)])
    summary, paths = report(rec, tmp_path / "rep")
    assert summary["frames"] == 1 and summary["front_tets_max"] == 8 and summary["tets_per_level_last"] == [5, 3]
    assert summary["unreadable_messages"] == {topic: 3}
    assert f"  3 {topic} messages could not be read (skipped)" in format_summary(summary).splitlines()
    assert json.loads(paths[1].read_text())["unreadable_messages"] == {topic: 3}


def test_report_counts_only_the_node_command_topics_as_received_not_accepted(tmp_path):
    """A stock bag's ``/ft_sensor/wrench`` was 10 accepted commands; stock commands are received, not judged.

    Any topic ending in ``/wrench`` was taken for the node's, and a stock command, which nothing
    judged, was counted as accepted.
    """
    from tet_adaptive_ros.analysis.report import format_summary, recording_series, summarize
    wrench, point = "geometry_msgs/msg/WrenchStamped", "geometry_msgs/msg/PointStamped"
    w = {"header": {"frame_id": "tip"}, "wrench": {"force": {"x": 0.0, "y": 0.0, "z": -2.0},
                                                   "torque": {"x": 0.0, "y": 0.0, "z": 0.0}}}
    ft = foreign_recording(tmp_path / "ft.mcap", [("/ft_sensor/wrench", wrench, w)] * 10)
    s = summarize(ft, recording_series(ft))
    assert s["commands_accepted"] == 0 and s["commands_rejected"] == 0 and s["commands_received"] == 0
    stock = foreign_recording(tmp_path / "stock.mcap", [("/ft_sensor/wrench", wrench, w)] * 5
                              + [(topics.WRENCH.resolved(), wrench, w)] * 3
                              + [("/clicked_point", point, {"header": {"frame_id": "world"},
                                                            "point": {"x": 0.1, "y": 0.0, "z": 0.0}})])
    series = recording_series(stock)
    assert [c[1:3] for c in series["commands"]] == [("wrench", None)] * 3 + [("poke", None)]
    s = summarize(stock, series)
    assert (s["commands_received"], s["commands_accepted"], s["commands_rejected"]) == (4, 0, 0)
    assert s["commands_judged"] is False
    assert re.search(r"\n  commands \(received, not judged\) +4 \(a stock bag", format_summary(s)), format_summary(s)


def test_replay_of_a_stock_bag_takes_only_the_node_command_topics(tree_file, tmp_path):
    """A force-torque sensor's ``/ft_sensor/wrench`` was replayed as commands on the body."""
    wrench = "geometry_msgs/msg/WrenchStamped"
    w = {"header": {"frame_id": "tip"}, "wrench": {"force": {"x": 0.0, "y": 0.0, "z": -2.0},
                                                   "torque": {"x": 0.0, "y": 0.0, "z": 0.0}}}
    sensor_only = foreign_recording(tmp_path / "ft.mcap", [("/ft_sensor/wrench", wrench, w)] * 4)
    with pytest.raises(RecordingError, match="no command topics"):
        load_replay_source(sensor_only.path, tree_path=tree_file)
    both = foreign_recording(tmp_path / "both.mcap", [("/ft_sensor/wrench", wrench, w)] * 4
                             + [(topics.WRENCH.resolved(), wrench, w)])
    source = load_replay_source(both.path, tree_path=tree_file)
    assert sum(len(v) for v in source.events.values()) == 1


# --- crash safety, recover, bad files ---------------------------------------------------------------

KILLED_RECORDER = r"""
import sys, time
import numpy as np
from tet_adaptive_ros.record.writer import SessionRecorder, recording_exists
from tet_adaptive_ros.msgs import MarkerEncoder, encode_clock
rec = SessionRecorder(sys.argv[1], tree=b"not really a tree", settings={}, chunk_interval_s=0.2)
enc = MarkerEncoder()
pts = np.random.default_rng(0).random((600, 3))
k = 0
while True:
    t = k * 16_666_667
    rec.write("clock", t, encode_clock(t))
    rec.write("mesh", t, enc.encode(t, pts))
    k += 1
    if k == 30:
        print("running", flush=True)
    time.sleep(0.01)
"""


def test_sigkill_keeps_complete_chunks_and_recover_makes_it_whole(tmp_path):
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", KILLED_RECORDER, str(path)], stdout=subprocess.PIPE, env=ENV)
    assert proc.stdout.readline().strip() == b"running"
    time.sleep(1.0)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    with pytest.raises(RecordingError, match="cut short.*recover"):
        open_recording(path)
    partial = open_recording(path, allow_incomplete=True)
    assert not partial.complete and partial.message_count >= 20 and partial.tree_bytes == b"not really a tree"
    data = [m.data for m in partial.messages()]
    assert len(data) == partial.message_count
    fixed = tmp_path / "fixed.mcap"
    kept, whole = recover(path, fixed)
    assert kept == partial.message_count and not whole
    with open(fixed, "rb") as f:
        r = make_reader(f)
        s = r.get_summary()
        assert s.statistics.message_count == kept and s.chunk_indexes
        assert [m.data for _, _, m in r.iter_messages(log_time_order=False)] == data
        assert [a.name for a in r.iter_attachments()] == ["tree.npz"]
    with AnyReader([fixed]) as reader:
        assert sum(1 for _ in reader.messages()) == kept
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fixed.mcap", "killed.mcap"]  # no partial file left


def test_recover_that_fails_leaves_no_output(tmp_path):
    """An input that is only MCAP's magic: refused, and no (empty) output left behind (one was, 0 bytes)."""
    cut = tmp_path / "magic.mcap"
    cut.write_bytes(b"\x89MCAP0\r\n")  # MCAP's 8-byte magic, nothing after it
    out = tmp_path / "out.mcap"
    with pytest.raises(RecordingError, match="not a readable MCAP file"):
        recover(cut, out)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["magic.mcap"]
    import os
    os.link(cut, tmp_path / "link.mcap")  # the input under another name: refused, as the CLI refuses it
    with pytest.raises(RecordingError, match="not the input itself"):
        recover(cut, tmp_path / "link.mcap")
    assert cut.read_bytes() == b"\x89MCAP0\r\n"


def small_recording(path, n=50):
    """Write a whole recording of ``n`` clock messages (a few kB, in chunks before the summary)."""
    rec = SessionRecorder(path, tree=b"not really a tree", settings={}, fsync=False)
    for k in range(n):
        rec.write("clock", k * 16_666_667, encode_clock(k * 16_666_667))
    rec.close()
    return path.read_bytes()


def read_back(path):
    """Return the messages mcap's own reader reads from ``path`` through its summary (indexed), and its count."""
    with open(path, "rb") as f:
        r = make_reader(f)
        count = r.get_summary().statistics.message_count
        return [m.data for _, _, m in r.iter_messages(log_time_order=True)], count


def test_report_and_recover_agree_on_every_cut_at_the_end(tmp_path, capsys):
    """A file cut within its last 64 bytes (trailing magic 8, footer 29, summary offsets) is damaged for both.

    Cut 1 to 8 bytes (into the magic after the footer), report called it damaged with an empty
    cause, '()', and recover said 'the input was already whole'.
    """
    whole = small_recording(tmp_path / "whole.mcap")
    messages, _ = read_back(tmp_path / "whole.mcap")
    assert len(messages) == 50
    footer = len(whole) - 8 - 29
    assert whole[-8:] == b"\x89MCAP0\r\n" and whole[footer] == 0x02   # the footer record's opcode
    from tet_adaptive_ros.cli import main
    for cut in range(0, 65):
        path = tmp_path / f"cut{cut}.mcap"
        path.write_bytes(whole[:len(whole) - cut])
        try:
            open_recording(path)
            reported_whole, error = True, ""
        except RecordingError as exc:
            reported_whole, error = False, str(exc)
        out = tmp_path / f"fixed{cut}.mcap"
        kept, recovered_whole = recover(path, out)
        assert recovered_whole == reported_whole == (cut == 0), (cut, error)
        assert "()" not in error and (cut == 0 or re.search("cut short|damaged", error)), (cut, error)
        assert kept == 50 and read_back(out) == (messages, 50), cut  # an independent reader reads it all
        assert main(["recover", str(path), str(tmp_path / f"cli{cut}.mcap")]) == 0
        said = capsys.readouterr().out
        assert ("already whole" in said) == (cut == 0), (cut, said)
    # every record there, to the trailing magic, but the footer points at no summary: damaged for both
    broken = bytearray(whole)
    broken[footer + 9:footer + 17] = (1).to_bytes(8, "little")   # the footer's summary_start
    path = tmp_path / "summary.mcap"
    path.write_bytes(bytes(broken))
    with pytest.raises(RecordingError, match=r"damaged MCAP summary \([^)]") as err:
        open_recording(path)
    assert "recover" in str(err.value)
    kept, whole_now = recover(path, tmp_path / "summary_fixed.mcap")
    assert not whole_now and kept == 50 and read_back(tmp_path / "summary_fixed.mcap") == (messages, 50)


def test_bad_files_give_one_clear_error(tmp_path, tree_file):
    with pytest.raises(RecordingError, match="no such recording"):
        open_recording(tmp_path / "missing.mcap")
    (tmp_path / "text.mcap").write_text("hello, I am not MCAP\n")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        open_recording(tmp_path / "text.mcap")
    other = tmp_path / "other.mcap"
    with open(other, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="x")
        w.finish()
    with pytest.raises(RecordingError, match="profile"):
        open_recording(other)
    head = tmp_path / "head.mcap"
    head.write_bytes(b"\x89MCAP0\r\n\x01\x05")
    with pytest.raises(RecordingError):
        open_recording(head)
    with pytest.raises(RecordingError, match="directory"):
        SessionRecorder(tmp_path / "no" / "such" / "dir.mcap")


DISK_FULL = r"""
import resource, signal, sys
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
resource.setrlimit(resource.RLIMIT_FSIZE, (20_000, 20_000))
from tet_adaptive_ros.cli import main
sys.exit(main(sys.argv[1:]))
"""


def test_disk_full_stops_recording_but_not_the_simulation(tree_file, tmp_path):
    """A file-size limit makes writes fail as a full disk does (EFBIG instead of ENOSPC)."""
    out = tmp_path / "full.mcap"
    cmds = tmp_path / "cmds.yaml"
    cmds.write_text("commands:\n  - at: 0.05\n    wrench: {handle: tip, force: [0, 0, -3]}\n")
    p = subprocess.run([sys.executable, "-c", DISK_FULL, "run", str(tree_file), "--duration", "3", "--commands",
                        str(cmds), "--record", str(out), "--no-record-tree"], capture_output=True, text=True,
                       env=ENV, timeout=300)
    assert "recording stopped" in p.stderr and "Traceback" not in p.stderr, p.stderr
    assert "simulated 3.00 s" in p.stdout and p.returncode == 2
    # not a count of messages handed to a writer that could not write them: what to do instead
    assert "recorded " not in p.stdout, p.stdout
    assert (f"tet-adaptive: error: cannot write the recording {out}: File too large; recording stopped, {out} is "
            f"incomplete: run `tet-adaptive recover {out} FIXED.mcap`") in p.stderr, p.stderr


def test_a_recording_path_that_is_a_fifo_is_refused(session, tmp_path):
    """Opening a FIFO for writing would block until a reader came; recover's rename would replace it."""
    import threading

    os.mkfifo(tmp_path / "fifo")
    said = []

    def open_it():  # in a thread: opening the FIFO for writing (as it was) blocks until a reader comes
        try:
            SessionRecorder(tmp_path / "fifo")
        except RecordingError as exc:
            said.append(str(exc))
    opener = threading.Thread(target=open_it, daemon=True)
    opener.start()
    opener.join(30)
    assert not opener.is_alive(), "SessionRecorder blocked on the FIFO"
    assert len(said) == 1 and "it is a FIFO" in said[0]
    with pytest.raises(RecordingError, match="it is a FIFO"):
        recover(session[0], tmp_path / "fifo")
    assert [p.name for p in tmp_path.iterdir()] == ["fifo"] and not (tmp_path / "fifo").is_file()


def test_memory_stays_bounded_while_recording(tmp_path):
    """Peak Python memory of recording 4x the messages is not 4x (chunks go to disk)."""
    def peak(n):
        tracemalloc.start()
        rec = SessionRecorder(tmp_path / f"m{n}.mcap", chunk_interval_s=0.01, fsync=False, block_when_full=True,
                              chunk_size=64 * 1024)
        payload = encode_clock(0) + bytes(2000)
        for k in range(n):
            rec.write("clock", k, payload)
        rec.close()
        _, top = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        return top
    small, large = peak(2000), peak(8000)
    assert large < 2 * small + 2_000_000


def test_commands_file_errors(tmp_path):
    with pytest.raises(InputError, match="exactly one"):
        parse_commands({"commands": [{"at": 1}]})
    with pytest.raises(InputError, match="three numbers"):
        parse_commands({"commands": [{"at": 1, "wrench": {"handle": "tip", "force": [1, 2]}}]})
    with pytest.raises(InputError, match=">= 0"):
        parse_commands({"commands": [{"at": -1, "poke": {"point": [0, 0, 0]}}]})
    script = parse_commands([{"at": 2, "poke": {"point": [0, 0, 0]}}, {"at": 1, "wrench": {"handle": "a"}}])
    assert [c.kind for c in script.commands] == ["wrench", "poke"]


# --- the CLI as a user runs it -----------------------------------------------------------------------

def run_cli(tet_adaptive_exe, *args):
    return subprocess.run([tet_adaptive_exe, *map(str, args)], capture_output=True, text=True, env=ENV, timeout=300)


def test_cli_session_options_are_checked_before_the_build(tet_adaptive_exe, tmp_path):
    """A bad --commands file or --mesh-rate is said at once: the scene (here a big one) is never built."""
    scene = tmp_path / "big.yaml"
    scene.write_text("body: {kind: box, size: [1, 1, 1], cells: [40, 40, 40]}\nlevels: 2\n"
                     "stiffness: {kind: constant, youngs: 1.0e5, poisson: 0.3}\n")
    bad = tmp_path / "bad.yaml"
    bad.write_text("commands:\n  - at: 1\n    wrench: {handle: tip, force: [1, 2]}\n")
    p = run_cli(tet_adaptive_exe, "run", scene, "--commands", bad)
    assert p.returncode == 2, p.stderr
    assert p.stderr.startswith("tet-adaptive: error:") and "three numbers" in p.stderr and "bad.yaml" in p.stderr
    assert "build" not in p.stdout + p.stderr.split("\n", 1)[-1] and "Traceback" not in p.stderr
    p = run_cli(tet_adaptive_exe, "run", scene, "--record", tmp_path / "x.mcap", "--mesh-rate", "nan")
    assert p.returncode == 2 and "--mesh-rate must be a finite number >= 0, got nan" in p.stderr, p.stderr
    assert not (tmp_path / "x.mcap").exists()


def test_cli_output_folders_that_cannot_be_made_are_one_line_errors(tet_adaptive_exe, session, tmp_path):
    # report, replay --compare and demo write folders: a file in the way is said before any work
    path = session[0]
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder\n")
    sub = blocker / "sub"
    for args, what, target in ((["report", path, "--out", blocker], "figure folder", blocker),
                               (["replay", path, "--compare", "full", "--out", blocker], "figure folder", blocker),
                               (["demo", "--out", sub, "--duration", "0.1"], "demo folder", sub)):
        p = run_cli(tet_adaptive_exe, *args)
        assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
        assert p.stderr.startswith(f"tet-adaptive: error: cannot write the {what} {target}: "), p.stderr
        assert len(p.stderr.splitlines()) == 1, p.stderr
        assert "replayed" not in p.stdout, p.stdout
    assert blocker.read_text() == "not a folder\n"


def test_cli_run_record_report_replay_recover(tet_adaptive_exe, tree_file, tmp_path):
    cmds = tmp_path / "push.yaml"
    cmds.write_text("commands:\n  - at: 0.05\n    wrench: {handle: tip, force: [0, 0, -3]}\n"
                    "  - at: 0.2\n    wrench: {handle: tip, force: [0, 0, 0]}\n")
    out = tmp_path / "push.mcap"
    p = run_cli(tet_adaptive_exe, "run", tree_file, "--duration", "0.4", "--commands", cmds, "--record", out,
                "--json", tmp_path / "push.json")
    assert p.returncode == 0, p.stderr
    assert "commands accepted 2, rejected 0" in p.stdout and str(out) in p.stdout
    # the per-second lines of a plain run (here the one, partial second), on screen and in --json
    assert re.search(r"^t=\s+0\.40 s\s+tets ", p.stdout, re.M), p.stdout
    assert [s["frames"] for s in json.loads((tmp_path / "push.json").read_text())["seconds"]] == [24]
    p = run_cli(tet_adaptive_exe, "replay", out, "--check")
    assert p.returncode == 0 and "reproduced (bitwise)" in p.stdout, p.stdout + p.stderr
    p = run_cli(tet_adaptive_exe, "report", out, "--out", tmp_path / "rep")
    assert p.returncode == 0 and "commands (accepted / rejected)" in p.stdout, p.stderr
    assert (tmp_path / "rep" / "report.png").stat().st_size > 0
    assert json.loads((tmp_path / "rep" / "summary.json").read_text())["frames"] == 24
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(out.read_bytes()[:-200])
    p = run_cli(tet_adaptive_exe, "replay", cut)
    assert p.returncode == 2 and p.stderr.startswith("tet-adaptive: error:") and "recover" in p.stderr
    assert "Traceback" not in p.stderr
    p = run_cli(tet_adaptive_exe, "recover", cut, tmp_path / "whole.mcap")
    assert p.returncode == 0 and "recovered" in p.stdout
    stub = tmp_path / "stub.mcap"  # cut before its first complete chunk: nothing to recover, and said so
    data = out.read_bytes()
    header_end = 17 + int.from_bytes(data[9:17], "little")  # magic, then the header record (opcode, length)
    stub.write_bytes(data[:header_end + 5])
    p = run_cli(tet_adaptive_exe, "recover", stub, tmp_path / "none.mcap")
    assert p.returncode == 1 and "no message of" in p.stderr and "first complete chunk" in p.stderr, p.stderr
    assert "recovered" not in p.stdout and "Traceback" not in p.stderr
    notree = tmp_path / "notree.mcap"
    p = run_cli(tet_adaptive_exe, "run", tree_file, "--duration", "0.1", "--record", notree, "--no-record-tree")
    assert p.returncode == 0, p.stderr
    p = run_cli(tet_adaptive_exe, "replay", notree)
    assert p.returncode == 2 and "carries no tree" in p.stderr and "--tree" in p.stderr
    p = run_cli(tet_adaptive_exe, "run", tree_file, "--record", tmp_path / "nodir" / "x.mcap")
    assert p.returncode == 2 and "tet-adaptive: error: cannot write the recording" in p.stderr


# --- a node session (RealTimeRunner + NodeRecording, as the node wires them; no ROS needed) ---------

def test_node_recording_replays_within_tolerance(tree_file, tmp_path):
    from types import SimpleNamespace

    from tet_adaptive_ros.realtime import RealTimeRunner
    from tet_adaptive_ros.record.node_session import NodeRecording
    from tet_adaptive_ros.tree import load_tree

    tree = load_tree(tree_file)
    body = SimpleNamespace(tree=tree, simulation=SIM, tree_path=tree_file)
    sim = Simulator(tree, sim_config_from_dict(SIM))
    holder = {}
    runner = RealTimeRunner(sim, CommandSettings(), frame_rate=60.0,
                            on_frame=lambda s, stats, events: holder["rec"].after_frame(stats, events)
                            if "rec" in holder else None)
    runner.start()
    time.sleep(0.3)   # the recording starts mid-session, from whatever state the body is in
    path = tmp_path / "node.mcap"
    holder["rec"] = NodeRecording(path, body, sim, runner, {"record_mesh_rate_hz": 10.0, "frame_id": "world"},
                                  on_error=lambda m: holder.setdefault("error", m))
    time.sleep(0.2)
    runner.submit("wrench", "tip", (0, 0, -3), (0, 0, 0), time.time_ns(), 0)
    runner.submit("wrench", "bogus", (0, 0, -3), (0, 0, 0), time.time_ns(), 0)
    time.sleep(0.2)
    runner.submit("poke", "world", tuple(top_point(tree_file)), time.time_ns(), 0)
    assert runner.request("T3", 0.2).wait()[0]
    time.sleep(0.3)
    assert runner.request("reset").wait()[0]
    time.sleep(0.2)
    runner.stop()
    stats = holder["rec"].close()
    assert "error" not in holder and stats.error is None
    source = load_replay_source(path)
    assert source.initial_state is not None and not source.deterministic
    kinds = [e.kind for evs in source.events.values() for e in evs]
    assert {"wrench", "poke", "set", "reset"} <= set(kinds), kinds
    result = replay(source, check=True)
    assert result.check.ok, result.check.first_difference
    assert result.check.mode.startswith("mesh points within") and result.check.compared > 10
    # the node never replaces a recording unless told to (~/record on again, one record_path)
    kept = path.read_bytes()
    with pytest.raises(RecordingExistsError, match="exists") as refused:
        NodeRecording(path, body, sim, runner, {"record_mesh_rate_hz": 10.0, "frame_id": "world"})
    assert refused.value.path == path   # the node says it in its parameters (ros.node.existing_recording_refusal)
    assert path.read_bytes() == kept
    NodeRecording(path, body, sim, runner, {"record_mesh_rate_hz": 10.0, "frame_id": "world",
                                            "record_overwrite": True}).close()
    assert path.read_bytes() != kept and open_recording(path) is not None


def test_a_recording_that_must_not_be_replaced_is_created_exclusively(tmp_path):
    """overwrite=False refuses an existing file and a file another recorder is writing: nothing is lost or mixed."""
    path = tmp_path / "one.mcap"
    first = SessionRecorder(path, overwrite=False, fsync=False)
    with pytest.raises(RecordingExistsError, match="exists") as refused:
        SessionRecorder(path, overwrite=False, fsync=False)  # a second node given the same record_path
    first.close()
    # the ROS-free writer says it in its own arguments (it named "the node's record_overwrite")
    assert str(refused.value) == recording_exists(path) and refused.value.path == path
    assert "node" not in str(refused.value) and "overwrite=True" in str(refused.value)
    kept = path.read_bytes()
    with pytest.raises(RecordingError, match="exists"):
        SessionRecorder(path, overwrite=False)
    assert path.read_bytes() == kept and open_recording(path) is not None
    SessionRecorder(path, fsync=False).close()  # the default (headless runs): replaced


def test_node_recording_keeps_the_mesh_after_a_reset(tree_file, tmp_path):
    # a reset takes simulated time back to 0: the recorded mesh must go on at its rate from there,
    # not wait until the time reached before the reset comes round again (and replay must agree)
    from types import SimpleNamespace

    from tet_adaptive_ros.record.node_session import NodeRecording
    from tet_adaptive_ros.tree import load_tree

    tree = load_tree(tree_file)
    body = SimpleNamespace(tree=tree, simulation=SIM, tree_path=tree_file)
    sim = Simulator(tree, sim_config_from_dict(SIM))
    dt = 1.0 / 60.0
    runner = SimpleNamespace(frame_dt=dt, mesh_builder=SimpleNamespace(color_by="youngs"),
                             commands=SimpleNamespace(settings=CommandSettings()))
    path = tmp_path / "node_reset.mcap"
    rec = NodeRecording(path, body, sim, runner, {"record_mesh_rate_hz": 10.0, "frame_id": "world"})
    for i in range(42):          # 0.7 s, then a reset at the boundary, then 0.5 s
        if i == 30:
            sim.reset()
        rec.after_frame(sim.step(dt))
    assert rec.close().error is None
    mesh = topics.MESH.resolved(topics.NODE_NAME)
    with open(path, "rb") as f:
        times = [m.log_time * 1e-9 for _, _, m in make_reader(f).iter_messages(topics=[mesh])]
    # 0.5 s of frames before the reset (recording from the first frame) and 0.2 s after it, at 10 Hz
    assert sum(t > 0.5 + 1e-6 for t in times) >= 2, times
    source = load_replay_source(path)
    result = replay(source, check=True)
    assert result.check.ok, result.check.first_difference
    assert result.check.compared == 41 + len(times)


# --- report: simulated time and plots across a reset or from a mid-session start -----------------

def synthetic_series(times, commands=()):
    """Return a recording_series-like dict of frames at ``times``, logged on a continuous clock (as a node logs)."""
    t = np.asarray(times, dtype=float)
    n = len(t)
    log_s = np.cumsum(np.full(n, 1 / 60)) + 100.0
    return {"time": t, "tets_per_level": np.tile([5, 3], (n, 1)), "front_tets": np.full(n, 8),
            "substeps": np.full(n, 4), "wall_time": np.full(n, 0.004), "dt": np.full(n, 1 / 240),
            "tet_updates": np.full(n, 100), "guard_events": np.zeros(n, dtype=np.int64),
            "log_time_ns": np.round(log_s * 1e9).astype(np.int64),
            "commands": [c[1:] for c in commands],
            "command_log_time_ns": np.array([round(c[0] * 1e9) for c in commands], dtype=np.int64),
            "command_stock": np.zeros(len(commands), dtype=bool)}


def fake_recording(path="x.mcap"):
    from types import SimpleNamespace
    return SimpleNamespace(path=path, metadata={"source": "node"}, complete=True, message_count=0, channels={},
                           frame_rate=60.0)


def data_lines(ax):
    return [ln for ln in ax.get_lines() if len(ln.get_xdata()) > 2]   # not the axhline/axvline markers


def test_report_simulated_time_sums_the_segments_of_a_reset():
    from tet_adaptive_ros.analysis.report import format_summary, report_figure, summarize
    dt = 1 / 60
    before = dt * np.arange(1, 3946)            # 65.75 s, then a reset
    after = dt * np.arange(1, 38)               # 0.617 s
    # a wrench 0.25 s after the reset, logged on the continuous clock (it acts before frame 3945 + 15)
    series = synthetic_series(np.concatenate([before, after]),
                              commands=[(100.0 + (3945 + 14.5) * dt, 0.25, "wrench", True, "")])
    s = summarize(fake_recording(), series)
    assert s["frames"] == 3982 and s["resets"] == 1 and s["segments"] == 2
    assert s["simulated_s"] == pytest.approx(3982 * dt)
    assert s["segment_spans_s"] == [pytest.approx([0.0, 65.75]), pytest.approx([0.0, 37 * dt])]
    assert "66.37 s simulated in 2 segments (1 reset)" in format_summary(s)
    fig = report_figure(series, dt, "x.mcap")
    try:
        lines = [ln for ax in fig.axes for ln in data_lines(ax)]
        assert len(lines) == 6   # levels 0 and 1, front, substeps, wall time, headroom
        for ln in lines:
            x, y = np.asarray(ln.get_xdata(), dtype=float), np.asarray(ln.get_ydata(), dtype=float)
            assert len(x) == 3982 + 1 and np.isnan(y[3945]) and np.isnan(y).sum() == 1   # broken at the reset
            xs = x[~np.isnan(x)]
            assert np.all(np.diff(xs) > 0)                     # never back to t = 0
            assert xs[-1] == pytest.approx(3982 * dt)
        for ax in fig.axes:
            vertical = {round(float(ln.get_xdata()[0]), 6) for ln in ax.get_lines() if len(ln.get_xdata()) == 2
                        and ln.get_xdata()[0] == ln.get_xdata()[1]}
            assert {65.75, 66.0} <= vertical, vertical   # the reset, and the command after it
    finally:
        fig.clf()


def test_report_simulated_time_of_a_recording_started_mid_session():
    from tet_adaptive_ros.analysis.report import format_summary, summarize
    dt = 1 / 60
    series = synthetic_series(6.0 + dt * np.arange(1, 72))
    s = summarize(fake_recording(), series)
    assert s["frames"] == 71 and s["resets"] == 0 and s["segments"] == 1
    assert s["simulated_s"] == pytest.approx(71 * dt) and s["start_s"] == pytest.approx(6.0)
    assert "71 frames, 1.18 s simulated, from t = 6.00 s" in format_summary(s)
    empty = summarize(fake_recording(), synthetic_series([]))
    assert empty["simulated_s"] == 0.0 and empty["segments"] == 0 and empty["resets"] == 0


def test_report_names_its_speed_figure_headroom_computed_once(monkeypatch):
    """Frame period over compute time is headroom, not the achieved rate (a recording's log times are simulated).

    The summary called it ``real_time_factor_*`` and the plot 'real-time factor'; summarize and
    report_figure each computed it their own way.
    """
    from tet_adaptive_ros.analysis import report as rp
    dt = 1 / 60
    series = synthetic_series(dt * np.arange(1, 61))
    series["wall_time"] = np.full(60, dt / 4)
    series["wall_time"][10], series["wall_time"][11] = 2 * dt, 0.0     # a slow frame, one unmeasured
    calls = []
    real = rp.headroom
    monkeypatch.setattr(rp, "headroom", lambda *a: calls.append(1) or real(*a))
    s = rp.summarize(fake_recording(), series)
    assert not [k for k in s if "real_time" in k]
    assert s["headroom_min"] == pytest.approx(0.5)
    assert s["headroom_mean"] == pytest.approx(60 * dt / series["wall_time"].sum())
    text = rp.format_summary(s)
    assert "headroom (period / compute, mean / worst)" in text and "real-time" not in text
    fig = rp.report_figure(series, dt, "x.mcap")
    try:
        ax = fig.axes[3]
        assert "headroom" in ax.get_ylabel() and "real-time" not in ax.get_ylabel()
        y = np.asarray(data_lines(ax)[0].get_ydata(), dtype=float)
        assert np.isnan(y[11]) and np.nanmin(y) == pytest.approx(s["headroom_min"])
    finally:
        fig.clf()
    assert len(calls) == 2   # once for the summary, once for the figure: one helper


def test_report_follows_a_frame_rate_changed_during_the_session():
    """A node's ``sim_rate_hz`` set at run time: the frame period was the recording's first rate throughout."""
    from tet_adaptive_ros.analysis.report import frame_periods, report_figure, summarize
    # 1 s at 60 Hz, sim_rate_hz -> 20 Hz for 1 s, a reset, 1 s more at 20 Hz
    times = np.concatenate([np.arange(1, 61) / 60, 1.0 + np.arange(1, 21) / 20, np.arange(1, 21) / 20])
    series = synthetic_series(times)
    series["substeps"] = np.concatenate([np.full(60, 4), np.full(40, 12)])   # dt 1/240 throughout
    series["wall_time"] = np.full(100, 0.01)
    periods = frame_periods(series, fake_recording())
    assert periods[:60] == pytest.approx(1 / 60) and periods[60:] == pytest.approx(1 / 20)
    s = summarize(fake_recording(), series)
    assert s["resets"] == 1 and s["simulated_s"] == pytest.approx(3.0)
    assert s["segment_spans_s"] == [pytest.approx([0.0, 2.0]), pytest.approx([0.0, 1.0])]
    assert s["headroom_mean"] == pytest.approx(3.0 / 1.0) and s["headroom_min"] == pytest.approx(1.667, rel=1e-3)
    fig = report_figure(series, periods, "x.mcap")
    try:
        period_line = [ln for ln in fig.axes[2].get_lines() if ln.get_label() == "frame period (real time)"]
        y = np.asarray(period_line[0].get_ydata(), dtype=float)
        assert set(np.round(y[~np.isnan(y)], 3)) == {16.667, 50.0}
        x = np.asarray(data_lines(fig.axes[0])[0].get_xdata(), dtype=float)
        assert np.nanmax(x) == pytest.approx(3.0)   # the session axis goes on across the reset
    finally:
        fig.clf()
    # a recording without per-frame steps (another tool's) falls back to its frame rate
    series["dt"] = np.zeros(100)
    assert frame_periods(series, fake_recording()) == pytest.approx(np.full(100, 1 / 60))


def test_timeline_computes_segments_and_session_time_once():
    """``segment`` and ``session`` were properties recomputed (a Python loop over segments) on every access."""
    from tet_adaptive_ros.analysis.timeline import Timeline
    dt = 1 / 60
    tl = Timeline.of(np.concatenate([dt * np.arange(1, 5), dt * np.arange(1, 4)]), dt)
    assert tl.segment is tl.segment and tl.session is tl.session
    assert tl.segment.tolist() == [0, 0, 0, 0, 1, 1, 1]
    assert tl.session[4:] == pytest.approx(4 * dt + dt * np.arange(1, 4))


def test_report_of_a_node_recording_started_mid_session_with_a_reset(tree_file, tmp_path):
    from types import SimpleNamespace

    from tet_adaptive_ros.analysis.report import compare_figures, report
    from tet_adaptive_ros.record.node_session import NodeRecording
    from tet_adaptive_ros.tree import load_tree

    tree = load_tree(tree_file)
    body = SimpleNamespace(tree=tree, simulation=SIM, tree_path=tree_file)
    sim = Simulator(tree, sim_config_from_dict(SIM))
    dt = 1.0 / 60.0
    for _ in range(30):          # 0.5 s before the recording starts
        sim.step(dt)
    runner = SimpleNamespace(frame_dt=dt, mesh_builder=SimpleNamespace(color_by="youngs"),
                             commands=SimpleNamespace(settings=CommandSettings()))
    path = tmp_path / "mid_reset.mcap"
    rec = NodeRecording(path, body, sim, runner, {"record_mesh_rate_hz": 10.0, "frame_id": "world"})
    for i in range(40):          # the first frame starts the recording; a reset before the 25th
        if i == 24:
            sim.reset()
        rec.after_frame(sim.step(dt))
    assert rec.close().error is None
    summary, _ = report(open_recording(path), tmp_path / "rep")
    assert summary["frames"] == 39 and summary["resets"] == 1 and summary["segments"] == 2
    assert summary["simulated_s"] == pytest.approx(39 * dt)
    assert summary["start_s"] == pytest.approx(31 * dt)   # the state after the first frame recorded
    assert json.loads((tmp_path / "rep" / "summary.json").read_text())["simulated_s"] == pytest.approx(39 * dt)
    source = load_replay_source(path)
    a = replay(source, keep_positions=True)
    assert a.simulated_s == pytest.approx(39 * dt) and a.timeline.resets == 1
    commands = [(ev.time_ns * 1e-9, ev.kind, ev.accepted, ev.reason) for evs in source.events.values() for ev in evs]
    comp, _ = compare_figures("a", a, "b", a, dt, tmp_path / "cmp", commands)
    assert comp["simulated_s"] == pytest.approx(39 * dt) and comp["resets"] == 1


def test_cli_demo_runs_a_whole_session(tet_adaptive_exe, tmp_path):
    p = run_cli(tet_adaptive_exe, "demo", "--out", tmp_path / "demo", "--duration", "3.5")
    assert p.returncode == 0, p.stderr
    assert re.search(r"commands \(accepted / rejected\)\s+3 / 0", p.stdout), p.stdout  # at 0.5, 2, 3 s
    assert (tmp_path / "demo" / "session.mcap").is_file() and (tmp_path / "demo" / "report" / "report.png").is_file()
    assert "Foxglove" in p.stdout and "ros2 bag play" in p.stdout
    assert replay(load_replay_source(tmp_path / "demo" / "session.mcap"), check=True).check.ok


def node_like_recording(tree_file, path, mid_session):
    """Record 12 frames of a node-like session pushing on ``tip``: from t = 0 (``record:=true``) or mid-session.

    Mid-session: the body was pushed 20 frames before ``~/record``, so the recorded front is refined.
    """
    from types import SimpleNamespace

    from tet_adaptive_ros.commands import CommandProcessor
    from tet_adaptive_ros.record.node_session import NodeRecording
    from tet_adaptive_ros.tree import load_tree

    tree = load_tree(tree_file)
    sim = Simulator(tree, sim_config_from_dict(SIM))
    dt = 1.0 / 60.0
    proc = CommandProcessor(sim, CommandSettings())
    runner = SimpleNamespace(frame_dt=dt, mesh_builder=SimpleNamespace(color_by="youngs"), commands=proc)
    if mid_session:
        proc.wrench("tip", (0.0, 0.0, -3.0))
        for _ in range(20):
            sim.step(dt)
    rec = NodeRecording(path, SimpleNamespace(tree=tree, simulation=SIM, tree_path=tree_file), sim, runner,
                        {"record_mesh_rate_hz": 10.0, "frame_id": "world"})
    if not mid_session:
        rec.start()   # as the node does with record:=true: before the first frame
    for i in range(12):
        events = proc.before_frame()
        if i == 1 and not mid_session:
            events.append(proc.wrench("tip", (0.0, 0.0, -3.0)))
        rec.after_frame(sim.step(dt), events)
    assert rec.close().error is None
    return tree


@pytest.mark.parametrize("mid_session", [False, True], ids=["record_at_start", "record_mid_session"])
def test_compare_of_a_node_recording_runs_its_own_front(tree_file, tmp_path, mid_session):
    """The recorded starting front was restored over the compared mode: full ran level 0, or the recorded front."""
    path = tmp_path / "node.mcap"
    tree = node_like_recording(tree_file, path, mid_session)
    source = load_replay_source(path)
    assert source.initial_state is not None
    recorded = replay(source, keep_positions=True)
    if mid_session:   # the recorded front is refined: neither all level 0 nor the leaves
        assert 0 < recorded.frames[0]["tets_per_level"][0] < tree.level_offsets[1]
    n_levels = tree.n_levels
    for spec, level in [("full", n_levels - 1)] + [(f"level:{k}", k) for k in range(n_levels - 1)]:
        run = replay(source, overrides=parse_compare(spec, tree), keep_positions=True)
        size = int(tree.level_offsets[level + 1] - tree.level_offsets[level])
        want = [size if k == level else 0 for k in range(n_levels)]
        assert all(f["tets_per_level"] == want for f in run.frames), (spec, run.frames[0]["tets_per_level"])
        # the recorded state mapped onto that front: the first frame starts where the recording was
        err = np.linalg.norm(run.positions[0] - recorded.positions[0], axis=1).max()
        sag = np.linalg.norm(recorded.positions[0] - tree.render_positions, axis=1).max()
        assert not mid_session or err < 0.5 * sag, (spec, err, sag)
    # an adaptive compare goes on from the recorded front
    t3 = replay(source, overrides=parse_compare("T3:0.5"), keep_positions=True)
    assert t3.frames[0]["time"] == pytest.approx(recorded.frames[0]["time"])


@pytest.mark.parametrize("tolerance", ["-1", "nan", "inf", "-inf"])
def test_replay_tolerance_must_be_a_finite_number_at_least_zero(tree_file, tmp_path, capsys, tolerance):
    """-1 failed the check with a wrong reason ("marker bytes differ"), nan and inf let any difference through."""
    from tet_adaptive_ros.cli import main

    path = tmp_path / "node.mcap"
    node_like_recording(tree_file, path, mid_session=False)
    assert main(["replay", str(path), "--check", f"--tolerance={tolerance}"]) == 2
    out, err = capsys.readouterr()
    want = f"--tolerance must be a finite number >= 0 (metres), got {float(tolerance)}"
    assert err.strip() == f"tet-adaptive: error: {want}"
    assert "replayed" not in out and "check:" not in out
    with pytest.raises(InputError, match="tolerance must be a finite number >= 0"):
        replay(load_replay_source(path), check=True, tolerance=float(tolerance))
    assert main(["replay", str(path), "--check", "--tolerance", "0"]) == 0   # 0 is a tolerance (points equal)


def test_replay_refuses_options_that_cannot_apply(tree_file, tmp_path, capsys):
    """--tolerance without --check and --out without --compare were ignored; --check of a stock bag 'differed'."""
    from tet_adaptive_ros.cli import main

    path = tmp_path / "node.mcap"
    node_like_recording(tree_file, path, mid_session=False)
    stock = write_stock_bag(tmp_path / "stock.mcap")
    for args, message in (
            ([path, "--tolerance", "1e-3"], "--tolerance needs --check: it is the mesh point tolerance of the check"),
            ([path, "--out", tmp_path / "figs"], "--out needs --compare: it is the folder of --compare's figures"),
            ([stock, "--tree", tree_file, "--check"], f"--check: {stock} is a stock ros2 bag, not a tet_adaptive_ros "
             f"session recording: it holds the commands sent to the node, none of its outputs, so there is nothing "
             f"to check (replay it without --check)"),
            ([stock, "--check"], "nothing to check")):   # said before the tree it lacks is asked for
        assert main(["replay", *map(str, args)]) == 2, args
        out, err = capsys.readouterr()
        assert err.startswith("tet-adaptive: error: ") and message in err and len(err.splitlines()) == 1, err
        assert "replayed" not in out, out
    assert not (tmp_path / "figs").exists()
    assert main(["replay", str(stock), "--tree", str(tree_file)]) == 0   # without --check it replays
    assert main(["replay", str(path), "--check", "--tolerance", "1e-3"]) == 0
    assert "--tolerance does not apply" not in capsys.readouterr().err   # a node recording: within it


def test_replay_says_a_tolerance_does_not_apply_to_a_headless_recording(session, capsys):
    """A headless recording is checked bitwise: a --tolerance given with it was ignored without a word."""
    from tet_adaptive_ros.cli import main
    assert main(["replay", str(session[0]), "--check", "--tolerance", "1e-3"]) == 0
    err = capsys.readouterr().err
    assert f"warning: --tolerance does not apply: {session[0]} is a headless recording, checked bitwise" in err


def test_compare_frame_time_follows_a_recorded_frame_rate_change(tree_file, tmp_path, monkeypatch, capsys):
    """frame_time.png drew the first frame period throughout; run A was labelled 'recorded' with the replay's times."""
    from types import SimpleNamespace

    from tet_adaptive_ros.analysis import report as rp
    from tet_adaptive_ros.cli import main
    from tet_adaptive_ros.record.node_session import NodeRecording
    from tet_adaptive_ros.tree import load_tree

    tree = load_tree(tree_file)
    sim = Simulator(tree, sim_config_from_dict(SIM))
    runner = SimpleNamespace(frame_dt=1 / 60, mesh_builder=SimpleNamespace(color_by="youngs"),
                             commands=SimpleNamespace(settings=CommandSettings()))
    path = tmp_path / "rate.mcap"
    rec = NodeRecording(path, SimpleNamespace(tree=tree, simulation=SIM, tree_path=tree_file), sim, runner,
                        {"record_mesh_rate_hz": 10.0, "frame_id": "world"})
    rec.start()
    for i in range(24):   # sim_rate_hz 60 -> 120 after 12 frames
        if i == 12:
            runner.frame_dt = 1 / 120
        rec.after_frame(sim.step(runner.frame_dt))
    assert rec.close().error is None
    source = load_replay_source(path)
    a = replay(source, keep_positions=True)
    assert a.frame_periods == pytest.approx([1 / 60] * 12 + [1 / 120] * 12)
    assert a.simulated_s == pytest.approx(12 / 60 + 12 / 120)
    drawn = {}

    def keep_lines(fig, out):
        drawn[Path(out).name] = {ln.get_label(): np.asarray(ln.get_ydata(), dtype=float)
                                 for ln in fig.axes[0].get_lines()}

    monkeypatch.setattr(rp, "_save_figure", keep_lines)
    assert main(["replay", str(path), "--compare", "level:0", "--out", str(tmp_path / "cmp")]) == 0
    out = capsys.readouterr().out
    period = drawn["frame_time.png"]["frame period"]
    assert period.tolist() == pytest.approx([1e3 / 60] * 12 + [1e3 / 120] * 12)
    # run A's wall times are this replay's, measured as run B's: not the recorded ones
    assert "compare replayed (adaptive) vs level:0" in out, out
    assert any(k.startswith("replayed (adaptive) (mean") for k in drawn["frame_time.png"])
    assert json.loads((tmp_path / "cmp" / "compare.json").read_text())["a"] == "replayed (adaptive)"
