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

from .errors import TreeFileError
from .mesh.topology import TET_FACES, tet_volumes

FORMAT_NAME = "tet_adaptive_tree"
FORMAT_VERSION = 1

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
        """Number of levels L (level 0 = base, L-1 = leaves)."""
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
        """The stiffness description as a dict."""
        return json.loads(self.stiffness)

    def compute_hash(self) -> str:
        """sha256 over every array and the stiffness description (hex)."""
        h = hashlib.sha256()
        for f in fields(self):
            if f.name == "content_hash":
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

_FIELD_SPECS = {
    # name: (dtype kind, ndim, trailing shape)
    "rest_positions": ("f", 2, (3,)),
    "vertex_level": ("i", 1, ()),
    "vertex_parent_edge": ("i", 2, (2,)),
    "tets": ("i", 2, (4,)),
    "level_offsets": ("i", 1, ()),
    "tet_level": ("i", 1, ()),
    "tet_parent": ("i", 1, ()),
    "tet_children": ("i", 2, (8,)),
    "tet_fine_vertices": ("i", 2, (10,)),
    "child_diagonal": ("i", 1, ()),
    "C": ("f", 3, (6, 6)),
    "valid_range": ("f", 3, (6, 2)),
    "density": ("f", 1, ()),
    "youngs": ("f", 1, ()),
    "render_positions": ("f", 2, (3,)),
    "render_faces": ("i", 2, (3,)),
    "render_tet": ("i", 2, None),
    "render_bary": ("f", 3, None),
}

# On disk the per-tet C is stored as its 21 upper-triangle entries (float32 would lose the
# 1e-6 recovery guarantee, so we keep float64 but halve the size by symmetry).
_TRIU = np.triu_indices(6)


def save_tree(tree: TetTree, path) -> str:
    """Write ``tree`` to ``path`` (.npz, compressed). Returns the content hash written."""
    tree.content_hash = tree.compute_hash()
    arrays = {}
    for name in _FIELD_SPECS:
        arrays[name] = np.ascontiguousarray(getattr(tree, name))
    arrays["C"] = arrays["C"][:, _TRIU[0], _TRIU[1]]
    meta = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "content_hash": tree.content_hash}
    arrays["meta"] = np.array(json.dumps(meta))
    arrays["stiffness"] = np.array(tree.stiffness)
    arrays["simulation"] = np.array(tree.simulation)
    path = Path(path)
    tmp = path.with_name(path.name + ".part")
    with open(tmp, "wb") as fh:  # write then rename so a crash never leaves a truncated file
        np.savez_compressed(fh, **arrays)
    tmp.replace(path)
    return tree.content_hash


def load_tree(path, validate=True) -> TetTree:
    """Read a tree file; raises :class:`TreeFileError` saying exactly what is wrong with it."""
    path = Path(path)
    if not path.exists():
        raise TreeFileError(f"{path}: no such tree file")
    try:
        with np.load(path, allow_pickle=False) as npz:
            data = {k: npz[k] for k in npz.files}
    except (zipfile.BadZipFile, EOFError, OSError, ValueError) as exc:
        raise TreeFileError(f"{path}: not a readable tree file (corrupt or truncated: {exc})") from None
    except Exception as exc:  # zlib errors and friends inside a damaged member
        raise TreeFileError(f"{path}: not a readable tree file (corrupt or truncated: {exc})") from None
    try:
        meta = json.loads(str(data["meta"]))
    except (KeyError, ValueError):
        raise TreeFileError(f"{path}: missing or unreadable 'meta' record; not a tree file") from None
    if meta.get("format") != FORMAT_NAME:
        raise TreeFileError(f"{path}: format is {meta.get('format')!r}, expected {FORMAT_NAME!r}")
    if meta.get("version") != FORMAT_VERSION:
        raise TreeFileError(f"{path}: tree file version {meta.get('version')} is not supported "
                            f"(this build reads version {FORMAT_VERSION}); rebuild it with tet-adaptive build")
    missing = [k for k in list(_FIELD_SPECS) + ["stiffness"] if k not in data]
    if missing:
        raise TreeFileError(f"{path}: missing arrays {missing}")
    packed = data["C"]
    if packed.ndim != 2 or packed.shape[1] != 21:
        raise TreeFileError(f"{path}: 'C' has shape {packed.shape}, expected (T, 21)")
    C = np.empty((packed.shape[0], 6, 6))
    C[:, _TRIU[0], _TRIU[1]] = packed
    C[:, _TRIU[1], _TRIU[0]] = packed
    data["C"] = C
    kwargs = {name: data[name] for name in _FIELD_SPECS}
    tree = TetTree(**kwargs, stiffness=str(data["stiffness"]), simulation=str(data.get("simulation", "{}")),
                   content_hash=meta.get("content_hash", ""))
    if validate:
        validate_tree(tree, where=str(path))
        actual = tree.compute_hash()
        if actual != tree.content_hash:
            raise TreeFileError(f"{path}: content hash mismatch (file says {tree.content_hash[:12]}, "
                                f"contents give {actual[:12]}): the file was modified or damaged")
    return tree


