"""Reading user files safely: regular files only, bounded sizes, and YAML with bounds.

- :func:`open_regular` opens a path only if it is a regular file (never blocks on a FIFO, never
  reads a device or a directory);
- :func:`read_yaml` parses YAML with PyYAML's safe loader plus: ``1e6`` read as a float (YAML
  1.2), duplicate keys refused, nesting depth and alias expansion bounded (an alias bomb or a
  recursive alias is an error, not a hang), and every problem reported on one line.
"""

import errno
import json
import math
import os
import re
import stat
import sys
from contextlib import contextmanager
from pathlib import Path

import yaml

from ..errors import InputError, exc_text

#: largest scene / stiffness YAML file read, bytes
MAX_YAML_BYTES = 4 << 20
#: deepest nesting of YAML collections (after alias expansion)
MAX_YAML_DEPTH = 32
#: most YAML nodes after alias expansion (a scene has a few hundred)
MAX_YAML_NODES = 200_000

_KINDS = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISCHR, "a character device"),
          (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))


def open_regular(path, what="file", error=InputError):
    """Open ``path`` for binary reading if it is a regular file; raises ``error`` (one line) if not.

    The open itself is non-blocking, so a FIFO is refused instead of waiting for a writer.
    """
    path = os.fspath(path)
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise error(f"{path}: no such {what}") from None
    except IsADirectoryError:
        raise error(f"{path}: is a directory, not a {what}") from None
    except OSError as exc:
        raise error(f"{path}: cannot open the {what}: {exc.strerror or exc}") from None
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            kind = next((name for test, name in _KINDS if test(mode)), "not a regular file")
            raise error(f"{path}: is {kind}, not a regular {what}")
        if hasattr(os, "set_blocking"):
            os.set_blocking(fd, True)
    except BaseException:
        os.close(fd)
        raise
    # past this point the file object owns fd: closing fd again on an interrupt (Ctrl-C landing
    # inside fdopen) raised EBADF and hid the KeyboardInterrupt
    return os.fdopen(fd, "rb")


def same_file(a, b):
    """Return True when paths ``a`` and ``b`` name one file.

    Compared resolved (symlinks followed, relative paths made absolute), and with
    :func:`os.path.samefile` when both exist (hard links, bind mounts).
    """
    pa, pb = Path(a).expanduser(), Path(b).expanduser()
    try:
        if pa.resolve() == pb.resolve():
            return True
    except (OSError, RuntimeError):  # a symlink loop: the samefile test below still applies
        pass
    try:
        return os.path.samefile(pa, pb)
    except (OSError, ValueError):
        return False


def is_stream(path):
    """Return True if ``path`` is an existing FIFO or character device (``/dev/stdout``, ``/dev/null``, a pipe).

    Such an output is written straight into (:func:`write_atomic`), not replaced by a file. So
    are the process's own streams by name (``/dev/stdout``, ``/dev/fd/1``), whatever they are
    open on: a shell redirection to a file is written through, not replaced beside it.
    """
    text = os.fspath(path)
    if text in ("/dev/stdout", "/dev/stderr") or text.startswith(("/dev/fd/", "/proc/self/fd/")):
        return True
    try:
        mode = os.stat(Path(path).expanduser()).st_mode  # a symlink counts as what it points to
    except (OSError, ValueError):
        return False
    return stat.S_ISFIFO(mode) or stat.S_ISCHR(mode)


def check_regular_output(path, label, error=InputError, streams=False):
    """Refuse an output ``path`` that exists and is not a regular file (a folder, FIFO, device, socket).

    A file output is written beside itself and renamed over it: that would replace a device node
    (``/dev/null`` as root) with a file. With ``streams`` a FIFO or character device is taken
    (:func:`write_atomic` writes into it; a FIFO waits for its reader, as a shell redirection
    does); without, as for an MCAP recording, which is written at offsets it seeks back to
    (its summary and index), it is refused. ``label`` names the output in the one-line ``error``
    (``"the tree file"``, ``"--out"``).
    """
    try:
        mode = os.stat(Path(path).expanduser()).st_mode  # a symlink counts as what it points to
    except (OSError, ValueError):  # absent (the usual case), or unreadable: the write says why
        return
    if streams and is_stream(path):
        return
    if not stat.S_ISREG(mode):
        kind = next((name for test, name in _KINDS if test(mode)), "not a regular file")
        raise error(f"cannot write {label} {path}: it is {kind}"
                    + ("" if stat.S_ISDIR(mode) else ", not a regular file"))


