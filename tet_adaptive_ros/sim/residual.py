"""The residual indicator: how far the next finer level would move the front's edge midpoints.

A coarse front tet is wrong where its children, given its linear deformation, would not stay
there: bending on linear tets, a load or a stiffness change inside the tet, a stress
concentration. The strain-jump indicator sees this only through the jumps between front
neighbours, in strain units normalised by the largest strain on the front, so a stiff region
with small strains (the wall end of a cantilever whose stiffness falls along it) never refines,
although its bending error turns the whole body (issue 11). This indicator asks the finer level
itself, in the error's own units:

1. The **refined front**: every front tet that is not a leaf is replaced by its 8 children,
   their vertices on the tet's linear interpolation (the edge midpoints on its straight edges);
   a leaf stays itself. This is the discretisation a refinement everywhere would step.
2. Its **elastic forces** (St. Venant-Kirchhoff, the children's own ``C``), lumped masses and
   diagonal stiffnesses ``k_i`` (a third of the trace of vertex i's 3x3 block of the small-strain
   stiffness matrix), assembled over the vertex pool.
3. At each edge midpoint ``j`` of a coarse front tet (edge ``a b``), the acceleration the refined
   front gives it, against the interpolation of those of the edge's ends:
   ``da_j = acc_j - (acc_a + acc_b) / 2``, ``acc = f / m + g + a_ext`` (0 on fixed vertices). A
   body in equilibrium at the finer level, or moving rigidly, gives 0: gravity and a uniform
   acceleration cancel; what is left is the finer level's unbalanced force.
4. That force, ``m_j da_j``, moves the midpoint by about ``m_j |da_j| / k_j`` (one Jacobi step of
   the finer level's static problem), **a length**: over the body's longest bounding-box edge it
   is in the units of the benchmarks' errors and of ``switching.coarsen_midpoint_tol``, whose
   coarsening test measures the same displacement on the children that are there. The tet's
   indicator is the largest over its 6 midpoints (leaves: 0, they cannot refine).

A vertex that hangs in the refined front (it lies on a face of a front tet two levels coarser,
whose children do not have it as a node) hands its force and mass on to its edge's ends, as the
stepping's hanging elimination does, and is not judged itself (that coarser tet's own midpoints
are, and it refines first); nor is a midpoint whose edge end hangs. Damping and ground contact
are left out: the first is zero at rest and slows, not moves, the equilibrium; the second acts
on the leaves' surface vertices alike.

One numba pass over the front and the children of its coarse tets (8 force evaluations per
coarse tet), with pool-sized scratch arrays that :class:`ResidualWork` keeps zero between calls.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .front import _EDGE_A, _EDGE_B
from .model import SimModel
from .offsets import _elastic_forces12


class ResidualWork:
    """What :func:`residual_indicator` reuses between calls on one model.

    V pool vertices, T tets: ``force`` (V, 3) N, ``mass`` (V,) kg, ``stiffness`` (V,) N/m and
    ``min_level`` (V,) int8 (the coarsest front level touching each vertex), ``converted`` (V,)
    bool (its force turned into an acceleration), ``listed`` (V,) bool and ``hanging`` (V,) int32
    (the refined front's hanging vertices) are scratch, zero (127, False) between calls: the
    kernel clears what it used. ``node_stiffness`` (T, 4) N/m is rest data: each tet's share of
    its nodes' diagonal stiffness (:func:`_node_stiffness`).
    """

    def __init__(self, model: SimModel):
        n_vertices = len(model.rest_positions)
        self.force = np.zeros((n_vertices, 3))
        self.mass = np.zeros(n_vertices)
        self.stiffness = np.zeros(n_vertices)
        self.min_level = np.full(n_vertices, 127, dtype=np.int8)
        self.converted = np.zeros(n_vertices, dtype=np.bool_)
        self.listed = np.zeros(n_vertices, dtype=np.bool_)
        self.hanging = np.zeros(n_vertices, dtype=np.int32)
        self.node_stiffness = np.empty((len(model.tets), 4))
        _node_stiffness(model.Dm_inv, model.rest_volume, model.C_table, model.material_index, self.node_stiffness)


def residual_indicator(model: SimModel, front_tets, positions, fixed, gravity, external_acceleration=None,
                       work=None, vertex_moves=None):
    """Return each front tet's predicted finer-level midpoint move over the body size, (nF,) float64.

    front_tets (nF,) global ids; positions (V, 3) [m] pool positions (the front's vertices current,
    its hanging vertices on their edges' midpoints, as the simulator keeps them); fixed (V,) bool
    pool vertices held; gravity (3,) [m/s^2]; external_acceleration (V, 3) [m/s^2] of the handles'
    loads per unit mass (None: none); work a :class:`ResidualWork` to reuse (None: allocated).
    Leaves give 0. ``vertex_moves`` (V,) float64, when given, receives the move over the body size
    of every midpoint judged (the others are left as they are): where the finer level disagrees.
    See the module docstring for what is computed.
    """
    V, T = len(model.rest_positions), len(model.tets)
    front_tets = np.ascontiguousarray(front_tets, dtype=np.int32)
    positions = np.ascontiguousarray(positions, dtype=np.float64)
    fixed = np.ascontiguousarray(fixed, dtype=np.bool_)
    ext = (np.zeros((0, 3)) if external_acceleration is None
           else np.ascontiguousarray(external_acceleration, dtype=np.float64))
    moves = np.zeros(0) if vertex_moves is None else vertex_moves
    # the kernel indexes without bounds checks: a wrong shape must stop here
    if positions.shape != (V, 3) or fixed.shape != (V,) or (len(ext) and ext.shape != (V, 3)):
        raise ValueError(f"positions (V, 3), fixed (V,) and external_acceleration (V, 3) are over the pool of "
                         f"V = {V} vertices; got {positions.shape}, {fixed.shape}, {ext.shape}")
    if len(front_tets) and (front_tets.min() < 0 or front_tets.max() >= T):
        raise ValueError(f"front_tets must be tet ids in [0, {T})")
    if vertex_moves is not None and (vertex_moves.shape != (V,) or vertex_moves.dtype != np.float64
                                     or not vertex_moves.flags.c_contiguous):
        raise ValueError(f"vertex_moves must be a contiguous float64 array of shape ({V},)")
    if work is None:
        work = ResidualWork(model)
    tree = model.tree
    out = np.zeros(len(front_tets))
    _residual_kernel(front_tets, model.tets, tree.tet_children, tree.tet_fine_vertices, tree.tet_level,
                     tree.vertex_level, tree.vertex_parent_edge, model.boundary_ptr, model.boundary_vertices,
                     model.Dm_inv, model.rest_volume, model.C_table, model.material_index, model.lumped_mass,
                     work.node_stiffness, positions, fixed, np.asarray(gravity, dtype=np.float64).reshape(3), ext,
                     1.0 / model.body_size, work.force, work.mass, work.stiffness, work.min_level, work.converted,
                     work.listed, work.hanging, moves, out)
    return out


@njit(nogil=True, cache=True)
def _node_stiffness(Dm_inv, volume, C_table, material, out):
    """Fill out (T, 4) [N/m]: a third of the trace of each node's 3x3 block of each tet's small-strain stiffness.

    The block is ``V B^T C B`` with ``B`` (6, 3) the Voigt strains (engineering shear) of unit nodal
    moves along x, y, z for the node's shape-function gradient g: x gives (g0, 0, 0, 0, g2, g1),
    y (0, g1, 0, g2, 0, g0), z (0, 0, g2, g1, g0, 0).
    """
    for t in range(out.shape[0]):
        m = material[t]
        for n in range(4):
            if n == 0:  # node 0's gradient: minus the others'
                g0 = -(Dm_inv[t, 0, 0] + Dm_inv[t, 1, 0] + Dm_inv[t, 2, 0])
                g1 = -(Dm_inv[t, 0, 1] + Dm_inv[t, 1, 1] + Dm_inv[t, 2, 1])
                g2 = -(Dm_inv[t, 0, 2] + Dm_inv[t, 1, 2] + Dm_inv[t, 2, 2])
            else:
                g0, g1, g2 = Dm_inv[t, n - 1, 0], Dm_inv[t, n - 1, 1], Dm_inv[t, n - 1, 2]
            bx = (C_table[m, 0, 0] * g0 * g0 + C_table[m, 4, 4] * g2 * g2 + C_table[m, 5, 5] * g1 * g1
                  + 2.0 * (C_table[m, 0, 4] * g0 * g2 + C_table[m, 0, 5] * g0 * g1 + C_table[m, 4, 5] * g2 * g1))
            by = (C_table[m, 1, 1] * g1 * g1 + C_table[m, 3, 3] * g2 * g2 + C_table[m, 5, 5] * g0 * g0
                  + 2.0 * (C_table[m, 1, 3] * g1 * g2 + C_table[m, 1, 5] * g1 * g0 + C_table[m, 3, 5] * g2 * g0))
            bz = (C_table[m, 2, 2] * g2 * g2 + C_table[m, 3, 3] * g1 * g1 + C_table[m, 4, 4] * g0 * g0
                  + 2.0 * (C_table[m, 2, 3] * g2 * g1 + C_table[m, 2, 4] * g2 * g0 + C_table[m, 3, 4] * g1 * g0))
            out[t, n] = volume[t] * (bx + by + bz) / 3.0


@njit(nogil=True, cache=True, inline="always")
def _add_tet(f, nodes, t, lumped_mass, node_stiffness, force, mass, stiffness):
    """Scatter tet t's nodal forces f (12,), lumped mass and diagonal stiffness onto pool ``nodes`` (4,)."""
    for n in range(4):
        v = nodes[n]
        for r in range(3):
            force[v, r] += f[3 * n + r]
        mass[v] += lumped_mass[t]
        stiffness[v] += node_stiffness[t, n]


@njit(nogil=True, cache=True)
def _residual_kernel(front_tets, tets, children, fine_vertices, tet_level, vertex_level, parent_edge, bptr, bverts,
                     Dm_inv, volume, C_table, material, lumped_mass, node_stiffness, x, fixed, gravity, ext, inv_size,
                     force, mass, stiffness, min_level, converted, listed, hanging, moves, out):
    """Fill out (nF,) and moves (V,) or (0,) for :func:`residual_indicator`; the scratch arrays come and go cleared."""
    nF = front_tets.shape[0]
    # the coarsest front level touching each vertex: a vertex made at level l hangs on the refined
    # front where a front tet of level l - 2 or coarser has it on its boundary
    for i in range(nF):
        t = front_tets[i]
        lev = tet_level[t]
        for n in range(4):
            v = tets[t, n]
            if lev < min_level[v]:
                min_level[v] = lev
        for p in range(bptr[t], bptr[t + 1]):
            v = bverts[p]
            if lev < min_level[v]:
                min_level[v] = lev
    F = np.empty((3, 3))
    e = np.empty(6)
    S = np.empty(6)
    f = np.empty(12)
    x10 = np.empty((10, 3))
    loc = np.empty((1, 4), dtype=np.int64)
    no_prestress = np.zeros((0, 6))
    nodes = np.empty(4, dtype=np.int64)
    for i in range(nF):
        t = front_tets[i]
        if children[t, 0] < 0:  # a leaf: itself, at its vertices' positions
            for n in range(4):
                loc[0, n] = n
                nodes[n] = tets[t, n]
                for r in range(3):
                    x10[n, r] = x[tets[t, n], r]
            kids = 1
        else:
            kids = 8
            for n in range(4):
                for r in range(3):
                    x10[n, r] = x[fine_vertices[t, n], r]
            for q in range(6):
                for r in range(3):
                    x10[4 + q, r] = 0.5 * (x10[_EDGE_A[q], r] + x10[_EDGE_B[q], r])
        for k in range(kids):
            c = t
            if kids == 8:
                c = children[t, k]
                for n in range(4):
                    v = tets[c, n]
                    nodes[n] = v
                    for q in range(10):
                        if fine_vertices[t, q] == v:
                            loc[0, n] = q
            _elastic_forces12(x10, loc, 0, Dm_inv, volume, C_table, material, c, no_prestress, 0, F, e, S, f)
            _add_tet(f, nodes, c, lumped_mass, node_stiffness, force, mass, stiffness)
    # the refined front's hanging vertices hand their force and mass on to their edge's ends, as the
    # stepping's elimination does (finest first: an end may hang itself), so that the ends see the
    # whole of their star
    n_hang = 0
    for i in range(nF):
        t = front_tets[i]
        coarse = children[t, 0] >= 0
        for q in range(10 if coarse else 4):
            v = fine_vertices[t, q] if coarse else tets[t, q]
            if not listed[v] and min_level[v] < vertex_level[v] - 1:
                listed[v] = True
                hanging[n_hang] = v
                n_hang += 1
    if n_hang > 0:
        order = np.argsort(-vertex_level[hanging[:n_hang]].astype(np.int64), kind="mergesort")
        for k in range(n_hang):
            h = hanging[order[k]]
            a, b = parent_edge[h, 0], parent_edge[h, 1]
            for r in range(3):
                force[a, r] += 0.5 * force[h, r]
                force[b, r] += 0.5 * force[h, r]
                force[h, r] = 0.0
            mass[a] += 0.5 * mass[h]
            mass[b] += 0.5 * mass[h]
            mass[h] = 0.0
            listed[h] = False
    # force -> acceleration on the refined front, once per vertex (``converted`` marks the done ones)
    for i in range(nF):
        t = front_tets[i]
        coarse = children[t, 0] >= 0
        for q in range(10 if coarse else 4):
            v = fine_vertices[t, q] if coarse else tets[t, q]
            if converted[v]:
                continue
            converted[v] = True
            held = fixed[v] or mass[v] <= 0.0
            for r in range(3):
                a = 0.0
                if not held:
                    a = force[v, r] / mass[v] + gravity[r]
                    if ext.shape[0] > 0:
                        a += ext[v, r]
                force[v, r] = a
    for i in range(nF):
        t = front_tets[i]
        if children[t, 0] < 0:
            continue
        worst = 0.0
        for q in range(6):
            j = fine_vertices[t, 4 + q]
            a = fine_vertices[t, _EDGE_A[q]]
            b = fine_vertices[t, _EDGE_B[q]]
            if fixed[j] or stiffness[j] <= 0.0:
                continue
            if (min_level[j] < vertex_level[j] - 1 or min_level[a] < vertex_level[a] - 1
                    or min_level[b] < vertex_level[b] - 1):
                continue  # hangs on the refined front: its star is not whole
            d0 = force[j, 0] - 0.5 * (force[a, 0] + force[b, 0])
            d1 = force[j, 1] - 0.5 * (force[a, 1] + force[b, 1])
            d2 = force[j, 2] - 0.5 * (force[a, 2] + force[b, 2])
            move = mass[j] * np.sqrt(d0 * d0 + d1 * d1 + d2 * d2) / stiffness[j]
            if moves.shape[0] > 0:
                moves[j] = move * inv_size
            if move > worst:
                worst = move
        out[i] = worst * inv_size
    # clear what was used: the same vertices, touched again
    for i in range(nF):
        t = front_tets[i]
        for n in range(4):
            min_level[tets[t, n]] = 127
        for p in range(bptr[t], bptr[t + 1]):
            min_level[bverts[p]] = 127
        for q in range(10 if children[t, 0] >= 0 else 4):
            v = fine_vertices[t, q] if children[t, 0] >= 0 else tets[t, q]
            force[v, 0] = 0.0
            force[v, 1] = 0.0
            force[v, 2] = 0.0
            mass[v] = 0.0
            stiffness[v] = 0.0
            converted[v] = False


def cache_is_warm():
    """Return True when numba's on-disk cache holds the residual kernels, False when not, None if unknown.

    The same reading of numba's cache index as :func:`~tet_adaptive_ros.sim.kernels.cache_is_warm`.
    """
    from .kernels import cached_in_index

    return cached_in_index((_residual_kernel, _node_stiffness))
