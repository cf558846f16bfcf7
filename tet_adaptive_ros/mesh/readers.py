"""Readers for volume (tet) meshes and closed surface meshes.

``read_tet_mesh`` understands Gmsh ``.msh`` (v1; v2 ASCII and binary; v4.0 ASCII; v4.1 ASCII
and binary), legacy VTK ``.vtk`` (ASCII UNSTRUCTURED_GRID, classic and 5.1 cell layout),
VTK XML ``.vtu`` (ascii, inline base64 and appended raw/base64 data, optionally zlib or lzma
compressed) and TetGen ``.node``/``.ele`` pairs. Only linear tets are kept (Gmsh type 4,
VTK type 10; the corner nodes of quadratic tets, Gmsh 11 / VTK 24, are used too); other
elements are ignored. Node ids are remapped to 0..N-1 and unused nodes are dropped.

Every problem with a file is an ``InputError`` naming the file and the section / line.
Parsing is vectorised: text is tokenised once and grouped by line with numpy, so no Python
loop runs per node or per element (only per entity block or section).
"""

from __future__ import annotations

import base64
import io
import lzma
import re
import xml.etree.ElementTree as ET
import zlib
from pathlib import Path

import numpy as np

from ..errors import InputError
from .transform import orient_tets

# Gmsh element type -> number of nodes (needed to step over blocks of binary files).
_GMSH_NODES = {1: 2, 2: 3, 3: 4, 4: 4, 5: 8, 6: 6, 7: 5, 8: 3, 9: 6, 10: 9, 11: 10, 12: 27,
               13: 18, 14: 14, 15: 1, 16: 8, 17: 20, 18: 15, 19: 13, 20: 9, 21: 10, 22: 12,
               23: 15, 24: 15, 25: 21, 26: 4, 27: 5, 28: 6, 29: 20, 30: 35, 31: 56, 92: 64,
               93: 125}
_GMSH_TETS = {4: 4, 11: 10}           # linear and quadratic tets: first 4 nodes are corners
# VTK cell type -> number of points for the fixed-size types.
_VTK_NODES = {1: 1, 3: 2, 5: 3, 8: 4, 9: 4, 10: 4, 11: 8, 12: 8, 13: 6, 14: 5, 15: 10,
              16: 12, 21: 3, 22: 6, 23: 8, 24: 10, 25: 20, 26: 15, 27: 13, 28: 9, 29: 27,
              30: 18, 31: 24, 32: 18, 33: 15, 34: 4}
_VTK_TETS = (10, 24)

_WS = np.zeros(256, dtype=bool)
_WS[[9, 10, 11, 12, 13, 32]] = True


def _err(path, msg):
    return InputError(f"{path}: {msg}")


# --------------------------------------------------------------------------- tokenised text

class _Lines:
    """Whitespace-separated tokens of a text block grouped by non-empty line.

    ``starts[r]`` / ``counts[r]`` locate the tokens of non-empty line ``r`` in the flat
    token list; ``lineno[r]`` is its 1-based line number in the file.
    """

    def __init__(self, data: bytes, where: str, first_line: int):
        self.where = where
        b = np.frombuffer(data, dtype=np.uint8)
        ws = _WS[b]
        tok_start = np.flatnonzero(~ws & np.concatenate(([True], ws[:-1])))
        # The token's first byte is never '\n', so the running count is the lines before it.
        line_of_tok = np.cumsum(b == 10)[tok_start]
        lines, starts, counts = np.unique(line_of_tok, return_index=True, return_counts=True)
        self.starts = starts.astype(np.int64)
        self.counts = counts.astype(np.int64)
        self.lineno = first_line + lines
        self.tokens = data.split()
        self._vals = None

    @property
    def n(self):
        return len(self.starts)

    def line_of_token(self, i):
        return int(self.lineno[np.searchsorted(self.starts, i, side="right") - 1])

    def vals(self):
        """All tokens as float64 (raises InputError at the first non-number)."""
        if self._vals is None:
            try:
                self._vals = (np.array(self.tokens).astype(np.float64) if self.tokens
                              else np.empty(0))
            except ValueError:
                # Slow path only to name the offending token.
                for i, t in enumerate(self.tokens):
                    try:
                        float(t)
                    except ValueError:
                        raise InputError(
                            f"{self.where}, line {self.line_of_token(i)}: not a number: "
                            f"{t.decode('latin-1')!r}") from None
                raise
        return self._vals

    def fail(self, row, msg):
        if row >= self.n:
            return InputError(f"{self.where}: truncated: {msg}")
        return InputError(f"{self.where}, line {int(self.lineno[row])}: {msg}")

    def need(self, stop, what, start=None):
        if stop > self.n:
            if start is None:
                raise InputError(f"{self.where}: truncated: expected {what}, but the section "
                                 f"ends after {self.n} non-empty lines")
            raise InputError(f"{self.where}: truncated: expected {stop - start} {what}, found "
                             f"{max(0, self.n - start)}")

    def row(self, r, count, what, exact=False):
        """Values of line ``r`` (at least / exactly ``count`` tokens)."""
        self.need(r + 1, what)
        c = int(self.counts[r])
        if c < count or (exact and c != count):
            raise self.fail(r, f"expected {count} numbers ({what}), found {c}")
        s = int(self.starts[r])
        return self.vals()[s:s + c]

    def block(self, r0, r1, ncols, what, exact=True):
        """Lines ``r0..r1-1``, first ``ncols`` tokens each: (r1 - r0, ncols) float64."""
        self.need(r1, what, start=r0)
        counts = self.counts[r0:r1]
        bad = (counts != ncols) if exact else (counts < ncols)
        if np.any(bad):
            r = r0 + int(np.flatnonzero(bad)[0])
            raise self.fail(r, f"expected {ncols} numbers per line ({what}), "
                               f"found {int(self.counts[r])}")
        idx = self.starts[r0:r1, None] + np.arange(ncols)
        return self.vals()[idx]


