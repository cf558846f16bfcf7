"""Small-strain static solves of a tree's levels, as linear or as quadratic tets (ROS-free reference answers).

What a coarse level *could* carry, measured without running the simulator: the level's tets as
the simulator steps them (linear, each with the tree's estimated ``C``), or as 10-node quadratic
tets (T10) on the 10 local vertices the tree stores for every non-leaf (its corners and edge
midpoints: the vertices of its 8 children), their stiffness integrated over the leaves below them.
A quadratic tet has linearly varying strain, so it bends without the shear locking of a
constant-strain tet (``bench/quadratic_coarse.py`` measures both against the finest level).

Arrays: vertex ids index ``tree.rest_positions`` (V, 3) [m]; displacements are (V, 3) [m]; a
stiffness is a scipy CSR matrix (3V, 3V) [N/m] over dofs ``3 v + d``; masses are lumped (V,) [kg].
Voigt order and engineering shear are those of :mod:`tet_adaptive_ros.material`.
"""

from __future__ import annotations

import numpy as np

from ..sim.quadratic import (GAUSS4, barycentric_coordinates, barycentric_gradients, leaves_below, point_leaves,
                             point_stiffness, strain_matrix, t10_gradients)

__all__ = ["assemble", "critical_step", "linear_level", "quadratic_body_load", "quadratic_level", "static_solve",
           "strain_matrix", "t10_gradients", "barycentric_gradients"]

#: HRZ-lumped T10 masses over rho V: the consistent diagonal (V/70 at corners, 8V/105 at midpoints)
#: scaled to the element's mass. The row sums would put -rho V / 20 on the corners.
HRZ_CORNER, HRZ_MIDPOINT = 1.0 / 36.0, 4.0 / 27.0


def assemble(nodes, Ke, n_vertices):
    """Sparse stiffness (3V, 3V) from element matrices Ke (E, 3n, 3n) over vertex ids nodes (E, n)."""
    import scipy.sparse as sp

    nodes = np.asarray(nodes, dtype=np.int64)
    dofs = (3 * nodes[:, :, None] + np.arange(3)).reshape(len(nodes), -1)
    rows = np.repeat(dofs, dofs.shape[1], axis=1).ravel()
    cols = np.tile(dofs, (1, dofs.shape[1])).ravel()
    return sp.csr_matrix((np.asarray(Ke).ravel(), (rows, cols)), shape=(3 * n_vertices, 3 * n_vertices))


def critical_step(K, mass, used=None):
    """Critical step [s] of symplectic Euler on a lumped system: ``2 / sqrt(lambda_max(M^-1 K))``.

    K (3V, 3V) sparse, mass (V,) [kg]; ``used`` (3V,) bool the dofs that move (default: those
    with mass). scipy's ``eigsh`` on ``M^-1/2 K M^-1/2``.
    """
    import scipy.sparse as sp
    import scipy.sparse.linalg as sla

    m = np.repeat(np.asarray(mass, dtype=np.float64), 3)
    used = np.flatnonzero(m > 0 if used is None else used)
    scale = sp.diags(1.0 / np.sqrt(m[used]))
    lam = sla.eigsh(scale @ K[used][:, used] @ scale, k=1, which="LA", return_eigenvectors=False)[0]
    return 2.0 / np.sqrt(lam)


def linear_level(tree, level):
    """``(K, mass (V,), nodes (E, 4))`` of a level's tets as linear tets with the tree's ``C`` and density."""
    ids = np.arange(tree.level_offsets[level], tree.level_offsets[level + 1])
    nodes = tree.tets[ids]
    grads, vol = barycentric_gradients(tree.rest_positions[nodes])
    B = strain_matrix(grads)
    Ke = vol[:, None, None] * np.einsum("eai,eab,ebj->eij", B, tree.C[ids], B)
    mass = np.zeros(len(tree.rest_positions))
    np.add.at(mass, nodes, (tree.density[ids] * vol / 4.0)[:, None])
    return assemble(nodes, Ke, len(mass)), mass, nodes


