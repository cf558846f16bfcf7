"""Quadratic (10-node, T10) tets, pinned or on an adaptive front: coarse tets that bend without locking.

A constant-strain tet is too stiff in bending (``bench/quadratic_coarse.py``: linear level 1 of
the inhomogeneous cantilevers sags 0.85 of the finest level, level 0 0.56-0.82). Every non-leaf tet
of the tree stores 10 local vertices (``tree.tet_fine_vertices``: its corners, then its edge
midpoints in the order of :data:`~tet_adaptive_ros.tree.LOCAL_EDGES`), the corners of its 8
children; a T10 on them has linear strain and carries bending. ``simulation.element: quadratic``
steps a front of elements (a pinned level, or an adaptive front of several levels) as T10s over
the vertices of their children: the simulator's layout is the children's (their lumped masses,
1/32 of the element's mass on a corner and 7/48 on a midpoint, close to HRZ's 1/36 and 4/27;
handles, ground, render and outputs interpolate on the children, piecewise linear between the
nodes), and :func:`advance` computes the elements' forces in rate classes (in vectorized float32 blocks
of 32 elements, :func:`_chunk_forces_blocked`). Where elements of two
levels meet, the fine side's extra vertices hang on the coarse element's quadratic face
(:func:`hanging_weights`); the switching reads :func:`face_jumps` and :func:`quadratic_bend`
(``front.update_front``), and per-level rows (:class:`ElementTables`) make a switch a gather.

Each element integrates St. Venant-Kirchhoff (Green strain, ``S = C (E + beta dE/dt)``, the
kernels' Kelvin-Voigt damping) at the 4 points of the symmetric degree-2 rule, each with the
``C`` of the leaf holding it, so an inhomogeneity finer than the element is sampled, not
averaged. Arrays (nE elements, n compact vertices): ``nodes`` (nE, 10) compact ids, ``grads``
(nE, 4, 10, 3) [1/m] shape-function gradients at rest, ``weights`` (nE, 4) [m^3], ``C`` (nE, 4, 6, 6)
[Pa]; Voigt order and engineering shear of :mod:`tet_adaptive_ros.material`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from ..tree import LOCAL_EDGES
from .atomics import fetch_add
from .kernels import (_DONE, _FORCES, _HANG_FORCES, _HANG_PLACE, _INTEGRATE, _STEP, PARALLEL_MIN_VERTICES, _abs_max6,
                      _chunk_bounds, _claim, _due_depth, _enter_pass, _largest, _max, _nan_inf, _start_schedule,
                      _task_chunks, _zeroed_scratch)
from .loads import ground_contact
from .model import front_row_across

#: the symmetric 4-point rule on a tet (exact for quadratics): barycentric points (4, 4), equal weights
_GA, _GB = 0.5854101966249685, 0.1381966011250105
GAUSS4 = np.full((4, 4), _GB) + np.eye(4) * (_GA - _GB)
# a force pass of fewer firing elements is one task (one thread): 32 elements' 128 points cost about
# what the linear kernel's PARALLEL_MIN_TETS tets do (a few us), where a second thread starts to pay
PARALLEL_MIN_ELEMENTS = 32
_AS = _GB        # L_k at a point is _AS, or _AS + _AQ at the point's own corner
_AQ = _GA - _GB
_FM = {"contract"}  # FMA contraction only: no reassociation, so a cached kernel gives the bits of a fresh one
# Voigt component r is the tensor's (VOIGT_I[r], VOIGT_J[r]) (numba reads them as constants)
VOIGT_I = np.array([0, 1, 2, 1, 0, 0])
VOIGT_J = np.array([0, 1, 2, 2, 2, 1])
# MIDPOINT[i, j]: the local node at the midpoint of corners i and j (-1 on the diagonal)
MIDPOINT = -np.ones((4, 4), dtype=np.int64)
for _e, (_i, _j) in enumerate(LOCAL_EDGES):
    MIDPOINT[_i, _j] = MIDPOINT[_j, _i] = 4 + _e
_EDGE_I = np.ascontiguousarray(LOCAL_EDGES[:, 0])
_EDGE_J = np.ascontiguousarray(LOCAL_EDGES[:, 1])


def barycentric_gradients(X):
    """Barycentric gradients (E, 4, 3) [1/m] and volumes (E,) [m^3] of tets with corners X (E, 4, 3)."""
    X = np.asarray(X, dtype=np.float64)
    Dm = np.stack([X[:, 1] - X[:, 0], X[:, 2] - X[:, 0], X[:, 3] - X[:, 0]], axis=2)  # columns: edges
    inv = np.linalg.inv(Dm)                                                           # rows: grad L1..L3
    return np.concatenate([-inv.sum(axis=1, keepdims=True), inv], axis=1), np.abs(np.linalg.det(Dm)) / 6.0


def barycentric_coordinates(X, points):
    """Barycentric coordinates (E, Q, 4) of points (E, Q, 3) [m] in tets with corners X (E, 4, 3)."""
    grads, _ = barycentric_gradients(X)
    L = np.einsum("ead,eqd->eqa", grads, np.asarray(points) - np.asarray(X)[:, None, 0, :])
    L[..., 0] += 1.0
    return L


def t10_gradients(L, grads):
    """Shape-function gradients (E, Q, 10, 3) [1/m] of T10 at barycentric points L (E, Q, 4).

    ``grads`` (E, 4, 3) are the corners' barycentric gradients. Nodes: corners ``L_i (2 L_i - 1)``,
    then edge midpoints ``4 L_i L_j`` in the order of :data:`~tet_adaptive_ros.tree.LOCAL_EDGES`
    (the order of ``tree.tet_fine_vertices``).
    """
    corner = (4.0 * L - 1.0)[..., None] * grads[:, None, :, :]
    i, j = LOCAL_EDGES[:, 0], LOCAL_EDGES[:, 1]
    mid = 4.0 * (L[..., j, None] * grads[:, None, i, :] + L[..., i, None] * grads[:, None, j, :])
    return np.concatenate([corner, mid], axis=2)


def point_leaves(X, tets, below, points):
    """Global id (E, Q) of the leaf among ``below`` (E, k) that holds each of points (E, Q, 3) [m].

    The leaf where the point's smallest barycentric coordinate is largest (inside: >= 0).
    """
    Xl = X[tets[below]]                                                    # (E, k, 4, 3)
    gl, _ = barycentric_gradients(Xl.reshape(-1, 4, 3))
    gl = gl.reshape(below.shape + (4, 3))
    L = np.einsum("ekad,ekqd->ekqa", gl, points[:, None, :, :] - Xl[:, :, None, 0, :])
    L[..., 0] += 1.0
    return np.take_along_axis(below, np.argmax(L.min(axis=3), axis=1), axis=1)


def leaves_below(tree, level):
    """Global leaf ids (E, k) below each tet of ``level``, in leaf order; k = 8^(finest - level)."""
    finest = tree.n_levels - 1
    ids = np.arange(tree.level_offsets[level], tree.level_offsets[level + 1], dtype=np.int64)
    leaves = np.arange(tree.level_offsets[finest], tree.level_offsets[finest + 1], dtype=np.int64)
    owner = leaves.copy()
    for _ in range(finest - level):
        owner = tree.tet_parent[owner]
    order = np.argsort(owner, kind="stable")
    per = len(leaves) // max(len(ids), 1)
    if per * len(ids) != len(leaves) or not np.array_equal(owner[order][::per], ids):
        raise ValueError(f"level {level}'s tets do not each hold {per} leaves")
    return leaves[order].reshape(len(ids), per)


@dataclass
class QuadraticElements:
    """T10 elements of a front (one level or several), over their children's layout (see the module docstring)."""

    element_tets: np.ndarray   # (nE,) int32 global ids of the elements' tets
    nodes: np.ndarray          # (nE, 10) int32 compact vertex ids of the layout
    grads: np.ndarray          # (nE, 4, 10, 3) [1/m] shape-function gradients at the Gauss points, at rest
    weights: np.ndarray        # (nE, 4) [m^3] Gauss weights (a quarter of the volume each)
    C: np.ndarray              # (nE, 4, 6, 6) [Pa] the C of the leaf holding each point
    node_mass: np.ndarray      # (nE, 10) [kg] the element's own share of its nodes' lumped masses
    corner_grads: np.ndarray   # (nE, 4, 3) [1/m] the corners' barycentric gradients (what the kernel reads)
    lame: np.ndarray           # (nE, 4, 2) [Pa] (lambda, mu) of each point's C where it is isotropic
    isotropic: np.ndarray      # (nE,) bool: all four points isotropic (the kernel streams lame, not C)


@dataclass
class ElementTable:
    """The T10 data of every tet of one level (row ``t - start`` is tet ``t``): what an element front gathers.

    The arrays of :class:`QuadraticElements` for all nT tets of the level, with ``fine`` (nT, 10)
    pool vertex ids of their nodes instead of compact ones, and ``omega`` (nT,) [rad/s] each
    element's highest frequency on its own (:func:`max_frequencies`).
    """

    level: int
    start: int                 # global id of the level's first tet
    fine: np.ndarray           # (nT, 10) int64 pool ids of the nodes (tree.tet_fine_vertices)
    grads: np.ndarray
    weights: np.ndarray
    C: np.ndarray
    node_mass: np.ndarray
    corner_grads: np.ndarray
    lame: np.ndarray
    isotropic: np.ndarray
    omega: np.ndarray


