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
nodes), and :func:`advance` computes the elements' forces in rate classes. Where elements of two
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
from .kernels import _chunk_bounds
from .loads import ground_contact
from .model import front_row_across

#: the symmetric 4-point rule on a tet (exact for quadratics): barycentric points (4, 4), equal weights
_GA, _GB = 0.5854101966249685, 0.1381966011250105
GAUSS4 = np.full((4, 4), _GB) + np.eye(4) * (_GA - _GB)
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


@njit(nogil=True, cache=True, fastmath={"contract"})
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
    tree = model.tree
    nodes = tree.tet_fine_vertices[np.asarray(elements_tets, dtype=np.int64)]   # (k, 10)
    X = tree.rest_positions
    L = barycentric_coordinates(X[nodes[:, :4]], X[np.asarray(points)][:, None, :])[:, 0]   # (k, 4)
    i, j = LOCAL_EDGES[:, 0], LOCAL_EDGES[:, 1]
    N = np.concatenate([L * (2.0 * L - 1.0), 4.0 * L[:, i] * L[:, j]], axis=1)              # (k, 10)
    return np.einsum("ka,kad->kd", N, positions[nodes])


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
    points = tree.tet_fine_vertices[tree.tet_children[parents]][:, :, 4:].reshape(-1)     # (P * 48,)
    field = field_at(model, np.repeat(parents, 48), points, positions)
    return np.sqrt(((positions[points] - field) ** 2).sum(axis=1)).reshape(len(parents), 48).max(axis=1)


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


@njit(nogil=True, cache=True, fastmath={"contract"}, inline="always")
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


@njit(nogil=True, cache=True, fastmath={"contract"}, inline="always")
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


@njit(nogil=True, cache=True, fastmath={"contract"}, inline="always")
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


@njit(nogil=True, cache=True, fastmath={"contract"})
def _chunk_forces(lo, hi, nodes, corner_grads, weights, C, lame, isotropic, beta, x, v, buf, strain_out, scale):
    """Add ``scale`` times the elastic forces of elements lo..hi-1 into buf (n, 3); return the peak strain.

    buf is kept zeroed by the caller; scale is 2^r for elements of rate class r (their impulse).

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
    a_s = _GB            # weight of sum_k B_k at a point
    a_q = _GA - _GB      # and of the point's own B_q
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
        if not (best <= peak):
            peak = best if best == best else np.inf
    return peak


@njit(nogil=True, cache=True)
def _reduce_forces(lo, hi, fbuf, f_ext, f):
    """Sum the chunk buffers of vertices lo..hi-1 in chunk order (zeroing them) and f_ext into f (n, 3)."""
    for i in range(lo, hi):
        f0 = f_ext[i, 0]
        f1 = f_ext[i, 1]
        f2 = f_ext[i, 2]
        for c in range(fbuf.shape[0]):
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
def _integrate(lo, hi, dt, f, x, v, inv_mass, free, gravity, mass_damping, ground_z, friction, use_ground):
    """One symplectic Euler step of the free vertices among lo..hi-1 under forces f (n, 3) [N]."""
    for i in range(lo, hi):
        if not free[i]:
            continue
        im = inv_mass[i]
        v[i, 0] += dt * (f[i, 0] * im + gravity[0] - mass_damping * v[i, 0])
        v[i, 1] += dt * (f[i, 1] * im + gravity[1] - mass_damping * v[i, 1])
        v[i, 2] += dt * (f[i, 2] * im + gravity[2] - mass_damping * v[i, 2])
        if use_ground:
            v[i, 0], v[i, 1], v[i, 2] = ground_contact(x[i, 2], v[i, 0], v[i, 1], v[i, 2], dt, ground_z, friction)
        for d in range(3):
            x[i, d] += dt * v[i, d]


@njit(nogil=True, cache=True)
def _pass_hanging_forces(f, hang, hang_nodes, hang_w):
    """Move each hanging vertex's force onto the nodes that place it (by their weights), finest first."""
    for k in range(hang.shape[0] - 1, -1, -1):  # hang is coarsest first: a node that hangs passes it on
        h = hang[k]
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
    for k in range(hang.shape[0]):
        h = hang[k]
        for d in range(3):
            xs = 0.0
            vs = 0.0
            for a in range(hang_nodes.shape[1]):
                xs += hang_w[k, a] * x[hang_nodes[k, a], d]
                vs += hang_w[k, a] * v[hang_nodes[k, a], d]
            x[h, d] = xs
            v[h, d] = vs