def check_output_file(path, what="output file", error=InputError, streams=False):
    """Refuse, before any work, an output ``path`` that cannot be written; returns it as a ``Path``.

    Its folder must exist and be writable, and the path must not be a folder, a block device or
    a socket, nor a FIFO or character device unless ``streams`` (:func:`check_regular_output`;
    one-line ``error`` otherwise), so that a long run does not end in a traceback with nothing
    saved, and a device node is never replaced by a file.
    """
    out = Path(path).expanduser()
    folder = out.parent if str(out.parent) else Path(".")
    check_regular_output(out, f"the {what}", error, streams=streams)
    if not folder.is_dir():
        raise error(f"cannot write the {what} {path}: the folder {folder} does not exist")
    if not os.access(folder, os.W_OK | os.X_OK) or (out.exists() and not os.access(out, os.W_OK)):
        raise error(f"cannot write the {what} {path}: permission denied")
    return out


@contextmanager
def naming(path):
    """Name ``path`` in an OSError raised inside the block that names no file (a write to an open file).

    The CLI's one error handler (``cli.main``) then says which output failed, on one line
    (``cannot write PATH: No space left on device``), without each writer catching it.
    """
    try:
        yield
    except OSError as exc:
        if exc.filename is not None or exc.errno is None:
            raise
        raise OSError(exc.errno, exc.strerror or str(exc), os.fspath(path)) from None


