"""SessionRecorder: MCAP recordings (ros2 profile) written on a thread of their own.

Layout of a recording (what rosbag2's MCAP storage writes, plus what replay needs):

- header profile ``ros2``; one schema per type, named ``pkg/msg/Type``, encoding ``ros2msg``,
  data = the full definition text (:func:`tet_adaptive_ros.msgs.schema_text`); channels with
  message encoding ``cdr`` and ``offered_qos_profiles`` metadata (rosbag2's YAML);
- zstd chunks, finished at least every ``chunk_interval_s`` of wall time (and at
  ``chunk_size`` bytes), each followed by its message indexes; chunk indexes, statistics and
  summary offsets at the end;
- a ``rosbag2`` metadata record (``serialized_metadata``, as rosbag2 writes it) at the start
  and an updated one at close;
- a ``tet_adaptive_ros`` metadata record at the start: format version, package version, the
  effective ``simulation:`` settings (JSON), the tree's content hash, the node name and
  frame rate, whether the run was deterministic (headless) and any extra keys;
- the tree file as attachment ``tree.npz`` (unless ``record_tree=False``: then only its hash).

Metadata and attachment go out at the start, outside chunks, so a file cut short (SIGKILL,
power loss) keeps them and every complete chunk; ``tet-adaptive recover`` makes it whole.

Times: ``log_time`` and ``publish_time`` are integer ns. Session recordings use simulated
time for both (the stamps of the outputs, the frame boundary a command acted at), so a
headless and a node recording are interchangeable and ``ros2 bag play`` paces them in
simulated time.
"""

from __future__ import annotations

import json
import os
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import yaml
from mcap.writer import CompressionType, IndexType, Writer

from .. import __version__
from ..errors import RecordingError, RecordingExistsError
from ..schema.files import check_regular_output
from ..msgs import schema_data
from ..msgs.schema import type_hash
from ..topics import NODE_NAME, RECORDED, TopicSpec, offered_qos_profiles_yaml

FORMAT_VERSION = "1"
META_NAME = "tet_adaptive_ros"
TREE_ATTACHMENT = "tree.npz"
TREE_MEDIA_TYPE = "application/x-tet-adaptive-tree+npz"
ROS_DISTRO = "jazzy"
_STOP = object()
_FLUSH = object()
_ATTACH = "attach"


@dataclass
class RecorderStats:
    """What a recorder wrote: messages per topic, dropped messages, bytes, chunks, error."""

    path: str
    messages: dict = field(default_factory=dict)   # topic -> count written
    dropped: int = 0                               # messages refused because the queue was full
    bytes: int = 0
    chunks: int = 0
    write_seconds: float = 0.0                     # writer-thread time spent encoding/writing
    error: str | None = None

    @property
    def message_count(self):
        """Messages written in all."""
        return sum(self.messages.values())


def rosbag2_metadata(path, channels, counts, start_ns, end_ns, custom_data):
    """Return the ``rosbag2`` metadata record's map: ``ROS_DISTRO`` and :func:`rosbag2_metadata_yaml`'s text.

    rosbag2's MCAP storage reads ``ROS_DISTRO`` from the first ``rosbag2`` record (an ERROR in
    ``ros2 bag info`` without it) and the counts and times from the file's statistics.
    """
    return {"ROS_DISTRO": ROS_DISTRO,
            "serialized_metadata": rosbag2_metadata_yaml(path, channels, counts, start_ns, end_ns, custom_data)}


def rosbag2_metadata_yaml(path, channels, counts, start_ns, end_ns, custom_data):
    """rosbag2's ``serialized_metadata`` (BagMetadata, version 9) for the ``rosbag2`` record.

    ``channels``: list of ``(topic, type, offered_qos_yaml)``; ``counts``: topic -> messages.
    """
    def qos_list(text):
        return yaml.safe_load(text) if text and text != "[]" else []

    total = sum(counts.values())
    start = start_ns if total else 9223372036854775807
    duration = (end_ns - start_ns) if total else 0
    name = Path(path).name
    meta = {
        "version": 9, "storage_identifier": "mcap",
        "duration": {"nanoseconds": int(duration)},
        "starting_time": {"nanoseconds_since_epoch": int(start)},
        "message_count": int(total),
        "topics_with_message_count": [
            {"topic_metadata": {"name": topic, "type": type_, "serialization_format": "cdr",
                                "offered_qos_profiles": qos_list(qos), "type_description_hash": type_hash(type_)},
             "message_count": int(counts.get(topic, 0))}
            for topic, type_, qos in channels],
        "compression_format": "", "compression_mode": "",
        "relative_file_paths": [name],
        "files": [{"path": name, "starting_time": {"nanoseconds_since_epoch": int(start)},
                   "duration": {"nanoseconds": int(duration)}, "message_count": int(total)}],
        "custom_data": {str(k): str(v) for k, v in (custom_data or {}).items()},
        "ros_distro": ROS_DISTRO,
    }
    return yaml.safe_dump(meta, sort_keys=False, default_flow_style=False)


