"""Face topology of tet meshes: boundary faces, face neighbours, volumes, render surfaces."""

from __future__ import annotations

import numpy as np

# Faces of a positively oriented tet (0,1,2,3), each opposite the vertex of the same index,
# wound so that the right-hand normal points out of the tet.
TET_FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]], dtype=np.int64)


def tet_volumes(vertices, tets):
    """Signed volumes (M,) in m^3 of tets (M, 4) over vertices (N, 3); positive when oriented."""
    x = np.asarray(vertices, dtype=np.float64)[np.asarray(tets)]
    e = x[:, 1:] - x[:, :1]
    return np.einsum("ij,ij->i", e[:, 0], np.cross(e[:, 1], e[:, 2])) / 6.0


def tet_face_normals(vertices, tets):
    """Outward normals (M, 4, 3) of each tet's faces opposite its nodes, twice the face's area long (m^2).

    ``tets`` (M, 4) positively oriented over ``vertices`` (N, 3).
    """
    p = np.asarray(vertices, dtype=np.float64)[np.asarray(tets)][:, TET_FACES]  # (M, 4 faces, 3 corners, 3)
    return np.cross(p[:, :, 1] - p[:, :, 0], p[:, :, 2] - p[:, :, 0])


def _face_keys(tets):
    faces = np.asarray(tets, dtype=np.int64)[:, TET_FACES]        # (M, 4, 3)
    key = np.sort(faces.reshape(-1, 3), axis=1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return faces.reshape(-1, 3), inverse.reshape(-1), counts


def face_counts(tets):
    """How many tets share each of the 4 faces of every tet: (M, 4) int64 (1 = boundary)."""
    _, inverse, counts = _face_keys(tets)
    return counts[inverse].reshape(-1, 4)


def boundary_faces(tets):
    """Faces used by exactly one tet, wound outward: (F, 3) int32.

    ``tets`` (M, 4) must be positively oriented (see ``transform.orient_tets``).
    """
    faces, inverse, counts = _face_keys(tets)
    return faces[counts[inverse] == 1].astype(np.int32)


def tet_face_neighbors(tets):
    """Return the neighbour across each face: (M, 4) int32.

    Entry ``j`` is the tet sharing the face opposite vertex ``j``, ``-1`` on the boundary (and
    on non-manifold faces).
    """
    faces, inverse, counts = _face_keys(tets)
    m = len(inverse) // 4
    order = np.argsort(inverse, kind="stable")
    inv_sorted = inverse[order]
    nb = np.full(len(inverse), -1, dtype=np.int64)
    # Pairs of consecutive half-faces with the same key are the two sides of a shared face.
    pair = (inv_sorted[1:] == inv_sorted[:-1]) & (counts[inv_sorted[1:]] == 2)
    a, b = order[:-1][pair], order[1:][pair]
    nb[a] = b // 4
    nb[b] = a // 4
    return nb.reshape(m, 4).astype(np.int32)


def surface_from_tets(vertices, tets):
    """Compact the boundary of a tet mesh into a render mesh.

    Returns ``surface_vertices`` (S, 3) float64 m, ``faces`` (F, 3) int32 into them (wound
    outward) and ``vertex_ids`` (S,) int32, the tet-mesh vertex id of each surface vertex.
    """
    faces = boundary_faces(tets)
    vertex_ids, inverse = np.unique(faces, return_inverse=True)
    surf = np.asarray(vertices, dtype=np.float64)[vertex_ids]
    return surf, inverse.reshape(-1, 3).astype(np.int32), vertex_ids.astype(np.int32)
