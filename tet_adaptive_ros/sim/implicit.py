"""Implicit integrator: backward Euler on the compact front state, Newton with matrix-free CG.

Selected in a scene with ``simulation.integrator: {type: implicit, steps_per_frame: k, ...}``;
the explicit multi-rate path (:func:`~tet_adaptive_ros.sim.kernels.advance`) stays the default.

One step of ``h`` seconds solves, for the velocity change ``dv`` of the free vertices,

    R(dv) = M dv - h f(x0 + h v1, v1) - h (f_ext + M g) + h c M v1 = 0,    v1 = v0 + dv,

with ``f`` the St. Venant-Kirchhoff plus Kelvin-Voigt nodal forces of the front (the same
strain, stress and material table as the explicit kernel), ``M`` the explicit path's lumped
masses (after hanging elimination), ``c`` the mass-damping rate. Newton iterates
``J delta = -R`` with

    J p = M (1 + h c) p + h T^T [ h dF S_g + (h + beta) F C sym(F^T dF) ] T p    (per tet, times V Dm^-T),

``dF = dDs Dm^-1`` the deformation-gradient change of the nodal direction ``p``. The
material term ``F C sym(F^T dF)`` is the stiffness of the elastic stress (times ``h``) and the
exact velocity derivative of the Kelvin-Voigt stress (times ``beta``); the term
``h beta sym(Fdot^T dF)`` of the damping stress's position derivative is dropped (it is not
symmetric and of order ``h beta |Fdot|``). The Newton residual itself is exact, so more
Newton iterations converge to backward Euler all the same.

SPD-safe choices: the geometric stress ``S_g`` is the tet's second Piola-Kirchhoff stress
(elastic plus viscous) shifted by ``max(0, -g) I``, ``g`` its Gershgorin lower eigenvalue
bound, so ``dF S_g`` is positive semi-definite in compression too (it over-stiffens only
the Newton direction of compressed tets, the residual stays exact); ``C`` is SPD, so ``J`` is
SPD. Conjugate gradients still check the curvature ``p.Jp``: a non-positive or non-finite
value stops CG, keeping its last iterate (the best so far in J's norm; a Jacobi step if it
had none). CG that does not reach ``cg_tolerance`` in ``cg_max_iterations`` keeps its last
iterate too; both are counted, and the strain guard of :meth:`Simulator.step` catches a step
that went wrong (retried with twice the steps).

Hanging vertices are eliminated exactly as on the explicit path: the unknowns are the
non-hanging vertices; a direction is prolonged (``p_h = (p_a + p_b) / 2``, coarsest first)
before the tets' products and their forces restricted (half to each end, finest first)
after. The Jacobi preconditioner is the diagonal of the per-tet tangent with the same
elimination (a hanging vertex's diagonal handed half to each end: an SPD approximation of
``diag(T^T K T)``, like the explicit path's lumped masses). Fixed vertices are held (their
rows are zero). CG starts from the previous step's ``dv`` (kept per compact vertex, reset on
a front change); when that start is worse than zero it starts from zero.

Ground contact is part of the solve, with Coulomb friction: a free vertex on the plane, or
one that gravity alone would take to it within the step, has its height held there (its ``z``
velocity change is the one that lands it on the plane) and, with friction, its place too (it
sticks); held axes are no unknowns of the solve, and what is left of their residual is the
ground's impulse. After a solve (ended, with contacts, by one more force evaluation, so that
the impulses are the step result's), a vertex the ground would have to pull down is let go,
and one it would have to hold with more than ``friction`` times its normal impulse slides;
then the step is solved again (at most :data:`MAX_CONTACT_PASSES` solves; contacts are only
released within a step, so the passes end). A sliding vertex is left to the projection after
the solve (the explicit path's contact: landing impulse and Coulomb friction from it), as is
any other vertex the step takes below the plane; on a frictionless ground every contact is
held in height only. Before, all contact was that projection: every vertex above the bottom
fell and slid freely in each step, and a 50 mm block (E 1e5 Pa, friction 0.5) rested 42.6 mm
tall at one step a frame and crept 88 mm in 0.5 s under half the push friction bears. Now
(``test_implicit.py``) it rests at the explicit path's height, holds under that push, and,
undamped, slides within 1 % of Coulomb's distance at 8 steps a frame, 4 % beyond it at one;
then ``x1 = x0 + h v1`` and hanging vertices are placed on their edges.

Multi-rate classes do not apply: every front tet takes every implicit step. Forces go into
``N_CHUNKS`` private buffers reduced in chunk order and every dot product is a serial sum,
so results are bitwise the same for the same inputs whatever the thread count. The
simulator's thread policy is bypassed: the tet passes use the caller's numba threads.
"""

import numpy as np
from numba import njit, prange

from .kernels import N_CHUNKS, _chunk_bounds, _nan_inf, cached_in_index, chunk_vertex_ranges
from .loads import ground_contact

#: a pass over fewer front tets than this runs on the calling thread (the same chunks, so the
#: same bits): a CG iteration is two fork/joins, and on a machine whose other core is busy a
#: join waits for a descheduled thread (the simulator's default is one thread throughout)
PARALLEL_MIN_TETS = 4096

