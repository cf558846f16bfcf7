"""Numba kernels of the run-time simulator: strain, stress, nodal forces, integration.

All kernels work on *compact* arrays over the active vertices of the current front
(``n`` = number of active vertices). Elasticity matrices come from a material table
``C (M, 6, 6)`` indexed per front tet (tets with bitwise equal ``C`` share a row, so a
homogeneous body streams one matrix; an inhomogeneous one has a row per tet). A block whose
tets all use one row loads it once; a block of distinct isotropic rows (an inhomogeneous
body's leaves) streams Lame's two constants per tet; any other block streams the 21 entries of
each tet's symmetric C in float32 (:func:`pack_materials` makes these views once per model).
``advance`` steps at several rates: see its docstring. Nodal forces
are scattered into ``n_chunks`` private buffers, one per fixed contiguous chunk of front tets,
and reduced in chunk order: the sum order never depends on thread scheduling, so runs are
bitwise repeatable for the same inputs and the same chunk count (which is fixed, not the
thread count).

The force pass is compute bound (~400 flops per tet with damping), so each chunk works in
blocks of ``BLOCK`` tets: a gather of vertex differences into a small SoA scratch, a
branch-free compute loop over the block that LLVM vectorizes, and a scatter in tet order.
The compute loop runs in float32 (8 tets per AVX2 instruction: 6.4 ns a tet on one core of
the 2-core VM against 13.6 in float64), the state and the force sums stay float64. The
vertex state holds displacements (:func:`make_state`: one aligned cache line a vertex, no
rest position to gather) and each tet's Dm^-1 and volume are read in order from the layout's
``rest_shape``, not recomputed. The gather forms displacement differences in float64, so
Green's strain, taken from the displacement gradient, keeps float32's relative 1e-7 at any
strain; under a large rotation the gradient is O(1) and the strain holds an absolute ~1e-7
(a stress noise of 1e-7 of Young's modulus, 10 nm on a 10 cm body). The node-0 force of each
tet is formed in float64 from the other three, so a tet's four forces sum to zero and
momentum is kept to the float64 rounding of the sums. Only the vertex range a chunk touches
is zeroed and reduced (narrow because :func:`~tet_adaptive_ros.sim.front.build_layout`
numbers compact vertices by first use along the front), and strains are stored only for the
substep that is returned.

Strain is Green's ``E = 0.5 (F^T F - I)``, stress second Piola-Kirchhoff ``S = C eps`` with
the Voigt convention of :mod:`tet_adaptive_ros.material`; damping is Kelvin-Voigt,
``S += beta * C * d(eps)/dt``, which leaves rigid motion undamped.
"""

import numpy as np
from numba import njit, prange

from .atomics import fetch_add, load_acquire, spin_pause
from .loads import ground_contact

N_CHUNKS = 8  # fixed so results do not depend on the number of threads
BLOCK = 64    # tets per gather / compute / scatter block (its scratch rows stay in L1)
_LANES = 8    # float32 lanes of an AVX2 vector: a block's compute loop runs on a whole number of them
# below these sizes a substep's pass is one task, run by one thread (same chunks, same order, so
# the same bits). Chosen when each pass was a parallel region (an OpenMP fork/join costs ~1.6 us,
# a tet 30-70 ns on one core of these VMs): on the realtime box's front (296 fine tets firing alone
# at 3 of 4 substeps, 7.6k at the fourth) they ran 2-9 % faster than 512 / 1024 (old and new
# kernels alternating call by call in one process, two threads); 128 vertices instead of 256
# gained nothing
PARALLEL_MIN_TETS = 128
PARALLEL_MIN_VERTICES = 256


# fronts smaller than this step on one thread whatever the thread policy: the policy's probes
# cost frames on a busy core, and on a frame of a few ms its slices and probes eat what a second
# thread saves. Two threads step the node's body (750 tets) at 0.70 of one thread's cost per
# tet update, call by call; at a threshold of 512 the policy still kept it on one thread for
# 246 and 285 of 300 frames, with the same wall time as at 2048
THREADS_MIN_FRONT_TETS = 2048


def can_use_threads(n_front_tets, n_vertices):
    """Tell whether the thread policy may step a front of this size on more than one thread."""
    return n_front_tets >= THREADS_MIN_FRONT_TETS and (n_front_tets >= PARALLEL_MIN_TETS
                                                       or n_vertices >= PARALLEL_MIN_VERTICES)


# Rows of the per-chunk scratch, each BLOCK doubles with one column per tet of the block. One
# flat array with compile-time row offsets: LLVM then sees constant distances between all rows
# and vectorizes the compute loop without runtime alias checks.
_R = 0        # 10 rows: the layout's rest_shape rows (Dm^-1 row-major, then the rest volume), transposed
_D = 10       # 9 rows: displacement differences (Ds - Dm, formed in float64)
_W = 19       # 9 rows: velocity differences (d Ds / dt)
_C = 28       # 36 rows: the tet's C row-major (only filled for blocks of mixed materials)
_F = 64       # 12 rows: force on node k, component d at _F + 3 k + d (node 0's rows unused)
_E = 76       # 6 rows: Voigt strain
_M = 82       # 1 row: largest |strain component| of the tet, NaN counted as inf
_ROWS = 83

# Columns of the kernel's vertex state (n, STATE_COLS), rows 64-byte aligned (:func:`make_state`):
# the displacement u = x - X (so the gather reads Ds - Dm as u_k - u_0, no rest position), the
# velocity, and the rest height (ground contact). It persists across the calls of a frame, so
# that slicing a frame changes no bit; x = X + u is written out after every call.
STATE_COLS = 8
_SU = 0
_SV = 3
_SZ = 6

# FMA contraction only: results stay deterministic for a given build (no reassociation).
# The compute loops use error_model="numpy": the Python-style ZeroDivisionError check on
# 1/det is an early exit that blocks vectorization; a degenerate tet now gives inf/NaN
# strains, which the divergence guard reports.
_FM = {"contract"}

# the force pass computes in float32 (8 tets per AVX2 instruction instead of 4) from float64
# state: the gather forms displacement differences in float64, so the float32 displacement
# gradient H holds even a 1e-6 strain to a relative 1e-7, and Green's strain is taken as
# H + H^T + H^T H, not F^T F - I (which would cancel to an absolute 6e-8). Forces are summed,
# and vertices stepped, in float64.
_F32 = np.float32
_HALF = np.float32(0.5)
_ONE = np.float32(1.0)
_TWO = np.float32(2.0)
_INF32 = np.float32(np.inf)


@njit(nogil=True, cache=True, fastmath=_FM, error_model="numpy", inline="always")
def _dm_inv(G, j):
    """Dm^-1 (row-major 9) and rest volume of column j, copied from the layout's rest_shape.

    Loaded (40 B a tet, read in order) rather than recomputed from gathered rest positions: the
    gather then reads no rest position (the state holds displacements) and the compute loop
    skips an adjugate inverse.
    """
    B = BLOCK
    return (G[(_R + 0) * B + j], G[(_R + 1) * B + j], G[(_R + 2) * B + j],
            G[(_R + 3) * B + j], G[(_R + 4) * B + j], G[(_R + 5) * B + j],
            G[(_R + 6) * B + j], G[(_R + 7) * B + j], G[(_R + 8) * B + j], G[(_R + 9) * B + j])


