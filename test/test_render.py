"""Mesh colours: cached while the field is unchanged, recomputed the moment it changes."""

import numpy as np

from tet_adaptive_ros.render import MeshMarkerBuilder


def test_colours_follow_the_field_and_are_cached_while_it_stands():
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    b = MeshMarkerBuilder(faces, youngs=np.array([1e4, 1e5, 1e6, 1e6]), n_levels=2, color_by="strain")
    pos = np.arange(12.0).reshape(4, 3)
    fields = {"youngs": np.array([1e4, 1e5, 1e6, 1e6]), "level": np.zeros(4), "strain": np.zeros(4)}
    points, c0 = b.arrays(pos, fields)
    np.testing.assert_array_equal(points, pos[faces.reshape(-1)])
    assert c0.shape == (6, 4) and c0.dtype == np.float32
    _, again = b.arrays(pos, dict(fields, strain=np.zeros(4)))
    assert again is c0  # same field: the expanded colours are reused
    _, c1 = b.arrays(pos, dict(fields, strain=np.array([0.0, 0.05, 0.0, 0.0])))
    assert not np.array_equal(c0, c1) and np.array_equal(c1[1], b.lut[-1])  # vertex 1 at the top of the range
    b.set_color_by("youngs")
    _, cy = b.arrays(pos, fields)
    np.testing.assert_array_equal(cy[[0, 1, 2]], b.lut[[0, 128, 255]])  # log scale over 1e4..1e6
