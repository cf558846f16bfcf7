"""``sim_node``: one simulated soft body served to a ROS 2 graph (a thin rclpy adapter).

Inputs: ``~/wrench`` (geometry_msgs/WrenchStamped, ``header.frame_id`` names a handle) and
``/clicked_point`` (geometry_msgs/PointStamped, RViz's Publish Point: pokes the body).
Outputs at ``publish_rate_hz``, stamped in simulated time: ``~/mesh`` (Marker TRIANGLE_LIST,
reliable, transient local, depth 1), ``~/front_stats`` (DiagnosticArray); ``~/front``
(Marker LINE_LIST) at ``front_wireframe_rate_hz``; ``/diagnostics`` at 1 Hz; ``/clock`` when
``publish_clock``. Services: ``~/reset``, ``~/pause``, ``~/step`` and ``~/record``.

The node paces itself in wall time (its simulation thread steps frames at ``sim_rate_hz`` of
real time), so its timers run on the steady clock, not on the ROS clock: with ``use_sim_time``
set stack-wide and no ``/clock`` yet (or its own, ``publish_clock``), timers on the ROS clock
would never fire, and the node would publish nothing and miss SIGINT.

The simulation runs in :class:`~tet_adaptive_ros.realtime.RealTimeRunner`'s thread; this
module only converts messages, parameters and services to its calls, and its outputs to CDR
bytes (``tet_adaptive_ros.msgs``) that are published as they are: a typed Marker of 30k
points costs ~80 ms to build in Python, the bytes ~1 ms.
"""

from __future__ import annotations

import math
import os
import signal
import sys
import time
from datetime import datetime
from pathlib import Path

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped, WrenchStamped
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType, SetParametersResult
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.clock import Clock as RclClock
from rclpy.clock import ClockType
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args
from rosgraph_msgs.msg import Clock
from std_srvs.srv import SetBool, Trigger
from visualization_msgs.msg import Marker

from .. import __version__, topics
from ..bodies import resolve_body
from ..commands import REJECT_REASONS, CommandSettings
from ..errors import InputError, RecordingError, RecordingExistsError, TetAdaptiveError, exc_text
from ..msgs import MarkerEncoder, encode_clock, encode_diagnostic_array, time_to_ns
from ..msgs.cdr import LINE_LIST, TRIANGLE_LIST, format_value
from ..node_params import BY_NAME, PARAMETERS, check_change
from ..node_params import check as check_parameters
from ..realtime import SWITCH_INTERVAL_S, RateMeter, RealTimeRunner, guard_reset_message, node_status
from ..session import front_stats_statuses
from ..sim import Simulator, sim_config_from_dict
from ..sim.config import ineffective_settings

_TYPES = {"bool": ParameterType.PARAMETER_BOOL, "int": ParameterType.PARAMETER_INTEGER,
          "double": ParameterType.PARAMETER_DOUBLE, "string": ParameterType.PARAMETER_STRING}
_MSG_TYPES = {"visualization_msgs/msg/Marker": Marker, "diagnostic_msgs/msg/DiagnosticArray": DiagnosticArray,
              "rosgraph_msgs/msg/Clock": Clock, "geometry_msgs/msg/WrenchStamped": WrenchStamped,
              "geometry_msgs/msg/PointStamped": PointStamped}
_SETTINGS_PARAMS = ("command_timeout_s", "max_force_n", "poke_radius", "poke_force_n", "poke_duration_s",
                    "poke_max_distance")
# parameters every rclpy node has (or reads from overrides) besides the node's own
_ROS_PARAMETERS = {"use_sim_time", "start_type_description_service"}
# node-side rejections counted next to the command processor's reasons
_NODE_REASONS = ("queue_full", "parameter_rejected")


