"""The node's recording (ROS-free): a :class:`SessionRecorder` fed from the simulation thread.

The node (``tet_adaptive_ros.ros.node``) makes a :class:`NodeRecording` when ``record`` is
true or ``~/record`` is called, calls :meth:`NodeRecording.after_frame` from its
``RealTimeRunner.on_frame`` hook (on the simulation thread, after every frame) and
:meth:`NodeRecording.close` to stop. The file holds what a headless session's holds (same
topics, types, command log), so ``replay``, ``report`` and ``recover`` treat both alike, plus:

- ``initial_state.npz``: the Simulator snapshot at the first frame boundary recorded (a
  recording can start at any time), which replay restores before the first recorded frame;
- control events in the command log, at the boundary they took effect: ``reset`` (the body
  went back to its initial state), ``set`` of ``T3``, ``frame_rate``, ``color_by`` and
  ``command_settings`` (detected by comparing each frame's values with the last ones).

Log times are the simulated time stepped since the session began: header stamps restart at 0
after a reset, log times go on, so the file stays in order for ``ros2 bag play``.

Cost on the simulation thread: a frame's statistics dict and, at ``record_mesh_rate_hz``,
copies of the render positions and fields; encoding and writing run on the recorder's thread
(:meth:`SessionRecorder.write_deferred`); a full queue drops messages (counted) rather than
stall the frame.
"""

from __future__ import annotations

import json
from dataclasses import replace

from .. import topics
from ..commands import CommandEvent
from ..msgs import time_to_ns
from ..session import SessionOutputs, event_messages, session_metadata, stats_dict
from .state import STATE_ATTACHMENT, snapshot_to_bytes
from .writer import SessionRecorder


