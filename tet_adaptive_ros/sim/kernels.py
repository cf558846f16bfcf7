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
BLOCK = 64    # tets per gather / compute / scatter block (scratch rows stay in L1)

# Rows of the per-chunk scratch (each row BLOCK doubles, one column per tet of the block). One
# flat array with compile-time row offsets: LLVM then sees constant distances between all the
# rows and vectorizes the compute loop without runtime alias checks.
_R = 0        # 9 rows: rest edges X_k - X_0 (Dm), row-major r00 r01 r02 r10 ...
_D = 9        # 9 rows: deformed edges (Ds)
_W = 18       # 9 rows: velocity differences (Ds dot)
_C = 27       # 36 rows: the tet's C, row-major (only for blocks with mixed materials)
_F = 63       # 12 rows: force on node k component d at _F + 3 k + d
_E = 75       # 6 rows: Voigt strain
_M = 81       # 1 row: max |strain component| of the tet, NaN as inf
_ROWS = 82

_FASTMATH = {"contract"}  # FMA contraction only: deterministic for a build, no reassociation


@njit(cache=True, fastmath=_FASTMATH, inline="always")
def _kinematics(G, j, beta, damp):
    """Dm^-1 (9), volume, F (9), Voigt strain e (6) and the stressed strain s (6) of column j.

    The rest shape inverse is recomputed from the gathered rest edges rather than loaded: 9
    doubles per tet streamed from RAM cost more than the ~60 flops of an adjugate inverse.
    ``s = e + beta * d(eps)/dt`` when ``damp`` (a literal, so each caller is specialised).
    """
    B = BLOCK
    r00 = G[(_R + 0) * B + j]; r01 = G[(_R + 1) * B + j]; r02 = G[(_R + 2) * B + j]
    r10 = G[(_R + 3) * B + j]; r11 = G[(_R + 4) * B + j]; r12 = G[(_R + 5) * B + j]
    r20 = G[(_R + 6) * B + j]; r21 = G[(_R + 7) * B + j]; r22 = G[(_R + 8) * B + j]
    c00 = r11 * r22 - r12 * r21; c01 = r02 * r21 - r01 * r22; c02 = r01 * r12 - r02 * r11
    c10 = r12 * r20 - r10 * r22; c11 = r00 * r22 - r02 * r20; c12 = r02 * r10 - r00 * r12
    c20 = r10 * r21 - r11 * r20; c21 = r01 * r20 - r00 * r21; c22 = r00 * r11 - r01 * r10
    det = r00 * c00 + r01 * c10 + r02 * c20
    inv = 1.0 / det
    vol = det / 6.0
    b00 = c00 * inv; b01 = c01 * inv; b02 = c02 * inv
    b10 = c10 * inv; b11 = c11 * inv; b12 = c12 * inv
    b20 = c20 * inv; b21 = c21 * inv; b22 = c22 * inv
    d00 = G[(_D + 0) * B + j]; d01 = G[(_D + 1) * B + j]; d02 = G[(_D + 2) * B + j]
    d10 = G[(_D + 3) * B + j]; d11 = G[(_D + 4) * B + j]; d12 = G[(_D + 5) * B + j]
    d20 = G[(_D + 6) * B + j]; d21 = G[(_D + 7) * B + j]; d22 = G[(_D + 8) * B + j]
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
    if damp:
        w00 = G[(_W + 0) * B + j]; w01 = G[(_W + 1) * B + j]; w02 = G[(_W + 2) * B + j]
        w10 = G[(_W + 3) * B + j]; w11 = G[(_W + 4) * B + j]; w12 = G[(_W + 5) * B + j]
        w20 = G[(_W + 6) * B + j]; w21 = G[(_W + 7) * B + j]; w22 = G[(_W + 8) * B + j]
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
    return (b00, b01, b02, b10, b11, b12, b20, b21, b22, vol,
            f00, f01, f02, f10, f11, f12, f20, f21, f22,
            e0, e1, e2, e3, e4, e5, s0, s1, s2, s3, s4, s5)


