import numpy as np
import pytest

from tet_adaptive_ros.embedding import barycentric, embed_hierarchy, locate_points
from tet_adaptive_ros.errors import InputError
from tet_adaptive_ros.mesh import box_tets, tet_volumes


def test_barycentric_reproduces_points():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(50, 4, 3))
    p = rng.normal(size=(50, 3))
    b = barycentric(p, x)
    np.testing.assert_allclose(b.sum(1), 1.0)
    np.testing.assert_allclose(np.einsum("ri,rid->rd", b, x), p, atol=1e-9)


def test_locate_recovers_barycentrics():
    v, t = box_tets((0.4, 0.1, 0.1), (16, 4, 4))
    rng = np.random.default_rng(1)
    tid = rng.integers(0, len(t), size=2000)
    bary = rng.dirichlet(np.ones(4), size=2000)
    pts = np.einsum("ri,rid->rd", bary, v[t[tid]])
    got_t, got_b = locate_points(pts, v, t)
    assert got_t.dtype == np.int32 and got_b.shape == (2000, 4)
    interior = bary.min(1) > 1e-6                     # else the point is on a shared face
    np.testing.assert_array_equal(got_t[interior], tid[interior])
    np.testing.assert_allclose(got_b[interior], bary[interior], atol=1e-9)
    np.testing.assert_allclose(np.einsum("ri,rid->rd", got_b, v[t[got_t]]), pts, atol=1e-12)
    assert got_b.min() >= -1e-9
    # Vertices and points on faces are found too.
    got_t, got_b = locate_points(v, v, t)
    assert got_b.min() >= 0.0
    np.testing.assert_allclose(np.einsum("ri,rid->rd", got_b, v[t[got_t]]), v, atol=1e-12)


def test_points_outside_raise():
    v, t = box_tets((1.0, 1.0, 1.0), (2, 2, 2))
    pts = np.array([[0.5, 0.5, 0.5], [1.5, 0.5, 0.5], [0.5, 0.5, -0.01]])
    with pytest.raises(InputError, match="2 of 3 points lie outside the solid"):
        locate_points(pts, v, t)
    # Within the tolerance (1e-6 of the diagonal) is accepted.
    tid, b = locate_points(np.array([[1.0 + 1e-8, 0.5, 0.5]]), v, t)
    assert b.min() > -1e-6


def _subdivide(v, t):
    """Plain 8-subdivision (local numbering of ARCHITECTURE.md, diagonal m5-m8)."""
    edges = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]])
    e = np.sort(t[:, edges].reshape(-1, 2), axis=1)
    uniq, inv = np.unique(e, axis=0, return_inverse=True)
    mids = len(v) + inv.reshape(-1, 6)
    nv = np.concatenate([v, v[uniq].mean(axis=1)])
    loc = np.concatenate([t, mids], axis=1)                  # local ids 0..9
    child_local = np.array([[0, 4, 5, 6], [4, 1, 7, 8], [5, 7, 2, 9], [6, 8, 9, 3],
                            [5, 8, 4, 6], [5, 8, 6, 9], [5, 8, 9, 7], [5, 8, 7, 4]])
    kids = loc[:, child_local].reshape(-1, 4)
    neg = tet_volumes(nv, kids) < 0
    kids[neg] = kids[neg][:, [1, 0, 2, 3]]
    return nv, kids


def test_embed_hierarchy():
    v0, t0 = box_tets((0.2, 0.1, 0.1), (2, 1, 1))
    v1, t1 = _subdivide(v0, t0)
    v2, t2 = _subdivide(v1, t1)
    tets = np.concatenate([t0, t1, t2]).astype(np.int32)
    offs = np.array([0, len(t0), len(t0) + len(t1), len(tets)], dtype=np.int64)
    children = np.full((len(tets), 8), -1, dtype=np.int32)
    children[:offs[2]] = offs[1] + np.arange(offs[2] * 8).reshape(-1, 8)
    rng = np.random.default_rng(2)
    pts = rng.uniform([0, 0, 0], [0.2, 0.1, 0.1], size=(500, 3))
    pts = np.concatenate([pts, v0])                         # corners lie on many faces
    rt, rb = embed_hierarchy(pts, v2, tets, offs, children)
    assert rt.shape == (len(pts), 3) and rb.shape == (len(pts), 3, 4)
    assert rb.min() >= -1e-9
    for lev in range(3):
        assert np.all((rt[:, lev] >= offs[lev]) & (rt[:, lev] < offs[lev + 1]))
        np.testing.assert_allclose(np.einsum("ri,rid->rd", rb[:, lev], v2[tets[rt[:, lev]]]),
                                   pts, atol=1e-12)
    for lev in range(2):
        assert np.all(np.any(children[rt[:, lev]] == rt[:, lev + 1, None], axis=1))
    with pytest.raises(InputError, match="tet_children"):
        embed_hierarchy(pts, v2, tets, offs, np.full_like(children, -1))