def level_table(model, level):
    """Build the :class:`ElementTable` of tree level ``level`` (each of its tets a T10 on its children's corners)."""
    tree = model.tree
    if not 0 <= level < tree.n_levels - 1:
        raise ValueError(f"quadratic elements need a level with finer vertices (0..{tree.n_levels - 2}), got {level}")
    ids = np.arange(tree.level_offsets[level], tree.level_offsets[level + 1], dtype=np.int32)
    fine = tree.tet_fine_vertices[ids]
    X = tree.rest_positions
    corners = X[fine[:, :4]]
    grads, vol = barycentric_gradients(corners)
    points = np.einsum("qa,ead->eqd", GAUSS4, corners)
    C = tree.C[point_leaves(X, tree.tets, leaves_below(tree, level), points)]
    G = t10_gradients(barycentric_coordinates(corners, points), grads)
    # the element's share of its nodes' masses: the children's lumped masses, a quarter of each
    # child's on each of its corners (a corner is in one child, a midpoint in four or more)
    kids = tree.tet_children[ids]
    node_mass = np.zeros((len(ids), 10))
    for k in range(8):
        child_fine = tree.tets[kids[:, k]]                                 # (nT, 4) pool ids
        share = (tree.density[kids[:, k]] * barycentric_gradients(X[child_fine])[1] / 4.0)[:, None]
        node_mass += (fine[:, :, None] == child_fine[:, None, :]).sum(axis=2) * share
    lam, mu = C[..., 0, 1], C[..., 3, 3]
    iso_C = np.zeros_like(C)
    iso_C[..., :3, :3] = lam[..., None, None]
    for a in range(3):
        iso_C[..., a, a] += 2.0 * mu
        iso_C[..., 3 + a, 3 + a] = mu
    isotropic = np.all(np.abs(C - iso_C) <= 1e-12 * np.abs(C[..., :1, :1]), axis=(1, 2, 3))
    table = ElementTable(level, int(tree.level_offsets[level]), fine,
                         np.ascontiguousarray(G), np.repeat(vol[:, None] / 4.0, 4, axis=1), np.ascontiguousarray(C),
                         node_mass, np.ascontiguousarray(grads), np.ascontiguousarray(np.stack([lam, mu], axis=-1)),
                         isotropic, np.zeros(len(ids)))
    table.omega = max_frequencies(table)
    return table


class ElementTables:
    """The :class:`ElementTable` of each level a front of T10 elements has used, built on first use.

    An adaptive front of quadratic tets changes every few frames; its elements are gathered
    from these rows (:meth:`gather`), so that a switch costs a gather, not a build (a build
    samples the leaves under every Gauss point and solves an eigenvalue problem per element).
    """

    def __init__(self, model):
        self.model = model
        self._tables = {}

    def table(self, level):
        """Return the :class:`ElementTable` of ``level`` (built now if it was not)."""
        if level not in self._tables:
            self._tables[level] = level_table(self.model, level)
        return self._tables[level]

    def _rows(self, element_tets):
        """Split global tets (nE,) by level: ``[(positions (k,), ElementTable, its rows (k,)), ...]``."""
        levels = self.model.tree.tet_level[element_tets]
        parts = []
        for lev in np.unique(levels):
            sel = np.flatnonzero(levels == lev)
            t = self.table(int(lev))
            parts.append((sel, t, element_tets[sel] - t.start))
        return parts

    def _stack(self, parts, n, name, shape, dtype=np.float64):
        """Gather field ``name`` (rows of ``shape``) of the tables' rows in ``parts`` into an (n,) + shape array."""
        out = np.empty((n,) + shape, dtype=dtype)
        for sel, t, rows in parts:
            out[sel] = getattr(t, name)[rows]
        return out

    def gather_omega(self, element_tets):
        """Highest frequency (nE,) [rad/s] of each of the elements ``element_tets`` (nE,) on its own."""
        element_tets = np.asarray(element_tets, dtype=np.int64)
        return self._stack(self._rows(element_tets), len(element_tets), "omega", ())

    def gather(self, element_tets, layout):
        """Return the :class:`QuadraticElements` of global tets ``element_tets`` (nE,) over ``layout``.

        The layout must hold every node (it is the layout of the elements' children).
        """
        element_tets = np.asarray(element_tets, dtype=np.int32)
        parts = self._rows(element_tets)
        n = len(element_tets)
        nodes = layout.local_of[self._stack(parts, n, "fine", (10,), np.int64)]
        if (nodes < 0).any():
            raise ValueError("the layout does not hold every node of the quadratic elements")

        def take(name, shape, dtype=np.float64):
            return self._stack(parts, n, name, shape, dtype)

        return QuadraticElements(element_tets=element_tets, nodes=np.ascontiguousarray(nodes, dtype=np.int32),
                                 grads=take("grads", (4, 10, 3)), weights=take("weights", (4,)),
                                 C=take("C", (4, 6, 6)), node_mass=take("node_mass", (10,)),
                                 corner_grads=take("corner_grads", (4, 3)), lame=take("lame", (4, 2)),
                                 isotropic=take("isotropic", (), np.bool_))


@njit(nogil=True, cache=True, fastmath=_FM)
def _strain_at(x, nodes, corner_grads, e, lam, xa, g, B, F, rate, out):
    """Green strain (Voigt, engineering shear) of element e at barycentric point lam (4,) into out (6,).

    F = sum_k lam_k B_k from the element's corner matrices (:func:`_corner_sums`); xa (10, 3),
    g (4, 3), B (4, 3, 3), F (3, 3) and rate (6,) are scratch.
    """
    for a in range(10):
        for d in range(3):
            xa[a, d] = x[nodes[e, a], d]
    for i in range(4):
        for c in range(3):
            g[i, c] = corner_grads[e, i, c]
    _corner_sums(xa, g, B)
    for d in range(3):
        for c in range(3):
            F[d, c] = lam[0] * B[0, d, c] + lam[1] * B[1, d, c] + lam[2] * B[2, d, c] + lam[3] * B[3, d, c]
    _green(F, F, out, rate)


@njit(nogil=True, cache=True)
def _face_jumps(element_tets, nodes, corner_grads, x, tets, rest, face_neighbors, owner, pos_of, out):
    lam = np.empty(4)
    ea = np.empty(6)
    eb = np.empty(6)
    xa = np.empty((10, 3))
    g = np.empty((4, 3))
    B = np.empty((4, 3, 3))
    F = np.empty((3, 3))
    rate = np.empty(6)
    for i in range(element_tets.shape[0]):
        t = element_tets[i]
        for f in range(4):
            j = front_row_across(t, f, face_neighbors, owner, pos_of)
            if j < 0:
                continue
            # the centroid of face f (opposite corner f) at rest, as each side's barycentric point
            p0 = 0.0
            p1 = 0.0
            p2 = 0.0
            for c in range(4):
                if c != f:
                    p0 += rest[tets[t, c], 0] / 3.0
                    p1 += rest[tets[t, c], 1] / 3.0
                    p2 += rest[tets[t, c], 2] / 3.0
            for side in range(2):
                e = i if side == 0 else j
                X0 = tets[element_tets[e], 0]
                d0 = p0 - rest[X0, 0]
                d1 = p1 - rest[X0, 1]
                d2 = p2 - rest[X0, 2]
                total = 0.0
                for c in range(1, 4):
                    lam[c] = corner_grads[e, c, 0] * d0 + corner_grads[e, c, 1] * d1 + corner_grads[e, c, 2] * d2
                    total += lam[c]
                lam[0] = 1.0 - total
                _strain_at(x, nodes, corner_grads, e, lam, xa, g, B, F, rate, ea if side == 0 else eb)
            size = 0.0
            for r in range(6):
                size += (ea[r] - eb[r]) ** 2
            size = np.sqrt(size)
            if size != size:
                size = np.inf
            out[i] = max(out[i], size)
            out[j] = max(out[j], size)


def face_jumps(model, elements, x, owner, pos_of):
    """Largest strain jump (nE,) across each element's faces to the elements beside it (Green strain, Voigt norm).

    A T10's strain is linear inside it and jumps across its faces where the field is not
    resolved: each element and its neighbour across a face are evaluated at the face's rest
    centroid (the finer side's face where the levels differ), and both take the jump. x (n, 3)
    [m] compact positions; owner (T,) the element holding each tet (:func:`front.front_owner`
    of ``elements.element_tets``), pos_of (T,) each element's row (-1 elsewhere). NaN counts as inf.
    """
    out = np.zeros(len(elements.element_tets))
    _face_jumps(elements.element_tets, elements.nodes, elements.corner_grads, np.ascontiguousarray(x, dtype=np.float64),
                model.tets, model.rest_positions, model.face_neighbors, owner, pos_of, out)
    return out


#: the weights of a hanging vertex's 5 nodes: its edge's ends, then the parallel edge of the coarse
#: element (end, midpoint, end): the midpoint of a chord of a quadratic field is the chord's
#: midpoint less 1/8 of the field's second difference along the parallel edge of the same length
HANG_WEIGHTS = np.array([0.5, 0.5, -0.125, 0.25, -0.125])