def _descriptor(p):
    d = ParameterDescriptor(name=p.name, type=_TYPES[p.kind], description=p.description
                            + (f" [{p.unit}]" if p.unit else "") + ("" if p.runtime else " (read at start-up)"))
    if p.kind == "double":
        d.floating_point_range = [FloatingPointRange(from_value=float(p.lo), to_value=float(p.hi), step=0.0)]
    elif p.kind == "int":
        d.integer_range = [IntegerRange(from_value=int(p.lo), to_value=int(p.hi), step=0)]
    if p.choices:
        d.additional_constraints = "one of: " + ", ".join(p.choices)
    return d


def existing_recording_refusal(path):
    """Return the node's refusal of a ``record_path`` that exists: the recorder's message in the node's parameters."""
    from ..record.writer import recording_exists

    return recording_exists(path, path_name="record_path", overwrite_name="record_overwrite")


def _fresh_recording_name(now):
    """Return ``tet_adaptive_<date>_<time>.mcap`` in the working directory, suffixed ``_1``, ... if it is taken.

    The default path of a recording: ``~/record`` turned on twice within a second must not be
    refused for a name the node chose itself.
    """
    stem = now.strftime("tet_adaptive_%Y%m%d_%H%M%S")
    path, k = Path(f"{stem}.mcap"), 1
    while path.exists():
        path, k = Path(f"{stem}_{k}.mcap"), k + 1
    return str(path)


