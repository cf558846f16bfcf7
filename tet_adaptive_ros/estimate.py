"""Bottom-up estimation of a coarse tet's elasticity matrix ``C`` and its valid ranges.

Specification: ``shared/METHOD.md`` section 2 (paper section 4.2-4.3). One level at a time,
independent of the tree class: the caller hands in, per parent, the rest positions of its 10
local vertices ``[v0..v3, m4..m9]`` (midpoints of edges (0,1),(0,2),(0,3),(1,2),(1,3),(2,3)),
its 8 children in local ids, and the children's ``C``; :func:`estimate_level` returns the
parents' ``C`` and valid ranges. Voigt order, engineering shear, Green strain and second
Piola-Kirchhoff stress are those of :mod:`tet_adaptive_ros.material` (St. Venant-Kirchhoff,
the same measures the run-time kernels use).

Per parent, per Voigt basis ``m`` and per sample ``alpha`` (``DEFAULT_ALPHAS``):

1. The parent's deformation gradient is ``F_P = sqrt(I + 2 E)`` with ``E = alpha * e_m`` as a
   tensor (shear bases: off-diagonal entries ``alpha / 2``), so the parent's Green strain is
   exactly ``alpha e_m``. ``F_P`` is symmetric and has a closed form (no eigensolver).
2. The 4 corners are fixed at ``F_P X``; the 6 midpoints start at ``F_P X`` (the linear
   interpolation of the corners) and are relaxed to static equilibrium of the children's
   energy ``W = sum_c V_c 0.5 eps_c^T C_c eps_c`` by a damped Newton solve (analytic gradient
   and exact Hessian, Levenberg shift when the Hessian is not positive definite, backtracking
   line search on ``W``), to ``|grad|_inf < NEWTON_RTOL * |alpha| * c_max * V_P^(2/3)``
   (``c_max`` the children's largest ``|C_jj|``; a stalled solve still counts below
   ``NEWTON_ACCEPT`` instead of ``NEWTON_RTOL``).
   A sample whose solve does not converge, or whose solution inverts a child, is a failure:
   it is left out of the fit, ends the valid range, and is counted in ``n_newton_fail``.
3. The stress sample is ``sigma = sum_c V_c S_c / V_P`` (``S_c = C_c eps_c``), the default
   ``stress="mean_pk2"``. ``stress="energy"`` uses instead ``sym(F_P^-1 <P>)``, ``<P>`` the volume
   average of the children's first Piola-Kirchhoff stress: the stress conjugate to the parent's
   Green strain of the relaxed energy (Hill-Mandel). Both agree for a homogeneous parent and to
   first order in ``alpha``, so ``C`` is the same; measured on 4000 random two-phase parents
   (contrast 100) the valid ranges differ in < 1 % of the bounds, so the default keeps the
   paper's plain volume average.

**Choice: the midpoints relax under the mean-strain constraint** (``relax="mean_strain"``, the
default). All 6 midpoints lie on the parent's edges, i.e. on its boundary. With only the corners
fixed (the paper's literal reading, ``relax="free"``), a *homogeneous* parent is not in
equilibrium at the affine state: a boundary midpoint carries the resultant ``S n`` of the
uniform stress on its two faces, it moves, the parent comes out softer than its material and
nonlinear, and the check "one material gives back its C" of METHOD.md fails (measured on a
regular tet, E = 1e6, nu = 0.3: ``|C - C_true| / |C_true| = 0.78``, diagonal entries ~4x too
soft, ranges ~3e-4; see ``test_free_midpoints_are_too_soft``). We therefore relax the
midpoints in the subspace that keeps the children's volume-averaged deformation gradient equal to the parent's,
``sum_c V_c F_c = V_P F_P`` (9 linear constraints on the 18 midpoint coordinates; the minimal
kinematic boundary condition of computational homogenisation). It leaves 9 unknowns, makes the
affine state the exact equilibrium of a homogeneous parent (so StVK answers exactly linearly
and its range is unbounded), and satisfies the Hill-Mandel condition, so the small-strain ``C``
is symmetric and lies between the Reuss and Voigt bounds in the energy sense. It also matches
the run-time model, where the coarse tet's ``F`` (from its corners) stands for the mean of its
children's. The fluctuation of the midpoints is ``u'[:, i] = N q[:, i]`` with ``N`` (6, 3) an
orthonormal basis of the null space of ``B`` (3, 6), ``B[:, k] = integral of grad phi_k``; each
child then sees ``H_c = (F_P - I) + sum_r q_r (x) h_{c,r}`` with precomputed ``h``.
Known limit of this choice (one level, linear children): for every midpoint the 4 corner tets
hold exactly 1/3 of the parent's ``integral of grad phi_m``, so a parent whose corner tets are one
material and whose octahedron is another is already in equilibrium at the affine state: it comes
out at the Voigt bound with unbounded ranges. Any other layout relaxes (plane splits, random).

Fit (choice): for each magnitude ``a`` sampled with both signs, the central slope
``(sigma(a) - sigma(-a)) / (2 a)`` cancels the even-order (quadratic) nonlinearity, leaving an
``O(a^2)`` error; ``C[:, m]`` is the componentwise median of the central slopes of the (up to) 3
smallest magnitudes whose two samples converged. The median ignores one outlier among the three,
failed samples are outliers by construction, and the result is the small-strain tangent to
``~1e-7`` relative with the default samples. Without any complete pair the median of the secant
slopes ``sigma / alpha`` of the (up to) 3 smallest converged samples is used; without any
converged sample, the column of the Voigt average (and an empty range ``[0, 0]``).
Then ``C = (C + C^T) / 2``; eigenvalues below ``SPD_FLOOR * lambda_max`` are raised to it
(counted in ``n_clipped``).

Valid range (choice for ``T2``): a sample passes when every component ``j`` has
``|alpha C_jm - sigma_j| < T1 |alpha C_jm|`` or ``|alpha C_jm - sigma_j| < T2 |alpha| c_P``, with
``c_P = max_j |C_jj|`` of the final parent ``C``. The paper's ``T2`` is an absolute stress in its
(unstated) units; measured against ``|alpha| c_P``, the size of the sample's dominant stress, it is
scale-free (the same ranges for E = 1e3 and 1e9 Pa) and, like the ``T1`` test, of degree one in
``alpha``: it lets components with ``C_jm ~ 0`` (normal-shear coupling) pass while their error is
below ``T2`` of the dominant stress. ``alpha_max`` is the largest positive sample such that it and
every positive sample below it pass (``+inf`` if all positive samples pass, ``0`` if the smallest
fails); ``alpha_min`` likewise on the negative side. ``fit_residual[m]`` is the relative rms
``sqrt(mean ||alpha C[:, m] - sigma||^2 / ||alpha C[:, m]||^2)`` over the fit's samples, with the
final ``C``: it shows the nonlinearity inside the fit window (|alpha| <= 1e-3), ~1e-16 for a
homogeneous parent, up to ~4e-3 for random two-phase parents of contrast 100.

Measured (Kuhn parent, random two-phase children E 1e7 / 1e5, nu 0.3, 12k parents): median
``|bound|`` 3e-3 (10 % quantile 1e-3), 5 % of the bounds unbounded; the ranges are limited by
small nonzero coupling components (``T1`` fails on them, ``T2 = 1e-4`` does not rescue them).
With ``T2 = 1e-3`` the median is 1e-2, with ``T2 = 1e-2`` 0.1 (contrast 3: 1e-2, 3e-2, 0.2).
Failed samples: ~5e-4 of all, only at ``alpha = -0.2, -0.3`` (a soft child inverts or the solve
stalls in the buckling regime). Newton takes 2-5 Hessians per sample; ~15-20 us per sample.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit, prange

_MAGS = np.array([1e-4, 3e-4, 1e-3, 3e-3, 1e-2, 3e-2, 0.1, 0.2, 0.3])
#: Default strain magnitudes sampled per basis, both signs, ascending.
DEFAULT_ALPHAS = np.concatenate([-_MAGS[::-1], _MAGS])

NEWTON_RTOL = 1e-10     # converged: |grad|_inf < NEWTON_RTOL * |alpha| * c_max * V_P^(2/3)
NEWTON_ACCEPT = 1e-6    # a stalled solve (line search or iteration limit) still counts below this
NEWTON_MAX_ITER = 40
SPD_FLOOR = 1e-6        # eigenvalue floor, fraction of the largest
CHUNK = 512             # parents per progress call

_RELAX_MODES = {"mean_strain": 0, "free": 1}
_STRESS_MODES = {"mean_pk2": 0, "energy": 1}


@dataclass(frozen=True)
class EstimateResult:
    """Output of :func:`estimate_level` for P parents.

    ``C`` (P, 6, 6) Pa, symmetric positive definite; ``valid_range`` (P, 6, 2)
    ``[alpha_min, alpha_max]`` per Voigt basis, ``-inf`` / ``+inf`` where every sample on that side
    passed; ``fit_residual`` (P, 6) relative rms of the linear fit; ``n_newton_fail`` (P,) failed
    samples (of 6 * len(alphas)); ``n_clipped`` (P,) eigenvalues raised to make ``C`` SPD.
    """

    C: np.ndarray
    valid_range: np.ndarray
    fit_residual: np.ndarray
    n_newton_fail: np.ndarray
    n_clipped: np.ndarray


# --------------------------------------------------------------------------- numba kernels

@njit(cache=True)
def _child_geometry(X, cl, G, V):
    """Shape-function gradients G (8, 4, 3) and volumes V (8,) of the children; False if degenerate."""
    ok = True
    for c in range(8):
        Dm = np.empty((3, 3))
        for a in range(3):
            for i in range(3):
                Dm[i, a] = X[cl[c, a + 1], i] - X[cl[c, 0], i]
        det = (Dm[0, 0] * (Dm[1, 1] * Dm[2, 2] - Dm[1, 2] * Dm[2, 1])
               - Dm[0, 1] * (Dm[1, 0] * Dm[2, 2] - Dm[1, 2] * Dm[2, 0])
               + Dm[0, 2] * (Dm[1, 0] * Dm[2, 1] - Dm[1, 1] * Dm[2, 0]))
        if not det > 0.0:
            ok = False
            det = 1.0
        V[c] = det / 6.0
        inv = np.linalg.inv(Dm) if ok else np.eye(3)
        for k in range(3):
            G[c, 0, k] = 0.0
        for a in range(3):
            for k in range(3):
                G[c, a + 1, k] = inv[a, k]
                G[c, 0, k] -= inv[a, k]
    return ok


@njit(cache=True)
def _reduction(cl, G, V, mode):
    """Per-child reduced gradients h (8, R, 3) of the midpoint fluctuation unknowns."""
    if mode == 0:
        B = np.zeros((3, 6))
        for c in range(8):
            for a in range(4):
                n = cl[c, a]
                if n >= 4:
                    for k in range(3):
                        B[k, n - 4] += V[c] * G[c, a, k]
        w, vec = np.linalg.eigh(B.T @ B)
        R = 3
        N = np.ascontiguousarray(vec[:, :3])  # null space: the 3 (near-)zero eigenvalues
        # fix the sign of each basis vector so the result is reproducible across LAPACKs
        for r in range(R):
            big = 0
            for k in range(6):
                if abs(N[k, r]) > abs(N[big, r]) + 1e-12:
                    big = k
            if N[big, r] < 0.0:
                for k in range(6):
                    N[k, r] = -N[k, r]
    else:
        R = 6
        N = np.eye(6)
    h = np.zeros((8, R, 3))
    for c in range(8):
        for a in range(4):
            n = cl[c, a]
            if n >= 4:
                for r in range(R):
                    coef = N[n - 4, r]
                    for k in range(3):
                        h[c, r, k] += coef * G[c, a, k]
    return h


@njit(cache=True)
def _parent_H(m, alpha):
    """Displacement gradient F_P - I with F_P = sqrtm(I + 2 alpha E_m) (symmetric)."""
    H = np.zeros((3, 3))
    if m < 3:
        H[m, m] = 2.0 * alpha / (np.sqrt(1.0 + 2.0 * alpha) + 1.0)   # sqrt(1 + 2a) - 1
    else:
        if m == 3:
            i, j = 1, 2
        elif m == 4:
            i, j = 0, 2
        else:
            i, j = 0, 1
        # block [[1, a], [a, 1]]: sqrt = [[p, s], [s, p]]
        sp = np.sqrt(1.0 + alpha)
        sm = np.sqrt(1.0 - alpha)
        # p - 1 without cancellation: (sp + sm)/2 - 1 = ((sp - 1) + (sm - 1)) / 2
        p1 = 0.5 * (alpha / (sp + 1.0) - alpha / (sm + 1.0))
        s = alpha / (sp + sm)  # = (sp - sm) / 2, since sp^2 - sm^2 = 2 alpha
        H[i, i] = p1
        H[j, j] = p1
        H[i, j] = s
        H[j, i] = s
    return H


@njit(cache=True)
def _child_state(Hp, q, h, c, R, H, eps):
    """Displacement gradient H (3, 3) and Voigt Green strain eps (6,) of child c; returns det F."""
    for i in range(3):
        for k in range(3):
            v = Hp[i, k]
            for r in range(R):
                v += q[r, i] * h[c, r, k]
            H[i, k] = v
    # E = 0.5 (H + H^T + H^T H)
    for a in range(3):
        for b in range(a, 3):
            v = H[a, b] + H[b, a]
            for m in range(3):
                v += H[m, a] * H[m, b]
            v *= 0.5
            if a == b:
                eps[a] = v
            elif a == 1:          # (1, 2)
                eps[3] = 2.0 * v
            elif b == 2:          # (0, 2)
                eps[4] = 2.0 * v
            else:                 # (0, 1)
                eps[5] = 2.0 * v
    f00 = 1.0 + H[0, 0]; f11 = 1.0 + H[1, 1]; f22 = 1.0 + H[2, 2]
    return (f00 * (f11 * f22 - H[1, 2] * H[2, 1])
            - H[0, 1] * (H[1, 0] * f22 - H[1, 2] * H[2, 0])
            + H[0, 2] * (H[1, 0] * H[2, 1] - f11 * H[2, 0]))


@njit(cache=True)
def _energy(Hp, q, h, V, Cc, R, H, eps):
    W = 0.0
    for c in range(8):
        _child_state(Hp, q, h, c, R, H, eps)
        w = 0.0
        for a in range(6):
            s = 0.0
            for b in range(6):
                s += Cc[c, a, b] * eps[b]
            w += eps[a] * s
        W += 0.5 * V[c] * w
    return W


@njit(cache=True)
def _grad_hess(Hp, q, h, V, Cc, R, g, K, want_hess, sig, H, eps, Sv, St, P, Bm, CB):
    """Energy and min det F; gradient g (R, 3); Hessian K (3R, 3R) if want_hess.

    sig (15,): ``[sum_c V_c S_c (Voigt, 6), sum_c V_c P_c (3x3 row-major, 9)]``.
    """
    for r in range(R):
        for i in range(3):
            g[r, i] = 0.0
    if want_hess:
        for a in range(3 * R):
            for b in range(3 * R):
                K[a, b] = 0.0
    for a in range(15):
        sig[a] = 0.0
    W = 0.0
    detmin = np.inf
    for c in range(8):
        det = _child_state(Hp, q, h, c, R, H, eps)
        if det < detmin:
            detmin = det
        Vc = V[c]
        w = 0.0
        for a in range(6):
            s = 0.0
            for b in range(6):
                s += Cc[c, a, b] * eps[b]
            Sv[a] = s
            w += eps[a] * s
            sig[a] += Vc * s
        W += 0.5 * Vc * w
        St[0, 0] = Sv[0]; St[1, 1] = Sv[1]; St[2, 2] = Sv[2]
        St[1, 2] = Sv[3]; St[2, 1] = Sv[3]
        St[0, 2] = Sv[4]; St[2, 0] = Sv[4]
        St[0, 1] = Sv[5]; St[1, 0] = Sv[5]
        # P = F S
        for i in range(3):
            for k in range(3):
                v = St[i, k]
                for m in range(3):
                    v += H[i, m] * St[m, k]
                P[i, k] = v
                sig[6 + 3 * i + k] += Vc * v
        for r in range(R):
            for i in range(3):
                v = 0.0
                for k in range(3):
                    v += P[i, k] * h[c, r, k]
                g[r, i] += Vc * v
        if want_hess:
            # B[(r,i)] = voigt(sym(f_i h_r^T)), f_i = row i of F
            for r in range(R):
                h0 = h[c, r, 0]; h1 = h[c, r, 1]; h2 = h[c, r, 2]
                for i in range(3):
                    f0 = H[i, 0]; f1 = H[i, 1]; f2 = H[i, 2]
                    if i == 0:
                        f0 += 1.0
                    elif i == 1:
                        f1 += 1.0
                    else:
                        f2 += 1.0
                    row = 3 * r + i
                    Bm[row, 0] = f0 * h0
                    Bm[row, 1] = f1 * h1
                    Bm[row, 2] = f2 * h2
                    Bm[row, 3] = f1 * h2 + f2 * h1
                    Bm[row, 4] = f0 * h2 + f2 * h0
                    Bm[row, 5] = f0 * h1 + f1 * h0
            n = 3 * R
            for row in range(n):
                for b in range(6):
                    v = 0.0
                    for a in range(6):
                        v += Cc[c, b, a] * Bm[row, a]
                    CB[row, b] = v
            for r in range(R):
                for s_ in range(r, R):
                    geo = 0.0
                    for k in range(3):
                        for m in range(3):
                            geo += h[c, r, k] * St[k, m] * h[c, s_, m]
                    for i in range(3):
                        ra = 3 * r + i
                        for j in range(3):
                            sb = 3 * s_ + j
                            if sb < ra:
                                continue
                            v = 0.0
                            for a in range(6):
                                v += Bm[ra, a] * CB[sb, a]
                            if i == j:
                                v += geo
                            K[ra, sb] += Vc * v
    if want_hess:
        n = 3 * R
        for a in range(n):
            for b in range(a):
                K[a, b] = K[b, a]
    return W, detmin


@njit(cache=True)
def cholesky_solve(K, shift, rhs, L, out):
    """Solve (K + shift I) out = rhs (n,) by Cholesky; K (n, n) symmetric, L (n, n) scratch; False if not SPD."""
    n = K.shape[0]
    for j in range(n):
        s = K[j, j] + shift
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:
            return False
        d = np.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, n):
            s = K[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / d
    for i in range(n):
        s = rhs[i]
        for k in range(i):
            s -= L[i, k] * out[k]
        out[i] = s / L[i, i]
    for i in range(n - 1, -1, -1):
        s = out[i]
        for k in range(i + 1, n):
            s -= L[k, i] * out[k]
        out[i] = s / L[i, i]
    return True


@njit(cache=True)
def _solve_sample(Hp, h, V, Cc, R, gtol, sig, q, qt, g, K, L, rhs, d, H, eps, Sv, St, P, Bm, CB):
    """Relax the midpoints for parent displacement gradient Hp; sig (15,) as in _grad_hess.

    The remaining arguments are scratch arrays (no allocation per solve). Returns
    ``(converged, n_hessians)``.
    """
    n = 3 * R
    for r in range(R):
        for i in range(3):
            q[r, i] = 0.0
    converged = False
    nh = 0
    W, detmin = _grad_hess(Hp, q, h, V, Cc, R, g, K, False, sig, H, eps, Sv, St, P, Bm, CB)
    for it in range(NEWTON_MAX_ITER + 1):
        gn = 0.0
        for r in range(R):
            for i in range(3):
                if abs(g[r, i]) > gn:
                    gn = abs(g[r, i])
        if gn <= gtol:
            converged = True
            break
        if it == NEWTON_MAX_ITER:
            break
        W, detmin = _grad_hess(Hp, q, h, V, Cc, R, g, K, True, sig, H, eps, Sv, St, P, Bm, CB)
        nh += 1
        for r in range(R):
            for i in range(3):
                rhs[3 * r + i] = -g[r, i]
        tr = 0.0
        for a in range(n):
            tr += abs(K[a, a])
        shift = 0.0
        ok = cholesky_solve(K, shift, rhs, L, d)
        shift = 1e-10 * tr / n
        while not ok and shift < 1e6 * tr:
            ok = cholesky_solve(K, shift, rhs, L, d)
            shift *= 10.0
        if not ok:
            break
        gd = 0.0
        for a in range(n):
            gd -= rhs[a] * d[a]
        # line search; near convergence the energy change is below round-off: take the step
        t = 1.0
        near = gn <= 1e3 * gtol
        accepted = False
        for ls in range(40):
            for r in range(R):
                for i in range(3):
                    qt[r, i] = q[r, i] + t * d[3 * r + i]
            if near:
                accepted = True
                break
            Wt = _energy(Hp, qt, h, V, Cc, R, H, eps)
            if Wt <= W + 1e-4 * t * gd:
                accepted = True
                break
            t *= 0.5
        if not accepted:
            break
        for r in range(R):
            for i in range(3):
                q[r, i] = qt[r, i]
        W, detmin = _grad_hess(Hp, q, h, V, Cc, R, g, K, False, sig, H, eps, Sv, St, P, Bm, CB)
    if not converged:
        # recompute at the final iterate; a stalled solve is accepted when close enough
        W, detmin = _grad_hess(Hp, q, h, V, Cc, R, g, K, False, sig, H, eps, Sv, St, P, Bm, CB)
        gn = 0.0
        for r in range(R):
            for i in range(3):
                if abs(g[r, i]) > gn:
                    gn = abs(g[r, i])
        converged = gn <= gtol * (NEWTON_ACCEPT / NEWTON_RTOL)
    return converged and detmin > 0.0, nh


@njit(cache=True)
def _median3(a, b, c, n):
    if n == 1:
        return a
    if n == 2:
        return 0.5 * (a + b)
    if a > b:
        a, b = b, a
    if b > c:
        b = c
    return a if a > b else b


@njit(cache=True)
def _stress_sample(Hp, acc, VP, smode, out):
    """Parent stress sample (Voigt) from the accumulated sums: <S> (smode 0) or sym(F_P^-1 <P>) (1)."""
    if smode == 0:
        for j in range(6):
            out[j] = acc[j] / VP
        return
    F = np.empty((3, 3))
    Pm = np.empty((3, 3))
    for i in range(3):
        for k in range(3):
            F[i, k] = Hp[i, k] + (1.0 if i == k else 0.0)
            Pm[i, k] = acc[6 + 3 * i + k] / VP
    S = np.linalg.solve(F, Pm)
    out[0] = S[0, 0]
    out[1] = S[1, 1]
    out[2] = S[2, 2]
    out[3] = 0.5 * (S[1, 2] + S[2, 1])
    out[4] = 0.5 * (S[0, 2] + S[2, 0])
    out[5] = 0.5 * (S[0, 1] + S[1, 0])


@njit(cache=True)
def _estimate_parent(X, cl, Cc, alphas, pos_idx, neg_idx, pair_pos, pair_neg, T1, T2, mode,
                     smode, C_out, vr_out, res_out):
    """One parent: returns (n_failed_samples, n_clipped)."""
    G = np.empty((8, 4, 3))
    V = np.empty(8)
    if not _child_geometry(X, cl, G, V):
        for a in range(6):
            for b in range(6):
                C_out[a, b] = np.nan
            for s in range(2):
                vr_out[a, s] = 0.0
            res_out[a] = np.nan
        return alphas.shape[0] * 6, 0
    VP = 0.0
    for c in range(8):
        VP += V[c]
    h = _reduction(cl, G, V, mode)
    R = h.shape[1]
    cmax = 0.0
    for c in range(8):
        for a in range(6):
            if abs(Cc[c, a, a]) > cmax:
                cmax = abs(Cc[c, a, a])
    Aref = VP ** (2.0 / 3.0)
    nal = alphas.shape[0]
    sig = np.empty((6, nal, 6))
    ok = np.zeros((6, nal), dtype=np.bool_)
    s = np.empty(15)
    sv = np.empty(6)
    n = 3 * R
    q = np.empty((R, 3))
    qt = np.empty((R, 3))
    g = np.empty((R, 3))
    K = np.empty((n, n))
    L = np.empty((n, n))
    rhs = np.empty(n)
    d = np.empty(n)
    Hw = np.empty((3, 3))
    eps = np.empty(6)
    Sv = np.empty(6)
    St = np.empty((3, 3))
    Pw = np.empty((3, 3))
    Bm = np.empty((n, 6))
    CB = np.empty((n, 6))
    nfail = 0
    for m in range(6):
        for k in range(nal):
            al = alphas[k]
            Hp = _parent_H(m, al)
            gtol = NEWTON_RTOL * abs(al) * cmax * Aref
            conv, _nh = _solve_sample(Hp, h, V, Cc, R, gtol, s, q, qt, g, K, L, rhs, d,
                                      Hw, eps, Sv, St, Pw, Bm, CB)
            ok[m, k] = conv
            if not conv:
                nfail += 1
            _stress_sample(Hp, s, VP, smode, sv)
            for j in range(6):
                sig[m, k, j] = sv[j]
    # fit
    C = np.zeros((6, 6))
    fit_k = np.full((6, 6), -1, dtype=np.int64)   # sample indices used by the fit of column m
    fit_n = np.zeros(6, dtype=np.int64)
    empty = np.zeros(6, dtype=np.bool_)
    for m in range(6):
        sl = np.empty((3, 6))
        ns = 0
        for p in range(pair_pos.shape[0]):
            kp = pair_pos[p]
            kn = pair_neg[p]
            if ok[m, kp] and ok[m, kn]:
                for j in range(6):
                    sl[ns, j] = (sig[m, kp, j] - sig[m, kn, j]) / (alphas[kp] - alphas[kn])
                fit_k[m, 2 * ns] = kp
                fit_k[m, 2 * ns + 1] = kn
                ns += 1
                if ns == 3:
                    break
        fit_n[m] = 2 * ns
        if ns == 0:
            # secant slopes of the smallest converged samples, in order of |alpha|
            order = np.argsort(np.abs(alphas))
            for kk in range(nal):
                k = order[kk]
                if ok[m, k]:
                    for j in range(6):
                        sl[ns, j] = sig[m, k, j] / alphas[k]
                    fit_k[m, ns] = k
                    ns += 1
                    if ns == 3:
                        break
            fit_n[m] = ns
        if ns == 0:
            empty[m] = True
            for j in range(6):
                v = 0.0
                for c in range(8):
                    v += V[c] * Cc[c, j, m]
                C[j, m] = v / VP
        else:
            for j in range(6):
                C[j, m] = _median3(sl[0, j], sl[1, j] if ns > 1 else 0.0,
                                   sl[2, j] if ns > 2 else 0.0, ns)
    # symmetrise, make SPD
    for a in range(6):
        for b in range(a + 1, 6):
            v = 0.5 * (C[a, b] + C[b, a])
            C[a, b] = v
            C[b, a] = v
    w, vec = np.linalg.eigh(C)
    floor = SPD_FLOOR * w[5]
    nclip = 0
    for a in range(6):
        if not w[a] > floor:
            nclip += 1
    if nclip > 0:
        if not floor > 0.0:
            floor = SPD_FLOOR * max(abs(w[0]), abs(w[5]), 1e-300)
        for a in range(6):
            if not w[a] > floor:
                w[a] = floor
        for a in range(6):
            for b in range(6):
                v = 0.0
                for k in range(6):
                    v += vec[a, k] * w[k] * vec[b, k]
                C[a, b] = v
        for a in range(6):
            for b in range(a + 1, 6):
                v = 0.5 * (C[a, b] + C[b, a])
                C[a, b] = v
                C[b, a] = v
    cP = 0.0
    for a in range(6):
        if abs(C[a, a]) > cP:
            cP = abs(C[a, a])
    # valid ranges
    for m in range(6):
        for side in range(2):
            idx = neg_idx if side == 0 else pos_idx
            bound = -np.inf if side == 0 else np.inf
            if empty[m]:
                bound = 0.0
            else:
                last = 0.0
                for kk in range(idx.shape[0]):
                    k = idx[kk]
                    al = alphas[k]
                    passed = ok[m, k]
                    if passed:
                        for j in range(6):
                            pred = al * C[j, m]
                            err = abs(pred - sig[m, k, j])
                            if not (err < T1 * abs(pred) or err < T2 * abs(al) * cP):
                                passed = False
                                break
                    if not passed:
                        bound = last
                        break
                    last = al
            vr_out[m, side] = bound
        # relative rms over the fit's samples, final C
        acc = 0.0
        nf = fit_n[m]
        for f in range(nf):
            k = fit_k[m, f]
            al = alphas[k]
            num = 0.0
            den = 0.0
            for j in range(6):
                pred = al * C[j, m]
                num += (pred - sig[m, k, j]) ** 2
                den += pred * pred
            acc += num / den if den > 0.0 else 0.0
        res_out[m] = np.sqrt(acc / nf) if nf > 0 else np.nan
    for a in range(6):
        for b in range(6):
            C_out[a, b] = C[a, b]
    return nfail, nclip


@njit(parallel=True, cache=True)
def _estimate_chunk(X, cl, Cc, alphas, pos_idx, neg_idx, pair_pos, pair_neg, T1, T2, mode,
                    smode, C_out, vr_out, res_out, nfail_out, nclip_out):
    for p in prange(X.shape[0]):
        nf, nc = _estimate_parent(X[p], cl[p], Cc[p], alphas, pos_idx, neg_idx, pair_pos, pair_neg,
                                  T1, T2, mode, smode, C_out[p], vr_out[p], res_out[p])
        nfail_out[p] = nf
        nclip_out[p] = nc


# --------------------------------------------------------------------------- Python API

def child_rest_volumes(fine_rest, child_local):
    """Rest volumes (P, 8) of the children, m^3 (positive for positively oriented children)."""
    X = np.asarray(fine_rest, dtype=np.float64)
    cl = np.asarray(child_local, dtype=np.int64)
    P = X.shape[0]
    pts = X[np.arange(P)[:, None, None], cl]           # (P, 8, 4, 3)
    D = pts[:, :, 1:, :] - pts[:, :, :1, :]            # rows are edges
    return np.linalg.det(D) / 6.0


def reuss_voigt_bounds(child_C, child_volumes):
    """Voigt (volume-averaged ``C``) and Reuss (inverse of the volume-averaged compliance) bounds.

    ``child_C`` (..., 8, 6, 6) Pa, ``child_volumes`` (..., 8). Returns ``(C_voigt, C_reuss)``,
    each (..., 6, 6).
    """
    Cc = np.asarray(child_C, dtype=np.float64)
    w = np.asarray(child_volumes, dtype=np.float64)
    w = w / w.sum(axis=-1, keepdims=True)
    C_voigt = np.einsum("...c,...cij->...ij", w, Cc)
    S_avg = np.einsum("...c,...cij->...ij", w, np.linalg.inv(Cc))
    C_reuss = np.linalg.inv(S_avg)
    return C_voigt, C_reuss


def _alpha_tables(alphas):
    a = np.asarray(alphas, dtype=np.float64).ravel()
    if a.size == 0 or not np.all(np.isfinite(a)):
        raise ValueError("alphas must be a non-empty array of finite numbers")
    if np.any(a == 0.0) or len(np.unique(a)) != a.size:
        raise ValueError("alphas must be nonzero and distinct")
    if np.any(a <= -0.5) or np.any(a >= 1.0):
        raise ValueError("alphas must lie in (-0.5, 1) so that I + 2 alpha e_m stays positive definite")
    pos = np.flatnonzero(a > 0)
    pos = pos[np.argsort(a[pos])]                      # ascending
    neg = np.flatnonzero(a < 0)
    neg = neg[np.argsort(-a[neg])]                     # towards -inf
    lookup = {float(v): i for i, v in enumerate(a)}
    pp, pn = [], []
    for k in pos:
        j = lookup.get(-float(a[k]))
        if j is not None:
            pp.append(k)
            pn.append(j)

    def as_i(x):
        return np.asarray(x, dtype=np.int64)

    return a, as_i(pos), as_i(neg), as_i(pp), as_i(pn)


def estimate_level(fine_rest, child_local, child_C, alphas=DEFAULT_ALPHAS, T1=1e-2, T2=1e-4,
                   progress=None, relax="mean_strain", stress="mean_pk2"):
    """Estimate each parent's 6x6 ``C`` and valid ranges from its 8 children (METHOD.md section 2).

    Parameters
    ----------
    fine_rest : (P, 10, 3) float64
        Rest positions (m) of each parent's local vertices ``[v0..v3, m4..m9]``.
    child_local : (P, 8, 4) int
        Each parent's 8 children in local ids 0..9, positively oriented.
    child_C : (P, 8, 6, 6) float64
        The children's elasticity matrices, Pa.
    alphas : 1-D array
        Sampled magnitudes of each Voigt basis strain (nonzero, in (-0.5, 1); include both signs of
        the small ones: the fit uses central slopes).
    T1, T2 : float
        Relative and (scale-free, see the module docs) absolute thresholds of the valid range.
    progress : callable(n_done, n_total) or None
        Called after each chunk of ``CHUNK`` parents.
    relax : "mean_strain" (default) or "free"
        Midpoint relaxation: under the mean-strain constraint, or with only the corners fixed
        (the paper's literal reading, which does not give back a homogeneous material).
    stress : "mean_pk2" (default) or "energy"
        Stress sample: volume average of the children's ``S``, or ``sym(F_P^-1 <P>)``.

    Returns
    -------
    EstimateResult

    """
    X = np.ascontiguousarray(fine_rest, dtype=np.float64)
    cl = np.ascontiguousarray(child_local, dtype=np.int64)
    Cc = np.ascontiguousarray(child_C, dtype=np.float64)
    if X.ndim != 3 or X.shape[1:] != (10, 3):
        raise ValueError(f"fine_rest must have shape (P, 10, 3), got {X.shape}")
    P = X.shape[0]
    if cl.shape != (P, 8, 4):
        raise ValueError(f"child_local must have shape ({P}, 8, 4), got {cl.shape}")
    if Cc.shape != (P, 8, 6, 6):
        raise ValueError(f"child_C must have shape ({P}, 8, 6, 6), got {Cc.shape}")
    if relax not in _RELAX_MODES:
        raise ValueError(f"relax must be one of {sorted(_RELAX_MODES)}, got {relax!r}")
    if P and (cl.min() < 0 or cl.max() > 9):
        raise ValueError("child_local holds ids outside 0..9")
    if not np.all(np.isfinite(X)) or not np.all(np.isfinite(Cc)):
        raise ValueError("fine_rest and child_C must be finite")
    if P:
        vols = child_rest_volumes(X, cl)
        if not np.all(vols > 0.0):
            bad = int(np.argwhere(~(vols > 0.0))[0, 0])
            raise ValueError(f"parent {bad}: children must be positively oriented with positive volume")
    a, pos, neg, pp, pn = _alpha_tables(alphas)
    if stress not in _STRESS_MODES:
        raise ValueError(f"stress must be one of {sorted(_STRESS_MODES)}, got {stress!r}")
    mode = _RELAX_MODES[relax]
    smode = _STRESS_MODES[stress]
    C = np.empty((P, 6, 6))
    vr = np.empty((P, 6, 2))
    res = np.empty((P, 6))
    nfail = np.zeros(P, dtype=np.int64)
    nclip = np.zeros(P, dtype=np.int64)
    for s in range(0, P, CHUNK):
        e = min(P, s + CHUNK)
        _estimate_chunk(X[s:e], cl[s:e], Cc[s:e], a, pos, neg, pp, pn, float(T1), float(T2), mode,
                        smode, C[s:e], vr[s:e], res[s:e], nfail[s:e], nclip[s:e])
        if progress is not None:
            progress(e, P)
    return EstimateResult(C=C, valid_range=vr, fit_residual=res,
                          n_newton_fail=nfail.astype(np.int32), n_clipped=nclip.astype(np.int32))


def leaf_ancestors(level_offsets, tet_parent):
    """Ancestor of every leaf at every level: ``(L, nL)`` int64 global tet ids (row L-1: the leaves)."""
    offs = np.asarray(level_offsets, dtype=np.int64)
    L = len(offs) - 1
    rows = [np.arange(offs[L - 1], offs[L], dtype=np.int64)]
    for _ in range(L - 1):
        rows.append(np.asarray(tet_parent, dtype=np.int64)[rows[-1]])
    return np.stack(rows[::-1]) if rows[0].size else np.zeros((L, 0), dtype=np.int64)


def bounds_gap(level_offsets, tet_parent, tets, C, volumes):
    """How far a tet's ``C`` may be from what its leaves do: the width of their Voigt-Reuss interval.

    For every tet, ``C_V`` (volume average of the leaves' ``C``) and ``C_R`` (inverse of their
    volume-averaged compliance) bound, in the energy sense, the stiffness of *any* boundary
    condition or homogenisation of the material they cover; the gap is the largest generalised
    eigenvalue of ``(C_V - C_R, C)``: the most, relative to the tet's own strain energy
    ``eps^T C eps``, by which the leaves' admissible responses spread. 0 on leaves and where all
    the leaves are one material; ~(ln ratio)^2 / 12 for a smooth gradient of modulus ratio
    ``ratio`` across the patch; of order the contrast for layers or an interface in it, where no
    constant-strain coarse tet can stand for its leaves in every load (layers: stiff along, soft
    across).

    The leaves are those of the tet's *patch*: the tet and every tet of its level sharing a vertex
    with it (weighted by how many vertices they share). A tet beside an interface then counts
    too: the strain concentrates and changes across a layer or around an inclusion within a
    tet's width, and a coarse tet there cannot follow it even when its own leaves are one
    material (measured: a soft layer one level-1 tet thick between stiff ones, pinned at level
    1, gives 0.64 of the finest level's displacement). The patches grade the front: the
    finest tets line the interfaces, each coarser level one of its tet widths further out.

    level_offsets (L+1,), tet_parent (T,), tets (T, 4) vertex ids, C (T, 6, 6) Pa (SPD),
    volumes (T,) m^3.
    Returns (T,) float64, dimensionless, >= 0.
    """
    offs = np.asarray(level_offsets, dtype=np.int64)
    C = np.asarray(C, dtype=np.float64)
    T = len(C)
    gap = np.zeros(T)
    anc = leaf_ancestors(offs, tet_parent)
    if anc.shape[1] == 0 or len(offs) < 3:
        return gap
    leaves = anc[-1]
    w = np.asarray(volumes, dtype=np.float64)[leaves]
    C_leaf = C[leaves].reshape(-1, 36)
    S_leaf = np.linalg.inv(C[leaves]).reshape(-1, 36)
    for lev in range(len(offs) - 2):
        lo, n = int(offs[lev]), int(offs[lev + 1] - offs[lev])
        idx = anc[lev] - lo
        wsum = np.bincount(idx, weights=w, minlength=n)
        CV = np.stack([np.bincount(idx, weights=w * C_leaf[:, j], minlength=n) for j in range(36)], axis=1)
        SR = np.stack([np.bincount(idx, weights=w * S_leaf[:, j], minlength=n) for j in range(36)], axis=1)
        # patch sums: each vertex gathers its tets' sums, each tet its 4 vertices'
        corners = np.asarray(tets[lo:lo + n], dtype=np.int64)
        uniq, local = np.unique(corners.reshape(-1), return_inverse=True)
        local = local.reshape(n, 4)
        rows = np.repeat(np.arange(n), 4)

        def patch(a):
            at_vertex = np.zeros((len(uniq),) + a.shape[1:])
            np.add.at(at_vertex, local.reshape(-1), a[rows])
            return at_vertex[local].sum(axis=1)

        wsum, CV, SR = patch(wsum), patch(CV), patch(SR)
        CV = CV.reshape(n, 6, 6) / wsum[:, None, None]
        CR = np.linalg.inv(SR.reshape(n, 6, 6) / wsum[:, None, None])
        D = CV - CR
        D = 0.5 * (D + np.swapaxes(D, 1, 2))
        Lc = np.linalg.cholesky(C[lo:lo + n])
        X = np.linalg.solve(Lc, D)                           # L^-1 D
        M = np.linalg.solve(Lc, np.swapaxes(X, 1, 2))        # L^-1 D L^-T (D symmetric)
        M = 0.5 * (M + np.swapaxes(M, 1, 2))
        # a one-material patch gives D = 0 up to rounding: clamp the round-off below zero away
        gap[lo:lo + n] = np.maximum(np.linalg.eigvalsh(M)[:, -1], 0.0)
    return gap
