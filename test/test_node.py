"""The node for real: sim_node in its own process, watched and pushed over real topics (Fast DDS).

Each test run uses its own ROS_DOMAIN_ID and ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST; the
node runs with the shipped Fast DDS profile and a private cache directory (the default body is
built once per run). One node process serves the tests of this module in order; the signal
tests start their own.
"""

import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.ros

ROOT = Path(__file__).resolve().parents[1]
NODE = "/tet_adaptive_sim"
DOMAIN = str(1 + os.getpid() % 200)
RATE = 30.0


@pytest.fixture(scope="module")
def ros_env(tmp_path_factory):
    env = {"ROS_DOMAIN_ID": DOMAIN, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
           "FASTRTPS_DEFAULT_PROFILES_FILE": str(ROOT / "config" / "fastdds.xml"),
           "XDG_CACHE_HOME": str(tmp_path_factory.mktemp("cache")), "PYTHONUNBUFFERED": "1"}
    os.environ.update(env)  # this process's client joins the same domain
    return dict(os.environ, **env)


def start_node(exe, env, log, *params):
    """sim_node with ``params`` (``name:=value``), its output going to the file ``log``."""
    args = [exe, "--ros-args"]
    for p in params:
        args += ["-p", p]
    proc = subprocess.Popen(args, env=env, stdout=open(log, "w"), stderr=subprocess.STDOUT, cwd=Path(log).parent)
    proc.log = Path(log)
    return proc


def stop_node(proc, sig=signal.SIGINT, timeout=10.0):
    """Send ``sig``; returns (exit code or None, seconds to exit, output)."""
    t0 = time.monotonic()
    proc.send_signal(sig)
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        return None, timeout, proc.log.read_text()
    return proc.returncode, time.monotonic() - t0, proc.log.read_text()


class _Lazy:
    """A received message kept as CDR bytes, deserialized on first use."""

    def __init__(self, data, msg_type):
        self._data, self._type, self._msg = data, msg_type, None

    def __getattr__(self, name):
        if self._msg is None:
            from rclpy.serialization import deserialize_message

            self._msg = deserialize_message(self._data, self._type)
        return getattr(self._msg, name)