def _ints(values, where):
    values = np.asarray(values)
    if values.size and (not np.all(np.isfinite(values)) or np.any(values != np.round(values))):
        raise InputError(f"{where}: expected integers, found non-integer values")
    return values.astype(np.int64)


def _remap(path, node_ids, coords, elem_nodes, where):
    """Map element node ids to row indices of ``coords`` (ids may be arbitrary)."""
    node_ids = np.asarray(node_ids, dtype=np.int64)
    order = np.argsort(node_ids, kind="stable")
    sorted_ids = node_ids[order]
    dup = np.flatnonzero(sorted_ids[1:] == sorted_ids[:-1])
    if len(dup):
        raise _err(path, f"{where}: node id {int(sorted_ids[dup[0]])} is defined twice")
    elem_nodes = np.asarray(elem_nodes, dtype=np.int64).reshape(-1, 4)
    if len(sorted_ids) == 0:
        pos_c = np.zeros(elem_nodes.shape, np.int64)
        missing = np.ones(elem_nodes.shape, bool)
    else:
        pos_c = np.minimum(np.searchsorted(sorted_ids, elem_nodes), len(sorted_ids) - 1)
        missing = sorted_ids[pos_c] != elem_nodes
    if np.any(missing):
        bad = int(elem_nodes[missing].ravel()[0])
        raise _err(path, f"{where}: {int(missing.any(axis=1).sum())} tets reference undefined "
                         f"nodes (first: node id {bad})")
    return coords, order[pos_c]


def _finish(path, coords, tets):
    """Drop unused vertices, remap, validate and orient."""
    tets = np.asarray(tets, dtype=np.int64).reshape(-1, 4)
    if len(tets) == 0:
        raise _err(path, "the file contains no tetrahedra")
    used, inverse = np.unique(tets, return_inverse=True)
    try:
        return orient_tets(np.asarray(coords, dtype=np.float64)[used], inverse.reshape(-1, 4))
    except InputError as e:
        raise _err(path, str(e)) from None


# --------------------------------------------------------------------------- Gmsh

_SECTION_RE = re.compile(rb"^\$(\w+)[ \t]*\r?$", re.MULTILINE)


def _msh_sections(path, data):
    """{name: (body bytes, first line number of the body)} of every $Name ... $EndName."""
    out = {}
    marks = list(_SECTION_RE.finditer(data))
    i = 0
    while i < len(marks):
        m = marks[i]
        name = m.group(1).decode("latin-1")
        if name.startswith("End"):
            i += 1
            continue
        end_name = b"End" + m.group(1)
        # v1 uses $NOD/$ENDNOD and $ELM/$ENDELM.
        alt = b"END" + m.group(1)
        j = i + 1
        while j < len(marks) and marks[j].group(1) not in (end_name, alt):
            j += 1
        if j == len(marks):
            shown = (alt if name.isupper() else end_name).decode("latin-1")
            raise _err(path, f"section ${name} is not closed by ${shown} (file truncated?)")
        body_start = m.end() + 1
        body_end = marks[j].start()
        if name not in out:
            out[name] = (data[body_start:body_end], data.count(b"\n", 0, body_start) + 1)
        i = j + 1
    return out


def _read_msh(path, data):
    secs = _msh_sections(path, data)
    if "NOD" in secs or "ELM" in secs:
        return _read_msh_v1(path, secs)
    if "MeshFormat" not in secs:
        raise _err(path, "not a Gmsh mesh: no $MeshFormat (v2/v4) or $NOD (v1) section")
    body, line = secs["MeshFormat"]
    head = body.split(b"\n", 1)[0].split()
    try:
        version = head[0].decode()
        file_type = int(head[1])
        data_size = int(head[2])
    except (IndexError, ValueError, UnicodeDecodeError):
        raise _err(path, f"$MeshFormat, line {line}: expected 'version file-type data-size'")\
            from None
    major = version.split(".")[0]
    if file_type not in (0, 1):
        raise _err(path, f"$MeshFormat, line {line}: file-type must be 0 (ASCII) or 1 (binary)")
    for name in ("Nodes", "Elements"):
        if name not in secs:
            raise _err(path, f"missing ${name} section")
    if major == "2":
        if file_type == 0:
            return _read_msh_v2_ascii(path, secs)
        return _read_msh_v2_binary(path, secs, data_size)
    if major == "4":
        if file_type == 0:
            return _read_msh_v4_ascii(path, secs, version)
        if version.startswith("4.1"):
            return _read_msh_v41_binary(path, secs, data_size)
        raise _err(path, f"binary Gmsh {version} files are not supported; convert with "
                         f"'gmsh {path.name} -format msh2 -save_all -o out.msh -0'")
    raise _err(path, f"unsupported Gmsh format version {version} (supported: 1, 2, 4)")


def _section_lines(path, secs, name):
    body, line = secs[name]
    return _Lines(body, f"{path}: ${name}", line)


