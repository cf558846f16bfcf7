"""Coarse base tets covering a closed surface: a voxel grid split into Kuhn tets."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from ..errors import InputError
from .box import grid_cell_tets, lattice_mesh

# Query-triangle pairs evaluated at once by the winding number (bounds memory to ~100 MB).
_PAIRS_PER_CHUNK = 1_000_000


def winding_numbers(points, vertices, faces):
    """Generalized winding numbers (Q,) of points (Q, 3) w.r.t. a triangle mesh.

    ``vertices`` (N, 3), ``faces`` (F, 3). About 1 inside a closed outward-wound surface,
    0 outside; robust to small holes. Sum of signed solid angles (Van Oosterom-Strackee)
    over all triangles, evaluated in chunks.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]      # (F, 3, 3)
    out = np.empty(len(p))
    step = max(1, _PAIRS_PER_CHUNK // max(len(tri), 1))
    for s in range(0, len(p), step):
        q = p[s:s + step, None, None, :]
        r = tri[None] - q                                                   # (n, F, 3, 3)
        a, b, c = r[..., 0, :], r[..., 1, :], r[..., 2, :]
        la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
        det = np.einsum("...i,...i->...", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("...i,...i->...", a, b) * lc
               + np.einsum("...i,...i->...", b, c) * la + np.einsum("...i,...i->...", c, a) * lb)
        out[s:s + step] = np.arctan2(det, den).sum(axis=1) / (2.0 * np.pi)
    return out


def _surface_samples(v, f, spacing, inward=0.0):
    """Vertices plus points on every face on a barycentric lattice finer than ``spacing``.

    Each sample is moved ``inward`` (m) against its face's outward normal and as far towards
    its face's centroid (a vertex: against the area-weighted normal of its faces), so that a
    sample on a plane between two cells falls in the cell on the body's side: a flat top on a
    cell boundary kept a whole layer of cells above the body (the top edges of the side faces
    lie on that plane too).
    """
    tri = v[f]
    longest = np.max(np.linalg.norm(tri - tri[:, [1, 2, 0]], axis=-1), axis=1)
    k = np.maximum(1, np.ceil(longest / spacing)).astype(np.int64)
    area_normal = 0.5 * np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])      # (F, 3)
    vertex_normal = np.zeros_like(v)
    for c in range(3):
        np.add.at(vertex_normal, f[:, c], area_normal)

    def unit(a):
        n = np.linalg.norm(a, axis=1, keepdims=True)
        return np.divide(a, n, out=np.zeros_like(a), where=n > 0)

    face_normal = unit(area_normal)
    centroid = tri.mean(axis=1)
    samples = [v - inward * unit(vertex_normal), centroid - inward * face_normal]
    for kk in np.unique(k):
        if kk == 1:
            continue                      # corners and centroid already cover small faces
        i, j = np.meshgrid(np.arange(kk + 1), np.arange(kk + 1), indexing="ij")
        keep = i + j <= kk
        w1, w2 = i[keep] / kk, j[keep] / kk
        w = np.stack([1 - w1 - w2, w1, w2], axis=1)                        # (S, 3)
        on = np.einsum("sk,fkd->fsd", w, tri[k == kk])
        to_centre = centroid[k == kk][:, None, :] - on
        on += inward * unit(to_centre.reshape(-1, 3)).reshape(on.shape) - inward * face_normal[k == kk][:, None, :]
        samples.append(on.reshape(-1, 3))
    return np.concatenate(samples)


