"""Sessions (ROS-free): a Simulator driven by commands, its outputs encoded as the node's topics.

:class:`SessionOutputs` turns a frame into the CDR messages of ``~/mesh`` (at
``mesh_rate_hz``), ``~/front_stats`` and ``~/front_stats_typed`` (every frame) and ``/clock``,
with the same encoders and colours as the node. :func:`run_session` is a headless session:
a commands script applied at frame boundaries through a
:class:`~tet_adaptive_ros.commands.CommandProcessor`, every input, event and output written to
a :class:`~tet_adaptive_ros.record.writer.SessionRecorder`. Replay
(:mod:`tet_adaptive_ros.analysis.replay`) drives the same loop from a recording's command log.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from . import topics
from .commands import POKE, WRENCH, CommandProcessor, CommandSettings, event_status
from .msgs import (
    MarkerEncoder, encode_clock, encode_diagnostic_array, encode_front_stats, encode_point_stamped,
    encode_wrench_stamped, time_to_ns)
from .msgs.cdr import TRIANGLE_LIST, format_value
from .render import MeshMarkerBuilder

MESH_RATE_HZ = 10.0


def stats_dict(stats):
    """Return a FrameStats as a plain dict (its lists copied).

    ``FrameStats.as_dict`` without the deep copy of ``dataclasses.asdict``, which costs ~10x
    more per frame.
    """
    return {k: (list(v) if isinstance(v, list) else v) for k, v in vars(stats).items()}


def front_stats_statuses(stats, node_name=topics.NODE_NAME, extra=()):
    """Return the ``~/front_stats`` DiagnosticArray statuses of a frame.

    One status named ``<node>: front`` holding every FrameStats field (``stats``, a dict) as
    key/value, then ``extra`` (key, value) pairs (rates, real-time factor, command counts).
    Level WARN after a guard event, ERROR after a guard reset.
    """
    values = [(k, format_value(v)) for k, v in stats.items()] + [(k, format_value(v)) for k, v in extra]
    level = 2 if stats.get("guard_resets") else (1 if stats.get("guard_events") else 0)
    message = ("guard reset" if level == 2 else "guard retry" if level == 1 else
               f"{stats.get('front_tets', 0)} front tets")
    return [{"level": level, "name": f"{node_name}: front", "message": message, "hardware_id": "",
             "values": values}]


class SessionOutputs:
    """Encodes a session's outputs.

    ``frame_id`` of every header; ``color_by`` of the mesh; ``mesh_rate_hz`` how often (in
    simulated time) a mesh goes out. Use :meth:`initial` once before the first frame and
    :meth:`after_frame` after each; both return ``[(topic key, stamp_ns, bytes)]``.
    """

    def __init__(self, sim, frame_id="world", node_name=topics.NODE_NAME, color_by="youngs",
                 mesh_rate_hz=MESH_RATE_HZ):
        self.sim = sim
        self.frame_id = frame_id
        self.node_name = node_name
        self.mesh_period = 1.0 / mesh_rate_hz if mesh_rate_hz > 0 else float("inf")
        self.builder = MeshMarkerBuilder.for_simulator(sim, color_by=color_by)
        self.encoder = MarkerEncoder(frame_id=frame_id, ns="mesh", id=0, type=TRIANGLE_LIST)
        self._next_mesh = 0.0

    def _mesh_bytes(self, stamp_ns, positions, fields):
        points, colors = self.builder.arrays(positions, fields)
        return self.encoder.encode(stamp_ns, points, colors)

    def _mesh_job(self):
        # copies of the state now; the arrays and bytes can be made on another thread
        stamp_ns = time_to_ns(self.sim.time)
        return ("mesh", stamp_ns, self._mesh_bytes, (stamp_ns, self.sim.render_positions(), self.sim.render_fields()))

    def mesh(self):
        """``(stamp_ns, bytes)`` of the current render surface."""
        _, stamp_ns, fn, args = self._mesh_job()
        return stamp_ns, fn(*args)

    def initial(self):
        """Return the outputs of the state before the first frame: the mesh and the clock."""
        return [(key, stamp_ns, fn(*args)) for key, stamp_ns, fn, args in self.initial_jobs()]

    def initial_jobs(self):
        """:meth:`initial` as ``[(key, stamp_ns, encode, args)]``: ``encode(*args)`` gives the bytes."""
        self._next_mesh = self.sim.time + self.mesh_period
        stamp_ns = time_to_ns(self.sim.time)
        return [("clock", stamp_ns, encode_clock, (stamp_ns,)), self._mesh_job()]

    def restart(self, time):
        """Start the mesh schedule again at simulated ``time`` [s]: the body went back there (a reset)."""
        self._next_mesh = float(time)

    def after_frame(self, stats, extra=()):
        """Return the outputs of the frame just stepped (``stats`` its FrameStats)."""
        return [(key, stamp_ns, fn(*args)) for key, stamp_ns, fn, args in self.frame_jobs(stats_dict(stats), extra)]

    def frame_jobs(self, stats, extra=()):
        """Return :meth:`after_frame` of a FrameStats dict as ``[(key, stamp_ns, encode, args)]``.

        What depends on the simulator is copied now, the encoding can run on another thread.
        """
        stamp_ns = time_to_ns(stats["time"])
        out = [("clock", stamp_ns, encode_clock, (stamp_ns,)),
               ("front_stats", stamp_ns, self._diag_bytes, (stamp_ns, stats, tuple(extra))),
               ("front_stats_typed", stamp_ns, encode_front_stats, (stamp_ns, self.frame_id, stats))]
        if self.sim.time >= self._next_mesh - 1e-9:
            while self._next_mesh <= self.sim.time + 1e-9:
                self._next_mesh += self.mesh_period
            out.append(self._mesh_job())
        return out

    def _diag_bytes(self, stamp_ns, stats, extra):
        return encode_diagnostic_array(stamp_ns, self.frame_id, front_stats_statuses(stats, self.node_name, extra))


def event_messages(events, boundary_ns, frame_id="world", node_name=topics.NODE_NAME, step=None):
    """Return the recorded messages of a frame boundary's command events.

    Each accepted or rejected wrench/poke as its input message (WrenchStamped on ``~/wrench``,
    PointStamped on ``/clicked_point``), and one ``~/command_log`` DiagnosticArray holding all
    the events. ``step``: frames stepped in the recording before this boundary (default: each
    event's frame).
    """
    from dataclasses import replace

    if step is not None:
        events = [replace(ev, step=int(step)) for ev in events]
    out = []
    for ev in events:
        if ev.kind == WRENCH:
            out.append(("wrench", boundary_ns, encode_wrench_stamped(ev.stamp_ns, ev.target, ev.force, ev.torque)))
        elif ev.kind == POKE:
            out.append(("clicked_point", boundary_ns, encode_point_stamped(ev.stamp_ns, ev.target, ev.point)))
    if events:
        names = {WRENCH: topics.WRENCH.resolved(node_name), POKE: topics.CLICKED_POINT.resolved(node_name)}
        out.append(("command_log", boundary_ns, encode_diagnostic_array(
            boundary_ns, frame_id, [event_status(ev, names.get(ev.kind, ev.kind)) for ev in events])))
    return out


@dataclass
class SessionSummary:
    """What a session did: frames, wall seconds, per-frame stats dicts, command counts."""

    frames: list = field(default_factory=list)
    wall_seconds: float = 0.0
    commands: dict = field(default_factory=dict)
    events: list = field(default_factory=list)
    not_applied: list = field(default_factory=list)  # scripted commands timed after the last frame boundary


def run_session(sim, duration, script=None, recorder=None, settings: CommandSettings | None = None,
                frame_rate=None, color_by="youngs", mesh_rate_hz=MESH_RATE_HZ, on_frame=None,
                node_name=topics.NODE_NAME):
    """Step ``sim`` headless for ``duration`` s, applying ``script`` at frame boundaries.

    ``script`` is a :class:`~tet_adaptive_ros.commands.CommandScript`; inputs, command events
    and outputs are written to ``recorder`` (or nothing when None).

    A scripted command with time ``at`` acts from the first frame boundary at or after ``at``;
    its header stamp is ``at``. Returns a :class:`SessionSummary`.
    """
    from .runner import check_duration

    settings = settings or CommandSettings(frame_id=getattr(script, "frame_id", "world"))
    rate = float(frame_rate or sim.config.frame_rate)
    n_frames = max(1, int(round(check_duration(duration) * rate)))
    proc = CommandProcessor(sim, settings)
    outputs = SessionOutputs(sim, frame_id=settings.frame_id, node_name=node_name, color_by=color_by,
                             mesh_rate_hz=mesh_rate_hz)
    pending = list(script.commands) if script is not None else []
    summary = SessionSummary()

    def emit(messages):
        if recorder is not None:
            for key, stamp_ns, data in messages:
                recorder.write(key, stamp_ns, data)

    emit(outputs.initial())
    t0 = time.perf_counter()
    for _ in range(n_frames):
        events = proc.before_frame()
        while pending and pending[0].time <= sim.time + 1e-9:
            cmd = pending.pop(0)
            stamp_ns = time_to_ns(cmd.time)
            if cmd.kind == WRENCH:
                events.append(proc.wrench(cmd.handle, cmd.force, cmd.torque, stamp_ns=stamp_ns))
            else:
                events.append(proc.poke(cmd.frame_id, cmd.point, stamp_ns=stamp_ns))
        if events:
            emit(event_messages(events, time_to_ns(sim.time), settings.frame_id, node_name))
            summary.events.extend(events)
        stats = sim.step(1.0 / rate)
        summary.frames.append(stats.as_dict())
        emit(outputs.after_frame(stats))
        if on_frame is not None:
            on_frame(stats)
    summary.wall_seconds = time.perf_counter() - t0
    summary.commands = dict(proc.counts)
    summary.not_applied = pending  # neither accepted nor rejected: the run ended first
    return summary


def session_metadata(settings: CommandSettings, color_by="youngs", mesh_rate_hz=MESH_RATE_HZ):
    """Extra metadata keys a session recording carries for replay."""
    import json

    return {"command_settings": json.dumps(settings.as_dict(), sort_keys=True), "color_by": color_by,
            "mesh_rate_hz": repr(float(mesh_rate_hz)), "frame_id": settings.frame_id}


def positions_error(a, b):
    """``(mean, max)`` distance [m] between two (R, 3) position arrays."""
    d = np.linalg.norm(np.asarray(a) - np.asarray(b), axis=1)
    return (float(d.mean()), float(d.max())) if len(d) else (0.0, 0.0)
