"""Numba kernels of the run-time simulator: strain, stress, nodal forces, integration.

All kernels work on *compact* arrays over the active vertices of the current front
(``n`` = number of active vertices). Elasticity matrices come from a material table
``C (M, 6, 6)`` indexed per front tet (tets with bitwise equal ``C`` share a row, so a
homogeneous body streams one matrix; an inhomogeneous one has a row per tet). Nodal forces are scattered into ``n_chunks`` private buffers, one per fixed
contiguous chunk of front tets, and reduced in chunk order: the sum order never depends on
thread scheduling, so runs are bitwise repeatable for the same inputs and the same chunk
count (which is fixed, not the thread count).

Strain is Green's ``E = 0.5 (F^T F - I)``, stress second Piola-Kirchhoff ``S = C eps`` with
the Voigt convention of :mod:`tet_adaptive_ros.material`; damping is Kelvin-Voigt,
``S += beta * C * d(eps)/dt``, which leaves rigid motion undamped.
"""

import numpy as np
from numba import njit, prange

N_CHUNKS = 8  # fixed so results do not depend on the number of threads


@njit(cache=True, fastmath=False, inline="always")
def _tet_force(x, v, X, i0, i1, i2, i3, C_all, t, beta, out):
    """Forces on the 4 nodes of one tet into out (4, 3); returns its Voigt strain (6-tuple).

    The rest shape inverse is recomputed from the rest positions X (n, 3) rather than loaded:
    the kernel is memory bound, and 9 doubles per tet streamed from RAM cost more than the
    ~60 flops of an adjugate inverse on data already in cache.
    """
    r00 = X[i1, 0] - X[i0, 0]; r01 = X[i2, 0] - X[i0, 0]; r02 = X[i3, 0] - X[i0, 0]
    r10 = X[i1, 1] - X[i0, 1]; r11 = X[i2, 1] - X[i0, 1]; r12 = X[i3, 1] - X[i0, 1]
    r20 = X[i1, 2] - X[i0, 2]; r21 = X[i2, 2] - X[i0, 2]; r22 = X[i3, 2] - X[i0, 2]
    c00 = r11 * r22 - r12 * r21; c01 = r02 * r21 - r01 * r22; c02 = r01 * r12 - r02 * r11
    c10 = r12 * r20 - r10 * r22; c11 = r00 * r22 - r02 * r20; c12 = r02 * r10 - r00 * r12
    c20 = r10 * r21 - r11 * r20; c21 = r01 * r20 - r00 * r21; c22 = r00 * r11 - r01 * r10
    det = r00 * c00 + r01 * c10 + r02 * c20
    inv = 1.0 / det
    vol = det / 6.0
    b00 = c00 * inv; b01 = c01 * inv; b02 = c02 * inv
    b10 = c10 * inv; b11 = c11 * inv; b12 = c12 * inv
    b20 = c20 * inv; b21 = c21 * inv; b22 = c22 * inv
    # Ds columns: edges from node 0
    d00 = x[i1, 0] - x[i0, 0]; d01 = x[i2, 0] - x[i0, 0]; d02 = x[i3, 0] - x[i0, 0]
    d10 = x[i1, 1] - x[i0, 1]; d11 = x[i2, 1] - x[i0, 1]; d12 = x[i3, 1] - x[i0, 1]
    d20 = x[i1, 2] - x[i0, 2]; d21 = x[i2, 2] - x[i0, 2]; d22 = x[i3, 2] - x[i0, 2]
    # F = Ds Dm^-1
    f00 = d00 * b00 + d01 * b10 + d02 * b20
    f01 = d00 * b01 + d01 * b11 + d02 * b21
    f02 = d00 * b02 + d01 * b12 + d02 * b22
    f10 = d10 * b00 + d11 * b10 + d12 * b20
    f11 = d10 * b01 + d11 * b11 + d12 * b21
    f12 = d10 * b02 + d11 * b12 + d12 * b22
    f20 = d20 * b00 + d21 * b10 + d22 * b20
    f21 = d20 * b01 + d21 * b11 + d22 * b21
    f22 = d20 * b02 + d21 * b12 + d22 * b22
    # Green strain, Voigt with engineering shear
    e0 = 0.5 * (f00 * f00 + f10 * f10 + f20 * f20 - 1.0)
    e1 = 0.5 * (f01 * f01 + f11 * f11 + f21 * f21 - 1.0)
    e2 = 0.5 * (f02 * f02 + f12 * f12 + f22 * f22 - 1.0)
    e3 = f01 * f02 + f11 * f12 + f21 * f22
    e4 = f00 * f02 + f10 * f12 + f20 * f22
    e5 = f00 * f01 + f10 * f11 + f20 * f21
    s0 = e0; s1 = e1; s2 = e2; s3 = e3; s4 = e4; s5 = e5
    if beta > 0.0:
        w00 = v[i1, 0] - v[i0, 0]; w01 = v[i2, 0] - v[i0, 0]; w02 = v[i3, 0] - v[i0, 0]
        w10 = v[i1, 1] - v[i0, 1]; w11 = v[i2, 1] - v[i0, 1]; w12 = v[i3, 1] - v[i0, 1]
        w20 = v[i1, 2] - v[i0, 2]; w21 = v[i2, 2] - v[i0, 2]; w22 = v[i3, 2] - v[i0, 2]
        g00 = w00 * b00 + w01 * b10 + w02 * b20
        g01 = w00 * b01 + w01 * b11 + w02 * b21
        g02 = w00 * b02 + w01 * b12 + w02 * b22
        g10 = w10 * b00 + w11 * b10 + w12 * b20
        g11 = w10 * b01 + w11 * b11 + w12 * b21
        g12 = w10 * b02 + w11 * b12 + w12 * b22
        g20 = w20 * b00 + w21 * b10 + w22 * b20
        g21 = w20 * b01 + w21 * b11 + w22 * b21
        g22 = w20 * b02 + w21 * b12 + w22 * b22
        # strain rate 0.5 (Fdot^T F + F^T Fdot), Voigt
        s0 += beta * (g00 * f00 + g10 * f10 + g20 * f20)
        s1 += beta * (g01 * f01 + g11 * f11 + g21 * f21)
        s2 += beta * (g02 * f02 + g12 * f12 + g22 * f22)
        s3 += beta * (g01 * f02 + g11 * f12 + g21 * f22 + f01 * g02 + f11 * g12 + f21 * g22)
        s4 += beta * (g00 * f02 + g10 * f12 + g20 * f22 + f00 * g02 + f10 * g12 + f20 * g22)
        s5 += beta * (g00 * f01 + g10 * f11 + g20 * f21 + f00 * g01 + f10 * g11 + f20 * g21)
    S00 = C_all[t, 0, 0] * s0 + C_all[t, 0, 1] * s1 + C_all[t, 0, 2] * s2 + C_all[t, 0, 3] * s3 + C_all[t, 0, 4] * s4 + C_all[t, 0, 5] * s5
    S11 = C_all[t, 1, 0] * s0 + C_all[t, 1, 1] * s1 + C_all[t, 1, 2] * s2 + C_all[t, 1, 3] * s3 + C_all[t, 1, 4] * s4 + C_all[t, 1, 5] * s5
    S22 = C_all[t, 2, 0] * s0 + C_all[t, 2, 1] * s1 + C_all[t, 2, 2] * s2 + C_all[t, 2, 3] * s3 + C_all[t, 2, 4] * s4 + C_all[t, 2, 5] * s5
    S12 = C_all[t, 3, 0] * s0 + C_all[t, 3, 1] * s1 + C_all[t, 3, 2] * s2 + C_all[t, 3, 3] * s3 + C_all[t, 3, 4] * s4 + C_all[t, 3, 5] * s5
    S02 = C_all[t, 4, 0] * s0 + C_all[t, 4, 1] * s1 + C_all[t, 4, 2] * s2 + C_all[t, 4, 3] * s3 + C_all[t, 4, 4] * s4 + C_all[t, 4, 5] * s5
    S01 = C_all[t, 5, 0] * s0 + C_all[t, 5, 1] * s1 + C_all[t, 5, 2] * s2 + C_all[t, 5, 3] * s3 + C_all[t, 5, 4] * s4 + C_all[t, 5, 5] * s5
    # P = F S (first Piola-Kirchhoff)
    p00 = f00 * S00 + f01 * S01 + f02 * S02
    p01 = f00 * S01 + f01 * S11 + f02 * S12
    p02 = f00 * S02 + f01 * S12 + f02 * S22
    p10 = f10 * S00 + f11 * S01 + f12 * S02
    p11 = f10 * S01 + f11 * S11 + f12 * S12
    p12 = f10 * S02 + f11 * S12 + f12 * S22
    p20 = f20 * S00 + f21 * S01 + f22 * S02
    p21 = f20 * S01 + f21 * S11 + f22 * S12
    p22 = f20 * S02 + f21 * S12 + f22 * S22
    # H = -vol P Dm^-T : column k is the force on node k+1
    out[1, 0] = -vol * (p00 * b00 + p01 * b01 + p02 * b02)
    out[1, 1] = -vol * (p10 * b00 + p11 * b01 + p12 * b02)
    out[1, 2] = -vol * (p20 * b00 + p21 * b01 + p22 * b02)
    out[2, 0] = -vol * (p00 * b10 + p01 * b11 + p02 * b12)
    out[2, 1] = -vol * (p10 * b10 + p11 * b11 + p12 * b12)
    out[2, 2] = -vol * (p20 * b10 + p21 * b11 + p22 * b12)
    out[3, 0] = -vol * (p00 * b20 + p01 * b21 + p02 * b22)
    out[3, 1] = -vol * (p10 * b20 + p11 * b21 + p12 * b22)
    out[3, 2] = -vol * (p20 * b20 + p21 * b21 + p22 * b22)
    for c in range(3):
        out[0, c] = -(out[1, c] + out[2, c] + out[3, c])
    return e0, e1, e2, e3, e4, e5