class Client:
    """An rclpy node in this process: records ~/mesh, ~/front_stats, ~/front and /diagnostics."""

    def __init__(self, domain_id=None):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PointStamped, WrenchStamped
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from std_srvs.srv import SetBool, Trigger
        from visualization_msgs.msg import Marker

        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain_id)  # None: ROS_DOMAIN_ID
        self.node = rclpy.create_node("test_client", context=self.context)
        # deep queues: a client slowed by a busy machine must not drop what the node published
        latched = QoSProfile(depth=100, durability=DurabilityPolicy.TRANSIENT_LOCAL,
                             reliability=ReliabilityPolicy.RELIABLE)
        self.lock = threading.Lock()
        self.msgs = {"mesh": [], "front_stats": [], "front": [], "diagnostics": []}
        for key, typ, topic, qos in (("mesh", Marker, NODE + "/mesh", latched),
                                     ("front", Marker, NODE + "/front", latched),
                                     ("front_stats", DiagnosticArray, NODE + "/front_stats", 100),
                                     ("diagnostics", DiagnosticArray, "/diagnostics", 100)):
            # raw: the callback only stores bytes, so this client keeps up on a busy machine
            self.node.create_subscription(typ, topic, lambda m, k=key, t=typ: self._got(k, _Lazy(m, t)), qos,
                                          raw=True)
        self.wrench_pub = self.node.create_publisher(WrenchStamped, NODE + "/wrench", 10)
        self.point_pub = self.node.create_publisher(PointStamped, "/clicked_point", 10)
        self.srv = {name: self.node.create_client(typ, NODE + "/" + name)
                    for name, typ in (("reset", Trigger), ("pause", SetBool), ("step", Trigger),
                                      ("record", SetBool))}
        self.Trigger, self.SetBool = Trigger, SetBool
        self.WrenchStamped, self.PointStamped = WrenchStamped, PointStamped
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()

    def _got(self, key, msg):
        with self.lock:
            self.msgs[key].append((time.monotonic(), msg))

    def since(self, key, t):
        with self.lock:
            return [(s, m) for s, m in self.msgs[key] if s >= t]

    def last(self, key):
        with self.lock:
            return self.msgs[key][-1][1] if self.msgs[key] else None

    def wait_for(self, key, n=1, after=0.0, timeout=20.0):
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            got = self.since(key, after)
            if len(got) >= n:
                return got
            time.sleep(0.01)
        raise AssertionError(f"{n} messages on {key} did not arrive within {timeout} s")

    def stats(self):
        """Return the latest ~/front_stats as {key: float or str}."""
        msg = self.last("front_stats")
        out = {}
        for kv in msg.status[0].values:
            try:
                out[kv.key] = float(kv.value)
            except ValueError:
                out[kv.key] = kv.value
        return out

    def wrench(self, frame_id, force=(0.0, 0.0, 0.0), torque=(0.0, 0.0, 0.0)):
        msg = self.WrenchStamped()
        msg.header.frame_id = frame_id
        msg.wrench.force.x, msg.wrench.force.y, msg.wrench.force.z = map(float, force)
        msg.wrench.torque.x, msg.wrench.torque.y, msg.wrench.torque.z = map(float, torque)
        self.wrench_pub.publish(msg)

    def click(self, point, frame_id="world"):
        msg = self.PointStamped()
        msg.header.frame_id = frame_id
        msg.point.x, msg.point.y, msg.point.z = map(float, point)
        self.point_pub.publish(msg)

    def call(self, name, data=None, timeout=10.0):
        cli = self.srv[name]
        assert cli.wait_for_service(timeout_sec=timeout), f"service {name} not available"
        req = self.SetBool.Request(data=data) if data is not None else self.Trigger.Request()
        fut = cli.call_async(req)
        t0 = time.monotonic()
        while not fut.done() and time.monotonic() - t0 < timeout:
            time.sleep(0.01)
        assert fut.done(), f"service {name} did not answer"
        return fut.result()

    def set_parameter(self, name, value, timeout=10.0):
        from rcl_interfaces.msg import Parameter
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter as P

        cli = self.node.create_client(SetParameters, NODE + "/set_parameters")
        assert cli.wait_for_service(timeout_sec=timeout)
        req = SetParameters.Request(parameters=[Parameter(name=name, value=P(name, value=value)
                                                          .get_parameter_value())])
        fut = cli.call_async(req)
        t0 = time.monotonic()
        while not fut.done() and time.monotonic() - t0 < timeout:
            time.sleep(0.01)
        return fut.result().results[0]

    def get_parameter(self, name, timeout=10.0):
        from rcl_interfaces.srv import GetParameters
        from rclpy.parameter import parameter_value_to_python

        cli = self.node.create_client(GetParameters, NODE + "/get_parameters")
        assert cli.wait_for_service(timeout_sec=timeout)
        fut = cli.call_async(GetParameters.Request(names=[name]))
        t0 = time.monotonic()
        while not fut.done() and time.monotonic() - t0 < timeout:
            time.sleep(0.01)
        return parameter_value_to_python(fut.result().values[0])

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        self.context.try_shutdown()


def assert_rate(got, expected):
    """Check the receive rate of ``got`` [(monotonic s, msg)]: never above ``expected`` + 10 %, and not far below.

    The lower bound leaves room for a busy machine (a CI runner's neighbours delay the node's timer and
    this client alike); a node that published at half its rate, or at the simulator's rate, still fails.
    """
    rate = (len(got) - 1) / (got[-1][0] - got[0][0])
    assert 0.7 * expected <= rate <= 1.1 * expected, rate
    return rate


def points(marker):
    return np.array([[p.x, p.y, p.z] for p in marker.points])


@pytest.fixture(scope="module")
def node(ros_env, sim_node_exe, tmp_path_factory):
    proc = start_node(sim_node_exe, ros_env, tmp_path_factory.mktemp("node") / "node.log")
    print("NODEDIR", proc.log.parent)
    client = Client()
    try:
        client.wait_for("mesh", timeout=120.0)  # first run: builds and caches the default body
        yield proc, client
    finally:
        code, _, out = stop_node(proc)
        client.close()
        print(out)


def test_publishes_mesh_and_stats_at_the_set_rate(node):
    proc, client = node
    t0 = time.monotonic() + 1.0
    time.sleep(4.0)
    meshes = client.since("mesh", t0)
    stats = client.since("front_stats", t0)
    for got in (meshes, stats):
        assert_rate(got, RATE)
    marker = meshes[-1][1]
    assert marker.type == marker.TRIANGLE_LIST and marker.header.frame_id == "world"
    assert len(marker.points) % 3 == 0 and len(marker.points) > 0
    assert len(marker.colors) == len(marker.points)
    assert not marker.frame_locked
    # stamps are simulated time and advance
    s0, s1 = (m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec for m in (meshes[0][1], marker))
    assert s1 > s0
    st = client.stats()
    for key in ("frame", "time", "front_tets", "substeps", "dt", "tet_updates", "max_strain", "guard_events",
                "guard_resets", "publish_rate_hz", "real_time_factor", "commands_accepted",
                "commands_rejected_unknown_handle"):
        assert key in st, key
    assert st["real_time_factor"] > 0.1  # it runs (bench/node_rate.py measures how fast)
    front = client.wait_for("front", timeout=5.0)[-1][1]
    assert front.type == front.LINE_LIST and len(front.points) % 2 == 0 and len(front.colors) == len(front.points)


