"""Bottom-up estimation of C and valid ranges (tet_adaptive_ros.estimate, METHOD.md section 2)."""

import numpy as np
import pytest

from tet_adaptive_ros import estimate as est
from tet_adaptive_ros.estimate import (DEFAULT_ALPHAS, child_rest_volumes, estimate_level,
                                       reuss_voigt_bounds)
from tet_adaptive_ros.material import isotropic_C

EDGES = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
OPPOSITE = {4: 9, 9: 4, 5: 8, 8: 5, 6: 7, 7: 6}


def subdivide(corners):
    """Local rest positions (10, 3) and the 8 children (8, 4) of a positively oriented tet.

    Corner tets first, then the octahedron cut along its shortest diagonal; every child is made
    positively oriented. Independent of tree.py on purpose.
    """
    c = np.asarray(corners, dtype=np.float64)
    X = np.vstack([c] + [0.5 * (c[a] + c[b]) for a, b in EDGES])
    kids = [[0, 4, 5, 6], [4, 1, 7, 8], [5, 7, 2, 9], [6, 8, 9, 3]]
    a, b = min([(4, 9), (5, 8), (6, 7)], key=lambda d: np.linalg.norm(X[d[0]] - X[d[1]]))
    ring = [v for v in range(4, 10) if v not in (a, b)]
    r0, r2 = ring[0], OPPOSITE[ring[0]]
    r1, r3 = [v for v in ring if v not in (r0, r2)]
    cyc = [r0, r1, r2, r3]
    kids += [[a, b, cyc[i], cyc[(i + 1) % 4]] for i in range(4)]
    out = []
    for t in kids:
        if np.linalg.det(np.array([X[t[k]] - X[t[0]] for k in (1, 2, 3)])) < 0:
            t = [t[0], t[2], t[1], t[3]]
        out.append(t)
    return X, np.array(out, dtype=np.int32)


REGULAR = np.array([[0, 0, 0], [1, 0, 0], [0.5, np.sqrt(3) / 2, 0],
                    [0.5, np.sqrt(3) / 6, np.sqrt(2 / 3)]]) * 0.1 + [0.3, -0.2, 1.0]
KUHN = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [1, 1, 1.0]]) * 0.05
PARENTS = {"regular": REGULAR, "kuhn": KUHN}


def batch(corners, child_C):
    """Stack one parent geometry P times for child_C (P, 8, 6, 6)."""
    X, cl = subdivide(corners)
    P = child_C.shape[0]
    return np.repeat(X[None], P, 0), np.repeat(cl[None], P, 0), child_C


def two_phase_layouts(corners, rng):
    """Boolean (L, 8) stiff masks: corners vs octahedron, plane splits, random assignments."""
    X, cl = subdivide(corners)
    centroids = X[cl].mean(axis=1)
    masks = [np.arange(8) < 4, np.arange(8) >= 4]
    for normal in ([1, 0, 0], [0, 1, 1], [1, -1, 0.5]):
        d = centroids @ np.asarray(normal, float)
        masks.append(d > np.median(d))
    while len(masks) < 11:
        m = rng.random(8) < 0.5
        if 0 < m.sum() < 8:
            masks.append(m)
    return np.array(masks)


def two_phase_C(masks, E_stiff=1e7, E_soft=1e5, nu=0.3):
    return isotropic_C(np.where(masks, E_stiff, E_soft), np.full(masks.shape, nu))


def assert_spd_symmetric(C):
    assert np.array_equal(C, np.swapaxes(C, -1, -2))
    assert np.all(np.linalg.eigvalsh(C) > 0.0)


def test_subdivide_helper_tiles_the_parent():
    for corners in PARENTS.values():
        X, cl = subdivide(corners)
        vols = child_rest_volumes(X[None], cl[None])[0]
        V = np.linalg.det(corners[1:] - corners[0]) / 6.0
        assert V > 0 and np.all(vols > 0)
        assert vols.sum() == pytest.approx(V, rel=1e-12)


@pytest.mark.parametrize("youngs,poisson", [(1e6, 0.3), (5e3, 0.45)])
@pytest.mark.parametrize("shape", sorted(PARENTS))
def test_homogeneous_children_give_back_their_C(shape, youngs, poisson):
    C0 = isotropic_C(youngs, poisson)
    X, cl, Cc = batch(PARENTS[shape], np.broadcast_to(C0, (1, 8, 6, 6)).copy())
    r = estimate_level(X, cl, Cc)
    assert np.linalg.norm(r.C[0] - C0) / np.linalg.norm(C0) < 1e-6
    assert_spd_symmetric(r.C)
    assert np.all(r.valid_range[..., 0] == -np.inf)
    assert np.all(r.valid_range[..., 1] == np.inf)
    assert r.n_newton_fail[0] == 0 and r.n_clipped[0] == 0
    assert np.all(r.fit_residual < 1e-9)


def test_free_midpoints_are_too_soft():
    """The paper's literal reading (only corners fixed) does not give back a homogeneous C."""
    C0 = isotropic_C(1e6, 0.3)
    X, cl, Cc = batch(REGULAR, np.broadcast_to(C0, (1, 8, 6, 6)).copy())
    r = estimate_level(X, cl, Cc, relax="free")
    assert np.linalg.norm(r.C[0] - C0) / np.linalg.norm(C0) > 0.1
    assert np.all(np.diag(r.C[0]) < np.diag(C0))
    assert np.all(np.isfinite(r.valid_range))