@njit(nogil=True, cache=True, fastmath=_FM, error_model="numpy", inline="always")
def _times_dm_inv(G, j, row, b00, b01, b02, b10, b11, b12, b20, b21, b22):
    """(gathered 3x3 at rows row..row+8 of column j) @ Dm^-1, row-major 9."""
    B = BLOCK
    d00 = G[(row + 0) * B + j]; d01 = G[(row + 1) * B + j]; d02 = G[(row + 2) * B + j]
    d10 = G[(row + 3) * B + j]; d11 = G[(row + 4) * B + j]; d12 = G[(row + 5) * B + j]
    d20 = G[(row + 6) * B + j]; d21 = G[(row + 7) * B + j]; d22 = G[(row + 8) * B + j]
    return (d00 * b00 + d01 * b10 + d02 * b20,
            d00 * b01 + d01 * b11 + d02 * b21,
            d00 * b02 + d01 * b12 + d02 * b22,
            d10 * b00 + d11 * b10 + d12 * b20,
            d10 * b01 + d11 * b11 + d12 * b21,
            d10 * b02 + d11 * b12 + d12 * b22,
            d20 * b00 + d21 * b10 + d22 * b20,
            d20 * b01 + d21 * b11 + d22 * b21,
            d20 * b02 + d21 * b12 + d22 * b22)


@njit(nogil=True, cache=True, fastmath=_FM, error_model="numpy", inline="always")
def _green(h00, h01, h02, h10, h11, h12, h20, h21, h22):
    """Green strain 0.5 (H + H^T + H^T H) of the displacement gradient H = F - I, Voigt with engineering shear."""
    return (h00 + _HALF * (h00 * h00 + h10 * h10 + h20 * h20),
            h11 + _HALF * (h01 * h01 + h11 * h11 + h21 * h21),
            h22 + _HALF * (h02 * h02 + h12 * h12 + h22 * h22),
            h12 + h21 + (h01 * h02 + h11 * h12 + h21 * h22),
            h02 + h20 + (h00 * h02 + h10 * h12 + h20 * h22),
            h01 + h10 + (h00 * h01 + h10 * h11 + h20 * h21))


@njit(nogil=True, cache=True, fastmath=_FM, error_model="numpy", inline="always")
def _rate(f00, f01, f02, f10, f11, f12, f20, f21, f22, g00, g01, g02, g10, g11, g12, g20, g21, g22):
    """Green strain rate 0.5 (Fdot^T F + F^T Fdot), Voigt (Fdot = g)."""
    return (g00 * f00 + g10 * f10 + g20 * f20,
            g01 * f01 + g11 * f11 + g21 * f21,
            g02 * f02 + g12 * f12 + g22 * f22,
            g01 * f02 + g11 * f12 + g21 * f22 + f01 * g02 + f11 * g12 + f21 * g22,
            g00 * f02 + g10 * f12 + g20 * f22 + f00 * g02 + f10 * g12 + f20 * g22,
            g00 * f01 + g10 * f11 + g20 * f21 + f00 * g01 + f10 * g11 + f20 * g21)


@njit(nogil=True, cache=True, fastmath=_FM, error_model="numpy", inline="always")
def _strain(G, j, damp, beta):
    """F (9), Voigt strain e (6) and the strain that is stressed, s = e + beta d(eps)/dt (6), float32.

    ``damp`` is a literal at every call site, so each loop is specialised without a branch;
    ``beta`` is float32.
    """
    b00, b01, b02, b10, b11, b12, b20, b21, b22, vol = _dm_inv(G, j)
    h00, h01, h02, h10, h11, h12, h20, h21, h22 = _times_dm_inv(G, j, _D, b00, b01, b02, b10, b11, b12, b20, b21, b22)
    e0, e1, e2, e3, e4, e5 = _green(h00, h01, h02, h10, h11, h12, h20, h21, h22)
    f00 = _ONE + h00; f01 = h01; f02 = h02
    f10 = h10; f11 = _ONE + h11; f12 = h12
    f20 = h20; f21 = h21; f22 = _ONE + h22
    s0 = e0; s1 = e1; s2 = e2; s3 = e3; s4 = e4; s5 = e5
    if damp:
        g00, g01, g02, g10, g11, g12, g20, g21, g22 = _times_dm_inv(G, j, _W, b00, b01, b02, b10, b11, b12,
                                                                    b20, b21, b22)
        r0, r1, r2, r3, r4, r5 = _rate(f00, f01, f02, f10, f11, f12, f20, f21, f22,
                                       g00, g01, g02, g10, g11, g12, g20, g21, g22)
        s0 += beta * r0; s1 += beta * r1; s2 += beta * r2
        s3 += beta * r3; s4 += beta * r4; s5 += beta * r5
    return ((b00, b01, b02, b10, b11, b12, b20, b21, b22), vol,
            (f00, f01, f02, f10, f11, f12, f20, f21, f22), (e0, e1, e2, e3, e4, e5), (s0, s1, s2, s3, s4, s5))


@njit(nogil=True, cache=True, fastmath=_FM, error_model="numpy", inline="always")
def _dot6(c0, c1, c2, c3, c4, c5, s):
    """One Voigt row of S = C s."""
    return c0 * s[0] + c1 * s[1] + c2 * s[2] + c3 * s[3] + c4 * s[4] + c5 * s[5]


@njit(nogil=True, cache=True, fastmath=_FM, error_model="numpy", inline="always")
def _dot6_gathered(G, j, a, s):
    """Row a of S = C s with the tet's C gathered into the _C rows."""
    B = BLOCK
    o = (_C + 6 * a) * B + j
    return (G[o] * s[0] + G[o + B] * s[1] + G[o + 2 * B] * s[2] + G[o + 3 * B] * s[3]
            + G[o + 4 * B] * s[4] + G[o + 5 * B] * s[5])


@njit(nogil=True, cache=True, inline="always")
def _pk(a, b):
    """Index of C[a, b] in the packed upper triangle (row by row) of a symmetric 6x6."""
    lo = a if a < b else b
    hi = b if a < b else a
    return 6 * lo - (lo * (lo - 1)) // 2 + hi - lo


@njit(nogil=True, cache=True, fastmath=_FM, error_model="numpy", inline="always")
def _dot6_packed(G, j, a, s):
    """Row a of S = C s with the tet's packed upper triangle gathered into the first 21 _C rows.

    ``a`` is a literal at every call site, so the indices fold to constants.
    """
    B = BLOCK
    o = _C * B + j
    return (G[o + _pk(a, 0) * B] * s[0] + G[o + _pk(a, 1) * B] * s[1] + G[o + _pk(a, 2) * B] * s[2]
            + G[o + _pk(a, 3) * B] * s[3] + G[o + _pk(a, 4) * B] * s[4] + G[o + _pk(a, 5) * B] * s[5])