@njit(cache=True, fastmath=_FASTMATH, inline="always")
def _cmul(c00, c01, c02, c03, c04, c05, c10, c11, c12, c13, c14, c15,
          c20, c21, c22, c23, c24, c25, c30, c31, c32, c33, c34, c35,
          c40, c41, c42, c43, c44, c45, c50, c51, c52, c53, c54, c55, s0, s1, s2, s3, s4, s5):
    """S = C s in Voigt order (S00, S11, S22, S12, S02, S01)."""
    return (c00 * s0 + c01 * s1 + c02 * s2 + c03 * s3 + c04 * s4 + c05 * s5,
            c10 * s0 + c11 * s1 + c12 * s2 + c13 * s3 + c14 * s4 + c15 * s5,
            c20 * s0 + c21 * s1 + c22 * s2 + c23 * s3 + c24 * s4 + c25 * s5,
            c30 * s0 + c31 * s1 + c32 * s2 + c33 * s3 + c34 * s4 + c35 * s5,
            c40 * s0 + c41 * s1 + c42 * s2 + c43 * s3 + c44 * s4 + c45 * s5,
            c50 * s0 + c51 * s1 + c52 * s2 + c53 * s3 + c54 * s4 + c55 * s5)


@njit(cache=True, inline="always")
def _nan_inf(a):
    return a if a == a else np.inf


@njit(cache=True, inline="always")
def _max(a, b):
    return b if b > a else a


@njit(cache=True, fastmath=_FASTMATH, inline="always")
def _store(G, j, k, S):
    """Nodal forces of column j (from kinematics k and stress S) into the _F, _E, _M rows."""
    B = BLOCK
    b00, b01, b02, b10, b11, b12, b20, b21, b22 = k[0], k[1], k[2], k[3], k[4], k[5], k[6], k[7], k[8]
    vol = k[9]
    f00, f01, f02, f10, f11, f12, f20, f21, f22 = k[10], k[11], k[12], k[13], k[14], k[15], k[16], k[17], k[18]
    S00, S11, S22, S12, S02, S01 = S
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
    # H = -vol P Dm^-T : column k is the force on node k+1; node 0 takes minus their sum
    h10 = -vol * (p00 * b00 + p01 * b01 + p02 * b02)
    h11 = -vol * (p10 * b00 + p11 * b01 + p12 * b02)
    h12 = -vol * (p20 * b00 + p21 * b01 + p22 * b02)
    h20 = -vol * (p00 * b10 + p01 * b11 + p02 * b12)
    h21 = -vol * (p10 * b10 + p11 * b11 + p12 * b12)
    h22 = -vol * (p20 * b10 + p21 * b11 + p22 * b12)
    h30 = -vol * (p00 * b20 + p01 * b21 + p02 * b22)
    h31 = -vol * (p10 * b20 + p11 * b21 + p12 * b22)
    h32 = -vol * (p20 * b20 + p21 * b21 + p22 * b22)
    G[(_F + 0) * B + j] = -(h10 + h20 + h30)
    G[(_F + 1) * B + j] = -(h11 + h21 + h31)
    G[(_F + 2) * B + j] = -(h12 + h22 + h32)
    G[(_F + 3) * B + j] = h10
    G[(_F + 4) * B + j] = h11
    G[(_F + 5) * B + j] = h12
    G[(_F + 6) * B + j] = h20
    G[(_F + 7) * B + j] = h21
    G[(_F + 8) * B + j] = h22
    G[(_F + 9) * B + j] = h30
    G[(_F + 10) * B + j] = h31
    G[(_F + 11) * B + j] = h32
    # strains and their largest magnitude, NaN counted as inf (branch-free selects)
    e0, e1, e2, e3, e4, e5 = k[19], k[20], k[21], k[22], k[23], k[24]
    G[(_E + 0) * B + j] = e0
    G[(_E + 1) * B + j] = e1
    G[(_E + 2) * B + j] = e2
    G[(_E + 3) * B + j] = e3
    G[(_E + 4) * B + j] = e4
    G[(_E + 5) * B + j] = e5
    m = _nan_inf(abs(e0))
    m = _max(m, _nan_inf(abs(e1)))
    m = _max(m, _nan_inf(abs(e2)))
    m = _max(m, _nan_inf(abs(e3)))
    m = _max(m, _nan_inf(abs(e4)))
    m = _max(m, _nan_inf(abs(e5)))
    G[_M * B + j] = m