#: entries of the stats array :func:`implicit_advance` fills (counts over the call)
STAT_FORCES = 0        # force passes over the front (nonlinear residuals)
STAT_PRODUCTS = 1      # tangent products J p over the front
STAT_DIAGONALS = 2     # Jacobi-diagonal passes over the front
STAT_STRAINS = 3       # strain-only passes (the guard's strain at the end of a step)
STAT_CG = 4            # CG iterations
STAT_CG_UNCONVERGED = 5  # solves that stopped at cg_max_iterations above the tolerance
STAT_CG_BREAKDOWN = 6  # solves stopped by non-positive or non-finite curvature
STAT_NEWTON = 7        # Newton iterations
N_STATS = 8


# The per-tet helpers pass 3x3 and Voigt quantities as tuples of scalars: small numpy arrays
# made per tet would be heap allocations in the innermost loops (they cost more than the math).


@njit(nogil=True, cache=True, inline="always")
def _deformation(t, local_tets, B, q):
    """Row-major 9-tuple ``Ds Dm^-1`` of tet t over nodal values q (n, 3): F for positions, Fdot for velocities."""
    i0 = local_tets[t, 0]; i1 = local_tets[t, 1]; i2 = local_tets[t, 2]; i3 = local_tets[t, 3]
    b00 = B[t, 0]; b01 = B[t, 1]; b02 = B[t, 2]
    b10 = B[t, 3]; b11 = B[t, 4]; b12 = B[t, 5]
    b20 = B[t, 6]; b21 = B[t, 7]; b22 = B[t, 8]
    a1 = q[i1, 0] - q[i0, 0]; a2 = q[i2, 0] - q[i0, 0]; a3 = q[i3, 0] - q[i0, 0]
    c1 = q[i1, 1] - q[i0, 1]; c2 = q[i2, 1] - q[i0, 1]; c3 = q[i3, 1] - q[i0, 1]
    d1 = q[i1, 2] - q[i0, 2]; d2 = q[i2, 2] - q[i0, 2]; d3 = q[i3, 2] - q[i0, 2]
    return (a1 * b00 + a2 * b10 + a3 * b20, a1 * b01 + a2 * b11 + a3 * b21, a1 * b02 + a2 * b12 + a3 * b22,
            c1 * b00 + c2 * b10 + c3 * b20, c1 * b01 + c2 * b11 + c3 * b21, c1 * b02 + c2 * b12 + c3 * b22,
            d1 * b00 + d2 * b10 + d3 * b20, d1 * b01 + d2 * b11 + d3 * b21, d1 * b02 + d2 * b12 + d3 * b22)


@njit(nogil=True, cache=True, inline="always")
def _green(F):
    """Voigt Green strain 0.5 (F^T F - I) (engineering shear) of a row-major 9-tuple."""
    return (0.5 * (F[0] * F[0] + F[3] * F[3] + F[6] * F[6] - 1.0),
            0.5 * (F[1] * F[1] + F[4] * F[4] + F[7] * F[7] - 1.0),
            0.5 * (F[2] * F[2] + F[5] * F[5] + F[8] * F[8] - 1.0),
            F[1] * F[2] + F[4] * F[5] + F[7] * F[8],
            F[0] * F[2] + F[3] * F[5] + F[6] * F[8],
            F[0] * F[1] + F[3] * F[4] + F[6] * F[7])


@njit(nogil=True, cache=True, inline="always")
def _sym_ftg(F, G):
    """Voigt (engineering shear) of sym(F^T G) for row-major 9-tuples: dE of dF = G, or Edot of Fdot = G."""
    return (F[0] * G[0] + F[3] * G[3] + F[6] * G[6],
            F[1] * G[1] + F[4] * G[4] + F[7] * G[7],
            F[2] * G[2] + F[5] * G[5] + F[8] * G[8],
            F[1] * G[2] + F[4] * G[5] + F[7] * G[8] + F[2] * G[1] + F[5] * G[4] + F[8] * G[7],
            F[0] * G[2] + F[3] * G[5] + F[6] * G[8] + F[2] * G[0] + F[5] * G[3] + F[8] * G[6],
            F[0] * G[1] + F[3] * G[4] + F[6] * G[7] + F[1] * G[0] + F[4] * G[3] + F[7] * G[6])


@njit(nogil=True, cache=True, inline="always")
def _stress(m, C, Ciso, iso, e):
    """Voigt 6-tuple S = C e of material row m (Lame's constants when isotropic, else the full 6x6)."""
    e0, e1, e2, e3, e4, e5 = e
    if iso[m]:
        lam = Ciso[m, 0]
        mu = Ciso[m, 1]
        tr = lam * (e0 + e1 + e2)
        return (tr + 2.0 * mu * e0, tr + 2.0 * mu * e1, tr + 2.0 * mu * e2, mu * e3, mu * e4, mu * e5)
    return (C[m, 0, 0] * e0 + C[m, 0, 1] * e1 + C[m, 0, 2] * e2 + C[m, 0, 3] * e3 + C[m, 0, 4] * e4 + C[m, 0, 5] * e5,
            C[m, 1, 0] * e0 + C[m, 1, 1] * e1 + C[m, 1, 2] * e2 + C[m, 1, 3] * e3 + C[m, 1, 4] * e4 + C[m, 1, 5] * e5,
            C[m, 2, 0] * e0 + C[m, 2, 1] * e1 + C[m, 2, 2] * e2 + C[m, 2, 3] * e3 + C[m, 2, 4] * e4 + C[m, 2, 5] * e5,
            C[m, 3, 0] * e0 + C[m, 3, 1] * e1 + C[m, 3, 2] * e2 + C[m, 3, 3] * e3 + C[m, 3, 4] * e4 + C[m, 3, 5] * e5,
            C[m, 4, 0] * e0 + C[m, 4, 1] * e1 + C[m, 4, 2] * e2 + C[m, 4, 3] * e3 + C[m, 4, 4] * e4 + C[m, 4, 5] * e5,
            C[m, 5, 0] * e0 + C[m, 5, 1] * e1 + C[m, 5, 2] * e2 + C[m, 5, 3] * e3 + C[m, 5, 4] * e4 + C[m, 5, 5] * e5)


