"""The tetrahedra tree: recursive 8-subdivision, its arrays, and the tree file.

A :class:`TetTree` is a structure of arrays over one vertex pool and all tets of all levels
(see docs/ARCHITECTURE.md for every field). :func:`subdivide` builds the topology and the rest
geometry; the offline pipeline (``build.py``) fills in ``C``, ``valid_range`` and the render
embedding; :func:`save_tree` / :func:`load_tree` write and read the versioned ``.npz`` file.
"""

from __future__ import annotations

import hashlib
import json
import zipfile
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from .errors import TreeFileError, exc_text
from .mesh.topology import TET_FACES, tet_volumes
from .schema.files import check_regular_output, write_atomic

FORMAT_NAME = "tet_adaptive_tree"
FORMAT_VERSION = 2
#: older versions this build still reads (what they lack is derived at load, see OPTIONAL_MEMBERS)
READABLE_VERSIONS = (1, 2)

#: local edges of a tet whose midpoints are local vertices 4..9
LOCAL_EDGES = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]], dtype=np.int64)
#: the three diagonals of the inner octahedron (pairs of opposite midpoints), local ids
DIAGONALS = np.array([[4, 9], [5, 8], [6, 7]], dtype=np.int64)


def _child_local_table():
    """CHILD_LOCAL (3, 8, 4): the 8 children in local ids for each octahedron diagonal.

    Built once on a reference tet; since midpoints are affine in the parent, orientations hold
    for every positively oriented parent.
    """
    ref = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    local = np.concatenate([ref, 0.5 * (ref[LOCAL_EDGES[:, 0]] + ref[LOCAL_EDGES[:, 1]])])
    corners = [[0, 4, 5, 6], [4, 1, 7, 8], [5, 7, 2, 9], [6, 8, 9, 3]]
    table = np.zeros((3, 8, 4), dtype=np.int32)
    for d, (p, q) in enumerate(DIAGONALS):
        others = [DIAGONALS[k] for k in range(3) if k != d]
        cycle = [others[0][0], others[1][0], others[0][1], others[1][1]]
        kids = list(corners)
        for i in range(4):
            kids.append([p, q, cycle[i], cycle[(i + 1) % 4]])
        for c, kid in enumerate(kids):
            kid = list(kid)
            if tet_volumes(local, np.array([kid]))[0] < 0:
                kid[2], kid[3] = kid[3], kid[2]
            table[d, c] = kid
    return table


CHILD_LOCAL = _child_local_table()


@dataclass
class TetTree:
    """The multi-resolution tetrahedra tree (structure of arrays; shapes in docs/ARCHITECTURE.md)."""

    rest_positions: np.ndarray      # (V, 3) float64, m
    vertex_level: np.ndarray        # (V,) int8
    vertex_parent_edge: np.ndarray  # (V, 2) int32
    tets: np.ndarray                # (T, 4) int32
    level_offsets: np.ndarray       # (L+1,) int64
    tet_level: np.ndarray           # (T,) int8
    tet_parent: np.ndarray          # (T,) int32
    tet_children: np.ndarray        # (T, 8) int32
    tet_fine_vertices: np.ndarray   # (T, 10) int32, the 10 local vertices of non-leaves
    child_diagonal: np.ndarray      # (T,) int8, octahedron diagonal used (-1 on leaves)
    C: np.ndarray                   # (T, 6, 6) float64, Pa
    valid_range: np.ndarray         # (T, 6, 2) float64
    density: np.ndarray             # (T,) float64, kg/m^3
    youngs: np.ndarray              # (T,) float64, Pa
    C_bounds_gap: np.ndarray        # (T,) float64, Voigt-Reuss gap of the leaves under each tet (estimate.bounds_gap)
    render_positions: np.ndarray    # (R, 3) float64
    render_faces: np.ndarray        # (F, 3) int32
    render_tet: np.ndarray          # (R, L) int32
    render_bary: np.ndarray         # (R, L, 4) float64
    stiffness: str = "{}"           # JSON description of the stiffness function
    simulation: str = "{}"          # JSON of the scene's simulation: block (run-time settings)
    content_hash: str = ""

    # ------------------------------------------------------------------ derived views
    @property
    def n_levels(self) -> int:
        """Count the levels L (level 0 = base, L-1 = leaves)."""
        return len(self.level_offsets) - 1

    def level_range(self, level: int) -> range:
        """Global tet ids of ``level`` as a range."""
        return range(int(self.level_offsets[level]), int(self.level_offsets[level + 1]))

    def level_tets(self, level: int) -> np.ndarray:
        """Tets (n, 4) of one level (a view)."""
        return self.tets[self.level_offsets[level]:self.level_offsets[level + 1]]

    def rest_volumes(self) -> np.ndarray:
        """Rest volumes (T,) of all tets, m^3."""
        return tet_volumes(self.rest_positions, self.tets)

    def stiffness_description(self) -> dict:
        """Return the stiffness description as a dict."""
        return json.loads(self.stiffness)

    def compute_hash(self, without=()) -> str:
        """sha256 over every array and the stiffness description (hex); ``without``: field names left out."""
        h = hashlib.sha256()
        for f in fields(self):
            if f.name == "content_hash" or f.name in without:
                continue
            value = getattr(self, f.name)
            h.update(f.name.encode())
            if isinstance(value, np.ndarray):
                a = np.ascontiguousarray(value)
                h.update(str(a.dtype).encode() + str(a.shape).encode())
                h.update(a.tobytes())
            else:
                h.update(str(value).encode())
        return h.hexdigest()


# ---------------------------------------------------------------------------- subdivision