def _inside_cells(hit, dims, origin, h, v, f, reps=8):
    """Cells (flat mask) not hit by a surface sample whose centre is inside the surface.

    The cells not hit form face-connected regions that the surface does not cross, so each
    region is entirely inside or outside: the (costly) winding number is evaluated at up
    to ``reps`` cells per region, and at every cell of a region only if those disagree.
    """
    labels, _ = ndimage.label(~hit.reshape(dims[::-1]))     # flat id = i + nx (j + ny k)
    labels = labels.ravel()
    free = np.flatnonzero(labels)
    order = free[np.argsort(labels[free], kind="stable")]
    lab = labels[order]
    first = np.flatnonzero(np.r_[True, lab[1:] != lab[:-1]])
    size = np.diff(np.r_[first, len(order)])

    def centres(ids):
        ijk = np.stack([ids % dims[0], (ids // dims[0]) % dims[1],
                        ids // (dims[0] * dims[1])], axis=1)
        return origin + (ijk + 0.5) * h

    # Evenly spread representatives of each region.
    m = np.minimum(size, reps)
    region = np.repeat(np.arange(len(first)), m)
    rank = np.arange(m.sum()) - np.repeat(np.cumsum(m) - m, m)
    rep = order[first[region] + (rank * size[region]) // m[region]]
    inside_rep = winding_numbers(centres(rep), v, f) > 0.5
    n_in = np.bincount(region, weights=inside_rep, minlength=len(first))
    out = np.zeros_like(hit)
    for r in np.flatnonzero(n_in > 0):                       # loop over regions, not cells
        ids = order[first[r]:first[r] + size[r]]
        if n_in[r] == m[r]:
            out[ids] = True
        else:
            out[ids] = winding_numbers(centres(ids), v, f) > 0.5
    return out


#: changes whenever the same surface and settings give another cover (caches of built trees key on it):
#: 2 = the grid's bottom at the surface's lowest point; 3 = samples on a cell boundary in the cell on the body's side
COVER_REVISION = 3


def voxelize_surface(vertices, faces, cells_along_longest=8, tets_per_cell=6):
    """Build base tets covering a watertight surface.

    ``vertices`` (N, 3) m and ``faces`` (F, 3) of a closed, outward-wound surface. A grid of
    cubic cells (edge = longest bbox edge / ``cells_along_longest``, centred on the bbox in x and
    y and padded by at least a quarter cell there and above; its bottom at the surface's lowest
    z, so that the solid rests where the surface does) is laid over it; a cell is kept when
    its centre is inside (generalized winding number > 0.5; evaluated on a few cells of
    each face-connected region of cells that no sample hits) or any surface sample lies in
    it (all vertices, face centroids and points on every face at spacing < cell/4). Kept
    cells are split like
    ``box_tets`` (``tets_per_cell`` 6 = Kuhn, or 5).

    The solid over-covers: it is slightly bigger than the surface, and contains every
    surface vertex (so the surface, kept as the render mesh by the caller, can be embedded).
    Cells touching only along an edge or corner are kept as they are (the mesh stays
    conforming); no component is dropped. Returns ``tet_vertices`` (V, 3) float64 m and
    ``tets`` (M, 4) int32, positively oriented.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise InputError(f"surface vertices must have shape (N, 3) with N > 0, got {v.shape}")
    if not np.all(np.isfinite(v)):
        raise InputError("surface vertices contain NaN or infinite coordinates")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0 or not np.issubdtype(f.dtype, np.integer):
        raise InputError(f"surface faces must be integers of shape (F, 3), F > 0, got "
                         f"{f.shape} {f.dtype}")
    if f.min() < 0 or f.max() >= len(v):
        raise InputError(f"surface faces reference vertices outside 0..{len(v) - 1}")
    n = int(cells_along_longest)
    if n != cells_along_longest or n < 1:
        raise InputError(f"cells_along_longest must be an integer >= 1, got "
                         f"{cells_along_longest!r}")
    lo, hi = v.min(axis=0), v.max(axis=0)
    extent = hi - lo
    h = float(extent.max()) / n
    if not h > 0:
        raise InputError("surface has zero extent")
    dims = np.ceil(extent / h + 0.5).astype(np.int64)
    origin = (lo + hi) / 2 - dims * h / 2
    # the bottom of the grid at the surface's lowest point (z up, REP-103): the cover's lowest
    # vertices, where the ground plane goes by default, are then where the surface touches it,
    # instead of up to a cell below it (a body "on the ground" hovered 1-2 cm above the plane)
    dims[2] = int(np.ceil(extent[2] / h + 0.25))
    origin[2] = lo[2]

    # a millionth of a cell inward: only samples that close to a cell boundary change cells
    samples = _surface_samples(v, f.astype(np.int64), h / 4, inward=1e-6 * h)
    ijk = np.clip(np.floor((samples - origin) / h).astype(np.int64), 0, dims - 1)
    flat = ijk[:, 0] + dims[0] * (ijk[:, 1] + dims[1] * ijk[:, 2])
    keep = np.zeros(int(np.prod(dims)), dtype=bool)
    keep[flat] = True
    keep |= _inside_cells(keep, dims, origin, h, v, f)

    cells = np.flatnonzero(keep)
    cells_ijk = np.stack([cells % dims[0], (cells // dims[0]) % dims[1],
                          cells // (dims[0] * dims[1])], axis=1)
    lattice_tets = grid_cell_tets(cells_ijk, dims, tets_per_cell)
    return lattice_mesh(lattice_tets, dims, origin, np.full(3, h))


#: a voxelised body more than this many times the surface's own volume is warned about. Every
#: cell the surface crosses is kept whole, a skin of about half a cell all round: a compact body
#: at the default 8 cells along its longest extent comes out 1.4-2.5x (a cube 1.4x, a sphere 1.6x,
#: the bunny 2.2x, the liver 2.5x), as this coarse voxeliser is meant to; the shipped armadillo
#: scene, thin limbs at 10 cells, 3.2x (4.1x at 8). Past 4x the skin is thicker than the body: it
#: is thin against the cell (a 4 mm plate 7.9x, a 1 cm rod 57x), and its mass, stiffness and shape
#: are the grid's, not the mesh's.
COVER_WARN_RATIO = 4.0
#: the cells across the thinnest extent that :func:`cover_warning` suggests
CELLS_ACROSS_THINNEST = 3


def enclosed_volume(vertices, faces):
    """Return the volume m^3 a closed, consistently wound triangle surface encloses (as trimesh's ``volume``).

    The triple products are taken about the vertices' mean: about the origin they cancel to
    noise for a body far from it (a scan in site coordinates 1e5 m away came out 770x its volume).
    """
    v = np.asarray(vertices, dtype=np.float64)
    if not len(v):
        return 0.0
    tri = (v - v.mean(axis=0))[np.asarray(faces)]
    return abs(float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum()) / 6.0)


def cover_warning(vertices, cover_volume, surface_volume, cells_along_longest, max_cells=1024):
    """Return the warning for a voxel cover over :data:`COVER_WARN_RATIO` times the surface's volume, or None.

    ``vertices`` (N, 3): the surface's; ``cover_volume``: the voxelised body's, m^3. The text names
    both volumes, the thinnest extent against the cell size and the ``--cells`` that puts
    :data:`CELLS_ACROSS_THINNEST` cells across it (at most ``max_cells``, the schema's bound).
    """
    if not surface_volume > 0 or cover_volume <= COVER_WARN_RATIO * surface_volume:
        return None
    extent = np.ptp(np.asarray(vertices, dtype=np.float64), axis=0)
    cell = float(extent.max()) / int(cells_along_longest)
    thinnest = float(extent.min())
    n = max(int(np.ceil(CELLS_ACROSS_THINNEST * extent.max() / max(thinnest, 1e-300) - 1e-9)),  # 150, not 151
            2 * int(cells_along_longest))
    fix = (f"use --cells {n} (body.cells_along_longest) so that it spans at least {CELLS_ACROSS_THINNEST} cells"
           if n <= max_cells else
           f"even --cells {max_cells} (the most) gives it {max_cells * thinnest / extent.max():.2g} cells: "
           "give a tet mesh (--tetmesh) of the body instead")
    return (f"the voxelised body is {cover_volume / surface_volume:.1f}x the mesh's volume "
            f"({cover_volume:.3g} m^3 built, {surface_volume:.3g} m^3 enclosed by the mesh): its thinnest "
            f"extent {thinnest:.3g} m is {thinnest / cell:.2g} of a voxel cell ({cell:.3g} m, --cells "
            f"{int(cells_along_longest)}); {fix}")