def validate_tree(tree: TetTree, where="tree") -> None:
    """Check shapes, dtypes, index ranges, finiteness, orientation and SPD of ``C``.

    Raises :class:`TreeFileError` with the first problem found, naming the field.
    """
    def fail(msg):
        raise TreeFileError(f"{where}: {msg}")

    for name, (kind, ndim, trailing) in _FIELD_SPECS.items():
        a = getattr(tree, name)
        if not isinstance(a, np.ndarray) or a.ndim != ndim:
            fail(f"'{name}' must be a {ndim}-D array, got shape {getattr(a, 'shape', None)}")
        if a.dtype.kind not in (kind, "u" if kind == "i" else kind):
            fail(f"'{name}' has dtype {a.dtype}, expected {'float' if kind == 'f' else 'integer'}")
        if trailing is not None and a.shape[1:] != trailing:
            fail(f"'{name}' has shape {a.shape}, expected (*, {', '.join(map(str, trailing))})")
        if kind == "f" and not np.all(np.isfinite(a) | (name == "valid_range")):
            bad = np.argwhere(~np.isfinite(a))[0].tolist()
            fail(f"'{name}' holds a non-finite value at index {bad}")
    V, T = len(tree.rest_positions), len(tree.tets)
    offs = tree.level_offsets
    L = len(offs) - 1
    if L < 1 or offs[0] != 0 or offs[-1] != T or np.any(np.diff(offs) <= 0):
        fail(f"'level_offsets' {offs.tolist()} must rise from 0 to the number of tets {T}")
    for name, n in (("vertex_level", V), ("vertex_parent_edge", V), ("tet_level", T), ("tet_parent", T),
                    ("tet_children", T), ("tet_fine_vertices", T), ("child_diagonal", T), ("C", T),
                    ("valid_range", T), ("density", T), ("youngs", T)):
        if len(getattr(tree, name)) != n:
            fail(f"'{name}' has {len(getattr(tree, name))} rows, expected {n}")
    if tree.tets.min() < 0 or tree.tets.max() >= V:
        fail(f"'tets' holds vertex ids outside [0, {V})")
    for name, arr in (("tet_parent", tree.tet_parent), ("tet_children", tree.tet_children)):
        if arr.min() < -1 or arr.max() >= T:
            fail(f"'{name}' holds tet ids outside [-1, {T})")
    if tree.vertex_parent_edge.min() < -1 or tree.vertex_parent_edge.max() >= V:
        fail(f"'vertex_parent_edge' holds vertex ids outside [-1, {V})")
    if np.any(np.isnan(tree.valid_range)):
        fail("'valid_range' holds NaN")
    vols = tree.rest_volumes()
    if np.any(vols <= 0):
        i = int(np.flatnonzero(vols <= 0)[0])
        fail(f"tet {i} is inverted or degenerate (volume {vols[i]:.3g} m^3)")
    if np.any(tree.density <= 0):
        fail("'density' must be positive")
    sym_err = np.abs(tree.C - np.swapaxes(tree.C, 1, 2)).max()
    if sym_err > 1e-9 * np.abs(tree.C).max():
        fail(f"'C' is not symmetric (max asymmetry {sym_err:.3g} Pa)")
    eig_min = np.linalg.eigvalsh(tree.C)[:, 0]
    if np.any(eig_min <= 0):
        i = int(np.argmin(eig_min))
        fail(f"'C' of tet {i} is not positive definite (smallest eigenvalue {eig_min[i]:.3g} Pa)")
    R = len(tree.render_positions)
    if tree.render_tet.shape != (R, L) or tree.render_bary.shape != (R, L, 4):
        fail(f"render embedding has shapes {tree.render_tet.shape}, {tree.render_bary.shape}; "
             f"expected ({R}, {L}) and ({R}, {L}, 4)")
    if R and (tree.render_faces.min() < 0 or tree.render_faces.max() >= R):
        fail(f"'render_faces' holds vertex ids outside [0, {R})")
    for lev in range(L):
        ids = tree.render_tet[:, lev]
        if R and (ids.min() < offs[lev] or ids.max() >= offs[lev + 1]):
            fail(f"'render_tet' level {lev} points at tets outside that level")
    for name in ("stiffness", "simulation"):
        try:
            json.loads(getattr(tree, name))
        except ValueError:
            fail(f"'{name}' is not valid JSON")