def _stamp(marker):
    return marker.header.stamp.sec + 1e-9 * marker.header.stamp.nanosec


def _reset_and_settle(client, sim_seconds=3.0, timeout=120.0):
    """Reset the body and wait until ``sim_seconds`` of simulated time have passed.

    The sag settles meanwhile; on a busy machine simulated time runs slower than the wall clock.
    """
    t_reset = time.monotonic()
    assert client.call("reset").success
    # meshes from before the reset may still be on their way: wait for the first one after it
    _first(client, "mesh", t_reset, lambda m: _stamp(m) < 1.0, timeout=timeout)
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        last = client.last("mesh")
        if _stamp(last) >= sim_seconds:  # the meshes come in order: this one is after the reset
            return
        time.sleep(0.05)
    raise AssertionError(f"{sim_seconds} s of simulated time did not pass within {timeout} s")


def _wait_sim(client, seconds, timeout=120.0):
    """Wait for ``seconds`` of simulated time (the mesh stamps), however fast the machine runs."""
    start = _stamp(client.last("mesh"))
    t0 = time.monotonic()
    while _stamp(client.last("mesh")) < start + seconds:
        assert time.monotonic() - t0 < timeout, f"{seconds} s of simulated time did not pass"
        time.sleep(0.02)


def _value(stats_msg, key):
    """One value of a ~/front_stats message, as float."""
    return float(next(kv.value for kv in stats_msg.status[0].values if kv.key == key))


