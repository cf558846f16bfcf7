"""ROS 2 CDR bytes without ROS: the exact serialization rclpy's ``serialize_message`` produces.

Format: a 4-byte encapsulation header ``00 01 00 00`` (CDR, little endian), then XCDR1 (plain
CDR): every primitive aligned to its own size (at most 8) relative to the byte after the header;
a string is a uint32 length counting its NUL terminator, the bytes, the NUL; a sequence is a
uint32 count and its elements; bool is one byte. Padding is written as zeros (Fast CDR leaves
it uninitialized, so rclpy's bytes may differ from these in padding bytes only).

Stamps are simulated time as integer nanoseconds (:func:`time_to_ns`), split into
``(sec, nanosec)`` with :func:`ns_to_stamp`.

The Marker encoder, the hot path (30k points at 30 Hz), precomputes every byte that does not
depend on the points and writes the points and colours with one numpy copy each.
"""

import re
import struct

import numpy as np

from .schema import msg_text

CDR_LE_HEADER = b"\x00\x01\x00\x00"
_CDR_BE_HEADER = b"\x00\x00\x00\x00"

# visualization_msgs/msg/Marker constants used by the package
TRIANGLE_LIST = 11
LINE_LIST = 5
ADD = 0


# --- time ---------------------------------------------------------------------------------------

def time_to_ns(sim_time_s):
    """Convert simulated time in s -> integer ns (rounded), the package's internal stamp."""
    return int(round(float(sim_time_s) * 1e9))


def ns_to_stamp(stamp_ns):
    """Integer ns -> ``(sec, nanosec)`` of a builtin_interfaces/Time (nanosec in [0, 1e9))."""
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return sec, nanosec


def stamp(sim_time_s):
    """Convert simulated time in s -> ``(sec, nanosec)``: the stamp convention of every message."""
    return ns_to_stamp(time_to_ns(sim_time_s))


def stamp_to_ns(sec, nanosec):
    """``(sec, nanosec)`` -> integer ns."""
    return int(sec) * 1_000_000_000 + int(nanosec)


# --- a small CDR writer for the small messages ---------------------------------------------------

class _Writer:
    """Appends CDR fields to a bytearray; offsets are relative to the byte after the header."""

    __slots__ = ("buf",)

    def __init__(self):
        self.buf = bytearray(CDR_LE_HEADER)

    def align(self, n):
        pad = (-(len(self.buf) - 4)) % n
        if pad:
            self.buf += bytes(pad)

    def prim(self, fmt, size, value):
        self.align(size)
        self.buf += struct.pack("<" + fmt, value)

    def u8(self, v):
        self.buf.append(int(v) & 0xFF)

    def i32(self, v):
        self.prim("i", 4, v)

    def u32(self, v):
        self.prim("I", 4, v)

    def u64(self, v):
        self.prim("Q", 8, v)

    def f64(self, v):
        self.prim("d", 8, v)

    def f64s(self, values):
        """Consecutive float64s (a struct of doubles or a fixed array)."""
        self.align(8)
        self.buf += np.asarray(values, dtype="<f8").tobytes()

    def string(self, s):
        data = s.encode("utf-8") if isinstance(s, str) else bytes(s)
        if b"\x00" in data:
            raise ValueError("a ROS string cannot hold a NUL character")
        self.u32(len(data) + 1)
        self.buf += data
        self.buf.append(0)

    def header(self, stamp_ns, frame_id):
        sec, nanosec = ns_to_stamp(stamp_ns)
        self.i32(sec)
        self.u32(nanosec)
        self.string(frame_id)

    def seq_prim(self, dtype, size, values):
        arr = np.asarray(values, dtype=dtype).ravel()
        self.u32(arr.size)
        if arr.size:
            self.align(size)
            self.buf += arr.tobytes()

    def bytes(self):
        return bytes(self.buf)


