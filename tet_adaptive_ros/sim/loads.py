"""External loads: fixed vertices, handles (force plus torque on a vertex set)."""

from __future__ import annotations

import numpy as np

from .front import FrontLayout


def fixed_mask(rest_positions, fixed_specs):
    """(V,) bool of the pool vertices held at their rest position by any fixed region."""
    mask = np.zeros(len(rest_positions), dtype=bool)
    for spec in fixed_specs:
        mask |= spec.select(rest_positions)
    return mask


def handle_forces(x, layout: FrontLayout, handle_vertices, force, torque, out):
    """Add a handle's force (3,) [N] and torque (3,) [N m] to ``out`` (n, 3), mass-weighted.

    x (n, 3) compact positions; handle_vertices (k,) compact ids (free vertices of the handle).
    Each vertex i gets ``w_i (F / W + alpha x r_i)`` with ``w`` its mass, ``r_i`` its offset
    from the handle's mass centre and ``alpha = J^-1 tau`` for the handle's inertia tensor ``J``,
    so the forces sum to ``F`` and their moment about the centre is ``tau``.
    """
    if len(handle_vertices) == 0:
        return
    w = layout.mass[handle_vertices]
    W = w.sum()
    if W <= 0:
        return
    p = x[handle_vertices]
    centre = (w[:, None] * p).sum(axis=0) / W
    r = p - centre
    f = np.outer(w / W, force)
    if np.any(torque != 0.0):
        J = np.eye(3) * np.sum(w * np.sum(r * r, axis=1)) - (w[:, None] * r).T @ r
        if np.linalg.cond(J) < 1e12:
            alpha = np.linalg.solve(J, torque)
            f += w[:, None] * np.cross(alpha, r)
    np.add.at(out, handle_vertices, f)
