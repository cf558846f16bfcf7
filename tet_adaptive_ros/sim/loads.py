"""External loads: fixed vertices, handles (force plus torque on a vertex set)."""

from __future__ import annotations

import numpy as np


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
    leaf = model.vertex_leaf_tet[vertex_ids]
    owner = front_owner_of[leaf]
    X = model.rest_positions
    corners = model.tets[owner]
    lam = np.einsum("kij,kj->ki", model.Dm_inv[owner], X[vertex_ids] - X[corners[:, 0]])
    bary = np.clip(np.concatenate([1.0 - lam.sum(axis=1, keepdims=True), lam], axis=1), 0.0, None)
    bary /= bary.sum(axis=1, keepdims=True)
    local = local_of[corners].reshape(-1)
    w = np.bincount(local, weights=(bary * vertex_weights[:, None]).reshape(-1), minlength=local_of.max() + 1)
    nodes = np.flatnonzero(w > 0)
    return nodes, w[nodes]


def handle_forces(x, nodes, weights, force, torque, out):
    """Add a handle's force (3,) [N] and torque (3,) [N m] to ``out`` (n, 3).

    x (n, 3) compact positions; nodes (m,) compact ids with weights (m,) [kg]. Node i gets
    ``w_i (F / W + alpha x r_i)`` with ``r_i`` its offset from the weighted centre and
    ``alpha = J^-1 tau`` for the weighted inertia tensor ``J``, so the forces sum to ``F`` and
    their moment about the centre is ``tau``. Forces on hanging nodes are handed on to their
    edge ends by the kernel; forces on fixed nodes are taken by the support.
    """
    if len(nodes) == 0:
        return
    w = weights
    W = w.sum()
    if W <= 0:
        return
    p = x[nodes]
    centre = (w[:, None] * p).sum(axis=0) / W
    r = p - centre
    f = np.outer(w / W, force)
    if np.any(torque != 0.0):
        J = np.eye(3) * np.sum(w * np.sum(r * r, axis=1)) - (w[:, None] * r).T @ r
        if np.linalg.cond(J) < 1e12:
            alpha = np.linalg.solve(J, torque)
            f += w[:, None] * np.cross(alpha, r)
    np.add.at(out, nodes, f)