@njit(nogil=True, cache=True, inline="always")
def _times_sym(A, S):
    """Row-major 9-tuple A S for a row-major 9-tuple A and a Voigt symmetric S."""
    s00, s11, s22, s12, s02, s01 = S
    return (A[0] * s00 + A[1] * s01 + A[2] * s02, A[0] * s01 + A[1] * s11 + A[2] * s12,
            A[0] * s02 + A[1] * s12 + A[2] * s22,
            A[3] * s00 + A[4] * s01 + A[5] * s02, A[3] * s01 + A[4] * s11 + A[5] * s12,
            A[3] * s02 + A[4] * s12 + A[5] * s22,
            A[6] * s00 + A[7] * s01 + A[8] * s02, A[6] * s01 + A[7] * s11 + A[8] * s12,
            A[6] * s02 + A[7] * s12 + A[8] * s22)


@njit(nogil=True, cache=True, inline="always")
def _scatter(t, local_tets, B, w, P, buf):
    """Add ``w P Dm^-T`` (P a row-major 9-tuple) to the nodes of tet t; node 0 takes minus the others' sum."""
    i0 = local_tets[t, 0]; i1 = local_tets[t, 1]; i2 = local_tets[t, 2]; i3 = local_tets[t, 3]
    for r in range(3):
        p0 = w * P[3 * r]; p1 = w * P[3 * r + 1]; p2 = w * P[3 * r + 2]
        # (P Dm^-T)[r, k] = sum_c P[r, c] Dm^-1[k, c]
        h1 = p0 * B[t, 0] + p1 * B[t, 1] + p2 * B[t, 2]
        h2 = p0 * B[t, 3] + p1 * B[t, 4] + p2 * B[t, 5]
        h3 = p0 * B[t, 6] + p1 * B[t, 7] + p2 * B[t, 8]
        buf[i1, r] += h1
        buf[i2, r] += h2
        buf[i3, r] += h3
        buf[i0, r] -= h1 + h2 + h3


@njit(nogil=True, cache=True, inline="always")
def _store_strain(t, e, strain, peak):
    """Write tet t's strain e (6-tuple) into strain; return the running largest |component| (NaN as inf)."""
    for q in range(6):
        strain[t, q] = e[q]
        a = _nan_inf(abs(e[q]))
        peak = a if a > peak else peak
    return peak


@njit(nogil=True, cache=True)
def _forces_chunk(lo, hi, local_tets, tet_mat, B, vol, C, Ciso, iso, beta, x, v, Fs, Sg, strain, buf, spd):
    """Elastic plus Kelvin-Voigt forces of tets lo..hi-1 into buf; keeps F, the shifted stress, the strain.

    Returns the largest |strain component| (NaN counted as inf).
    """
    peak = 0.0
    for t in range(lo, hi):
        F = _deformation(t, local_tets, B, x)
        e = _green(F)
        if beta > 0.0:
            r = _sym_ftg(F, _deformation(t, local_tets, B, v))
            s = (e[0] + beta * r[0], e[1] + beta * r[1], e[2] + beta * r[2],
                 e[3] + beta * r[3], e[4] + beta * r[4], e[5] + beta * r[5])
        else:
            s = e
        S = _stress(tet_mat[t], C, Ciso, iso, s)
        # forces are -V P Dm^-T, P = F S
        _scatter(t, local_tets, B, -vol[t], _times_sym(F, S), buf)
        for q in range(9):
            Fs[t, q] = F[q]
        # Gershgorin lower bound of S's eigenvalues: shift so the geometric term is PSD
        g0 = S[0] - abs(S[5]) - abs(S[4])
        g1 = S[1] - abs(S[5]) - abs(S[3])
        g2 = S[2] - abs(S[4]) - abs(S[3])
        g = min(g0, min(g1, g2))
        shift = -g if (g < 0.0 and spd) else 0.0
        for q in range(6):
            Sg[t, q] = S[q] + (shift if q < 3 else 0.0)
        peak = _store_strain(t, e, strain, peak)
    return peak


