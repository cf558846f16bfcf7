"""Stress offsets: a coarse tet that takes over from finer ones starts in their equilibrium.

When a coarse tet replaces finer front tets, its elastic forces at the current deformation are
not theirs: their edge midpoints snap onto its straight edges, its estimated ``C`` is not their
inhomogeneous material, and a linear tet is stiffer in bending than its children. Left alone,
a settled, sagging body springs back at every coarsening (issue 11). Switched on with
``switching.stress_offset``, the simulator takes at each coarsening a **stress offset** for the
new coarse tet: the constant second Piola-Kirchhoff stress ``S_off`` (Voigt 6, Pa, material
frame) whose corner forces make up the difference between the replaced tets' forces, carried to
the coarse tet's corners by its linear interpolation, and the coarse tet's own. A tet has 12
force components, 6 of them rigid (net force and torque, zero for both force sets), so the 6
stresses represent the difference exactly up to the small torque of moving midpoint forces onto
straight edges (a least-squares fit). From then on the tet is prestressed, ``P = F (C e + S_off)``:
the offset turns with the tet and does work ``V S_off . e`` (counted in the elastic energy, a
conservative force). It stays while the tet is on the front and is dropped when the tet refines
(the children carry the state from there); a tet that coarsens further hands its offset on
through its forces.

An offset belongs to the state it was taken in, ``e0`` (the tet's Green strain at coarsening):
a body that coarsened while loaded and is then let go would keep the offset's share of the load
and stay bent. So an offset tet that unloads, its strain's share along ``e0`` falling below
:data:`DEPARTURE` (:func:`departed`), refines, and its children relax from where it was.
(Loading on, or across, is left to the indicator: refining on every strain change churned the
front of the pushed bunny, ``bench/local_push.py``, at 4x the cost; refining below a share of
0.5 cost 28 % more tet updates than 0.1 for 0.05 % of err_max. Scaling the offset down with the
strain instead is not conservative: it gained or lost half the energy of a free swing in the
tests.) An offset is a row of 12: ``S_off`` (6, Pa) then ``e0`` (6).

Everything runs over arrays of the tets involved (coarsening events and the front tets that hold
an offset): numba passes for the per-frame forces and the offsets taken at a coarsening, numpy
for the rest; nothing loops per tet in Python.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ..estimate import cholesky_solve
from .model import SimModel

# Voigt index pairs with engineering shear (kernels._green): e = (E00, E11, E22, 2E12, 2E02, 2E01)
_VOIGT_I = np.array([0, 1, 2, 1, 0, 0])
_VOIGT_J = np.array([0, 1, 2, 2, 2, 1])


def deformation_gradients(corners, Dm_inv):
    """F (k, 3, 3) of tets with deformed corners (k, 4, 3) [m] and rest Dm^-1 (k, 3, 3) [1/m]."""
    Ds = np.transpose(corners[:, 1:] - corners[:, :1], (0, 2, 1))  # columns are edges
    return Ds @ Dm_inv


def green_strain(F):
    """Voigt Green strain (k, 6) with engineering shear of F (k, 3, 3)."""
    E = 0.5 * (np.transpose(F, (0, 2, 1)) @ F - np.eye(3))
    e = E[:, _VOIGT_I, _VOIGT_J]
    e[:, 3:] *= 2.0
    return e


def stress_tensor(S):
    """Return the symmetric (k, 3, 3) of Voigt stresses (k, 6) (stresses: no factor 2 on the shear)."""
    out = np.empty((len(S), 3, 3))
    out[:, _VOIGT_I, _VOIGT_J] = S
    out[:, _VOIGT_J, _VOIGT_I] = S
    return out


def stress_forces(F, Dm_inv, volume, S):
    """Nodal forces (k, 4, 3) [N] of second Piola-Kirchhoff stresses S (k, 6) [Pa] in tets with F (k, 3, 3).

    ``f = -V P Dm^-T`` with ``P = F S`` for nodes 1..3 (columns), node 0 the negative sum, as the
    kernels compute it; ``volume`` (k,) m^3.
    """
    H = -volume[:, None, None] * (F @ stress_tensor(S) @ np.transpose(Dm_inv, (0, 2, 1)))
    forces = np.empty((len(F), 4, 3))
    forces[:, 1:] = np.transpose(H, (0, 2, 1))
    forces[:, 0] = -forces[:, 1:].sum(axis=1)
    return forces


#: an offset tet refines when its Green strain's share along the one it coarsened at, e . e0 / |e0|^2,
#: falls below this (it unloads); offsets taken below DEPARTURE_FLOOR strain (near rest) stay
DEPARTURE = 0.1
DEPARTURE_FLOOR = 1e-3


def departed(strain, offset_rows):
    """(k,) bool: the offset tets that unload, Green strain ``strain`` (k, 6) against their ``e0`` (see DEPARTURE)."""
    e0 = offset_rows[:, 6:]
    norm2 = (e0 ** 2).sum(axis=1)
    share = (strain * e0).sum(axis=1) / np.maximum(norm2, DEPARTURE_FLOOR ** 2)
    return (norm2 > DEPARTURE_FLOOR ** 2) & (share < DEPARTURE)


def elastic_forces(model: SimModel, tet_ids, positions, offsets=None):
    """St. Venant-Kirchhoff nodal forces (k, 4, 3) [N] of global tets ``tet_ids`` (k,) over pool ``positions`` (V, 3).

    ``offsets`` (k, 6) [Pa], when given, is added to each tet's stress (a prestress).
    """
    ids = np.asarray(tet_ids, dtype=np.int64)
    F = deformation_gradients(positions[model.tets[ids]], model.Dm_inv[ids])
    S = np.einsum("kij,kj->ki", model.C_table[model.material_index[ids]], green_strain(F))
    if offsets is not None:
        S = S + offsets
    return stress_forces(F, model.Dm_inv[ids], model.rest_volume[ids], S)


def rest_barycentric(model: SimModel, tet_ids, points):
    """Barycentric coordinates (k, 4) of rest-space ``points`` (k, 3) [m] in global tets ``tet_ids`` (k,)."""
    ids = np.asarray(tet_ids, dtype=np.int64)
    X0 = model.rest_positions[model.tets[ids, 0]]
    lam = np.einsum("kij,kj->ki", model.Dm_inv[ids], points - X0)
    return np.concatenate([1.0 - lam.sum(axis=1, keepdims=True), lam], axis=1)


def coarsening_offsets(model: SimModel, coarse, replaced, replaced_by, positions, replaced_offsets=None):
    """Stress offsets (k, 6) [Pa] for coarse tets that take over from finer front tets.

    ``coarse`` (k,) global ids of the new coarse tets; ``replaced`` (m,) the front tets they
    replace and ``replaced_by`` (m,) the row in ``coarse`` of each one's ancestor;
    ``positions`` (V, 3) the pool positions of the front being left [m];
    ``replaced_offsets`` (m, 6) the stresses their offsets exerted [Pa] (zero if None). Returns
    ``(offsets (k, 12), misfit (k,))``: each offset row is ``S_off`` (6) and the coarse tet's
    Green strain now (6); misfit is the part of the force difference the 6 stresses cannot
    carry, relative to it (rigid-body torque of straightening the edges; ~0).

    The replaced tets' forces (:func:`elastic_forces`) are carried to the coarse corners by the
    coarse tet's linear interpolation (the virtual work of the fine forces under the coarse
    shape functions, what the hanging elimination does); ``S_off`` is the least-squares stress
    whose corner forces (linear in ``S``: 6 columns, the forces of unit stresses) make up their
    difference from the coarse tet's own. One numba pass (:func:`_offsets_kernel`).
    """
    coarse = np.ascontiguousarray(coarse, dtype=np.int64)
    replaced = np.ascontiguousarray(replaced, dtype=np.int64)
    replaced_by = np.ascontiguousarray(replaced_by, dtype=np.int64)
    k = len(coarse)
    out, misfit = np.zeros((k, 12)), np.zeros(k)
    extra = np.zeros((0, 6)) if replaced_offsets is None else np.ascontiguousarray(replaced_offsets, dtype=np.float64)
    _offsets_kernel(model.tets, model.Dm_inv, model.rest_volume, model.C_table, model.material_index,
                    model.rest_positions, np.ascontiguousarray(positions, dtype=np.float64), coarse, replaced,
                    replaced_by, extra, out, misfit)
    return out, misfit


@njit(nogil=True, cache=True, inline="always")
def _deformation(x, corners, row, Dm_inv, t, F):
    """F (3, 3) of tet t (its Dm_inv) with corners[row] (4,) vertex ids into x (n, 3): the rows of Ds times Dm^-1."""
    i0, i1, i2, i3 = corners[row, 0], corners[row, 1], corners[row, 2], corners[row, 3]
    for r in range(3):
        a1 = x[i1, r] - x[i0, r]
        a2 = x[i2, r] - x[i0, r]
        a3 = x[i3, r] - x[i0, r]
        for c in range(3):
            F[r, c] = a1 * Dm_inv[t, 0, c] + a2 * Dm_inv[t, 1, c] + a3 * Dm_inv[t, 2, c]


@njit(nogil=True, cache=True, inline="always")
def _green6(F, e):
    """Voigt Green strain e (6,) with engineering shear of F (3, 3)."""
    for q in range(6):
        i, j = _VOIGT_I[q], _VOIGT_J[q]
        g = F[0, i] * F[0, j] + F[1, i] * F[1, j] + F[2, i] * F[2, j]
        e[q] = 0.5 * (g - 1.0) if i == j else g  # 2 E_ij = (F^T F)_ij off the diagonal


@njit(nogil=True, cache=True, inline="always")
def _forces12(F, Dm_inv, t, vol, S, f):
    """Nodal forces f (12,) [N], node-major, of Voigt stress S (6,) [Pa] in tet t (see :func:`stress_forces`)."""
    s0, s1, s2, s3, s4, s5 = S[0], S[1], S[2], S[3], S[4], S[5]
    for r in range(3):
        p0 = F[r, 0] * s0 + F[r, 1] * s5 + F[r, 2] * s4
        p1 = F[r, 0] * s5 + F[r, 1] * s1 + F[r, 2] * s3
        p2 = F[r, 0] * s4 + F[r, 1] * s3 + F[r, 2] * s2
        total = 0.0
        for j in range(3):
            h = -vol * (p0 * Dm_inv[t, j, 0] + p1 * Dm_inv[t, j, 1] + p2 * Dm_inv[t, j, 2])
            f[3 * (j + 1) + r] = h
            total += h
        f[r] = -total


@njit(nogil=True, cache=True, inline="always")
def _elastic_forces12(x, corners, row, Dm_inv, volume, C_table, material, t, extra, q, F, e, S, f):
    """St. Venant-Kirchhoff forces f (12,) [N] of tet t, corners at x[corners[row]] (4,), plus prestress row q of extra.

    t gives the rest data and the material; a pool x passes ``tets, t``, a local one its own
    corner rows. extra (m, 6) [Pa], with no rows: none. F (3, 3), e (6,) and S (6,) are scratch
    and hold the tet's deformation gradient, Green strain and stress on return (see
    :func:`elastic_forces`).
    """
    _deformation(x, corners, row, Dm_inv, t, F)
    _green6(F, e)
    m = material[t]
    for a in range(6):
        acc = 0.0
        for b in range(6):
            acc += C_table[m, a, b] * e[b]
        S[a] = acc + extra[q, a] if extra.shape[0] > 0 else acc
    _forces12(F, Dm_inv, t, volume[t], S, f)


@njit(nogil=True, cache=True)
def _offsets_kernel(tets, Dm_inv, volume, C_table, material, X, x, coarse, replaced, replaced_by, extra, out,
                    misfit):
    """Fill out (k, 12) and misfit (k,) for :func:`coarsening_offsets`; extra (m, 6) or (0, 6) the replaced offsets."""
    k = coarse.shape[0]
    target = np.zeros((k, 12))
    F = np.empty((3, 3))
    e = np.empty(6)
    S = np.empty(6)
    f = np.empty(12)
    for q in range(replaced.shape[0]):
        t = replaced[q]
        o = replaced_by[q]
        c = coarse[o]
        _elastic_forces12(x, tets, t, Dm_inv, volume, C_table, material, t, extra, q, F, e, S, f)
        c0 = tets[c, 0]
        for n in range(4):  # each fine node's force, by the coarse tet's barycentric weights there
            node = tets[t, n]
            d0 = X[node, 0] - X[c0, 0]
            d1 = X[node, 1] - X[c0, 1]
            d2 = X[node, 2] - X[c0, 2]
            l1 = Dm_inv[c, 0, 0] * d0 + Dm_inv[c, 0, 1] * d1 + Dm_inv[c, 0, 2] * d2
            l2 = Dm_inv[c, 1, 0] * d0 + Dm_inv[c, 1, 1] * d1 + Dm_inv[c, 1, 2] * d2
            l3 = Dm_inv[c, 2, 0] * d0 + Dm_inv[c, 2, 1] * d1 + Dm_inv[c, 2, 2] * d2
            w0 = 1.0 - (l1 + l2 + l3)
            for r in range(3):
                g = f[3 * n + r]
                target[o, r] += w0 * g
                target[o, 3 + r] += l1 * g
                target[o, 6 + r] += l2 * g
                target[o, 9 + r] += l3 * g
    A = np.empty((12, 6))
    diff = np.empty(12)
    N = np.empty((6, 6))
    L = np.empty((6, 6))
    rhs = np.empty(6)
    sol = np.empty(6)
    no_extra = extra[:0]
    for o in range(k):
        c = coarse[o]
        _elastic_forces12(x, tets, c, Dm_inv, volume, C_table, material, c, no_extra, 0, F, e, S, f)
        dnorm = 0.0
        for i in range(12):
            diff[i] = target[o, i] - f[i]
            dnorm += diff[i] * diff[i]
        # the force map is linear in S: its 6 columns are the forces of unit stresses
        for j in range(6):
            for a in range(6):
                S[a] = 1.0 if a == j else 0.0
            _forces12(F, Dm_inv, c, volume[c], S, f)
            for i in range(12):
                A[i, j] = f[i]
        for a in range(6):  # normal equations, solved by Cholesky (A has full rank for any valid F)
            acc = 0.0
            for i in range(12):
                acc += A[i, a] * diff[i]
            rhs[a] = acc
            for b in range(6):
                acc = 0.0
                for i in range(12):
                    acc += A[i, a] * A[i, b]
                N[a, b] = acc
        ok = cholesky_solve(N, 0.0, rhs, L, sol)
        for a in range(6):
            ok = ok and np.isfinite(sol[a])
        if ok:
            rnorm = 0.0
            for i in range(12):
                acc = -diff[i]
                for j in range(6):
                    acc += A[i, j] * sol[j]
                rnorm += acc * acc
            misfit[o] = np.sqrt(rnorm) / max(np.sqrt(dnorm), 1e-300)
            for a in range(6):
                out[o, a] = sol[a]
        else:  # a degenerate tet (cannot happen for a valid state) keeps no offset
            misfit[o] = 1.0
        for a in range(6):
            out[o, 6 + a] = e[a]


@njit(nogil=True, cache=True)
def add_prestress_forces(local, ids, x, Dm_inv, volume, offsets, out):
    """Add the nodal forces of prestresses to ``out`` (n, 3) [N]: :func:`stress_forces` per tet, scattered.

    local (k, 4) compact vertex ids of the tets; ids (k,) their global ids (rows of Dm_inv (T, 3, 3)
    and volume (T,)); x (n, 3) compact positions [m]; offsets (k, 6) Voigt [Pa]. Runs once a
    frame over the front tets holding an offset (one pass, no temporaries); the first 6 of each
    offset row (12,) are its stress.
    """
    F = np.empty((3, 3))
    f = np.empty(12)
    for q in range(local.shape[0]):
        t = ids[q]
        _deformation(x, local, q, Dm_inv, t, F)
        _forces12(F, Dm_inv, t, volume[t], offsets[q], f)
        for n in range(4):
            for r in range(3):
                out[local[q, n], r] += f[3 * n + r]


def load_kernels(model: SimModel, x, positions):
    """Load (or compile) the offset and sparse-table kernels before the first frame that needs them (Simulator.warm_up).

    A front with no offset and no coarsening (a body at rest) would otherwise load them inside a
    running frame. They are called on no tets, with the argument types of the real calls: x (n, 3)
    compact positions [m], positions (V, 3) the pool's.
    """
    no_tets = np.zeros((0, 4), dtype=np.int32)
    add_prestress_forces(no_tets, np.zeros(0, dtype=np.int32), x, model.Dm_inv, model.rest_volume, np.zeros((0, 12)),
                         np.zeros_like(x))
    none = np.zeros(0, dtype=np.int64)
    coarsening_offsets(model, none, none, none, positions, np.zeros((0, 6)))
    one, row = np.zeros(1, dtype=np.int32), np.zeros((1, 12))  # the sparse tables' kernels: one entry each
    lookup(one, row, one)
    merge(one, row, one, row)
    drop(one, row, one)
    unique_holders(one, one)


def lookup(ids, values, query):
    """Rows of a sparse table for ``query`` (q,): ``(values (q, ...) zero where absent, found (q,) bool)``.

    ``ids`` (k,) sorted unique keys, ``values`` (k, ...) their rows.
    """
    query = np.ascontiguousarray(query)
    out = np.zeros((len(query),) + values.shape[1:])
    found = np.zeros(len(query), dtype=bool)
    if len(ids) and len(query):
        width = out[0].size
        _lookup(np.ascontiguousarray(ids), np.ascontiguousarray(values).reshape(len(ids), width), query,
                out.reshape(len(query), width), found)
    return out, found


@njit(nogil=True, cache=True)
def _lookup(ids, values, query, out, found):
    """Copy the rows (k, w) of ``query`` (q,) keys found in the sorted ``ids`` (k,) into out (q, w), flag found (q,).

    The binary search of np.searchsorted (the first id not below the key) per key, without its
    clipped indices, masks and gathers (each a numpy step of 10-50 us a front change).
    """
    for i in range(query.shape[0]):
        key = query[i]
        lo, hi = 0, ids.shape[0]
        while lo < hi:
            mid = (lo + hi) >> 1
            if ids[mid] < key:
                lo = mid + 1
            else:
                hi = mid
        if lo < ids.shape[0] and ids[lo] == key:
            found[i] = True
            for c in range(values.shape[1]):
                out[i, c] = values[lo, c]


def merge(ids, values, new_ids, new_values):
    """Sparse table ``(ids, values)`` with the rows ``new_ids`` (m,) set to ``new_values`` (replacing), sorted."""
    new_ids = np.ascontiguousarray(new_ids, dtype=ids.dtype)
    dtype = np.result_type(values, new_values)
    tail = values.shape[1:]
    width = int(np.prod(tail, dtype=np.int64))
    merged_ids, merged = _merge(np.ascontiguousarray(ids), np.ascontiguousarray(values, dtype).reshape(len(ids), width),
                                new_ids, np.ascontiguousarray(new_values, dtype).reshape(len(new_ids), width))
    return merged_ids, merged.reshape((len(merged_ids),) + tail)


@njit(nogil=True, cache=True)
def _not_in(ids, other):
    """(k,) bool: which of ids (k,) are not among other (m,) (``~np.isin``, by a binary search in a sorted copy)."""
    sorted_other = np.sort(other)
    out = np.empty(ids.shape[0], dtype=np.bool_)
    for i in range(ids.shape[0]):
        j = np.searchsorted(sorted_other, ids[i])
        out[i] = not (j < sorted_other.shape[0] and sorted_other[j] == ids[i])
    return out


@njit(nogil=True, cache=True)
def _merge(ids, values, new_ids, new_values):
    """Return ids (k,) and values (k, w) kept where not in new_ids (m,), then the new rows, in a stable sort by id.

    The order of a stable argsort of the concatenation (numpy's isin, concatenate, argsort and
    gathers cost 0.3 ms a call; a front change makes 2-3): the kept ids, sorted already, merged
    with the new ones in their stable order, kept first on a tie (an argsort where ids are not sorted).
    """
    keep = _not_in(ids, new_ids)
    n_keep = 0
    ordered = True
    for i in range(ids.shape[0]):
        n_keep += keep[i]
        ordered = ordered and (i == 0 or ids[i - 1] <= ids[i])
    n = n_keep + new_ids.shape[0]
    all_ids = np.empty(n, dtype=ids.dtype)
    rows = np.empty(n, dtype=np.int64)  # > 0: row of values, 1-based; < 0: row of new_values
    k = 0
    for i in range(ids.shape[0]):
        if keep[i]:
            all_ids[k] = ids[i]
            rows[k] = i + 1
            k += 1
    for i in range(new_ids.shape[0]):
        all_ids[k] = new_ids[i]
        rows[k] = -(i + 1)
        k += 1
    if ordered:
        by_new = np.argsort(new_ids, kind="mergesort")
        order = np.empty(n, dtype=np.int64)
        a, b = 0, 0
        for k in range(n):
            if b == by_new.shape[0] or (a < n_keep and all_ids[a] <= all_ids[n_keep + by_new[b]]):
                order[k] = a
                a += 1
            else:
                order[k] = n_keep + by_new[b]
                b += 1
    else:
        order = np.argsort(all_ids, kind="mergesort")
    out_ids = np.empty(n, dtype=ids.dtype)
    out = np.empty((n, values.shape[1]), dtype=values.dtype)
    for k in range(n):
        o = order[k]
        out_ids[k] = all_ids[o]
        r = rows[o]
        for c in range(values.shape[1]):
            out[k, c] = values[r - 1, c] if r > 0 else new_values[-r - 1, c]
    return out_ids, out


def drop(ids, values, drop_ids):
    """Sparse table ``(ids, values)`` without the rows of ``drop_ids`` (m,) (copies)."""
    keep = _not_in(np.ascontiguousarray(ids), np.ascontiguousarray(drop_ids, dtype=ids.dtype))
    return ids[keep], values[keep]


def unique_holders(old, new_owner):
    """Return the old front tets (k,) that a new, coarser front tet now holds and how they group.

    old (nF,) int32 the front being left, new_owner (T,) int32 :func:`front.front_owner` of the
    new front. Returns ``(replaced (k,) int32, coarse (c,) int32 sorted distinct holders,
    replaced_by (k,) int64 each replaced tet's row in coarse)``: what
    ``np.unique(new_owner[replaced], return_inverse=True)`` gives, in one pass.
    """
    return _unique_holders(np.ascontiguousarray(old, dtype=np.int32), new_owner)


@njit(nogil=True, cache=True)
def _unique_holders(old, new_owner):
    n = 0
    for i in range(old.shape[0]):
        h = new_owner[old[i]]
        n += h >= 0 and h != old[i]
    replaced = np.empty(n, dtype=np.int32)
    holder = np.empty(n, dtype=new_owner.dtype)
    n = 0
    for i in range(old.shape[0]):
        h = new_owner[old[i]]
        if h >= 0 and h != old[i]:
            replaced[n] = old[i]
            holder[n] = h
            n += 1
    coarse = np.unique(holder)
    return replaced, coarse, np.searchsorted(coarse, holder).astype(np.int64)


def prestress_energy(F, volume, offsets):
    """Work [J] (k,) of offsets (k, 12) over the Green strains of F (k, 3, 3): ``V S_off . e``."""
    return volume * np.einsum("ki,ki->k", offsets[:, :6], green_strain(F))


__all__ = ["deformation_gradients", "green_strain", "stress_tensor", "stress_forces", "elastic_forces",
           "rest_barycentric", "coarsening_offsets", "add_prestress_forces", "load_kernels", "prestress_energy",
           "lookup", "merge", "drop", "unique_holders", "departed", "DEPARTURE", "DEPARTURE_FLOOR"]
