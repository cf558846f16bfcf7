"""Frame conversion, scaling and validation of meshes.

REP-103 wants z up. Many model files (all in shared/data/models) are Y-up; they are turned
to z-up by the proper rotation ``(x, y, z) -> (x, -z, y)`` (a +90 degree turn about x,
det +1), so the winding of faces and the orientation of tets are kept.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError

#: Rotation taking Y-up coordinates to z-up: row-vector points ``p @ Y_UP_TO_Z_UP.T``.
Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0],
                         [0.0, 0.0, -1.0],
                         [0.0, 1.0, 0.0]])


def _points(points, what="points"):
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputError(f"{what} must have shape (N, 3), got {p.shape}")
    if not np.all(np.isfinite(p)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(p), axis=1))[0])
        raise InputError(f"{what} contain NaN or infinite coordinates (first: vertex {bad})")
    return p


def to_ros_frame(points, up="y", scale=1.0):
    """Points (N, 3) in the model frame -> (N, 3) float64 in the ROS frame (z up), times ``scale``.

    ``up`` names the model's up axis: ``'y'`` (rotated by ``(x, y, z) -> (x, -z, y)``) or
    ``'z'`` (left as is). ``scale`` converts the model units to metres.
    """
    p = _points(points)
    up = str(up).lower()
    if up == "y":
        p = p @ Y_UP_TO_Z_UP.T
    elif up != "z":
        raise InputError(f"up axis must be 'y' or 'z', got {up!r}")
    scale = float(scale)
    if not np.isfinite(scale) or scale <= 0:
        raise InputError(f"scale must be positive and finite, got {scale!r}")
    return p * scale


def fit_to_size(points, size):
    """Scale points (N, 3) uniformly about the origin so the longest bbox edge is ``size`` m."""
    p = _points(points)
    size = float(size)
    if not np.isfinite(size) or size <= 0:
        raise InputError(f"size must be positive and finite (m), got {size!r}")
    if len(p) == 0:
        raise InputError("cannot fit an empty point set to a size")
    longest = float(np.max(p.max(axis=0) - p.min(axis=0)))
    if longest <= 0:
        raise InputError("cannot fit to a size: all points coincide")
    return p * (size / longest)


def place_on_ground(points):
    """Translate points (N, 3) so that min z = 0 and the xy bbox centre is at the origin."""
    p = _points(points)
    if len(p) == 0:
        return p.copy()
    lo, hi = p.min(axis=0), p.max(axis=0)
    shift = np.array([-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]])
    return p + shift


def orient_tets(vertices, tets):
    """Validate a tet mesh and make every tet positively oriented.

    ``vertices`` (N, 3) m, ``tets`` (M, 4) integer. Returns ``(vertices (N, 3) float64,
    tets (M, 4) int32)``. If every tet is negative the whole mesh is flipped (a convention
    difference between file formats); mixed signs, (near) zero volumes, out-of-range or
    repeated indices and non-finite coordinates raise ``InputError``.
    """
    v = _points(vertices, "vertices")
    t = np.asarray(tets)
    if t.ndim != 2 or t.shape[1] != 4:
        raise InputError(f"tets must have shape (M, 4), got {t.shape}")
    if len(t) == 0:
        raise InputError("the mesh has no tetrahedra")
    if not np.issubdtype(t.dtype, np.integer):
        if not np.all(np.isfinite(t)) or np.any(t != np.round(t)):
            raise InputError("tet indices must be integers")
    t = t.astype(np.int64)
    bad = np.flatnonzero(np.any((t < 0) | (t >= len(v)), axis=1))
    if len(bad):
        raise InputError(f"tet indices out of range: {len(bad)} of {len(t)} tets reference "
                         f"vertices outside 0..{len(v) - 1} (first: tet {bad[0]})")
    x = v[t]
    e = x[:, 1:] - x[:, :1]
    with np.errstate(over="ignore", invalid="ignore"):
        vol = np.einsum("ij,ij->i", e[:, 0], np.cross(e[:, 1], e[:, 2])) / 6.0
        diag = np.linalg.norm(v.max(axis=0) - v.min(axis=0))
        zero_tol = 1e-12 * diag ** 3
    if not (np.all(np.isfinite(vol)) and np.isfinite(zero_tol)):
        raise InputError("vertex coordinates are too large: tet volumes overflow")
    zero = np.abs(vol) <= zero_tol
    if np.any(zero):
        z = np.flatnonzero(zero)
        raise InputError(f"degenerate tets: {len(z)} of {len(t)} have zero volume "
                         f"(first: tet {z[0]})")
    neg = vol < 0
    n_neg = int(neg.sum())
    if n_neg == len(t):
        t = t[:, [0, 2, 1, 3]]
    elif n_neg:
        raise InputError(f"inverted tets: {n_neg} of {len(t)} have negative volume "
                         f"(first: tet {int(np.flatnonzero(neg)[0])})")
    return v, t.astype(np.int32)