@njit(parallel=True, cache=True)
def advance(n_sub, dt, local_tets, tet_mat, x, v, X, C, beta, fbuf, f, f_ext,
            inv_mass, free, hang, hang_a, hang_b, gravity, mass_damping, ground_z, friction,
            use_ground, strain_out, strain_limit):
    """Advance the compact state ``n_sub`` substeps of ``dt`` seconds (symplectic Euler).

    Per substep: elastic + Kelvin-Voigt forces of the front (per-chunk buffers, fixed-order
    reduction), external forces ``f_ext`` (n, 3) [N], hanging-node elimination (force half to
    each edge end, finest first), integration of the free vertices with gravity (3,) [m/s^2],
    mass damping [1/s] and ground contact, then hanging vertices placed at their edge midpoints.

    local_tets (nF, 4) compact ids; tet_mat (nF,) int32 material ids into the table C (M, 6, 6)
    [Pa]; X (n, 3) compact rest positions [m]; x, v, f (n, 3); fbuf (N_CHUNKS, n, 3) scratch; inv_mass (n,)
    [1/kg]; free (n,) bool; hang, hang_a, hang_b (h,) compact ids coarsest first;
    strain_out (nF, 6) receives the Voigt strains of the last substep.
    Returns ``(substeps_done, max_strain)``: fewer than ``n_sub`` when a strain component
    exceeded ``strain_limit`` or was NaN (the divergence guard); the state then holds the
    last good substep (finite).
    """
    n_front = local_tets.shape[0]
    n_chunks = fbuf.shape[0]
    n = x.shape[0]
    chunk_max = np.zeros(n_chunks)
    max_strain = 0.0
    for s in range(n_sub):
        for c in prange(n_chunks):
            buf = fbuf[c]
            for i in range(n):
                buf[i, 0] = 0.0
                buf[i, 1] = 0.0
                buf[i, 2] = 0.0
            lo = (n_front * c) // n_chunks
            hi = (n_front * (c + 1)) // n_chunks
            out = np.empty((4, 3))
            m = 0.0
            for i in range(lo, hi):
                i0 = local_tets[i, 0]; i1 = local_tets[i, 1]; i2 = local_tets[i, 2]; i3 = local_tets[i, 3]
                e = _tet_force(x, v, X, i0, i1, i2, i3, C, tet_mat[i], beta, out)
                for k in range(6):
                    strain_out[i, k] = e[k]
                    a = abs(e[k])
                    if not (a <= m):
                        m = a if a == a else np.inf
                for d in range(3):
                    buf[i0, d] += out[0, d]
                    buf[i1, d] += out[1, d]
                    buf[i2, d] += out[2, d]
                    buf[i3, d] += out[3, d]
            chunk_max[c] = m
        max_strain = chunk_max.max()
        if not (max_strain <= strain_limit):
            return s, max_strain
        for i in prange(n):
            for d in range(3):
                acc = f_ext[i, d]
                for c in range(n_chunks):
                    acc += fbuf[c, i, d]
                f[i, d] = acc
        for k in range(hang.shape[0] - 1, -1, -1):
            h = hang[k]; a = hang_a[k]; b = hang_b[k]
            for d in range(3):
                half = 0.5 * f[h, d]
                f[a, d] += half
                f[b, d] += half
                f[h, d] = 0.0
        for i in prange(n):
            if not free[i]:
                continue
            im = inv_mass[i]
            for d in range(3):
                v[i, d] += dt * (f[i, d] * im + gravity[d] - mass_damping * v[i, d])
            if use_ground:
                if x[i, 2] + dt * v[i, 2] < ground_z:
                    # normal impulse that lands the vertex on the plane; Coulomb friction from it
                    dvn = (ground_z - x[i, 2]) / dt - v[i, 2]
                    v[i, 2] += dvn
                    vt = np.sqrt(v[i, 0] ** 2 + v[i, 1] ** 2)
                    if vt > 0.0:
                        scale = max(0.0, 1.0 - friction * abs(dvn) / vt)
                        v[i, 0] *= scale
                        v[i, 1] *= scale
            for d in range(3):
                x[i, d] += dt * v[i, d]
        for k in range(hang.shape[0]):
            h = hang[k]; a = hang_a[k]; b = hang_b[k]
            for d in range(3):
                x[h, d] = 0.5 * (x[a, d] + x[b, d])
                v[h, d] = 0.5 * (v[a, d] + v[b, d])
    return n_sub, max_strain