@njit(nogil=True, cache=True, fastmath=_FM, error_model="numpy", inline="always")
def _store(G, j, b, vol, f, e, S00, S11, S22, S12, S02, S01):
    """Nodal forces f = -V P Dm^-T (P = F S) and strain e of column j into the _F, _E, _M rows."""
    B = BLOCK
    b00, b01, b02, b10, b11, b12, b20, b21, b22 = b
    f00, f01, f02, f10, f11, f12, f20, f21, f22 = f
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
    # H = -vol P Dm^-T : column k is the force on node k+1; node 0 takes minus their sum, which
    # the scatter forms in float64 so that the four forces still sum to zero (momentum)
    h10 = -vol * (p00 * b00 + p01 * b01 + p02 * b02)
    h11 = -vol * (p10 * b00 + p11 * b01 + p12 * b02)
    h12 = -vol * (p20 * b00 + p21 * b01 + p22 * b02)
    h20 = -vol * (p00 * b10 + p01 * b11 + p02 * b12)
    h21 = -vol * (p10 * b10 + p11 * b11 + p12 * b12)
    h22 = -vol * (p20 * b10 + p21 * b11 + p22 * b12)
    h30 = -vol * (p00 * b20 + p01 * b21 + p02 * b22)
    h31 = -vol * (p10 * b20 + p11 * b21 + p12 * b22)
    h32 = -vol * (p20 * b20 + p21 * b21 + p22 * b22)
    G[(_F + 3) * B + j] = h10
    G[(_F + 4) * B + j] = h11
    G[(_F + 5) * B + j] = h12
    G[(_F + 6) * B + j] = h20
    G[(_F + 7) * B + j] = h21
    G[(_F + 8) * B + j] = h22
    G[(_F + 9) * B + j] = h30
    G[(_F + 10) * B + j] = h31
    G[(_F + 11) * B + j] = h32
    e0, e1, e2, e3, e4, e5 = e
    G[(_E + 0) * B + j] = e0
    G[(_E + 1) * B + j] = e1
    G[(_E + 2) * B + j] = e2
    G[(_E + 3) * B + j] = e3
    G[(_E + 4) * B + j] = e4
    G[(_E + 5) * B + j] = e5
    G[_M * B + j] = _abs_max6(e0, e1, e2, e3, e4, e5)


@njit(nogil=True, cache=True, inline="always")
def _nan_inf(a):
    return a if a == a else np.inf


@njit(nogil=True, cache=True, inline="always")
def _nan_inf32(a):
    return a if a == a else _INF32


@njit(nogil=True, cache=True, inline="always")
def _max(a, b):
    return b if b > a else a


@njit(nogil=True, cache=True, inline="always")
def _abs_max6(e0, e1, e2, e3, e4, e5):
    """Largest magnitude of six strain components, NaN counted as inf (selects: a vectorized loop stays branch-free)."""
    m = _nan_inf32(abs(e0))
    m = _max(m, _nan_inf32(abs(e1)))
    m = _max(m, _nan_inf32(abs(e2)))
    m = _max(m, _nan_inf32(abs(e3)))
    m = _max(m, _nan_inf32(abs(e4)))
    return _max(m, _nan_inf32(abs(e5)))


@njit(nogil=True, cache=True, fastmath=_FM, error_model="numpy")
def _block_uniform(G, nb, C, t, beta, damp, w):
    """Compute the forces (times the impulse weight w) of the nb gathered tets of a block.

    They all use material row t of C (M, 6, 6) [Pa]; the block computes in float32.
    """
    beta32 = _F32(beta)
    w32 = _F32(w)
    c00 = _F32(C[t, 0, 0]); c01 = _F32(C[t, 0, 1]); c02 = _F32(C[t, 0, 2])
    c03 = _F32(C[t, 0, 3]); c04 = _F32(C[t, 0, 4]); c05 = _F32(C[t, 0, 5])
    c10 = _F32(C[t, 1, 0]); c11 = _F32(C[t, 1, 1]); c12 = _F32(C[t, 1, 2])
    c13 = _F32(C[t, 1, 3]); c14 = _F32(C[t, 1, 4]); c15 = _F32(C[t, 1, 5])
    c20 = _F32(C[t, 2, 0]); c21 = _F32(C[t, 2, 1]); c22 = _F32(C[t, 2, 2])
    c23 = _F32(C[t, 2, 3]); c24 = _F32(C[t, 2, 4]); c25 = _F32(C[t, 2, 5])
    c30 = _F32(C[t, 3, 0]); c31 = _F32(C[t, 3, 1]); c32 = _F32(C[t, 3, 2])
    c33 = _F32(C[t, 3, 3]); c34 = _F32(C[t, 3, 4]); c35 = _F32(C[t, 3, 5])
    c40 = _F32(C[t, 4, 0]); c41 = _F32(C[t, 4, 1]); c42 = _F32(C[t, 4, 2])
    c43 = _F32(C[t, 4, 3]); c44 = _F32(C[t, 4, 4]); c45 = _F32(C[t, 4, 5])
    c50 = _F32(C[t, 5, 0]); c51 = _F32(C[t, 5, 1]); c52 = _F32(C[t, 5, 2])
    c53 = _F32(C[t, 5, 3]); c54 = _F32(C[t, 5, 4]); c55 = _F32(C[t, 5, 5])
    # isotropic and cubic C: no normal-shear coupling, diagonal shear block. The zero terms
    # are skipped (12 of 36 products); adding an exact zero changes no finite nonzero sum.
    ortho = True
    for a in range(6):
        for b in range(6):
            if (a < 3) != (b < 3) or (a >= 3 and b >= 3 and a != b):
                if C[t, a, b] != 0.0:
                    ortho = False
    if ortho and damp:
        for j in range(nb):
            b, vol, f, e, s = _strain(G, j, True, beta32)
            _store(G, j, b, vol * w32, f, e, c00 * s[0] + c01 * s[1] + c02 * s[2],
                   c10 * s[0] + c11 * s[1] + c12 * s[2], c20 * s[0] + c21 * s[1] + c22 * s[2],
                   c33 * s[3], c44 * s[4], c55 * s[5])
    elif ortho:
        for j in range(nb):
            b, vol, f, e, s = _strain(G, j, False, beta32)
            _store(G, j, b, vol * w32, f, e, c00 * s[0] + c01 * s[1] + c02 * s[2],
                   c10 * s[0] + c11 * s[1] + c12 * s[2], c20 * s[0] + c21 * s[1] + c22 * s[2],
                   c33 * s[3], c44 * s[4], c55 * s[5])
    elif damp:
        for j in range(nb):
            b, vol, f, e, s = _strain(G, j, True, beta32)
            _store(G, j, b, vol * w32, f, e,
                   _dot6(c00, c01, c02, c03, c04, c05, s), _dot6(c10, c11, c12, c13, c14, c15, s),
                   _dot6(c20, c21, c22, c23, c24, c25, s), _dot6(c30, c31, c32, c33, c34, c35, s),
                   _dot6(c40, c41, c42, c43, c44, c45, s), _dot6(c50, c51, c52, c53, c54, c55, s))
    else:
        for j in range(nb):
            b, vol, f, e, s = _strain(G, j, False, beta32)
            _store(G, j, b, vol * w32, f, e,
                   _dot6(c00, c01, c02, c03, c04, c05, s), _dot6(c10, c11, c12, c13, c14, c15, s),
                   _dot6(c20, c21, c22, c23, c24, c25, s), _dot6(c30, c31, c32, c33, c34, c35, s),
                   _dot6(c40, c41, c42, c43, c44, c45, s), _dot6(c50, c51, c52, c53, c54, c55, s))