def _nodes_v12(path, secs, name):
    L = _section_lines(path, secs, name)
    n = int(_ints(L.row(0, 1, "number of nodes", exact=True), L.where)[0])
    rows = L.block(1, 1 + n, 4, "node lines 'id x y z'")
    if L.n > 1 + n:
        raise L.fail(1 + n, f"more lines than the {n} nodes announced")
    return _ints(rows[:, 0], L.where), rows[:, 1:]


def _tets_from_lines(L, n, type_col, node_col):
    """Element lines 1..n; returns (M, 4) corner node ids of tet lines (vectorised)."""
    L.need(1 + n, "element lines", start=1)
    if L.n > 1 + n:
        raise L.fail(1 + n, f"more lines than the {n} elements announced")
    starts, counts = L.starts[1:1 + n], L.counts[1:1 + n]
    vals = L.vals()
    short = counts <= max(type_col, 2)
    if np.any(short):
        raise L.fail(1 + int(np.flatnonzero(short)[0]), "element line too short")
    etype = _ints(vals[starts + type_col], L.where)
    is_tet = np.isin(etype, list(_GMSH_TETS))
    s, c, t = starts[is_tet], counts[is_tet], etype[is_tet]
    nn = np.where(t == 4, 4, 10)
    off = node_col(s)                                    # token index of the first node
    bad = c != (off - s) + nn
    if np.any(bad):
        r = 1 + int(np.flatnonzero(is_tet)[np.flatnonzero(bad)[0]])
        raise L.fail(r, "wrong number of numbers on a tetrahedron line")
    return _ints(vals[off[:, None] + np.arange(4)], L.where)


def _read_msh_v1(path, secs):
    for name in ("NOD", "ELM"):
        if name not in secs:
            raise _err(path, f"missing ${name} section")
    ids, coords = _nodes_v12(path, secs, "NOD")
    L = _section_lines(path, secs, "ELM")
    n = int(_ints(L.row(0, 1, "number of elements", exact=True), L.where)[0])
    # id type reg-phys reg-elem number-of-nodes nodes...
    tets = _tets_from_lines(L, n, 1, lambda s: s + 5)
    _, tets = _remap(path, ids, coords, tets, "$ELM")
    return coords, tets


def _read_msh_v2_ascii(path, secs):
    ids, coords = _nodes_v12(path, secs, "Nodes")
    L = _section_lines(path, secs, "Elements")
    n = int(_ints(L.row(0, 1, "number of elements", exact=True), L.where)[0])
    vals = L.vals()
    # id type ntags tags... nodes...
    if L.n > 1:
        short = L.counts[1:1 + n] < 3
        if np.any(short):
            raise L.fail(1 + int(np.flatnonzero(short)[0]), "element line too short")
    ntags_at = lambda s: s + 3 + _ints(vals[s + 2], L.where)  # noqa: E731
    tets = _tets_from_lines(L, n, 1, ntags_at)
    _, tets = _remap(path, ids, coords, tets, "$Elements")
    return coords, tets


def _read_msh_v4_ascii(path, secs, version):
    v40 = version.startswith("4.0")
    L = _section_lines(path, secs, "Nodes")
    head = _ints(L.row(0, 2, "node header"), L.where)
    nblocks, nnodes = int(head[0]), int(head[1])
    r = 1
    id_parts, xyz_parts = [], []
    for _ in range(nblocks):
        bh = _ints(L.row(r, 4, "node block header 'dim tag parametric count'", exact=True),
                   L.where)
        parametric, n = int(bh[2]), int(bh[3])
        r += 1
        if v40:
            rows = L.block(r, r + n, 4, "node lines 'tag x y z'", exact=not parametric)
            id_parts.append(_ints(rows[:, 0], L.where))
            xyz_parts.append(rows[:, 1:4])
            r += n
        else:
            id_parts.append(_ints(L.block(r, r + n, 1, "node tags")[:, 0], L.where))
            r += n
            xyz_parts.append(L.block(r, r + n, 3, "node coordinates 'x y z'",
                                     exact=not parametric))
            r += n
    ids = np.concatenate(id_parts) if id_parts else np.empty(0, np.int64)
    coords = np.concatenate(xyz_parts) if xyz_parts else np.empty((0, 3))
    if len(ids) != nnodes:
        raise _err(path, f"$Nodes: header announces {nnodes} nodes, blocks hold {len(ids)}")

    L = _section_lines(path, secs, "Elements")
    head = _ints(L.row(0, 2, "element header"), L.where)
    nblocks = int(head[0])
    r = 1
    tet_parts = []
    for _ in range(nblocks):
        bh = _ints(L.row(r, 4, "element block header 'dim tag type count'", exact=True),
                   L.where)
        etype, n = int(bh[2]), int(bh[3])
        r += 1
        if etype in _GMSH_TETS:
            rows = L.block(r, r + n, 1 + _GMSH_TETS[etype], f"tet lines of type {etype}")
            tet_parts.append(_ints(rows[:, 1:5], L.where))
        else:
            L.need(r + n, "element lines", start=r)
        r += n
    if r < L.n:
        raise L.fail(r, "unexpected extra lines after the last element block")
    tets = np.concatenate(tet_parts) if tet_parts else np.empty((0, 4), np.int64)
    _, tets = _remap(path, ids, coords, tets, "$Elements")
    return coords, tets