@njit(cache=True, fastmath=_FASTMATH)
def _block_uniform(G, nb, C, t, beta, damp):
    """Forces of the nb gathered tets of a block that all use material row t of C (M, 6, 6)."""
    c00 = C[t, 0, 0]; c01 = C[t, 0, 1]; c02 = C[t, 0, 2]; c03 = C[t, 0, 3]; c04 = C[t, 0, 4]; c05 = C[t, 0, 5]
    c10 = C[t, 1, 0]; c11 = C[t, 1, 1]; c12 = C[t, 1, 2]; c13 = C[t, 1, 3]; c14 = C[t, 1, 4]; c15 = C[t, 1, 5]
    c20 = C[t, 2, 0]; c21 = C[t, 2, 1]; c22 = C[t, 2, 2]; c23 = C[t, 2, 3]; c24 = C[t, 2, 4]; c25 = C[t, 2, 5]
    c30 = C[t, 3, 0]; c31 = C[t, 3, 1]; c32 = C[t, 3, 2]; c33 = C[t, 3, 3]; c34 = C[t, 3, 4]; c35 = C[t, 3, 5]
    c40 = C[t, 4, 0]; c41 = C[t, 4, 1]; c42 = C[t, 4, 2]; c43 = C[t, 4, 3]; c44 = C[t, 4, 4]; c45 = C[t, 4, 5]
    c50 = C[t, 5, 0]; c51 = C[t, 5, 1]; c52 = C[t, 5, 2]; c53 = C[t, 5, 3]; c54 = C[t, 5, 4]; c55 = C[t, 5, 5]
    if damp:
        for j in range(nb):
            k = _kinematics(G, j, beta, True)
            S = _cmul(c00, c01, c02, c03, c04, c05, c10, c11, c12, c13, c14, c15,
                      c20, c21, c22, c23, c24, c25, c30, c31, c32, c33, c34, c35,
                      c40, c41, c42, c43, c44, c45, c50, c51, c52, c53, c54, c55,
                      k[25], k[26], k[27], k[28], k[29], k[30])
            _store(G, j, k, S)
    else:
        for j in range(nb):
            k = _kinematics(G, j, beta, False)
            S = _cmul(c00, c01, c02, c03, c04, c05, c10, c11, c12, c13, c14, c15,
                      c20, c21, c22, c23, c24, c25, c30, c31, c32, c33, c34, c35,
                      c40, c41, c42, c43, c44, c45, c50, c51, c52, c53, c54, c55,
                      k[25], k[26], k[27], k[28], k[29], k[30])
            _store(G, j, k, S)


@njit(cache=True, fastmath=_FASTMATH, inline="always")
def _cmul_gathered(G, j, s0, s1, s2, s3, s4, s5):
    B = BLOCK
    return _cmul(G[(_C + 0) * B + j], G[(_C + 1) * B + j], G[(_C + 2) * B + j], G[(_C + 3) * B + j],
                 G[(_C + 4) * B + j], G[(_C + 5) * B + j], G[(_C + 6) * B + j], G[(_C + 7) * B + j],
                 G[(_C + 8) * B + j], G[(_C + 9) * B + j], G[(_C + 10) * B + j], G[(_C + 11) * B + j],
                 G[(_C + 12) * B + j], G[(_C + 13) * B + j], G[(_C + 14) * B + j], G[(_C + 15) * B + j],
                 G[(_C + 16) * B + j], G[(_C + 17) * B + j], G[(_C + 18) * B + j], G[(_C + 19) * B + j],
                 G[(_C + 20) * B + j], G[(_C + 21) * B + j], G[(_C + 22) * B + j], G[(_C + 23) * B + j],
                 G[(_C + 24) * B + j], G[(_C + 25) * B + j], G[(_C + 26) * B + j], G[(_C + 27) * B + j],
                 G[(_C + 28) * B + j], G[(_C + 29) * B + j], G[(_C + 30) * B + j], G[(_C + 31) * B + j],
                 G[(_C + 32) * B + j], G[(_C + 33) * B + j], G[(_C + 34) * B + j], G[(_C + 35) * B + j],
                 s0, s1, s2, s3, s4, s5)


@njit(cache=True, fastmath=_FASTMATH)
def _block_mixed(G, nb, beta, damp):
    """Forces of the nb gathered tets of a block whose C rows were gathered into the _C rows."""
    if damp:
        for j in range(nb):
            k = _kinematics(G, j, beta, True)
            S = _cmul_gathered(G, j, k[25], k[26], k[27], k[28], k[29], k[30])
            _store(G, j, k, S)
    else:
        for j in range(nb):
            k = _kinematics(G, j, beta, False)
            S = _cmul_gathered(G, j, k[25], k[26], k[27], k[28], k[29], k[30])
            _store(G, j, k, S)