def _first(client, key, after, pred, timeout=60.0):
    """Return the first message on ``key`` received after ``after`` (monotonic s) for which ``pred`` holds."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        for _, msg in client.since(key, after):
            if pred(msg):
                return msg
        time.sleep(0.01)
    raise AssertionError(f"no message on {key} as expected within {timeout} s")


def _tip(client, ids):
    return points(client.last("mesh"))[ids].mean(axis=0)


def _rest_points():
    """Return the default body's render triangles at rest as ~/mesh lays them out, (3F, 3) m.

    From the tree file the node built (the same cache); not from a received mesh, which shows the
    body wherever it was when this client joined.
    """
    from tet_adaptive_ros.bodies import resolve_body

    tree = resolve_body().tree
    return tree.render_positions[tree.render_faces.reshape(-1)]


def _tip_ids(client):
    rest = _rest_points()
    return np.flatnonzero(rest[:, 0] > 0.19)


def test_wrench_moves_the_handle_within_two_frames_then_times_out(node):
    proc, client = node
    ids = _tip_ids(client)
    _reset_and_settle(client)  # let the sag settle (mass damping)
    before = _tip(client, ids)
    accepted = client.stats()["commands_accepted"]
    t_send = time.monotonic()
    for _ in range(3):
        client.wrench("tip", force=(0.0, 8.0, 0.0))
        time.sleep(0.01)
    # the frame that took the command (in simulated time, so a busy machine's latency does not count)
    applied = _first(client, "front_stats", t_send, lambda m: _value(m, "commands_accepted") > accepted)
    t_applied = _value(applied, "time")
    two_frames = _first(client, "mesh", t_send, lambda m: _stamp(m) >= t_applied + 2.0 / 60.0 - 1e-9)
    second = points(two_frames)[ids].mean(axis=0)
    assert second[1] - before[1] > 1e-4, second - before  # +y, within two frames of the one that took it
    # while the force surely acts (the last command + command_timeout_s 0.5 is later than t_applied + 0.5),
    # picked by stamp: the client may see frames late, and after the timeout the tip swings past its rest
    held = _first(client, "mesh", t_send, lambda m: t_applied + 0.2 <= _stamp(m) <= t_applied + 0.45)
    pushed = points(held)[ids].mean(axis=0)
    assert pushed[1] - before[1] > 2e-3
    assert abs(pushed[0] - before[0]) < 0.5 * (pushed[1] - before[1])
    # the force drops to zero after the timeout and the swing dies out (mass damping)
    released = _first(client, "mesh", t_send, lambda m: _stamp(m) >= t_applied + 3.0)
    assert abs(points(released)[ids].mean(axis=0)[1] - before[1]) < 0.3 * (pushed[1] - before[1])
    assert client.stats()["commands_accepted"] >= 3


def test_reset_pause_and_step(node):
    proc, client = node
    ids = _tip_ids(client)
    rest = _rest_points()
    assert rest.shape == points(client.last("mesh")).shape
    accepted = client.stats()["commands_accepted"]
    t_send = time.monotonic()
    client.wrench("tip", force=(0.0, 0.0, -10.0))
    _first(client, "front_stats", t_send, lambda m: _value(m, "commands_accepted") > accepted)
    _wait_sim(client, 0.3)
    assert np.abs(points(client.last("mesh")) - rest).max() > 1e-3
    pushed_stamp = _stamp(client.last("mesh"))
    t_call = time.monotonic()
    res = client.call("reset")
    assert res.success, res.message
    # the first mesh after the reset (those published before it may still be on their way)
    after = _first(client, "mesh", t_call, lambda m: _stamp(m) < pushed_stamp)
    stamp = _stamp(after)
    assert stamp < 0.3
    # back at rest: since the reset at most the free fall of ``stamp`` seconds of sag
    assert np.abs(points(after) - rest).max() < 0.5 * 9.81 * stamp ** 2 + 1e-3

    res = client.call("pause", True)
    assert res.success
    a = _settled(client)
    time.sleep(0.5)
    b = client.last("mesh")
    assert _stamp(a) == _stamp(b) and np.array_equal(points(a), points(b))
    t_step = time.monotonic()
    res = client.call("step")
    assert res.success, res.message
    c = _first(client, "mesh", t_step, lambda m: _stamp(m) != _stamp(a))
    assert _stamp(c) == pytest.approx(_stamp(a) + 1 / 60, abs=1e-6)  # one frame
    assert not np.array_equal(points(c), points(a))
    assert _stamp(_settled(client)) == _stamp(c)  # and no more
    assert client.call("pause", False).success
    assert not client.call("step").success  # only while paused
    _wait_sim(client, 0.1)  # running again: simulated time advances
    assert _stamp(client.last("mesh")) >= _stamp(c) + 0.1 - 1e-6
    del ids


def _settled(client, quiet=0.3, timeout=60.0):
    """Return the latest mesh once ``quiet`` s of receptions brought no newer stamp (a paused body)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        t = time.monotonic()
        time.sleep(quiet)
        got = client.since("mesh", t)
        if len(got) >= 2 and len({_stamp(m) for _, m in got}) == 1:
            return got[-1][1]
    raise AssertionError(f"the mesh did not stand still within {timeout} s")


def test_clicked_point_dents_the_body_there(node):
    proc, client = node
    _reset_and_settle(client)
    mesh = points(client.last("mesh"))
    target = mesh[np.argmin(np.linalg.norm(mesh - [0.1, 0.04, 0.1], axis=1))]  # top, middle
    near = np.linalg.norm(mesh - target, axis=1) < 0.01
    before = mesh[near].mean(axis=0)
    res = client.set_parameter("poke_force_n", 20.0)
    assert res.successful, res.reason
    accepted = client.stats()["commands_accepted"]
    t_send = time.monotonic()
    client.click(target)
    applied = _first(client, "front_stats", t_send, lambda m: _value(m, "commands_accepted") > accepted)
    t_applied = _value(applied, "time")
    # a mesh while the poke pushes (poke_duration_s 0.3 of simulated time), picked by stamp
    held = _first(client, "mesh", t_send, lambda m: t_applied + 0.15 <= _stamp(m) <= t_applied + 0.28)
    dented = points(held)[near].mean(axis=0)
    assert before[2] - dented[2] > 1e-3, before - dented  # pushed down, along the inward normal
    assert client.stats()["commands_accepted"] >= 1


def _rejected(client, reason):
    return client.stats().get(f"commands_rejected_{reason}", 0)


