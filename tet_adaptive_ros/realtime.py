"""A Simulator stepped in its own thread, paced to real time (ROS-free; the node drives it).

:class:`RealTimeRunner` owns the simulation thread. Everything that changes the simulation,
commands (wrench, poke) and control requests (reset, pause, step, settings), is queued by
any thread and taken by the simulation thread at a frame boundary, under one lock: a frame
never sees half a command, and the same commands per frame give the same results as a
headless session (:func:`~tet_adaptive_ros.session.run_session`). The outputs of each finished
frame (its statistics and, when asked for, copies of the render and front arrays) are handed
over as one immutable :class:`FrameOutput`, so a publisher never reads memory the simulation
thread is writing.

Pacing: frame ``k`` starts no earlier than ``k / frame_rate`` s of wall time after the start.
A frame that costs more than its period delays the next one; the deadline then restarts from
now, so simulated time falls behind wall time (the real-time factor drops below 1) without
building a backlog to catch up on. The numba kernels release the GIL (``nogil=True``): while a
frame computes, the ROS executor keeps serving topics and services.
"""

from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass, field, replace

import numpy as np

from .commands import CommandProcessor, CommandSettings
from .render import FrontWireframeBuilder, MeshMarkerBuilder

#: s, the GIL switch interval a process running a RealTimeRunner should set (``sys.setswitchinterval``):
#: the simulation thread needs the GIL for short Python stretches between kernel calls, and while
#: another thread (the executor, a recorder's writer) holds it each stretch would wait up to the
#: default 5 ms; a frame makes ~100 of them
SWITCH_INTERVAL_S = 2e-4

#: commands waiting for a frame boundary beyond this are rejected (a flood cannot grow memory)
MAX_QUEUED_COMMANDS = 10_000


@dataclass(frozen=True)
class FrameOutput:
    """What one finished frame hands to publishers (never written after it is made).

    ``stats`` FrameStats as a dict; ``time`` simulated s at the frame's end; ``mesh`` the
    render surface as ``(points (3F, 3) m, colors (3F, 4) float32)`` or None when nobody
    asked for it since the last one; ``wireframe`` the front's edges the same way, or None;
    ``counts`` commands accepted and rejected by reason so far; ``guard_resets`` since the
    last reset; ``seq`` a counter that grows with every frame; ``mesh_ms`` the wall time [ms]
    the mesh arrays took on the simulation thread (0 when none were made); ``mesh_time`` and
    ``wireframe_time`` the simulated s of the state those arrays show (an output keeps the last
    ones made, so they can be older than ``time``; stamp their messages with these).
    """

    seq: int
    time: float
    stats: dict
    mesh: tuple | None
    wireframe: tuple | None
    counts: dict
    guard_resets: int
    mesh_ms: float = 0.0
    mesh_time: float | None = None
    wireframe_time: float | None = None


class _Request:
    """A control request executed on the simulation thread; :meth:`wait` for its result."""

    def __init__(self, kind, value):
        self.kind, self.value = kind, value
        self.done = threading.Event()
        self.ok, self.message = False, ""

    def finish(self, ok, message=""):
        self.ok, self.message = ok, message
        self.done.set()

    def wait(self, timeout=5.0):
        """``(ok, message)``; ``(False, 'timed out')`` when the thread did not get to it."""
        if not self.done.wait(timeout):
            return False, "timed out waiting for the simulation thread"
        return self.ok, self.message


@dataclass
class RateMeter:
    """Events per second over a sliding window of ``window`` s (wall clock)."""

    window: float = 2.0
    stamps: collections.deque = field(default_factory=collections.deque)

    def tick(self, now=None):
        """Count one event at ``now`` (default: time.monotonic())."""
        now = time.monotonic() if now is None else now
        self.stamps.append(now)
        while self.stamps and now - self.stamps[0] > self.window:
            self.stamps.popleft()

    def rate(self, now=None):
        """Events per second over the window (0 with fewer than two events)."""
        now = time.monotonic() if now is None else now
        while self.stamps and now - self.stamps[0] > self.window:
            self.stamps.popleft()
        if len(self.stamps) < 2:
            return 0.0
        return (len(self.stamps) - 1) / max(self.stamps[-1] - self.stamps[0], 1e-9)