class _Reader:
    """Reads CDR fields (either byte order) from bytes that start with the encapsulation header."""

    __slots__ = ("data", "pos", "bo")

    def __init__(self, data):
        data = bytes(data)
        if len(data) < 4 or data[:2] not in (b"\x00\x01", b"\x00\x00"):
            raise ValueError("not CDR data: the encapsulation header is not plain CDR")
        self.data = data
        self.pos = 4
        self.bo = "<" if data[1] == 1 else ">"

    def align(self, n):
        self.pos += (-(self.pos - 4)) % n

    def prim(self, fmt, size):
        self.align(size)
        try:
            (v,) = struct.unpack_from(self.bo + fmt, self.data, self.pos)
        except struct.error:
            raise ValueError("CDR data ends early") from None
        self.pos += size
        return v

    def f64s(self, n):
        self.align(8)
        end = self.pos + 8 * n
        if end > len(self.data):
            raise ValueError("CDR data ends early")
        v = np.frombuffer(self.data, dtype=self.bo + "f8", count=n, offset=self.pos).astype(np.float64)
        self.pos = end
        return v

    def string(self):
        n = self.prim("I", 4)
        end = self.pos + n
        if n == 0 or end > len(self.data):
            raise ValueError("CDR data holds a malformed string")
        s = self.data[self.pos:end - 1].decode("utf-8", errors="replace")
        self.pos = end
        return s

    def header(self):
        sec = self.prim("i", 4)
        nanosec = self.prim("I", 4)
        return stamp_to_ns(sec, nanosec), self.string()


# --- visualization_msgs/msg/Marker ----------------------------------------------------------------

class MarkerEncoder:
    """CDR bytes of ``visualization_msgs/msg/Marker`` (Jazzy) with varying points and colours.

    Construct once with the static fields; :meth:`encode` then costs two numpy copies (points,
    colours) into a preallocated buffer. ``pose`` is ``(x, y, z, qx, qy, qz, qw)`` (identity by
    default), ``scale`` ``(x, y, z)`` (a LINE_LIST's line width is ``scale[0]``), ``color``
    ``(r, g, b, a)`` in [0, 1] (used by RViz when ``colors`` is empty), ``lifetime_ns`` 0 means
    forever. The texture, uv_coordinates, text, mesh_resource and mesh_file fields are written
    empty; ``mesh_use_embedded_materials`` false.
    """

    def __init__(self, *, frame_id="world", ns="", id=0, type=TRIANGLE_LIST, action=ADD,
                 pose=(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0), scale=(1.0, 1.0, 1.0),
                 color=(1.0, 1.0, 1.0, 1.0), lifetime_ns=0, frame_locked=False):
        w = _Writer()
        w.header(0, frame_id)
        w.string(ns)
        w.i32(id)
        w.i32(type)
        w.i32(action)
        w.f64s(np.asarray(pose, dtype=np.float64).reshape(7))
        w.f64s(np.asarray(scale, dtype=np.float64).reshape(3))
        w.align(4)
        w.buf += np.asarray(color, dtype="<f4").reshape(4).tobytes()
        w.i32(lifetime_ns // 1_000_000_000)
        w.u32(lifetime_ns % 1_000_000_000)
        w.u8(bool(frame_locked))
        w.align(4)
        self._head = bytes(w.buf)                 # up to the points count
        self._count_off = len(self._head)
        # The first Point's doubles align to 8 (only when there is one: an empty sequence of
        # structs writes no element and so no padding).
        self._points_pad = (-(self._count_off + 4 - 4)) % 8
        t = _Writer()                             # the tail: alignment 4 at most, so it is the
        t.buf = bytearray(4)                      # same bytes wherever it starts (offset % 4 == 0)
        t.string("")                              # texture_resource
        t.header(0, "")                           # texture.header
        t.string("")                              # texture.format
        t.u32(0)                                  # texture.data
        t.u32(0)                                  # uv_coordinates
        t.string("")                              # text
        t.string("")                              # mesh_resource
        t.string("")                              # mesh_file.filename
        t.u32(0)                                  # mesh_file.data
        t.u8(0)                                   # mesh_use_embedded_materials
        self._tail = bytes(t.buf[4:])
        self._sizes = None
        self._buf = None

    def size(self, n_points, with_colors=True):
        """Bytes of a message with ``n_points`` points (and as many colours, or none)."""
        pad = self._points_pad if n_points else 0
        return (self._count_off + 4 + pad + 24 * n_points + 4 + (16 * n_points if with_colors else 0)
                + len(self._tail))

    def encode(self, stamp_ns, points, colors=None):
        """Return the bytes of the Marker at ``stamp_ns`` (int ns) with ``points`` and ``colors``.

        ``points`` (N, 3) m; per-point ``colors`` (N, 4) RGBA in [0, 1] (float32), or None for
        no per-point colours.
        """
        points = np.asarray(points)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"points must be (N, 3), got {points.shape}")
        n = points.shape[0]
        if colors is not None:
            colors = np.asarray(colors)
            if colors.shape != (n, 4):
                raise ValueError(f"colors must be ({n}, 4) like the points, got {colors.shape}")
        key = (n, colors is not None)
        if self._sizes != key:
            self._buf = np.zeros(self.size(n, colors is not None), dtype=np.uint8)
            self._sizes = key
            buf = self._buf
            buf[:self._count_off] = np.frombuffer(self._head, dtype=np.uint8)
            buf[-len(self._tail):] = np.frombuffer(self._tail, dtype=np.uint8)
        buf = self._buf
        sec, nanosec = ns_to_stamp(stamp_ns)
        buf[4:12] = np.frombuffer(struct.pack("<iI", sec, nanosec), dtype=np.uint8)
        off = self._count_off
        buf[off:off + 4] = np.frombuffer(struct.pack("<I", n), dtype=np.uint8)
        off += 4
        if n:
            off += self._points_pad
            buf[off:off + 24 * n].view("<f8").reshape(n, 3)[...] = points
            off += 24 * n
        n_col = n if colors is not None else 0
        buf[off:off + 4] = np.frombuffer(struct.pack("<I", n_col), dtype=np.uint8)
        off += 4
        if n_col:
            buf[off:off + 16 * n].view("<f4").reshape(n, 4)[...] = colors
        return buf.tobytes()