def hanging_weights(model, layout):
    """Nodes (h, 5) int32 (compact) and weights (h, 5) that place a quadratic layout's hanging vertices.

    A vertex that hangs on an edge (p, q) of a child of a coarser T10 element lies on that
    element's face, where its field is quadratic: the vertex goes to the field's value at the
    edge's midpoint, ``(p + q) / 2 - (u - 2 m + v) / 8`` with (u, m, v) the element's edge
    parallel to (p, q) with spacing |pq| (the coarse edge through p and q when one is the
    other's edge midpoint, else the edge the two midpoints face), so the fine side meets the
    coarse one without a gap. Where that edge is not on the layout the weights are the plain
    midpoint's (the linear layout's). Rows follow ``layout.hang`` (coarsest first).
    """
    tree = model.tree
    pe = tree.vertex_parent_edge.astype(np.int64)
    V = len(pe)
    has = np.flatnonzero(pe[:, 0] >= 0)
    keys = np.minimum(pe[has, 0], pe[has, 1]) * V + np.maximum(pe[has, 0], pe[has, 1])
    order = np.argsort(keys)
    keys, mids = keys[order], has[order]
    local_of = layout.local_of
    p = layout.active[layout.hang_a].astype(np.int64)
    q = layout.active[layout.hang_b].astype(np.int64)
    pp, pq = pe[p], pe[q]
    half_q = (pq == p[:, None]).any(axis=1)          # q is the midpoint of an edge through p
    half_p = (pp == q[:, None]).any(axis=1)
    u = np.where(half_q, pq[:, 0], np.where(half_p, pp[:, 0], -1))
    v = np.where(half_q, pq[:, 1], np.where(half_p, pp[:, 1], -1))
    m = np.where(half_q, q, np.where(half_p, p, -1))
    # two midpoints: of edges (a, b) and (a, c) sharing a; the parallel edge is (b, c)
    inner = ~(half_q | half_p) & (pp[:, 0] >= 0) & (pq[:, 0] >= 0)
    for i in range(2):
        for j in range(2):
            share = inner & (pp[:, i] == pq[:, j])
            u = np.where(share, pp[:, 1 - i], u)
            v = np.where(share, pq[:, 1 - j], v)
    key = np.minimum(u, v) * V + np.maximum(u, v)
    at = np.clip(np.searchsorted(keys, key), 0, len(keys) - 1)  # a quadratic layout has two levels or more
    found = (u >= 0) & (v >= 0) & (keys[at] == key)
    m = np.where(inner, np.where(found, mids[at], -1), m)
    g = np.stack([p, q, u, m, v], axis=1)
    ok = (g >= 0).all(axis=1)
    nodes = np.where(ok[:, None], local_of[np.maximum(g, 0)], -1)
    ok &= (nodes >= 0).all(axis=1)
    nodes = np.where(ok[:, None], nodes, np.stack([layout.hang_a, layout.hang_b] + [layout.hang_a] * 3, axis=1))
    weights = np.where(ok[:, None], HANG_WEIGHTS, [0.5, 0.5, 0.0, 0.0, 0.0])
    return np.ascontiguousarray(nodes, dtype=np.int32), np.ascontiguousarray(weights, dtype=np.float64)


def field_at(model, elements_tets, points, positions):
    """Values (k, 3) of the T10 fields of tets ``elements_tets`` (k,) at the rest positions of vertices ``points`` (k,).

    positions (V, 3) the nodes' values over the vertex pool (positions or velocities).
    """
    return _fields_at(model, np.asarray(elements_tets, dtype=np.int64), np.asarray(points)[:, None], positions)[:, 0]


def _fields_at(model, tets, points, positions):
    """Values (k, Q, 3) of the T10 fields of tets (k,) at the rest positions of vertices points (k, Q).

    Each tet's barycentric gradients are taken once for its Q points.
    """
    tree = model.tree
    nodes = tree.tet_fine_vertices[tets]                                                    # (k, 10)
    X = tree.rest_positions
    L = barycentric_coordinates(X[nodes[:, :4]], X[points])                                 # (k, Q, 4)
    i, j = LOCAL_EDGES[:, 0], LOCAL_EDGES[:, 1]
    N = np.concatenate([L * (2.0 * L - 1.0), 4.0 * L[..., i] * L[..., j]], axis=2)          # (k, Q, 10)
    return np.einsum("kqa,kad->kqd", N, positions[nodes])


def quadratic_bend(model, parents, positions):
    """Farthest (P,) [m] of each parent's children's edge-midpoint vertices from the parent's T10 field.

    parents (P,) global ids of tets whose 8 children are T10 elements; positions (V, 3) [m] the
    pool. What coarsening the children into the parent moves at once: the children's midpoint
    nodes (the vertices two levels below the parent) leave, and the parent's quadratic field,
    from its 10 nodes, takes their place. NaN where a position is NaN.
    """
    tree = model.tree
    parents = np.asarray(parents, dtype=np.int64)
    if len(parents) == 0:
        return np.zeros(0)
    points = tree.tet_fine_vertices[tree.tet_children[parents]][:, :, 4:].reshape(len(parents), 48)   # (P, 48)
    field = _fields_at(model, parents, points, positions)
    return np.sqrt(((positions[points] - field) ** 2).sum(axis=2)).max(axis=1)


def strain_matrix(grads):
    """Voigt strain-displacement matrices (..., 6, 3n) [1/m] from shape-function gradients (..., n, 3).

    Columns are node k's x, y, z at 3 k, 3 k + 1, 3 k + 2.
    """
    grads = np.asarray(grads, dtype=np.float64)
    B = np.zeros(grads.shape[:-2] + (6, 3 * grads.shape[-2]))
    for a in range(3):
        B[..., a, a::3] = grads[..., a]
    for row, (a, b) in zip((3, 4, 5), ((1, 2), (0, 2), (0, 1))):
        B[..., row, a::3] = grads[..., b]
        B[..., row, b::3] = grads[..., a]
    return B


def point_stiffness(weights, grads, C):
    """Small-strain stiffness (E, 3n, 3n) [N/m] of elements from their quadrature points.

    weights (E, Q) [m^3], shape-function gradients (E, Q, n, 3) [1/m] and C (E, Q, 6, 6) [Pa] at
    the points; dofs 3 a + d.
    """
    B = strain_matrix(grads)
    return np.einsum("eq,eqai,eqab,eqbj->eij", weights, B, C, B, optimize=True)


def element_stiffness(elements):
    """Small-strain stiffness (nE, 30, 30) [N/m] of each element at rest (dofs 3 a + d)."""
    return point_stiffness(elements.weights, elements.grads, elements.C)


def max_frequencies(elements):
    """Highest angular frequency [rad/s] (nE,) of each element on its own, at rest.

    ``omega^2`` the largest eigenvalue of the element's stiffness over its own share of the lumped
    masses (the element eigenvalue theorem puts the assembled system's at or below the largest).
    """
    scale = 1.0 / np.sqrt(np.repeat(elements.node_mass, 3, axis=1))
    K = element_stiffness(elements) * scale[:, :, None] * scale[:, None, :]
    return np.sqrt(np.linalg.eigvalsh(K)[:, -1])


def stable_steps(omega, kelvin_voigt, cfl):
    """Largest stable step [s] (nE,) of elements of highest frequencies omega (nE,) [rad/s]: ``cfl`` times the bound.

    The central-difference bound with Kelvin-Voigt damping ``kelvin_voigt`` [s] of :func:`front.stable_steps`.
    """
    zeta = 0.5 * kelvin_voigt * omega
    return cfl * (2.0 / omega) * (np.sqrt(1.0 + zeta * zeta) - zeta)


@njit(nogil=True, cache=True, fastmath=_FM, inline="always")
def _deformation(xa, va, grads, e, q, F, Fd):
    """F = sum_a x_a grad_a^T and its rate from the velocities, at Gauss point q of element e, into F, Fd (3, 3)."""
    for i in range(3):
        for j in range(3):
            F[i, j] = 0.0
            Fd[i, j] = 0.0
    for a in range(10):
        for i in range(3):
            for j in range(3):
                F[i, j] += xa[a, i] * grads[e, q, a, j]
                Fd[i, j] += va[a, i] * grads[e, q, a, j]


@njit(nogil=True, cache=True, fastmath=_FM, inline="always")
def _green(F, Fd, E, Ed):
    """Green strain 0.5 (F^T F - I) and its rate 0.5 (Fd^T F + F^T Fd) into E, Ed (6,), Voigt, engineering shear."""
    for r in range(6):
        i = VOIGT_I[r]
        j = VOIGT_J[r]
        c = 0.0
        cd = 0.0
        for m in range(3):
            c += F[m, i] * F[m, j]
            cd += Fd[m, i] * F[m, j] + F[m, i] * Fd[m, j]
        if i == j:
            E[r] = 0.5 * (c - 1.0)
            Ed[r] = 0.5 * cd
        else:
            E[r] = c
            Ed[r] = cd


@njit(nogil=True, cache=True, fastmath=_FM, inline="always")
def _corner_sums(xa, g, B):
    """B (4, 3, 3): the corner matrices of F = sum_k L_k B_k from node values xa (10, 3), corner gradients g (4, 3).

    ``B_k = 4 x_k g_k^T - sum_i x_i g_i^T + 4 sum_{i != k} x_m(ik) g_i^T``: the T10 gradient
    ``F = sum_a x_a grad N_a^T`` is linear in the barycentric coordinates L.
    """
    for d in range(3):
        for c in range(3):
            s = xa[0, d] * g[0, c] + xa[1, d] * g[1, c] + xa[2, d] * g[2, c] + xa[3, d] * g[3, c]
            for k in range(4):
                acc = 4.0 * xa[k, d] * g[k, c] - s
                for i in range(4):
                    if i != k:
                        acc += 4.0 * xa[MIDPOINT[i, k], d] * g[i, c]
                B[k, d, c] = acc


