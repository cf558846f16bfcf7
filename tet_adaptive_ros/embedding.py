"""Embedding of render vertices in the tets of every level.

Each render vertex gets, per level, the tet that holds it and its barycentric coordinates
there, so the simulator can move the render mesh with any level's deformation:
``x = sum_i bary_i * x_{tet_i}``.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .errors import InputError

#: Barycentric coordinates above ``-BARY_TOL`` count as inside; tiny negatives are clamped.
BARY_TOL = 1e-9
#: Points farther than this fraction of the bbox diagonal outside every tet are rejected.
OUTSIDE_TOL = 1e-6
# Candidate (point, tet) pairs evaluated at once; bounds memory to ~100 MB.
_PAIRS_PER_CHUNK = 250_000


def _bary_and_dist(points, x):
    """Return the barycentrics of points in tets and the points' distances to the face planes.

    Barycentrics (..., 4) of points (..., 3) in tets x (..., 4, 3), and the signed
    distances (..., 4) in m of the points to the 4 face planes (positive inside).
    """
    e1, e2, e3 = (x[..., i, :] - x[..., 0, :] for i in (1, 2, 3))
    c23, c31, c12 = np.cross(e2, e3), np.cross(e3, e1), np.cross(e1, e2)
    det = np.einsum("...i,...i->...", e1, c23)
    d = points - x[..., 0, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / det
        l1 = np.einsum("...i,...i->...", d, c23) * inv
        l2 = np.einsum("...i,...i->...", d, c31) * inv
        l3 = np.einsum("...i,...i->...", d, c12) * inv
        bary = np.stack([1.0 - l1 - l2 - l3, l1, l2, l3], axis=-1)
        # |grad bary_i| = |face normal_i| / |det| = 1 / height_i.
        gnorm = np.stack([np.linalg.norm(c23 + c31 + c12, axis=-1), np.linalg.norm(c23, axis=-1),
                          np.linalg.norm(c31, axis=-1), np.linalg.norm(c12, axis=-1)], axis=-1)
        dist = bary * (np.abs(det)[..., None] / gnorm)
    # Degenerate tets never contain anything.
    bad = ~np.isfinite(bary).all(axis=-1)
    bary[bad] = -np.inf
    dist[bad] = -np.inf
    return bary, dist


def barycentric(points, tet_vertices):
    """Barycentric coordinates (R, 4) of points (R, 3) in the tets tet_vertices (R, 4, 3).

    Coordinates sum to 1 and reproduce the point: ``points = sum_i bary[:, i] * tet[:, i]``.
    """
    p = np.asarray(points, dtype=np.float64)
    x = np.asarray(tet_vertices, dtype=np.float64)
    if p.shape[-1] != 3 or x.shape[-2:] != (4, 3) or x.shape[:-2] != p.shape[:-1]:
        raise InputError(f"barycentric: points {p.shape} and tet_vertices {x.shape} do not "
                         f"match (expected (R, 3) and (R, 4, 3))")
    return _bary_and_dist(p, x)[0]


def _clamp(bary):
    """Set tiny negatives (> -BARY_TOL) to 0 and renormalise those rows only."""
    tiny = (bary < 0) & (bary > -BARY_TOL)
    rows = tiny.any(axis=1)
    if np.any(rows):
        b = bary[rows]
        b[tiny[rows]] = 0.0
        bary[rows] = b / b.sum(axis=1, keepdims=True)
    return bary


def _check_mesh(vertices, tets):
    v = np.asarray(vertices, dtype=np.float64)
    t = np.asarray(tets)
    if v.ndim != 2 or v.shape[1] != 3:
        raise InputError(f"vertices must have shape (V, 3), got {v.shape}")
    if t.ndim != 2 or t.shape[1] != 4 or len(t) == 0:
        raise InputError(f"tets must have shape (T, 4) with T > 0, got {t.shape}")
    if t.min() < 0 or t.max() >= len(v):
        raise InputError(f"tets reference vertices outside 0..{len(v) - 1}")
    return v, t.astype(np.int64)


def locate_points(points, vertices, tets):
    """Find the tet holding each point.

    ``points`` (R, 3) m, ``vertices`` (V, 3) m, ``tets`` (T, 4) positively oriented.
    Returns ``tet_ids`` (R,) int32 (rows of ``tets``) and ``bary`` (R, 4) float64. The tet
    chosen is the one maximising the smallest barycentric coordinate among k nearest tets
    (by centroid; k grows until a containing tet is found or no farther tet can contain the
    point). Points up to 1e-6 of the bbox diagonal outside the solid go to the nearest tet
    (slightly negative coordinates, still exact); points farther out raise ``InputError``.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputError(f"points must have shape (R, 3), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise InputError("points contain NaN or infinite coordinates")
    v, t = _check_mesh(vertices, tets)
    R, T = len(p), len(t)
    tet_ids = np.full(R, -1, dtype=np.int64)
    bary = np.zeros((R, 4))
    if R == 0:
        return tet_ids.astype(np.int32), bary
    x = v[t]                                                    # (T, 4, 3)
    centroids = x.mean(axis=1)
    # No tet farther than its circumscribing radius (about the centroid) can hold a point.
    reach = float(np.max(np.linalg.norm(x - centroids[:, None], axis=-1)))
    tol = OUTSIDE_TOL * float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))
    tree = cKDTree(centroids)

    pending = np.arange(R)
    k = min(8, T)
    outside = []
    while len(pending):
        step = max(1, _PAIRS_PER_CHUNK // k)
        still = []
        for s in range(0, len(pending), step):
            idx = pending[s:s + step]
            dd, cand = tree.query(p[idx], k=k)
            dd, cand = dd.reshape(len(idx), k), cand.reshape(len(idx), k)
            b, dist = _bary_and_dist(p[idx, None, :], x[cand])     # (n, k, 4)
            score = b.min(axis=-1)
            best = np.argmax(score, axis=1)
            rows = np.arange(len(idx))
            inside = score[rows, best] >= -BARY_TOL
            exhausted = (k == T) | (dd[:, -1] > reach + tol)
            # Outside every candidate and no farther tet can help: take the nearest tet
            # if within tolerance, else report.
            final = ~inside & exhausted
            dscore = dist.min(axis=-1)
            dbest = np.argmax(dscore, axis=1)
            near = final & (dscore[rows, dbest] >= -tol)
            pick = np.where(inside, best, dbest)
            done = inside | near
            tet_ids[idx[done]] = cand[rows, pick][done]
            bary[idx[done]] = b[rows, pick][done]
            outside.append(idx[final & ~near])
            still.append(idx[~inside & ~exhausted])
        pending = np.concatenate(still)
        k = min(4 * k, T)
    outside = np.concatenate(outside)
    if len(outside):
        first = int(np.min(outside))
        raise InputError(f"{len(outside)} of {R} points lie outside the solid (more than "
                         f"{tol:.3g} m from every tet; first: point {first} at "
                         f"{np.round(p[first], 6).tolist()})")
    return tet_ids.astype(np.int32), _clamp(bary)


def embed_hierarchy(points, rest_positions, tets, level_offsets, tet_children,
                    tet_neighbors=None):
    """Embed points in every level of a tet hierarchy.

    ``points`` (R, 3) m; ``rest_positions`` (V, 3) m; ``tets`` (T, 4) int32 of all levels
    concatenated with ``level_offsets`` (L+1,) int64; ``tet_children`` (T, 8) int32 global
    child ids (-1 on the finest level). Points are located on level 0 (``locate_points``),
    then at each finer level in the child of their tet with the largest smallest
    barycentric coordinate. Returns ``render_tet`` (R, L) int32 global tet ids and
    ``render_bary`` (R, L, 4) float64. ``tet_neighbors`` is accepted for interface symmetry
    with the tree and not needed (children cover their parent exactly).
    """
    del tet_neighbors
    p = np.asarray(points, dtype=np.float64)
    v, t = _check_mesh(rest_positions, tets)
    offs = np.asarray(level_offsets, dtype=np.int64)
    if offs.ndim != 1 or len(offs) < 2 or offs[0] != 0 or offs[-1] != len(t) \
            or np.any(np.diff(offs) <= 0):
        raise InputError(f"level_offsets must rise from 0 to {len(t)}, got {offs.tolist()}")
    ch = np.asarray(tet_children, dtype=np.int64)
    if ch.shape != (len(t), 8):
        raise InputError(f"tet_children must have shape ({len(t)}, 8), got {ch.shape}")
    L = len(offs) - 1
    R = len(p)
    render_tet = np.empty((R, L), dtype=np.int32)
    render_bary = np.empty((R, L, 4))
    tid, b = locate_points(p, v, t[offs[0]:offs[1]])
    cur = tid.astype(np.int64) + offs[0]
    render_tet[:, 0], render_bary[:, 0] = cur, b
    step = max(1, _PAIRS_PER_CHUNK // 8)
    for lev in range(1, L):
        kids = ch[cur]                                              # (R, 8)
        wrong = np.any((kids < offs[lev]) | (kids >= offs[lev + 1]), axis=1)
        if np.any(wrong):
            r = int(np.flatnonzero(wrong)[0])
            raise InputError(f"tet_children of level-{lev - 1} tet {int(cur[r])} are not 8 "
                             f"tets of level {lev}: {kids[r].tolist()}")
        nxt = np.empty(R, dtype=np.int64)
        for s in range(0, R, step):
            kk = kids[s:s + step]
            bb, _ = _bary_and_dist(p[s:s + step, None, :], v[t[kk]])   # (n, 8, 4)
            best = np.argmax(bb.min(axis=-1), axis=1)
            rows = np.arange(len(kk))
            nxt[s:s + step] = kk[rows, best]
            render_bary[s:s + step, lev] = bb[rows, best]
        cur = nxt
        render_tet[:, lev] = cur
        render_bary[:, lev] = _clamp(render_bary[:, lev])
    return render_tet, render_bary
