"""SimModel: the static, precomputed data of a tree that the run-time simulator needs.

Everything here is derived once from a :class:`~tet_adaptive_ros.tree.TetTree` at load time
(vectorised numpy, no per-tet Python loop) and never changes while stepping.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numba import njit

from ..mesh.topology import tet_face_neighbors, tet_face_normals
from ..tree import TetTree
from .kernels import pack_materials


@dataclass
class SimModel:
    """Static per-tet and per-vertex data over the whole tree (global ids).

    Shapes: V vertices in the pool, T tets over all levels, L levels.
    """

    tree: TetTree
    rest_positions: np.ndarray   # (V, 3) m
    tets: np.ndarray             # (T, 4) int32
    Dm_inv: np.ndarray           # (T, 3, 3) inverse rest edge matrix, 1/m
    rest_volume: np.ndarray      # (T,) m^3
    rest_shape: np.ndarray       # (T, 10) float32: Dm^-1 row-major (1/m), then the rest volume (m^3)
    C: np.ndarray                # (T, 6, 6) Pa
    material_index: np.ndarray   # (T,) int32 row of each tet in C_table
    C_table: np.ndarray          # (M, 6, 6) Pa, the distinct elasticity matrices
    C_packed: np.ndarray         # (M, 21) Pa, their upper triangles ((0, 21) if one is not symmetric)
    C_lame: np.ndarray           # (M, 2) Pa, (lambda, mu) of the isotropic ones
    C_isotropic: np.ndarray      # (M,) bool, isotropic to a relative 1e-12
    lumped_mass: np.ndarray      # (T,) kg, a quarter of the tet's mass (per node)
    wave_speed: np.ndarray       # (T,) m/s, sqrt(lambda_max(C) / rho)
    min_altitude: np.ndarray     # (T,) m
    face_neighbors: np.ndarray   # (T, 4) int32 same-level neighbour across face k (opposite node k), -1 on the boundary
    boundary_ptr: np.ndarray     # (T+1,) int64 CSR into boundary_vertices
    boundary_vertices: np.ndarray  # finer-level vertices on each tet's boundary (not its nodes)
    vertex_leaf_tet: np.ndarray  # (V,) int32 one leaf tet having the vertex as a node
    vertex_leaf_mass: np.ndarray  # (V,) kg lumped mass of the vertex at the finest level
    tet_modulus: np.ndarray      # (T,) Pa, the largest eigenvalue of each tet's C

    @property
    def n_levels(self):
        """Return the number of levels."""
        return self.tree.n_levels

    @cached_property
    def body_size(self):
        """Longest edge [m] of the rest bounding box (the length errors are measured against)."""
        return float(np.ptp(self.rest_positions, axis=0).max())


def _face_neighbors(tets, level_offsets):
    """Same-level face adjacency (T, 4) in global ids: neighbour across the face opposite node k, or -1."""
    nbr = np.full((len(tets), 4), -1, dtype=np.int32)
    for lev in range(len(level_offsets) - 1):
        lo, hi = int(level_offsets[lev]), int(level_offsets[lev + 1])
        local = tet_face_neighbors(tets[lo:hi])
        nbr[lo:hi] = np.where(local >= 0, local + lo, -1)
    return nbr


@njit(nogil=True, cache=True, inline="always")
def front_row_across(t, f, face_neighbors, owner, pos_of):
    """Front row of the front tet across face f of tet t, or -1: a boundary face, or finer front tets there.

    face_neighbors (T, 4) as in :class:`SimModel`; owner (T,) the front tet holding each tet (-1
    above the front: ``front.front_owner``); pos_of (T,) each front tet's row. Finer front tets
    across the face see t as their coarser neighbour, so each face between two front tets is
    found from its finer side (or from both, at one level).
    """
    nb = face_neighbors[t, f]
    if nb < 0:
        return -1
    o = owner[nb]
    return -1 if o < 0 else pos_of[o]


def _boundary_vertices(tree: TetTree):
    """CSR of the finer vertices lying on each non-leaf tet's boundary (its closure minus nodes).

    Found from the descendants' nodes by barycentric coordinates in the ancestor, which are exact
    dyadic fractions by construction (so a zero test with 1e-9 slack is safe).
    """
    T = len(tree.tets)
    L = tree.n_levels
    pos = tree.rest_positions
    rows, cols = [], []
    for lev in range(L - 1):
        anc = np.arange(tree.level_offsets[lev], tree.level_offsets[lev + 1])
        desc = anc[:, None]
        for _ in range(L - 1 - lev):
            desc = tree.tet_children[desc].reshape(len(anc), -1)
            verts = tree.tets[desc].reshape(len(anc), -1)  # (A, k)
            x0 = pos[tree.tets[anc, 0]]
            D = np.stack([pos[tree.tets[anc, j]] - x0 for j in (1, 2, 3)], axis=-1)
            Dinv = np.linalg.inv(D)
            rel = pos[verts] - x0[:, None, :]
            lam = np.einsum("aij,akj->aki", Dinv, rel)
            bary = np.concatenate([1.0 - lam.sum(axis=2, keepdims=True), lam], axis=2)
            on_boundary = np.any(np.abs(bary) < 1e-9, axis=2)
            is_node = np.any(verts[:, :, None] == tree.tets[anc][:, None, :], axis=2)
            a_idx, k_idx = np.nonzero(on_boundary & ~is_node)
            rows.append(anc[a_idx])
            cols.append(verts[a_idx, k_idx])
    if rows:
        r = np.concatenate(rows)
        c = np.concatenate(cols)
        key = np.unique(r.astype(np.int64) * len(pos) + c)
        r, c = key // len(pos), key % len(pos)
    else:
        r = c = np.zeros(0, dtype=np.int64)
    ptr = np.zeros(T + 1, dtype=np.int64)
    np.add.at(ptr, r + 1, 1)
    return np.cumsum(ptr), c.astype(np.int32)


def rest_shape(Dm_inv, volume):
    """Return the explicit kernel's per-tet rest data (T, 10) float32 from Dm^-1 (T, 3, 3) [1/m] and volumes (T,) [m^3].

    Columns 0..8: Dm^-1 row-major, column 9: the volume. One 40-byte row a tet, so that a
    kernel block reads its tets' rest data as one sequential stream: as 10 rows of (10, T) it
    was 10 streams a block, and the gather of the paper box's 98k leaves cost ~3 ns a tet more
    (11.6-14.1 against 8.5-9.1 on one thread, alternating in one process). float32 like the
    force pass that reads it (rounded from the float64 inverse, not inverted in float32).
    """
    out = np.empty((len(volume), 10), dtype=np.float32)
    out[:, :9] = np.asarray(Dm_inv).reshape(len(volume), 9)
    out[:, 9] = volume
    return out


def build_model(tree: TetTree) -> SimModel:
    """Precompute the simulator's static data from a tree."""
    pos = tree.rest_positions
    tets = tree.tets
    x0 = pos[tets[:, 0]]
    Dm = np.stack([pos[tets[:, j]] - x0 for j in (1, 2, 3)], axis=-1)  # columns are edges
    vol = np.linalg.det(Dm) / 6.0
    Dm_inv = np.ascontiguousarray(np.linalg.inv(Dm))
    max_area = 0.5 * np.linalg.norm(tet_face_normals(pos, tets), axis=2).max(axis=1)
    min_alt = 3.0 * vol / max_area
    lam_max = np.linalg.eigvalsh(tree.C)[:, -1]
    wave = np.sqrt(lam_max / tree.density)
    ptr, bverts = _boundary_vertices(tree)
    flat = np.ascontiguousarray(tree.C.reshape(len(tets), 36))
    table, first, inverse = np.unique(flat, axis=0, return_index=True, return_inverse=True)
    # number the rows in order of first use so that the kernel reads the table sequentially
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    material_index = rank[inverse.reshape(-1)]
    table = table[order]
    leaf_lo = int(tree.level_offsets[-2])
    leaf_ids = np.arange(leaf_lo, len(tets), dtype=np.int32)
    vertex_leaf_tet = np.full(len(pos), -1, dtype=np.int32)
    vertex_leaf_tet[tets[leaf_lo:].reshape(-1)] = np.repeat(leaf_ids, 4)
    vertex_leaf_mass = np.bincount(tets[leaf_lo:].reshape(-1), minlength=len(pos),
                                   weights=np.repeat(tree.density[leaf_lo:] * vol[leaf_lo:] / 4.0, 4))
    C_table = np.ascontiguousarray(table.reshape(-1, 6, 6))
    C_packed, C_lame, C_isotropic = pack_materials(C_table)
    return SimModel(
        tree=tree, rest_positions=np.ascontiguousarray(pos), tets=np.ascontiguousarray(tets),
        Dm_inv=Dm_inv, rest_volume=vol, rest_shape=rest_shape(Dm_inv, vol), C=np.ascontiguousarray(tree.C),
        material_index=material_index.reshape(-1).astype(np.int32),
        C_table=C_table, C_packed=C_packed, C_lame=C_lame, C_isotropic=C_isotropic,
        lumped_mass=tree.density * vol / 4.0, wave_speed=wave, min_altitude=min_alt,
        face_neighbors=_face_neighbors(tets, tree.level_offsets),
        boundary_ptr=ptr, boundary_vertices=bverts,
        vertex_leaf_tet=vertex_leaf_tet, vertex_leaf_mass=vertex_leaf_mass,
        tet_modulus=lam_max)