@njit(nogil=True, cache=True, fastmath=_FM)
def _chunk_forces(lo, hi, nodes, corner_grads, weights, C, lame, isotropic, beta, x, v, buf, strain_out, scale):
    """Add ``scale`` times the elastic forces of elements lo..hi-1 into buf (n, 3); return the peak strain.

    The scalar float64 loop, for any C: :func:`_chunk_forces_blocked` runs it on blocks holding an
    anisotropic element, and the tests check the blocked pass against it. buf is kept zeroed by
    the caller; scale is 2^r for elements of rate class r (their impulse).

    Each element's Voigt strain at its Gauss point of largest strain magnitude goes to strain_out;
    the peak is the largest magnitude, NaN counted as inf. F is linear in the barycentric
    coordinates, so an element's corner matrices (:func:`_corner_sums`) give F and its rate at
    each point as ``GB sum_k B_k + (GA - GB) B_q``, and its node forces come from the points'
    ``P = F S`` in the same way (``Q_k = sum_q L_k(q) P_q``: a corner takes ``-(4 Q_i - sum_q
    P_q) g_i``, a midpoint ``-4 (Q_j g_i + Q_i g_j)``), summed before one scatter an element.
    """
    xa = np.empty((10, 3))
    va = np.empty((10, 3))
    g = np.empty((4, 3))
    B = np.empty((4, 3, 3))
    Bd = np.empty((4, 3, 3))
    Pq = np.empty((4, 3, 3))  # w P at each point
    Q = np.empty((4, 3, 3))
    fa = np.empty((10, 3))
    a_s = _AS            # weight of sum_k B_k at a point
    a_q = _AQ            # and of the point's own B_q
    peak = 0.0
    for e in range(lo, hi):
        for a in range(10):
            k = nodes[e, a]
            for d in range(3):
                xa[a, d] = x[k, d]
                va[a, d] = v[k, d]
        for a in range(4):
            for d in range(3):
                g[a, d] = corner_grads[e, a, d]
        _corner_sums(xa, g, B)
        _corner_sums(va, g, Bd)
        best = -1.0
        for q in range(4):
            f00 = a_s * (B[0, 0, 0] + B[1, 0, 0] + B[2, 0, 0] + B[3, 0, 0]) + a_q * B[q, 0, 0]
            f01 = a_s * (B[0, 0, 1] + B[1, 0, 1] + B[2, 0, 1] + B[3, 0, 1]) + a_q * B[q, 0, 1]
            f02 = a_s * (B[0, 0, 2] + B[1, 0, 2] + B[2, 0, 2] + B[3, 0, 2]) + a_q * B[q, 0, 2]
            f10 = a_s * (B[0, 1, 0] + B[1, 1, 0] + B[2, 1, 0] + B[3, 1, 0]) + a_q * B[q, 1, 0]
            f11 = a_s * (B[0, 1, 1] + B[1, 1, 1] + B[2, 1, 1] + B[3, 1, 1]) + a_q * B[q, 1, 1]
            f12 = a_s * (B[0, 1, 2] + B[1, 1, 2] + B[2, 1, 2] + B[3, 1, 2]) + a_q * B[q, 1, 2]
            f20 = a_s * (B[0, 2, 0] + B[1, 2, 0] + B[2, 2, 0] + B[3, 2, 0]) + a_q * B[q, 2, 0]
            f21 = a_s * (B[0, 2, 1] + B[1, 2, 1] + B[2, 2, 1] + B[3, 2, 1]) + a_q * B[q, 2, 1]
            f22 = a_s * (B[0, 2, 2] + B[1, 2, 2] + B[2, 2, 2] + B[3, 2, 2]) + a_q * B[q, 2, 2]
            d00 = a_s * (Bd[0, 0, 0] + Bd[1, 0, 0] + Bd[2, 0, 0] + Bd[3, 0, 0]) + a_q * Bd[q, 0, 0]
            d01 = a_s * (Bd[0, 0, 1] + Bd[1, 0, 1] + Bd[2, 0, 1] + Bd[3, 0, 1]) + a_q * Bd[q, 0, 1]
            d02 = a_s * (Bd[0, 0, 2] + Bd[1, 0, 2] + Bd[2, 0, 2] + Bd[3, 0, 2]) + a_q * Bd[q, 0, 2]
            d10 = a_s * (Bd[0, 1, 0] + Bd[1, 1, 0] + Bd[2, 1, 0] + Bd[3, 1, 0]) + a_q * Bd[q, 1, 0]
            d11 = a_s * (Bd[0, 1, 1] + Bd[1, 1, 1] + Bd[2, 1, 1] + Bd[3, 1, 1]) + a_q * Bd[q, 1, 1]
            d12 = a_s * (Bd[0, 1, 2] + Bd[1, 1, 2] + Bd[2, 1, 2] + Bd[3, 1, 2]) + a_q * Bd[q, 1, 2]
            d20 = a_s * (Bd[0, 2, 0] + Bd[1, 2, 0] + Bd[2, 2, 0] + Bd[3, 2, 0]) + a_q * Bd[q, 2, 0]
            d21 = a_s * (Bd[0, 2, 1] + Bd[1, 2, 1] + Bd[2, 2, 1] + Bd[3, 2, 1]) + a_q * Bd[q, 2, 1]
            d22 = a_s * (Bd[0, 2, 2] + Bd[1, 2, 2] + Bd[2, 2, 2] + Bd[3, 2, 2]) + a_q * Bd[q, 2, 2]
            # Green strain (Voigt, engineering shear) and its rate 0.5 (Fd^T F + F^T Fd)
            e0 = 0.5 * (f00 * f00 + f10 * f10 + f20 * f20 - 1.0)
            e1 = 0.5 * (f01 * f01 + f11 * f11 + f21 * f21 - 1.0)
            e2 = 0.5 * (f02 * f02 + f12 * f12 + f22 * f22 - 1.0)
            e3 = f01 * f02 + f11 * f12 + f21 * f22
            e4 = f00 * f02 + f10 * f12 + f20 * f22
            e5 = f00 * f01 + f10 * f11 + f20 * f21
            r0 = d00 * f00 + d10 * f10 + d20 * f20
            r1 = d01 * f01 + d11 * f11 + d21 * f21
            r2 = d02 * f02 + d12 * f12 + d22 * f22
            r3 = d01 * f02 + d11 * f12 + d21 * f22 + f01 * d02 + f11 * d12 + f21 * d22
            r4 = d00 * f02 + d10 * f12 + d20 * f22 + f00 * d02 + f10 * d12 + f20 * d22
            r5 = d00 * f01 + d10 * f11 + d20 * f21 + f00 * d01 + f10 * d11 + f20 * d21
            mag = max(abs(e0), abs(e1), abs(e2), abs(e3), abs(e4), abs(e5))
            if not (e0 == e0 and e1 == e1 and e2 == e2 and e3 == e3 and e4 == e4 and e5 == e5):
                mag = np.inf
            if mag > best:
                best = mag
                strain_out[e, 0] = e0
                strain_out[e, 1] = e1
                strain_out[e, 2] = e2
                strain_out[e, 3] = e3
                strain_out[e, 4] = e4
                strain_out[e, 5] = e5
            s0 = e0 + beta * r0
            s1 = e1 + beta * r1
            s2 = e2 + beta * r2
            s3 = e3 + beta * r3
            s4 = e4 + beta * r4
            s5 = e5 + beta * r5
            # S = C s (Voigt: xx, yy, zz, yz, xz, xy)
            if isotropic[e]:
                lam = lame[e, q, 0]
                mu = lame[e, q, 1]
                tr = lam * (s0 + s1 + s2)
                S00 = tr + 2.0 * mu * s0
                S11 = tr + 2.0 * mu * s1
                S22 = tr + 2.0 * mu * s2
                S12 = mu * s3
                S02 = mu * s4
                S01 = mu * s5
            else:
                c = C[e, q]
                S00 = c[0, 0] * s0 + c[0, 1] * s1 + c[0, 2] * s2 + c[0, 3] * s3 + c[0, 4] * s4 + c[0, 5] * s5
                S11 = c[1, 0] * s0 + c[1, 1] * s1 + c[1, 2] * s2 + c[1, 3] * s3 + c[1, 4] * s4 + c[1, 5] * s5
                S22 = c[2, 0] * s0 + c[2, 1] * s1 + c[2, 2] * s2 + c[2, 3] * s3 + c[2, 4] * s4 + c[2, 5] * s5
                S12 = c[3, 0] * s0 + c[3, 1] * s1 + c[3, 2] * s2 + c[3, 3] * s3 + c[3, 4] * s4 + c[3, 5] * s5
                S02 = c[4, 0] * s0 + c[4, 1] * s1 + c[4, 2] * s2 + c[4, 3] * s3 + c[4, 4] * s4 + c[4, 5] * s5
                S01 = c[5, 0] * s0 + c[5, 1] * s1 + c[5, 2] * s2 + c[5, 3] * s3 + c[5, 4] * s4 + c[5, 5] * s5
            # P = w F S; z_i = P grad L_i; a node's force is minus its share of the z_i (the corner sums' transpose)
            w = weights[e, q]
            p00 = w * (f00 * S00 + f01 * S01 + f02 * S02)
            p01 = w * (f00 * S01 + f01 * S11 + f02 * S12)
            p02 = w * (f00 * S02 + f01 * S12 + f02 * S22)
            p10 = w * (f10 * S00 + f11 * S01 + f12 * S02)
            p11 = w * (f10 * S01 + f11 * S11 + f12 * S12)
            p12 = w * (f10 * S02 + f11 * S12 + f12 * S22)
            p20 = w * (f20 * S00 + f21 * S01 + f22 * S02)
            p21 = w * (f20 * S01 + f21 * S11 + f22 * S12)
            p22 = w * (f20 * S02 + f21 * S12 + f22 * S22)
            Pq[q, 0, 0] = p00
            Pq[q, 0, 1] = p01
            Pq[q, 0, 2] = p02
            Pq[q, 1, 0] = p10
            Pq[q, 1, 1] = p11
            Pq[q, 1, 2] = p12
            Pq[q, 2, 0] = p20
            Pq[q, 2, 1] = p21
            Pq[q, 2, 2] = p22
        # Q_k = sum_q L_k(q) P_q = GB sum_q P_q + (GA - GB) P_k; the nodes' forces from the Q_k
        for d in range(3):
            for c in range(3):
                ps = Pq[0, d, c] + Pq[1, d, c] + Pq[2, d, c] + Pq[3, d, c]
                for k in range(4):
                    Q[k, d, c] = a_s * ps + a_q * Pq[k, d, c]
                    Pq[k, d, c] = 4.0 * Q[k, d, c] - ps  # now the corner's matrix
        for d in range(3):
            for i in range(4):
                fa[i, d] = -(Pq[i, d, 0] * g[i, 0] + Pq[i, d, 1] * g[i, 1] + Pq[i, d, 2] * g[i, 2])
            for m in range(6):
                i = _EDGE_I[m]
                j = _EDGE_J[m]
                fa[4 + m, d] = -4.0 * (Q[j, d, 0] * g[i, 0] + Q[j, d, 1] * g[i, 1] + Q[j, d, 2] * g[i, 2]
                                       + Q[i, d, 0] * g[j, 0] + Q[i, d, 1] * g[j, 1] + Q[i, d, 2] * g[j, 2])
        for a in range(10):
            k = nodes[e, a]
            for d in range(3):
                buf[k, d] += scale * fa[a, d]
        peak = _max(peak, _nan_inf(best))
    return peak