@njit(nogil=True, cache=True, fastmath=_FM, error_model="numpy")
def _block_mixed(G, nb, beta, damp, w):
    """Compute the forces (times w) of the nb gathered tets of a block whose C rows were gathered into the _C rows."""
    beta32 = _F32(beta)
    w32 = _F32(w)
    if damp:
        for j in range(nb):
            b, vol, f, e, s = _strain(G, j, True, beta32)
            _store(G, j, b, vol * w32, f, e, _dot6_gathered(G, j, 0, s), _dot6_gathered(G, j, 1, s),
                   _dot6_gathered(G, j, 2, s), _dot6_gathered(G, j, 3, s),
                   _dot6_gathered(G, j, 4, s), _dot6_gathered(G, j, 5, s))
    else:
        for j in range(nb):
            b, vol, f, e, s = _strain(G, j, False, beta32)
            _store(G, j, b, vol * w32, f, e, _dot6_gathered(G, j, 0, s), _dot6_gathered(G, j, 1, s),
                   _dot6_gathered(G, j, 2, s), _dot6_gathered(G, j, 3, s),
                   _dot6_gathered(G, j, 4, s), _dot6_gathered(G, j, 5, s))


@njit(nogil=True, cache=True, fastmath=_FM, error_model="numpy")
def _block_packed(G, nb, beta, damp, w):
    """Compute the forces (times w) of the nb gathered tets of a block whose packed C were gathered."""
    beta32 = _F32(beta)
    w32 = _F32(w)
    if damp:
        for j in range(nb):
            b, vol, f, e, s = _strain(G, j, True, beta32)
            _store(G, j, b, vol * w32, f, e, _dot6_packed(G, j, 0, s), _dot6_packed(G, j, 1, s),
                   _dot6_packed(G, j, 2, s), _dot6_packed(G, j, 3, s),
                   _dot6_packed(G, j, 4, s), _dot6_packed(G, j, 5, s))
    else:
        for j in range(nb):
            b, vol, f, e, s = _strain(G, j, False, beta32)
            _store(G, j, b, vol * w32, f, e, _dot6_packed(G, j, 0, s), _dot6_packed(G, j, 1, s),
                   _dot6_packed(G, j, 2, s), _dot6_packed(G, j, 3, s),
                   _dot6_packed(G, j, 4, s), _dot6_packed(G, j, 5, s))


@njit(nogil=True, cache=True, fastmath=_FM, error_model="numpy")
def _block_iso(G, nb, beta, damp, w):
    """Compute the forces (times w) of the nb gathered tets of a block of isotropic materials.

    (lambda, mu) are gathered into the first two _C rows: S = lambda tr(s) I + 2 mu s
    (engineering shear: mu gamma).
    """
    beta32 = _F32(beta)
    w32 = _F32(w)
    if damp:
        for j in range(nb):
            b, vol, f, e, s = _strain(G, j, True, beta32)
            _store_iso(G, j, b, vol * w32, f, e, s)
    else:
        for j in range(nb):
            b, vol, f, e, s = _strain(G, j, False, beta32)
            _store_iso(G, j, b, vol * w32, f, e, s)


@njit(nogil=True, cache=True, fastmath=_FM, error_model="numpy", inline="always")
def _store_iso(G, j, b, vol, f, e, s):
    """_store with the isotropic stress of column j's gathered (lambda, mu)."""
    B = BLOCK
    lam = G[_C * B + j]
    mu = G[(_C + 1) * B + j]
    tr = lam * (s[0] + s[1] + s[2])
    m2 = _TWO * mu
    _store(G, j, b, vol, f, e, tr + m2 * s[0], tr + m2 * s[1], tr + m2 * s[2], mu * s[3], mu * s[4], mu * s[5])


@njit(nogil=True, cache=True, inline="always")
def _gather(G, start, nb, local_tets, tet_mat, t0, state, rest_shape, damp):
    """Rest data and vertex differences of tets start..start+nb-1 into the _R, _D (and _W) rows of G (float32).

    _R: the tets' rest_shape rows (nF, 10), transposed. Row 3 d + k of the other groups is component d
    of edge k (vertex k+1 minus vertex 0): displacement differences (_D: u_k - u_0 of the
    state's float64 displacements, so that small strains keep their digits), velocity
    differences (_W, only when ``damp``, a literal). Returns whether all these tets use
    material row t0.
    """
    B = BLOCK
    for j in range(nb):  # one sequential stream of 40 B a tet (10 row streams of (10, nF) cost ~3 ns a tet more)
        for k in range(10):
            G[(_R + k) * B + j] = rest_shape[start + j, k]
    uniform = True
    for j in range(nb):
        i = start + j
        # ids are valid compact ids; unsigned indexing skips the negative-index wraparound
        i0 = np.uint32(local_tets[i, 0]); i1 = np.uint32(local_tets[i, 1])
        i2 = np.uint32(local_tets[i, 2]); i3 = np.uint32(local_tets[i, 3])
        for d in range(3):
            a = state[i0, _SU + d]
            G[(_D + 3 * d) * B + j] = state[i1, _SU + d] - a
            G[(_D + 3 * d + 1) * B + j] = state[i2, _SU + d] - a
            G[(_D + 3 * d + 2) * B + j] = state[i3, _SU + d] - a
            if damp:
                a = state[i0, _SV + d]
                G[(_W + 3 * d) * B + j] = state[i1, _SV + d] - a
                G[(_W + 3 * d + 1) * B + j] = state[i2, _SV + d] - a
                G[(_W + 3 * d + 2) * B + j] = state[i3, _SV + d] - a
        if tet_mat[i] != t0:
            uniform = False
    return uniform