class _Bin:
    """Cursor over a binary section body."""

    def __init__(self, path, name, body, endian):
        self.path, self.name, self.body, self.pos, self.endian = path, name, body, 0, endian

    def take(self, dtype, count):
        dt = np.dtype(dtype).newbyteorder(self.endian)
        nbytes = dt.itemsize * int(count)
        if count < 0 or self.pos + nbytes > len(self.body):
            raise _err(self.path, f"${self.name}: binary data truncated at byte {self.pos}")
        out = np.frombuffer(self.body, dtype=dt, count=int(count), offset=self.pos)
        self.pos += nbytes
        return out

    def skip_line(self):
        """Skip an ASCII line (the count line of v2 binary sections)."""
        j = self.body.find(b"\n", self.pos)
        if j < 0:
            raise _err(self.path, f"${self.name}: truncated")
        line = self.body[self.pos:j]
        self.pos = j + 1
        return line


def _endian(path, secs):
    body = secs["MeshFormat"][0]
    nl = body.find(b"\n")
    one = body[nl + 1:nl + 5]
    if len(one) != 4:
        raise _err(path, "$MeshFormat: binary endianness marker missing")
    if np.frombuffer(one, "<i4")[0] == 1:
        return "<"
    if np.frombuffer(one, ">i4")[0] == 1:
        return ">"
    raise _err(path, "$MeshFormat: bad binary endianness marker")


def _read_msh_v2_binary(path, secs, data_size):
    if data_size != 8:
        raise _err(path, f"$MeshFormat: data-size {data_size} not supported (expected 8)")
    e = _endian(path, secs)
    B = _Bin(path, "Nodes", secs["Nodes"][0], e)
    try:
        n = int(B.skip_line())
        rec = B.take(np.dtype([("id", "i4"), ("x", "f8", 3)]), n)
    except ValueError:
        raise _err(path, "$Nodes: bad node count line") from None
    ids, coords = rec["id"].astype(np.int64), rec["x"].astype(np.float64)
    B = _Bin(path, "Elements", secs["Elements"][0], e)
    try:
        m = int(B.skip_line())
    except ValueError:
        raise _err(path, "$Elements: bad element count line") from None
    got, parts = 0, []
    while got < m:
        etype, nfollow, ntags = (int(x) for x in B.take("i4", 3))
        if etype not in _GMSH_NODES:
            raise _err(path, f"$Elements: unknown element type {etype} in binary data")
        nn = _GMSH_NODES[etype]
        block = B.take("i4", nfollow * (1 + ntags + nn)).reshape(nfollow, 1 + ntags + nn)
        if etype in _GMSH_TETS:
            parts.append(block[:, 1 + ntags:5 + ntags].astype(np.int64))
        got += nfollow
    tets = np.concatenate(parts) if parts else np.empty((0, 4), np.int64)
    _, tets = _remap(path, ids, coords, tets, "$Elements")
    return coords, tets


def _read_msh_v41_binary(path, secs, data_size):
    if data_size not in (4, 8):
        raise _err(path, f"$MeshFormat: data-size {data_size} not supported")
    e = _endian(path, secs)
    st = "u8" if data_size == 8 else "u4"
    B = _Bin(path, "Nodes", secs["Nodes"][0], e)
    nblocks, nnodes = (int(x) for x in B.take(st, 4)[:2])
    id_parts, xyz_parts = [], []
    for _ in range(nblocks):
        dim, _tag, parametric = (int(x) for x in B.take("i4", 3))
        n = int(B.take(st, 1)[0])
        id_parts.append(B.take(st, n).astype(np.int64))
        ncoord = 3 + (dim if parametric else 0)
        xyz_parts.append(B.take("f8", n * ncoord).reshape(n, ncoord)[:, :3].astype(np.float64))
    ids = np.concatenate(id_parts) if id_parts else np.empty(0, np.int64)
    coords = np.concatenate(xyz_parts) if xyz_parts else np.empty((0, 3))
    if len(ids) != nnodes:
        raise _err(path, f"$Nodes: header announces {nnodes} nodes, blocks hold {len(ids)}")
    B = _Bin(path, "Elements", secs["Elements"][0], e)
    nblocks = int(B.take(st, 4)[0])
    parts = []
    for _ in range(nblocks):
        _dim, _tag, etype = (int(x) for x in B.take("i4", 3))
        n = int(B.take(st, 1)[0])
        if etype not in _GMSH_NODES:
            raise _err(path, f"$Elements: unknown element type {etype} in binary data")
        nn = _GMSH_NODES[etype]
        block = B.take(st, n * (1 + nn)).reshape(n, 1 + nn)
        if etype in _GMSH_TETS:
            parts.append(block[:, 1:5].astype(np.int64))
    tets = np.concatenate(parts) if parts else np.empty((0, 4), np.int64)
    _, tets = _remap(path, ids, coords, tets, "$Elements")
    return coords, tets


# --------------------------------------------------------------------------- legacy VTK

