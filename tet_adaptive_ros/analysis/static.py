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

from ..tree import LOCAL_EDGES

#: the symmetric 4-point rule on a tet (exact for quadratics): barycentric points (4, 4), equal weights
_GA, _GB = 0.5854101966249685, 0.1381966011250105
GAUSS4 = np.full((4, 4), _GB) + np.eye(4) * (_GA - _GB)
#: HRZ-lumped T10 masses over rho V: the consistent diagonal (V/70 at corners, 8V/105 at midpoints)
#: scaled to the element's mass. The row sums would put -rho V / 20 on the corners.
HRZ_CORNER, HRZ_MIDPOINT = 1.0 / 36.0, 4.0 / 27.0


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
        # the leaf each point lies in: the one where its smallest barycentric coordinate is largest
        gl, _ = barycentric_gradients(Xl.reshape(-1, 4, 3))
        gl = gl.reshape(below.shape + (4, 3))
        Lk = np.einsum("ekad,ekqd->ekqa", gl, points[:, None, :, :] - Xl[:, :, None, 0, :])
        Lk[..., 0] += 1.0
        inside = Lk.min(axis=3)                                            # (E, k, Q)
        Cq = C[np.take_along_axis(below, np.argmax(inside, axis=1), axis=1)]
    B = strain_matrix(t10_gradients(barycentric_coordinates(corners, points), grads))  # (E, Q, 6, 30)
    return np.einsum("eq,eqai,eqab,eqbj->eij", weights, B, Cq, B, optimize=True)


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