class SimNode(Node):
    """The simulation node (see the module docstring); ``build_log`` prints start-up lines."""

    def __init__(self, node_name=topics.NODE_NAME, **kwargs):
        super().__init__(node_name, **kwargs)
        t_start = time.perf_counter()
        self.wall_clock = RclClock(clock_type=ClockType.STEADY_TIME)  # what every timer of the node runs on
        for p in PARAMETERS:
            self.declare_parameter(p.name, p.default, _descriptor(p))
        self.params = {p.name: self.get_parameter(p.name).value for p in PARAMETERS}
        unknown = sorted(name for name in set(_parameter_overrides(self)) - set(BY_NAME) - _ROS_PARAMETERS
                         if not name.startswith("qos_overrides."))
        if unknown:  # rcl drops overrides of undeclared parameters without a word: a typo would go unnoticed
            self.get_logger().warning(f"ignoring unknown parameter(s) {', '.join(unknown)} (the node's parameters: "
                                      f"{', '.join(p.name for p in PARAMETERS)})")
        try:
            check_parameters(self.params)
        except InputError as exc:
            raise InputError(f"parameter {exc}") from None
        self.node_counts = {r: 0 for r in _NODE_REASONS}
        self._rejection_log = {}  # (kind, reason) -> (monotonic s of its last log line, rejections held since)
        log = self.get_logger()
        body = resolve_body(self.params["tree_file"], self.params["scene_file"], self.params["mesh"],
                            log=log.info, warn=log.warning)
        self.body = body
        self.sim = Simulator(body.tree, sim_config_from_dict(body.simulation))
        for text in ineffective_settings(body.simulation):   # set, valid, and without effect: said, not ignored
            log.warning(text)
        self.body_T3 = self.sim.config.T3
        if self.params["T3"] >= 0:
            self.sim.set_T3(self.params["T3"])
        t_warm = time.perf_counter()
        # the kernels load (or compile) now, not in the first frame; what the body cannot do is a warning
        self.sim.warm_up(log=log.info, warn=log.warning)
        warm_s = time.perf_counter() - t_warm
        settings = CommandSettings(frame_id=self.params["frame_id"],
                                   **{k: float(self.params[k]) for k in _SETTINGS_PARAMS})
        self.runner = RealTimeRunner(self.sim, settings, frame_rate=self.params["sim_rate_hz"],
                                     color_by=self.params["color_by"], numba_threads=self.params["numba_threads"],
                                     on_frame=self._on_frame, on_events=self._on_events)
        frame_id = self.params["frame_id"]
        self.mesh_encoder = MarkerEncoder(frame_id=frame_id, ns="mesh", id=0, type=TRIANGLE_LIST)
        self.front_encoder = MarkerEncoder(frame_id=frame_id, ns="front", id=1, type=LINE_LIST,
                                           scale=(0.0015 * self.sim.model.body_size / 0.2, 0.0, 0.0))
        self.pubs = {t.key: self.create_publisher(_MSG_TYPES[t.type], t.resolved(self.get_name(), self.get_namespace())
                                                  if t.name.startswith("~/") else t.name, t.qos.to_rclpy())
                     for t in topics.OUTPUTS if t.published}
        self.create_subscription(WrenchStamped, "~/wrench", self._on_wrench, topics.WRENCH.qos.to_rclpy())
        self.create_subscription(PointStamped, "/clicked_point", self._on_point, topics.CLICKED_POINT.qos.to_rclpy())
        self.create_service(Trigger, "~/reset", self._srv_reset)
        self.create_service(SetBool, "~/pause", self._srv_pause)
        self.create_service(Trigger, "~/step", self._srv_step)
        self.create_service(SetBool, "~/record", self._srv_record)
        self.add_pre_set_parameters_callback(self._count_rejected_parameters)
        self.add_on_set_parameters_callback(self._check_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self.publish_meter = RateMeter()
        self.mesh_publish_ms = 0.0  # encode + publish of the last ~/mesh
        self._last_mesh_seq = -1
        self._last_wire_seq = -1
        self._rate_timers = {}
        self._make_timers()
        self.create_timer(1.0, self._publish_diagnostics, clock=self.wall_clock)
        self.recorder = None
        if self.params["record"]:
            # before the simulation thread starts: the recording holds every frame from t = 0 (made
            # after it, it started at whichever of frames 5-7 the thread had reached)
            self._start_recording()
            self.recorder.start()
        self.runner.start()
        self.startup_s = time.perf_counter() - t_start
        kind = "quadratic " if self.sim.quadratic_elements is not None else ""
        log.info(f"tet_adaptive_ros {__version__}: {len(self.sim.stepped_tets)} {kind}front tets, handles "
                 f"[{', '.join(self.sim.handle_names)}], {self.params['sim_rate_hz']:g} Hz frames, "
                 f"{self.params['publish_rate_hz']:g} Hz markers in frame '{frame_id}'; start-up "
                 f"{self.startup_s:.2f} s (kernels {warm_s:.2f} s)")

    # ------------------------------------------------------------------ timers
    def _make_timers(self):
        for timer in self._rate_timers.values():
            self.destroy_timer(timer)
        # a timer at twice the rate that publishes when the next period is due: a callback that
        # the executor runs late (a busy machine) is caught up at the next tick instead of being
        # dropped, as an rcl timer drops the periods it missed
        self._publish_period = 1.0 / self.params["publish_rate_hz"]
        self._publish_due = time.monotonic()
        self._rate_timers = {"publish": self.create_timer(0.5 * self._publish_period, self._publish_tick,
                                                          clock=self.wall_clock)}
        if self.params["front_wireframe_rate_hz"] > 0:
            self._rate_timers["front"] = self.create_timer(1.0 / self.params["front_wireframe_rate_hz"],
                                                           self._publish_front, clock=self.wall_clock)

    def _publish_tick(self):
        now = time.monotonic()
        if now < self._publish_due - 0.25 * self._publish_period:  # ticks fall on the due times, give or take
            return
        self._publish_due += self._publish_period
        if self._publish_due < now - self._publish_period:
            self._publish_due = now  # more than a period behind: no burst to make it up
        self._publish_frame()

    def _publish_frame(self):
        out = self.runner.latest(want_mesh=True)
        if out is None:
            return
        stamp_ns = time_to_ns(out.time)
        if out.mesh is not None:
            t0 = time.perf_counter()
            points, colors = out.mesh
            self.pubs["mesh"].publish(self.mesh_encoder.encode(time_to_ns(out.mesh_time), points, colors))
            self.mesh_publish_ms = 1e3 * (time.perf_counter() - t0)
        self.publish_meter.tick()
        extra = [("publish_rate_hz", self.publish_meter.rate()),
                 ("mesh_build_ms", out.mesh_ms), ("mesh_publish_ms", self.mesh_publish_ms),
                 ("sim_frame_rate_hz", self.runner.frame_rate_meter.rate()),
                 ("real_time_factor", self.runner.real_time_factor()),
                 ("paused", self.runner.paused),
                 ("commands_accepted", out.counts.get("accepted", 0))]
        extra += [(f"commands_rejected_{r}", out.counts.get(r, 0)) for r in REJECT_REASONS]
        extra += [(f"commands_rejected_{r}", n) for r, n in self.node_counts.items()]
        self.pubs["front_stats"].publish(encode_diagnostic_array(
            stamp_ns, self.params["frame_id"], front_stats_statuses(out.stats, self.get_name(), extra)))

    def _publish_front(self):
        out = self.runner.latest(want_wireframe=True)
        if out is None or out.wireframe is None or out.seq == self._last_wire_seq:
            return
        self._last_wire_seq = out.seq
        points, colors = out.wireframe
        self.pubs["front"].publish(self.front_encoder.encode(time_to_ns(out.wireframe_time), points, colors))

    def _publish_diagnostics(self):
        rate = self.publish_meter.rate()
        rtf = self.runner.real_time_factor()
        out = self.runner.latest()
        level, message = node_status(rate, self.params["publish_rate_hz"], rtf, out.guard_resets if out else 0,
                                     self.runner.paused, self.runner.alive, self.runner.error)
        values = [("publish_rate_hz", rate), ("real_time_factor", rtf), ("sim_time", out.time if out else 0.0),
                  ("front_tets", out.stats.get("front_tets", 0) if out else 0), ("paused", self.runner.paused),
                  ("recording", self.recorder is not None)]
        stamp_ns = time_to_ns(out.time) if out else 0
        self.pubs["diagnostics"].publish(encode_diagnostic_array(stamp_ns, "", [{
            "level": level, "name": f"{self.get_name()}: simulation", "message": message,
            "hardware_id": self.get_fully_qualified_name(), "values": [(k, format_value(v)) for k, v in values]}]))

    # ------------------------------------------------------------------ simulation thread hooks
    def _on_frame(self, sim, stats, events):
        stamp_ns = time_to_ns(stats.time)
        if self.params["publish_clock"]:
            self.pubs["clock"].publish(encode_clock(stamp_ns))
        rec = self.recorder
        if rec is not None:
            rec.after_frame(stats, events)
        if stats.guard_resets:  # the body stopped: say so where people look first, not only on /diagnostics
            self.get_logger().error(
                guard_reset_message(stats.time, self.sim.config.strain_limit, dict(self.sim.handle_commands),
                                    self.params["max_force_n"]), throttle_duration_sec=5.0)

    def _on_events(self, events):
        log = self.get_logger()
        now = time.monotonic()
        for ev in events:
            if ev.accepted:
                continue
            # throttled per kind and reason, not per call site: a flood of one kind of mistake hid
            # every other kind (ten rejections of five kinds in a second gave one line)
            key = (ev.kind, ev.reason)
            last, held = self._rejection_log.get(key, (-math.inf, 0))
            if now - last < _REJECTION_LOG_PERIOD_S:
                self._rejection_log[key] = (last, held + 1)
                continue
            more = f" (and {held} more like it since the last such line)" if held else ""
            log.warning(f"rejected {ev.kind} ({ev.reason}): {ev.message}{more}")
            self._rejection_log[key] = (now, 0)

    # ------------------------------------------------------------------ inputs
    def _submit(self, kind, *args):
        if not self.runner.submit(kind, *args):
            self.node_counts["queue_full"] += 1
            self.get_logger().warning("command queue full: command dropped", throttle_duration_sec=1.0)

    def _on_wrench(self, msg):
        f, t = msg.wrench.force, msg.wrench.torque
        self._submit("wrench", msg.header.frame_id, (f.x, f.y, f.z), (t.x, t.y, t.z), time.time_ns(),
                     msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)

    def _on_point(self, msg):
        p = msg.point
        self._submit("poke", msg.header.frame_id, (p.x, p.y, p.z), time.time_ns(),
                     msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)

    # ------------------------------------------------------------------ services
    @staticmethod
    def _answer(response, result):
        response.success, response.message = result
        return response

    def _srv_reset(self, request, response):
        return self._answer(response, self.runner.request("reset").wait())

    def _srv_pause(self, request, response):
        return self._answer(response, self.runner.request("pause", bool(request.data)).wait())

    def _srv_step(self, request, response):
        return self._answer(response, self.runner.request("step").wait())

    def _srv_record(self, request, response):
        try:
            if request.data:
                path = self._start_recording()
                answer = (True, f"recording to {path}")
            else:
                path = self._stop_recording()
                answer = (True, f"recording stopped: {path}" if path else "was not recording")
        except TetAdaptiveError as exc:
            return self._answer(response, (False, str(exc)))
        if self.params["record"] != bool(request.data):
            # the parameter says what the node does (it read True after ~/record false); applying it
            # again finds the recording already as asked
            self.set_parameters([Parameter("record", Parameter.Type.BOOL, bool(request.data))])
        return self._answer(response, answer)

    # ------------------------------------------------------------------ recording
    def _start_recording(self):
        from ..record.node_session import NodeRecording

        if self.recorder is not None:
            return self.recorder.path
        path = self.params["record_path"] or _fresh_recording_name(datetime.now())
        try:
            self.recorder = NodeRecording(path, self.body, self.sim, self.runner, self.params, self.get_name(),
                                          self.get_namespace(), on_error=self._recording_failed)
        except RecordingExistsError as exc:  # said in the node's parameters, as _refusal says it
            raise RecordingError(existing_recording_refusal(exc.path)) from None
        self.get_logger().info(f"recording to {self.recorder.path}")
        return self.recorder.path

    def _stop_recording(self):
        rec, self.recorder = self.recorder, None
        if rec is None:
            return None
        rec.close()
        self.get_logger().info(f"recording closed: {rec.path}")
        return rec.path

    def _recording_failed(self, message):
        self.get_logger().error(f"recording stopped: {message}; the simulation goes on")
        self.recorder = None

    # ------------------------------------------------------------------ parameters
    def _refusal(self, parameters):
        """Return the reason a set_parameters request is refused, or None (the schema's validation)."""
        changes = {p.name: p.value for p in parameters if p.name in BY_NAME}
        if not changes:
            return None
        reason = check_change(self.params, changes)
        path = self.params["record_path"]
        if (reason is None and changes.get("record") and self.recorder is None and path and Path(path).exists()
                and not changes.get("record_overwrite", self.params["record_overwrite"])):
            # refused here, as ~/record refuses it: raised after the change it stopped the node
            reason = f"record: {existing_recording_refusal(path)}"
        return reason

    def _count_rejected_parameters(self, parameters):
        # runs before rclpy's own range check, so every refusal is counted here, once
        reason = self._refusal(parameters)
        if reason is not None:
            self.node_counts["parameter_rejected"] += 1
            self.get_logger().warning(f"rejected parameter change: {reason}", throttle_duration_sec=1.0)
        return parameters

    def _check_parameters(self, parameters):
        reason = self._refusal(parameters)
        return SetParametersResult(successful=reason is None, reason=reason or "")

    def _apply_parameters(self, parameters):
        changed = {p.name: p.value for p in parameters if p.name in BY_NAME}
        self.params.update(changed)
        runner = self.runner
        if "T3" in changed:
            runner.request("T3", self.body_T3 if changed["T3"] < 0 else changed["T3"])
        if "color_by" in changed:
            runner.request("color_by", changed["color_by"])
        if "sim_rate_hz" in changed:
            runner.request("frame_rate", changed["sim_rate_hz"])
        if "numba_threads" in changed:
            runner.request("numba_threads", changed["numba_threads"])
        settings = {k: float(v) for k, v in changed.items() if k in _SETTINGS_PARAMS}
        if settings:
            runner.request("settings", settings)
        if "publish_rate_hz" in changed or "front_wireframe_rate_hz" in changed:
            self._make_timers()
        if "record" in changed:
            try:
                (self._start_recording if changed["record"] else self._stop_recording)()
            except TetAdaptiveError as exc:  # the file appeared since the check, or cannot be written
                self.get_logger().error(f"record: {exc}; not recording")

    # ------------------------------------------------------------------ shutdown
    def shutdown(self):
        """Stop the simulation thread and close a recording (idempotent)."""
        self.runner.stop()
        self._stop_recording()


def _raise_shutdown(signum, _frame):
    raise ExternalShutdownException(f"signal {signum}")


def _parameter_overrides(node):
    """Return the names of the parameter overrides given to ``node`` (``-p``, ``--params-file``)."""
    return list(getattr(node, "_parameter_overrides", {}) or {})  # rclpy keeps them here; no public accessor


# a kind of rejected command is logged at most once per this many seconds [s] (each kind on its own)
_REJECTION_LOG_PERIOD_S = 1.0

# the executor's wait returns at least this often [s], so that a signal is handled even if no
# callback is due (Python runs its signal handlers between bytecodes, not inside rcl_wait)
_SPIN_TIMEOUT_S = 0.25


def main(argv: list[str] | None = None) -> int:
    """Run the node until SIGINT/SIGTERM (exit 0); bad parameters or body: one line, exit 2-4.

    The signals are handled here rather than by rclpy's own handler: rclpy's shuts the context
    down from its signal thread, which races an executor building its next wait set (an
    RCLError traceback at exit). Ours raises ExternalShutdownException on the main thread,
    between callbacks, and the node then stops its simulation thread and closes a recording
    before the context goes down.
    """
    args = sys.argv if argv is None else argv
    sys.setswitchinterval(SWITCH_INTERVAL_S)  # see its comment: the simulation thread's GIL waits
    node = None
    previous = {sig: signal.signal(sig, _raise_shutdown) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
        except _rclpy.RCLError as exc:  # --ros-args rcl cannot parse: a malformed -p, a missing --params-file
            raise InputError(f"bad ROS arguments: {exc_text(exc)}") from None
        extra = remove_ros_args(args)[1:]  # rcl ignores them: `sim_node --record x` would not record
        if extra:
            raise InputError(f"unknown arguments {' '.join(extra)}: the node's settings are ROS parameters, "
                             f"e.g. --ros-args -p record:=true -p record_path:=FILE")
        node = SimNode()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        while rclpy.ok():
            executor.spin_once(timeout_sec=_SPIN_TIMEOUT_S)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except TetAdaptiveError as exc:
        print(f"sim_node: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except ParameterException as exc:  # a value in a params file or on --ros-args of the wrong type or range
        text = exc_text(exc)
        if "of type 'INTEGER', expecting type 'DOUBLE'" in text:
            text += " (write a decimal point: 10.0, not 10)"
        print(f"sim_node: error: bad parameter: {text}", file=sys.stderr)
        return 2
    finally:
        for sig in previous:  # a second Ctrl-C during the clean-up must not interrupt it
            signal.signal(sig, signal.SIG_IGN)
        if node is not None:
            node.shutdown()
            node.destroy_node()
        rclpy.try_shutdown()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0


def run(argv: list[str] | None = None):
    """Console-script entry point: :func:`main`, then exit the process at once.

    By then the node has closed everything it owns (the recording, the simulation thread, the
    node and the rclpy context). What is left is the interpreter's own finalization of numba's
    LLVM and the DDS libraries, which takes 1-3 s on a busy 2-core machine; skipping it keeps
    SIGINT/SIGTERM to exit well within 2 s.
    """
    code = main(argv)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


if __name__ == "__main__":  # pragma: no cover
    run()