def subdivide(base_positions, base_tets, levels):
    """Build the topology of an ``levels``-deep 8-subdivision tree over a base tet set.

    base_positions (V0, 3) float64 [m], base_tets (T0, 4) int32 positively oriented,
    levels >= 0 is the number of subdivisions (``levels + 1`` levels in the tree).
    Returns a dict of the topology fields of :class:`TetTree` (no material, no render mesh).
    Each level is conforming because midpoints are shared through a unique-edge table.
    """
    pos = np.asarray(base_positions, dtype=np.float64)
    tets = np.asarray(base_tets, dtype=np.int64)
    vertex_level = [np.zeros(len(pos), dtype=np.int8)]
    parent_edge = [np.full((len(pos), 2), -1, dtype=np.int32)]
    level_tets = [tets]
    fine_vertices, diagonals = [], []
    for lev in range(levels):
        n_vert = len(pos)
        edges = np.sort(tets[:, LOCAL_EDGES].reshape(-1, 2), axis=1)
        uniq, inverse = np.unique(edges, axis=0, return_inverse=True)
        inverse = inverse.reshape(len(tets), 6)
        pos = np.concatenate([pos, 0.5 * (pos[uniq[:, 0]] + pos[uniq[:, 1]])])
        vertex_level.append(np.full(len(uniq), lev + 1, dtype=np.int8))
        parent_edge.append(uniq.astype(np.int32))
        local = np.concatenate([tets, n_vert + inverse], axis=1)  # (T, 10)
        # shortest inner diagonal bounds the children's quality (Liu & Joe)
        diag_len = np.stack([np.sum((pos[local[:, p]] - pos[local[:, q]]) ** 2, axis=1)
                             for p, q in DIAGONALS], axis=1)
        diag = np.argmin(diag_len, axis=1)
        kids_local = CHILD_LOCAL[diag]  # (T, 8, 4)
        kids = np.take_along_axis(local[:, None, :], kids_local.reshape(len(tets), -1)[:, None, :],
                                  axis=2).reshape(len(tets), 8, 4)
        fine_vertices.append(local)
        diagonals.append(diag)
        tets = kids.reshape(-1, 4)
        level_tets.append(tets)

    counts = np.array([len(t) for t in level_tets], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    n_total = int(offsets[-1])
    tet_level = np.concatenate([np.full(c, lev, dtype=np.int8) for lev, c in enumerate(counts)])
    tet_parent = np.full(n_total, -1, dtype=np.int32)
    tet_children = np.full((n_total, 8), -1, dtype=np.int32)
    tet_fine = np.full((n_total, 10), -1, dtype=np.int32)
    child_diag = np.full(n_total, -1, dtype=np.int8)
    for lev in range(levels):
        lo, hi = offsets[lev], offsets[lev + 1]
        kids = offsets[lev + 1] + np.arange(8 * (hi - lo)).reshape(-1, 8)
        tet_children[lo:hi] = kids
        tet_parent[offsets[lev + 1]:offsets[lev + 2]] = np.repeat(np.arange(lo, hi), 8)
        tet_fine[lo:hi] = fine_vertices[lev]
        child_diag[lo:hi] = diagonals[lev]
    return dict(
        rest_positions=pos,
        vertex_level=np.concatenate(vertex_level),
        vertex_parent_edge=np.concatenate(parent_edge),
        tets=np.concatenate(level_tets).astype(np.int32),
        level_offsets=offsets,
        tet_level=tet_level,
        tet_parent=tet_parent,
        tet_children=tet_children,
        tet_fine_vertices=tet_fine,
        child_diagonal=child_diag,
    )


# ---------------------------------------------------------------------------- quality

def tet_quality(positions, tets):
    """Per-tet quality: ``(min_dihedral (T,) degrees, aspect_ratio (T,))``.

    Aspect ratio is the longest edge over the smallest altitude times sqrt(2/3)... normalised so a
    regular tet gives 1 (longest edge / (2*sqrt(6)*inradius)).
    """
    p = np.asarray(positions)[np.asarray(tets)]  # (T, 4, 3)
    a, b, c = (p[:, TET_FACES[:, k]] for k in range(3))
    normals = np.cross(b - a, c - a)  # outward for positive tets, (T, 4, 3)
    areas = 0.5 * np.linalg.norm(normals, axis=2)
    n = normals / np.maximum(np.linalg.norm(normals, axis=2, keepdims=True), 1e-300)
    dihedral = []
    for i in range(4):
        for j in range(i + 1, 4):
            cosang = -np.sum(n[:, i] * n[:, j], axis=1)
            dihedral.append(np.degrees(np.arccos(np.clip(cosang, -1.0, 1.0))))
    min_dihedral = np.min(np.stack(dihedral, axis=1), axis=1)
    vol = np.abs(np.einsum("ij,ij->i", p[:, 1] - p[:, 0], np.cross(p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]))) / 6.0
    inradius = 3.0 * vol / np.maximum(np.sum(areas, axis=1), 1e-300)
    edges = np.linalg.norm(p[:, LOCAL_EDGES[:, 0]] - p[:, LOCAL_EDGES[:, 1]], axis=2)
    aspect = np.max(edges, axis=1) / np.maximum(2.0 * np.sqrt(6.0) * inradius, 1e-300)
    return min_dihedral, aspect


def quality_report(tree_like):
    """Per-level quality summary: list of dicts with tets, min dihedral (deg), max/mean aspect."""
    pos, tets, offsets = tree_like.rest_positions, tree_like.tets, tree_like.level_offsets
    out = []
    for lev in range(len(offsets) - 1):
        dih, asp = tet_quality(pos, tets[offsets[lev]:offsets[lev + 1]])
        out.append({"level": lev, "tets": int(offsets[lev + 1] - offsets[lev]),
                    "min_dihedral_deg": float(dih.min()), "max_aspect": float(asp.max()),
                    "mean_aspect": float(asp.mean())})
    return out


# ---------------------------------------------------------------------------- tree file
#
# A tree file is an uncompressed-or-deflated zip (``np.savez_compressed``) of one ``.npy`` member
# per field below plus three JSON strings (``meta``, ``stiffness``, ``simulation``). Reading it
# never trusts the file: the zip directory and each member's .npy header are checked (names,
# dtypes, shapes, sizes, consistency between members) before any array data is decompressed,
# and the decompressed size of each member is the one its header implies.