@njit(nogil=True, cache=True)
def _tangent_chunk(lo, hi, local_tets, tet_mat, B, vol, C, Ciso, iso, Fs, Sg, p, a_geo, a_mat, buf):
    """Add ``V (a_geo dF S_g + a_mat F C sym(F^T dF)) Dm^-T`` of tets lo..hi-1 (direction p (n, 3)) into buf."""
    for t in range(lo, hi):
        dF = _deformation(t, local_tets, B, p)
        F = (Fs[t, 0], Fs[t, 1], Fs[t, 2], Fs[t, 3], Fs[t, 4], Fs[t, 5], Fs[t, 6], Fs[t, 7], Fs[t, 8])
        dS = _stress(tet_mat[t], C, Ciso, iso, _sym_ftg(F, dF))
        A = _times_sym(F, dS)
        G = _times_sym(dF, (Sg[t, 0], Sg[t, 1], Sg[t, 2], Sg[t, 3], Sg[t, 4], Sg[t, 5]))
        P = (a_mat * A[0] + a_geo * G[0], a_mat * A[1] + a_geo * G[1], a_mat * A[2] + a_geo * G[2],
             a_mat * A[3] + a_geo * G[3], a_mat * A[4] + a_geo * G[4], a_mat * A[5] + a_geo * G[5],
             a_mat * A[6] + a_geo * G[6], a_mat * A[7] + a_geo * G[7], a_mat * A[8] + a_geo * G[8])
        _scatter(t, local_tets, B, vol[t], P, buf)


@njit(nogil=True, cache=True)
def _diagonal_chunk(lo, hi, local_tets, tet_mat, B, vol, C, Ciso, iso, Fs, Sg, a_geo, a_mat, buf):
    """Add the diagonal of each tet's tangent (the operator of _tangent_chunk) of tets lo..hi-1 into buf.

    For node k (shape gradient g) and component d, dF = e_d g^T: the entry is
    ``V (a_geo g.S_g g + a_mat dE.C dE)`` with ``dE = sym(F^T dF)``.
    """
    for t in range(lo, hi):
        m = tet_mat[t]
        s00 = Sg[t, 0]; s11 = Sg[t, 1]; s22 = Sg[t, 2]; s12 = Sg[t, 3]; s02 = Sg[t, 4]; s01 = Sg[t, 5]
        for k in range(4):
            if k == 0:
                g0 = -(B[t, 0] + B[t, 3] + B[t, 6])
                g1 = -(B[t, 1] + B[t, 4] + B[t, 7])
                g2 = -(B[t, 2] + B[t, 5] + B[t, 8])
            else:
                g0 = B[t, 3 * k - 3]; g1 = B[t, 3 * k - 2]; g2 = B[t, 3 * k - 1]
            gsg = (g0 * (s00 * g0 + s01 * g1 + s02 * g2) + g1 * (s01 * g0 + s11 * g1 + s12 * g2)
                   + g2 * (s02 * g0 + s12 * g1 + s22 * g2))
            i = local_tets[t, k]
            for d in range(3):
                f0 = Fs[t, 3 * d]; f1 = Fs[t, 3 * d + 1]; f2 = Fs[t, 3 * d + 2]
                dE = (f0 * g0, f1 * g1, f2 * g2, f1 * g2 + f2 * g1, f0 * g2 + f2 * g0, f0 * g1 + f1 * g0)
                dS = _stress(m, C, Ciso, iso, dE)
                q = (dE[0] * dS[0] + dE[1] * dS[1] + dE[2] * dS[2] + dE[3] * dS[3] + dE[4] * dS[4]
                     + dE[5] * dS[5])
                buf[i, d] += vol[t] * (a_geo * gsg + a_mat * q)


@njit(nogil=True, cache=True)
def _strain_chunk(lo, hi, local_tets, B, x, strain):
    """Green strains (Voigt) of tets lo..hi-1 into strain; returns the largest |component| (NaN as inf)."""
    peak = 0.0
    for t in range(lo, hi):
        e = _green(_deformation(t, local_tets, B, x))
        peak = _store_strain(t, e, strain, peak)
    return peak


@njit(nogil=True, cache=True)
def chunk_ranges(local_tets, n, n_chunks):
    """(vlo, vhi) (n_chunks,) int64: the compact vertex range each fixed chunk of front tets touches.

    The explicit kernel's :func:`~tet_adaptive_ros.sim.kernels.chunk_vertex_ranges` for a front
    of one rate class (every tet fires every step).
    """
    one_class = np.array([0, local_tets.shape[0]], dtype=np.int64)
    vlo, vhi = chunk_vertex_ranges(one_class, local_tets, n, n_chunks)
    return vlo[0].copy(), vhi[0].copy()


@njit(nogil=True, cache=True)
def _zero_chunks(fbuf, vlo, vhi):
    for c in range(fbuf.shape[0]):
        for i in range(vlo[c], vhi[c] + 1):
            fbuf[c, i, 0] = 0.0
            fbuf[c, i, 1] = 0.0
            fbuf[c, i, 2] = 0.0


@njit(nogil=True, cache=True)
def _reduce(fbuf, vlo, vhi, out):
    """Set out (n, 3) to the chunk buffers summed in chunk order."""
    for i in range(out.shape[0]):
        a0 = 0.0; a1 = 0.0; a2 = 0.0
        for c in range(fbuf.shape[0]):
            if vlo[c] <= i and i <= vhi[c]:
                a0 += fbuf[c, i, 0]; a1 += fbuf[c, i, 1]; a2 += fbuf[c, i, 2]
        out[i, 0] = a0; out[i, 1] = a1; out[i, 2] = a2