@njit(nogil=True, parallel=True, cache=True)
def advance(n_sub, dt, rate_offsets, nodes, corner_grads, weights, C, lame, isotropic, beta, x, v, f_ext, inv_mass,
            free, gravity, mass_damping, ground_z, friction, use_ground, hang, hang_nodes, hang_w, fbuf, f, strain_out,
            strain_limit, threads):
    """Step ``n_sub`` fine substeps of ``dt`` seconds of multi-rate symplectic Euler with T10 elastic forces, in place.

    Elements are ordered by rate class: class r (rows ``rate_offsets[r]`` to ``rate_offsets[r+1]
    - 1``, R + 1 classes) steps ``2^r dt``: it fires at the fine substeps that are multiples of
    ``2^r`` and gives its nodes the impulse of that whole step (forces times ``2^r``), the
    asynchronous scheme of the linear kernel (``kernels.advance``, Lew et al. 2003); every vertex
    kicks and drifts each fine substep, so gravity, contact and the external forces see the fine
    step, and the internal impulses cancel per element (momentum kept). ``n_sub`` must be a
    multiple of ``2^R``. nodes (nE, 10), corner_grads (nE, 4, 3), weights (nE, 4), C (nE, 4, 6,
    6), lame (nE, 4, 2) and isotropic (nE,) as in :class:`QuadraticElements`; beta [s]
    Kelvin-Voigt. x, v (n, 3) [m, m/s] compact positions and velocities; f_ext (n, 3) [N]
    external forces; inv_mass (n,) [1/kg]; free (n,) bool; gravity (3,) [m/s^2]; mass_damping
    [1/s]; ground contact as the linear kernel's (a plane at ``ground_z`` [m] with Coulomb
    ``friction``). hang (h,) the layout's hanging vertices (coarsest first), hang_nodes (h, K)
    and hang_w (h, K) the nodes and weights that place each (:func:`hanging_weights`): its force
    goes to them by the weights, and it is placed from them after each step. fbuf (K, n, 3) zero
    on entry (and left zero): each firing class's elements are split in K fixed chunks, each
    summing into its own buffer, reduced in chunk order into f (n, 3) (scratch), so the bits do
    not depend on ``threads`` (numba threads; more than one runs the chunks, then the vertices,
    in parallel). strain_out (nE, 6) receives each element's Voigt strain at its Gauss point of
    largest strain magnitude, at its last firing. Returns ``(substeps_done, max_strain)``: fewer
    than ``n_sub`` when a strain component exceeded ``strain_limit`` or was NaN (the guard), the
    state then holding the last good substep (the forces that tripped it are not applied, the
    buffers cleared).
    """
    n = x.shape[0]
    K = fbuf.shape[0]
    n_rates = rate_offsets.shape[0] - 1
    hangs = hang.shape[0] > 0
    chunk_peak = np.empty(K)
    peak = 0.0
    for s in range(n_sub):
        peak = 0.0
        for r in range(n_rates):
            if s % (1 << r) != 0:
                continue
            first = rate_offsets[r]
            count = rate_offsets[r + 1] - first
            scale = float(1 << r)
            if threads > 1:
                for c in prange(K):
                    lo, hi = _chunk_bounds(count, c, K)
                    chunk_peak[c] = _chunk_forces(first + lo, first + hi, nodes, corner_grads, weights, C, lame,
                                                  isotropic, beta, x, v, fbuf[c], strain_out, scale)
            else:
                for c in range(K):
                    lo, hi = _chunk_bounds(count, c, K)
                    chunk_peak[c] = _chunk_forces(first + lo, first + hi, nodes, corner_grads, weights, C, lame,
                                                  isotropic, beta, x, v, fbuf[c], strain_out, scale)
            for c in range(K):
                p = chunk_peak[c]
                if not (p <= peak):
                    peak = p if p == p else np.inf
        if not (peak <= strain_limit):
            for c in range(K):
                for i in range(n):
                    for d in range(3):
                        fbuf[c, i, d] = 0.0
            return s, peak
        if threads > 1 and not hangs:  # each chunk of vertices reduced and stepped at once
            for c in prange(K):
                lo, hi = _chunk_bounds(n, c, K)
                _reduce_forces(lo, hi, fbuf, f_ext, f)
                _integrate(lo, hi, dt, f, x, v, inv_mass, free, gravity, mass_damping, ground_z, friction,
                           use_ground)
        elif threads > 1:  # the hanging forces reach their nodes before any node steps
            for c in prange(K):
                lo, hi = _chunk_bounds(n, c, K)
                _reduce_forces(lo, hi, fbuf, f_ext, f)
            _pass_hanging_forces(f, hang, hang_nodes, hang_w)
            for c in prange(K):
                lo, hi = _chunk_bounds(n, c, K)
                _integrate(lo, hi, dt, f, x, v, inv_mass, free, gravity, mass_damping, ground_z, friction,
                           use_ground)
        else:
            _reduce_forces(0, n, fbuf, f_ext, f)
            _pass_hanging_forces(f, hang, hang_nodes, hang_w)
            _integrate(0, n, dt, f, x, v, inv_mass, free, gravity, mass_damping, ground_z, friction, use_ground)
        place_hanging(x, v, hang, hang_nodes, hang_w)
    return n_sub, peak


def elastic_forces(elements, x, v=None, beta=0.0):
    """Elastic and Kelvin-Voigt (``beta`` [s]) forces (n, 3) [N] of the elements at positions x, velocities v (n, 3)."""
    x = np.ascontiguousarray(x, dtype=np.float64)
    v = np.zeros_like(x) if v is None else np.ascontiguousarray(v, dtype=np.float64)
    out = np.zeros_like(x)
    el = elements
    _chunk_forces(0, len(el.nodes), el.nodes, el.corner_grads, el.weights, el.C, el.lame, el.isotropic, float(beta),
                  x, v, out, np.zeros((len(el.nodes), 6)), 1.0)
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