class NodeRecording:
    """Records a running node's session to ``path`` (see the module docstring).

    ``body``: the node's resolved body (``tree``, ``simulation``, ``tree_path``); ``sim`` its
    Simulator; ``runner`` its RealTimeRunner (frame period, command settings, mesh colouring);
    ``params``: the node parameters (``record_mesh_rate_hz``, ``frame_id``, ``record_overwrite``
    (False: an existing file at ``path`` is refused, not replaced), optional ``record_tree``);
    ``on_error(message)`` is called once if writing fails (the simulation goes on). Raises
    :class:`~tet_adaptive_ros.errors.RecordingError` for an unwritable path,
    :class:`~tet_adaptive_ros.errors.RecordingExistsError` for a refused one (the node says it in
    its parameters' names).
    """

    def __init__(self, path, body, sim, runner, params, node_name=topics.NODE_NAME, namespace="/", on_error=None):
        self.sim, self.runner = sim, runner
        self.node_name = node_name
        self.frame_id = params.get("frame_id", "world")
        self.mesh_rate_hz = float(params.get("record_mesh_rate_hz", 10.0))
        self._on_error = on_error
        self._failed = False
        self._color_by = runner.mesh_builder.color_by
        self._settings = runner.commands.settings
        self._frame_dt = runner.frame_dt
        self._T3 = sim.config.T3
        self._last_frame = None
        self._last_time_ns = 0
        self._log_offset_ns = 0   # log times go on across a reset (header stamps restart at 0)
        self._step = 0
        settings = json.loads(json.dumps(body.simulation or {}))
        settings["frame_rate"] = 1.0 / runner.frame_dt
        settings["switching"] = {**(settings.get("switching") or {}), "T3": sim.config.T3}
        record_tree = bool(params.get("record_tree", True))
        tree = body.tree
        self.recorder = SessionRecorder(
            path, tree=body.tree_path if record_tree else None, settings=settings,
            tree_hash=tree.content_hash or tree.compute_hash(), record_tree=record_tree,
            node_name=node_name, namespace=namespace, frame_rate=1.0 / runner.frame_dt, source="node",
            deterministic=False, block_when_full=False, on_error=self._failed_cb,
            overwrite=bool(params.get("record_overwrite", False)),
            metadata=session_metadata(self._settings, self._color_by, self.mesh_rate_hz))
        self.path = self.recorder.path
        self.outputs = None

    def _failed_cb(self, exc):
        self._failed = True
        if self._on_error is not None:
            self._on_error(str(exc))

    def _emit(self, messages):
        for key, stamp_ns, data in messages:
            self.recorder.write(key, stamp_ns + self._log_offset_ns, data)

    def _emit_jobs(self, jobs):
        for key, stamp_ns, encode, args in jobs:
            self.recorder.write_deferred(key, stamp_ns + self._log_offset_ns, encode, args)

    def _control_events(self, frame):
        """Events for changes made at the boundary before ``frame`` was stepped."""
        out = []
        t_ns = time_to_ns(self.sim.time - self.runner.frame_dt)

        def ev(kind, target="", message=""):
            out.append(CommandEvent(kind, True, frame, t_ns, target=target, message=message))

        if self._last_frame is not None and self.sim.frame <= self._last_frame:
            self._log_offset_ns += self._last_time_ns
            self.outputs.restart(t_ns * 1e-9)
            ev("reset")
        if self.sim.config.T3 != self._T3:
            self._T3 = self.sim.config.T3
            ev("set", "T3", repr(self._T3))
        if self.runner.frame_dt != self._frame_dt:
            self._frame_dt = self.runner.frame_dt
            ev("set", "frame_rate", repr(1.0 / self._frame_dt))
        if self.runner.mesh_builder.color_by != self._color_by:
            self._color_by = self.runner.mesh_builder.color_by
            self.outputs.builder.set_color_by(self._color_by)
            ev("set", "color_by", self._color_by)
        if self.runner.commands.settings != self._settings:
            self._settings = self.runner.commands.settings
            ev("set", "command_settings", json.dumps(self._settings.as_dict(), sort_keys=True))
        return out

    def after_frame(self, stats, events=()):
        """Record the frame just stepped and the command events of its boundary.

        Call on the simulation thread. The first call records the state reached as the starting
        point. Never raises: a failure stops the recording (``on_error``), not the simulation.
        """
        if self._failed or not self.recorder.ok:
            return
        try:
            self._after_frame(stats, events)
        except Exception as exc:  # noqa: BLE001 (the simulation thread must go on)
            self._failed_cb(f"recording stopped: {type(exc).__name__}: {exc}")
            self.recorder.close()

    def start(self):
        """Take the simulator's state now as the recording's starting point (idempotent).

        Call it while the simulation thread is not stepping: a recording made with the node
        starts so before its first frame, at t = 0, and holds every frame. Otherwise the first
        frame boundary after the recording was made starts it (:meth:`after_frame`).
        """
        if self.outputs is None:
            # the state now is what replay restores; the events of a boundary that starts it are in it
            self._start()
            self._last_frame = self.sim.frame
            self._last_time_ns = time_to_ns(self.sim.time)

    def _after_frame(self, stats, events):
        if self.outputs is None:
            self.start()
            return
        frame = int(stats.frame) - 1
        control = self._control_events(frame)
        evs = control + [replace(e) for e in events]
        self._last_frame = self.sim.frame
        if evs:
            self._emit(event_messages(evs, time_to_ns(stats.time - self._frame_dt), self.frame_id,
                                      self.node_name, step=self._step))
        self._step += 1
        self._last_time_ns = time_to_ns(stats.time)
        self._emit_jobs(self.outputs.frame_jobs(stats_dict(stats)))

    def _start(self):
        self.recorder.attach(STATE_ATTACHMENT, snapshot_to_bytes(self.sim.snapshot()))
        self.outputs = SessionOutputs(self.sim, frame_id=self.frame_id, node_name=self.node_name,
                                      color_by=self._color_by, mesh_rate_hz=self.mesh_rate_hz)
        self._emit_jobs(self.outputs.initial_jobs())

    def close(self):
        """Finish the file (idempotent); returns the recorder's stats."""
        return self.recorder.close()