def _read_vtk(path, data):
    head = data.split(b"\n", 4)
    if len(head) < 5 or not head[0].strip().lower().startswith(b"# vtk datafile version"):
        raise _err(path, "line 1: not a legacy VTK file (expected '# vtk DataFile Version')")
    fmt = head[2].strip().upper()
    if fmt == b"BINARY":
        raise _err(path, "line 3: binary legacy VTK is not supported; save it as ASCII or "
                         "as .vtu")
    if fmt != b"ASCII":
        raise _err(path, f"line 3: expected ASCII or BINARY, found {head[2].strip()!r}")
    body_start = len(head[0]) + len(head[1]) + len(head[2]) + 3
    L = _Lines(data[body_start:], f"{path}", 4)
    tok = L.tokens

    def nums(i, n, what):
        if i + n > len(tok):
            raise _err(path, f"{what}: truncated (expected {n} numbers)")
        try:
            return np.array(tok[i:i + n]).astype(np.float64) if n else np.empty(0)
        except ValueError:
            for k in range(i, i + n):
                try:
                    float(tok[k])
                except ValueError:
                    raise _err(path, f"line {L.line_of_token(k)}: {what}: not a number: "
                                     f"{tok[k].decode('latin-1')!r}") from None
            raise

    def count(i, what):
        try:
            return int(tok[i])
        except (IndexError, ValueError):
            line = L.line_of_token(min(i, len(tok) - 1)) if tok else 4
            raise _err(path, f"line {line}: {what}: expected an integer count") from None

    points = conn = offsets = types = None
    legacy_cells = None
    i = 0
    known = {b"POINTS", b"CELLS", b"CELL_TYPES", b"DATASET", b"POINT_DATA", b"CELL_DATA",
             b"FIELD", b"METADATA"}
    while i < len(tok):
        kw = tok[i].upper()
        if kw == b"DATASET":
            if i + 1 >= len(tok) or tok[i + 1].upper() != b"UNSTRUCTURED_GRID":
                got = tok[i + 1].decode("latin-1") if i + 1 < len(tok) else "nothing"
                raise _err(path, f"line {L.line_of_token(i)}: DATASET must be "
                                 f"UNSTRUCTURED_GRID, found {got}")
            i += 2
        elif kw == b"POINTS":
            n = count(i + 1, "POINTS")
            points = nums(i + 3, 3 * n, "POINTS").reshape(n, 3)
            i += 3 + 3 * n
        elif kw == b"CELLS":
            n, size = count(i + 1, "CELLS"), count(i + 2, "CELLS")
            if i + 3 < len(tok) and tok[i + 3].upper() == b"OFFSETS":
                offsets = _ints(nums(i + 5, n, "OFFSETS"), f"{path}: OFFSETS")
                j = i + 5 + n
                if j >= len(tok) or tok[j].upper() != b"CONNECTIVITY":
                    raise _err(path, "CELLS: CONNECTIVITY must follow OFFSETS")
                conn = _ints(nums(j + 2, size, "CONNECTIVITY"), f"{path}: CONNECTIVITY")
                i = j + 2 + size
            else:
                legacy_cells = (n, _ints(nums(i + 3, size, "CELLS"), f"{path}: CELLS"))
                i += 3 + size
        elif kw == b"CELL_TYPES":
            n = count(i + 1, "CELL_TYPES")
            types = _ints(nums(i + 2, n, "CELL_TYPES"), f"{path}: CELL_TYPES")
            i += 2 + n
        elif kw == b"METADATA":
            # Skip the metadata block up to the next keyword we know.
            i += 1
            while i < len(tok) and tok[i].upper() not in known:
                i += 1
        elif points is not None and types is not None and (conn is not None or legacy_cells):
            break           # point / cell data follow; not needed
        elif kw in (b"POINT_DATA", b"CELL_DATA", b"FIELD"):
            break
        else:
            raise _err(path, f"line {L.line_of_token(i)}: unexpected "
                             f"{tok[i].decode('latin-1')!r}")
    if points is None:
        raise _err(path, "no POINTS section")
    if types is None or (conn is None and legacy_cells is None):
        raise _err(path, "no CELLS / CELL_TYPES sections")
    if legacy_cells is not None:
        n, flat = legacy_cells
        if n != len(types):
            raise _err(path, f"CELLS has {n} cells but CELL_TYPES has {len(types)}")
        npts = _legacy_npts(path, flat, types)
        offsets = np.concatenate(([0], np.cumsum(npts)))
        starts = np.arange(n) + offsets[:-1]               # skip each cell's count token
        conn_idx = starts[:, None] + 1
        sel = np.isin(types, _VTK_TETS)
        tets = flat[conn_idx[sel] + np.arange(4)]
    else:
        if len(offsets) != len(types) + 1:
            raise _err(path, f"OFFSETS has {len(offsets)} entries, expected "
                             f"{len(types) + 1} (cells + 1)")
        sel = np.isin(types, _VTK_TETS)
        npts = np.diff(offsets)
        if np.any(npts[sel] < 4) or offsets[-1] != len(conn):
            raise _err(path, "OFFSETS do not match CONNECTIVITY")
        tets = conn[offsets[:-1][sel, None] + np.arange(4)]
    if tets.size and (tets.min() < 0 or tets.max() >= len(points)):
        raise _err(path, "cells reference points out of range")
    return points, tets


