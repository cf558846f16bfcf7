"""Base tetrahedra: boxes, voxelised surfaces, file readers and frame transforms."""

from .box import box_tets
from .readers import read_surface_mesh, read_tet_mesh
from .topology import boundary_faces, surface_from_tets, tet_face_neighbors, tet_volumes
from .transform import fit_to_size, orient_tets, place_on_ground, to_ros_frame
from .voxel import voxelize_surface, winding_numbers

__all__ = [
    "box_tets", "read_surface_mesh", "read_tet_mesh", "boundary_faces", "surface_from_tets",
    "tet_face_neighbors", "tet_volumes", "fit_to_size", "orient_tets", "place_on_ground",
    "to_ros_frame", "voxelize_surface", "winding_numbers",
]