@njit(parallel=True, cache=True)
def elastic_energy(local_tets, tet_ids, tet_mat, x, Dm_inv, rest_volume, C):
    """Total St. Venant-Kirchhoff energy [J] of the front: sum of V/2 eps^T C eps."""
    n_front = local_tets.shape[0]
    acc = np.zeros(n_front)
    for i in prange(n_front):
        t = tet_ids[i]
        i0 = local_tets[i, 0]; i1 = local_tets[i, 1]; i2 = local_tets[i, 2]; i3 = local_tets[i, 3]
        F = np.empty((3, 3))
        for r in range(3):
            a1 = x[i1, r] - x[i0, r]; a2 = x[i2, r] - x[i0, r]; a3 = x[i3, r] - x[i0, r]
            for c in range(3):
                F[r, c] = a1 * Dm_inv[t, 0, c] + a2 * Dm_inv[t, 1, c] + a3 * Dm_inv[t, 2, c]
        E = 0.5 * (F.T @ F - np.eye(3))
        e = np.array([E[0, 0], E[1, 1], E[2, 2], 2 * E[1, 2], 2 * E[0, 2], 2 * E[0, 1]])
        acc[i] = 0.5 * rest_volume[t] * (e @ (C[tet_mat[i]] @ e))
    return acc.sum()
