"""Quadratic (10-node, T10) tets on a pinned level: coarse tets that bend without locking.

A constant-strain tet is too stiff in bending (``bench/quadratic_coarse.py``: linear level 1 of
the inhomogeneous cantilevers sags 0.85 of the finest level, level 0 0.56-0.82). Every non-leaf tet
of the tree stores 10 local vertices (``tree.tet_fine_vertices``: its corners, then its edge
midpoints in the order of :data:`~tet_adaptive_ros.tree.LOCAL_EDGES`), the corners of its 8
children; a T10 on them has linear strain and carries bending. ``simulation.element: quadratic``
(with ``mode: level``) steps the pinned level as T10 elements over the vertices of the level
below: the simulator's layout is the children's (their lumped masses, 1/32 of the element's mass
on a corner and 7/48 on a midpoint, close to HRZ's 1/36 and 4/27; handles, ground, render and
outputs interpolate on the children, piecewise linear between the nodes), and
:func:`advance` computes the elements' forces.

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
from numba import njit

from ..tree import LOCAL_EDGES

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
    """The T10 elements of a pinned level, over a children's layout (see the module docstring)."""

    element_tets: np.ndarray   # (nE,) int32 global ids of the level's tets
    nodes: np.ndarray          # (nE, 10) int32 compact vertex ids of the layout
    grads: np.ndarray          # (nE, 4, 10, 3) [1/m] shape-function gradients at the Gauss points, at rest
    weights: np.ndarray        # (nE, 4) [m^3] Gauss weights (a quarter of the volume each)
    C: np.ndarray              # (nE, 4, 6, 6) [Pa] the C of the leaf holding each point
    node_mass: np.ndarray      # (nE, 10) [kg] the element's own share of its nodes' lumped masses
    corner_grads: np.ndarray   # (nE, 4, 3) [1/m] the corners' barycentric gradients (what the kernel reads)
    lame: np.ndarray           # (nE, 4, 2) [Pa] (lambda, mu) of each point's C where it is isotropic
    isotropic: np.ndarray      # (nE,) bool: all four points isotropic (the kernel streams lame, not C)


def build_elements(model, level, layout):
    """Build the T10 elements of tree level ``level`` over ``layout`` (the layout of their children)."""
    tree = model.tree
    if not 0 <= level < tree.n_levels - 1:
        raise ValueError(f"quadratic elements need a level with finer vertices (0..{tree.n_levels - 2}), got {level}")
    ids = np.arange(tree.level_offsets[level], tree.level_offsets[level + 1], dtype=np.int32)
    fine = tree.tet_fine_vertices[ids]
    nodes = layout.local_of[fine]
    if (nodes < 0).any():
        raise ValueError("the layout does not hold every node of the quadratic elements")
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
        child_fine = tree.tets[kids[:, k]]                                 # (nE, 4) pool ids
        share = (tree.density[kids[:, k]] * barycentric_gradients(X[child_fine])[1] / 4.0)[:, None]
        node_mass += (fine[:, :, None] == child_fine[:, None, :]).sum(axis=2) * share
    lam, mu = C[..., 0, 1], C[..., 3, 3]
    iso_C = np.zeros_like(C)
    iso_C[..., :3, :3] = lam[..., None, None]
    for a in range(3):
        iso_C[..., a, a] += 2.0 * mu
        iso_C[..., 3 + a, 3 + a] = mu
    isotropic = np.all(np.abs(C - iso_C) <= 1e-12 * np.abs(C[..., :1, :1]), axis=(1, 2, 3))
    return QuadraticElements(ids, np.ascontiguousarray(nodes, dtype=np.int32), np.ascontiguousarray(G),
                             np.repeat(vol[:, None] / 4.0, 4, axis=1), np.ascontiguousarray(C), node_mass,
                             np.ascontiguousarray(grads), np.ascontiguousarray(np.stack([lam, mu], axis=-1)),
                             isotropic)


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


def element_stiffness(elements):
    """Small-strain stiffness (nE, 30, 30) [N/m] of each element at rest (dofs 3 a + d)."""
    B = strain_matrix(elements.grads)
    return np.einsum("eq,eqai,eqab,eqbj->eij", elements.weights, B, elements.C, B, optimize=True)