@pytest.mark.parametrize("shape", sorted(PARENTS))
def test_two_phase_between_reuss_and_voigt(shape):
    rng = np.random.default_rng(7)
    masks = two_phase_layouts(PARENTS[shape], rng)
    X, cl, Cc = batch(PARENTS[shape], two_phase_C(masks))
    r = estimate_level(X, cl, Cc)
    C_voigt, C_reuss = reuss_voigt_bounds(Cc, child_rest_volumes(X, cl))
    assert_spd_symmetric(r.C)
    assert np.all(r.n_clipped == 0)
    e = rng.normal(size=(100, 6))
    for p in range(len(masks)):
        w = np.einsum("ki,ij,kj->k", e, r.C[p], e)
        wv = np.einsum("ki,ij,kj->k", e, C_voigt[p], e)
        wr = np.einsum("ki,ij,kj->k", e, C_reuss[p], e)
        assert np.all(wr <= w * (1 + 1e-9)), p
        assert np.all(w <= wv * (1 + 1e-9)), p
        if p < 2:
            # corners vs octahedron: the corner tets' integral of grad(phi_m) is 1/3 of the
            # parent's for every midpoint, so the affine state is already the equilibrium under
            # the mean-strain constraint: exactly Voigt and exactly linear (documented limit)
            np.testing.assert_allclose(r.C[p], C_voigt[p], rtol=1e-9, atol=1e-9 * np.abs(C_voigt[p]).max())
            assert np.all(np.isinf(r.valid_range[p])), p
            continue
        # strictly inside: the relaxation does something, and it is not a Reuss material
        assert np.all(w < wv * (1 - 1e-3)) and np.all(w > wr * (1 + 1e-3)), p
        # inhomogeneity makes the response nonlinear: some range is finite
        assert np.any(np.isfinite(r.valid_range[p])), p
    # ranges contain 0 and are ordered
    assert np.all(r.valid_range[..., 0] < 0) and np.all(r.valid_range[..., 1] > 0)


def test_valid_range_shrinks_with_T1():
    masks = two_phase_layouts(KUHN, np.random.default_rng(3))
    X, cl, Cc = batch(KUHN, two_phase_C(masks))
    loose = estimate_level(X, cl, Cc, T1=1e-2)
    tight = estimate_level(X, cl, Cc, T1=1e-4)
    np.testing.assert_array_equal(loose.C, tight.C)          # the fit does not depend on T1
    wl = loose.valid_range[..., 1] - loose.valid_range[..., 0]
    wt = tight.valid_range[..., 1] - tight.valid_range[..., 0]
    assert np.all(tight.valid_range[..., 0] >= loose.valid_range[..., 0])
    assert np.all(tight.valid_range[..., 1] <= loose.valid_range[..., 1])
    assert np.any(wt < wl)


def test_scale_free():
    """E = 1e3 and E = 1e9 (same contrast) give the same ranges and C up to the scale."""
    masks = two_phase_layouts(REGULAR, np.random.default_rng(5))
    X, cl, Cc = batch(REGULAR, two_phase_C(masks, 1e2, 1.0))
    lo = estimate_level(X, cl, Cc * 1e3)
    hi = estimate_level(X, cl, Cc * 1e9)
    np.testing.assert_allclose(hi.C / 1e9, lo.C / 1e3, rtol=1e-7, atol=1e-7 * np.abs(lo.C).max() / 1e3)
    np.testing.assert_array_equal(lo.valid_range, hi.valid_range)


def test_deterministic_and_progress(monkeypatch):
    masks = two_phase_layouts(KUHN, np.random.default_rng(11))
    X, cl, Cc = batch(KUHN, two_phase_C(masks))
    calls = []
    monkeypatch.setattr(est, "CHUNK", 4)
    a = estimate_level(X, cl, Cc, progress=lambda n, t: calls.append((n, t)))
    b = estimate_level(X, cl, Cc)
    assert calls == [(4, 11), (8, 11), (11, 11)]
    for f in ("C", "valid_range", "fit_residual", "n_newton_fail", "n_clipped"):
        x, y = getattr(a, f), getattr(b, f)
        assert x.tobytes() == y.tobytes(), f
    assert a.n_newton_fail.dtype == np.int32 and a.C.shape == (11, 6, 6)
    assert a.valid_range.shape == (11, 6, 2) and a.fit_residual.shape == (11, 6)


def test_bounds_helper_homogeneous_and_order():
    C0 = isotropic_C(2e6, 0.25)
    Cv, Cr = reuss_voigt_bounds(np.broadcast_to(C0, (8, 6, 6)), np.linspace(1, 2, 8))
    np.testing.assert_allclose(Cv, C0, rtol=1e-12)
    np.testing.assert_allclose(Cr, C0, rtol=1e-10, atol=1e-6)
    masks = two_phase_layouts(REGULAR, np.random.default_rng(0))
    Cv, Cr = reuss_voigt_bounds(two_phase_C(masks), np.ones(masks.shape))
    assert np.all(np.linalg.eigvalsh(Cv - Cr) > -1e-6 * np.abs(Cv).max())


def test_input_validation():
    C0 = isotropic_C(1e6, 0.3)
    X, cl, Cc = batch(KUHN, np.broadcast_to(C0, (1, 8, 6, 6)).copy())
    with pytest.raises(ValueError):
        estimate_level(X[:, :9], cl, Cc)
    flipped = cl.copy()
    flipped[0, 0, [1, 2]] = flipped[0, 0, [2, 1]]
    with pytest.raises(ValueError, match="oriented"):
        estimate_level(X, flipped, Cc)
    with pytest.raises(ValueError):
        estimate_level(X, cl, Cc, alphas=[0.0, 1e-3])
    with pytest.raises(ValueError):
        estimate_level(X, cl, Cc, relax="nope")
    r = estimate_level(X[:0], cl[:0], Cc[:0])
    assert r.C.shape == (0, 6, 6)
    assert DEFAULT_ALPHAS.size == 18 and np.all(np.diff(DEFAULT_ALPHAS) > 0)