@pytest.mark.parametrize("send, reason", [
    (lambda c: c.wrench("tip", force=(float("nan"), 0, 0)), "not_finite"),
    (lambda c: c.wrench("tip", torque=(0, float("inf"), 0)), "not_finite"),
    (lambda c: c.wrench("tip", force=(0, 0, 1e6)), "force_limit"),
    (lambda c: c.wrench("no_such_handle", force=(0, 0, 1)), "unknown_handle"),
    (lambda c: c.click((0.1, 0.04, 0.08), frame_id="map"), "unknown_frame"),
    (lambda c: c.click((5.0, 5.0, 5.0)), "far_from_body"),
])
def test_bad_commands_are_rejected_and_counted(node, send, reason):
    proc, client = node
    before = _rejected(client, reason)
    send(client)
    t0 = time.monotonic()
    while _rejected(client, reason) <= before and time.monotonic() - t0 < 5.0:
        time.sleep(0.05)
    assert _rejected(client, reason) == before + 1
    assert proc.poll() is None  # the node goes on
    client.wait_for("mesh", after=time.monotonic())


def test_rejections_are_logged_once_a_second_for_each_kind(node):
    # throttled per call site, a flood of one kind of mistake hid every other kind in the log
    proc, client = node
    kinds = {"unknown_handle": lambda: client.wrench("no_such_handle_2", force=(0, 0, 1)),
             "not_finite": lambda: client.wrench("tip", force=(float("nan"), 0, 0)),
             "force_limit": lambda: client.wrench("tip", force=(0, 0, 2e6))}
    client.wait_for("front_stats")
    time.sleep(1.1)  # the throttle of rejections an earlier test caused has run out
    before = {k: _rejected(client, k) for k in kinds}
    start = len(proc.log.read_text())
    for _ in range(4):
        for send in kinds.values():
            send()
        time.sleep(0.02)
    t0 = time.monotonic()
    while any(_rejected(client, k) < before[k] + 4 for k in kinds) and time.monotonic() - t0 < 5.0:
        time.sleep(0.05)
    time.sleep(0.3)  # the log line of the last frame
    log = proc.log.read_text()[start:]
    for k in kinds:
        assert _rejected(client, k) == before[k] + 4
        lines = [ln for ln in log.splitlines() if f"({k})" in ln]
        assert 1 <= len(lines) <= 2, (k, lines)  # one a second for each kind, however many came


def test_parameters_out_of_range_or_fixed_are_rejected_and_runtime_ones_apply(node):
    proc, client = node
    res = client.set_parameter("publish_rate_hz", 1e6)
    assert not res.successful
    res = client.set_parameter("tree_file", "/tmp/other.npz")
    assert not res.successful and "restart the node" in res.reason
    res = client.set_parameter("color_by", "rainbow")
    assert not res.successful and "one of" in res.reason
    time.sleep(0.2)
    assert client.stats()["commands_rejected_parameter_rejected"] >= 3
    before = points(client.last("mesh"))
    colors0 = np.array([[c.r, c.g, c.b] for c in client.last("mesh").colors])
    from rosgraph_msgs.msg import Clock

    clocks = []
    client.node.create_subscription(Clock, "/clock", clocks.append, 10)
    time.sleep(0.5)
    assert not clocks  # publish_clock defaults to false
    assert client.set_parameter("publish_clock", True).successful
    t0 = time.monotonic()
    while len(clocks) < 10 and time.monotonic() - t0 < 10.0:
        time.sleep(0.05)
    assert len(clocks) >= 10 and clocks[-1].clock.sec * 1e9 + clocks[-1].clock.nanosec > 0
    diag = client.last("diagnostics")
    assert diag is not None and diag.status[0].name.endswith(": simulation")
    t_set = time.monotonic()
    assert client.set_parameter("color_by", "level").successful
    assert client.set_parameter("T3", 0.05).successful

    def colors(m):
        return np.array([[c.r, c.g, c.b] for c in m.colors])

    # youngs (constant) -> level (two levels on the front)
    _first(client, "mesh", t_set, lambda m: not np.array_equal(colors0, colors(m)))
    assert len(before) == len(points(client.last("mesh")))
    assert proc.poll() is None


def test_a_flood_of_commands_does_not_slow_publishing(node):
    proc, client = node
    stop = threading.Event()
    sent = [0]

    def flood():
        period = 1.0 / 1000
        next_t = time.monotonic()
        while not stop.is_set():
            client.wrench("tip", force=(0.0, 0.5, 0.0))
            sent[0] += 1
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)

    thread = threading.Thread(target=flood, daemon=True)
    t0 = time.monotonic() + 0.5
    thread.start()
    time.sleep(3.5)
    stop.set()
    thread.join()
    got = client.since("mesh", t0)
    assert sent[0] > 2000
    assert_rate(got, RATE)
    assert proc.poll() is None


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signals_shut_down_cleanly(ros_env, sim_node_exe, node, sig, tmp_path):
    proc = start_node(sim_node_exe, dict(ros_env, ROS_DOMAIN_ID=str(int(DOMAIN) + 1)), tmp_path / "node.log")
    t0 = time.monotonic()
    while "start-up" not in proc.log.read_text() and proc.poll() is None and time.monotonic() - t0 < 60:
        time.sleep(0.05)  # wait until it runs (its start-up line), then signal it
    assert "start-up" in proc.log.read_text(), proc.log.read_text()
    time.sleep(0.5)
    code, seconds, out = stop_node(proc, sig)
    assert code == 0, out
    assert seconds < 5.0  # prompt, with room for a busy machine
    assert "Traceback" not in out