@njit(nogil=True, cache=True)
def _prolong(q, hang, hang_a, hang_b):
    """Hanging entries of q (n, 3) set to their edge midpoints, coarsest first (ends that hang come first)."""
    for k in range(hang.shape[0]):
        h = hang[k]; a = hang_a[k]; b = hang_b[k]
        for d in range(3):
            q[h, d] = 0.5 * (q[a, d] + q[b, d])


@njit(nogil=True, cache=True)
def _restrict(y, hang, hang_a, hang_b, weight):
    """Hand each hanging entry of y (n, 3) to its edge ends, ``weight`` to each, finest first."""
    for k in range(hang.shape[0] - 1, -1, -1):
        h = hang[k]; a = hang_a[k]; b = hang_b[k]
        for d in range(3):
            part = weight * y[h, d]
            y[a, d] += part
            y[b, d] += part
            y[h, d] = 0.0


@njit(nogil=True, parallel=True, cache=True)
def reduced_forces(local_tets, tet_mat, B, vol, C, Ciso, iso, beta, x, v, hang, hang_a, hang_b, fbuf, vlo, vhi,
                   Fs, Sg, strain, out, threads, spd=True):
    """Compute the internal (elastic + Kelvin-Voigt) forces [N] (n, 3) in the reduced space into ``out``.

    x, v (n, 3) compact positions [m] and velocities [m/s] with hanging vertices on their
    edges; forces on hanging vertices are handed half to each edge end (their rows zero).
    Fs (nF, 9), Sg (nF, 6), strain (nF, 6) receive each tet's F, SPD-shifted stress [Pa] and
    Green strain. B (nF, 9) row-major Dm^-1 [1/m], vol (nF,) [m^3]. ``spd``: shift the stress
    kept for the geometric stiffness by its Gershgorin bound (False keeps the exact stress, for
    checking the tangent against finite differences). Returns the peak strain.
    """
    n_chunks = fbuf.shape[0]
    nF = local_tets.shape[0]
    peaks = np.empty(n_chunks)  # not np.zeros: in a parallel=True function that is a fork/join
    _zero_chunks(fbuf, vlo, vhi)
    if threads > 1 and nF >= PARALLEL_MIN_TETS:
        for c in prange(n_chunks):
            lo, hi = _chunk_bounds(nF, c, n_chunks)
            peaks[c] = _forces_chunk(lo, hi, local_tets, tet_mat, B, vol, C, Ciso, iso, beta, x, v, Fs, Sg,
                                     strain, fbuf[c], spd)
    else:
        for c in range(n_chunks):
            lo, hi = _chunk_bounds(nF, c, n_chunks)
            peaks[c] = _forces_chunk(lo, hi, local_tets, tet_mat, B, vol, C, Ciso, iso, beta, x, v, Fs, Sg,
                                     strain, fbuf[c], spd)
    _reduce(fbuf, vlo, vhi, out)
    _restrict(out, hang, hang_a, hang_b, 0.5)
    peak = 0.0
    for c in range(n_chunks):
        peak = peaks[c] if not (peaks[c] <= peak) else peak
    return peak


@njit(nogil=True, parallel=True, cache=True)
def reduced_tangent(local_tets, tet_mat, B, vol, C, Ciso, iso, Fs, Sg, p, a_geo, a_mat, hang, hang_a, hang_b,
                    fbuf, vlo, vhi, out, threads):
    """``out = T^T K T p`` (n, 3) [N per unit of p]: the tets' tangent on the reduced direction p.

    ``K = V (a_geo dF S_g + a_mat F C sym(F^T dF)) Dm^-T`` per tet at the F and S_g of the last
    :func:`reduced_forces`. p's hanging entries are overwritten by prolongation (coarsest
    first); the result's are handed to the edge ends (finest first) and zero.
    """
    n_chunks = fbuf.shape[0]
    nF = local_tets.shape[0]
    _prolong(p, hang, hang_a, hang_b)
    _zero_chunks(fbuf, vlo, vhi)
    if threads > 1 and nF >= PARALLEL_MIN_TETS:
        for c in prange(n_chunks):
            lo, hi = _chunk_bounds(nF, c, n_chunks)
            _tangent_chunk(lo, hi, local_tets, tet_mat, B, vol, C, Ciso, iso, Fs, Sg, p, a_geo, a_mat, fbuf[c])
    else:
        for c in range(n_chunks):
            lo, hi = _chunk_bounds(nF, c, n_chunks)
            _tangent_chunk(lo, hi, local_tets, tet_mat, B, vol, C, Ciso, iso, Fs, Sg, p, a_geo, a_mat, fbuf[c])
    _reduce(fbuf, vlo, vhi, out)
    _restrict(out, hang, hang_a, hang_b, 0.5)


@njit(nogil=True, parallel=True, cache=True)
def reduced_diagonal(local_tets, tet_mat, B, vol, C, Ciso, iso, Fs, Sg, a_geo, a_mat, hang, hang_a, hang_b,
                     fbuf, vlo, vhi, out, threads):
    """Diagonal (n, 3) of the tets' tangent (see :func:`reduced_tangent`), hanging entries handed half to each end."""
    n_chunks = fbuf.shape[0]
    nF = local_tets.shape[0]
    _zero_chunks(fbuf, vlo, vhi)
    if threads > 1 and nF >= PARALLEL_MIN_TETS:
        for c in prange(n_chunks):
            lo, hi = _chunk_bounds(nF, c, n_chunks)
            _diagonal_chunk(lo, hi, local_tets, tet_mat, B, vol, C, Ciso, iso, Fs, Sg, a_geo, a_mat, fbuf[c])
    else:
        for c in range(n_chunks):
            lo, hi = _chunk_bounds(nF, c, n_chunks)
            _diagonal_chunk(lo, hi, local_tets, tet_mat, B, vol, C, Ciso, iso, Fs, Sg, a_geo, a_mat, fbuf[c])
    _reduce(fbuf, vlo, vhi, out)
    _restrict(out, hang, hang_a, hang_b, 0.5)