# The blocked force pass (:func:`_chunk_forces_blocked`): QB elements a block, gathered into a flat
# float32 scratch of rows (a row holds one value of every element of the block) at compile-time
# offsets, so that LLVM vectorizes each stage's loop over the block (8 float32 lanes on AVX2)
# without runtime alias checks. Like the linear kernel, it computes in float32 from float64
# state: the gather forms the nodes' displacements relative to node 0 in float64, so the float32
# displacement gradient H keeps a relative 1e-7 at any strain, Green's strain is taken as
# H + H^T + H^T H (not F^T F - I, which would cancel), and node 0's force is minus the sum of the
# others in float64 (the element's forces sum to zero: momentum). On one core of the 2-core VM a
# block's compute ran 39 / 52 ns a point (undamped / damped) in float32 against 68-77 / 100-112
# in float64; 32 lanes ran 1.2x faster than 16 and as fast as 64.
QB = 32
_QG = 0     # 12 rows: corner gradients g[i, c] at 3 i + c
_QX = 12    # 27 rows: displacement of node a relative to node 0, component d at 3 (a - 1) + d
_QV = 39    # 27 rows: velocity relative to node 0
_QL = 66    # 8 rows: (lambda, mu) of point q at 2 q, 2 q + 1
_QW = 74    # 4 rows: Gauss weights
_QF = 78    # 36 rows: H = F - I at point q, (d, c) at 9 q + 3 d + c
_QD = 114   # 36 rows: dF/dt at point q
_QP = 150   # 36 rows: w P = w F S at point q
_QA = 186   # 27 rows: force on node a >= 1, component d at 3 (a - 1) + d
_QE = 213   # 6 rows: Voigt strain at the point of largest magnitude
_QM = 219   # 1 row: that magnitude, NaN as inf
QROWS = 220
_F32 = np.float32
_AS32 = _F32(_AS)
_AQ32 = _F32(_AQ)
_HALF = _F32(0.5)
_ONE = _F32(1.0)
_TWO = _F32(2.0)
_FOUR = _F32(4.0)
_ZERO = _F32(0.0)


@njit(nogil=True, cache=True, fastmath=_FM, error_model="numpy", inline="always")
def _point_gradient(G, j, src, dst, d, c):
    """Component (d, c) of the node rows' gradient (H, or dF/dt) at the 4 points, into rows dst + 9 q + 3 d + c.

    The node rows src hold values relative to node 0 (node 0's is zero): the corner matrices of
    :func:`_corner_sums` with ``x_0 = 0``.
    """
    B = QB
    g0 = G[(_QG + c) * B + j]
    g1 = G[(_QG + 3 + c) * B + j]
    g2 = G[(_QG + 6 + c) * B + j]
    g3 = G[(_QG + 9 + c) * B + j]
    x1 = G[(src + d) * B + j]
    x2 = G[(src + 3 + d) * B + j]
    x3 = G[(src + 6 + d) * B + j]
    x4 = G[(src + 9 + d) * B + j]
    x5 = G[(src + 12 + d) * B + j]
    x6 = G[(src + 15 + d) * B + j]
    x7 = G[(src + 18 + d) * B + j]
    x8 = G[(src + 21 + d) * B + j]
    x9 = G[(src + 24 + d) * B + j]
    s = x1 * g1 + x2 * g2 + x3 * g3
    # B_k = 4 x_k g_k - sum_i x_i g_i + 4 sum_{i != k} x_m(ik) g_i (midpoints 4..9: 01 02 03 12 13 23)
    b0 = _FOUR * (x4 * g1 + x5 * g2 + x6 * g3) - s
    b1 = _FOUR * (x1 * g1 + x4 * g0 + x7 * g2 + x8 * g3) - s
    b2 = _FOUR * (x2 * g2 + x5 * g0 + x7 * g1 + x9 * g3) - s
    b3 = _FOUR * (x3 * g3 + x6 * g0 + x8 * g1 + x9 * g2) - s
    sb = _AS32 * (b0 + b1 + b2 + b3)
    o = (dst + 3 * d + c) * B + j
    G[o] = sb + _AQ32 * b0
    G[o + 9 * B] = sb + _AQ32 * b1
    G[o + 18 * B] = sb + _AQ32 * b2
    G[o + 27 * B] = sb + _AQ32 * b3


@njit(nogil=True, cache=True, fastmath=_FM, error_model="numpy", inline="always")
def _point_gradients(G, j, src, dst):
    """All 9 components of :func:`_point_gradient` (``src``, ``dst`` literals at every call site)."""
    _point_gradient(G, j, src, dst, 0, 0); _point_gradient(G, j, src, dst, 0, 1); _point_gradient(G, j, src, dst, 0, 2)
    _point_gradient(G, j, src, dst, 1, 0); _point_gradient(G, j, src, dst, 1, 1); _point_gradient(G, j, src, dst, 1, 2)
    _point_gradient(G, j, src, dst, 2, 0); _point_gradient(G, j, src, dst, 2, 1); _point_gradient(G, j, src, dst, 2, 2)


@njit(nogil=True, cache=True, fastmath=_FM, error_model="numpy", inline="always")
def _point_stress(G, j, q, beta, damp, best, b0, b1, b2, b3, b4, b5):
    """Strain, stress and w P = w F S at point q of column j; returns the running best (magnitude, strain (6)).

    ``q`` and ``damp`` are literals at every call site; beta [s] is float32.
    """
    B = QB
    o = (_QF + 9 * q) * B + j
    h00 = G[o]; h01 = G[o + B]; h02 = G[o + 2 * B]
    h10 = G[o + 3 * B]; h11 = G[o + 4 * B]; h12 = G[o + 5 * B]
    h20 = G[o + 6 * B]; h21 = G[o + 7 * B]; h22 = G[o + 8 * B]
    e0 = h00 + _HALF * (h00 * h00 + h10 * h10 + h20 * h20)
    e1 = h11 + _HALF * (h01 * h01 + h11 * h11 + h21 * h21)
    e2 = h22 + _HALF * (h02 * h02 + h12 * h12 + h22 * h22)
    e3 = h12 + h21 + (h01 * h02 + h11 * h12 + h21 * h22)
    e4 = h02 + h20 + (h00 * h02 + h10 * h12 + h20 * h22)
    e5 = h01 + h10 + (h00 * h01 + h10 * h11 + h20 * h21)
    f00 = _ONE + h00; f01 = h01; f02 = h02
    f10 = h10; f11 = _ONE + h11; f12 = h12
    f20 = h20; f21 = h21; f22 = _ONE + h22
    s0 = e0; s1 = e1; s2 = e2; s3 = e3; s4 = e4; s5 = e5
    if damp:
        o = (_QD + 9 * q) * B + j
        d00 = G[o]; d01 = G[o + B]; d02 = G[o + 2 * B]
        d10 = G[o + 3 * B]; d11 = G[o + 4 * B]; d12 = G[o + 5 * B]
        d20 = G[o + 6 * B]; d21 = G[o + 7 * B]; d22 = G[o + 8 * B]
        s0 += beta * (d00 * f00 + d10 * f10 + d20 * f20)
        s1 += beta * (d01 * f01 + d11 * f11 + d21 * f21)
        s2 += beta * (d02 * f02 + d12 * f12 + d22 * f22)
        s3 += beta * (d01 * f02 + d11 * f12 + d21 * f22 + f01 * d02 + f11 * d12 + f21 * d22)
        s4 += beta * (d00 * f02 + d10 * f12 + d20 * f22 + f00 * d02 + f10 * d12 + f20 * d22)
        s5 += beta * (d00 * f01 + d10 * f11 + d20 * f21 + f00 * d01 + f10 * d11 + f20 * d21)
    m = _abs_max6(e0, e1, e2, e3, e4, e5)
    take = m > best
    lam = G[(_QL + 2 * q) * B + j]
    mu = G[(_QL + 2 * q + 1) * B + j]
    tr = lam * (s0 + s1 + s2)
    S00 = tr + _TWO * mu * s0
    S11 = tr + _TWO * mu * s1
    S22 = tr + _TWO * mu * s2
    S12 = mu * s3
    S02 = mu * s4
    S01 = mu * s5
    w = G[(_QW + q) * B + j]
    o = (_QP + 9 * q) * B + j
    G[o] = w * (f00 * S00 + f01 * S01 + f02 * S02)
    G[o + B] = w * (f00 * S01 + f01 * S11 + f02 * S12)
    G[o + 2 * B] = w * (f00 * S02 + f01 * S12 + f02 * S22)
    G[o + 3 * B] = w * (f10 * S00 + f11 * S01 + f12 * S02)
    G[o + 4 * B] = w * (f10 * S01 + f11 * S11 + f12 * S12)
    G[o + 5 * B] = w * (f10 * S02 + f11 * S12 + f12 * S22)
    G[o + 6 * B] = w * (f20 * S00 + f21 * S01 + f22 * S02)
    G[o + 7 * B] = w * (f20 * S01 + f21 * S11 + f22 * S12)
    G[o + 8 * B] = w * (f20 * S02 + f21 * S12 + f22 * S22)
    return (m if take else best, e0 if take else b0, e1 if take else b1, e2 if take else b2,
            e3 if take else b3, e4 if take else b4, e5 if take else b5)