class RealTimeRunner:
    """Steps ``sim`` at ``frame_rate`` Hz of simulated time, paced to the wall clock.

    ``settings`` judge the commands (:class:`~tet_adaptive_ros.commands.CommandSettings`);
    ``color_by`` colours the mesh; ``numba_threads`` (0: numba's default) is applied on the
    simulation thread (numba's thread count is per calling thread); ``on_frame(sim, stats,
    events)`` is called on the simulation thread after every frame (the recorder and the clock
    hang off it) and ``on_events(events)`` with the command events of each boundary.
    """

    def __init__(self, sim, settings: CommandSettings | None = None, frame_rate=60.0, color_by="youngs",
                 numba_threads=1, on_frame=None, on_events=None):
        self.sim = sim
        self.commands = CommandProcessor(sim, settings or CommandSettings())
        self.frame_dt = 1.0 / float(frame_rate)
        self.mesh_builder = MeshMarkerBuilder.for_simulator(sim, color_by=color_by)
        self.wireframe_builder = FrontWireframeBuilder(sim.model.n_levels)
        self.numba_threads = int(numba_threads)
        self.on_frame, self.on_events = on_frame, on_events
        self.paused = False
        self.frame_rate_meter = RateMeter()
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._queue = []          # (kind, args) commands waiting for the next boundary
        self._requests = []
        self._want_mesh = True
        self._mesh_live = False   # a publisher takes the mesh: make it every frame
        self._want_wireframe = False
        self._seq = 0
        self._guard_resets = 0
        self._latest = None
        self._sim_time_at = collections.deque()  # (wall, sim time) for the real-time factor
        self._thread = None
        self.error = None         # the exception that stopped the thread, if any

    # -------------------------------------------------------------- any thread
    def start(self):
        """Start the simulation thread (the first output is the state at rest)."""
        self._latest = self._output(self.sim.last_stats.as_dict() if self.sim.last_stats else _rest_stats(self.sim))
        self._thread = threading.Thread(target=self._run, name="tet_adaptive_sim", daemon=True)
        self._thread.start()

    def stop(self, timeout=2.0):
        """Stop the thread after its current frame; True when it ended within ``timeout`` s."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout)
            return not self._thread.is_alive()
        return True

    @property
    def alive(self):
        """Return True while the simulation thread runs."""
        return self._thread is not None and self._thread.is_alive()

    def submit(self, kind, *args):
        """Queue a command for the next frame boundary.

        The command: ``"wrench", handle, force, torque, receive_wall_ns, stamp_ns`` or
        ``"poke", frame_id, point, receive_wall_ns, stamp_ns``. Returns False (the command is
        dropped) when :data:`MAX_QUEUED_COMMANDS` wait already.
        """
        with self._lock:
            if len(self._queue) >= MAX_QUEUED_COMMANDS:
                return False
            self._queue.append((kind, args))
        return True

    def request(self, kind, value=None):
        """Queue a control request.

        ``kind`` (and its ``value``): ``reset``, ``pause`` (bool), ``step``, ``T3`` (float),
        ``color_by`` (str), ``frame_rate`` (Hz), ``settings`` (dict of CommandSettings fields),
        ``numba_threads`` (int). Returns the request; ``.wait()`` gives ``(ok, message)``.
        """
        req = _Request(kind, value)
        with self._lock:
            self._requests.append(req)
        self._wake.set()
        return req

    def latest(self, want_mesh=False, want_wireframe=False):
        """Return the latest :class:`FrameOutput`.

        ``want_*`` ask the next frame to include copies of the mesh / wireframe arrays
        (publishers ask after taking one). Once the mesh has been asked for, every frame makes
        it: a marker then shows the newest frame, not the one after the previous publish (up
        to a publish period fresher, for ~1 ms per frame on a 20k-point surface).
        """
        with self._lock:
            self._want_mesh |= want_mesh
            self._mesh_live |= want_mesh
            self._want_wireframe |= want_wireframe
            return self._latest

    def real_time_factor(self, window=2.0):
        """Return the simulated seconds per wall second over the last ``window`` s (0 when paused)."""
        with self._lock:
            pts = list(self._sim_time_at)
        now = time.monotonic()
        pts = [p for p in pts if now - p[0] <= window]
        if len(pts) < 2 or pts[-1][0] <= pts[0][0]:
            return 0.0
        return (pts[-1][1] - pts[0][1]) / (pts[-1][0] - pts[0][0])

    # -------------------------------------------------------------- simulation thread
    def _output(self, stats):
        mesh = wire = None
        with self._lock:
            want_mesh, want_wire = self._want_mesh or self._mesh_live, self._want_wireframe
            self._want_mesh = self._want_wireframe = False
        t0 = time.perf_counter()
        if want_mesh:
            mesh = self.mesh_builder.from_simulator(self.sim)
        mesh_ms = 1e3 * (time.perf_counter() - t0) if want_mesh else 0.0
        if want_wire:
            wire = self.wireframe_builder.from_simulator(self.sim)
        self._seq += 1
        now = float(self.sim.time)
        return FrameOutput(seq=self._seq, time=now, stats=stats, mesh=mesh, wireframe=wire,
                           counts=dict(self.commands.counts), guard_resets=self._guard_resets, mesh_ms=mesh_ms,
                           mesh_time=now if mesh is not None else None,
                           wireframe_time=now if wire is not None else None)

    def _keep_unasked(self, out):
        """Keep the last mesh/wireframe in the output when this frame made none.

        So the latest output always has the newest one that exists.
        """
        prev = self._latest
        if prev is None:
            return out
        if out.mesh is None:
            out = replace(out, mesh=prev.mesh, mesh_ms=prev.mesh_ms, mesh_time=prev.mesh_time)
        if out.wireframe is None:
            out = replace(out, wireframe=prev.wireframe, wireframe_time=prev.wireframe_time)
        return out

    def _execute(self, req):
        sim, kind, value = self.sim, req.kind, req.value
        if kind == "reset":
            sim.reset()
            self.commands.reset()
            self._guard_resets = 0
            with self._lock:
                self._want_mesh = True
                self._sim_time_at.clear()  # simulated time jumps back to 0: no rate across the jump
            self._publish(self._output(_rest_stats(sim)))
            return True, "reset to the initial state"
        if kind == "pause":
            self.paused = bool(value)
            return True, "paused" if self.paused else "running"
        if kind == "step":
            if not self.paused:
                return False, "not paused: ~/step steps one frame while paused (call ~/pause first)"
            self._frame(self._take_queue())
            return True, f"stepped to t = {sim.time:.6f} s"
        if kind == "T3":
            sim.set_T3(float(value))
            return True, f"T3 = {sim.config.T3:g}"
        if kind == "color_by":
            self.mesh_builder.set_color_by(value)
            with self._lock:
                self._want_mesh = True
            return True, f"color_by = {value}"
        if kind == "frame_rate":
            self.frame_dt = 1.0 / float(value)
            return True, f"sim rate {value:g} Hz"
        if kind == "settings":
            self.commands.settings = replace(self.commands.settings, **value)
            return True, "command settings updated"
        if kind == "numba_threads":
            self._set_threads(int(value))
            return True, f"numba threads {self.numba_threads}"
        return False, f"unknown request {kind!r}"

    def _set_threads(self, n):
        import numba

        self.numba_threads = n
        numba.set_num_threads(n if n > 0 else numba.config.NUMBA_NUM_THREADS)

    def _take_queue(self):
        with self._lock:
            queue, self._queue = self._queue, []
        return queue

    def _boundary(self):
        """Execute the control requests waiting (a ``step`` takes the commands queued so far)."""
        with self._lock:
            requests, self._requests = self._requests, []
        for req in requests:
            try:
                req.finish(*self._execute(req))
            except Exception as exc:  # a bad request is answered, the thread goes on  # noqa: BLE001
                req.finish(False, str(exc))

    def _frame(self, queue=()):
        proc = self.commands
        events = proc.before_frame()
        for kind, args in queue:
            events.append(proc.wrench(*args) if kind == "wrench" else proc.poke(*args))
        if events and self.on_events is not None:
            self.on_events(events)
        stats = self.sim.step(self.frame_dt)
        self._guard_resets += stats.guard_resets
        self._publish(self._output(stats.as_dict()))
        self.frame_rate_meter.tick()
        if self.on_frame is not None:
            self.on_frame(self.sim, stats, events)

    def _publish(self, out):
        now = time.monotonic()
        with self._lock:
            self._latest = self._keep_unasked(out)
            self._sim_time_at.append((now, out.time))
            while self._sim_time_at and now - self._sim_time_at[0][0] > 10.0:
                self._sim_time_at.popleft()

    def _run(self):
        try:
            self._set_threads(self.numba_threads)
            deadline = time.monotonic()
            while not self._stop.is_set():
                self._boundary()
                if self.paused:
                    # commands wait for the body to run again (or for ~/step)
                    self._wake.wait(0.05)
                    self._wake.clear()
                    deadline = time.monotonic()
                    with self._lock:  # a paused body's clock stands still
                        self._sim_time_at.clear()
                    continue
                queue = self._take_queue()
                self._frame(queue)
                deadline += self.frame_dt
                now = time.monotonic()
                if deadline > now:
                    self._stop.wait(deadline - now)
                elif now - deadline > self.frame_dt:
                    deadline = now  # behind: fall behind wall time, never build a backlog
        except BaseException as exc:  # reported by the owner (the node logs it and exits)
            self.error = exc
            raise


def guard_reset_message(time_s, strain_limit, handle_commands, max_force=None):
    """Return the node's log line for a guard reset at simulated ``time_s`` [s], naming the loads then.

    ``handle_commands``: handle name -> (force (3,) [N], torque (3,) [N m]) as they acted
    (``Simulator.handle_commands``); ``max_force`` the node's ``max_force_n`` [N, N m]. The
    loads are named because a load the body cannot bear is the usual cause, and the limit that
    lets them through is the user's to lower.
    """
    loads = []
    for name, (force, torque) in sorted(handle_commands.items()):
        f, t = float(np.linalg.norm(force)), float(np.linalg.norm(torque))
        if f or t:
            loads.append(f"{name!r} {f:.3g} N" + (f" {t:.3g} N m" if t else ""))
    text = (f"guard reset at t = {time_s:.3f} s: the body could not be stepped within strain_limit "
            f"{strain_limit:g} and was stopped (its last good state, at rest); call ~/reset")
    if loads:
        text += (f"; the loads on it then: {', '.join(loads)}: more than this body bears"
                 + (f" (max_force_n {max_force:g} lets them through: lower it)" if max_force is not None else ""))
    return text


def node_status(publish_rate, wanted_rate, real_time_factor, guard_resets, paused, alive=True, error=None):
    """Return ``(level, message)`` of the node's /diagnostics status.

    0 OK; 1 WARN below 90 % of the publish rate or, while running, below 0.95x real time;
    2 ERROR after a guard reset (the body could not be stepped and was stopped) or when the
    simulation thread has stopped.
    """
    level, problems = 0, []
    if guard_resets:
        level = 2
        problems.append(f"{guard_resets} guard resets (the body could not be stepped and was stopped; call ~/reset)")
    if not alive:
        level = 2
        problems.append(f"simulation thread stopped: {error!r}")
    if publish_rate < 0.9 * wanted_rate:
        level = max(level, 1)
        problems.append(f"publishing at {publish_rate:.1f} Hz of {wanted_rate:g} Hz")
    if not paused and real_time_factor < 0.95:
        level = max(level, 1)
        problems.append(f"real-time factor {real_time_factor:.2f}")
    return level, "; ".join(problems) or ("paused" if paused else "running in real time")


def _rest_stats(sim):
    """FrameStats-shaped dict of the state before any frame (zeros, the initial front)."""
    levels = np.bincount(sim.model.tree.tet_level[sim.front_tets], minlength=sim.model.n_levels)
    return {"frame": int(sim.frame), "time": float(sim.time), "tets_per_level": levels.tolist(),
            "front_tets": int(len(sim.front_tets)), "refinements": 0, "coarsenings": 0,
            "hanging": int(len(sim.layout.hang)), "substeps": 0, "dt": 0.0,
            "tets_per_rate": np.diff(sim.layout.rate_offsets).tolist(), "tet_updates": 0,
            "wall_time": 0.0, "step_time": 0.0, "max_strain": 0.0, "guard_events": 0, "guard_resets": 0}
