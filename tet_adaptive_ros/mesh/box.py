"""Structured tetrahedral grids: boxes and arbitrary subsets of grid cells.

Every cube is split the same way so that neighbouring cubes agree on the diagonals of
their shared faces (a conforming mesh). The default is the Kuhn (Freudenthal) split into
6 tets around the main diagonal (0,0,0)-(1,1,1); the 5-tet split is also offered and
alternates with the parity of the cell so that it conforms too.
"""

from __future__ import annotations

import itertools

import numpy as np

from ..errors import InputError

# Cube corners: local id = i + 2 j + 4 k for corner offset (i, j, k).
_CORNERS = np.array([[i, j, k] for k in (0, 1) for j in (0, 1) for i in (0, 1)], dtype=np.int64)


def _corner_id(offset):
    return int(offset[0] + 2 * offset[1] + 4 * offset[2])


def _orient_template(tets):
    """Swap two vertices of every template tet whose volume on the unit cube is negative."""
    tets = np.array(tets, dtype=np.int64)
    x = _CORNERS[tets].astype(np.float64)
    det = np.linalg.det(x[:, 1:] - x[:, :1])
    assert np.all(np.abs(det) > 0.1)
    neg = det < 0
    tets[neg, 1], tets[neg, 2] = tets[neg, 2].copy(), tets[neg, 1].copy()
    return tets


def _kuhn_template():
    # One tet per axis order: walk 000 -> +e_a -> +e_b -> 111.
    tets = []
    for perm in itertools.permutations(range(3)):
        p = np.zeros(3, dtype=np.int64)
        path = [_corner_id(p)]
        for axis in perm:
            p = p.copy()
            p[axis] = 1
            path.append(_corner_id(p))
        tets.append(path)
    return _orient_template(tets)


def _five_templates():
    # Even cells use the central tet {000, 110, 101, 011}; odd cells the mirrored one.
    out = []
    for parity in (0, 1):
        corners = [c for c in range(8) if _CORNERS[c].sum() % 2 == parity]
        others = [c for c in range(8) if _CORNERS[c].sum() % 2 != parity]
        tets = [corners]
        for o in others:
            # A corner tet: the corner and its three edge neighbours.
            nb = [c for c in corners if np.abs(_CORNERS[c] - _CORNERS[o]).sum() == 1]
            tets.append([o] + nb)
        out.append(_orient_template(tets))
    return out


KUHN_TETS = _kuhn_template()          # (6, 4) local corner ids
FIVE_TETS = _five_templates()         # two (5, 4) templates, by cell parity


def grid_cell_tets(cells_ijk, dims, tets_per_cell=6):
    """Split grid cells into tets on the lattice of a ``dims`` grid.

    ``cells_ijk`` (C, 3) integer cell indices, ``dims`` (3,) number of cells per axis.
    Returns ``lattice_tets`` (C * tets_per_cell, 4) int64: ids into the (dims+1) lattice,
    ``id = i + (nx+1) * (j + (ny+1) * k)``. All tets are positively oriented for a grid
    with positive spacing.
    """
    cells_ijk = np.asarray(cells_ijk, dtype=np.int64).reshape(-1, 3)
    nx1, ny1 = int(dims[0]) + 1, int(dims[1]) + 1
    # (C, 8) lattice ids of each cell's corners.
    corner = cells_ijk[:, None, :] + _CORNERS[None, :, :]
    corner_ids = corner[..., 0] + nx1 * (corner[..., 1] + ny1 * corner[..., 2])
    if tets_per_cell == 6:
        return corner_ids[:, KUHN_TETS].reshape(-1, 4)
    if tets_per_cell == 5:
        parity = cells_ijk.sum(axis=1) % 2
        out = np.where(parity[:, None, None] == 0,
                       corner_ids[:, FIVE_TETS[0]], corner_ids[:, FIVE_TETS[1]])
        return out.reshape(-1, 4)
    raise InputError(f"tets_per_cell must be 5 or 6, got {tets_per_cell!r}")


def lattice_mesh(lattice_tets, dims, origin, spacing):
    """Compact lattice tets into ``(vertices (N,3) float64, tets (M,4) int32)``.

    Only the lattice points used by a tet become vertices; ``origin`` (3,) m is the min
    corner of the grid and ``spacing`` (3,) m the cell edge lengths.
    """
    nx1, ny1 = int(dims[0]) + 1, int(dims[1]) + 1
    used, inverse = np.unique(lattice_tets, return_inverse=True)
    ijk = np.stack([used % nx1, (used // nx1) % ny1, used // (nx1 * ny1)], axis=1)
    vertices = np.asarray(origin, np.float64) + ijk * np.asarray(spacing, np.float64)
    return vertices, inverse.reshape(-1, 4).astype(np.int32)


def box_tets(size=(0.4, 0.1, 0.1), cells=(16, 4, 4), origin=(0.0, 0.0, 0.0), tets_per_cell=6):
    """Tetrahedral mesh of an axis-aligned box.

    ``size`` (3,) edge lengths in m, ``cells`` (3,) cubes per axis, ``origin`` (3,) the min
    corner in m. Each cube is split into ``tets_per_cell`` (6: Kuhn split, default; or 5)
    positively oriented tets. Returns ``vertices`` (N, 3) float64 and ``tets`` (M, 4) int32
    with ``N = prod(cells + 1)`` and ``M = tets_per_cell * prod(cells)``.
    """
    size = np.asarray(size, dtype=np.float64)
    origin = np.asarray(origin, dtype=np.float64)
    if size.shape != (3,) or not np.all(np.isfinite(size)) or np.any(size <= 0):
        raise InputError(f"box size must be three positive numbers in m, got {size.tolist()}")
    if origin.shape != (3,) or not np.all(np.isfinite(origin)):
        raise InputError(f"box origin must be three finite numbers in m, got {origin.tolist()}")
    cells_arr = np.asarray(cells)
    if (cells_arr.shape != (3,) or not np.issubdtype(cells_arr.dtype, np.integer)
            or np.any(cells_arr < 1)):
        raise InputError(f"box cells must be three integers >= 1, got {cells!r}")
    dims = cells_arr.astype(np.int64)
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in dims], indexing="ij"), -1).reshape(-1, 3)
    lattice_tets = grid_cell_tets(ijk, dims, tets_per_cell)
    return lattice_mesh(lattice_tets, dims, origin, size / dims)