@njit(nogil=True, cache=True, fastmath=_FM, error_model="numpy", inline="always")
def _node_forces(G, j, d):
    """Component d of the forces on nodes 1..9 of column j from the points' w P rows, into the _QA rows.

    ``Q_k = sum_q L_k(q) P_q``: a corner takes ``-(4 Q_i - sum_q P_q) g_i``, a midpoint (i, j)
    ``-4 (Q_j g_i + Q_i g_j)``; node 0's is minus their sum, formed by the scatter.
    """
    B = QB
    g00 = G[(_QG + 0) * B + j]; g01 = G[(_QG + 1) * B + j]; g02 = G[(_QG + 2) * B + j]
    g10 = G[(_QG + 3) * B + j]; g11 = G[(_QG + 4) * B + j]; g12 = G[(_QG + 5) * B + j]
    g20 = G[(_QG + 6) * B + j]; g21 = G[(_QG + 7) * B + j]; g22 = G[(_QG + 8) * B + j]
    g30 = G[(_QG + 9) * B + j]; g31 = G[(_QG + 10) * B + j]; g32 = G[(_QG + 11) * B + j]
    o = (_QP + 3 * d) * B + j
    p00 = G[o]; p01 = G[o + B]; p02 = G[o + 2 * B]
    p10 = G[o + 9 * B]; p11 = G[o + 10 * B]; p12 = G[o + 11 * B]
    p20 = G[o + 18 * B]; p21 = G[o + 19 * B]; p22 = G[o + 20 * B]
    p30 = G[o + 27 * B]; p31 = G[o + 28 * B]; p32 = G[o + 29 * B]
    ps0 = p00 + p10 + p20 + p30
    ps1 = p01 + p11 + p21 + p31
    ps2 = p02 + p12 + p22 + p32
    q00 = _AS32 * ps0 + _AQ32 * p00; q01 = _AS32 * ps1 + _AQ32 * p01; q02 = _AS32 * ps2 + _AQ32 * p02
    q10 = _AS32 * ps0 + _AQ32 * p10; q11 = _AS32 * ps1 + _AQ32 * p11; q12 = _AS32 * ps2 + _AQ32 * p12
    q20 = _AS32 * ps0 + _AQ32 * p20; q21 = _AS32 * ps1 + _AQ32 * p21; q22 = _AS32 * ps2 + _AQ32 * p22
    q30 = _AS32 * ps0 + _AQ32 * p30; q31 = _AS32 * ps1 + _AQ32 * p31; q32 = _AS32 * ps2 + _AQ32 * p32
    o = (_QA + d) * B + j
    G[o] = -((_FOUR * q10 - ps0) * g10 + (_FOUR * q11 - ps1) * g11 + (_FOUR * q12 - ps2) * g12)
    G[o + 3 * B] = -((_FOUR * q20 - ps0) * g20 + (_FOUR * q21 - ps1) * g21 + (_FOUR * q22 - ps2) * g22)
    G[o + 6 * B] = -((_FOUR * q30 - ps0) * g30 + (_FOUR * q31 - ps1) * g31 + (_FOUR * q32 - ps2) * g32)
    G[o + 9 * B] = -_FOUR * (q10 * g00 + q11 * g01 + q12 * g02 + q00 * g10 + q01 * g11 + q02 * g12)    # (0, 1)
    G[o + 12 * B] = -_FOUR * (q20 * g00 + q21 * g01 + q22 * g02 + q00 * g20 + q01 * g21 + q02 * g22)   # (0, 2)
    G[o + 15 * B] = -_FOUR * (q30 * g00 + q31 * g01 + q32 * g02 + q00 * g30 + q01 * g31 + q02 * g32)   # (0, 3)
    G[o + 18 * B] = -_FOUR * (q20 * g10 + q21 * g11 + q22 * g12 + q10 * g20 + q11 * g21 + q12 * g22)   # (1, 2)
    G[o + 21 * B] = -_FOUR * (q30 * g10 + q31 * g11 + q32 * g12 + q10 * g30 + q11 * g31 + q12 * g32)   # (1, 3)
    G[o + 24 * B] = -_FOUR * (q30 * g20 + q31 * g21 + q32 * g22 + q20 * g30 + q21 * g31 + q22 * g32)   # (2, 3)


@njit(nogil=True, cache=True, inline="always")
def _store_best(G, j, r):
    """Store the running best of :func:`_point_stress` (magnitude, strain) in the _QM, _QE rows of column j."""
    B = QB
    G[_QM * B + j] = r[0]
    G[_QE * B + j] = r[1]
    G[(_QE + 1) * B + j] = r[2]
    G[(_QE + 2) * B + j] = r[3]
    G[(_QE + 3) * B + j] = r[4]
    G[(_QE + 4) * B + j] = r[5]
    G[(_QE + 5) * B + j] = r[6]


@njit(nogil=True, cache=True, fastmath=_FM, error_model="numpy", inline="always")
def _block_points(G, nb, beta, damp):
    """Run :func:`_point_stress` at the 4 points of the nb columns (``damp`` a literal)."""
    for j in range(nb):
        r = _point_stress(G, j, 0, beta, damp, -_ONE, _ZERO, _ZERO, _ZERO, _ZERO, _ZERO, _ZERO)
        r = _point_stress(G, j, 1, beta, damp, r[0], r[1], r[2], r[3], r[4], r[5], r[6])
        r = _point_stress(G, j, 2, beta, damp, r[0], r[1], r[2], r[3], r[4], r[5], r[6])
        r = _point_stress(G, j, 3, beta, damp, r[0], r[1], r[2], r[3], r[4], r[5], r[6])
        _store_best(G, j, r)


@njit(nogil=True, cache=True, fastmath=_FM, error_model="numpy")
def _block_compute(G, nb, beta, damp):
    """Compute the node forces and strains of the nb gathered columns of a block into the _QA, _QE, _QM rows.

    Three vectorized loops over the block: the gradients at the points (and their rates when
    ``damp``), the points' stresses, the node forces. beta [s] is float32.
    """
    for j in range(nb):
        _point_gradients(G, j, _QX, _QF)
    if damp:
        for j in range(nb):
            _point_gradients(G, j, _QV, _QD)
        _block_points(G, nb, beta, True)
    else:
        _block_points(G, nb, beta, False)
    for j in range(nb):
        _node_forces(G, j, 0)
        _node_forces(G, j, 1)
        _node_forces(G, j, 2)