def _umask():
    """Return the process's umask without setting it (``os.umask`` sets it: a race with other threads)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)  # no /proc (not Linux, or older than 4.7): read it by setting it back at once
    os.umask(mask)
    return mask


def write_atomic(path, write, mode="wb"):
    """Write ``path`` through ``write(fh)`` into a temporary file beside it, renamed over ``path`` when whole.

    The temporary file is ``.NAME.XXXXXXXX.part``, a name of its own (two writers of one path,
    such as two nodes caching the same body, never share it), with the mode a plain ``open``
    would give (0666 less the umask). A failure (a full disk, a file size limit, Ctrl-C) removes
    it and keeps what was at ``path``: no half-written output is left looking valid. An existing
    ``path`` that is a FIFO or a character device (``/dev/stdout``, ``/dev/null``) is written
    straight into, as a stream; any other that is not a regular file is refused (the rename would
    replace it). OSErrors name ``path``. Returns the number of bytes written.
    """
    import tempfile

    path = Path(path).expanduser()
    check_regular_output(path, "the output", streams=True)
    if is_stream(path):
        sys.stdout.flush()   # a redirected /dev/stdout goes on after what was printed, not over it
        sys.stderr.flush()
        with naming(path):
            with open(path, mode.replace("w", "a")) as fh:
                counted = _Stream(fh)
                write(counted)
        return counted.written
    tmp = None
    try:
        with naming(path):
            fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".part")
            try:
                os.fchmod(fd, 0o666 & ~_umask())   # mkstemp makes it 0600
            except BaseException:
                os.close(fd)
                raise
            with os.fdopen(fd, mode) as fh:
                write(fh)
            written = os.stat(tmp).st_size   # the writer may have closed fh itself (mcap's does)
            os.replace(tmp, path)
    except BaseException:
        if tmp is not None:
            try:
                os.unlink(tmp)
            except OSError:  # already renamed
                pass
        raise
    return written


class _Stream:
    """A write-only file object over ``fh`` that counts what goes through and cannot seek.

    A FIFO cannot seek and ``/dev/null`` pretends to: either way the writer (zipfile) then
    streams, and the count is the bytes the stream got.
    """

    def __init__(self, fh):
        self._fh = fh
        self.written = 0

    def write(self, data):
        """Write ``data`` and count it."""
        n = self._fh.write(data)
        self.written += len(data) if n is None else n
        return n

    def seekable(self):
        """Return False: a stream goes forward only."""
        return False

    def tell(self):
        """Raise OSError (ESPIPE), as a pipe does."""
        raise OSError(errno.ESPIPE, "Illegal seek")

    seek = tell

    def __getattr__(self, name):
        return getattr(self._fh, name)


def _strict(obj):
    """Return ``obj`` with every NaN or infinite float as None and numpy scalars and arrays as Python's."""
    if isinstance(obj, dict):
        return {k: _strict(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_strict(v) for v in obj]
    if hasattr(obj, "tolist") and not isinstance(obj, (str, bytes)):  # numpy arrays and scalars
        return _strict(obj.tolist())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def json_text(data, indent=1, default=None, sort_keys=False):
    """Return ``data`` as JSON that strict parsers accept: NaN and infinities written as null.

    Python's ``json`` writes ``NaN``/``Infinity`` by default, which JSON does not have (a guard
    event can leave a frame's max strain NaN); every JSON the CLI writes goes through here.
    """
    return json.dumps(_strict(data), indent=indent, default=default, sort_keys=sort_keys, allow_nan=False)


def check_output_dir(path, what="output folder", error=InputError):
    """Refuse, before any work, an output folder ``path`` that cannot be made or written; returns a ``Path``.

    It must be a folder or not exist yet, and its nearest existing parent must be a writable
    folder (one-line ``error`` otherwise); it is not created here.
    """
    out = Path(path).expanduser()
    if out.exists() and not out.is_dir():
        raise error(f"cannot write the {what} {path}: it exists and is not a folder")
    parent = out
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise error(f"cannot write the {what} {path}: {parent} is not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise error(f"cannot write the {what} {path}: permission denied")
    return out


def read_limited(path, max_bytes, what="file", error=InputError):
    """Read a regular file of at most ``max_bytes`` (bytes); ``error`` (one line) otherwise."""
    with open_regular(path, what, error) as fh:
        size = os.fstat(fh.fileno()).st_size
        if size > max_bytes:
            raise error(f"{path}: the {what} is {size} bytes; the limit is {max_bytes}")
        try:
            data = fh.read(max_bytes + 1)
        except OSError as exc:
            raise error(f"{path}: cannot read the {what}: {exc.strerror or exc}") from None
    if len(data) > max_bytes:
        raise error(f"{path}: the {what} is over {max_bytes} bytes")
    return data


class _Refused(Exception):
    """A YAML document outside the bounds (depth, expansion, duplicate keys)."""


def _line(node_or_mark):
    mark = getattr(node_or_mark, "start_mark", node_or_mark)
    return f"line {mark.line + 1}" if mark is not None else "?"


class BoundedLoader(yaml.SafeLoader):
    """PyYAML's SafeLoader with YAML-1.2 floats, duplicate keys refused and bounded expansion."""

    max_depth = MAX_YAML_DEPTH
    max_nodes = MAX_YAML_NODES

    def compose_node(self, parent, index):
        depth = getattr(self, "_depth", 0)
        if depth >= self.max_depth:
            raise _Refused(f"{_line(self.peek_event())}: nested deeper than {self.max_depth} levels")
        self._depth = depth + 1
        try:
            return super().compose_node(parent, index)
        finally:
            self._depth = depth

    def compose_mapping_node(self, anchor):
        node = super().compose_mapping_node(anchor)
        seen = {}
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue
            if not isinstance(key_node, yaml.ScalarNode):
                raise _Refused(f"{_line(key_node)}: a mapping key must be a plain word or number")
            key = self.construct_object(key_node)
            try:
                first = seen.get(key)
            except TypeError:  # an unhashable key
                raise _Refused(f"{_line(key_node)}: a mapping key must be a plain word or number") from None
            if first is not None:
                raise _Refused(f"{_line(key_node)}: duplicate key {key!r} (first on {first})")
            seen[key] = _line(key_node)
        return node

    def get_single_data(self):
        node = self.get_single_node()
        if node is None:
            return None
        _check_expansion(node, self.max_nodes, self.max_depth)
        return self.construct_document(node)


BoundedLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
                   |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
                   |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
                   |[-+]?\.(?:inf|Inf|INF)
                   |\.(?:nan|NaN|NAN))$""", re.X),
    list("-+0123456789."))


def _children(node):
    if isinstance(node, yaml.SequenceNode):
        return node.value
    if isinstance(node, yaml.MappingNode):
        return [n for pair in node.value for n in pair]
    return ()


def _check_expansion(root, max_nodes, max_depth):
    """Refuse a node graph whose expansion (aliases followed) is too big, too deep or cyclic.

    Sizes and depths are memoised per node, so shared (aliased) nodes cost once: linear time
    in the document, whatever it expands to.
    """
    size, depth = {}, {}
    on_stack = set()
    stack = [(root, False)]
    while stack:
        node, done = stack.pop()
        key = id(node)
        if done:
            kids = _children(node)
            size[key] = 1 + sum(size[id(k)] for k in kids)
            depth[key] = 1 + max((depth[id(k)] for k in kids), default=0)
            on_stack.discard(key)
            if size[key] > max_nodes:
                raise _Refused(f"{_line(node)}: the document expands (aliases followed) to more than "
                               f"{max_nodes} nodes")
            if depth[key] > max_depth + 1:
                raise _Refused(f"{_line(node)}: nested deeper than {max_depth} levels (aliases followed)")
            continue
        if key in size:
            continue
        if key in on_stack:
            raise _Refused(f"{_line(node)}: a recursive alias (a node that contains itself)")
        on_stack.add(key)
        stack.append((node, True))
        for kid in _children(node):
            if id(kid) in on_stack:
                raise _Refused(f"{_line(kid)}: a recursive alias (a node that contains itself)")
            if id(kid) not in size:
                stack.append((kid, False))


def read_yaml(text, where="YAML"):
    """Parse YAML text safely (see the module docstring); InputError naming ``where`` and the line."""
    loader = None
    try:
        loader = BoundedLoader(text)  # the reader checks the characters here already
        return loader.get_single_data()
    except yaml.reader.ReaderError as exc:
        raise InputError(f"{where}: not valid YAML: character {exc.position + 1}: unacceptable character "
                         f"#x{exc.character:04x} ({exc.reason})" if isinstance(exc.character, int) else
                         f"{where}: not valid YAML: {exc.reason}") from None
    except _Refused as exc:
        raise InputError(f"{where}: refused: {exc}") from None
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        at = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
        problem = " ".join(str(exc.problem or exc.context or "syntax error").split())
        raise InputError(f"{where}: not valid YAML: {at}{problem}") from None
    except yaml.YAMLError as exc:
        raise InputError(f"{where}: not valid YAML: {exc_text(exc)}") from None
    except RecursionError:
        raise InputError(f"{where}: refused: nested too deeply") from None
    except Exception as exc:  # noqa: BLE001 - PyYAML's tag constructors fail in many ways (!!float body,
        # !!timestamp body: ValueError, AttributeError ...); every one of them means "not valid YAML"
        raise InputError(f"{where}: not valid YAML: a value cannot be read "
                         f"({exc_text(exc, 200) or type(exc).__name__})") from None
    finally:
        if loader is not None:
            loader.dispose()


def load_yaml_file(path, what="YAML file", max_bytes=MAX_YAML_BYTES):
    """Read and parse a YAML file (regular file, at most ``max_bytes``); InputError on any problem."""
    raw = read_limited(path, max_bytes, what)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: the {what} is not UTF-8 text (byte {exc.start})") from None
    return read_yaml(text, where=str(path))