def test_use_sim_time_leaves_the_node_publishing_and_stoppable(ros_env, sim_node_exe, node, tmp_path):
    """use_sim_time, as launch files set it stack-wide, with no /clock: the node still publishes and stops.

    Its timers run on the steady clock (on the ROS clock they never fired: nothing was published
    and SIGINT was never handled). An override of a parameter it does not have is named in a warning.
    """
    domain = str(int(DOMAIN) + 2)
    proc = start_node(sim_node_exe, dict(ros_env, ROS_DOMAIN_ID=domain), tmp_path / "node.log",
                      "use_sim_time:=true", "no_such_parameter:=1")
    client = Client(domain_id=int(domain))
    try:
        t0 = time.monotonic()
        while "start-up" not in proc.log.read_text() and proc.poll() is None and time.monotonic() - t0 < 60:
            time.sleep(0.05)
        assert "start-up" in proc.log.read_text(), proc.log.read_text()
        client.wait_for("front_stats", n=10, timeout=30)
        client.wait_for("mesh", n=1, timeout=30)
        client.wait_for("diagnostics", n=1, timeout=30)
    finally:
        client.close()
        code, seconds, out = stop_node(proc)
    assert code == 0 and seconds < 5.0, out
    assert "ignoring unknown parameter(s) no_such_parameter" in out, out
    assert "Traceback" not in out


def test_record_parameter_on_an_existing_recording_is_refused_not_fatal(ros_env, sim_node_exe, node, tmp_path):
    """record:=true again on a fixed record_path (the file exists now): a refused change, the node goes on.

    The change was applied, then the recorder refused the file from inside the parameter callback,
    and the node exited 2 without answering.
    """
    domain = str(int(DOMAIN) + 3)
    path = tmp_path / "fixed.mcap"
    proc = start_node(sim_node_exe, dict(ros_env, ROS_DOMAIN_ID=domain), tmp_path / "node.log",
                      f"record_path:={path}")
    client = Client(domain_id=int(domain))
    try:
        client.wait_for("front_stats", n=1, timeout=60)
        assert client.set_parameter("record", True).successful
        client.wait_for("front_stats", n=5, after=time.monotonic(), timeout=30)
        assert client.set_parameter("record", False).successful and path.exists()
        size = path.stat().st_size
        res = client.set_parameter("record", True)
        from tet_adaptive_ros.ros.node import existing_recording_refusal
        assert not res.successful and res.reason == f"record: {existing_recording_refusal(path)}", res.reason
        client.wait_for("front_stats", n=5, after=time.monotonic(), timeout=30)  # still running
        assert proc.poll() is None and path.stat().st_size == size
        answer = client.call("record", True)  # the service says the same
        assert not answer.success and answer.message == existing_recording_refusal(path), answer.message
    finally:
        client.close()
        code, seconds, out = stop_node(proc)
    assert code == 0, out


