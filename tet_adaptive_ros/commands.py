"""Commands on a body (ROS-free): validation, pokes, timeouts, the commands file, the command log.

One :class:`CommandProcessor` applies wrench and poke commands to a
:class:`~tet_adaptive_ros.sim.Simulator` the way the node does, for headless sessions, for
replay, and for the node itself, so all three accept, reject and act alike.

Commands file (``tet-adaptive run ... --commands FILE.yaml``), YAML::

    frame_id: world            # optional: the frame of poke points (default world)
    commands:
      - at: 0.5                # s of simulated time; acts from the first frame boundary >= at
        wrench: {handle: tip, force: [0, 0, -5], torque: [0, 0, 0]}   # N, N m; torque optional
      - at: 1.5
        wrench: {handle: tip, force: [0, 0, 0]}                      # release
      - at: 2.0
        poke: {point: [0.30, 0.0, 0.05]}   # m: push the surface nearest this point inwards

A wrench holds until the next one on its handle (or ``command_timeout_s``, 0 = never, the
headless default). A poke pushes the rest-space vertices within ``poke_radius`` of the surface
point nearest ``point`` along the inward surface normal with ``poke_force_n`` for
``poke_duration_s``, through a run-time handle (``Simulator.add_handle``).

Command log: every command as received, accepted or rejected (with its reason), the frame it
acted at and its wall receive time, as one ``diagnostic_msgs/DiagnosticStatus`` per command on
the recording's ``~/command_log`` channel (:func:`event_status`, :func:`event_from_status`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from .errors import InputError

WRENCH, POKE, TIMEOUT, POKE_END = "wrench", "poke", "timeout", "poke_end"
RESET, SET = "reset", "set"     # control events of node recordings (target: what was set)

# reasons a command is rejected (keys the node counts in ~/front_stats)
REJECT_REASONS = ("not_finite", "force_limit", "unknown_handle", "unknown_frame", "far_from_body")


@dataclass
class CommandSettings:
    """How commands are judged and applied (the node's parameters of the same names)."""

    frame_id: str = "world"
    max_force_n: float = 100.0          # N, largest force magnitude accepted (and torque, N m; and active pokes' sum)
    command_timeout_s: float = 0.0      # s of simulated time; 0 = a wrench holds until the next
    poke_radius: float = 0.01           # m, rest-space radius of the poked patch
    poke_force_n: float = 2.0           # N, total force of a poke
    poke_duration_s: float = 0.3        # s
    poke_max_distance: float = 0.02     # m, a clicked point farther from the surface is rejected

    def as_dict(self):
        """Plain dict (recorded with a session)."""
        return dict(self.__dict__)

    @classmethod
    def from_dict(cls, d):
        """Build settings from :meth:`as_dict` output (unknown keys ignored)."""
        known = {k: v for k, v in (d or {}).items() if k in cls.__dataclass_fields__}
        return replace(cls(), **known)


@dataclass
class CommandEvent:
    """One command and what became of it.

    ``frame`` is ``Simulator.frame`` when it acted (it acts on the next frame stepped);
    ``time_ns`` the simulated time then.
    """

    kind: str                           # wrench | poke | timeout | poke_end | reset | set
    accepted: bool
    frame: int
    time_ns: int
    target: str = ""                    # handle name (wrench, timeout, poke_end) or frame_id (poke)
    force: tuple = (0.0, 0.0, 0.0)
    torque: tuple = (0.0, 0.0, 0.0)
    point: tuple = (0.0, 0.0, 0.0)
    reason: str = ""                    # one of REJECT_REASONS when rejected
    message: str = ""                   # human-readable reason
    receive_wall_ns: int = 0            # wall clock at receipt (node), 0 headless
    stamp_ns: int = 0                   # the command's own header stamp
    handle: str = ""                    # the run-time handle a poke made
    step: int = -1                      # frames stepped in the recording before it (-1: = frame)


def _vec(v):
    return " ".join(repr(float(x)) for x in v)


def event_status(ev: CommandEvent, topic_name=""):
    """Return the DiagnosticStatus dict of an event (for ``encode_diagnostic_array``).

    Level 0 accepted, 1 rejected; name = the input topic (or the event kind); message = the
    reason text.
    """
    values = [("kind", ev.kind), ("accepted", "true" if ev.accepted else "false"), ("frame", str(ev.frame)),
              ("step", str(ev.step if ev.step >= 0 else ev.frame)),
              ("time_ns", str(ev.time_ns)), ("target", ev.target), ("reason", ev.reason),
              ("receive_wall_ns", str(ev.receive_wall_ns)), ("stamp_ns", str(ev.stamp_ns))]
    if ev.kind == WRENCH:
        values += [("force", _vec(ev.force)), ("torque", _vec(ev.torque))]
    elif ev.kind == POKE:
        values += [("point", _vec(ev.point)), ("force", _vec(ev.force)), ("handle", ev.handle)]
    elif ev.kind == POKE_END:
        values += [("handle", ev.handle)]
    elif ev.kind == SET:
        values += [("value", ev.message)]
    return {"level": 0 if ev.accepted else 1, "name": topic_name or ev.kind, "message": ev.message,
            "hardware_id": "", "values": values}


def event_from_status(status):
    """Invert :func:`event_status`: the event of a decoded status.

    The status is an object with ``values`` of ``key``/``value``, or a dict as given to
    :func:`event_status`.
    """
    if isinstance(status, dict):
        vals = dict(status["values"])
        message = status.get("message", "")
    else:
        vals = {kv.key: kv.value for kv in status.values}
        message = status.message

    def vec(key):
        return tuple(float(x) for x in vals[key].split()) if key in vals else (0.0, 0.0, 0.0)

    return CommandEvent(kind=vals["kind"], accepted=vals["accepted"] == "true", frame=int(vals["frame"]),
                        time_ns=int(vals["time_ns"]), target=vals.get("target", ""), force=vec("force"),
                        torque=vec("torque"), point=vec("point"), reason=vals.get("reason", ""),
                        message=message, receive_wall_ns=int(vals.get("receive_wall_ns", 0)),
                        stamp_ns=int(vals.get("stamp_ns", 0)), handle=vals.get("handle", ""),
                        step=int(vals.get("step", vals["frame"])))


class CommandProcessor:
    """Judges and applies commands to ``sim`` at frame boundaries (call from the thread that steps it).

    Every call returns the :class:`CommandEvent` it produced; :attr:`counts` holds accepted and
    rejected totals by reason.
    """

    def __init__(self, sim, settings: CommandSettings | None = None):
        self.sim = sim
        self.settings = settings or CommandSettings()
        tree = sim.model.tree
        self._faces = np.asarray(tree.render_faces, dtype=np.int64)
        rest = np.asarray(tree.render_positions, dtype=np.float64)
        # outward-facing faces give a positive enclosed volume; flip the normals otherwise
        a, b, c = rest[self._faces[:, 0]], rest[self._faces[:, 1]], rest[self._faces[:, 2]]
        self._normal_sign = 1.0 if np.einsum("ij,ij->i", a, np.cross(b, c)).sum() >= 0 else -1.0
        self._render_rest = rest
        self._last_wrench = {}          # handle -> sim time (s) of its last accepted nonzero wrench
        self._pokes = []                # (end time s, handle name)
        self._n_pokes = 0
        self.counts = {"accepted": 0, **{r: 0 for r in REJECT_REASONS}}

    # ---------------------------------------------------------------- helpers
    def _event(self, kind, accepted, **kw):
        ev = CommandEvent(kind=kind, accepted=accepted, frame=int(self.sim.frame),
                          time_ns=int(round(self.sim.time * 1e9)), **kw)
        if kind in (WRENCH, POKE):
            self.counts["accepted" if accepted else ev.reason] += 1
        return ev

    def _reject(self, kind, reason, message, **kw):
        return self._event(kind, False, reason=reason, message=message, **kw)

    # ---------------------------------------------------------------- commands
    def wrench(self, handle, force, torque=(0.0, 0.0, 0.0), receive_wall_ns=0, stamp_ns=0):
        """Judge and apply a force (3,) N and torque (3,) N m on ``handle`` (the header's frame_id)."""
        f = tuple(float(x) for x in np.asarray(force, dtype=np.float64).reshape(3))
        t = tuple(float(x) for x in np.asarray(torque, dtype=np.float64).reshape(3))
        kw = dict(target=str(handle), force=f, torque=t, receive_wall_ns=receive_wall_ns, stamp_ns=stamp_ns)
        s = self.settings
        if not all(math.isfinite(x) for x in f + t):
            return self._reject(WRENCH, "not_finite", "force or torque is not finite", **kw)
        if math.hypot(*f) > s.max_force_n or math.hypot(*t) > s.max_force_n:
            return self._reject(WRENCH, "force_limit", f"force or torque above max_force_n = {s.max_force_n:g}", **kw)
        if handle not in self.sim.handle_names or handle.startswith("poke/"):
            if handle == s.frame_id:
                return self._reject(WRENCH, "unknown_handle", f"frame_id {handle!r} names no handle: "
                                    f"put a handle name ({', '.join(self._user_handles())}) in header.frame_id", **kw)
            return self._reject(WRENCH, "unknown_handle", f"no handle named {handle!r}; handles: "
                                f"{', '.join(self._user_handles())}", **kw)
        self.sim.set_handle_force(handle, f, t)
        if any(f) or any(t):
            self._last_wrench[handle] = self.sim.time
        else:
            self._last_wrench.pop(handle, None)
        return self._event(WRENCH, True, **kw)

    def _user_handles(self):
        return [h for h in self.sim.handle_names if not h.startswith("poke/")]

    def poke(self, frame_id, point, receive_wall_ns=0, stamp_ns=0):
        """Poke the body at ``point`` (3,) m in ``frame_id`` (must be the settings' frame_id)."""
        s = self.settings
        p = np.asarray(point, dtype=np.float64).reshape(3)
        kw = dict(target=str(frame_id), point=tuple(float(x) for x in p), receive_wall_ns=receive_wall_ns,
                  stamp_ns=stamp_ns)
        if not np.all(np.isfinite(p)):
            return self._reject(POKE, "not_finite", "point is not finite", **kw)
        if frame_id != s.frame_id:
            return self._reject(POKE, "unknown_frame", f"point in frame {frame_id!r}; only {s.frame_id!r} "
                                "is known (no tf lookups)", **kw)
        pos = self.sim.render_positions()
        dist = np.linalg.norm(pos - p, axis=1)
        k = int(np.argmin(dist))
        if dist[k] > s.poke_max_distance:
            return self._reject(POKE, "far_from_body", f"point is {dist[k]:.3g} m from the surface "
                                f"(poke_max_distance {s.poke_max_distance:g} m)", **kw)
        # pokes add up: their total, like one wrench, stays within max_force_n (a flood of clicks
        # stacked 1000 pokes, each a run-time handle: the body was torn and ran at 0.09x real time)
        if (len(self._pokes) + 1) * s.poke_force_n > s.max_force_n:
            return self._reject(POKE, "force_limit", f"{len(self._pokes)} pokes active: one more of "
                                f"{s.poke_force_n:g} N would take their total above max_force_n = {s.max_force_n:g}",
                                **kw)
        normal = self._vertex_normal(pos, k)
        rest = self.sim.model.rest_positions
        d_rest = np.linalg.norm(rest - self._render_rest[k], axis=1)
        ids = np.flatnonzero(d_rest <= s.poke_radius)
        if len(ids) == 0:
            ids = np.array([int(np.argmin(d_rest))])
        force = tuple(float(x) for x in -s.poke_force_n * normal)
        self._n_pokes += 1
        name = f"poke/{self._n_pokes}"
        self.sim.add_handle(name, vertices=ids, force=force)
        self._pokes.append((self.sim.time + s.poke_duration_s, name))
        return self._event(POKE, True, force=force, handle=name, **kw)

    def _vertex_normal(self, pos, k):
        faces = self._faces[np.any(self._faces == k, axis=1)]
        a, b, c = pos[faces[:, 0]], pos[faces[:, 1]], pos[faces[:, 2]]
        n = np.cross(b - a, c - a).sum(axis=0) * self._normal_sign
        norm = np.linalg.norm(n)
        return n / norm if norm > 0 else np.array([0.0, 0.0, 1.0])

    def before_frame(self):
        """Frame-boundary work: end pokes whose time is up, zero wrenches that timed out.

        Returns their events (``poke_end``, ``timeout``).
        """
        events = []
        now = self.sim.time
        keep = []
        for end, name in self._pokes:
            if now >= end - 1e-12:
                if name in self.sim.handle_names:
                    self.sim.remove_handle(name)
                events.append(self._event(POKE_END, True, target=name, handle=name))
            else:
                keep.append((end, name))
        self._pokes = keep
        timeout = self.settings.command_timeout_s
        if timeout > 0:
            for handle, t in sorted(self._last_wrench.items()):
                if now - t >= timeout - 1e-12:
                    self.sim.set_handle_force(handle, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
                    del self._last_wrench[handle]
                    events.append(self._event(TIMEOUT, True, target=handle,
                                              message=f"no command for {timeout:g} s"))
        return events

    def reset(self):
        """Forget pokes and timeouts (after ``Simulator.reset``)."""
        self._pokes.clear()
        self._last_wrench.clear()


# ------------------------------------------------------------------------ commands file

@dataclass
class ScriptedCommand:
    """One entry of a commands file: ``kind`` wrench or poke at ``time`` s."""

    time: float
    kind: str
    handle: str = ""
    force: tuple = (0.0, 0.0, 0.0)
    torque: tuple = (0.0, 0.0, 0.0)
    point: tuple = (0.0, 0.0, 0.0)
    frame_id: str = "world"


@dataclass
class CommandScript:
    """A parsed commands file: ``commands`` sorted by time (stable)."""

    commands: list = field(default_factory=list)
    frame_id: str = "world"


def _three(value, where):
    """Return three numbers; ``true`` or ``"1"`` is refused, as the scene schema refuses them.

    A NaN or infinite component passes: the command is then rejected (``not_finite``) when it
    acts, as the node rejects one, and the command log records it.
    """
    from .schema.types import is_number, show

    if not isinstance(value, (list, tuple)) or len(value) != 3 or not all(is_number(x) for x in value):
        raise InputError(f"{where} must be three numbers, got {show(value)}")
    return tuple(float(x) for x in value)


def _at_type():
    from .schema.types import real
    return real(ge=0, unit="s")


#: a command's ``at``: a number >= 0 s, as the schema checks a scene's numbers
_AT = _at_type()


def parse_commands(data, where="commands file"):
    """Build a :class:`CommandScript` from the parsed YAML of a commands file.

    The YAML is a mapping with ``commands:``, or the list itself.
    """
    if isinstance(data, list):
        data = {"commands": data}
    if not isinstance(data, dict) or not isinstance(data.get("commands", []), list):
        raise InputError(f"{where}: expected a mapping with a 'commands:' list")
    unknown = set(data) - {"commands", "frame_id"}
    if unknown:
        raise InputError(f"{where}: unknown keys {sorted(unknown)} (known: commands, frame_id)")
    frame_id = str(data.get("frame_id", "world"))
    out = []
    for i, entry in enumerate(data.get("commands") or []):
        w = f"{where}: commands[{i}]"
        if not isinstance(entry, dict):
            raise InputError(f"{w} must be a mapping, got {entry!r}")
        kinds = [k for k in ("wrench", "poke") if k in entry]
        unknown = set(entry) - {"at", "wrench", "poke"}
        if unknown or len(kinds) != 1:
            raise InputError(f"{w} needs 'at' and exactly one of 'wrench' or 'poke' (got keys {sorted(entry)})")
        try:  # the scene schema's number: a bool or text is no time
            t = _AT.validate(entry.get("at"))
        except (TypeError, ValueError) as exc:
            raise InputError(f"{w}.at {exc}") from None
        body = entry[kinds[0]]
        if not isinstance(body, dict):
            raise InputError(f"{w}.{kinds[0]} must be a mapping, got {body!r}")
        if kinds[0] == "wrench":
            extra = set(body) - {"handle", "force", "torque"}
            if extra or "handle" not in body:
                raise InputError(f"{w}.wrench needs 'handle' (and 'force', 'torque'); unknown keys {sorted(extra)}")
            out.append(ScriptedCommand(t, WRENCH, handle=str(body["handle"]),
                                       force=_three(body.get("force", [0, 0, 0]), f"{w}.wrench.force"),
                                       torque=_three(body.get("torque", [0, 0, 0]), f"{w}.wrench.torque"),
                                       frame_id=frame_id))
        else:
            extra = set(body) - {"point"}
            if extra or "point" not in body:
                raise InputError(f"{w}.poke needs 'point'; unknown keys {sorted(extra)}")
            out.append(ScriptedCommand(t, POKE, point=_three(body["point"], f"{w}.poke.point"), frame_id=frame_id))
    out.sort(key=lambda c: c.time)
    return CommandScript(commands=out, frame_id=frame_id)


def load_commands_file(path):
    """Read and check a commands file (YAML); InputError names the problem.

    Read as a scene file is (:func:`~tet_adaptive_ros.schema.files.load_yaml_file`): a regular
    file only (a FIFO is refused, never waited on), of bounded size, with YAML-1.2 numbers
    (``5e-1`` is a float), duplicate keys refused and aliases and nesting bounded.
    """
    from .schema.files import load_yaml_file

    data = load_yaml_file(path, "commands file")
    return parse_commands(data if data is not None else {"commands": []}, where=str(path))