#: the members of a tree file: name -> (dtype, shape in the symbols V T L R F, unit, description)
MEMBERS = {
    "rest_positions": ("float64", ("V", 3), "m", "rest positions of the vertex pool (all levels)"),
    "vertex_level": ("int8", ("V",), "", "level at which each vertex appears (non-decreasing)"),
    "vertex_parent_edge": ("int32", ("V", 2), "", "the edge whose midpoint a vertex is (-1, -1 on level 0)"),
    "tets": ("int32", ("T", 4), "", "vertex ids of every tet of every level, positively oriented"),
    "level_offsets": ("int64", ("L+1",), "", "first tet of each level; level l+1 has 8x the tets of l"),
    "tet_level": ("int8", ("T",), "", "level of each tet"),
    "tet_parent": ("int32", ("T",), "", "parent tet (-1 on level 0)"),
    "tet_children": ("int32", ("T", 8), "", "the 8 children (-1 on the leaves)"),
    "tet_fine_vertices": ("int32", ("T", 10), "", "the 4 corners and 6 edge midpoints (-1 on the leaves)"),
    "child_diagonal": ("int8", ("T",), "", "octahedron diagonal of the split, 0..2 (-1 on the leaves)"),
    "C": ("float64", ("T", 21), "Pa", "upper triangle of each tet's 6x6 elasticity matrix (Voigt), SPD"),
    "valid_range": ("float64", ("T", 6, 2), "", "[lo, hi] strain amplitude per Voigt basis, lo <= 0 <= hi"),
    "density": ("float64", ("T",), "kg/m^3", "mass density"),
    "youngs": ("float64", ("T",), "Pa", "Young's modulus (for colouring)"),
    "C_bounds_gap": ("float64", ("T",), "", "width of the Voigt-Reuss interval of the leaves under the tet and its "
                                            "same-level vertex neighbours, relative to its C (estimate.bounds_gap); "
                                            "0 on leaves; adaptive fronts keep tets above "
                                            "switching.max_bounds_gap off"),
    "render_positions": ("float64", ("R", 3), "m", "render mesh vertices"),
    "render_faces": ("int32", ("F", 3), "", "render mesh triangles"),
    "render_tet": ("int32", ("R", "L"), "", "tet holding each render vertex, per level"),
    "render_bary": ("float64", ("R", "L", 4), "", "barycentric coordinates in that tet"),
    "meta": ("str", (), "", 'JSON {"format", "version", "content_hash"}'),
    "stiffness": ("str", (), "", "JSON stiffness description (the scene schema's stiffness)"),
    "simulation": ("str", (), "", "JSON simulation block (the scene schema's simulation; optional)"),
}
#: members a file may lack (older files): name -> default (None: derived from the other arrays at load)
OPTIONAL_MEMBERS = {"simulation": "{}", "C_bounds_gap": None}
#: members a version-1 file lacks; its content hash was taken without them
_ADDED_IN_2 = ("C_bounds_gap",)
#: the array fields of :class:`TetTree`, in file order
_ARRAYS = [name for name, spec in MEMBERS.items() if spec[0] != "str"]
#: longest JSON string member, characters
MAX_JSON_CHARS = 1 << 20
#: tolerances of the structural checks, relative to the body's bounding-box diagonal
MIDPOINT_TOL = 1e-9
EMBED_RECONSTRUCT_TOL = 1e-6
EMBED_OUTSIDE_TOL = 1e-5   # 10x embedding.OUTSIDE_TOL
BARY_SUM_TOL = 1e-9
#: the stored bounds gap against the one recomputed from C (eigenvalues: LAPACK builds may differ in rounding)
BOUNDS_GAP_TOL = 1e-9
#: a finite valid-range bound is a strain amplitude; estimation samples lie in (-0.5, 1)
VALID_RANGE_MAX = 1.0

# On disk the per-tet C is stored as its 21 upper-triangle entries (float32 would lose the
# 1e-6 recovery guarantee, so we keep float64 but halve the size by symmetry).
_TRIU = np.triu_indices(6)


def member_rows():
    """Documentation rows (``schema.docs.Row``) of the tree file's members."""
    from .schema.docs import Row
    return [Row(name, dtype, "(" + ", ".join(map(str, shape)) + ")" if shape else "scalar", unit, "", desc)
            for name, (dtype, shape, unit, desc) in MEMBERS.items()]


def save_tree(tree: TetTree, path) -> str:
    """Write ``tree`` to ``path`` (.npz, compressed). Returns the content hash written.

    What is written is what :func:`load_tree` reads back: arrays of another dtype are cast to the
    file's (:data:`MEMBERS`) where the cast is exact (``int64`` tets within int32's range,
    ``float32`` arrays widened), ``C`` is stored as its upper triangle, and the result is checked
    with :func:`validate_tree` first, so a tree the loader would refuse (an invalid simulation
    block, a dtype no exact cast gives, ``float32`` positions whose midpoints are off) is refused
    here with one line (:class:`TreeFileError`) naming the member, and nothing is written. Only
    ``C_bounds_gap`` is not recomputed here (the costly part; the loader checks it).

    The casts are made on the copy written, never on ``tree``; its ``content_hash`` is set to the
    hash written when that is the hash of its own content (nothing had to be cast), else left as is.
    """
    saved, casts = _canonical_copy(tree)
    path = Path(path)
    try:
        validate_tree(saved, where=f"cannot save {path}", derived=False)   # load_tree recomputes the gap
    except TreeFileError as exc:
        cast = [f"{name} from {a} to {b}" for name, (a, b) in casts.items() if a != b]
        if not cast:
            raise
        raise TreeFileError(f"{exc} (after casting {', '.join(cast)})") from None
    saved.content_hash = saved.compute_hash()
    arrays = {}
    for name in _ARRAYS:
        arrays[name] = np.ascontiguousarray(getattr(saved, name))
    arrays["C"] = arrays["C"][:, _TRIU[0], _TRIU[1]]
    meta = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "content_hash": saved.content_hash}
    arrays["meta"] = np.array(json.dumps(meta))
    arrays["stiffness"] = np.array(saved.stiffness)
    arrays["simulation"] = np.array(saved.simulation)
    check_regular_output(path, "the tree file", streams=True)  # a FIFO or /dev/null is written into, not replaced
    # written beside and renamed: a crash, a full disk or Ctrl-C never leaves a truncated file or a .part
    write_atomic(path, lambda fh: np.savez_compressed(fh, **arrays))
    if not casts:
        tree.content_hash = saved.content_hash
    return saved.content_hash


def _canonical_copy(tree):
    """Return ``(copy, casts)``: ``tree`` as :func:`load_tree` will read it back from a file.

    Each array of another dtype than the file's is cast where no value changes (a safe cast, or
    integers within the file dtype's range); others are kept for :func:`validate_tree` to refuse.
    ``C`` is rebuilt from its upper triangle (what the file stores). ``casts``: the arrays of the
    copy that differ from ``tree``'s, name -> (dtype before, dtype after; the same for a ``C``
    made symmetric), so ``tree``'s own hash is the copy's only when it is empty.
    """
    from dataclasses import replace

    changes, casts = {}, {}
    for name in _ARRAYS:
        a = getattr(tree, name)
        want = np.dtype(MEMBERS[name][0])
        if not isinstance(a, np.ndarray) or a.dtype == want or a.dtype.kind not in "iuf":
            continue
        exact = np.can_cast(a.dtype, want, "safe")
        if not exact and a.dtype.kind in "iu" and want.kind in "iu":
            info = np.iinfo(want)
            exact = a.size == 0 or (int(a.min()) >= info.min and int(a.max()) <= info.max)
        if exact:
            changes[name] = a.astype(want)
            casts[name] = (str(a.dtype), str(want))
    C = changes.get("C", tree.C)
    if isinstance(C, np.ndarray) and C.ndim == 3 and C.shape[1:] == (6, 6) and C.dtype == np.float64:
        packed = C[:, _TRIU[0], _TRIU[1]]
        sym = np.empty_like(C)
        sym[:, _TRIU[0], _TRIU[1]] = packed
        sym[:, _TRIU[1], _TRIU[0]] = packed
        if not np.array_equal(sym, C, equal_nan=True):
            changes["C"] = sym
            casts.setdefault("C", ("float64", "float64"))
    return replace(tree, **changes), casts


def _fail(where, member, index, msg):
    idx = "" if index is None else "[" + ", ".join(str(int(i)) for i in np.atleast_1d(index)) + "]"
    raise TreeFileError(f"{where}: '{member}'{idx}: {msg}")


class _Member:
    """A member's directory entry and .npy header (shape, dtype), read without its data."""

    def __init__(self, info, version, shape, fortran, dtype, header_len):
        self.info, self.version, self.shape, self.fortran = info, version, shape, fortran
        self.dtype, self.header_len = dtype, header_len