@njit(nogil=True, cache=True)
def _chunk_forces_blocked(lo, hi, nodes, corner_grads, weights, C, lame, isotropic, beta, x, rest, v, buf, strain_out,
                          scale, G):
    """:func:`_chunk_forces` in vectorized blocks of QB elements: the same forces, strains and peak to float32.

    rest (n, 3) [m] the compact rest positions (the displacements are x - rest). A block of
    isotropic elements is gathered into the float32 scratch G (QROWS * QB,) (corner gradients,
    its points' Lame constants and weights, its nodes' displacements and velocities relative to
    node 0, formed in float64), computed by :func:`_block_compute` and scattered in float64 in
    element order, so every vertex sums its contributions in the order of the scalar loop. The
    forces and strains differ from the scalar loop's by float32's rounding (a relative 1e-6 of
    the largest). A block holding an anisotropic element runs the scalar :func:`_chunk_forces`.
    """
    B = QB
    damp = beta > 0.0
    beta32 = _F32(beta)
    peak = 0.0
    for start in range(lo, hi, B):
        nb = min(B, hi - start)
        iso = True
        for j in range(nb):
            iso = iso and isotropic[start + j]
        if not iso:
            m = _chunk_forces(start, start + nb, nodes, corner_grads, weights, C, lame, isotropic, beta, x, v, buf,
                              strain_out, scale)
            peak = _max(peak, _nan_inf(m))
            continue
        for j in range(nb):
            e = start + j
            for a in range(4):
                for c in range(3):
                    G[(_QG + 3 * a + c) * B + j] = corner_grads[e, a, c]
            for q in range(4):
                G[(_QL + 2 * q) * B + j] = lame[e, q, 0]
                G[(_QL + 2 * q + 1) * B + j] = lame[e, q, 1]
                G[(_QW + q) * B + j] = weights[e, q]
            k0 = np.uint32(nodes[e, 0])  # valid compact ids: no negative-index wraparound
            u0 = x[k0, 0] - rest[k0, 0]
            u1 = x[k0, 1] - rest[k0, 1]
            u2 = x[k0, 2] - rest[k0, 2]
            for a in range(1, 10):
                k = np.uint32(nodes[e, a])
                G[(_QX + 3 * a - 3) * B + j] = (x[k, 0] - rest[k, 0]) - u0
                G[(_QX + 3 * a - 2) * B + j] = (x[k, 1] - rest[k, 1]) - u1
                G[(_QX + 3 * a - 1) * B + j] = (x[k, 2] - rest[k, 2]) - u2
            if damp:
                for a in range(1, 10):
                    k = np.uint32(nodes[e, a])
                    for d in range(3):
                        G[(_QV + 3 * a - 3 + d) * B + j] = v[k, d] - v[k0, d]
        # whole 8-lane vectors (the lanes past nb hold finite data of earlier blocks and are not read)
        nv = min(B, (nb + 7) // 8 * 8)
        if damp:
            _block_compute(G, nv, beta32, True)
        else:
            _block_compute(G, nv, beta32, False)
        for j in range(nb):
            e = start + j
            for d in range(3):
                f0 = 0.0
                for a in range(1, 10):
                    fa = np.float64(G[(_QA + 3 * a - 3 + d) * B + j])
                    f0 -= fa
                    buf[np.uint32(nodes[e, a]), d] += scale * fa
                buf[np.uint32(nodes[e, 0]), d] += scale * f0
            for k in range(6):
                strain_out[e, k] = G[(_QE + k) * B + j]
            m = np.float64(G[_QM * B + j])
            peak = _max(peak, _nan_inf(m))
    return peak


@njit(nogil=True, cache=True)
def _chunk_node_ranges(rate_offsets, nodes, n, n_chunks):
    """Return ``(vlo, vhi)`` (R + 1, n_chunks) int64: the compact node range each chunk buffer can hold forces in.

    Row d is for the substeps at which classes 0..d fire (:func:`advance` splits each firing
    class in ``n_chunks`` chunks, chunk c of every class summing into buffer c); an empty range
    has vlo n, vhi -1.
    """
    n_rates = rate_offsets.shape[0] - 1
    vlo = np.full((n_rates, n_chunks), n, dtype=np.int64)
    vhi = np.full((n_rates, n_chunks), -1, dtype=np.int64)
    for r in range(n_rates):
        first = rate_offsets[r]
        for c in range(n_chunks):
            lo, hi = _chunk_bounds(rate_offsets[r + 1] - first, c, n_chunks)
            a = n if r == 0 else vlo[r - 1, c]
            b = -1 if r == 0 else vhi[r - 1, c]
            for e in range(first + lo, first + hi):
                for k in range(10):
                    a = min(a, nodes[e, k])
                    b = max(b, nodes[e, k])
            vlo[r, c] = a
            vhi[r, c] = b
    return vlo, vhi


@njit(nogil=True, cache=True)
def _vertex_classes(rate_offsets, nodes, n, hang, hang_nodes):
    """Return the vertices' rate classes (n,) int64 and the compact ids sorted by class, with offsets (R + 2,).

    A vertex steps with its fastest element (the lowest class among the elements it is a node
    of; class 0 if none), and no slower than a hanging vertex it helps place (finest hanging
    vertices first, so that a node that itself hangs passes the class on). The vertices that
    step at a substep where classes 0..d fire are then ``order[:offsets[d + 1]]``.
    """
    n_rates = rate_offsets.shape[0] - 1
    vclass = np.full(n, n_rates - 1, dtype=np.int64)
    used = np.zeros(n, dtype=np.bool_)
    for r in range(n_rates - 1, -1, -1):
        for e in range(rate_offsets[r], rate_offsets[r + 1]):
            for a in range(10):
                vclass[nodes[e, a]] = r
                used[nodes[e, a]] = True
    for i in range(n):
        if not used[i]:
            vclass[i] = 0
    for k in range(hang.shape[0] - 1, -1, -1):  # hang is coarsest first
        for a in range(hang_nodes.shape[1]):
            m = hang_nodes[k, a]
            vclass[m] = min(vclass[m], vclass[hang[k]])
    counts = np.zeros(n_rates + 1, dtype=np.int64)
    for i in range(n):
        counts[vclass[i] + 1] += 1
    offsets = np.cumsum(counts)
    order = np.empty(n, dtype=np.int64)
    fill = offsets[:-1].copy()
    for i in range(n):
        order[fill[vclass[i]]] = i
        fill[vclass[i]] += 1
    return vclass, order, offsets


@njit(nogil=True, cache=True)
def _reduce_forces(lo, hi, order, vclass, fbuf, f_ext, f, vlo, vhi):
    """Sum the chunk buffers of vertices order[lo..hi-1] in chunk order (zeroing them) and their f_ext into f (n, 3).

    f then holds impulse / dt: f_ext is weighted by 2^class, the vertex's step over the fine
    step, as the elements' forces are by theirs. Buffer c holds forces only in vlo[c]..vhi[c]
    (:func:`_chunk_node_ranges`): elsewhere it is zero and skipped (adding its zeros changes no
    sum).
    """
    for j in range(lo, hi):
        i = order[j]
        w = float(1 << vclass[i])
        f0 = w * f_ext[i, 0]
        f1 = w * f_ext[i, 1]
        f2 = w * f_ext[i, 2]
        for c in range(fbuf.shape[0]):
            if vlo[c] <= i and i <= vhi[c]:
                f0 += fbuf[c, i, 0]
                f1 += fbuf[c, i, 1]
                f2 += fbuf[c, i, 2]
                fbuf[c, i, 0] = 0.0
                fbuf[c, i, 1] = 0.0
                fbuf[c, i, 2] = 0.0
        f[i, 0] = f0
        f[i, 1] = f1
        f[i, 2] = f2


@njit(nogil=True, cache=True)
def _integrate(lo, hi, order, vclass, dt, f, x, v, inv_mass, free, gravity, mass_damping, ground_z, friction,
               use_ground):
    """Step the free vertices among order[lo..hi-1] by symplectic Euler over their own step, 2^class dt [s].

    f (n, 3) holds impulse / dt (:func:`_reduce_forces`), so the kick is dt f / m; gravity, mass
    damping and ground contact act over the vertex's step.
    """
    for j in range(lo, hi):
        i = order[j]
        if not free[i]:
            continue
        im = inv_mass[i]
        h = float(1 << vclass[i]) * dt
        v[i, 0] += dt * (f[i, 0] * im) + h * (gravity[0] - mass_damping * v[i, 0])
        v[i, 1] += dt * (f[i, 1] * im) + h * (gravity[1] - mass_damping * v[i, 1])
        v[i, 2] += dt * (f[i, 2] * im) + h * (gravity[2] - mass_damping * v[i, 2])
        if use_ground:
            v[i, 0], v[i, 1], v[i, 2] = ground_contact(x[i, 2], v[i, 0], v[i, 1], v[i, 2], h, ground_z, friction)
        x[i, 0] += h * v[i, 0]
        x[i, 1] += h * v[i, 1]
        x[i, 2] += h * v[i, 2]


@njit(nogil=True, cache=True)
def _pass_hanging_forces(f, hang, hang_nodes, hang_w, vclass, depth):
    """Move the force of each hanging vertex of class <= depth onto the nodes that place it (by their weights).

    Finest first: hang is coarsest first, and a node that itself hangs passes it on.
    """
    for k in range(hang.shape[0] - 1, -1, -1):
        h = hang[k]
        if vclass[h] > depth:  # it does not step now: its f is not this substep's
            continue
        for d in range(3):
            fh = f[h, d]
            for a in range(hang_nodes.shape[1]):
                f[hang_nodes[k, a], d] += hang_w[k, a] * fh
            f[h, d] = 0.0


@njit(nogil=True, cache=True)
def place_hanging(x, v, hang, hang_nodes, hang_w):
    """Put each hanging vertex (h,) where its nodes and weights (h, K) place it and its velocity, coarsest first.

    x, v (n, 3) compact positions and velocities, in place (see :func:`hanging_weights`).
    """
    _place_hanging(x, v, hang, hang_nodes, hang_w, np.zeros(x.shape[0], dtype=np.int64), 0)


@njit(nogil=True, cache=True)
def _place_hanging(x, v, hang, hang_nodes, hang_w, vclass, depth):
    """:func:`place_hanging` for the hanging vertices of class <= depth (those that stepped)."""
    for k in range(hang.shape[0]):
        h = hang[k]
        if vclass[h] > depth:
            continue
        for d in range(3):
            xs = 0.0
            vs = 0.0
            for a in range(hang_nodes.shape[1]):
                xs += hang_w[k, a] * x[hang_nodes[k, a], d]
                vs += hang_w[k, a] * v[hang_nodes[k, a], d]
            x[h, d] = xs
            v[h, d] = vs


@njit(nogil=True, cache=True)
def _fire(c, K, depth, rate_offsets, nodes, corner_grads, weights, C, lame, isotropic, beta, x, rest, v, buf,
          strain_out, G):
    """Chunk c of each firing class 0..depth (its forces into buf, its impulse 2^r); return the peak strain."""
    peak = 0.0
    for r in range(depth + 1):
        first = rate_offsets[r]
        lo, hi = _chunk_bounds(rate_offsets[r + 1] - first, c, K)
        p = _chunk_forces_blocked(first + lo, first + hi, nodes, corner_grads, weights, C, lame, isotropic, beta, x,
                                  rest, v, buf, strain_out, float(1 << r), G)
        peak = _max(peak, _nan_inf(p))
    return peak


@njit(nogil=True, cache=True)
def _work(worker, n_workers, ctl, claims, kind, sub, first, strain_limit, dt, rate_offsets, nodes, corner_grads,
          weights, C, lame, isotropic, beta, x, rest, v, f_ext, inv_mass, free, gravity, mass_damping, ground_z,
          friction, use_ground, hang, hang_nodes, hang_w, fbuf, f, strain_out, G, vlo, vhi, vclass, order, voff,
          chunk_peak):
    """Thread ``worker`` of ``n_workers``' part of :func:`advance`'s schedule, pass after pass.

    The linear kernel's protocol (``kernels._work``): wait until the tasks of the earlier passes
    are done and their force passes kept below ``strain_limit``, then claim this pass's tasks,
    its own share first. A force task is chunk c of every firing class (its peak strain into
    ``chunk_peak[s, c]``); a one-task force pass runs the chunks in order, so no bit depends on
    the split.
    """
    K = fbuf.shape[0]
    R = rate_offsets.shape[0] - 2
    hangs = hang.shape[0] > 0
    checked = 0
    for p in range(kind.shape[0]):
        start, n_tasks = _enter_pass(ctl, kind, sub, first, chunk_peak, checked, p, strain_limit)
        if start < 0:
            return
        checked = p
        q = kind[p]
        s = sub[p]
        depth = _due_depth(s, R)
        n_step = voff[depth + 1]  # the vertices that step now: order[:n_step]
        own = (n_tasks * worker) // n_workers
        for j in range(n_tasks):
            task = _claim(claims, start, n_tasks, own, j)
            if task < 0:
                continue
            if q == _FORCES:
                c0, c1 = _task_chunks(task, n_tasks, K)
                for c in range(c0, c1):
                    chunk_peak[s, c] = _fire(c, K, depth, rate_offsets, nodes, corner_grads, weights, C, lame,
                                             isotropic, beta, x, rest, v, fbuf[c], strain_out, G[c])
            elif q == _HANG_FORCES:
                _pass_hanging_forces(f, hang, hang_nodes, hang_w, vclass, depth)
            elif q == _HANG_PLACE:
                _place_hanging(x, v, hang, hang_nodes, hang_w, vclass, depth)
            else:
                lo = 0
                hi = n_step
                if n_tasks > 1:
                    lo, hi = _chunk_bounds(n_step, task, K)
                if q == _STEP:  # without hanging vertices the reduced vertices step at once
                    _reduce_forces(lo, hi, order, vclass, fbuf, f_ext, f, vlo[depth], vhi[depth])
                if q == _INTEGRATE or not hangs:
                    _integrate(lo, hi, order, vclass, dt, f, x, v, inv_mass, free, gravity, mass_damping, ground_z,
                               friction, use_ground)
            fetch_add(ctl, _DONE, 1)


@njit(nogil=True, parallel=True, cache=True)
def advance(n_sub, dt, rate_offsets, nodes, corner_grads, weights, C, lame, isotropic, beta, x, rest, v, f_ext,
            inv_mass, free, gravity, mass_damping, ground_z, friction, use_ground, hang, hang_nodes, hang_w, fbuf, f,
            strain_out, strain_limit, threads):
    """Step ``n_sub`` fine substeps of ``dt`` seconds of multi-rate symplectic Euler with T10 elastic forces, in place.

    Elements are ordered by rate class: class r (rows ``rate_offsets[r]`` to ``rate_offsets[r+1] -
    1``, R + 1 classes) steps ``2^r dt``: it fires at the fine substeps that are multiples of
    ``2^r`` and gives its nodes the impulse of that whole step (forces times ``2^r``), the
    asynchronous scheme of the linear kernel (``kernels.advance``, Lew et al. 2003); the internal
    impulses cancel per element (momentum kept). Vertices step in classes too, as the linear
    kernel's: a vertex steps with its fastest element (:func:`_vertex_classes`), kicking and
    drifting ``2^r dt`` at the multiples of ``2^r``, so that a fine substep touches only the fine
    part of the front; gravity, contact and the external forces act on each vertex over its own
    step. ``n_sub`` must be a multiple of ``2^R``. nodes (nE, 10), corner_grads (nE, 4, 3), weights
    (nE, 4), C (nE, 4, 6, 6), lame (nE, 4, 2) and isotropic (nE,) as in :class:`QuadraticElements`;
    beta [s] Kelvin-Voigt. x, v (n, 3) [m, m/s] compact positions and velocities, rest (n, 3) [m]
    their rest positions (the force pass reads displacements); f_ext (n, 3) [N] external forces;
    inv_mass (n,) [1/kg]; free (n,) bool; gravity (3,) [m/s^2]; mass_damping [1/s]; ground contact
    as the linear kernel's (a plane at ``ground_z`` [m] with Coulomb ``friction``). hang (h,) the
    layout's hanging vertices (coarsest first), hang_nodes (h, K) and hang_w (h, K) the nodes and
    weights that place each (:func:`hanging_weights`): its force goes to them by the weights, and it
    is placed from them after each of its steps. fbuf (K, n, 3) zero on entry (and left zero): each firing
    class's elements are split in K fixed chunks, each summing into its own buffer, reduced in chunk
    order into f (n, 3) (scratch), so the bits do not depend on ``threads`` (numba threads). With
    more than one, the whole call is one parallel region, the linear kernel's schedule
    (``kernels._schedule``): each substep's passes (forces; the vertices' reduction and step; the
    hanging vertices) are tasks, a pass of enough elements or vertices split in K chunks, claimed
    through atomic counters, each worker taking its own chunks first, a pass starting once the
    one before it is done; no fork/join per pass, and a thread descheduled by a busy core leaves
    its share to the others. strain_out (nE, 6) receives each
    element's Voigt strain at its Gauss point of largest strain magnitude, at its last firing.
    Returns ``(substeps_done, max_strain)`` (the largest over the substeps done, or the one that
    tripped): fewer than ``n_sub`` when a strain component exceeded ``strain_limit`` or was NaN
    (the guard), the state then holding the last good substep (the forces that tripped it are not
    applied, the buffers cleared).
    """
    n = x.shape[0]
    K = fbuf.shape[0]
    chunk_peak = np.empty((n_sub, K))
    G = _zeroed_scratch(K, QROWS * QB)  # each chunk's scratch of the blocked force pass (finite past a block)
    vlo, vhi = _chunk_node_ranges(rate_offsets, nodes, n, K)
    vclass, order, voff = _vertex_classes(rate_offsets, nodes, n, hang, hang_nodes)
    kind, sub, first, claims, ctl = _start_schedule(n_sub, rate_offsets, voff, hang.shape[0], K, threads,
                                                    PARALLEL_MIN_ELEMENTS, PARALLEL_MIN_VERTICES)
    if threads > 1:
        for w in prange(threads):
            _work(w, threads, ctl, claims, kind, sub, first, strain_limit, dt, rate_offsets, nodes, corner_grads,
                  weights, C, lame, isotropic, beta, x, rest, v, f_ext, inv_mass, free, gravity, mass_damping,
                  ground_z, friction, use_ground, hang, hang_nodes, hang_w, fbuf, f, strain_out, G, vlo, vhi, vclass,
                  order, voff, chunk_peak)
    else:
        _work(0, 1, ctl, claims, kind, sub, first, strain_limit, dt, rate_offsets, nodes, corner_grads, weights, C,
              lame, isotropic, beta, x, rest, v, f_ext, inv_mass, free, gravity, mass_damping, ground_z, friction,
              use_ground, hang, hang_nodes, hang_w, fbuf, f, strain_out, G, vlo, vhi, vclass, order, voff, chunk_peak)
    max_strain = 0.0
    for s in range(n_sub):
        peak = _largest(chunk_peak[s])
        max_strain = max(max_strain, peak)
        if not (peak <= strain_limit):  # substep s's forces are in the buffers, never applied
            for c in range(K):
                for i in range(n):
                    for d in range(3):
                        fbuf[c, i, d] = 0.0
            return s, peak
    return n_sub, max_strain


def elastic_forces(elements, x, rest, v=None, beta=0.0):
    """Elastic and Kelvin-Voigt (``beta`` [s]) forces (n, 3) [N] of the elements at positions x, velocities v (n, 3).

    rest (n, 3) [m]: the rest positions of the same vertices (the kernel computes from displacements).
    """
    x = np.ascontiguousarray(x, dtype=np.float64)
    rest = np.ascontiguousarray(rest, dtype=np.float64)
    v = np.zeros_like(x) if v is None else np.ascontiguousarray(v, dtype=np.float64)
    out = np.zeros_like(x)
    el = elements
    _chunk_forces_blocked(0, len(el.nodes), el.nodes, el.corner_grads, el.weights, el.C, el.lame, el.isotropic,
                          float(beta), x, rest, v, out, np.zeros((len(el.nodes), 6)), 1.0,
                          np.zeros(QROWS * QB, dtype=np.float32))
    return out


@njit(nogil=True, cache=True)
def elastic_energy(nodes, grads, weights, C, x):
    """St. Venant-Kirchhoff energy [J] of the elements at positions x (n, 3): sum of w/2 E^T C E over the points."""
    xa = np.empty((10, 3))
    F = np.empty((3, 3))
    Fd = np.empty((3, 3))
    E = np.empty(6)
    Ed = np.empty(6)
    total = 0.0
    for e in range(nodes.shape[0]):
        for a in range(10):
            for d in range(3):
                xa[a, d] = x[nodes[e, a], d]
        for q in range(4):
            _deformation(xa, xa, grads, e, q, F, Fd)
            _green(F, Fd, E, Ed)
            acc = 0.0
            for r in range(6):
                for c6 in range(6):
                    acc += E[r] * C[e, q, r, c6] * E[c6]
            total += 0.5 * weights[e, q] * acc
    return total