def test_an_integer_for_a_double_parameter_says_how_to_write_it(ros_env, sim_node_exe, tmp_path):
    r = subprocess.run([sim_node_exe, "--ros-args", "-p", "publish_rate_hz:=10"], env=ros_env, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2, r.stdout + r.stderr
    errors = [line for line in r.stderr.splitlines() if "error:" in line]
    assert len(errors) == 1 and "publish_rate_hz" in errors[0] and "10.0, not 10" in errors[0], r.stderr


@pytest.mark.parametrize("args, text", [
    (["--tree", "/nonexistent/body.npz"], "no such file"),
    (["--ros-args", "-p", "publish_rate_hz:=1000000.0"], "publish_rate_hz"),
    (["--ros-args", "-p", "color_by:=rainbow"], "color_by: must be one of"),
    (["--ros-args", "-p", "sim_rate_hz:=fast"], "sim_rate_hz"),
    (["--ros-args", "-p", "frame_id:="], "bad ROS arguments: "),   # what `-p frame_id:=""` passes
    (["--ros-args", "--params-file", "/nonexistent/params.yaml"], "bad ROS arguments: "),
])
def test_bad_start_up_is_one_line_and_exit_2(ros_env, tet_adaptive_exe, args, text):
    r = subprocess.run([tet_adaptive_exe, "node", *args], env=ros_env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "Traceback" not in r.stdout + r.stderr
    errors = [line for line in r.stderr.splitlines() if "error:" in line]
    assert len(errors) == 1 and text in errors[0], r.stderr


def test_sim_node_refuses_arguments_that_are_not_ros_arguments(ros_env, sim_node_exe, tmp_path):
    """Arguments rcl ignores: `sim_node --record x.mcap` must say so, not run without recording."""
    r = subprocess.run([sim_node_exe, "--record", str(tmp_path / "x.mcap")], env=ros_env, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "Traceback" not in r.stdout + r.stderr
    errors = [line for line in r.stderr.splitlines() if "error:" in line]
    assert len(errors) == 1 and "unknown arguments --record" in errors[0] and "record_path:=" in errors[0], r.stderr
    assert not (tmp_path / "x.mcap").exists()


def test_node_refuses_to_replace_an_existing_recording(ros_env, sim_node_exe, tmp_path):
    """record_path naming an existing file: one error line (record_overwrite says how), the file untouched."""
    path = tmp_path / "earlier.mcap"
    path.write_bytes(b"an earlier session")
    r = subprocess.run([sim_node_exe, "--ros-args", "-p", "record:=true", "-p", f"record_path:={path}"],
                       env=ros_env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "Traceback" not in r.stdout + r.stderr
    errors = [line for line in r.stderr.splitlines() if "error:" in line]
    from tet_adaptive_ros.ros.node import existing_recording_refusal
    # one message for the start-up refusal and a refused record:=true (it read "the node's record_overwrite")
    assert len(errors) == 1 and errors[0].endswith(existing_recording_refusal(path)), r.stderr
    assert path.read_bytes() == b"an earlier session"


def test_default_recording_names_never_collide(tmp_path, monkeypatch):
    """~/record on twice within a second (no record_path): the second file gets a suffix, not a refusal."""
    from datetime import datetime

    from tet_adaptive_ros.ros.node import _fresh_recording_name

    monkeypatch.chdir(tmp_path)
    now = datetime(2026, 12, 21, 18, 0, 5)
    names = []
    for _ in range(3):
        names.append(_fresh_recording_name(now))
        Path(names[-1]).write_bytes(b"x")
    assert names == ["tet_adaptive_20261221_180005.mcap", "tet_adaptive_20261221_180005_1.mcap",
                     "tet_adaptive_20261221_180005_2.mcap"]


def test_cli_node_with_a_tree_file_and_parameters(ros_env, tet_adaptive_exe, node, tmp_path):
    from tet_adaptive_ros.bodies import resolve_body

    tree = resolve_body(cache=tmp_path).tree_path  # the default body's tree, as a file
    env = dict(ros_env, ROS_DOMAIN_ID=str(int(DOMAIN) + 2))
    proc = subprocess.Popen([tet_adaptive_exe, "node", "--tree", str(tree), "--ros-args", "-p", "frame_id:=map",
                             "-p", "publish_rate_hz:=10.0"], env=env, stdout=open(tmp_path / "log", "w"),
                            stderr=subprocess.STDOUT)
    proc.log = tmp_path / "log"
    os.environ["ROS_DOMAIN_ID"] = env["ROS_DOMAIN_ID"]
    client = Client()
    try:
        got = client.wait_for("mesh", n=12, timeout=120.0)
        assert got[-1][1].header.frame_id == "map"
        client.wait_for("front_stats", n=30, timeout=30.0)
        assert client.stats()["publish_rate_hz"] == pytest.approx(10.0, rel=0.3)  # the node's own meter
        assert "loaded tree file" in proc.log.read_text()
    finally:
        os.environ["ROS_DOMAIN_ID"] = DOMAIN
        code, _, out = stop_node(proc)
        client.close()
    assert code == 0, out


def _read_with_rosbags(path):
    from rosbags.highlevel import AnyReader

    with AnyReader([Path(path)]) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        msg = None
        for conn, _t, raw in reader.messages([c for c in reader.connections if c.topic == NODE + "/mesh"]):
            msg = reader.deserialize(raw, conn.msgtype)
    return counts, msg


def test_record_service_writes_a_recording_rosbags_reads(node):
    proc, client = node
    res = client.call("record", True)
    assert res.success, res.message
    assert client.get_parameter("record") is True  # the parameter says what the node does
    path = Path(res.message.split("recording to ", 1)[1])
    assert not path.is_absolute() or path.parent.exists()
    client.wrench("tip", force=(0.0, 2.0, 0.0))
    _wait_sim(client, 1.5)
    res = client.call("record", False)
    assert res.success and "stopped" in res.message
    assert client.get_parameter("record") is False  # it read True after ~/record false
    if not path.is_absolute():
        path = proc.log.parent / path
    counts, mesh = _read_with_rosbags(path)
    # what the file covers, in simulated time (log times, read with another library): every frame's
    # statistics and a mesh every 0.1 s of it, however late this client saw the node's frames
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        stats_t = [m.log_time * 1e-9 for _, _, m in make_reader(f).iter_messages(topics=[NODE + "/front_stats"])]
    span = stats_t[-1] - stats_t[0]
    assert span > 0.5, span
    assert abs(counts[NODE + "/front_stats"] - (1 + span * 60.0)) <= 1.0
    assert abs(counts[NODE + "/mesh"] - span * 10.0) <= 2.0, (counts, span)
    assert counts["/clock"] >= counts[NODE + "/front_stats"]
    assert len(mesh.points) == len(client.last("mesh").points)
    assert not client.call("record", False).message.startswith("recording stopped")  # idempotent


def test_node_recording_replays_within_tolerance(ros_env, sim_node_exe, tet_adaptive_exe, node, tmp_path):
    out = tmp_path / "session.mcap"
    env = dict(ros_env, ROS_DOMAIN_ID=str(int(DOMAIN) + 3))
    proc = start_node(sim_node_exe, env, tmp_path / "node.log", "record:=true", f"record_path:={out}")
    os.environ["ROS_DOMAIN_ID"] = env["ROS_DOMAIN_ID"]
    client = Client()
    try:
        client.wait_for("mesh", timeout=120.0)
        for _ in range(20):
            client.wrench("tip", force=(0.0, 3.0, 0.0))
            time.sleep(0.05)
        client.wrench("no_such_handle", force=(0.0, 0.0, 1.0))
        client.click((0.1, 0.04, 0.08))
        time.sleep(1.0)
    finally:
        os.environ["ROS_DOMAIN_ID"] = DOMAIN
        code, _, log = stop_node(proc)
        client.close()
    assert code == 0, log
    counts, _ = _read_with_rosbags(out)
    assert counts[NODE + "/wrench"] >= 10 and counts[NODE + "/command_log"] >= 10
    from mcap.reader import make_reader

    with open(out, "rb") as f:  # a recording made with the node holds every frame from its first
        first = min(m.log_time for _, _, m in make_reader(f).iter_messages(topics=[NODE + "/front_stats"]))
    assert first <= 1e9 / 60 + 1e3, first  # frame 1's statistics, at t = 1/60 s (it began at frame 5-7)
    r = subprocess.run([tet_adaptive_exe, "replay", str(out), "--check"], capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr


def test_settings_without_effect_are_warned_at_start_up(ros_env, sim_node_exe, tmp_path):
    """integrator.steps_per_frame under explicit, level with mode finest: the node took them without a word."""
    from tet_adaptive_ros.sim.config import ineffective_settings

    scene = tmp_path / "explicit.yaml"
    scene.write_text("body: {kind: box, size: [0.2, 0.05, 0.05], cells: [2, 1, 1]}\nlevels: 1\n"
                     "simulation: {integrator: {type: explicit, steps_per_frame: 4}, mode: finest, level: 1,\n"
                     "  fixed: [{box: {min: [-1, -1, -1], max: [1.0e-6, 1, 1]}}]}\n")
    proc = start_node(sim_node_exe, dict(ros_env, ROS_DOMAIN_ID=str(int(DOMAIN) + 5)), tmp_path / "node.log",
                      f"scene_file:={scene}")
    t0 = time.monotonic()
    while "start-up" not in proc.log.read_text() and proc.poll() is None and time.monotonic() - t0 < 60:
        time.sleep(0.05)
    code, _, out = stop_node(proc)
    assert code == 0 and "start-up" in out, out
    warned = [line.split("]: ", 1)[1] for line in out.splitlines() if line.startswith("[WARN]")]
    assert warned == ineffective_settings({"integrator": {"type": "explicit", "steps_per_frame": 4},
                                           "mode": "finest", "level": 1}), out
    assert len(warned) == 2