@njit(nogil=True, parallel=True, cache=True)
def _strains(local_tets, B, x, strain, threads):
    n_chunks = N_CHUNKS
    nF = local_tets.shape[0]
    peaks = np.empty(n_chunks)  # not np.zeros: in a parallel=True function that is a fork/join
    if threads > 1 and nF >= PARALLEL_MIN_TETS:
        for c in prange(n_chunks):
            lo, hi = _chunk_bounds(nF, c, n_chunks)
            peaks[c] = _strain_chunk(lo, hi, local_tets, B, x, strain)
    else:
        for c in range(n_chunks):
            lo, hi = _chunk_bounds(nF, c, n_chunks)
            peaks[c] = _strain_chunk(lo, hi, local_tets, B, x, strain)
    peak = 0.0
    for c in range(n_chunks):
        peak = peaks[c] if not (peaks[c] <= peak) else peak
    return peak


@njit(nogil=True, cache=True)
def _dot(a, b, free):
    """Return the sum of ``a . b`` over the unknowns: ``free`` (n, 3) bool, per vertex and axis."""
    s = 0.0
    for i in range(a.shape[0]):
        if free[i, 0] and free[i, 1] and free[i, 2]:  # the usual case, one sum as it was
            s += a[i, 0] * b[i, 0] + a[i, 1] * b[i, 1] + a[i, 2] * b[i, 2]
        elif free[i, 0] or free[i, 1] or free[i, 2]:  # a vertex on the ground: its height held
            for d in range(3):
                if free[i, d]:
                    s += a[i, d] * b[i, d]
    return s


@njit(nogil=True, cache=True)
def _apply(local_tets, tet_mat, B, vol, C, Ciso, iso, Fs, Sg, p, h, beta, mdiag, free, hang, hang_a, hang_b,
           fbuf, vlo, vhi, out, threads):
    """Set out to J p on the unknowns (``free`` (n, 3); zero elsewhere): ``M (1 + h c) p + h T^T K T p``."""
    reduced_tangent(local_tets, tet_mat, B, vol, C, Ciso, iso, Fs, Sg, p, h, h + beta, hang, hang_a, hang_b,
                    fbuf, vlo, vhi, out, threads)
    for i in range(out.shape[0]):
        for d in range(3):
            out[i, d] = mdiag[i] * p[i, d] + h * out[i, d] if free[i, d] else 0.0


@njit(nogil=True, cache=True)
def _cg(local_tets, tet_mat, B, vol, C, Ciso, iso, Fs, Sg, h, beta, mdiag, free, hang, hang_a, hang_b,
        fbuf, vlo, vhi, b, x, diag, tol, max_iter, threads, stats):
    """Jacobi-preconditioned CG for J x = b on the unknowns ``free`` (n, 3); x (n, 3) holds the start and result."""
    n = b.shape[0]
    r = np.zeros((n, 3))
    z = np.zeros((n, 3))
    p = np.zeros((n, 3))
    Ap = np.zeros((n, 3))
    bb = _dot(b, b, free)
    if not (bb > 0.0):
        x[:] = 0.0
        return
    for i in range(n):
        for d in range(3):
            x[i, d] = x[i, d] if free[i, d] else 0.0
    _apply(local_tets, tet_mat, B, vol, C, Ciso, iso, Fs, Sg, x.copy(), h, beta, mdiag, free, hang, hang_a, hang_b,
           fbuf, vlo, vhi, Ap, threads)
    stats[STAT_PRODUCTS] += 1
    for i in range(n):
        for d in range(3):
            r[i, d] = b[i, d] - Ap[i, d]
    rr = _dot(r, r, free)
    if not (rr < bb):  # the warm start is no better than zero (or not finite): start from zero
        x[:] = 0.0
        r[:] = b
        rr = bb
    limit = tol * tol * bb
    if rr <= limit:
        return
    for i in range(n):
        for d in range(3):
            z[i, d] = r[i, d] / diag[i, d] if free[i, d] else 0.0
            p[i, d] = z[i, d]
    rz = _dot(r, z, free)
    for k in range(max_iter):
        _apply(local_tets, tet_mat, B, vol, C, Ciso, iso, Fs, Sg, p, h, beta, mdiag, free, hang, hang_a, hang_b,
               fbuf, vlo, vhi, Ap, threads)
        stats[STAT_PRODUCTS] += 1
        stats[STAT_CG] += 1
        pAp = _dot(p, Ap, free)
        if not (pAp > 0.0 and pAp < np.inf):
            stats[STAT_CG_BREAKDOWN] += 1
            if k == 0:  # nothing to keep: one Jacobi step (the preconditioner is SPD)
                for i in range(n):
                    for d in range(3):
                        x[i, d] += z[i, d]
            return
        alpha = rz / pAp
        for i in range(n):
            for d in range(3):
                x[i, d] += alpha * p[i, d]
                r[i, d] -= alpha * Ap[i, d]
        rr = _dot(r, r, free)
        if rr <= limit:
            return
        for i in range(n):
            for d in range(3):
                z[i, d] = r[i, d] / diag[i, d] if free[i, d] else 0.0
        rz_new = _dot(r, z, free)
        ratio = rz_new / rz
        rz = rz_new
        for i in range(n):
            for d in range(3):
                p[i, d] = z[i, d] + ratio * p[i, d]
    stats[STAT_CG_UNCONVERGED] += 1