@njit(cache=True)
def _chunk_forces(lo, hi, local_tets, tet_mat, x, v, X, C, beta, G, buf, vlo, vhi,
                  strain_out, write_strain):
    """Forces of front tets lo..hi-1 into buf (zeroed over vlo..vhi, the vertices they touch).

    Blocks of BLOCK tets: gather (vertex differences, and C rows when materials differ) into
    the scratch G (_ROWS * BLOCK,), a branch-free vectorised compute loop, then a scatter in tet
    order (so every vertex sums its contributions in the same order as a plain tet loop).
    Returns the largest strain component magnitude (NaN as inf); strains go to strain_out only
    when write_strain.
    """
    B = BLOCK
    for i in range(vlo, vhi + 1):
        buf[i, 0] = 0.0
        buf[i, 1] = 0.0
        buf[i, 2] = 0.0
    damp = beta > 0.0
    m = 0.0
    for start in range(lo, hi, B):
        nb = min(B, hi - start)
        t0 = tet_mat[start]
        uniform = True
        for j in range(nb):
            i = start + j
            i0 = local_tets[i, 0]; i1 = local_tets[i, 1]; i2 = local_tets[i, 2]; i3 = local_tets[i, 3]
            for d in range(3):
                G[(_R + 3 * d + 0) * B + j] = X[i1, d] - X[i0, d]
                G[(_R + 3 * d + 1) * B + j] = X[i2, d] - X[i0, d]
                G[(_R + 3 * d + 2) * B + j] = X[i3, d] - X[i0, d]
                G[(_D + 3 * d + 0) * B + j] = x[i1, d] - x[i0, d]
                G[(_D + 3 * d + 1) * B + j] = x[i2, d] - x[i0, d]
                G[(_D + 3 * d + 2) * B + j] = x[i3, d] - x[i0, d]
            if damp:
                for d in range(3):
                    G[(_W + 3 * d + 0) * B + j] = v[i1, d] - v[i0, d]
                    G[(_W + 3 * d + 1) * B + j] = v[i2, d] - v[i0, d]
                    G[(_W + 3 * d + 2) * B + j] = v[i3, d] - v[i0, d]
            if tet_mat[i] != t0:
                uniform = False
        if uniform:
            _block_uniform(G, nb, C, t0, beta, damp)
        else:
            for j in range(nb):
                t = tet_mat[start + j]
                for a in range(6):
                    for b in range(6):
                        G[(_C + 6 * a + b) * B + j] = C[t, a, b]
            _block_mixed(G, nb, beta, damp)
        for j in range(nb):
            i = start + j
            i0 = local_tets[i, 0]; i1 = local_tets[i, 1]; i2 = local_tets[i, 2]; i3 = local_tets[i, 3]
            for d in range(3):
                buf[i0, d] += G[(_F + d) * B + j]
                buf[i1, d] += G[(_F + 3 + d) * B + j]
                buf[i2, d] += G[(_F + 6 + d) * B + j]
                buf[i3, d] += G[(_F + 9 + d) * B + j]
            a = G[_M * B + j]
            m = a if a > m else m
        if write_strain:
            for j in range(nb):
                for q in range(6):
                    strain_out[start + j, q] = G[(_E + q) * B + j]
    return m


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
    last good substep (finite) and strain_out the strains of the substep that tripped it.
    """
    n_front = local_tets.shape[0]
    n_chunks = fbuf.shape[0]
    n = x.shape[0]
    chunk_max = np.zeros(n_chunks)
    # vertex range each chunk touches: only that part of its buffer is zeroed and reduced
    # (narrow when the compact vertices are numbered by first use along the front)
    vlo = np.zeros(n_chunks, dtype=np.int64)
    vhi = np.full(n_chunks, -1, dtype=np.int64)
    scratch = np.empty((n_chunks, _ROWS * BLOCK))
    for c in prange(n_chunks):
        lo = (n_front * c) // n_chunks
        hi = (n_front * (c + 1)) // n_chunks
        a = n
        b = -1
        for i in range(lo, hi):
            for k in range(4):
                q = local_tets[i, k]
                a = min(a, q)
                b = max(b, q)
        vlo[c] = a
        vhi[c] = b
    max_strain = 0.0
    for s in range(n_sub):
        last = s == n_sub - 1
        for c in prange(n_chunks):
            lo = (n_front * c) // n_chunks
            hi = (n_front * (c + 1)) // n_chunks
            chunk_max[c] = _chunk_forces(lo, hi, local_tets, tet_mat, x, v, X, C, beta, scratch[c],
                                         fbuf[c], vlo[c], vhi[c], strain_out, last)
        max_strain = chunk_max.max()
        if not (max_strain <= strain_limit):
            if not last:  # the same pass again, now keeping this substep's strains for the guard
                for c in prange(n_chunks):
                    lo = (n_front * c) // n_chunks
                    hi = (n_front * (c + 1)) // n_chunks
                    _chunk_forces(lo, hi, local_tets, tet_mat, x, v, X, C, beta, scratch[c],
                                  fbuf[c], vlo[c], vhi[c], strain_out, True)
            return s, max_strain
        for i in prange(n):
            for d in range(3):
                acc = f_ext[i, d]
                for c in range(n_chunks):
                    if vlo[c] <= i and i <= vhi[c]:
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