# --- small messages --------------------------------------------------------------------------------

def encode_clock(stamp_ns):
    """CDR bytes of ``rosgraph_msgs/msg/Clock`` at ``stamp_ns``."""
    sec, nanosec = ns_to_stamp(stamp_ns)
    return CDR_LE_HEADER + struct.pack("<iI", sec, nanosec)


def encode_wrench_stamped(stamp_ns, frame_id, force, torque):
    """CDR bytes of ``geometry_msgs/msg/WrenchStamped``: ``force`` (3,) N, ``torque`` (3,) N m."""
    w = _Writer()
    w.header(stamp_ns, frame_id)
    w.f64s(np.concatenate([np.asarray(force, float).reshape(3), np.asarray(torque, float).reshape(3)]))
    return w.bytes()


def encode_point_stamped(stamp_ns, frame_id, point):
    """CDR bytes of ``geometry_msgs/msg/PointStamped``: ``point`` (3,) m."""
    w = _Writer()
    w.header(stamp_ns, frame_id)
    w.f64s(np.asarray(point, float).reshape(3))
    return w.bytes()


def decode_wrench_stamped(data):
    """``(stamp_ns, frame_id, force (3,), torque (3,))`` from WrenchStamped CDR bytes."""
    r = _Reader(data)
    stamp_ns, frame_id = r.header()
    v = r.f64s(6)
    return stamp_ns, frame_id, v[:3].copy(), v[3:].copy()


def decode_point_stamped(data):
    """``(stamp_ns, frame_id, point (3,))`` from PointStamped CDR bytes."""
    r = _Reader(data)
    stamp_ns, frame_id = r.header()
    return stamp_ns, frame_id, r.f64s(3)


def encode_diagnostic_array(stamp_ns, frame_id, statuses):
    """CDR bytes of ``diagnostic_msgs/msg/DiagnosticArray``.

    ``statuses``: dicts with keys ``level`` (int: 0 OK, 1 WARN, 2 ERROR, 3 STALE), ``name``,
    ``message``, ``hardware_id`` (str, default "") and ``values`` (list of ``(key, value)``
    strings; a non-str value is formatted with ``repr`` for floats, ``str`` otherwise), or tuples
    in that order.
    """
    w = _Writer()
    w.header(stamp_ns, frame_id)
    w.u32(len(statuses))
    for st in statuses:
        if isinstance(st, dict):
            level, name, message = st.get("level", 0), st.get("name", ""), st.get("message", "")
            hardware_id, values = st.get("hardware_id", ""), st.get("values", ())
        else:
            level, name, message, hardware_id, values = st
        w.u8(level)
        w.string(name)
        w.string(message)
        w.string(hardware_id)
        w.u32(len(values))
        for key, value in values:
            w.string(key)
            w.string(value if isinstance(value, str) else format_value(value))
    return w.bytes()


def format_value(value):
    """Format a number as a DiagnosticStatus value string.

    Floats with ``repr`` (round-trips), lists as space-separated items, the rest with ``str``.
    """
    if isinstance(value, (bool, np.bool_)):
        return "true" if value else "false"
    if isinstance(value, (float, np.floating)):
        return repr(float(value))
    if isinstance(value, (list, tuple, np.ndarray)):
        return " ".join(format_value(v) for v in value)
    return str(value)


# --- tet_adaptive_ros/msg/FrontStats ----------------------------------------------------------------

