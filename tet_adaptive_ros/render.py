"""The render-mesh marker arrays (ROS-free): triangle-list points and per-vertex colours.

One builder serves the node's ``~/mesh`` and headless recordings, so both publish the same
thing. Colours come from a perceptual matplotlib colour map sampled once into a lookup table.
"""

from __future__ import annotations

import numpy as np

from .errors import InputError

COLOR_BY = ("youngs", "level", "strain")


def colormap_lut(name="viridis", n=256):
    """(n, 4) float32 RGBA samples of a matplotlib colour map (alpha 1)."""
    import matplotlib

    try:
        cmap = matplotlib.colormaps[name]
    except KeyError:
        raise InputError(f"unknown colour map {name!r}") from None
    return np.ascontiguousarray(cmap(np.linspace(0.0, 1.0, n)), dtype=np.float32)


class MeshMarkerBuilder:
    """Triangle-list arrays of a Simulator's render surface.

    ``faces`` (F, 3) render-vertex ids (``sim.model.tree.render_faces``); ``youngs`` (R,) Pa
    at the render vertices and ``n_levels`` fix the colour ranges: ``youngs`` on a log scale
    over its range, ``level`` over 0..n_levels-1, ``strain`` over 0..``strain_range``.
    """

    def __init__(self, faces, youngs, n_levels, color_by="youngs", cmap="viridis", strain_range=0.05):
        self.faces = np.ascontiguousarray(np.asarray(faces, dtype=np.int64).reshape(-1))
        self.lut = colormap_lut(cmap)
        youngs = np.asarray(youngs, dtype=np.float64)
        lo, hi = (float(youngs.min()), float(youngs.max())) if youngs.size else (1.0, 1.0)
        self._ranges = {"youngs": (np.log10(lo), np.log10(hi)), "level": (0.0, max(n_levels - 1, 1)),
                        "strain": (0.0, float(strain_range))}
        self.color_by = None
        self._colors_cache = None  # (key, field values, expanded colours) of the last call
        self.set_color_by(color_by)

    @classmethod
    def for_simulator(cls, sim, **kw):
        """Return a builder for ``sim``'s render mesh (uses only its public outputs)."""
        tree = sim.model.tree
        fields = sim.render_fields()
        return cls(tree.render_faces, fields["youngs"], tree.n_levels, **kw)

    def set_color_by(self, color_by):
        """Pick the colouring field: ``youngs``, ``level`` or ``strain``."""
        if color_by not in COLOR_BY:
            raise InputError(f"color_by must be one of {COLOR_BY}, got {color_by!r}")
        self.color_by = color_by

    def colors(self, fields):
        """(R, 4) float32 colours of the render vertices from ``render_fields()``."""
        value = np.asarray(fields[self.color_by], dtype=np.float64)
        lo, hi = self._ranges[self.color_by]
        if self.color_by == "youngs":
            value = np.log10(np.maximum(value, 1e-300))
        span = hi - lo
        t = (value - lo) / span if span > 0 else np.full_like(value, 0.5)
        idx = np.clip(np.nan_to_num(t, nan=0.0) * (len(self.lut) - 1) + 0.5, 0, len(self.lut) - 1).astype(np.intp)
        return self.lut[idx]

    def arrays(self, positions, fields):
        """Return ``(points (3F, 3) float64, colors (3F, 4) float32)`` of the triangle list.

        From the render vertices' ``positions`` (R, 3) m and ``fields`` (``render_fields()``).
        """
        value = np.asarray(fields[self.color_by])
        key = (self.color_by, value.shape)
        cached = self._colors_cache
        # Young's modulus never changes and the level only with the front: colour them once
        if cached is None or cached[0] != key or not np.array_equal(cached[1], value):
            cached = self._colors_cache = (key, value.copy(), np.take(self.colors(fields), self.faces, axis=0))
        return np.take(np.asarray(positions, dtype=np.float64), self.faces, axis=0), cached[2]

    def from_simulator(self, sim):
        """:meth:`arrays` of ``sim``'s current state (call it on the simulation thread)."""
        return self.arrays(sim.render_positions(), sim.render_fields())


class FrontWireframeBuilder:
    """Line-list arrays of the front: every edge of the front tets once.

    Each is coloured by the level of the (first) front tet that has it, through the same colour
    map as the mesh.
    """

    _EDGES = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]])

    def __init__(self, n_levels, cmap="viridis"):
        self.n_levels = int(n_levels)
        self.lut = colormap_lut(cmap)

    def arrays(self, vertex_positions, tets, front_tets, tet_level):
        """Return ``(points (2E, 3) float64, colors (2E, 4) float32)`` of the front's edges.

        From pool positions (V, 3) m, all tets (T, 4), the front's global ids (nF,) and every
        tet's level (T,).
        """
        corners = np.asarray(tets)[front_tets]                              # (nF, 4)
        edges = np.sort(corners[:, self._EDGES].reshape(-1, 2), axis=1).astype(np.int64)  # (6 nF, 2)
        level = np.repeat(np.asarray(tet_level)[front_tets], 6)
        n = len(vertex_positions)
        # one int64 key per edge: a 1-D unique is several times faster than unique(axis=0)
        _, first = np.unique(edges[:, 0] * n + edges[:, 1], return_index=True)
        t = level[first] / max(self.n_levels - 1, 1)
        colors = self.lut[np.round(t * (len(self.lut) - 1)).astype(np.intp)]
        return np.asarray(vertex_positions)[edges[first].reshape(-1)], np.repeat(colors, 2, axis=0)

    def from_simulator(self, sim):
        """:meth:`arrays` of ``sim``'s current front (call it on the simulation thread)."""
        return self.arrays(sim.vertex_positions(), sim.model.tets, sim.front_tets, sim.model.tree.tet_level)