def _legacy_npts(path, flat, types):
    """Return the number of points of each cell of a classic CELLS list ('n p0 .. pn-1' records)."""
    lut = np.full(max(_VTK_NODES) + 1, -1, dtype=np.int64)
    lut[list(_VTK_NODES)] = list(_VTK_NODES.values())
    in_range = (types >= 0) & (types < len(lut))
    npts = np.where(in_range, lut[np.clip(types, 0, len(lut) - 1)], -1)
    if np.all(npts >= 0):
        offsets = np.concatenate(([0], np.cumsum(npts + 1)))
        if offsets[-1] != len(flat) or np.any(flat[offsets[:-1]] != npts):
            raise _err(path, "CELLS: point counts do not match CELL_TYPES or the size given")
        return npts
    # Variable-size cells (polygons...) need a sequential walk: rare in tet meshes.
    npts, i = [], 0
    for _ in range(len(types)):
        if i >= len(flat):
            raise _err(path, "CELLS: truncated")
        npts.append(int(flat[i]))
        i += int(flat[i]) + 1
    if i != len(flat):
        raise _err(path, "CELLS: size does not match the cell records")
    return np.array(npts, dtype=np.int64)


# --------------------------------------------------------------------------- VTK XML (.vtu)

_VTU_TYPES = {"Int8": "i1", "UInt8": "u1", "Int16": "i2", "UInt16": "u2", "Int32": "i4",
              "UInt32": "u4", "Int64": "i8", "UInt64": "u8", "Float32": "f4", "Float64": "f8"}


def _read_vtu(path, data):
    appended = None
    a = data.find(b"<AppendedData")
    if a >= 0:
        gt = data.find(b">", a)
        us = data.find(b"_", gt)
        close = data.rfind(b"</AppendedData>")
        if gt < 0 or us < 0 or close < us:
            raise _err(path, "<AppendedData> is truncated")
        enc = re.search(rb'encoding\s*=\s*"(\w+)"', data[a:gt])
        encoding = enc.group(1).decode() if enc else "raw"
        appended = (encoding, data[us + 1:close])
        # Raw bytes are not XML: parse the document without them.
        data = data[:gt + 1] + data[close:]
    try:
        root = ET.fromstring(data)
    except ET.ParseError as e:
        line, col = e.position
        raise _err(path, f"XML error at line {line}, column {col}: {e}") from None
    if root.tag != "VTKFile" or root.get("type") != "UnstructuredGrid":
        raise _err(path, f"not a VTK UnstructuredGrid file (root <{root.tag} "
                         f"type={root.get('type')!r}>)")
    endian = "<" if root.get("byte_order", "LittleEndian") == "LittleEndian" else ">"
    header_type = root.get("header_type", "UInt32")
    if header_type not in ("UInt32", "UInt64"):
        raise _err(path, f"unsupported header_type {header_type}")
    hdt = np.dtype(_VTU_TYPES[header_type]).newbyteorder(endian)
    compressor = root.get("compressor")
    if compressor not in (None, "", "vtkZLibDataCompressor", "vtkLZMADataCompressor"):
        raise _err(path, f"unsupported compressor {compressor} (zlib and lzma are supported)")
    decomp = {"vtkZLibDataCompressor": zlib.decompress,
              "vtkLZMADataCompressor": lzma.decompress}.get(compressor or "")
    app_offsets = sorted({int(d.get("offset")) for d in root.iter("DataArray")
                          if d.get("format") == "appended" and d.get("offset") is not None})

    def array(da, what):
        name = da.get("type")
        if name not in _VTU_TYPES:
            raise _err(path, f"{what}: DataArray type {name!r} is missing or unsupported")
        dt = np.dtype(_VTU_TYPES[name]).newbyteorder(endian)
        fmt = da.get("format", "ascii")
        try:
            if fmt == "ascii":
                toks = (da.text or "").split()
                return np.array(toks).astype(dt) if toks else np.empty(0, dt)
            if fmt == "binary":
                raw = _vtu_b64(da.text or "", hdt, decomp)
            elif fmt == "appended":
                if appended is None:
                    raise _err(path, f"{what}: format='appended' but no <AppendedData>")
                off = int(da.get("offset"))
                later = [o for o in app_offsets if o > off]
                end = later[0] if later else None
                if appended[0] == "base64":
                    raw = _vtu_b64(appended[1][off:end].decode("ascii"), hdt, decomp)
                else:
                    raw = _vtu_raw(appended[1][off:], hdt, decomp)
            else:
                raise _err(path, f"{what}: unknown DataArray format {fmt!r}")
        except (ValueError, TypeError, OverflowError, zlib.error, lzma.LZMAError,
                UnicodeDecodeError, base64.binascii.Error) as e:
            raise _err(path, f"{what}: cannot decode DataArray ({fmt}): {e}") from None
        if len(raw) % dt.itemsize:
            raise _err(path, f"{what}: data length {len(raw)} is not a multiple of "
                             f"{dt.itemsize} bytes")
        return np.frombuffer(raw, dtype=dt)

    pts_parts, tet_parts, base = [], [], 0
    pieces = root.findall("./UnstructuredGrid/Piece")
    if not pieces:
        raise _err(path, "no <UnstructuredGrid><Piece> element")
    for k, piece in enumerate(pieces):
        where = f"Piece {k}"
        try:
            npts = int(piece.get("NumberOfPoints"))
            ncells = int(piece.get("NumberOfCells"))
        except (TypeError, ValueError):
            raise _err(path, f"{where}: NumberOfPoints / NumberOfCells missing") from None
        pda = piece.find("./Points/DataArray")
        if pda is None:
            raise _err(path, f"{where}: no <Points><DataArray>")
        pts = array(pda, f"{where} Points").astype(np.float64)
        if pts.size != 3 * npts:
            raise _err(path, f"{where} Points: expected {3 * npts} values, found {pts.size}")
        cells = {d.get("Name"): d for d in piece.findall("./Cells/DataArray")}
        for name in ("connectivity", "offsets", "types"):
            if name not in cells:
                raise _err(path, f"{where}: no Cells DataArray named {name!r}")
        conn = _ints(array(cells["connectivity"], f"{where} connectivity"), f"{path}: {where}")
        offs = _ints(array(cells["offsets"], f"{where} offsets"), f"{path}: {where}")
        types = _ints(array(cells["types"], f"{where} types"), f"{path}: {where}")
        if len(offs) != ncells or len(types) != ncells:
            raise _err(path, f"{where}: expected {ncells} offsets and types, found "
                             f"{len(offs)} and {len(types)}")
        starts = np.concatenate(([0], offs[:-1]))
        sel = np.isin(types, _VTK_TETS)
        if ncells and (offs[-1] != len(conn) or np.any(offs[sel] - starts[sel] < 4)):
            raise _err(path, f"{where}: offsets do not match connectivity")
        t = conn[starts[sel, None] + np.arange(4)]
        if t.size and (t.min() < 0 or t.max() >= npts):
            raise _err(path, f"{where}: connectivity references points out of range")
        pts_parts.append(pts.reshape(npts, 3))
        tet_parts.append(t + base)
        base += npts
    return np.concatenate(pts_parts), np.concatenate(tet_parts)