#: most solves of one step with ground contact: after each, a vertex held on the plane that the ground would
#: have to pull down is let go, one it would have to hold beyond friction slides, and the step is solved again
MAX_CONTACT_PASSES = 4


@njit(nogil=True, cache=True)
def implicit_advance(n_steps, h, local_tets, tet_mat, B, vol, C, Ciso, iso, beta, x, v, dv_prev, f_ext, mass, free,
                     hang, hang_a, hang_b, gravity, mass_damping, ground_z, friction, use_ground, strain_out,
                     strain_limit, cg_tol, cg_max, newton_iters, newton_tol, threads, stats):
    """Advance the compact state ``n_steps`` backward-Euler steps of ``h`` seconds (module docstring).

    local_tets (nF, 4) compact ids; tet_mat (nF,) rows of C (M, 6, 6) [Pa] with Ciso (M, 2),
    iso (M,) its isotropic views; B (nF, 9) row-major Dm^-1 [1/m]; vol (nF,) [m^3]; beta the
    Kelvin-Voigt time [s]; x, v (n, 3) [m, m/s] updated in place; dv_prev (n, 3) [m/s] the
    warm start, updated; f_ext (n, 3) [N] held over the call; mass (n,) [kg] after hanging
    elimination; free (n,) bool; hang, hang_a, hang_b (h,) compact ids coarsest first; gravity
    (3,) [m/s^2]; mass_damping [1/s]; ground plane z [m] with friction when use_ground;
    strain_out (nF, 6) receives the strains at the end of the last step. stats (N_STATS,)
    int64 accumulates the STAT_* counts. Returns ``(steps done, peak strain)``: fewer than
    ``n_steps`` when a strain component of a step's result exceeded ``strain_limit`` or was
    NaN; x and v then hold the last good step and strain_out the strains that tripped it.
    """
    n = x.shape[0]
    nF = local_tets.shape[0]
    fbuf = np.empty((N_CHUNKS, n, 3))
    vlo, vhi = chunk_ranges(local_tets, n, N_CHUNKS)
    Fs = np.empty((nF, 9))
    Sg = np.empty((nF, 6))
    fint = np.empty((n, 3))
    fconst = np.empty((n, 3))
    R = np.empty((n, 3))
    rhs = np.empty((n, 3))
    delta = np.empty((n, 3))
    diag = np.empty((n, 3))
    dv = np.empty((n, 3))
    v1 = np.empty((n, 3))
    xt = np.empty((n, 3))
    x_good = x.copy()
    v_good = v.copy()
    mdiag = np.empty(n)
    for i in range(n):
        mdiag[i] = mass[i] * (1.0 + h * mass_damping)
    # external forces reduced once: half of a hanging vertex's to each end, as on the explicit path
    for i in range(n):
        for d in range(3):
            fconst[i, d] = f_ext[i, d]
    _restrict(fconst, hang, hang_a, hang_b, 0.5)
    for i in range(n):
        for d in range(3):
            fconst[i, d] += mass[i] * gravity[d]
    peak = 0.0
    unk = np.empty((n, 3), dtype=np.bool_)   # the unknowns: free vertices' axes, less those the ground holds
    contact = np.zeros(n, dtype=np.bool_)
    stick = np.zeros(n, dtype=np.bool_)      # a contact held in place too (static friction; not without friction)
    react = np.zeros((n, 3))                 # the ground's impulse on a held axis [N s]
    for s in range(n_steps):
        for i in range(n):
            # on the plane, or reaching it within the step under gravity alone: its height is held there
            contact[i] = use_ground and free[i] and x[i, 2] + h * (v[i, 2] + h * gravity[2]) < ground_z
            stick[i] = contact[i] and friction > 0.0
        for contact_pass in range(MAX_CONTACT_PASSES):
            for i in range(n):
                for d in range(3):
                    unk[i, d] = free[i] and not (contact[i] and (d == 2 or stick[i]))
                    dv[i, d] = 0.0
                if contact[i]:  # lands on the plane at the end of the step
                    dv[i, 2] = (ground_z - x[i, 2]) / h - v[i, 2]
                if stick[i]:    # and stays where it touches
                    dv[i, 0] = -v[i, 0]
                    dv[i, 1] = -v[i, 1]
            r0 = 0.0
            held = 0
            for i in range(n):
                held += contact[i]
            # with contacts, one more evaluation after the last solve: Coulomb's conditions below are judged on
            # the impulses of the step's result (with one Newton iteration, those of its start made a resting
            # body go round a two-step cycle of sticking and sliding)
            for it in range(newton_iters + (1 if held else 0)):
                for i in range(n):
                    for d in range(3):
                        v1[i, d] = v[i, d] + dv[i, d]
                _prolong(v1, hang, hang_a, hang_b)
                for i in range(n):
                    for d in range(3):
                        xt[i, d] = x[i, d] + h * v1[i, d]
                reduced_forces(local_tets, tet_mat, B, vol, C, Ciso, iso, beta, xt, v1, hang, hang_a, hang_b, fbuf,
                               vlo, vhi, Fs, Sg, strain_out, fint, threads, True)
                stats[STAT_FORCES] += 1
                for i in range(n):
                    for d in range(3):
                        if free[i]:
                            R[i, d] = (mass[i] * dv[i, d] - h * (fint[i, d] + fconst[i, d])
                                       + h * mass_damping * mass[i] * v1[i, d])
                        else:
                            R[i, d] = 0.0
                    if contact[i]:  # M dv = h f + J: what is left on a held axis is the impulse the ground gives
                        for d in range(3):
                            if not unk[i, d]:
                                react[i, d] = R[i, d]
                                R[i, d] = 0.0
                rn = np.sqrt(_dot(R, R, unk))
                if it == 0:
                    r0 = rn
                elif rn <= newton_tol * r0 or it == newton_iters:
                    break
                stats[STAT_NEWTON] += 1
                reduced_diagonal(local_tets, tet_mat, B, vol, C, Ciso, iso, Fs, Sg, h, h + beta, hang, hang_a, hang_b,
                                 fbuf, vlo, vhi, diag, threads)
                stats[STAT_DIAGONALS] += 1
                for i in range(n):
                    for d in range(3):
                        diag[i, d] = mdiag[i] + h * diag[i, d]
                        rhs[i, d] = -R[i, d]
                        # the first solve starts from the last step's velocity change (the whole dv)
                        delta[i, d] = dv_prev[i, d] if it == 0 else 0.0
                _cg(local_tets, tet_mat, B, vol, C, Ciso, iso, Fs, Sg, h, beta, mdiag, unk, hang, hang_a, hang_b,
                    fbuf, vlo, vhi, rhs, delta, diag, cg_tol, cg_max, threads, stats)
                for i in range(n):
                    for d in range(3):
                        dv[i, d] += delta[i, d] if unk[i, d] else 0.0
            # Coulomb's conditions on what the ground gave: a vertex it would have to pull down is let go, and
            # so is one it would have to hold with more than friction * its normal impulse (it slides: the
            # projection after the solve gives its friction). Contacts are only released, so this ends.
            changed = False
            for i in range(n):
                if not contact[i]:
                    continue
                normal = react[i, 2]
                if normal < 0.0:
                    contact[i] = stick[i] = False
                    changed = True
                elif stick[i] and np.sqrt(react[i, 0] ** 2 + react[i, 1] ** 2) > friction * normal:
                    contact[i] = stick[i] = False   # sliding: the projection after the solve, friction and all
                    changed = True
            if not changed:
                break
        for i in range(n):
            for d in range(3):
                dv_prev[i, d] = dv[i, d]
                v1[i, d] = v[i, d] + dv[i, d] if free[i] else 0.0
        if use_ground:
            for i in range(n):  # as on the explicit path: a vertex the step takes below the plane lands on it
                if free[i] and not contact[i]:
                    v1[i, 0], v1[i, 1], v1[i, 2] = ground_contact(x[i, 2], v1[i, 0], v1[i, 1], v1[i, 2], h, ground_z,
                                                                  friction)
        for i in range(n):
            if free[i]:
                for d in range(3):
                    v[i, d] = v1[i, d]
                    x[i, d] += h * v1[i, d]
        _prolong(v, hang, hang_a, hang_b)
        _prolong(x, hang, hang_a, hang_b)
        step_peak = _strains(local_tets, B, x, strain_out, threads)
        stats[STAT_STRAINS] += 1
        peak = max(peak, step_peak)
        if not (step_peak <= strain_limit):
            x[:] = x_good
            v[:] = v_good
            return s, step_peak
        x_good[:] = x
        v_good[:] = v
    return n_steps, peak


