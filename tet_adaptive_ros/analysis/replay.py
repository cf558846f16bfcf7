"""Replay (ROS-free): a recording back into a simulation, checked, recorded or compared.

:func:`load_replay_source` rebuilds the Simulator's inputs from a recording: the tree (its
attachment, or ``--tree``), the recorded ``simulation:`` settings and frame rate, and the
command events per frame boundary:

- a session recording (this package's, node or headless) carries ``~/command_log``: every
  command with the frame it acted at and whether it was accepted; replay re-applies the
  accepted ones, the timeouts and the poke ends at those frames;
- a stock ``ros2 bag record`` of the node's command topics (``~/wrench``, ``/clicked_point``)
  has only the messages and their receive (log) times: a command received ``t`` s after the
  first recorded message acts at frame boundary ``ceil(t * frame_rate)``, judged again by a
  :class:`~tet_adaptive_ros.commands.CommandProcessor` with the node's default settings.

:func:`replay` steps the simulation, re-emitting the same outputs as a session
(:class:`~tet_adaptive_ros.session.SessionOutputs`); with ``check`` it compares them with the
recorded ones message by message: bitwise (Marker bytes; every FrontStats field but the wall
times) for a deterministic (headless) recording, within ``tolerance`` m on mesh points for a node
recording, and reports the first difference. A NaN equals a NaN there (``max_strain`` is NaN in a
frame with a guard reset), in scalars and arrays alike; a NaN against a number is a difference.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from dataclasses import dataclass, field

import numpy as np

from .. import topics
from ..commands import (
    POKE, POKE_END, RESET, SET, TIMEOUT, WRENCH, CommandEvent, CommandProcessor, CommandSettings, event_from_status)
from ..errors import InputError, RecordingError
from ..msgs import decode_diagnostic_array, decode_front_stats, decode_marker_arrays, decode_point_stamped
from ..msgs import decode_wrench_stamped, time_to_ns
from ..record.reader import open_recording
from ..session import SessionOutputs, event_messages

NONDETERMINISTIC_FIELDS = ("wall_time", "step_time")   # wall-clock measurements
NODE_TOLERANCE_M = 1e-6


@dataclass
class ReplaySource:
    """What replay needs from a recording."""

    recording: object
    tree: object
    settings: dict
    frame_rate: float
    n_frames: int
    events: dict                      # step (frames stepped before) -> [CommandEvent] in recorded order
    command_settings: CommandSettings
    stock: bool                       # a stock ros2 bag recording (events judged again)
    node_name: str = topics.NODE_NAME
    color_by: str = "youngs"
    mesh_rate_hz: float = 10.0
    deterministic: bool = True
    initial_state: dict | None = None   # Simulator snapshot the recording starts from (node recordings)


def _load_tree(rec, tree_path):
    from ..tree import load_tree

    if tree_path is not None:
        tree = load_tree(tree_path)
        want = rec.metadata.get("tree_content_hash")
        if want and tree.content_hash != want:
            raise RecordingError(f"--tree {tree_path}: content hash {tree.content_hash[:12]} is not the "
                                 f"recorded tree's ({want[:12]})")
        return tree
    data = rec.tree_bytes
    if data is None:
        why = ("it was recorded with record_tree: false" if rec.is_session else
               "it is not a tet_adaptive_ros session recording")
        raise RecordingError(f"{rec.path}: the recording carries no tree ({why}): give --tree FILE.npz")
    fd, tmp = tempfile.mkstemp(suffix=".npz")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        return load_tree(tmp)
    finally:
        os.unlink(tmp)


def load_replay_source(path, tree_path=None, allow_incomplete=False, check=False):
    """Build a :class:`ReplaySource` from a recording (see the module docstring).

    ``check``: the source is for ``--check``; a stock ros2 bag, which holds the commands sent to
    the node and none of its outputs, is then a RecordingError before anything else is read.
    """
    rec = open_recording(path, allow_incomplete=allow_incomplete)
    if check and not rec.is_session:
        raise RecordingError(f"--check: {rec.path} is a stock ros2 bag, not a tet_adaptive_ros session recording: "
                             f"it holds the commands sent to the node, none of its outputs, so there is nothing "
                             f"to check (replay it without --check)")
    tree = _load_tree(rec, tree_path)
    meta = rec.metadata
    settings = rec.settings if rec.is_session else json.loads(tree.simulation or "{}")
    frame_rate = rec.frame_rate or float(settings.get("frame_rate", 60.0))
    node_name = meta.get("node_name", topics.NODE_NAME)
    cmd_settings = CommandSettings.from_dict(json.loads(meta.get("command_settings", "{}") or "{}"))
    events = {}
    if rec.is_session:
        log_topic = topics.COMMAND_LOG.resolved(node_name, meta.get("namespace", "/"))
        typed = topics.FRONT_STATS_TYPED.resolved(node_name, meta.get("namespace", "/"))
        n_frames = rec.channels.get(typed, {}).get("count", 0)
        for m in rec.messages([log_topic]):
            for st in decode_diagnostic_array(m.data)[2]:
                ev = event_from_status(st)
                events.setdefault(ev.step, []).append(ev)
        stock = False
    else:
        wrench = rec.node_topic(topics.WRENCH)            # the node's own: not a sensor's /ft_sensor/wrench
        clicked = rec.node_topic(topics.CLICKED_POINT)
        if wrench is None and clicked is None:
            raise RecordingError(f"{rec.path}: no command topics (…/wrench, /clicked_point) to replay; "
                                 f"topics: {sorted(rec.channels)}")
        t0 = rec.start_ns
        last = 0
        for m in rec.messages([t for t in (wrench, clicked) if t]):
            frame = int(math.ceil((m.log_time - t0) * 1e-9 * frame_rate - 1e-9))
            if m.topic == wrench:
                stamp_ns, frame_id, force, torque = decode_wrench_stamped(m.data)
                ev = CommandEvent(WRENCH, True, frame, 0, target=frame_id, force=tuple(force), torque=tuple(torque),
                                  stamp_ns=stamp_ns, receive_wall_ns=m.log_time)
            else:
                stamp_ns, frame_id, point = decode_point_stamped(m.data)
                ev = CommandEvent(POKE, True, frame, 0, target=frame_id, point=tuple(point), stamp_ns=stamp_ns,
                                  receive_wall_ns=m.log_time)
            events.setdefault(frame, []).append(ev)
            last = max(last, frame)
        n_frames = max(last + 1, int(math.ceil((rec.end_ns - t0) * 1e-9 * frame_rate)) + 1)
        stock = True
    from ..record.state import STATE_ATTACHMENT, snapshot_from_bytes

    state = rec.attachments.get(STATE_ATTACHMENT)
    return ReplaySource(recording=rec, tree=tree, settings=settings, frame_rate=frame_rate, n_frames=n_frames,
                        initial_state=snapshot_from_bytes(state) if state else None,
                        events=events, command_settings=cmd_settings, stock=stock, node_name=node_name,
                        color_by=meta.get("color_by", "youngs"),
                        mesh_rate_hz=float(meta.get("mesh_rate_hz", 10.0) or 10.0),
                        deterministic=meta.get("deterministic", "false") == "true")


class _Driver:
    """Applies a source's events to a simulator frame by frame (one per simulated run)."""

    def __init__(self, sim, source: ReplaySource, outputs=None):
        self.sim = sim
        self.source = source
        self.outputs = outputs
        self.dt = 1.0 / source.frame_rate
        self.proc = CommandProcessor(sim, self._settings(source.command_settings))
        self.proc._n_pokes = max([int(h.split("/")[1]) for h in sim.handle_names
                                  if h.startswith("poke/") and h.split("/")[1].isdigit()], default=0)
        self._poke_handles = {}    # recorded poke handle name -> the one this run made
        self.log_offset_ns = 0     # as the recorder: log times go on across a reset

    def _settings(self, s):
        if self.source.stock:
            return CommandSettings(**{**s.as_dict(), "command_timeout_s": 0.5})
        # timeouts and poke ends come from the log
        return CommandSettings(**{**s.as_dict(), "command_timeout_s": 0.0, "poke_duration_s": float("inf")})

    def _control(self, ev):
        if ev.kind == RESET:
            self.log_offset_ns += time_to_ns(self.sim.time)
            self.sim.reset()
            self.proc.reset()
            if self.outputs is not None:
                self.outputs.restart(self.sim.time)
            self._poke_handles.clear()
        elif ev.target == "T3":
            self.sim.config.T3 = float(ev.message)
        elif ev.target == "frame_rate":
            self.dt = 1.0 / float(ev.message)
        elif ev.target == "color_by" and self.outputs is not None:
            self.outputs.builder.set_color_by(ev.message)
        elif ev.target == "command_settings":
            self.proc.settings = self._settings(CommandSettings.from_dict(json.loads(ev.message)))
        return CommandEvent(ev.kind, True, self.sim.frame, time_to_ns(self.sim.time), target=ev.target,
                            message=ev.message)

    def boundary(self, step):
        """Apply the events of this boundary; returns the events as this run produced them."""
        out = self.proc.before_frame() if self.source.stock else []
        for ev in self.source.events.get(step, []):
            if ev.kind in (RESET, SET):
                out.append(self._control(ev))
                continue
            if not (ev.accepted or self.source.stock):
                out.append(ev)   # re-emit rejected commands as recorded (they did nothing)
                continue
            if ev.kind == WRENCH:
                out.append(self.proc.wrench(ev.target, ev.force, ev.torque, ev.receive_wall_ns, ev.stamp_ns))
            elif ev.kind == POKE:
                new = self.proc.poke(ev.target, ev.point, ev.receive_wall_ns, ev.stamp_ns)
                if new.accepted and ev.handle:
                    self._poke_handles[ev.handle] = new.handle
                out.append(new)
            elif ev.kind == TIMEOUT:
                if ev.target in self.sim.handle_names:
                    self.sim.set_handle_force(ev.target, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
                out.append(CommandEvent(TIMEOUT, True, self.sim.frame, time_to_ns(self.sim.time), target=ev.target,
                                        message=ev.message))
            elif ev.kind == POKE_END:
                name = self._poke_handles.pop(ev.handle or ev.target, ev.handle or ev.target)
                if name in self.sim.handle_names:
                    self.sim.remove_handle(name)
                self.proc._pokes = [(t, n) for t, n in self.proc._pokes if n != name]
                out.append(CommandEvent(POKE_END, True, self.sim.frame, time_to_ns(self.sim.time), target=name,
                                        handle=name))
        return out


def make_simulator(source: ReplaySource, overrides=None):
    """Return a fresh Simulator for ``source`` with ``overrides`` merged over its settings."""
    from ..runner import make_simulator as _make

    settings = json.loads(json.dumps(source.settings))
    for key, value in (overrides or {}).items():
        if isinstance(value, dict) and isinstance(settings.get(key), dict):
            settings[key] = {**settings[key], **value}
        else:
            settings[key] = value
    return _make(source.tree, settings), settings


@dataclass
class CheckResult:
    """Outcome of ``replay --check``: messages compared, the first difference or None."""

    compared: int = 0
    first_difference: str | None = None
    max_point_error_m: float = 0.0
    mode: str = "bitwise"

    @property
    def ok(self):
        return self.first_difference is None


@dataclass
class ReplayResult:
    """What a replay did: per-frame stats, wall seconds, the check, the recorder's stats."""

    frames: list = field(default_factory=list)
    wall_seconds: float = 0.0
    check: CheckResult | None = None
    recorded: object = None
    positions: list = field(default_factory=list)   # render positions per frame (compare runs only)
    frame_period: float = 1.0 / 60.0                 # s, the recording's (starting) frame period
    periods: list = field(default_factory=list)     # s, each frame's own period (a recorded frame_rate change)

    @property
    def frame_periods(self):
        """Return each frame's period [s], (n,): the one it was stepped with, else ``frame_period``."""
        if len(self.periods) == len(self.frames):
            return np.asarray(self.periods, dtype=float)
        return np.full(len(self.frames), self.frame_period)

    @property
    def timeline(self):
        """Return the :class:`~tet_adaptive_ros.analysis.timeline.Timeline` of the frames (segments, resets)."""
        from .timeline import Timeline

        return Timeline.of([f["time"] for f in self.frames], self.frame_periods)

    @property
    def simulated_s(self):
        """Return the simulated time replayed [s]: the sum of the segments' spans (not the last frame's time)."""
        return self.timeline.simulated_s


class _Checker:
    """Compares regenerated outputs with the recorded ones, topic by topic, in order."""

    def __init__(self, source: ReplaySource, tolerance):
        self.bitwise = source.deterministic
        self.tolerance = tolerance
        self.result = CheckResult(mode="bitwise" if self.bitwise else f"mesh points within {tolerance:g} m")
        ns = source.recording.metadata.get("namespace", "/")
        self.names = {k: topics.BY_KEY[k].resolved(source.node_name, ns) for k in ("mesh", "front_stats_typed")}
        self.queues = {k: source.recording.messages([n]) for k, n in self.names.items()}

    def check(self, key, stamp_ns, data):
        if key not in self.queues or self.result.first_difference:
            return
        rec = next(self.queues[key], None)
        where = f"{self.names[key]} at t = {stamp_ns * 1e-9:.6f} s"
        if rec is None:
            self.result.first_difference = f"{where}: the recording has no more messages on this topic"
            return
        self.result.compared += 1
        if key == "mesh":
            if self.bitwise and rec.data == data:
                return
            s0, _, p0, c0 = decode_marker_arrays(rec.data)
            s1, _, p1, c1 = decode_marker_arrays(data)
            if s0 != s1 or p0.shape != p1.shape:
                self.result.first_difference = (f"{where}: stamp {s0} vs {s1} ns or {len(p0)} vs {len(p1)} points")
                return
            dist = point_differences(p0, p1)
            err = float(dist.max()) if len(dist) else 0.0
            self.result.max_point_error_m = max(self.result.max_point_error_m, err)
            if self.bitwise or err > self.tolerance:
                k = int(np.argmax(dist)) if len(dist) else 0
                self.result.first_difference = (f"{where}: mesh point {k} differs by {err:.3g} m"
                                                + ("" if self.bitwise else f" (tolerance {self.tolerance:g} m)")
                                                if err else f"{where}: marker bytes differ (colours or fields)")
        else:
            _, _, a = decode_front_stats(rec.data)
            _, _, b = decode_front_stats(data)
            name = first_stats_difference(a, b, self.bitwise)
            if name is not None:
                self.result.first_difference = (f"{where}: FrontStats.{name} recorded {a.get(name)!r}, "
                                                f"replayed {b.get(name)!r}")


def point_differences(p0, p1):
    """Return the distance per point (n,) of two (n, 3) arrays: 0 where both are NaN alike, inf where one is.

    A coordinate that is NaN in one array and a number in the other is a difference, not a
    NaN that every comparison with the tolerance would let through.
    """
    p0, p1 = np.asarray(p0, dtype=float), np.asarray(p1, dtype=float)
    if not p0.size:
        return np.zeros(len(p0))
    same = (p0 == p1) | (np.isnan(p0) & np.isnan(p1))
    with np.errstate(invalid="ignore"):
        d = np.where(same, 0.0, np.abs(p0 - p1))
    d = np.where(np.isnan(d), np.inf, d)
    return d.max(axis=1)


def same_value(a, b):
    """Return whether two FrontStats values are equal, a NaN equal to a NaN (lists element by element)."""
    if isinstance(a, (list, tuple, np.ndarray)) or isinstance(b, (list, tuple, np.ndarray)):
        a, b = np.asarray(a), np.asarray(b)
        if a.shape != b.shape:
            return False
        nan_ok = a.dtype.kind in "fc" or b.dtype.kind in "fc"
        return bool(np.array_equal(a, b, equal_nan=nan_ok))
    if isinstance(a, float) or isinstance(b, float):
        return a == b or (math.isnan(a) and math.isnan(b))
    return a == b


def close_value(a, b, rel_tol=1e-6, abs_tol=1e-12):
    """Return whether two FrontStats values agree within a tolerance, a NaN agreeing only with a NaN.

    Sequences (front sizes) must be equal.
    """
    if isinstance(a, (list, tuple, np.ndarray)) or isinstance(b, (list, tuple, np.ndarray)):
        return same_value(a, b)
    a, b = float(a), float(b)
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    return math.isclose(a, b, rel_tol=rel_tol, abs_tol=abs_tol)


def first_stats_difference(a, b, bitwise=True):
    """Return the first FrontStats field (but the wall times) in which ``a`` and ``b`` differ, or None.

    ``bitwise``: values must be equal (:func:`same_value`: NaN equals NaN); else floats may
    differ within :func:`close_value`'s tolerance. A field only one of them has differs.
    """
    for name in list(a) + [k for k in b if k not in a]:
        if name in NONDETERMINISTIC_FIELDS:
            continue
        if name not in a or name not in b:
            return name
        if not same_value(a[name], b[name]) and (bitwise or not close_value(a[name], b[name])):
            return name
    return None


def restore_initial_state(sim, snapshot):
    """Restore a recording's starting ``snapshot`` on ``sim``, on the front of ``sim``'s own mode.

    The snapshot (a node recording's ``initial_state``) holds the front the recorded session had
    then: an ``adaptive`` simulator goes on from it (switching adapts it from the next frame), a
    pinned one (``finest``: the leaves, ``level``: its level) gets its own front back, the recorded
    positions and velocities mapped onto it (:meth:`Simulator.set_front`: joining vertices take
    their edge midpoints' state), so that ``--compare full`` or ``level:N`` runs that front from
    the first frame, not the recorded one until a reset.
    """
    own = np.asarray(sim.layout.front_tets).copy()   # a fresh simulator's front: its mode's
    sim.restore(snapshot)
    if sim.config.mode == "adaptive" or np.array_equal(sim.layout.front_tets, own):
        return
    if sim.config.element == "quadratic":   # the layout holds the elements' children; set_front takes elements
        own = np.unique(sim.model.tree.tet_parent[own])
    sim.set_front(own)


def replay(source: ReplaySource, overrides=None, check=False, recorder=None, tolerance=NODE_TOLERANCE_M,
           keep_positions=False, on_frame=None):
    """Re-run ``source`` with settings ``overrides`` (e.g. ``{"mode": "finest"}``); see the module docstring.

    ``recorder``: a SessionRecorder for the replayed session; ``keep_positions``: keep the
    render positions of every frame (for compare).
    """
    import time

    if check and not (tolerance >= 0 and math.isfinite(tolerance)):
        raise InputError(f"tolerance must be a finite number >= 0 (metres), got {tolerance}")
    sim, _settings = make_simulator(source, overrides)
    if source.initial_state is not None:
        restore_initial_state(sim, source.initial_state)
    outputs = SessionOutputs(sim, frame_id=source.command_settings.frame_id, node_name=source.node_name,
                             color_by=source.color_by, mesh_rate_hz=source.mesh_rate_hz)
    driver = _Driver(sim, source, outputs)
    checker = _Checker(source, tolerance) if check else None
    result = ReplayResult(frame_period=1.0 / source.frame_rate)

    def emit(messages):
        for key, stamp_ns, data in messages:
            if checker is not None:
                checker.check(key, stamp_ns, data)
            if recorder is not None:
                recorder.write(key, stamp_ns + driver.log_offset_ns, data)

    emit(outputs.initial())
    t0 = time.perf_counter()
    for step in range(source.n_frames):
        events = driver.boundary(step)
        if events and recorder is not None:
            for key, stamp_ns, data in event_messages(events, time_to_ns(sim.time), source.command_settings.frame_id,
                                                      source.node_name, step=step):
                recorder.write(key, stamp_ns + driver.log_offset_ns, data)
        stats = sim.step(driver.dt)
        result.frames.append(stats.as_dict())
        result.periods.append(driver.dt)
        emit(outputs.after_frame(stats))
        if keep_positions:
            result.positions.append(sim.render_positions())
        if on_frame is not None:
            on_frame(stats)
        if checker is not None and checker.result.first_difference and recorder is None and not keep_positions:
            break
    result.wall_seconds = time.perf_counter() - t0
    result.check = checker.result if checker else None
    return result


def parse_compare(spec, tree=None):
    """Return the settings overrides of a ``--compare`` spec.

    ``full`` (mode finest), ``level:N`` (mode level, level N), ``T3:X`` (the refinement threshold).
    ``tree``: when given, a level must be one of its levels. The values are checked against the
    simulation schema here, before anything is replayed.
    """
    from ..sim import sim_config_from_dict

    spec = str(spec).strip()
    if spec == "full":
        return {"mode": "finest"}
    kind, _, value = spec.partition(":")
    overrides = None
    try:
        if kind == "level":
            overrides = {"mode": "level", "level": int(value)}
        elif kind == "T3":
            overrides = {"switching": {"T3": float(value)}}
    except ValueError:
        pass
    if overrides is None:
        raise InputError(f"--compare {spec!r}: expected full, level:N or T3:X")
    try:
        sim_config_from_dict(overrides)
    except InputError as exc:
        raise InputError(f"--compare {spec!r}: {exc}") from None
    if tree is not None and kind == "level" and overrides["level"] >= tree.n_levels:
        raise InputError(f"--compare {spec!r}: the tree has levels 0 to {tree.n_levels - 1}")
    return overrides
