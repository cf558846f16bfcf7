"""Reading session recordings back (ROS-free), and rewriting cut-short ones whole.

:func:`open_recording` checks what the file is and says what is wrong with it in one line
(:class:`~tet_adaptive_ros.errors.RecordingError`): missing, not MCAP, another profile, cut
short (with the number of messages :func:`recover` would keep). Stock ``ros2 bag record`` MCAPs
(no ``tet_adaptive_ros`` metadata, no tree) open too; replay then needs ``--tree``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from mcap.exceptions import EndOfFile, McapError
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, IndexType, Writer

from .. import topics as _topics
from ..errors import RecordingError, exc_text
from ..schema.files import check_regular_output, same_file, write_atomic
from .writer import META_NAME, TREE_ATTACHMENT, rosbag2_metadata

MCAP_MAGIC = b"\x89MCAP0\r\n"


@dataclass
class RecordedMessage:
    """One message: resolved ``topic``, ROS ``type``, ``log_time``/``publish_time`` (ns), CDR ``data``."""

    topic: str
    type: str
    log_time: int
    publish_time: int
    data: bytes


@dataclass
class Recording:
    """A recording's summary: channels, metadata, attachments; messages via :meth:`messages`."""

    path: Path
    profile: str
    channels: dict                      # topic -> {"type", "encoding", "qos", "count"}
    metadata: dict                      # tet_adaptive_ros metadata record ({} for stock bags)
    attachments: dict = field(default_factory=dict)   # name -> bytes
    message_count: int = 0
    start_ns: int = 0
    end_ns: int = 0
    complete: bool = True               # False: read up to the last complete chunk

    @property
    def is_session(self):
        """Return True for recordings this package wrote (node or headless)."""
        return bool(self.metadata)

    @property
    def settings(self):
        """Return the effective ``simulation:`` dict recorded (``{}`` for stock bags)."""
        return json.loads(self.metadata.get("settings", "{}") or "{}")

    @property
    def frame_rate(self):
        """Frames per simulated second recorded, or None."""
        v = self.metadata.get("frame_rate")
        return float(v) if v else None

    @property
    def tree_bytes(self):
        """Return the attached tree file's bytes, or None."""
        return self.attachments.get(TREE_ATTACHMENT)

    def topic(self, suffix):
        """Return the recorded topic whose name is ``suffix`` or ends with ``/suffix``, or None."""
        for name in self.channels:
            if name == suffix or name.endswith("/" + suffix.lstrip("/")):
                return name
        return None

    def node_topic(self, spec):
        """Return the recorded name of the node's topic ``spec`` (a ``topics.TopicSpec``), or None.

        The name ``spec`` resolves to for the node the recording names (its metadata's
        ``node_name`` and ``namespace``; for a stock bag the default node at the root), or, for a
        private topic, that node's name in another namespace (``/ns/tet_adaptive_sim/wrench``).
        A channel of another type is not it; unlike :meth:`topic`, another node's topic of the
        same last name (a force-torque sensor's ``/ft_sensor/wrench``) never is.
        """
        node = self.metadata.get("node_name", _topics.NODE_NAME)
        exact = spec.resolved(node, self.metadata.get("namespace", "/"))

        def fits(name):
            kind = self.channels[name].get("type", "")
            return not kind or kind == spec.type

        if exact in self.channels and fits(exact):
            return exact
        if spec.name.startswith("~/"):
            tail = f"/{node}/{spec.name[2:]}"
            for name in sorted(self.channels):
                if name.endswith(tail) and fits(name):
                    return name
        return None

    def messages(self, topics=None):
        """Iterate :class:`RecordedMessage` in log-time order (file order for a cut-short one).

        Only those of ``topics`` (resolved names) when given.
        """
        wanted = None if topics is None else set(topics)
        if self.complete:
            with open(self.path, "rb") as fh:
                reader = make_reader(fh)
                try:
                    for schema, channel, msg in reader.iter_messages(topics=None if wanted is None else list(wanted),
                                                                     log_time_order=True):
                        yield RecordedMessage(channel.topic, schema.name if schema else "", msg.log_time,
                                              msg.publish_time, msg.data)
                except Exception as exc:  # noqa: BLE001 (struct, zstd and mcap errors of a damaged file)
                    raise RecordingError(f"{self.path}: damaged recording ({_cause(exc)}); "
                                         f"try tet-adaptive recover") from None
            return
        for rec, schemas, channels in _scan(self.path):
            if isinstance(rec, Message):
                ch = channels.get(rec.channel_id)
                if ch is None or (wanted is not None and ch.topic not in wanted):
                    continue
                sc = schemas.get(ch.schema_id)
                yield RecordedMessage(ch.topic, sc.name if sc else "", rec.log_time, rec.publish_time, rec.data)