def _vtu_b64(text, hdt, decomp):
    """Decode a base64 DataArray: a header (byte count, or compression block table) + data.

    VTK writers encode the header either together with the data or separately; with a
    header whose size is not a multiple of 3 the separate form ends in '=' padding.
    """
    text = "".join(text.split())
    hs = hdt.itemsize

    def split(nheader_bytes):
        nchars = len(base64.b64encode(b"\0" * nheader_bytes))
        if nheader_bytes % 3 and len(text) >= nchars and text[nchars - 1] == "=":
            return base64.b64decode(text[:nchars]), base64.b64decode(text[nchars:])
        whole = base64.b64decode(text)
        return whole[:nheader_bytes], whole[nheader_bytes:]

    if decomp is None:
        head, body = split(hs)
        nbytes = int(np.frombuffer(head, hdt, count=1)[0])
        if len(body) < nbytes:
            raise ValueError(f"expected {nbytes} bytes, found {len(body)}")
        return body[:nbytes]
    first = base64.b64decode(text[:len(base64.b64encode(b"\0" * (3 * hs)))])
    nblocks = int(np.frombuffer(first, hdt, count=1)[0])
    head, body = split(hs * (3 + nblocks))
    sizes = np.frombuffer(head, hdt, count=3 + nblocks)[3:].astype(np.int64)
    return _inflate(body, sizes, decomp)


def _vtu_raw(buf, hdt, decomp):
    hs = hdt.itemsize
    if len(buf) < hs:
        raise ValueError("appended data truncated")
    if decomp is None:
        nbytes = int(np.frombuffer(buf, hdt, count=1)[0])
        if len(buf) < hs + nbytes:
            raise ValueError(f"expected {nbytes} bytes, found {len(buf) - hs}")
        return buf[hs:hs + nbytes]
    nblocks = int(np.frombuffer(buf, hdt, count=1)[0])
    if len(buf) < hs * (3 + nblocks):
        raise ValueError("appended data truncated")
    sizes = np.frombuffer(buf, hdt, count=3 + nblocks)[3:].astype(np.int64)
    return _inflate(buf[hs * (3 + nblocks):], sizes, decomp)


def _inflate(body, sizes, decomp):
    ends = np.cumsum(sizes)
    if len(ends) and ends[-1] > len(body):
        raise ValueError("compressed data truncated")
    starts = ends - sizes
    return b"".join(decomp(body[s:e]) for s, e in zip(starts.tolist(), ends.tolist()))


# --------------------------------------------------------------------------- TetGen

_COMMENT_RE = re.compile(rb"#[^\n]*")


def _read_tetgen(path):
    node_path, ele_path = path.with_suffix(".node"), path.with_suffix(".ele")
    for p in (node_path, ele_path):
        if not p.is_file():
            raise _err(path, f"TetGen meshes need both .node and .ele files; {p.name} is "
                             f"missing")
    # Blank out comments in place so line numbers stay right.
    nd = _COMMENT_RE.sub(b"", node_path.read_bytes())
    L = _Lines(nd, f"{node_path}", 1)
    head = _ints(L.row(0, 1, "header '<#points> <dim> <#attributes> <#markers>'"), L.where)
    head = np.concatenate((head, np.zeros(4, np.int64)))[:4]
    n, dim, nattr, nbm = (int(x) for x in head)
    if dim != 3:
        raise L.fail(0, f"dimension must be 3, found {dim}")
    rows = L.block(1, 1 + n, 4 + nattr + nbm, "node lines 'id x y z [attributes] [marker]'")
    ids, coords = _ints(rows[:, 0], L.where), rows[:, 1:4]

    el = _COMMENT_RE.sub(b"", ele_path.read_bytes())
    L = _Lines(el, f"{ele_path}", 1)
    head = _ints(L.row(0, 2, "header '<#tets> <nodes per tet> <#attributes>'"), L.where)
    head = np.concatenate((head, np.zeros(3, np.int64)))[:3]
    m, per, nattr = (int(x) for x in head)
    if per not in (4, 10):
        raise L.fail(0, f"nodes per tet must be 4 or 10, found {per}")
    rows = L.block(1, 1 + m, 1 + per + nattr, "tet lines 'id n0 n1 n2 n3 [attributes]'")
    tets = _ints(rows[:, 1:5], L.where)
    _, tets = _remap(ele_path, ids, coords, tets, "tets")
    return coords, tets


