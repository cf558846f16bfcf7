"""External loads: fixed vertices, handles (force plus torque on a vertex set)."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(nogil=True, cache=True, inline="always")
def ground_contact(z, vx, vy, vz, h, ground_z, friction):
    """Velocity (vx, vy, vz) [m/s] of a vertex at height z [m] after ground contact over a step of h [s].

    Where the step would take it below the plane ``ground_z``, the normal impulse that lands it
    on the plane, and Coulomb ``friction`` from that impulse on the tangential velocity; else
    the velocity as it is. Scalars in and out (no arrays: inlined into the integrators' loops).
    """
    if z + h * vz < ground_z:
        dvn = (ground_z - z) / h - vz
        vz += dvn
        vt = np.sqrt(vx * vx + vy * vy)
        if vt > 0.0:
            scale = max(0.0, 1.0 - friction * abs(dvn) / vt)
            vx *= scale
            vy *= scale
    return vx, vy, vz


def fixed_mask(rest_positions, fixed_specs):
    """(V,) bool of the pool vertices held at their rest position by any fixed region."""
    mask = np.zeros(len(rest_positions), dtype=bool)
    for spec in fixed_specs:
        mask |= spec.select(rest_positions)
    return mask


def handle_node_weights(model, front_owner_of, vertex_ids, vertex_weights, local_of):
    """Consistent nodal weights of a handle on the current front.

    vertex_ids (k,) pool vertices of the handle region with weights (k,) [kg, their share of
    the leaves' lumped mass]; each is mapped onto the front tet that holds it
    (``front_owner_of`` (T,) from front.front_owner, looked up through one leaf tet per vertex)
    and spread over that tet's nodes by its barycentric coordinates, so that the same handle
    gets the same load (in the virtual-work sense) however coarse the front is under it.
    Returns ``(nodes (m,) compact ids, weights (m,) kg)``.
    """
    vertex_ids = np.asarray(vertex_ids)
    owner = np.take(front_owner_of, np.take(model.vertex_leaf_tet, vertex_ids))
    X = model.rest_positions
    corners = np.take(model.tets, owner, axis=0)
    # numpy's einsum (its summation order); np.take gathers the same rows 4x faster than indexing
    lam = np.einsum("kij,kj->ki", np.take(model.Dm_inv, owner, axis=0),
                    np.take(X, vertex_ids, axis=0) - np.take(X, corners[:, 0], axis=0))
    return _spread_weights(lam, corners, np.ascontiguousarray(vertex_weights, dtype=np.float64), local_of)


@njit(nogil=True, cache=True)
def _spread_weights(lam, corners, vertex_weights, local_of):
    """Return (nodes, weights) of :func:`handle_node_weights` from the barycentric lam (k, 3) of its vertices.

    The numpy form's operations in its order, per vertex: ``1 - sum(lam)``, clipped at 0 (NaN
    kept), over their sum (both sums left to right, as numpy's row sums of 3 and 4), the corner
    sums in input order (np.bincount's); it replaced a dozen numpy steps (0.3 ms a front change).
    """
    n = 0
    for v in range(local_of.shape[0]):
        n = max(n, local_of[v] + 1)
    w = np.zeros(n)
    bary = np.empty(4)
    for k in range(lam.shape[0]):
        bary[0] = 1.0 - (lam[k, 0] + lam[k, 1] + lam[k, 2])
        bary[1], bary[2], bary[3] = lam[k, 0], lam[k, 1], lam[k, 2]
        for c in range(4):
            b = bary[c]
            bary[c] = b if b >= 0.0 or b != b else 0.0  # np.clip(b, 0.0, None)
        total = bary[0] + bary[1] + bary[2] + bary[3]
        for c in range(4):
            w[local_of[corners[k, c]]] += bary[c] / total * vertex_weights[k]
    count = 0
    for i in range(n):
        count += w[i] > 0
    nodes = np.empty(count, dtype=np.int64)
    count = 0
    for i in range(n):
        if w[i] > 0:
            nodes[count] = i
            count += 1
    return nodes, w[nodes]


def handle_forces(x, nodes, weights, force, torque, out):
    """Add a handle's force (3,) [N] and torque (3,) [N m] to ``out`` (n, 3).

    x (n, 3) compact positions; nodes (m,) compact ids with weights (m,) [kg]. Node i gets
    ``w_i (F / W + alpha x r_i)`` with ``r_i`` its offset from the weighted centre and
    ``alpha = J^-1 tau`` for the weighted inertia tensor ``J``, so the forces sum to ``F`` and
    their moment about the centre is ``tau``. A handle whose nodes lie on a line has a singular
    ``J``: it carries the part of ``tau`` across its line (the least-squares ``alpha``), none
    along it (:func:`torque_axes` says which part before it is applied). Forces on hanging nodes
    are handed on to their edge ends by the kernel; forces on fixed nodes are taken by the support.
    """
    if len(nodes) == 0:
        return
    w = weights
    W = w.sum()
    if W <= 0:
        return
    r, J = _moment_tensor(x[nodes], w, W)
    f = np.outer(w / W, force)
    if np.any(torque != 0.0):
        if np.linalg.cond(J) < 1e12:
            alpha = np.linalg.solve(J, torque)
        else:  # on a line (or one point): the torque across it; all of it was dropped
            alpha = np.linalg.lstsq(J, torque, rcond=1e-12)[0]
        f += w[:, None] * np.cross(alpha, r)
    np.add.at(out, nodes, f)


def _moment_tensor(points, weights, total):
    """Return ``(r (n, 3) [m], J (3, 3) [kg m^2])``: offsets from the weighted centre and the weighted inertia tensor.

    ``points`` (n, 3) [m], ``weights`` (n,) [kg] summing to ``total`` > 0.
    """
    r = points - (weights[:, None] * points).sum(axis=0) / total
    return r, np.eye(3) * np.sum(weights * np.sum(r * r, axis=1)) - (weights[:, None] * r).T @ r


def torque_axes(points, weights):
    """Return the unit axes (k, 3) about which forces on ``points`` (n, 3) [m] can give no moment.

    ``weights`` (n,) [kg]. None (k = 0, a (0, 3) array) for points that span a plane or more; the line's direction
    for collinear points (k = 1); all three axes for a single point or coincident points (k = 3).
    A torque along such an axis cannot be carried by the handle (:func:`handle_forces`).
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    w = np.asarray(weights, dtype=np.float64).reshape(-1)
    W = w.sum()
    if len(p) == 0 or W <= 0:
        return np.eye(3)
    _, J = _moment_tensor(p, w, W)
    lam, vec = np.linalg.eigh(J)
    null = lam <= 1e-12 * max(float(lam[-1]), 0.0)
    return np.ascontiguousarray(vec[:, null].T)