def _scan(path, end=None):
    """Yield ``(record, schemas, channels)`` in file order up to the first incomplete record.

    ``end`` (a dict), when given, says how the scan ended: ``end["whole"]`` is True once the
    footer and the MCAP magic after it were read (the file is cut nowhere), else False with
    ``end["error"]`` what stopped it. A footer alone is not the end: the magic after it may be cut.
    """
    end = {} if end is None else end
    end.update(whole=False, error=None)
    schemas, channels = {}, {}
    with open(path, "rb") as fh:
        reader = StreamReader(fh, skip_magic=False, emit_chunks=False)
        try:
            for rec in reader.records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                yield rec, schemas, channels
        except Exception as exc:  # noqa: BLE001 (mcap, EOF, struct and zstd errors inside a damaged tail)
            end["error"] = exc
            return
        end["whole"] = True   # the reader stops only after the footer's trailing magic


def _cause(exc):
    """Say in words what stopped reading a damaged file (some of mcap's errors have no text: EndOfFile)."""
    text = exc_text(exc)
    if text:
        return text
    if isinstance(exc, (EndOfFile, EOFError)):
        return "the file ends inside a record"
    return type(exc).__name__


def _check_magic(path):
    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"{path}: no such recording")
    with open(path, "rb") as fh:
        head = fh.read(len(MCAP_MAGIC))
    if head != MCAP_MAGIC:
        raise RecordingError(f"{path}: not an MCAP file (it does not start with the MCAP magic)")
    return path


def open_recording(path, allow_incomplete=False):
    """Open and check a recording; returns a :class:`Recording`.

    A file cut short raises RecordingError (saying how many messages ``recover`` keeps) unless
    ``allow_incomplete``: then it reads up to its last complete chunk (``complete`` False).
    """
    path = _check_magic(path)
    try:
        header, summary, meta, attachments = _read_indexed(path)
    except Exception as exc:  # noqa: BLE001 (mcap raises struct, zstd and its own errors on damaged files)
        return _open_incomplete(path, allow_incomplete, exc)
    _check_profile(path, header.profile)
    stats = summary.statistics
    channels = {}
    for cid, ch in summary.channels.items():
        sc = summary.schemas.get(ch.schema_id)
        channels[ch.topic] = {"type": sc.name if sc else "", "encoding": ch.message_encoding,
                              "schema_encoding": sc.encoding if sc else "",
                              "qos": ch.metadata.get("offered_qos_profiles", ""),
                              "count": stats.channel_message_counts.get(cid, 0) if stats else 0}
    return Recording(path=path, profile=header.profile, channels=channels, metadata=meta,
                     attachments=attachments, message_count=stats.message_count if stats else 0,
                     start_ns=stats.message_start_time if stats else 0,
                     end_ns=stats.message_end_time if stats else 0)


def _read_indexed(path):
    """Read a whole file's header, summary, metadata and attachments through its summary section.

    Returns ``(header, summary, tet_adaptive_ros metadata dict, attachments by name)``; raises
    mcap's (or struct's, zstd's) error where the file is not whole: this is what makes a
    recording complete, for :func:`open_recording` and :func:`recover` alike.
    """
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        header = reader.get_header()
        summary = reader.get_summary()
        if summary is None:
            raise McapError("no summary section")
        meta = {}
        for m in reader.iter_metadata():
            if m.name == META_NAME:
                meta = dict(m.metadata)
        attachments = {a.name: bytes(a.data) for a in reader.iter_attachments()}
    return header, summary, meta, attachments


def _check_profile(path, profile):
    if profile != "ros2":
        raise RecordingError(f"{path}: an MCAP of profile {profile or '(none)'!r}, not a ROS 2 recording "
                             f"(profile 'ros2')")