# --------------------------------------------------------------------------- public API

def read_tet_mesh(path):
    """Read a tetrahedral mesh file.

    Supports ``.msh`` (Gmsh v1, v2, v4), ``.vtk`` (legacy ASCII), ``.vtu`` (VTK XML) and
    TetGen ``.node``/``.ele`` (either file; its sibling is found). Returns ``vertices``
    (N, 3) float64 in the file's units (no frame change: see ``transform.to_ros_frame``) and
    ``tets`` (M, 4) int32, positively oriented, with only the vertices the tets use.
    """
    path = Path(path)
    if not path.is_file():
        raise _err(path, "no such file")
    ext = path.suffix.lower()
    try:
        if ext in (".node", ".ele"):
            coords, tets = _read_tetgen(path)
        else:
            data = path.read_bytes()
            if ext == ".msh":
                coords, tets = _read_msh(path, data)
            elif ext == ".vtk":
                coords, tets = _read_vtk(path, data)
            elif ext == ".vtu":
                coords, tets = _read_vtu(path, data)
            else:
                raise _err(path, f"unknown tet mesh extension {ext!r} (supported: .msh, "
                                 f".vtk, .vtu, .node, .ele)")
    except OSError as e:
        raise _err(path, f"cannot read: {e.strerror or e}") from None
    except MemoryError:
        raise _err(path, "malformed file (absurd sizes)") from None
    except (ValueError, OverflowError, IndexError, TypeError) as e:
        # Safety net: the parsers check what they can; anything left is still bad input.
        raise _err(path, f"malformed file ({type(e).__name__}: {e})") from None
    return _finish(path, coords, tets)


class _CutShort(ValueError):
    """A binary mesh file shorter than its header says."""


def _as_utf8_text(data, ext):
    """Return a text mesh file's bytes as UTF-8 (Latin-1 read where it is not UTF-8); binary files unchanged.

    trimesh decodes text that is not UTF-8 with ``charset_normalizer``, an optional dependency:
    a Latin-1 comment (an accented letter) in an OBJ would fail to load without it.
    """
    if ext in (".ply", ".glb"):  # binary bodies behind a text header, or binary
        return data
    if ext == ".stl" and len(data) >= 84:
        n = int.from_bytes(data[80:84], "little")
        size = 84 + 50 * n
        if n and size <= len(data) < size + 50:
            return data[:size]  # a binary STL (whatever its header says), a few stray bytes after it dropped
        if n and len(data) < size and not data.lstrip()[:5].lower() == b"solid":  # not ASCII either
            raise _CutShort(f"not an STL, or a binary STL cut short: its header announces {n} triangles "
                            f"({size} bytes), the file has {len(data)} bytes")
    try:
        data.decode("utf-8")
        return data
    except UnicodeDecodeError:
        return data.decode("latin-1").encode("utf-8")


def read_surface_mesh(path):
    """Read a closed triangle surface (OBJ, STL, PLY, OFF, ... via trimesh).

    Returns ``vertices`` (N, 3) float64 (file units, no frame change) and ``faces`` (F, 3)
    int32 wound outward. The surface must be watertight, consistently wound and enclose a
    positive volume; otherwise ``InputError``.
    """
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise _err(path, "no such file")
    ext = path.suffix.lower()
    try:
        data = _as_utf8_text(path.read_bytes(), ext)
        # unprocessed first, so that a NaN coordinate is named instead of dropped (trimesh's
        # processing removes it and the surface then has holes)
        mesh = trimesh.load(io.BytesIO(data), file_type=ext.lstrip("."), force="mesh", process=False)
    except _CutShort as e:
        raise _err(path, f"malformed file: {e}") from None
    except OSError as e:
        raise _err(path, f"cannot read: {e.strerror or e}") from None
    except IndexError:
        raise _err(path, "malformed file: a face refers to a vertex that does not exist") from None
    except ImportError:  # trimesh's last resort for undecodable text (charset_normalizer)
        raise _err(path, "malformed file: neither a valid binary file nor text") from None
    except Exception as e:  # trimesh raises many kinds for broken files
        raise _err(path, f"cannot read surface mesh: {type(e).__name__}: {e}") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0 or len(mesh.vertices) == 0:
        raise _err(path, "the surface mesh is empty (no triangles)")
    if not np.all(np.isfinite(np.asarray(mesh.vertices, dtype=np.float64))):
        raise _err(path, "vertices contain NaN or infinite coordinates")
    mesh.process(validate=False)  # what trimesh.load does by default: merge duplicate vertices
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces, dtype=np.int64)
    edges = np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    n_boundary, n_nonmanifold = int((counts == 1).sum()), int((counts > 2).sum())
    if n_boundary or n_nonmanifold:
        raise _err(path, f"surface is not watertight: {n_boundary} boundary edges and "
                         f"{n_nonmanifold} non-manifold edges; the mesh must be closed")
    if not mesh.is_winding_consistent:
        raise _err(path, "surface is not a volume: face winding is inconsistent")
    vol = float(mesh.volume)
    if not vol > 0:
        raise _err(path, f"surface is not a volume: enclosed volume is {vol:.6g} "
                         f"(faces wound inward?)")
    return v, f.astype(np.int32)