def _read_header(zf, info, where, name):
    try:
        with zf.open(info) as fh:
            version = np.lib.format.read_magic(fh)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
            elif version == (2, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(fh)
            else:
                raise ValueError(f"unsupported .npy version {version}")
            return _Member(info, version, shape, fortran, dtype, fh.tell())
    except TreeFileError:
        raise
    except Exception as exc:  # zlib, CRC, header syntax: all "this member is damaged"
        why = exc_text(exc, 120)
        _fail(where, name, None, f"not a readable .npy array (corrupt or truncated: {why})")


def _expected_dtype(name):
    spec = MEMBERS[name][0]
    return None if spec == "str" else np.dtype(spec)


def _check_headers(members, where, max_leaves):
    """Shapes, dtypes and sizes of every member from the headers alone; returns the dimensions."""
    from .schema.limits import MAX_LEAVES_ENV, default_max_leaves
    for name, m in members.items():
        expected = _expected_dtype(name)
        if m.dtype.hasobject:
            _fail(where, name, None, "holds Python objects (refused: a tree file holds plain arrays)")
        if expected is None:
            if m.dtype.kind != "U" or m.shape != ():
                _fail(where, name, None, f"must be a text scalar, got dtype {m.dtype} shape {m.shape}")
            if m.dtype.itemsize // 4 > MAX_JSON_CHARS:
                _fail(where, name, None, f"is {m.dtype.itemsize // 4} characters long (limit {MAX_JSON_CHARS})")
        elif m.dtype.newbyteorder("=") != expected.newbyteorder("=") or m.dtype.kind != expected.kind:
            _fail(where, name, None, f"has dtype {m.dtype}, expected {expected} (no other dtype is read)")
        data_bytes = int(np.prod(m.shape, dtype=object)) * m.dtype.itemsize
        if m.info.file_size != m.header_len + data_bytes:
            _fail(where, name, None, f"the zip directory says {m.info.file_size} bytes, its header (shape "
                                     f"{m.shape}, {m.dtype}) means {m.header_len + data_bytes}")
    dims = {}
    for name in _ARRAYS:
        if name not in members:  # an older file's optional member, derived after validation
            continue
        shape = members[name].shape
        spec = MEMBERS[name][1]
        if len(shape) != len(spec):
            _fail(where, name, None, f"has shape {shape}, expected ({', '.join(map(str, spec))})")
        for size, sym in zip(shape, spec):
            if isinstance(sym, int):
                ok = size == sym
            elif sym == "L+1":
                ok = dims.setdefault("L", size - 1) == size - 1
            else:
                ok = dims.setdefault(sym, size) == size
            if not ok:
                want = ", ".join(str(dims.get(s, s)) if not isinstance(s, int) and s != "L+1"
                                 else str(dims["L"] + 1) if s == "L+1" else str(s) for s in spec)
                _fail(where, name, None, f"has shape {shape}, expected ({want}) to match the other members")
    limit = default_max_leaves() if max_leaves is None else int(max_leaves)
    V, T, L, R, F = (dims[k] for k in "VTLRF")
    from .scene import MAX_LEVELS
    if not 1 <= L <= MAX_LEVELS + 1:
        _fail(where, "level_offsets", None, f"says {L} levels; a tree has 1..{MAX_LEVELS + 1}")
    # 8-subdivision: T = base (8^L - 1) / 7 tets over L levels, base 8^(L-1) of them leaves (checked in full later)
    leaves = -(-T * 7 * 8 ** (L - 1) // (8 ** L - 1))
    if T < 1 or leaves > limit:
        _fail(where, "tets", None, f"holds {T} tets over {L} levels, {leaves} of them leaves; the leaf limit is "
                                   f"{limit} (--max-leaves N or ${MAX_LEAVES_ENV} raises it)")
    if V < 4 or V > 4 * T + 4:
        _fail(where, "rest_positions", None, f"holds {V} vertices for {T} tets")
    if R < 3 or F < 1:
        _fail(where, "render_positions" if R < 3 else "render_faces", None,
              f"the render mesh is empty ({R} vertices, {F} faces); a tree file needs one")
    if R > 50_000_000 or F > 100_000_000:
        _fail(where, "render_faces", None, f"the render mesh is too large ({R} vertices, {F} faces)")
    return dims


def _read_member(zf, m, where, name):
    try:
        with zf.open(m.info) as fh:
            arr = np.lib.format.read_array(fh, allow_pickle=False)
    except Exception as exc:  # CRC and zlib errors inside a damaged member
        _fail(where, name, None, f"is corrupt or truncated ({exc_text(exc, 120)})")
    if arr.shape != m.shape or arr.dtype != m.dtype:  # pragma: no cover - read_array keeps both
        _fail(where, name, None, "changed while it was read")
    if arr.dtype.kind == "U":
        return str(arr.item())
    if not arr.dtype.isnative:
        arr = arr.astype(arr.dtype.newbyteorder("="))  # the one cast read: byte order
    return np.ascontiguousarray(arr)


def _json_member(text, where, name):
    try:
        value = json.loads(text)
    except (ValueError, RecursionError) as exc:
        _fail(where, name, None, f"is not valid JSON ({exc_text(exc, 80)})")
    if not isinstance(value, dict):
        _fail(where, name, None, f"must be a JSON object, got {type(value).__name__}")
    return value


def _check_meta(meta, where):
    from .schema.tree import TreeMeta
    from .schema.types import one_line, pd
    if meta.get("format") != FORMAT_NAME:
        raise TreeFileError(f"{where}: format is {meta.get('format')!r}, expected {FORMAT_NAME!r}; "
                            f"not a tree file")
    if meta.get("version") not in READABLE_VERSIONS or isinstance(meta.get("version"), bool):
        raise TreeFileError(f"{where}: tree file version {meta.get('version')!r} is not supported (this build reads "
                            f"versions {', '.join(map(str, READABLE_VERSIONS))}); rebuild it with tet-adaptive build")
    try:
        return TreeMeta.validate(meta)
    except pd.ValidationError as exc:
        raise TreeFileError(f"{where}: 'meta': {one_line(exc, 'meta', meta)}") from None


def load_tree(path, validate=True, max_leaves=None) -> TetTree:
    """Read a tree file; raises :class:`TreeFileError` (one line, naming member and index).

    Only a regular file is opened; the zip directory and the members' headers are checked before
    any data is decompressed (unknown members refused, each member's decompressed size fixed by
    its shape and dtype, the members' shapes consistent, at most twice ``max_leaves`` tets); then
    every array is validated (:func:`validate_tree`) and the content hash compared.
    """
    from .schema.files import open_regular
    where = str(path)
    fh = open_regular(path, "tree file", TreeFileError)
    try:
        try:
            zf = zipfile.ZipFile(fh)
            infos = zf.infolist()
        except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, OSError, ValueError, NotImplementedError) as exc:
            other = _other_file_kind(fh, where)
            raise TreeFileError(other or f"{where}: not a readable tree file (corrupt or truncated: "
                                         f"{exc_text(exc, 120)})") from None
        with zf:
            return _load_zip(zf, infos, where, validate, max_leaves)
    finally:
        fh.close()


def _other_file_kind(fh, where):
    """Say what the file open in ``fh`` is when it is a known kind that is no tree file (an MCAP recording), else None.

    The words ``tet-adaptive info`` uses, so ``info``, ``run`` and the node's ``tree_file`` say the same.
    """
    from .record.reader import MCAP_MAGIC
    try:
        fh.seek(0)
        head = fh.read(len(MCAP_MAGIC))
    except (OSError, ValueError):
        return None
    if head == MCAP_MAGIC:
        return (f"{where} is an MCAP recording, not a tree file: summarise it with `tet-adaptive report {where}`; "
                f"a tree file is the .npz tet-adaptive build writes")
    return None


def _load_zip(zf, infos, where, validate, max_leaves):
    entries = {}
    for info in infos:
        name = info.filename
        member = name[:-4] if name.endswith(".npy") else None
        if member not in MEMBERS:
            raise TreeFileError(f"{where}: unknown member {name!r} (a tree file holds only "
                                f"{', '.join(MEMBERS)}); not read")
        if member in entries:
            raise TreeFileError(f"{where}: member {name!r} appears twice in the zip directory")
        if info.flag_bits & 0x1:
            raise TreeFileError(f"{where}: member {name!r} is encrypted")
        if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
            raise TreeFileError(f"{where}: member {name!r} uses compression method {info.compress_type} "
                                f"(only stored or deflated)")
        entries[member] = info
    if "meta" not in entries:
        raise TreeFileError(f"{where}: missing or unreadable 'meta' record; not a tree file")
    # meta first: a file of another format or version says so, whatever else it holds
    members = {"meta": _read_header(zf, entries["meta"], where, "meta")}
    m = members["meta"]
    if m.dtype.kind != "U" or m.shape != () or m.dtype.itemsize // 4 > MAX_JSON_CHARS \
            or m.info.file_size != m.header_len + m.dtype.itemsize:
        raise TreeFileError(f"{where}: missing or unreadable 'meta' record; not a tree file")
    meta = _check_meta(_json_member(_read_member(zf, m, where, "meta"), where, "meta"), where)
    optional = [k for k in OPTIONAL_MEMBERS if meta.version == 1 or k not in _ADDED_IN_2]
    missing = [k for k in MEMBERS if k not in entries and k not in optional]
    if missing:
        raise TreeFileError(f"{where}: missing arrays {missing}")
    if meta.version == 1:
        newer = [k for k in _ADDED_IN_2 if k in entries]
        if newer:
            raise TreeFileError(f"{where}: a version-1 tree file cannot hold {newer} (added in version 2)")
    for name, info in entries.items():
        if name != "meta":
            members[name] = _read_header(zf, info, where, name)
    _check_headers(members, where, max_leaves)
    data = {name: _read_member(zf, m, where, name) for name, m in members.items() if name != "meta"}
    packed = data["C"]
    C = np.empty((packed.shape[0], 6, 6))
    C[:, _TRIU[0], _TRIU[1]] = packed
    C[:, _TRIU[1], _TRIU[0]] = packed
    data["C"] = C
    texts = {name: data.get(name, OPTIONAL_MEMBERS.get(name)) for name in ("stiffness", "simulation")}
    derive = [name for name in _ARRAYS if name not in data]  # an older file's: computed from the rest
    for name in derive:
        data[name] = np.zeros(len(data["tets"]))
    tree = TetTree(**{name: data[name] for name in _ARRAYS}, stiffness=texts["stiffness"],
                   simulation=texts["simulation"], content_hash=meta.content_hash)
    if derive and not validate:
        try:
            tree.C_bounds_gap = tree_bounds_gap(tree)
        except (ValueError, IndexError, np.linalg.LinAlgError) as exc:
            raise TreeFileError(f"{where}: cannot derive 'C_bounds_gap' of a version-1 file: {exc_text(exc, 120)} "
                                f"(load it with validation to find what is wrong)") from None
    if validate:
        validate_tree(tree, where=where, derive=derive)
        actual = tree.compute_hash(without=_ADDED_IN_2 if meta.version == 1 else ())
        if actual != tree.content_hash:
            raise TreeFileError(f"{where}: content hash mismatch (file says {tree.content_hash[:12]}, "
                                f"contents give {actual[:12]}): the file was modified or damaged")
    return tree


# ---------------------------------------------------------------------------- validation

def tree_bounds_gap(tree: TetTree) -> np.ndarray:
    """``estimate.bounds_gap`` of a tree's tets (T,), from its ``C`` and rest volumes."""
    from .estimate import bounds_gap
    return bounds_gap(tree.level_offsets, tree.tet_parent, tree.tets, tree.C, tree.rest_volumes())


def validate_tree(tree: TetTree, where="tree", derive=(), derived=True) -> None:
    """Check every array of a tree completely; raises :class:`TreeFileError` naming member and index.

    - dtypes and shapes exactly as :data:`MEMBERS` says, the members' sizes consistent;
    - structure: levels 8x apart and consistent with ``level_offsets``; vertices ordered by
      level, each new vertex the midpoint of an edge of lower-level vertices; parents and
      children inverse of each other; each parent's 10 local vertices its corners and edge
      midpoints, its children exactly the split its diagonal names; tets positively oriented;
    - physics: positions finite and within 1e4 m; ``C`` finite, at most 1e16 Pa, symmetric
      and positive definite; density and Young's modulus within the schema's bounds;
      ``valid_range`` with lo <= 0 <= hi, finite bounds within [-1, 1];
    - the render embedding: faces in range, each render vertex's tet a child of its tet one
      level up, barycentrics summing to 1 that reproduce the vertex, inside its tet (within
      1e-5 of the body's size);
    - the stiffness description and simulation block valid under the scene schema, and the
      material consistent with them: the leaves' C, Young's modulus and density what the
      description gives, the parents' density and Young's modulus the volume averages of their
      children's, the leaves' valid ranges unbounded;
    - ``C_bounds_gap`` what :func:`tree_bounds_gap` gives from the checked ``C`` (names in
      ``derive``, the members an older file lacks, are filled in with it instead of compared);
      ``derived=False`` skips that recomputation (:func:`save_tree`: it is two thirds of the
      check's time on a big tree, and ``load_tree`` makes it).
    """
    from .schema.geometry import C_MAX_PA, COORD_MAX_M, DENSITY_MAX, DENSITY_MIN, YOUNGS_MAX_PA, YOUNGS_MIN_PA

    def fail(member, index, msg):
        _fail(where, member, index, msg)

    def first(mask):
        hit = np.argwhere(mask)
        return tuple(hit[0]) if len(hit) else None

    # ---- dtypes and shapes
    dims = {}
    for name in _ARRAYS:
        a = getattr(tree, name)
        spec_dtype, spec_shape = np.dtype(MEMBERS[name][0]), MEMBERS[name][1]
        if not isinstance(a, np.ndarray):
            fail(name, None, f"must be an array, got {type(a).__name__}")
        if name == "C":
            spec_shape = ("T", 6, 6)
        if a.dtype != spec_dtype:
            fail(name, None, f"has dtype {a.dtype}, expected {spec_dtype}")
        if a.ndim != len(spec_shape):
            fail(name, None, f"has shape {a.shape}, expected ({', '.join(map(str, spec_shape))})")
        for size, sym in zip(a.shape, spec_shape):
            key = "L" if sym == "L+1" else sym
            size = size - 1 if sym == "L+1" else size
            if isinstance(sym, int) and size != sym or not isinstance(sym, int) and dims.setdefault(key, size) != size:
                fail(name, None, f"has shape {a.shape}, which does not match the other members "
                                 f"({', '.join(f'{k}={v}' for k, v in dims.items())})")
    V, T, L, R = dims["V"], dims["T"], dims["L"], dims["R"]
    if L < 1 or T < 1 or V < 4 or R < 3 or len(tree.render_faces) < 1:
        fail("level_offsets" if L < 1 else "tets" if T < 1 else "rest_positions" if V < 4 else "render_positions",
             None, f"too small: {L} levels, {T} tets, {V} vertices, {R} render vertices, "
                   f"{len(tree.render_faces)} render faces")

    # ---- levels
    offs = tree.level_offsets
    if offs[0] != 0 or offs[-1] != T:
        fail("level_offsets", None, f"{offs.tolist()} must start at 0 and end at the number of tets {T}")
    counts = np.diff(offs)
    for lev in range(L):
        want = counts[0] * 8 ** lev
        if counts[lev] != want or counts[lev] <= 0:
            fail("level_offsets", lev + 1, f"level {lev} has {counts[lev]} tets; 8-subdivision gives "
                                           f"{want} (level 0 has {counts[0]})")
    level_of_tet = np.repeat(np.arange(L, dtype=np.int64), counts)
    bad = first(tree.tet_level != level_of_tet)
    if bad is not None:
        fail("tet_level", bad, f"is {tree.tet_level[bad]}, but level_offsets put tet {bad[0]} in level "
                               f"{level_of_tet[bad]}")
    is_leaf = level_of_tet == L - 1

    # ---- vertices
    pos = tree.rest_positions
    bad = first(~np.isfinite(pos) | (np.abs(pos) > COORD_MAX_M))
    if bad is not None:
        fail("rest_positions", bad, f"{_v(pos[bad])} is non-finite or outside +-{COORD_MAX_M:g} m")
    vl = tree.vertex_level.astype(np.int64)
    bad = first((vl < 0) | (vl >= L))
    if bad is not None:
        fail("vertex_level", bad, f"{vl[bad]} is not a level (0..{L - 1})")
    bad = first(np.diff(vl) < 0)
    if bad is not None:
        fail("vertex_level", bad[0] + 1, "vertices must be ordered by level")
    scale = float(np.linalg.norm(pos.max(axis=0) - pos.min(axis=0)))
    if not scale > 0:
        fail("rest_positions", None, "all vertices coincide")
    pe = tree.vertex_parent_edge.astype(np.int64)
    base = vl == 0
    bad = first(base[:, None] & (pe != -1))
    if bad is not None:
        fail("vertex_parent_edge", bad, f"is {pe[bad]}, a level-0 vertex has no parent edge (-1)")
    new = np.flatnonzero(~base)
    if len(new):
        a, b = pe[new, 0], pe[new, 1]
        bad = first((a < 0) | (a >= V) | (b < 0) | (b >= V) | (a == b))
        if bad is not None:
            fail("vertex_parent_edge", (new[bad[0]],), f"{pe[new[bad[0]]].tolist()} is not an edge of two "
                                                       f"distinct vertices in [0, {V})")
        bad = first(a >= b)
        if bad is not None:
            fail("vertex_parent_edge", (new[bad[0]],), f"{pe[new[bad[0]]].tolist()} must be written lowest id first")
        bad = first((vl[a] >= vl[new]) | (vl[b] >= vl[new]))
        if bad is not None:
            fail("vertex_parent_edge", (new[bad[0]],), f"{pe[new[bad[0]]].tolist()}: the edge's ends must be "
                                                       f"of a lower level than the vertex ({vl[new[bad[0]]]})")
        err = np.abs(pos[new] - 0.5 * (pos[a] + pos[b])).max(axis=1)
        bad = first(err > MIDPOINT_TOL * scale)
        if bad is not None:
            fail("rest_positions", (new[bad[0]],), f"vertex {new[bad[0]]} is not the midpoint of its parent edge "
                                                   f"{pe[new[bad[0]]].tolist()} (off by {err[bad]:.3g} m)")
        key = np.sort(pe[new], axis=1)
        _, first_idx, cnt = np.unique(key, axis=0, return_index=True, return_counts=True)
        if np.any(cnt > 1):
            dup = key[first_idx[np.argmax(cnt > 1)]]
            ids = new[np.flatnonzero(np.all(key == dup, axis=1))]
            fail("vertex_parent_edge", (ids[1],), f"vertices {ids.tolist()} share the parent edge {dup.tolist()}")

    # ---- tets
    tets = tree.tets.astype(np.int64)
    bad = first((tets < 0) | (tets >= V))
    if bad is not None:
        fail("tets", bad, f"vertex id {tets[bad]} is outside [0, {V})")
    bad = first(vl[tets] > level_of_tet[:, None])
    if bad is not None:
        fail("tets", bad, f"a level-{level_of_tet[bad[0]]} tet uses vertex {tets[bad]} of level {vl[tets[bad]]}")
    vols = tet_volumes(pos, tets)
    bad = first(~(vols > 0))
    if bad is not None:
        fail("tets", bad, f"tet {bad[0]} is inverted or degenerate (volume {vols[bad]:.3g} m^3)")

    # ---- parents, children, local vertices, splits
    parent = tree.tet_parent.astype(np.int64)
    lo_parent = np.where(level_of_tet > 0, offs[np.maximum(level_of_tet - 1, 0)], -1)
    hi_parent = np.where(level_of_tet > 0, offs[level_of_tet], 0)
    bad = first(np.where(level_of_tet == 0, parent != -1, (parent < lo_parent) | (parent >= hi_parent)))
    if bad is not None:
        lev = level_of_tet[bad]
        fail("tet_parent", bad, f"is {parent[bad]}; a level-{lev} tet's parent is "
                                + ("-1" if lev == 0 else f"a level-{lev - 1} tet in [{offs[lev - 1]}, {offs[lev]})"))
    kids = tree.tet_children.astype(np.int64)
    bad = first(is_leaf[:, None] & (kids != -1))
    if bad is not None:
        fail("tet_children", bad, f"is {kids[bad]}; a leaf has no children (-1)")
    inner = np.flatnonzero(~is_leaf)
    fine = tree.tet_fine_vertices.astype(np.int64)
    bad = first(is_leaf[:, None] & (fine != -1))
    if bad is not None:
        fail("tet_fine_vertices", bad, f"is {fine[bad]}; a leaf has none (-1)")
    diag = tree.child_diagonal.astype(np.int64)
    bad = first(np.where(is_leaf, diag != -1, (diag < 0) | (diag > 2)))
    if bad is not None:
        fail("child_diagonal", bad, f"is {diag[bad]}; " + ("-1 on a leaf" if is_leaf[bad] else "0, 1 or 2 on a parent"))
    if len(inner):
        k = kids[inner]
        lev = level_of_tet[inner]
        bad = first((k < offs[lev + 1][:, None]) | (k >= offs[lev + 2][:, None]))
        if bad is not None:
            t = inner[bad[0]]
            lv = lev[bad[0]]
            fail("tet_children", (t, bad[1]), f"{k[bad]} is outside level {lv + 1}: the children of a level-{lv} "
                                              f"tet are level-{lv + 1} tets in [{offs[lv + 1]}, {offs[lv + 2]})")
        bad = first(parent[k] != inner[:, None])
        if bad is not None:
            t = inner[bad[0]]
            fail("tet_children", (t, bad[1]), f"child {k[bad]} names {parent[k[bad]]} as its parent, not {t}")
        seen = np.bincount(k.ravel(), minlength=T)[offs[1]:]
        bad = first(seen != 1)
        if bad is not None:
            fail("tet_parent", (offs[1] + bad[0],), f"tet {offs[1] + bad[0]} is the child of {seen[bad]} tets, not 1")
        f = fine[inner]
        bad = first(f[:, :4] != tets[inner])
        if bad is not None:
            fail("tet_fine_vertices", (inner[bad[0]], bad[1]), f"is {f[bad]}; the first 4 are the tet's corners "
                                                               f"{tets[inner[bad[0]]].tolist()}")
        mids = f[:, 4:]
        bad = first((mids < 0) | (mids >= V))
        if bad is not None:
            fail("tet_fine_vertices", (inner[bad[0]], 4 + bad[1]), f"vertex id {mids[bad]} is outside [0, {V})")
        edge = np.sort(tets[inner][:, LOCAL_EDGES], axis=2)                 # (n, 6, 2)
        bad = first(np.any(np.sort(pe[mids], axis=2) != edge, axis=2) | (vl[mids] != lev[:, None] + 1))
        if bad is not None:
            fail("tet_fine_vertices", (inner[bad[0]], 4 + bad[1]), f"vertex {mids[bad]} is not the level-"
                                                                   f"{lev[bad[0]] + 1} midpoint of edge "
                                                                   f"{edge[bad].tolist()}")
        expect = np.take_along_axis(f[:, None, :], CHILD_LOCAL[diag[inner]].reshape(len(inner), -1)[:, None, :],
                                    axis=2).reshape(len(inner), 8, 4)
        bad = first(np.any(tets[k] != expect, axis=2))
        if bad is not None:
            t = inner[bad[0]]
            fail("tet_children", (t, bad[1]), f"child {k[bad]} is {tets[k[bad]].tolist()}, not the split "
                                              f"{expect[bad].tolist()} of diagonal {diag[t]}")

    # ---- material
    C = tree.C
    bad = first(~np.isfinite(C) | (np.abs(C) > C_MAX_PA))
    if bad is not None:
        fail("C", bad, f"{_v(C[bad])} is non-finite or outside +-{C_MAX_PA:g} Pa")
    asym = np.abs(C - np.swapaxes(C, 1, 2)).max(axis=(1, 2))
    bad = first(asym > 1e-9 * np.abs(C).max(axis=(1, 2)))
    if bad is not None:
        fail("C", bad, f"is not symmetric (asymmetry {asym[bad]:.3g} Pa)")
    eig_min = np.linalg.eigvalsh(C)[:, 0]
    bad = first(~(eig_min > 0))
    if bad is not None:
        fail("C", bad, f"tet {bad[0]} is not positive definite (smallest eigenvalue {eig_min[bad]:.3g} Pa)")
    vr = tree.valid_range
    bad = first(np.isnan(vr))
    if bad is not None:
        fail("valid_range", bad, "is NaN")
    bad = first((vr[..., 0] > 0) | (vr[..., 1] < 0))
    if bad is not None:
        fail("valid_range", bad, f"{vr[bad].tolist()} must satisfy lo <= 0 <= hi")
    bad = first(np.isfinite(vr) & (np.abs(vr) > VALID_RANGE_MAX))
    if bad is not None:
        fail("valid_range", bad, f"{_v(vr[bad])} is outside [-1, 1] (a finite bound is a strain amplitude)")
    for name, lo, hi, unit in (("density", DENSITY_MIN, DENSITY_MAX, "kg/m^3"),
                               ("youngs", YOUNGS_MIN_PA, YOUNGS_MAX_PA, "Pa")):
        a = getattr(tree, name)
        bad = first(~((a >= lo) & (a <= hi)))
        if bad is not None:
            fail(name, bad, f"{_v(a[bad])} is outside [{lo:g}, {hi:g}] {unit}")

    # ---- render mesh and its embedding
    rp = tree.render_positions
    bad = first(~np.isfinite(rp) | (np.abs(rp) > COORD_MAX_M))
    if bad is not None:
        fail("render_positions", bad, f"{_v(rp[bad])} is non-finite or outside +-{COORD_MAX_M:g} m")
    faces = tree.render_faces
    bad = first((faces < 0) | (faces >= R))
    if bad is not None:
        fail("render_faces", bad, f"vertex id {faces[bad]} is outside [0, {R})")
    # a closed, consistently wound surface (what build writes: a watertight input surface or the
    # boundary of a tet mesh) uses every edge as often in one direction as in the other
    e = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2).astype(np.int64)
    keys, counts = np.unique(np.concatenate([e[:, 0] * R + e[:, 1], e[:, 1] * R + e[:, 0]]), return_counts=True)
    fwd = np.searchsorted(keys, e[:, 0] * R + e[:, 1])
    n_fwd = np.zeros(len(keys), dtype=np.int64)
    np.add.at(n_fwd, fwd, 1)
    n_rev = counts - n_fwd
    bad = first(n_fwd[fwd] != n_rev[fwd])
    if bad is not None:
        a_, b_ = e[bad[0]]
        fail("render_faces", (bad[0] // 3,), f"the render mesh is not closed: edge {a_}-{b_} is used "
                                             f"{n_fwd[fwd[bad[0]]]} times one way, {n_rev[fwd[bad[0]]]} the other")
    rt = tree.render_tet.astype(np.int64)
    for lev in range(L):
        bad = first((rt[:, lev] < offs[lev]) | (rt[:, lev] >= offs[lev + 1]))
        if bad is not None:
            fail("render_tet", (bad[0], lev), f"is {rt[bad[0], lev]}, not a level-{lev} tet "
                                              f"[{offs[lev]}, {offs[lev + 1]})")
        if lev:
            bad = first(parent[rt[:, lev]] != rt[:, lev - 1])
            if bad is not None:
                fail("render_tet", (bad[0], lev), f"tet {rt[bad[0], lev]} is not a child of the level-{lev - 1} "
                                                  f"tet {rt[bad[0], lev - 1]} that holds the vertex")
    rb = tree.render_bary
    bad = first(~np.isfinite(rb))
    if bad is not None:
        fail("render_bary", bad, "is not finite")
    bad = first(np.abs(rb.sum(axis=2) - 1.0) > BARY_SUM_TOL)
    if bad is not None:
        fail("render_bary", bad, f"sums to {rb[bad].sum():.12g}, not 1")
    x = pos[tets[rt]]                                                      # (R, L, 4, 3)
    err = np.linalg.norm(np.einsum("rlk,rlkd->rld", rb, x) - rp[:, None, :], axis=2)
    bad = first(err > EMBED_RECONSTRUCT_TOL * scale)
    if bad is not None:
        fail("render_bary", bad, f"does not reproduce render vertex {bad[0]} (off by {err[bad]:.3g} m)")
    # signed distance to each face plane = barycentric * the height over that face
    heights = 3.0 * vols[rt][..., None] / _face_areas(x)
    outside = -(rb * heights).min(axis=2)
    bad = first(outside > EMBED_OUTSIDE_TOL * scale)
    if bad is not None:
        fail("render_tet", bad, f"render vertex {bad[0]} lies {outside[bad]:.3g} m outside the level-{bad[1]} tet "
                                f"{rt[bad]} that claims it")

    # ---- the embedded descriptions, by the scene schema
    from .schema.scene import Stiffness
    from .schema.simulation import Simulation
    from .schema.types import one_line, pd
    described = {}
    for name, model in (("stiffness", Stiffness), ("simulation", Simulation)):
        text = getattr(tree, name)
        if not isinstance(text, str) or len(text) > MAX_JSON_CHARS:
            fail(name, None, f"must be a JSON text of at most {MAX_JSON_CHARS} characters")
        value = _json_member(text, where, name)
        try:
            described[name] = model.validate(value)
        except pd.ValidationError as exc:
            fail(name, None, one_line(exc, name, value))
        except (TypeError, ValueError) as exc:
            fail(name, None, f"{name}: {exc}")
    _check_material(tree, json.loads(tree.stiffness), described["stiffness"], vols, is_leaf, fail, first)

    # ---- what the run time derives from C, recomputed (same arithmetic on the same arrays)
    if not derived and "C_bounds_gap" not in derive:
        return
    gap = tree_bounds_gap(tree)
    if "C_bounds_gap" in derive:
        tree.C_bounds_gap = gap
    else:
        stored = tree.C_bounds_gap
        bad = first(~(np.abs(stored - gap) <= BOUNDS_GAP_TOL * (1.0 + gap)))
        if bad is not None:
            fail("C_bounds_gap", bad, f"is {_v(stored[bad])}, but the leaves' Voigt-Reuss gap under this tet's C "
                                      f"is {_v(gap[bad])}")


#: leaves are recomputed from the stiffness description in chunks of this many (bounds memory)
_LEAF_CHUNK = 16384
#: relative tolerance of recomputed material values (the same arithmetic; rounding order aside)
MATERIAL_RTOL = 1e-12


def _check_material(tree, description, model, vols, is_leaf, fail, first):
    """Check that the material arrays agree with the stiffness description and with each other.

    Leaves: density is the description's, ``C`` and Young's modulus are what the description gives
    at the 5 sample points (``build.leaf_material``; not for a voxel grid, whose file need not be
    on this machine), and the valid range is unbounded. Parents: density and Young's modulus are
    the volume averages of their children's.
    """
    offs = tree.level_offsets
    leaf_lo = int(offs[-2])
    bad = first(tree.density[leaf_lo:] != model.density)
    if bad is not None:
        i = leaf_lo + bad[0]
        fail("density", (i,), f"{_v(tree.density[i])} kg/m^3, but the stiffness description says {model.density:g}")
    vr = tree.valid_range[leaf_lo:]
    bad = first((vr[..., 0] != -np.inf) | (vr[..., 1] != np.inf))
    if bad is not None:
        fail("valid_range", (leaf_lo + bad[0], bad[1]), f"{vr[bad].tolist()}: a leaf's range is unbounded [-inf, inf]")
    if model.kind != "voxel":
        from .build import leaf_material
        from .material import stiffness_from_dict
        fn = stiffness_from_dict(description)
        for lo in range(leaf_lo, len(tree.tets), _LEAF_CHUNK):
            hi = min(lo + _LEAF_CHUNK, len(tree.tets))
            C, E, _ = leaf_material(fn, tree.rest_positions, tree.tets[lo:hi])
            scale = np.abs(C).max(axis=(1, 2))[:, None, None]
            bad = first(np.abs(tree.C[lo:hi] - C) > MATERIAL_RTOL * scale)
            if bad is not None:
                i = (lo + bad[0], bad[1], bad[2])
                fail("C", i, f"{_v(tree.C[i])} Pa, but the stiffness description gives {_v(C[bad])} for this leaf")
            bad = first(np.abs(tree.youngs[lo:hi] - E) > MATERIAL_RTOL * np.abs(E))
            if bad is not None:
                fail("youngs", (lo + bad[0],), f"{_v(tree.youngs[lo + bad[0]])} Pa, but the stiffness description "
                                               f"gives {_v(E[bad])} for this leaf")
    inner = np.flatnonzero(~is_leaf)
    if len(inner):
        kids = tree.tet_children[inner].astype(np.int64)
        w = vols[kids]
        for name in ("density", "youngs"):
            a = getattr(tree, name)
            mean = np.sum(w * a[kids], axis=1) / np.sum(w, axis=1)
            bad = first(np.abs(a[inner] - mean) > MATERIAL_RTOL * np.abs(mean))
            if bad is not None:
                t = inner[bad[0]]
                fail(name, (t,), f"{_v(a[t])}, but the volume average of its children is {_v(mean[bad])}")


def _v(x):
    """Format a number of an array for a message: ``nan``, ``1e+290``, ``-3.5``."""
    return repr(float(x))


def _face_areas(x):
    """Areas (..., 4) of the faces opposite each vertex of tets x (..., 4, 3)."""
    out = []
    for i in range(4):
        a, b, c = (x[..., j, :] for j in range(4) if j != i)
        out.append(0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=-1))
    return np.stack(out, axis=-1)