def stable_steps(elements, kelvin_voigt, cfl):
    """Largest stable step [s] (nE,) of each element on its own: ``cfl`` times its exact damped bound.

    ``omega^2`` the largest eigenvalue of the element's stiffness over its own share of the lumped
    masses (the element eigenvalue theorem puts the assembled bound at or above the smallest), then
    the central-difference bound with Kelvin-Voigt damping of :func:`front.stable_steps`.
    """
    scale = 1.0 / np.sqrt(np.repeat(elements.node_mass, 3, axis=1))
    K = element_stiffness(elements) * scale[:, :, None] * scale[:, None, :]
    omega = np.sqrt(np.linalg.eigvalsh(K)[:, -1])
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


@njit(nogil=True, cache=True, inline="always")
def _largest_abs(E):
    """Largest |component| of E (6,), NaN counted as inf."""
    m = 0.0
    for r in range(6):
        a = abs(E[r])
        if a != a:
            return np.inf
        m = a if a > m else m
    return m


@njit(nogil=True, cache=True, fastmath={"contract"}, inline="always")
def _corner_sums(xa, q, y):
    """Fill y (4, 3) so that F = sum_i y_i grad L_i^T at Gauss point q, from the nodes' values xa (10, 3).

    With ``L`` the point's barycentric coordinates, ``y_i = (4 L_i - 1) x_i + 4 sum_{j != i} L_j x_m(ij)``
    (the T10 gradients ``(4 L_i - 1) grad L_i`` and ``4 (L_j grad L_i + L_i grad L_j)`` gathered by corner).
    """
    for i in range(4):
        li = _GA if i == q else _GB
        for d in range(3):
            y[i, d] = (4.0 * li - 1.0) * xa[i, d]
        for j in range(4):
            if j != i:
                lj = 4.0 * (_GA if j == q else _GB)
                m = MIDPOINT[i, j]
                for d in range(3):
                    y[i, d] += lj * xa[m, d]