def recording_exists(path, path_name="path", overwrite_name="overwrite=True"):
    """Return the one line refusing to replace the existing recording ``path``.

    It names how to go on: another ``path_name``, or allowing the replacement (``overwrite_name``);
    the defaults are :class:`SessionRecorder`'s own arguments, a caller passes the names of its options.
    """
    return f"the recording {path} exists: choose another {path_name}, or allow replacing it ({overwrite_name})"


class SessionRecorder:
    """Records one session (node or headless) into an MCAP file, off the caller's thread.

    Constructor arguments:

    - ``path``: the .mcap file to write. An unwritable path raises
      :class:`~tet_adaptive_ros.errors.RecordingError` here, before anything runs.
    - ``overwrite``: True replaces a file at ``path``; False refuses one (RecordingExistsError), as
      ``ros2 bag record`` refuses an existing output, and creates the file exclusively, so two
      processes given one path cannot write into each other's recording.
    - ``tree``: the tree file's path or its bytes (attached as ``tree.npz``), or None.
    - ``settings``: the effective ``simulation:`` dict the Simulator was made from (JSON-able).
    - ``tree_hash``: the tree's content hash (``TetTree.content_hash``); recorded always.
    - ``record_tree``: False records only the hash (replay then needs ``--tree``).
    - ``node_name``, ``namespace``: resolve the private ``~/`` topic names (default
      ``tet_adaptive_sim`` in ``/``), so channels are named as the node's topics are.
    - ``frame_rate``: frames per simulated second; ``source``: ``headless`` or ``node``;
      ``deterministic``: True when replay must reproduce the outputs bitwise (headless runs).
    - ``metadata``: extra string keys for the ``tet_adaptive_ros`` metadata record.
    - ``topics``: the :class:`~tet_adaptive_ros.topics.TopicSpec` channels to create (default
      :data:`~tet_adaptive_ros.topics.RECORDED`).
    - ``queue_size``: messages the queue holds; ``block_when_full``: True makes :meth:`write`
      wait for room (headless runs, where losing an output would break ``replay --check``),
      False drops the message and counts it (the node: never stall the simulation).
    - ``chunk_interval_s`` (wall), ``chunk_size`` (bytes): a chunk ends at whichever comes first.
    - ``fsync``: fsync the file after each chunk (survives power loss, not only SIGKILL).
    - ``on_error(exc)``: called once, on the writer thread, when writing fails (disk full...);
      recording then stops (later :meth:`write` calls return False), the caller goes on.

    Use: ``write(topic, log_time_ns, data)`` from any thread (``topic`` a TopicSpec, its key
    such as ``"mesh"``, or a resolved name; ``data`` CDR bytes from :mod:`tet_adaptive_ros.msgs`),
    then :meth:`close` (idempotent; returns :class:`RecorderStats`). Also a context manager.
    """

    def __init__(self, path, tree=None, settings=None, *, tree_hash="", record_tree=True,
                 node_name=NODE_NAME, namespace="/", frame_rate=60.0, source="headless",
                 deterministic=True, metadata=None, topics=RECORDED, queue_size=2048,
                 block_when_full=False, chunk_interval_s=1.0, chunk_size=4 * 1024 * 1024,
                 fsync=True, on_error=None, overwrite=True):
        self.path = Path(path)
        self.stats = RecorderStats(path=str(self.path))
        self._on_error = on_error
        self._block = bool(block_when_full)
        self._chunk_interval = float(chunk_interval_s)
        self._fsync = bool(fsync)
        self._closed = False
        self._failed = threading.Event()
        self._lock = threading.Lock()
        tree_bytes = None
        if tree is not None and record_tree:
            if isinstance(tree, (bytes, bytearray, memoryview)):
                tree_bytes = bytes(tree)
            else:
                try:
                    tree_bytes = Path(tree).read_bytes()
                except OSError as exc:
                    raise RecordingError(f"cannot read the tree file to attach: {exc}") from None
        check_regular_output(self.path, "the recording", RecordingError)  # a FIFO would block, a device be lost
        try:
            if self.path.parent and not self.path.parent.exists():
                raise FileNotFoundError(f"no such directory: {self.path.parent}")
            self._fh = open(self.path, "wb" if overwrite else "xb")
        except FileExistsError:
            raise RecordingExistsError(recording_exists(self.path), self.path) from None
        except OSError as exc:
            raise RecordingError(f"cannot write the recording {self.path}: "
                                 f"{exc.strerror or exc}") from None
        self._writer = Writer(self._fh, chunk_size=int(chunk_size), compression=CompressionType.ZSTD,
                              index_types=IndexType.ALL, use_chunking=True, use_statistics=True,
                              use_summary_offsets=True, enable_crcs=True)
        self._channels = {}       # resolved name -> channel id
        self._by_key = {}         # key -> resolved name
        self._channel_list = []   # (topic, type, qos yaml)
        self._start_ns = None
        self._end_ns = 0
        self._meta = {
            "format_version": FORMAT_VERSION, "package_version": __version__,
            "source": str(source), "deterministic": "true" if deterministic else "false",
            "node_name": str(node_name), "namespace": str(namespace),
            "frame_rate": repr(float(frame_rate)),
            "settings": json.dumps(settings or {}, sort_keys=True, default=_json_default),
            "tree_content_hash": str(tree_hash or ""),
            "tree_attached": "true" if tree_bytes is not None else "false",
            "created_unix_ns": str(time.time_ns()),
        }
        self._meta.update({str(k): str(v) for k, v in (metadata or {}).items()})
        try:
            self._writer.start(profile="ros2", library=f"tet_adaptive_ros {__version__} (python mcap)")
            schemas = {}
            for spec in topics:
                name = spec.resolved(node_name, namespace)
                if spec.type not in schemas:
                    schemas[spec.type] = self._writer.register_schema(spec.type, "ros2msg", schema_data(spec.type))
                qos = offered_qos_profiles_yaml([spec.offered_qos])
                self._channels[name] = self._writer.register_channel(
                    name, "cdr", schemas[spec.type], {"offered_qos_profiles": qos,
                                                      "topic_type_hash": type_hash(spec.type)})
                self._by_key[spec.key] = name
                self._channel_list.append((name, spec.type, qos))
            self._writer.add_metadata(META_NAME, self._meta)
            self._writer.add_metadata("rosbag2", rosbag2_metadata(self.path, self._channel_list, {}, 0, 0,
                                                                  self._custom_data()))
            if tree_bytes is not None:
                self._writer.add_attachment(0, 0, TREE_ATTACHMENT, TREE_MEDIA_TYPE, tree_bytes)
            self._writer.flush()
            self._fh.flush()
        except OSError as exc:
            self._fh.close()
            raise RecordingError(f"cannot write the recording {self.path}: {exc.strerror or exc}") from None
        self._queue = queue.Queue(maxsize=int(queue_size))
        self._thread = threading.Thread(target=self._run, name="mcap-recorder", daemon=True)
        self._thread.start()

    # ---------------------------------------------------------------- caller side
    @property
    def ok(self):
        """Return False once writing has failed (see :attr:`RecorderStats.error`)."""
        return not self._failed.is_set()

    def channel_name(self, topic):
        """Return the resolved channel name of a TopicSpec, a key (``"mesh"``) or a name."""
        if isinstance(topic, TopicSpec):
            topic = topic.key
        name = self._by_key.get(topic, topic)
        if name not in self._channels:
            raise KeyError(f"the recording has no channel {topic!r}; channels: {sorted(self._channels)}")
        return name

    def write(self, topic, log_time_ns, data, publish_time_ns=None):
        """Queue one message (CDR bytes) for ``topic`` at ``log_time_ns``.

        Returns True when queued, False when dropped (queue full and not blocking) or when
        recording stopped.
        """
        if self._closed or self._failed.is_set():
            return False
        item = (self._channels[self.channel_name(topic)], int(log_time_ns),
                int(log_time_ns if publish_time_ns is None else publish_time_ns), data)
        try:
            if self._block:
                while not self._failed.is_set():
                    try:
                        self._queue.put(item, timeout=0.5)
                        return True
                    except queue.Full:
                        continue
                return False
            self._queue.put_nowait(item)
            return True
        except queue.Full:
            with self._lock:
                self.stats.dropped += 1
            return False

    def write_deferred(self, topic, log_time_ns, encode, args=()):
        """Queue like :meth:`write`, with the bytes made on the writer thread by ``encode(*args)``.

        Keeps the encoding off the caller's thread; ``args`` must not change afterwards.
        """
        return self.write(topic, log_time_ns, _Deferred(encode, args))

    def attach(self, name, data, media_type="application/octet-stream", log_time_ns=0):
        """Queue an attachment (written between chunks, by the writer thread)."""
        if not self._closed and not self._failed.is_set():
            self._queue.put((_ATTACH, name, media_type, int(log_time_ns), bytes(data)))

    def flush(self):
        """Ask the writer to end the current chunk now (returns at once)."""
        if not self._closed and not self._failed.is_set():
            self._queue.put(_FLUSH)

    def close(self):
        """Write what is queued, the summary and the footer; close the file. Idempotent."""
        if self._closed:
            return self.stats
        self._closed = True
        self._queue.put(_STOP)
        self._thread.join()
        return self.stats

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ---------------------------------------------------------------- writer thread
    def _custom_data(self):
        return {"tet_adaptive_ros.package_version": __version__,
                "tet_adaptive_ros.tree_content_hash": self._meta["tree_content_hash"]}

    def _end_chunk(self):
        self._writer.flush()
        self._fh.flush()
        if self._fsync:
            os.fsync(self._fh.fileno())
        self.stats.chunks += 1

    def _fail(self, exc):
        self.stats.error = f"{self.path}: {getattr(exc, 'strerror', None) or exc}"
        self._failed.set()
        while True:  # unblock writers waiting for room
            try:
                self._queue.get_nowait()
            except queue.Empty:
                break
        if self._on_error is not None:
            try:
                self._on_error(RecordingError(f"recording stopped: {self.stats.error}"))
            except Exception:  # noqa: BLE001 (a failing callback must not kill the writer)
                pass

    def _run(self):
        counts = {}
        names = {cid: name for name, cid in self._channels.items()}
        deadline = time.monotonic() + self._chunk_interval
        pending = 0
        stopping = False
        while not stopping:
            timeout = max(deadline - time.monotonic(), 0.0)
            try:
                item = self._queue.get(timeout=timeout)
            except queue.Empty:
                item = None
            if self._failed.is_set():
                if item is _STOP:
                    break
                continue
            t0 = time.perf_counter()
            try:
                if item is _STOP:
                    stopping = True
                elif item is _FLUSH:
                    if pending:
                        self._end_chunk()
                        pending = 0
                    deadline = time.monotonic() + self._chunk_interval
                elif item is not None and item[0] == _ATTACH:
                    _, name, media_type, log_ns, data = item
                    self._writer.add_attachment(0, log_ns, name, media_type, data)
                elif item is not None:
                    cid, log_ns, pub_ns, data = item
                    if isinstance(data, _Deferred):
                        data = data.encode(*data.args)
                    self._writer.add_message(cid, log_ns, data, pub_ns)
                    counts[cid] = counts.get(cid, 0) + 1
                    self._start_ns = log_ns if self._start_ns is None else min(self._start_ns, log_ns)
                    self._end_ns = max(self._end_ns, log_ns)
                    pending += 1
                if time.monotonic() >= deadline:
                    if pending:
                        self._end_chunk()
                        pending = 0
                    deadline = time.monotonic() + self._chunk_interval
            except (OSError, ValueError) as exc:
                self._fail(exc)
            except Exception as exc:  # noqa: BLE001 (a failing deferred encoder stops the recording, not the caller)
                self._fail(exc)
            self.stats.write_seconds += time.perf_counter() - t0
            # hand the GIL back after every item: a simulation thread coming out of a nogil
            # kernel must not wait a whole switch interval (5 ms) for the writer's Python work
            time.sleep(0)
        self.stats.messages = {names[c]: n for c, n in counts.items()}
        try:
            if not self._failed.is_set():
                self._writer.add_metadata("rosbag2", rosbag2_metadata(
                    self.path, self._channel_list, self.stats.messages, self._start_ns or 0, self._end_ns,
                    self._custom_data()))
                if pending:
                    self.stats.chunks += 1
                self._writer.finish()
                self._fh.flush()
                if self._fsync:
                    os.fsync(self._fh.fileno())
        except (OSError, ValueError) as exc:
            self._fail(exc)
        finally:
            try:
                self._fh.close()
            except OSError:
                pass
            try:
                self.stats.bytes = self.path.stat().st_size
            except OSError:
                pass


class _Deferred:
    __slots__ = ("encode", "args")

    def __init__(self, encode, args):
        self.encode, self.args = encode, tuple(args)


def _json_default(obj):
    import numpy as np

    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating, np.integer, np.bool_)):
        return obj.item()
    raise TypeError(f"not JSON-serializable: {type(obj).__name__}")
