"""The node under load: publish rate, mesh cost, command latency, real-time factor, start-up.

    python bench/node_rate.py --json node_rate.json                 # the default body
    python bench/node_rate.py --scene bunny --json node_bunny.json  # the bunny (shared test model)

Runs ``sim_node`` in its own process (its own ROS_DOMAIN_ID, localhost discovery, the shipped
Fast DDS profile, a warm kernel and tree cache: the node is started once before the timed
start so that the body is built and the kernels compiled) and, from this process:

1. waits for the first ``~/mesh`` (``startup_s``: process start to first marker; the node's
   own figure, from its log, is ``startup_node_s``);
2. watches it at rest for ``--rest`` s (``real_time_factor_at_rest``);
3. for ``--duration`` s pushes a handle (``~/wrench``, a force switched on and off every 0.5 s)
   and pokes the surface (``/clicked_point``) once a second (``real_time_factor``,
   ``achieved_rate_hz`` from the markers received, ``mesh_publish_ms`` the node's mesh build
   (simulation thread) + encode and publish (executor) per published frame, from
   ``~/front_stats``);
4. ``command_to_marker_ms``: for each switch-on of the force, the time from sending it to the
   first marker whose handle vertices moved along the force (median and worst).

The bunny gets a handle ``back`` (a 2 cm sphere on its back, as in bench/local_push.py).
Prints and writes one JSON object. Not a test: the figures depend on the machine.
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from _common import parse_bench_args, write_results

ROOT = Path(__file__).resolve().parents[1]
MODELS = ROOT.parent / "shared" / "data" / "models"
NODE = "/tet_adaptive_sim"


def marker_points(data):
    """Return ``(stamp s, points (N, 3))`` of a CDR-encoded visualization_msgs/Marker, read with numpy.

    A typed Marker of 20k points takes this client ~100 ms to deserialize: it would measure
    itself, not the node.
    """
    def string_end(off):
        n = int(np.frombuffer(data, "<u4", 1, off)[0])
        return off + 4 + n

    def align(off, a):
        return off + (-(off - 4)) % a  # alignment counts from the end of the 4-byte encapsulation

    sec, nanosec = np.frombuffer(data, "<i4", 2, 4)
    off = string_end(12)                       # header.frame_id
    off = string_end(align(off, 4))            # ns
    off = align(off, 4) + 12                   # id, type, action
    off = align(off, 8) + 8 * 7 + 8 * 3        # pose, scale
    off = align(off, 4) + 16 + 8 + 1           # color, lifetime, frame_locked
    off = align(off, 4)
    n = int(np.frombuffer(data, "<u4", 1, off)[0])
    off = align(off + 4, 8) if n else off + 4
    return sec + 1e-9 * nanosec, np.frombuffer(data, "<f8", 3 * n, off).reshape(n, 3)


def bunny_scene(folder):
    """Return the bunny scene with a handle on its back (YAML path)."""
    import yaml

    scene = yaml.safe_load((ROOT / "config" / "scenes" / "bunny.yaml").read_text())
    scene["simulation"]["handles"] = [{"name": "back", "shape": "sphere", "center": [0.03, -0.01, 0.093],
                                       "radius": 0.02}]
    scene["body"]["path"] = str(MODELS / "bunny_6.6k.obj")
    path = Path(folder) / "bunny_node.yaml"
    path.write_text(yaml.safe_dump(scene))
    return path


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", choices=["default", "bunny"], default="default")
    ap.add_argument("--duration", type=float, default=20.0, help="seconds of pushing and poking")
    ap.add_argument("--rest", type=float, default=4.0, help="seconds watched at rest first")
    ap.add_argument("--force", type=float, default=None, help="push force, N (default: by scene)")
    ap.add_argument("--threads", type=int, default=1, help="the node's numba_threads")
    ap.add_argument("--json", metavar="OUT.json")
    args = parse_bench_args(ap, argv)

    tmp = Path(tempfile.mkdtemp(prefix="node_rate_"))
    env = dict(os.environ, ROS_DOMAIN_ID=str(100 + os.getpid() % 100), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               FASTRTPS_DEFAULT_PROFILES_FILE=str(ROOT / "config" / "fastdds.xml"), PYTHONUNBUFFERED="1")
    os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE",
                                           "FASTRTPS_DEFAULT_PROFILES_FILE")})
    params = ["-p", f"numba_threads:={args.threads}"]
    if args.scene == "bunny":
        # a poke of the default 2 N on a 1 cm patch of the soft (1e4 Pa) top would tear it: 0.3 N
        params += ["-p", f"scene_file:={bunny_scene(tmp)}", "-p", "poke_force_n:=0.3"]
        handle, force = "back", args.force or 1.0
        push_dir = np.array([0.0, 0.0, -1.0])
    else:
        handle, force = "tip", args.force or 5.0
        push_dir = np.array([0.0, 1.0, 0.0])
    exe = str(Path(sys.executable).parent / "sim_node")
    cmd = [exe, "--ros-args"] + params

    # a first start builds and caches the body and loads the kernel cache: the timed start is warm
    proc = subprocess.Popen(cmd, env=env, stdout=open(tmp / "warm.log", "w"), stderr=subprocess.STDOUT)
    t0 = time.monotonic()
    while "start-up" not in (tmp / "warm.log").read_text() and proc.poll() is None and time.monotonic() - t0 < 900:
        time.sleep(0.1)
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=30)

    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PointStamped, WrenchStamped
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from visualization_msgs.msg import Marker

    rclpy.init()
    node = rclpy.create_node("node_rate_bench")
    lock = threading.Lock()
    meshes, stats = [], []

    def on_mesh(data):
        stamp, pts = marker_points(data)
        with lock:
            meshes.append((time.monotonic(), stamp, pts))

    def on_stats(m):
        with lock:
            stats.append((time.monotonic(), {kv.key: kv.value for kv in m.status[0].values}))

    latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL, reliability=ReliabilityPolicy.RELIABLE)
    node.create_subscription(Marker, NODE + "/mesh", on_mesh, latched, raw=True)
    node.create_subscription(DiagnosticArray, NODE + "/front_stats", on_stats, 10)
    wrench_pub = node.create_publisher(WrenchStamped, NODE + "/wrench", 10)
    point_pub = node.create_publisher(PointStamped, "/clicked_point", 10)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    threading.Thread(target=executor.spin, daemon=True).start()

    t_launch = time.monotonic()
    proc = subprocess.Popen(cmd, env=env, stdout=open(tmp / "node.log", "w"), stderr=subprocess.STDOUT)
    while not meshes and time.monotonic() - t_launch < 300:
        time.sleep(0.005)
    startup_s = time.monotonic() - t_launch
    m = re.search(r"start-up ([0-9.]+) s", (tmp / "node.log").read_text())
    startup_node_s = float(m.group(1)) if m else float("nan")

    rest_pts = meshes[0][2]
    if args.scene == "bunny":
        centre = np.array([0.03, -0.01, 0.093])
        ids = np.flatnonzero(np.linalg.norm(rest_pts - centre, axis=1) < 0.02)
    else:
        ids = np.flatnonzero(rest_pts[:, 0] > 0.19)

    def stats_window(t_a, t_b, key):
        with lock:
            vals = [float(s[key]) for t, s in stats if t_a <= t <= t_b and key in s]
        return vals

    time.sleep(1.0)  # the first second after start-up: transients of the first frames
    t_rest = time.monotonic()
    time.sleep(args.rest)
    rtf_rest = stats_window(t_rest + 1.0, time.monotonic(), "real_time_factor")
    substeps_rest = stats_window(t_rest, time.monotonic(), "substeps")
    front_rest = stats_window(t_rest, time.monotonic(), "front_tets")

    def wrench(f):
        msg = WrenchStamped()
        msg.header.frame_id = handle
        msg.wrench.force.x, msg.wrench.force.y, msg.wrench.force.z = map(float, f)
        wrench_pub.publish(msg)

    latencies = []
    t_push = time.monotonic()
    next_poke = t_push + 0.25
    while time.monotonic() - t_push < args.duration:
        with lock:
            base = meshes[-1][2][ids].mean(axis=0)
            n_before = len(meshes)
        t_send = time.monotonic()
        on_until = t_send + 0.5
        seen = False
        while time.monotonic() < on_until:
            wrench(force * push_dir)  # keep it alive under command_timeout_s
            with lock:
                new = meshes[n_before:]
            if not seen:
                for t_recv, _stamp, pts in new:
                    if (pts[ids].mean(axis=0) - base) @ push_dir > 1e-5:
                        latencies.append(1e3 * (t_recv - t_send))
                        seen = True
                        break
            if time.monotonic() >= next_poke:
                with lock:
                    pts = meshes[-1][2]
                target = pts[np.argmax(pts[:, 2])]  # the top of the body
                msg = PointStamped()
                msg.header.frame_id = "world"
                msg.point.x, msg.point.y, msg.point.z = map(float, target)
                point_pub.publish(msg)
                next_poke += 1.0
            time.sleep(0.02)
        wrench((0.0, 0.0, 0.0))
        time.sleep(0.5)
    t_end = time.monotonic()
    with lock:
        recv = [t for t, _, _ in meshes if t_push <= t <= t_end]
    achieved = (len(recv) - 1) / (recv[-1] - recv[0]) if len(recv) > 1 else 0.0
    rtf_push = stats_window(t_push + 0.5, t_end, "real_time_factor")
    build = stats_window(t_push, t_end, "mesh_build_ms")
    publish = stats_window(t_push, t_end, "mesh_publish_ms")
    front = stats_window(t_push, t_end, "front_tets")
    substeps = stats_window(t_push, t_end, "substeps")
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=30)
    executor.shutdown()
    rclpy.try_shutdown()
    last_points = len(rest_pts)
    result = {
        "scene": args.scene, "threads": args.threads, "render_points": int(last_points),
        "achieved_rate_hz": round(achieved, 2),
        "mesh_publish_ms": round(float(np.mean(np.add(build, publish))), 3) if build else None,
        "mesh_build_ms": round(float(np.mean(build)), 3) if build else None,
        "mesh_encode_publish_ms": round(float(np.mean(publish)), 3) if publish else None,
        "command_to_marker_ms": round(float(np.median(latencies)), 1) if latencies else None,
        "command_to_marker_ms_worst": round(float(np.max(latencies)), 1) if latencies else None,
        "pushes": len(latencies),
        "real_time_factor": round(float(np.mean(rtf_push)), 3) if rtf_push else None,
        "real_time_factor_min": round(float(np.min(rtf_push)), 3) if rtf_push else None,
        "real_time_factor_at_rest": round(float(np.mean(rtf_rest)), 3) if rtf_rest else None,
        "front_tets_mean": round(float(np.mean(front)), 1) if front else None,
        "front_tets_at_rest": round(float(np.mean(front_rest)), 1) if front_rest else None,
        "substeps_per_frame_at_rest": round(float(np.mean(substeps_rest)), 1) if substeps_rest else None,
        "substeps_per_frame_mean": round(float(np.mean(substeps)), 1) if substeps else None,
        "startup_s": round(startup_s, 2), "startup_node_s": startup_node_s,
    }
    write_results(result, args.json)
    return 0


if __name__ == "__main__":
    from _common import bench_main

    raise SystemExit(bench_main(main))