_FIELD_LINE = re.compile(r"^\s*([a-z0-9_]+)(\[\])?\s+([a-z][a-z0-9_]*)\s*(?:#.*)?$")
_PRIM_CODES = {"uint32": ("I", 4), "uint64": ("Q", 8), "int32": ("i", 4), "int64": ("q", 8),
               "float64": ("d", 8), "float32": ("f", 4), "uint8": ("B", 1), "bool": ("?", 1)}


def front_stats_fields():
    """``[(name, type, is_sequence)]`` of FrontStats.msg after its header, in order."""
    fields = []
    for line in msg_text("tet_adaptive_ros/msg/FrontStats").splitlines():
        m = _FIELD_LINE.match(line)
        if m:
            fields.append((m.group(3), m.group(1), bool(m.group(2))))
    return fields


_FRONT_STATS_FIELDS = None


def encode_front_stats(stamp_ns, frame_id, stats):
    """Return the CDR bytes of ``tet_adaptive_ros/msg/FrontStats`` from ``stats``.

    ``stats``: ``FrameStats.as_dict()`` or any mapping with every field of FrontStats.msg
    (KeyError names a missing one).
    """
    global _FRONT_STATS_FIELDS
    if _FRONT_STATS_FIELDS is None:
        _FRONT_STATS_FIELDS = front_stats_fields()
    w = _Writer()
    w.header(stamp_ns, frame_id)
    for name, typ, is_seq in _FRONT_STATS_FIELDS:
        fmt, size = _PRIM_CODES[typ]
        value = stats[name]
        if is_seq:
            w.seq_prim("<" + {"I": "u4", "Q": "u8", "i": "i4", "q": "i8", "d": "f8", "f": "f4",
                              "B": "u1", "?": "u1"}[fmt], size, value)
        elif size == 1:
            w.u8(value)
        else:
            w.prim(fmt, size, int(value) if fmt in "IQiq" else float(value))
    return w.bytes()


# --- decoders used by replay and reports ------------------------------------------------------------

def decode_diagnostic_array(data):
    """Decode DiagnosticArray CDR bytes into ``(stamp_ns, frame_id, statuses)``.

    Each status is a dict with ``level`` (int), ``name``, ``message``, ``hardware_id`` and
    ``values`` [(key, value)].
    """
    r = _Reader(data)
    stamp_ns, frame_id = r.header()
    statuses = []
    for _ in range(r.prim("I", 4)):
        level = r.prim("B", 1)
        name, message, hardware_id = r.string(), r.string(), r.string()
        values = [(r.string(), r.string()) for _ in range(r.prim("I", 4))]
        statuses.append({"level": level, "name": name, "message": message, "hardware_id": hardware_id,
                         "values": values})
    return stamp_ns, frame_id, statuses


def decode_front_stats(data):
    """``(stamp_ns, frame_id, stats dict)`` from FrontStats CDR bytes (lists for sequences)."""
    global _FRONT_STATS_FIELDS
    if _FRONT_STATS_FIELDS is None:
        _FRONT_STATS_FIELDS = front_stats_fields()
    r = _Reader(data)
    stamp_ns, frame_id = r.header()
    out = {}
    for name, typ, is_seq in _FRONT_STATS_FIELDS:
        fmt, size = _PRIM_CODES[typ]
        if is_seq:
            out[name] = [r.prim(fmt, size) for _ in range(r.prim("I", 4))]
        else:
            out[name] = r.prim(fmt, size)
    return stamp_ns, frame_id, out


def decode_marker_arrays(data):
    """Decode Marker CDR bytes into ``(stamp_ns, frame_id, points (N, 3) float64, colors (M, 4) float32)``.

    Only the header, points and colours; the other fields are skipped, not checked.
    """
    r = _Reader(data)
    stamp_ns, frame_id = r.header()
    r.string()                                   # ns
    r.prim("i", 4), r.prim("i", 4), r.prim("i", 4)
    r.f64s(7 + 3)                                # pose, scale
    r.pos += 16 + 8                              # color (4 f32, aligned 4), lifetime
    r.prim("B", 1)                               # frame_locked
    n = r.prim("I", 4)
    points = r.f64s(3 * n).reshape(n, 3) if n else np.zeros((0, 3))
    m = r.prim("I", 4)
    end = r.pos + 16 * m
    if end > len(r.data):
        raise ValueError("CDR data ends early")
    colors = np.frombuffer(r.data, dtype=r.bo + "f4", count=4 * m, offset=r.pos).reshape(m, 4).astype(np.float32)
    return stamp_ns, frame_id, points, colors