@njit(nogil=True, cache=True)
def _chunk_forces(lo, hi, rate_offsets, local_tets, rest_shape, tet_mat, state, C, Cp, Ciso, iso, beta, G, buf,
                  strain_out, wlo, whi):
    """Add the forces of front tets lo..hi-1 into buf (n, 3), which the caller keeps zeroed.

    Tets of rate class r (positions rate_offsets[r]..rate_offsets[r+1]-1) step 2^r fine
    substeps at once: their forces are weighted by 2^r (the impulse of that longer step).
    state (n, STATE_COLS) is the vertex state of :func:`make_state` (one cache line a vertex),
    rest_shape (nF, 10) the layout's Dm^-1 and volumes. Blocks of BLOCK tets, never straddling a class
    boundary: a gather of vertex differences (and of the materials when they differ: Lame's
    (lambda, mu) from Ciso (M, 2) when all are isotropic (iso (M,) bool), else the C rows from
    Cp (M, 21), the packed upper triangles, when it has rows, else from C) into the scratch G
    (_ROWS * BLOCK,), a branch-free vectorised compute loop, then a scatter in tet order (so
    every vertex sums its contributions in the same order as a plain tet loop). Returns the
    largest strain component magnitude (NaN as inf); strains of the blocks inside wlo..whi-1
    go to strain_out.
    """
    B = BLOCK
    damp = beta > 0.0
    m = 0.0
    for r in range(rate_offsets.shape[0] - 1):
        seg_lo = max(lo, rate_offsets[r])
        seg_hi = min(hi, rate_offsets[r + 1])
        w = float(1 << r)
        for start in range(seg_lo, seg_hi, B):
            nb = min(B, seg_hi - start)
            # the compute loop runs on whole 8-lane vectors: its scalar remainder costs 4-5x a lane per
            # tet (the fine class of a front, a few tets per chunk, was all remainder). The lanes past
            # nb hold finite data of earlier blocks (advance zeroes the scratch) and are never read.
            nv = min(B, (nb + _LANES - 1) // _LANES * _LANES)
            t0 = tet_mat[start]
            if damp:  # velocities only feed the damping
                uniform = _gather(G, start, nb, local_tets, tet_mat, t0, state, rest_shape, True)
            else:
                uniform = _gather(G, start, nb, local_tets, tet_mat, t0, state, rest_shape, False)
            all_iso = not uniform
            if all_iso:  # gather Lame's constants; stop at the first anisotropic tet
                for j in range(nb):
                    t = tet_mat[start + j]
                    if not iso[t]:
                        all_iso = False
                        break
                    G[_C * B + j] = Ciso[t, 0]
                    G[(_C + 1) * B + j] = Ciso[t, 1]
            if uniform:
                _block_uniform(G, nv, C, t0, beta, damp, w)
            elif all_iso:
                _block_iso(G, nv, beta, damp, w)
            elif Cp.shape[0] > 0:
                for j in range(nb):  # 21 float32 per tet from memory: 84 B instead of 168
                    t = tet_mat[start + j]
                    for k in range(21):
                        G[(_C + k) * B + j] = Cp[t, k]
                _block_packed(G, nv, beta, damp, w)
            else:
                for j in range(nb):
                    t = tet_mat[start + j]
                    for a in range(6):
                        for b in range(6):
                            G[(_C + 6 * a + b) * B + j] = C[t, a, b]
                _block_mixed(G, nv, beta, damp, w)
            for j in range(nb):
                i = start + j
                i0 = np.uint32(local_tets[i, 0]); i1 = np.uint32(local_tets[i, 1])
                i2 = np.uint32(local_tets[i, 2]); i3 = np.uint32(local_tets[i, 3])
                for d in range(3):
                    g1 = np.float64(G[(_F + 3 + d) * B + j])
                    g2 = np.float64(G[(_F + 6 + d) * B + j])
                    g3 = np.float64(G[(_F + 9 + d) * B + j])
                    buf[i0, d] -= g1 + g2 + g3
                    buf[i1, d] += g1
                    buf[i2, d] += g2
                    buf[i3, d] += g3
                a = G[_M * B + j]
                m = a if a > m else m
            if start >= wlo and start + nb <= whi:
                for j in range(nb):
                    for q in range(6):
                        strain_out[start + j, q] = G[(_E + q) * B + j]
    return m


@njit(nogil=True, parallel=True, cache=True)
def pack_materials(C):
    """Compute the kernel's views of a material table C (M, 6, 6) [Pa], once per model.

    Returns ``(Cp, Ciso, iso)``: Cp (M, 21) float32 the upper triangles row by row, or (0, 21)
    when some C is not exactly symmetric (blocks of mixed materials then stream the full float64
    rows). float32 halves what a block of distinct anisotropic rows (estimated coarse tets)
    streams; it holds each entry to a relative 6e-8, far below the estimation's own error, and
    the stress is still summed in float64;
    Ciso (M, 2) Lame's (lambda, mu) and iso (M,) bool, true where C is isotropic to a relative
    1e-12 (what every stiffness function gives a leaf). Blocks of mixed isotropic materials
    stream 2 doubles per tet instead of 21 (an inhomogeneous body has a row per leaf).
    """
    M = C.shape[0]
    P = np.empty((M, 21), dtype=np.float32)
    Ciso = np.zeros((M, 2))
    iso = np.zeros(M, dtype=np.bool_)
    ok = np.ones(M, dtype=np.bool_)
    for t in prange(M):
        k = 0
        for a in range(6):
            for b in range(a, 6):
                P[t, k] = np.float32(C[t, a, b])
                if C[t, b, a] != C[t, a, b]:
                    ok[t] = False
                k += 1
        lam = (C[t, 0, 1] + C[t, 0, 2] + C[t, 1, 2]) / 3.0
        mu = (C[t, 3, 3] + C[t, 4, 4] + C[t, 5, 5]) / 3.0
        tol = 1e-12 * abs(C[t, 0, 0])
        good = mu > 0.0
        for a in range(6):
            for b in range(6):
                if a < 3 and b < 3:
                    want = lam + 2.0 * mu if a == b else lam
                elif a == b:
                    want = mu
                else:
                    want = 0.0
                if abs(C[t, a, b] - want) > tol:
                    good = False
        iso[t] = good
        Ciso[t, 0] = lam
        Ciso[t, 1] = mu
    if not ok.all():
        return np.empty((0, 21), dtype=np.float32), Ciso, iso
    return P, Ciso, iso


@njit(nogil=True, cache=True)
def _step_vertices(lo, hi, dt, fbuf, f_ext, vlo, vhi, f, vert_rate, state, inv_mass, free, gravity,
                   mass_damping, ground_z, friction, use_ground, reduce, integrate):
    """Reduce the forces of compact vertices lo..hi-1 (``reduce``) and/or step them (``integrate``).

    Reduce: f[i] = w f_ext[i] + the chunk buffers in chunk order, w = 2^vert_rate[i] (forces
    weighted to impulse / dt); the entries read are zeroed for the next substep (while in
    cache, not in a separate sweep). Integrate: a symplectic Euler step of w dt seconds of
    the free vertices (the state's displacements and velocities) with ground contact;
    f holds impulse / dt, so the kick is dt f / m.

    One call per vertex range, its loop written out: an inlined per-vertex helper taking
    arrays keeps a reference-count increment and decrement per array and call in the loop
    when its body branches (numba's pruning misses them), ~25 ns a vertex.
    """
    for i in range(lo, hi):
        w = float(1 << vert_rate[i])
        if reduce:
            a0 = w * f_ext[i, 0]; a1 = w * f_ext[i, 1]; a2 = w * f_ext[i, 2]
            for c in range(fbuf.shape[0]):
                if vlo[c] <= i and i <= vhi[c]:  # chunks not touching i hold no force on it
                    a0 += fbuf[c, i, 0]; a1 += fbuf[c, i, 1]; a2 += fbuf[c, i, 2]
                    fbuf[c, i, 0] = 0.0; fbuf[c, i, 1] = 0.0; fbuf[c, i, 2] = 0.0
            f[i, 0] = a0; f[i, 1] = a1; f[i, 2] = a2
        if not (integrate and free[i]):
            continue
        im = inv_mass[i]
        h = w * dt
        for d in range(3):
            state[i, _SV + d] += dt * (f[i, d] * im) + h * (gravity[d] - mass_damping * state[i, _SV + d])
        if use_ground:  # the vertex's height from its rest z and displacement (the state holds both)
            state[i, _SV], state[i, _SV + 1], state[i, _SV + 2] = ground_contact(
                state[i, _SZ] + state[i, _SU + 2], state[i, _SV], state[i, _SV + 1], state[i, _SV + 2], h, ground_z,
                friction)
        for d in range(3):
            state[i, _SU + d] += h * state[i, _SV + d]


def make_state(X, x, v):
    """Return a new explicit-kernel vertex state (n, STATE_COLS) of X, x [m] and v [m/s] (n, 3).

    X rest positions, x positions, v velocities.

    Columns: displacement ``x - X``, velocity, rest height ``X_z``, zero. Rows are 64-byte
    aligned (a view into a slightly larger buffer), so a gathered vertex is one cache line.
    :func:`advance` steps it in place and writes x, v from it after every call; a caller packs
    it (:func:`pack_state`) once per frame, or whenever x or v change outside the kernel, and
    passes the same array to every call of the frame.
    """
    n = len(X)
    raw = np.empty(n * STATE_COLS + 8)
    off = (-raw.ctypes.data % 64) // 8
    state = raw[off:off + n * STATE_COLS].reshape(n, STATE_COLS)
    pack_state(X, x, v, state)
    return state


@njit(nogil=True, cache=True)
def pack_state(X, x, v, state):
    """Fill a :func:`make_state` array (n, STATE_COLS) from X, x, v (n, 3) in place.

    Reusing one array per front: a fresh 1 MB one costs ~0.5 ms of page faults per frame.
    """
    for i in range(X.shape[0]):
        for d in range(3):
            state[i, _SU + d] = x[i, d] - X[i, d]
            state[i, _SV + d] = v[i, d]
        state[i, _SZ] = X[i, 2]
        state[i, _SZ + 1] = 0.0


@njit(nogil=True, cache=True)
def chunk_vertex_ranges(rate_offsets, local_tets, n, n_chunks):
    """Return ``(vlo, vhi)`` (R + 1, n_chunks) int64: the compact vertex range each chunk's tets touch.

    Row d is for the substeps at which classes 0..d fire (tets 0..rate_offsets[d+1]-1, split
    in ``n_chunks`` chunks as :func:`advance` splits them); an empty chunk has vlo n, vhi -1.
    They depend only on the layout, so the caller computes them once per front.
    """
    R = rate_offsets.shape[0] - 2
    vlo = np.empty((R + 1, n_chunks), dtype=np.int64)
    vhi = np.empty((R + 1, n_chunks), dtype=np.int64)
    for dd in range(R + 1):
        for c in range(n_chunks):
            lo, hi = _chunk_bounds(rate_offsets[dd + 1], c, n_chunks)
            a = n
            b = -1
            for i in range(lo, hi):
                for k in range(4):
                    q = local_tets[i, k]
                    a = min(a, q)
                    b = max(b, q)
            vlo[dd, c] = a
            vhi[dd, c] = b
    return vlo, vhi


@njit(nogil=True, parallel=True, cache=True, inline="always")
def _unpack(state, X, x, v, threads):
    """Write x = X + u and v from the state array."""
    if threads > 1:
        for i in prange(x.shape[0]):
            for d in range(3):
                x[i, d] = X[i, d] + state[i, _SU + d]
                v[i, d] = state[i, _SV + d]
    else:
        for i in range(x.shape[0]):
            for d in range(3):
                x[i, d] = X[i, d] + state[i, _SU + d]
                v[i, d] = state[i, _SV + d]


@njit(nogil=True, cache=True)
def _largest(a):
    """Return the largest entry of a small 1-d array, NaN counted as the largest (inf).

    A plain loop: in a parallel=True function ``a.max()`` becomes a parallel reduction, a
    fork/join per call (two per substep, which is what stalled small fronts on two threads).
    """
    m = -np.inf
    for k in range(a.shape[0]):
        v = a[k]
        if v != v:
            return np.inf
        m = v if v > m else m
    return m


@njit(nogil=True, cache=True, inline="always")
def _due_depth(s, R):
    """Highest rate class that starts a step at fine substep s: classes 0..depth fire."""
    if s == 0:
        return R
    d = 0
    while d < R and (s >> (d + 1)) << (d + 1) == s:
        d += 1
    return d


@njit(nogil=True, cache=True, inline="always")
def _chunk_bounds(count, c, n_chunks):
    return (count * c) // n_chunks, (count * (c + 1)) // n_chunks


# kinds of a substep's passes (the phases of advance's schedule), numbered in the order they run
_FORCES = 0      # elastic forces of the firing tets into the chunk buffers
_STEP = 1        # reduce the buffers (and step the vertices when no vertex hangs)
_HANG_FORCES = 2  # hanging vertices' forces to their edge ends, finest first
_INTEGRATE = 3   # step the vertices
_HANG_PLACE = 4  # hanging vertices to their edge midpoints
# entries of advance's control array, a cache line apart (two threads write them)
_CLAIMED = 0     # tasks handed out
_DONE = 8        # tasks finished
_ABORT = 16      # nonzero once a pass tripped the divergence guard
_CTL = 24


@njit(nogil=True, cache=True)
def _schedule(n_sub, rate_offsets, vert_offsets, n_hang, n_chunks, threads, min_tets, min_vertices):
    """Return the passes of ``n_sub`` substeps in order: (kind (P,), substep (P,), first task (P + 1,)).

    A pass splits into ``n_chunks`` tasks when it is worth a second thread (the firing tets or
    elements reach ``min_tets``, the stepping vertices ``min_vertices``) and runs as one task
    otherwise; task k of a pass has id ``first[p] + k``. Without hanging vertices a substep
    is two passes (forces; reduce and step), with them five (forces; reduce; the hanging
    vertices' forces; step; place the hanging vertices).
    """
    R = rate_offsets.shape[0] - 2
    per_sub = 2 if n_hang == 0 else 5
    kind = np.empty(per_sub * n_sub, dtype=np.int8)
    sub = np.empty(per_sub * n_sub, dtype=np.int32)
    first = np.empty(per_sub * n_sub + 1, dtype=np.int64)
    p = 0
    t = 0
    for s in range(n_sub):
        depth = _due_depth(s, R)
        split_f = threads > 1 and rate_offsets[depth + 1] >= min_tets
        split_v = threads > 1 and vert_offsets[depth + 1] >= min_vertices
        for q in range(per_sub):  # without hanging vertices only _FORCES and _STEP
            kind[p] = q
            sub[p] = s
            first[p] = t
            split = split_f if q == _FORCES else (split_v if q == _STEP or q == _INTEGRATE else False)
            t += n_chunks if split else 1
            p += 1
    first[p] = t
    return kind, sub, first


@njit(nogil=True, cache=True)
def _zeroed_scratch(n_chunks, size):
    """Return a zeroed float32 scratch (n_chunks, size), filled by a serial loop.

    In a parallel=True function np.zeros is a parallel loop, a fork/join of its own; the
    schedules' callers allocate their per-chunk scratch here instead.
    """
    out = np.empty((n_chunks, size), dtype=np.float32)
    for c in range(n_chunks):
        for k in range(size):
            out[c, k] = 0.0
    return out


@njit(nogil=True, cache=True)
def _start_schedule(n_sub, rate_offsets, vert_offsets, n_hang, n_chunks, threads, min_tets, min_vertices):
    """Return :func:`_schedule`'s passes and their zeroed counters: ``(kind, sub, first, claims, ctl)``.

    ``claims`` (tasks,) one counter a task, ``ctl`` (_CTL,) the done count and the abort flag
    (serial fills, as in :func:`_zeroed_scratch`).
    """
    kind, sub, first = _schedule(n_sub, rate_offsets, vert_offsets, n_hang, n_chunks, threads, min_tets,
                                 min_vertices)
    claims = np.empty(first[-1], dtype=np.int64)
    for k in range(claims.shape[0]):
        claims[k] = 0
    ctl = np.empty(_CTL, dtype=np.int64)
    for k in range(_CTL):
        ctl[k] = 0
    return kind, sub, first, claims, ctl


@njit(nogil=True, cache=True, inline="always")
def _await_pass(ctl, start):
    """Spin until the tasks before id ``start`` are done; return False once a thread has aborted the call."""
    while load_acquire(ctl, _DONE) < start:
        if load_acquire(ctl, _ABORT) != 0:
            return False
        spin_pause()
    return True


@njit(nogil=True, cache=True, inline="always")
def _strains_ok(ctl, kind, sub, chunk_max, checked, p, strain_limit):
    """Whether the force passes among passes checked..p-1 kept below ``strain_limit`` (else set the abort flag)."""
    for pp in range(checked, p):
        if kind[pp] == _FORCES and not (_largest(chunk_max[sub[pp]]) <= strain_limit):
            fetch_add(ctl, _ABORT, 1)
            return False
    return True


@njit(nogil=True, cache=True, inline="always")
def _enter_pass(ctl, kind, sub, first, peaks, checked, p, strain_limit):
    """Wait for pass ``p`` of a schedule; return its first task id and task count, or (-1, 0) once the call ends.

    Its earlier passes must be done, and the force passes among ``checked..p-1`` must have kept
    their peak strains (``peaks[substep]``, per chunk) below ``strain_limit`` (else the abort flag).
    """
    start = first[p]
    if not _await_pass(ctl, start) or not _strains_ok(ctl, kind, sub, peaks, checked, p, strain_limit):
        return -1, 0
    return start, first[p + 1] - start


@njit(nogil=True, cache=True, inline="always")
def _claim(claims, start, n_tasks, own, j):
    """Return the ``j``-th task a worker tries (its own share ``own`` first, then the others'), or -1 if taken."""
    task = own + j
    if task >= n_tasks:
        task -= n_tasks
    return task if fetch_add(claims, start + task, 1) == 0 else -1


@njit(nogil=True, cache=True, inline="always")
def _task_chunks(task, n_tasks, n_chunks):
    """Return the chunks ``(c0, c1)`` a force task runs: its own, or all in order for a pass of one task."""
    if n_tasks > 1:
        return task, task + 1
    return 0, n_chunks


@njit(nogil=True, cache=True)
def _work(worker, n_workers, ctl, claims, kind, sub, first, strain_limit, n_sub, dt, rate_offsets, vert_offsets,
          vert_rate, local_tets, rest_shape, tet_mat, state, C, Cp, Ciso, iso, beta, scratch, fbuf, vlo, vhi, f,
          f_ext, inv_mass, free, hang, hang_a, hang_b, gravity, mass_damping, ground_z, friction, use_ground,
          strain_out, chunk_max):
    """Thread ``worker`` of ``n_workers``' part of :func:`advance`'s schedule, pass after pass.

    At each pass the thread waits until every task of the earlier passes is done and every
    force pass before it kept below ``strain_limit`` (one that did not sets the abort flag,
    which ends every thread's loop), then claims tasks of the pass (``claims``: one counter a
    task, the first to add to it runs it) until none is left: its own share first, the same
    tasks at every pass (their buffers and vertices stay in its core's cache, as with a static
    split), then the others'. A wait only ever waits on tasks that a running thread has
    claimed, so it always ends; a thread that starts late finds the work done, and one that is
    descheduled between tasks leaves its share to the others.
    """
    n_passes = kind.shape[0]
    n_chunks = fbuf.shape[0]
    n_hang = hang.shape[0]
    R = rate_offsets.shape[0] - 2
    checked = 0  # the passes before this one whose strains this thread has checked
    for p in range(n_passes):
        start, n_tasks = _enter_pass(ctl, kind, sub, first, chunk_max, checked, p, strain_limit)
        if start < 0:
            return
        checked = p
        q = kind[p]
        s = sub[p]
        depth = _due_depth(s, R)
        count = rate_offsets[depth + 1]  # the firing tets
        n_step = vert_offsets[depth + 1]  # the vertices that step now
        wlo = 0
        whi = 0
        if q == _FORCES:  # the class whose last firing of this call is now keeps its strains (at most one)
            for r in range(depth + 1):
                if n_sub - (1 << r) == s:
                    wlo = rate_offsets[r]
                    whi = rate_offsets[r + 1]
        own = (n_tasks * worker) // n_workers
        for j in range(n_tasks):
            task = _claim(claims, start, n_tasks, own, j)
            if task < 0:
                continue
            # each pass calls its leaf kernel from here: a middle call taking all of advance's
            # arrays cost ~2 us a pass (numba passes and reference-counts each array), 8 % of the
            # node's body on one thread
            if q == _FORCES:
                # a pass of one task runs all chunks in the order the chunked tasks would: each
                # chunk writes only its own buffer, scratch and chunk_max[s, c], so no bit
                # depends on the split
                c0, c1 = _task_chunks(task, n_tasks, n_chunks)
                for c in range(c0, c1):
                    lo, hi = _chunk_bounds(count, c, n_chunks)
                    chunk_max[s, c] = _chunk_forces(lo, hi, rate_offsets, local_tets, rest_shape, tet_mat, state,
                                                    C, Cp, Ciso, iso, beta, scratch[c], fbuf[c], strain_out, wlo,
                                                    whi)
            elif q == _STEP or q == _INTEGRATE:
                lo = 0
                hi = n_step
                if n_tasks > 1:
                    lo, hi = _chunk_bounds(n_step, task, n_chunks)
                # literal flags at each call: numba prunes the branches they decide
                if q == _INTEGRATE:
                    _step_vertices(lo, hi, dt, fbuf, f_ext, vlo[depth], vhi[depth], f, vert_rate, state,
                                   inv_mass, free, gravity, mass_damping, ground_z, friction, use_ground, False, True)
                elif n_hang == 0:  # nothing couples the vertices: reduce and integrate in one sweep
                    _step_vertices(lo, hi, dt, fbuf, f_ext, vlo[depth], vhi[depth], f, vert_rate, state,
                                   inv_mass, free, gravity, mass_damping, ground_z, friction, use_ground, True, True)
                else:
                    _step_vertices(lo, hi, dt, fbuf, f_ext, vlo[depth], vhi[depth], f, vert_rate, state,
                                   inv_mass, free, gravity, mass_damping, ground_z, friction, use_ground, True, False)
            elif q == _HANG_FORCES:  # half of a hanging vertex's force to each edge end, finest first
                for k in range(n_hang - 1, -1, -1):
                    h = hang[k]
                    if vert_rate[h] <= depth:
                        a = hang_a[k]; b = hang_b[k]
                        for d in range(3):
                            half = 0.5 * f[h, d]
                            f[a, d] += half
                            f[b, d] += half
                            f[h, d] = 0.0
            else:  # hanging vertices to their edges' midpoints (their rest positions): so are displacements
                for k in range(n_hang):
                    h = hang[k]
                    if vert_rate[h] <= depth:
                        a = hang_a[k]; b = hang_b[k]
                        for qq in range(_SU, _SV + 3):
                            state[h, qq] = 0.5 * (state[a, qq] + state[b, qq])
            fetch_add(ctl, _DONE, 1)


@njit(nogil=True, parallel=True, cache=True)
def advance(n_sub, dt, rate_offsets, vert_offsets, vert_rate, local_tets, rest_shape, tet_mat, state, x, v, X,
            C, Cp, Ciso, iso, beta, fbuf, vlo, vhi, f, f_ext, inv_mass, free, hang, hang_a, hang_b, gravity,
            mass_damping, ground_z, friction, use_ground, strain_out, strain_limit, threads):
    """Advance the compact state ``n_sub`` fine substeps of ``dt`` seconds (multi-rate symplectic Euler).

    Front tets are ordered by rate class: class r (positions ``rate_offsets[r]`` to
    ``rate_offsets[r+1] - 1``, R + 1 classes) steps ``2^r dt``: it fires at fine substeps that
    are multiples of ``2^r`` and gives its vertices the impulse of that whole step (forces
    weighted by ``2^r``), an asynchronous variational integrator on a power-of-two schedule
    (Lew et al. 2003). Vertices kick and drift every fine substep, so gravity, contact and
    external forces see the fine step. Internal impulses cancel per tet: momentum is kept
    exactly. Vertices step at a rate too: a vertex of class r (``vert_rate``; compact ids
    ``vert_offsets[r]`` to ``vert_offsets[r+1] - 1``, no higher than any of its tets' classes
    nor than a hanging vertex on an edge it ends) kicks and drifts ``2^r dt`` at the multiples
    of ``2^r``, so a fine substep touches only the fine part of the front. Gravity, contact
    and external forces act on each vertex over its own step. With one class it is plain
    symplectic Euler. ``n_sub`` must be a multiple of ``2^R`` so that every class ends the
    call on a step boundary.

    Per fine substep: elastic + Kelvin-Voigt forces of the firing tets (per-chunk buffers,
    fixed-order reduction), external forces ``f_ext`` (n, 3) [N], hanging-node elimination
    (force half to each edge end, finest first), integration of the free vertices with gravity
    (3,) [m/s^2], mass damping [1/s] and ground contact, then hanging vertices placed at their
    edge midpoints.

    local_tets (nF, 4) compact ids; rest_shape (nF, 10) float32 the layout's Dm^-1 and volumes;
    tet_mat (nF,) int32 material ids into the table C (M, 6, 6) [Pa], with Cp, Ciso, iso its
    :func:`pack_materials` views; state the :func:`make_state` of X (n, 3) compact rest
    positions [m] and of the positions and velocities, stepped in place; x, v (n, 3) receive
    its positions and velocities on return; f (n, 3); fbuf (N_CHUNKS, n, 3) scratch, zero on entry
    (every call leaves it zero);
    vlo, vhi the layout's :func:`chunk_vertex_ranges`; inv_mass (n,) [1/kg]; free (n,) bool;
    hang, hang_a, hang_b (h,) compact ids coarsest first;
    strain_out (nF, 6) receives each tet's Voigt strain at its last firing.
    ``threads``: numba threads of the calling thread. With more than one the whole call is one
    parallel region of that many workers (:func:`_work`): each substep's passes (forces; the
    vertex sweeps; the hanging vertices) are tasks, a pass of enough tets or vertices split in
    ``N_CHUNKS``, claimed through atomic counters, each worker taking its own chunks first; a
    pass starts once the one before it is done. With one, the same schedule runs on the calling
    thread, outside any parallel region (a region costs a fork/join even on one thread).
    Returns ``(substeps_done, max_strain)``: fewer than ``n_sub`` when a strain component
    exceeded ``strain_limit`` or was NaN (the divergence guard); the state then holds the
    last good substep (finite) and strain_out the strains of the firing that tripped it.
    """
    n_chunks = fbuf.shape[0]
    R = rate_offsets.shape[0] - 2
    # no numpy fills here: in a parallel=True function np.zeros / np.full are parallel loops,
    # a fork/join each; with one thread every loop of this call runs on the calling thread
    chunk_max = np.empty((n_sub, n_chunks))
    scratch = _zeroed_scratch(n_chunks, _ROWS * BLOCK)  # finite lanes past a block's last tet (see _chunk_forces)
    kind, sub, first, claims, ctl = _start_schedule(n_sub, rate_offsets, vert_offsets, hang.shape[0], n_chunks,
                                                    threads, PARALLEL_MIN_TETS, PARALLEL_MIN_VERTICES)
    # the whole call is one parallel region: the threads hand the passes' tasks out among
    # themselves and wait for a pass on a shared counter, where a region per pass cost a
    # fork/join each (1.7 us on these VMs, up to three a substep) and waited, at every join, for
    # a thread descheduled before it started; whole pushed frames, old and new alternating in
    # one process: 0.85 of the time on the bunny and the liver, 0.94 on the armadillo
    if threads > 1:
        for w in prange(threads):
            _work(w, threads, ctl, claims, kind, sub, first, strain_limit, n_sub, dt, rate_offsets, vert_offsets,
                  vert_rate, local_tets, rest_shape, tet_mat, state, C, Cp, Ciso, iso, beta, scratch, fbuf, vlo, vhi,
                  f, f_ext, inv_mass, free, hang, hang_a, hang_b, gravity, mass_damping, ground_z, friction,
                  use_ground, strain_out, chunk_max)
    else:
        _work(0, 1, ctl, claims, kind, sub, first, strain_limit, n_sub, dt, rate_offsets, vert_offsets, vert_rate,
              local_tets, rest_shape, tet_mat, state, C, Cp, Ciso, iso, beta, scratch, fbuf, vlo, vhi, f, f_ext,
              inv_mass, free, hang, hang_a, hang_b, gravity, mass_damping, ground_z, friction, use_ground, strain_out,
              chunk_max)
    max_strain = 0.0
    for s in range(n_sub):
        peak = _largest(chunk_max[s])
        max_strain = max(max_strain, peak)
        if not (peak <= strain_limit):
            # the state holds substep s's start (no pass after its forces ran): the same pass
            # again, now keeping all the firing tets' strains for the guard
            depth = _due_depth(s, R)
            count = rate_offsets[depth + 1]
            for c in range(n_chunks):
                lo, hi = _chunk_bounds(count, c, n_chunks)
                _chunk_forces(lo, hi, rate_offsets, local_tets, rest_shape, tet_mat, state, C, Cp, Ciso, iso, beta,
                              scratch[c], fbuf[c], strain_out, 0, count)
                # the buffers hold this pass's forces: clear them for the next call
                for i in range(vlo[depth, c], vhi[depth, c] + 1):
                    fbuf[c, i, 0] = 0.0
                    fbuf[c, i, 1] = 0.0
                    fbuf[c, i, 2] = 0.0
            _unpack(state, X, x, v, threads)
            return s, peak
    _unpack(state, X, x, v, threads)
    return n_sub, max_strain


@njit(nogil=True, parallel=True, cache=True)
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


def cache_is_warm():
    """Return True when numba's on-disk cache holds the stepping kernels, False when not, None if unknown.

    A cold cache (a fresh install, an edited or upgraded source) means the first
    ``Simulator.warm_up()`` compiles them, which takes minutes on a small machine; callers say
    so before it starts. Reads numba's cache index (``Dispatcher._cache``: an index that is
    missing, of another numba version or of another source stamp loads as empty). That API is
    not public, hence the None when it is not there. Only the entry points the stepping path
    calls from Python are read: a cached caller holds its callees' code, and numba writes a
    callee's own index only when it compiles it, so a callee's index can be empty (or of another
    source stamp) while nothing needs compiling.
    """
    from . import front, offsets

    # one or more per source file of the stepping path: editing a file voids its own kernels only
    return cached_in_index((advance, pack_state, chunk_vertex_ranges, front._tet_strain, offsets.add_prestress_forces,
                            offsets._offsets_kernel))


def cached_in_index(dispatchers):
    """Return True when numba's cache index holds every one of ``dispatchers``, False if not, None if unknown."""
    import pickle

    try:
        return all(bool(d._cache._cache_file._load_index()) for d in dispatchers)
    except (AttributeError, OSError, EOFError, ValueError, pickle.UnpicklingError):
        return None