def front_arrays(model, layout):
    """Per-front static arrays of the implicit kernels: ``(B (nF, 9) row-major Dm^-1 [1/m], vol (nF,) [m^3])``."""
    ft = layout.front_tets
    B = np.ascontiguousarray(model.Dm_inv[ft].reshape(len(ft), 9))
    return B, np.ascontiguousarray(model.rest_volume[ft])


def tet_evaluations(stats, n_front):
    """Tet evaluations [count] of a stats array: forces + J p products + diagonals + strain passes, times nF."""
    return int(n_front * (stats[STAT_FORCES] + stats[STAT_PRODUCTS] + stats[STAT_DIAGONALS] + stats[STAT_STRAINS]))


def stats_dict(stats):
    """Name each entry of a stats array (a dict of ints)."""
    names = ("forces", "products", "diagonals", "strains", "cg_iterations", "cg_unconverged", "cg_breakdowns",
             "newton_iterations")
    return {k: int(stats[i]) for i, k in enumerate(names)}


def cache_is_warm():
    """Return True when numba's on-disk cache holds the implicit kernels, False when not, None if unknown.

    The same reading of numba's cache index as :func:`~tet_adaptive_ros.sim.kernels.cache_is_warm`.
    """
    return cached_in_index((implicit_advance,))