def quadratic_level(tree, level, rule="leaves"):
    """``(K, mass (V,), nodes (E, 10), points)`` of a non-leaf level's tets as T10 on their local vertices.

    ``rule`` "leaves": the stiffness integrated exactly over every leaf below the tet, each with its
    own ``C`` (4 points a leaf: the best a T10 does with the leaves' materials); "gauss4": the
    tet's own 4-point rule (what a run-time kernel would evaluate), ``C`` at each point the leaf's
    that holds it. ``points`` is the quadrature points per element. Masses are HRZ-lumped from
    the tet's density.
    """
    if not 0 <= level < tree.n_levels - 1:
        raise ValueError(f"level {level} has no finer vertices (levels 0..{tree.n_levels - 2} do)")
    X = tree.rest_positions
    ids = np.arange(tree.level_offsets[level], tree.level_offsets[level + 1])
    nodes = tree.tet_fine_vertices[ids]
    corners = X[nodes[:, :4]]
    grads, vol = barycentric_gradients(corners)
    if rule not in ("leaves", "gauss4"):
        raise ValueError(f"rule must be 'leaves' or 'gauss4', got {rule!r}")
    below = leaves_below(tree, level)
    points = 4 * below.shape[1] if rule == "leaves" else 4
    Ke = np.empty((len(ids), 30, 30))
    step = max(1, _CHUNK_POINTS // points)  # elements at a time: B is 1440 doubles a point
    for lo in range(0, len(ids), step):
        sl = slice(lo, lo + step)
        Ke[sl] = _t10_stiffness(X, tree.tets, tree.C, corners[sl], grads[sl], vol[sl], below[sl], rule)
    mass = np.zeros(len(X))
    rho_v = tree.density[ids] * vol
    np.add.at(mass, nodes[:, :4], (HRZ_CORNER * rho_v)[:, None])
    np.add.at(mass, nodes[:, 4:], (HRZ_MIDPOINT * rho_v)[:, None])
    return assemble(nodes, Ke, len(X)), mass, nodes, points


_CHUNK_POINTS = 1 << 13


def _t10_stiffness(X, tets, C, corners, grads, vol, below, rule):
    """T10 stiffness matrices (E, 30, 30) of tets (corners (E, 4, 3)) over their leaves ``below`` (E, k)."""
    Xl = X[tets[below]]                                                    # (E, k, 4, 3)
    if rule == "leaves":
        _, vol_l = barycentric_gradients(Xl.reshape(-1, 4, 3))
        points = np.einsum("qa,ekad->ekqd", GAUSS4, Xl).reshape(len(corners), -1, 3)
        weights = np.repeat(vol_l.reshape(below.shape) / 4.0, 4, axis=1)   # (E, Q) [m^3]
        Cq = np.repeat(C[below], 4, axis=1)                                # (E, Q, 6, 6)
    else:
        points = np.einsum("qa,ead->eqd", GAUSS4, corners)
        weights = np.repeat(vol[:, None] / 4.0, 4, axis=1)
        Cq = C[point_leaves(X, tets, below, points)]
    return point_stiffness(weights, t10_gradients(barycentric_coordinates(corners, points), grads), Cq)


def quadratic_body_load(tree, level, accel):
    """Consistent load (V, 3) [N] of a uniform acceleration ``accel`` (3,) [m/s^2] on a level's T10 tets.

    ``rho a`` integrated against each shape function: -rho V / 20 on each corner, rho V / 5 on each
    midpoint (the lumped ``mass * accel`` of :func:`quadratic_level` differs from it). With it a
    T10 mesh reproduces any quadratic displacement field exactly.
    """
    ids = np.arange(tree.level_offsets[level], tree.level_offsets[level + 1])
    nodes = tree.tet_fine_vertices[ids]
    _, vol = barycentric_gradients(tree.rest_positions[nodes[:, :4]])
    rho_v = tree.density[ids] * vol
    load = np.zeros(len(tree.rest_positions))
    np.add.at(load, nodes[:, :4], (-rho_v / 20.0)[:, None])
    np.add.at(load, nodes[:, 4:], (rho_v / 5.0)[:, None])
    return load[:, None] * np.asarray(accel, dtype=np.float64)


def static_solve(K, load, held):
    """Displacements (V, 3) [m] of ``K u = load`` (V, 3) [N] with vertices ``held`` (V,) bool at zero.

    Dofs with no stiffness (vertices no element uses) stay zero; a direct sparse solve.
    """
    import scipy.sparse.linalg as sla

    load = np.asarray(load, dtype=np.float64).reshape(-1)
    used = (np.abs(K).sum(axis=1).A1 > 0) & ~np.repeat(np.asarray(held, dtype=bool), 3)
    u = np.zeros(len(load))
    u[used] = sla.spsolve(K[used][:, used].tocsc(), load[used])
    return u.reshape(-1, 3)