@njit(nogil=True, cache=True, fastmath={"contract"})
def advance(n_sub, dt, nodes, corner_grads, weights, C, lame, isotropic, beta, x, v, f_ext, inv_mass, free, gravity,
            mass_damping, ground_z, friction, use_ground, f, strain_out, strain_limit):
    """Step ``n_sub`` substeps of ``dt`` seconds of symplectic Euler with T10 elastic forces, in place.

    nodes (nE, 10), corner_grads (nE, 4, 3), weights (nE, 4), C (nE, 4, 6, 6), lame (nE, 4, 2) and
    isotropic (nE,) as in :class:`QuadraticElements`; beta [s] Kelvin-Voigt. x, v (n, 3) [m, m/s]
    compact positions and velocities; f_ext (n, 3) [N] external forces; inv_mass (n,) [1/kg]; free
    (n,) bool; gravity (3,) [m/s^2]; mass_damping [1/s]; ground contact as the linear kernel's (a
    plane at ``ground_z`` [m] with Coulomb ``friction``); f (n, 3) scratch. strain_out (nE, 6)
    receives each element's Voigt strain at its Gauss point of largest strain magnitude, at the
    last substep's forces. Returns ``(substeps_done, max_strain)``: fewer than ``n_sub`` when a
    strain component exceeded ``strain_limit`` or was NaN (the guard), the state then holding the
    last good substep (the forces that tripped it are not applied).
    """
    n_el = nodes.shape[0]
    n = x.shape[0]
    xa = np.empty((10, 3))
    va = np.empty((10, 3))
    y = np.empty((4, 3))
    yd = np.empty((4, 3))
    z = np.empty((4, 3))
    F = np.empty((3, 3))
    Fd = np.empty((3, 3))
    E = np.empty(6)
    Ed = np.empty(6)
    S = np.empty((3, 3))
    peak = 0.0
    for s in range(n_sub):
        for i in range(n):
            for d in range(3):
                f[i, d] = f_ext[i, d]
        peak = 0.0
        for e in range(n_el):
            for a in range(10):
                k = nodes[e, a]
                for d in range(3):
                    xa[a, d] = x[k, d]
                    va[a, d] = v[k, d]
            best = -1.0
            for q in range(4):
                _corner_sums(xa, q, y)
                _corner_sums(va, q, yd)
                for i in range(3):
                    for j in range(3):
                        F[i, j] = (y[0, i] * corner_grads[e, 0, j] + y[1, i] * corner_grads[e, 1, j]
                                   + y[2, i] * corner_grads[e, 2, j] + y[3, i] * corner_grads[e, 3, j])
                        Fd[i, j] = (yd[0, i] * corner_grads[e, 0, j] + yd[1, i] * corner_grads[e, 1, j]
                                    + yd[2, i] * corner_grads[e, 2, j] + yd[3, i] * corner_grads[e, 3, j])
                _green(F, Fd, E, Ed)
                mag = _largest_abs(E)
                if mag > best:
                    best = mag
                    for r in range(6):
                        strain_out[e, r] = E[r]
                # S = C (E + beta dE/dt), symmetric 3x3 from Voigt (engineering shear)
                if isotropic[e]:
                    lam = lame[e, q, 0]
                    mu = lame[e, q, 1]
                    tr = lam * (E[0] + E[1] + E[2] + beta * (Ed[0] + Ed[1] + Ed[2]))
                    for r in range(6):
                        sr = E[r] + beta * Ed[r]
                        val = tr + 2.0 * mu * sr if r < 3 else mu * sr
                        S[VOIGT_I[r], VOIGT_J[r]] = val
                        S[VOIGT_J[r], VOIGT_I[r]] = val
                else:
                    for r in range(6):
                        acc = 0.0
                        for c6 in range(6):
                            acc += C[e, q, r, c6] * (E[c6] + beta * Ed[c6])
                        S[VOIGT_I[r], VOIGT_J[r]] = acc
                        S[VOIGT_J[r], VOIGT_I[r]] = acc
                # z_i = P grad L_i with P = F S; a node's force is -w P grad N_a, by the same sums
                w = weights[e, q]
                for i in range(4):
                    g0 = corner_grads[e, i, 0]
                    g1 = corner_grads[e, i, 1]
                    g2 = corner_grads[e, i, 2]
                    s0 = S[0, 0] * g0 + S[0, 1] * g1 + S[0, 2] * g2
                    s1 = S[1, 0] * g0 + S[1, 1] * g1 + S[1, 2] * g2
                    s2 = S[2, 0] * g0 + S[2, 1] * g1 + S[2, 2] * g2
                    for d in range(3):
                        z[i, d] = w * (F[d, 0] * s0 + F[d, 1] * s1 + F[d, 2] * s2)
                for i in range(4):
                    ci = 4.0 * (_GA if i == q else _GB) - 1.0
                    k = nodes[e, i]
                    for d in range(3):
                        f[k, d] -= ci * z[i, d]
                for i in range(4):
                    for j in range(i + 1, 4):
                        li = 4.0 * (_GA if i == q else _GB)
                        lj = 4.0 * (_GA if j == q else _GB)
                        k = nodes[e, MIDPOINT[i, j]]
                        for d in range(3):
                            f[k, d] -= lj * z[i, d] + li * z[j, d]
            if not (best <= peak):
                peak = best if best == best else np.inf
        if not (peak <= strain_limit):
            return s, peak
        for i in range(n):
            if not free[i]:
                continue
            im = inv_mass[i]
            for d in range(3):
                v[i, d] += dt * (f[i, d] * im + gravity[d] - mass_damping * v[i, d])
            if use_ground and x[i, 2] + dt * v[i, 2] < ground_z:
                # as the linear kernel: the normal impulse that lands the vertex on the plane, Coulomb friction
                dvn = (ground_z - x[i, 2]) / dt - v[i, 2]
                v[i, 2] += dvn
                vt = np.sqrt(v[i, 0] ** 2 + v[i, 1] ** 2)
                if vt > 0.0:
                    scale = max(0.0, 1.0 - friction * abs(dvn) / vt)
                    v[i, 0] *= scale
                    v[i, 1] *= scale
            for d in range(3):
                x[i, d] += dt * v[i, d]
    return n_sub, peak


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