def _open_incomplete(path, allow_incomplete, cause):
    header = None
    meta, attachments, channels = {}, {}, {}
    n, start, end, footer = 0, None, 0, False
    scan = {}
    for rec, schemas, chans in _scan(path, scan):
        if header is None:
            header = rec
            _check_profile(path, getattr(rec, "profile", ""))
        if isinstance(rec, Metadata) and rec.name == META_NAME:
            meta = dict(rec.metadata)
        elif isinstance(rec, Attachment):
            attachments[rec.name] = bytes(rec.data)
        elif isinstance(rec, Message):
            n += 1
            start = rec.log_time if start is None else min(start, rec.log_time)
            end = max(end, rec.log_time)
            ch = chans.get(rec.channel_id)
            if ch is not None:
                info = channels.setdefault(ch.topic, {
                    "type": schemas[ch.schema_id].name if ch.schema_id in schemas else "",
                    "encoding": ch.message_encoding,
                    "schema_encoding": schemas[ch.schema_id].encoding if ch.schema_id in schemas else "",
                    "qos": ch.metadata.get("offered_qos_profiles", ""), "count": 0})
                info["count"] += 1
        elif isinstance(rec, Footer):
            footer = True
    if header is None:
        raise RecordingError(f"{path}: not a readable MCAP file ({_cause(cause)})")
    if scan["whole"]:  # every record there, up to the trailing magic: the summary section is what is wrong
        raise RecordingError(f"{path}: damaged MCAP summary ({_cause(cause)}); run 'tet-adaptive recover {path} "
                             f"FIXED.mcap' to rewrite it")
    if not allow_incomplete:
        # a footer without the magic after it is cut short too (1 to 8 bytes lost): recover rewrites it
        where = "in the MCAP magic after its footer" if footer else "before its MCAP footer"
        raise RecordingError(f"{path}: the recording is cut short ({where}; {n} messages in complete chunks): "
                             f"run 'tet-adaptive recover {path} FIXED.mcap'")
    return Recording(path=path, profile=header.profile, channels=channels, metadata=meta,
                     attachments=attachments, message_count=n, start_ns=start or 0, end_ns=end, complete=False)


def recover(in_path, out_path):
    """Rewrite a recording (typically cut short) whole.

    Every record up to its last complete chunk, then chunk/message indexes, statistics, summary
    and footer. Returns ``(messages kept, complete)`` where ``complete`` says the input already
    was whole: read to its trailing magic, and complete for :func:`open_recording` (so ``report``
    and ``recover`` never disagree on a file).
    """
    in_path = _check_magic(in_path)
    out_path = Path(out_path)
    if same_file(out_path, in_path):  # as the CLI's output check: symlinks and hard links too
        raise RecordingError("recover needs a new output file, not the input itself")
    check_regular_output(out_path, "the recovered recording", RecordingError)  # the rename would replace a device
    # written beside the output and renamed when whole: a failure leaves no half (or empty) output
    result = []
    try:
        write_atomic(out_path, lambda fh: result.extend(_recover_into(fh, in_path, out_path)))
    except OSError as exc:  # a full disk: one line naming the output
        raise RecordingError(f"cannot write {out_path}: {exc.strerror or exc}") from None
    kept, footer = result
    return kept, footer


def _recover_into(fh, in_path, out_path):
    """Write :func:`recover`'s output into the open file ``fh`` (closed on return); ``(kept, complete)``."""
    kept, header, scan = 0, None, {}
    counts, ch_list, start, end = {}, [], None, 0
    with fh:
        w = Writer(fh, compression=CompressionType.ZSTD, index_types=IndexType.ALL)
        schema_ids, channel_ids = {}, {}
        for rec, schemas, channels in _scan(in_path, scan):
            if header is None:
                header = rec
                _check_profile(in_path, getattr(rec, "profile", ""))
                w.start(profile=rec.profile, library=rec.library + " (recovered by tet_adaptive_ros)")
            elif isinstance(rec, Schema) and rec.id not in schema_ids:
                schema_ids[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
            elif isinstance(rec, Channel) and rec.id not in channel_ids:
                channel_ids[rec.id] = w.register_channel(rec.topic, rec.message_encoding,
                                                         schema_ids.get(rec.schema_id, 0), dict(rec.metadata))
                sc = schemas.get(rec.schema_id)
                ch_list.append((rec.topic, sc.name if sc else "", rec.metadata.get("offered_qos_profiles", "")))
            elif isinstance(rec, Message) and rec.channel_id in channel_ids:
                w.add_message(channel_ids[rec.channel_id], rec.log_time, rec.data, rec.publish_time, rec.sequence)
                kept += 1
                topic = channels[rec.channel_id].topic
                counts[topic] = counts.get(topic, 0) + 1
                start = rec.log_time if start is None else min(start, rec.log_time)
                end = max(end, rec.log_time)
            elif isinstance(rec, Attachment):
                w.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data)
            elif isinstance(rec, Metadata) and rec.name != "rosbag2":
                w.add_metadata(rec.name, dict(rec.metadata))
        if header is None:
            raise RecordingError(f"{in_path}: not a readable MCAP file"
                                 + (f" ({_cause(scan['error'])})" if scan["error"] is not None else ""))
        w.add_metadata("rosbag2", rosbag2_metadata(out_path, ch_list, counts, start or 0, end, {}))
        w.finish()
    return kept, scan["whole"] and _is_whole(in_path)


def _is_whole(path):
    """Return True when :func:`open_recording` reads ``path`` as complete (its summary section reads)."""
    try:
        _read_indexed(path)
    except Exception:  # noqa: BLE001 (any error of a damaged summary: not whole)
        return False
    return True
