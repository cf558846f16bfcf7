"""Simulator: steps a tree on an adaptively chosen tetrahedra front (METHOD.md 3).

``Simulator.step(frame_dt)`` advances exactly ``frame_dt`` seconds in substeps chosen from the
CFL bound of the current front (multi-rate: each front tet steps at the largest power-of-two
multiple of the fine substep its own CFL bound allows, see ``kernels.advance``), or, with
``integrator: implicit``, in ``steps_per_frame`` backward-Euler steps (``implicit``), applies the
commands queued since the last frame at the frame boundary, then updates the front. Same inputs
give bitwise the same results; ``snapshot()`` and ``restore()`` capture and reinstate the whole
dynamic state.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import asdict, dataclass, field

import numba
import numpy as np

from ..errors import InputError
from . import implicit, kernels, offsets, quadratic, residual
from .config import SimConfig, check_wrench, sim_config_from_dict
from .config import RegionSpec
from .front import (SwitchResult, build_layout, descend_to_trusted, front_index, front_owner, layout_strain,
                    load_switching_kernels, mark_refined, place_at_midpoints, rate_classes, stable_steps, tet_strain,
                    trusted_tets, update_front, vertex_changes)
from .loads import fixed_mask, handle_forces, handle_node_weights, torque_axes
from .model import SimModel, build_model
from .threads import ThreadPolicy


@dataclass
class FrameStats:
    """Statistics of one frame."""

    frame: int
    time: float                      # s, simulated time at the end of the frame
    tets_per_level: list             # front tets per level after this frame's front update
    front_tets: int                  # the same, in all
    refinements: int
    coarsenings: int
    hanging: int
    substeps: int                    # fine substeps (implicit: backward-Euler steps)
    dt: float                        # s, fine substep length (implicit: step length)
    tets_per_rate: list              # front tets this frame stepped, stepping 1, 2, 4, ... fine substeps at once
    tet_updates: int                 # tet force evaluations this frame (the cost that counts; implicit: forces,
    #                                  tangent products, diagonals and strain passes, each over the front)
    wall_time: float                 # s, wall time of the frame (stepping + front update)
    step_time: float                 # s, wall time of the substeps alone
    max_strain: float
    guard_events: int                # retries or resets this frame
    guard_resets: int

    def as_dict(self):
        """Plain dict (JSON-friendly)."""
        return asdict(self)


@dataclass
class _Pending:
    handle_forces: dict = field(default_factory=dict)  # name -> (force (3,), torque (3,))


#: most fine substeps in one kernel call: a call's schedule and peak-strain rows take ~100 B a
#: substep, and a stiff body's frame can take 10^8 substeps (steel with the default Kelvin-Voigt
#: damping: 238M), which as one call grew the process by gigabytes and held off Ctrl-C until it
#: ended. Slices start on steps of the slowest class, so the bits are those of one call.
MAX_CALL_SUBSTEPS = 1 << 16
#: a frame taking more fine substeps than this is named, with why and what helps, before the body moves
STIFF_FRAME_SUBSTEPS = 20000


def _levels_with_finer_vertices(n_levels):
    """Say which levels of a tree of ``n_levels`` have finer vertices (the quadratic elements' edge midpoints)."""
    if n_levels < 2:  # "levels 0..-1" it said
        return "a tree of one level has none: build it with levels: 1 or more"
    return f"the tree's levels 0..{n_levels - 2} do"


def _read_only(a):
    """Return a read-only view of ``a``: what a property hands out of state the simulator owns."""
    view = a.view()
    view.flags.writeable = False
    return view


class Simulator:
    """Adaptive explicit FEM on a :class:`TetTree` (ROS-free; arrays in, arrays out).

    Parameters: ``tree`` (a TetTree, or a prebuilt SimModel), ``config`` (SimConfig or the
    ``simulation:`` dict of a scene). Modes: ``adaptive`` (front chosen every
    ``update_every`` frames), ``finest`` (pinned to the leaves, the paper's "existing method"),
    ``level`` (pinned to ``config.level``); one code path for all three.
    """

    def __init__(self, tree, config=None):
        self.model = tree if isinstance(tree, SimModel) else build_model(tree)
        # its own copy: its construction settings are fixed on it at the end (SimConfig.fix), not on the caller's
        self.config = copy.deepcopy(config) if isinstance(config, SimConfig) else sim_config_from_dict(config)
        m = self.model
        cfg = self.config
        L = m.n_levels
        if cfg.level >= L:
            raise InputError(f"simulation.level {cfg.level} does not exist: the tree has levels 0..{L - 1}")
        if cfg.element == "quadratic" and cfg.mode == "finest":
            raise InputError("simulation.element quadratic: the leaves have no finer vertices for edge midpoints; "
                             "use mode level or adaptive")
        if cfg.element == "quadratic" and cfg.level >= L - 1:
            raise InputError(f"simulation.element quadratic: level {cfg.level} has no finer vertices for its edge "
                             f"midpoints ({_levels_with_finer_vertices(L)})")
        # quadratic elements (sim/quadratic.py) over their children's layout, None for linear tets,
        # gathered from per-level rows built on first use
        self._elements = None
        self._element_tables = quadratic.ElementTables(self.model) if cfg.element == "quadratic" else None
        self.fixed = fixed_mask(m.rest_positions, cfg.fixed)
        lo, hi = m.rest_positions.min(0), m.rest_positions.max(0)
        bounds = f"the body's bounds {lo.round(4).tolist()} .. {hi.round(4).tolist()}"
        for spec in cfg.fixed:  # as for handles: an empty one is a mistake, not a choice
            if not spec.select(m.rest_positions).any():
                raise InputError(f"simulation.fixed region '{spec.name}' holds no vertex of the body (check it "
                                 f"against {bounds})")
        self.handle_masks = {h.name: h.select(m.rest_positions) for h in cfg.handles}
        for name, mask in self.handle_masks.items():
            if not mask.any():
                raise InputError(f"handle '{name}' holds no vertex of the body (check its centre and radius "
                                 f"against the body's bounds {m.rest_positions.min(0).round(4).tolist()} .. "
                                 f"{m.rest_positions.max(0).round(4).tolist()})")
        self.ground_z = (float(m.rest_positions[:, 2].min()) if cfg.ground_z is None else cfg.ground_z)
        if cfg.ground_enabled and self.ground_z > lo[2] + 0.01 * max(hi[2] - lo[2], 1e-9):
            # the body would start inside the plane: every frame's contact then tore it (a guard event each)
            raise InputError(f"simulation.ground.z {self.ground_z:g} m is above the body's lowest rest point "
                             f"{lo[2]:.4g} m ({bounds}): the body would start inside the ground; lower it, or "
                             f"z: auto puts the plane at the body's lowest point")
        self._pool_x = m.rest_positions.copy()
        self._pool_v = np.zeros_like(self._pool_x)
        self.time = 0.0
        self.frame = 0
        self.handle_commands = {h.name: (h.force.copy(), h.torque.copy()) for h in cfg.handles}
        for i, h in enumerate(cfg.handles):
            try:
                self._check_torque(h.name, self.handle_masks[h.name], h.torque)
            except InputError as exc:
                raise InputError(f"simulation.handles[{i}]: {exc}") from None
        self._pending = _Pending()
        self.thread_policy = ThreadPolicy(frame_rate=cfg.frame_rate)  # see set_threads (explicit only)
        # implicit integrator: counts (implicit.STAT_*) of the last frame and of the run
        self.implicit_stats = np.zeros(implicit.N_STATS, dtype=np.int64)
        self.implicit_totals = np.zeros(implicit.N_STATS, dtype=np.int64)
        self.totals = {"refinements": 0, "coarsenings": 0, "guard_events": 0, "guard_resets": 0,
                       "substeps": 0}
        # frame at which each tet was last refined: a parent may coarsen only min_dwell frames
        # later, which stops a vibrating body from flickering between levels every frame
        self._refined_at = np.full(len(m.tets), -(1 << 30), dtype=np.int64)
        self._scene_handles = frozenset(self.handle_masks)
        # stress offsets (switching.stress_offset): global ids (k,) sorted and their rows (k, 12):
        # Voigt 2nd Piola-Kirchhoff prestress [Pa] and the Green strain it was taken at (offsets.py)
        self._offset_ids = np.zeros(0, dtype=np.int32)
        self._offset_values = np.zeros((0, 12))
        # and the vertices off the front that left it then: pool ids (k,) sorted and their offset
        # from their parent edge's midpoint in the holding tet's rest space (k, 3) [m]
        self._detail_ids = np.zeros(0, dtype=np.int32)
        self._detail_values = np.zeros((0, 3))
        self._residual_work = None  # the residual indicator's scratch arrays, made on first use
        if cfg.mode == "adaptive":
            # a finer initial front counts as refined at frame 0: every tet coarser than its level is
            # held min_dwell frames, so that the first coarsening is judged on a deformed body (at rest
            # every tet would coarsen at once); the tets the trust rule descends through never coarsen
            self._refined_at[:m.tree.level_offsets[cfg.level]] = 0
        self._set_front(self._initial_front())
        self.last_stats = None
        self._initial_state = self.snapshot()
        self.config.fix()

    # ------------------------------------------------------------------ front bookkeeping
    def _initial_front(self):
        tree = self.model.tree
        level = {"finest": tree.n_levels - 1}.get(self.config.mode, self.config.level)
        if self.config.element == "quadratic":  # the layout is the children's: they hold every node
            level += 1
        front = np.arange(tree.level_offsets[level], tree.level_offsets[level + 1], dtype=np.int32)
        if self.config.mode == "adaptive" and self.config.element == "linear":
            # what the first update would refine anyway, from the start (a T10 reads its leaves' C)
            front = descend_to_trusted(self.model, front, trusted_tets(self.model, self.config.max_bounds_gap))
        return front

    def _set_front(self, front_tets, owner=None):
        """Install a front: rebuild the compact layout and gather the compact state.

        ``owner`` is :func:`front_owner` of it when the caller has it already.
        """
        front_tets = np.asarray(front_tets, dtype=np.int32)
        self._layout_implicit = self.config.integrator == "implicit"
        if self.config.element == "quadratic":  # the layout has one class; the elements carry the rates
            tree = self.model.tree
            self.layout = lay = build_layout(self.model, front_tets, self.fixed, np.zeros(len(front_tets), np.int64))
            # the elements are the layout's parents, gathered from rows built once per level, by rate
            # class (multi-rate: an element steps 2^r fine substeps at once, r from its own bound)
            element_tets = np.unique(tree.tet_parent[lay.front_tets]).astype(np.int32)
            omega = self._element_tables.gather_omega(element_tets)
            dt = quadratic.stable_steps(omega, self.config.kelvin_voigt, self.config.cfl)
            if self.config.multirate:
                self._dt_max, rate = rate_classes(dt, self.config.max_rate_ratio)
            else:
                self._dt_max, rate = float(dt.min()), np.zeros(len(dt), dtype=np.int64)
            order = np.lexsort((element_tets, rate))
            self._elements = el = self._element_tables.gather(element_tets[order], lay)
            self._element_omega = omega[order]
            self._element_rate_offsets = np.searchsorted(rate[order], np.arange(rate.max() + 2)).astype(np.int64)
            self._element_strain = np.zeros((len(el.element_tets), 6))
            # the element row of each child on the layout, for the per-tet outputs
            row_of = np.empty(len(element_tets), dtype=np.int64)
            row_of[order] = np.arange(len(order))
            self._child_element = row_of[np.searchsorted(element_tets, tree.tet_parent[lay.front_tets])]
            # hanging vertices sit on the coarse elements' quadratic faces (the linear layout's midpoints
            # would leave a gap there, and a strain jump the indicator refines on)
            self._hang_nodes, self._hang_w = quadratic.hanging_weights(self.model, lay)
            # switching reads the elements as its front, and new vertices the element that held them
            self._element_index = front_index(self.model, el.element_tets)
            self._element_owner = front_owner(self.model, el.element_tets)
        else:
            dt = self._stable_dt(front_tets)
            if self.config.multirate and not self._layout_implicit:  # implicit: every tet takes every step
                self._dt_max, rate = rate_classes(dt, self.config.max_rate_ratio)  # the fine substep bound
            else:
                self._dt_max = float(dt.min())
                rate = np.zeros(len(front_tets), dtype=np.int64)
            self.layout = lay = build_layout(self.model, front_tets, self.fixed, rate)
        self._x = np.take(self._pool_x, lay.active, axis=0)  # a quarter of positions[active]'s time
        self._v = np.take(self._pool_v, lay.active, axis=0)
        n = len(lay.active)
        self._f = np.zeros((n, 3))
        # the explicit kernel's vertex state, packed at each frame's start (an implicit layout has none)
        self._state = None if self._layout_implicit else kernels.make_state(lay.rest, self._x, self._v)
        self._fbuf = np.zeros((kernels.N_CHUNKS, n, 3))  # the kernel keeps it zero between calls
        ranges = kernels.chunk_vertex_ranges(lay.rate_offsets, lay.local_tets, n, kernels.N_CHUNKS)
        self._chunk_vlo, self._chunk_vhi = ranges  # per depth and chunk: the vertices its tets touch
        # the strains of the new front at the current deformation, so that the outputs (and the
        # guard) read the state the body is in, not zeros, until the next substep overwrites them
        self._strain = layout_strain(self.model, lay, self._x)
        # (T,) front tet holding each tet; the handles and every output below read it
        self._owner = front_owner(self.model, lay.front_tets) if owner is None else owner
        self._index = front_index(self.model, lay.front_tets)  # what switching reads every frame
        self._render_embedding = None  # (corner pool ids (R, 4), barycentric (R, 4)) on this front
        self._handle_local = {name: self._handle_nodes(mask) for name, mask in self.handle_masks.items()}
        # the front rows of the tets that hold a stress offset (all of them are on this front)
        self._offset_rows = self._index.pos_of[self._offset_ids]
        self._offset_local = np.ascontiguousarray(lay.local_tets[self._offset_rows])
        self._offset_front_ids = np.ascontiguousarray(lay.front_tets[self._offset_rows])
        # implicit integrator: row-major Dm^-1 and volumes of the front (gathered only for an implicit
        # layout: step() rebuilds the layout when the integrator changes), and the warm start of its
        # conjugate gradients (the last step's velocity change; a new front starts from zero)
        self._implicit_B, self._implicit_vol = (implicit.front_arrays(self.model, lay) if self._layout_implicit
                                                else (None, None))
        self._dv = np.zeros((n, 3))

    def _handle_nodes(self, mask):
        """(compact nodes, weights [kg]) carrying the load of the pool vertices in ``mask`` on this front."""
        ids = np.flatnonzero(mask)
        return handle_node_weights(self.model, self._owner, ids, self.model.vertex_leaf_mass[ids],
                                   self.layout.local_of)

    def stable_dt(self, tet_ids=None):
        """Largest stable step [s] (k,) of global tets ``tet_ids`` (default: the front) on their own.

        As linear tets; with quadratic elements the default is each element's own bound (nE,),
        in the order of ``quadratic_elements.element_tets``.
        """
        if tet_ids is None and self._elements is not None:
            return quadratic.stable_steps(self._element_omega, self.config.kelvin_voigt, self.config.cfl)
        if tet_ids is None:
            return self._stable_dt(self.layout.front_tets)
        ids = np.arange(len(self.model.tets))[np.asarray(tet_ids)]  # numpy's indexing rules and errors
        return self._stable_dt(ids.reshape(-1)).reshape(ids.shape)

    def _stable_dt(self, front_tets):
        """Largest stable step [s] (nF,) of each tet: ``cfl`` times CFL ``h / c`` with Kelvin-Voigt damping.

        ``omega = 2 c / h`` per tet; for strain-rate damping ``zeta = beta omega / 2`` the
        central-difference bound is ``(2 / omega) (sqrt(1 + zeta^2) - zeta)`` (:func:`front.stable_steps`).
        """
        return stable_steps(self.model, front_tets, self.config.kelvin_voigt, self.config.cfl)

    def _sync_pool(self):
        """Write the compact state back into the pool arrays."""
        self._pool_x[self.layout.active] = self._x
        self._pool_v[self.layout.active] = self._v

    # ------------------------------------------------------------------ commands
    def set_handle_force(self, name, force=(0.0, 0.0, 0.0), torque=(0.0, 0.0, 0.0)):
        """Queue a force (3,) [N] and torque (3,) [N m] on a handle, applied from the next frame on.

        InputError for a torque the handle cannot carry: any torque on a handle of one point, the
        component along the line of a handle whose vertices are collinear (forces on a line
        give no moment about it; such a torque was dropped without a word).
        """
        if name not in self.handle_masks:
            raise InputError(f"no handle named {name!r}; handles: {sorted(self.handle_masks)}")
        f, t = check_wrench(force, torque, where=f"handle {name!r}")  # three finite numbers each (copies)
        self._check_torque(name, self.handle_masks[name], t)
        self._pending.handle_forces[name] = (f, t)

    def _check_torque(self, name, mask, torque):
        """Refuse (InputError) a ``torque`` (3,) [N m] with a part the handle on ``mask`` cannot carry.

        :func:`loads.torque_axes` of its rest vertices: one point carries none, a line none along it.
        """
        if not np.any(torque != 0.0):
            return
        ids = np.flatnonzero(mask)
        axes = torque_axes(self.model.rest_positions[ids], self.model.vertex_leaf_mass[ids])
        along = axes @ torque
        if not np.any(np.abs(along) > 1e-9 * np.linalg.norm(torque)):
            return
        if len(axes) == 3:
            raise InputError(f"handle {name!r}.torque: the handle holds a single point ({len(ids)} vertex"
                             f"{'es' if len(ids) != 1 else ''}), which takes a force but no torque; a torque needs "
                             f"vertices across a plane")
        if len(axes) == 1:
            axis = ", ".join(f"{a:.3g}" for a in axes[0])
            raise InputError(f"handle {name!r}.torque: the handle's {len(ids)} vertices lie on a line along "
                             f"[{axis}], and forces on a line give no moment about it: the torque's "
                             f"{abs(float(along[0])):.4g} N m along it cannot act (give the part across the "
                             f"line only, or a handle of vertices across a plane)")
        raise InputError(f"handle {name!r}.torque: the handle cannot carry this torque")  # pragma: no cover

    def set_T3(self, value):
        """Change the refinement threshold ``switching.T3`` from the next front update on.

        The config's schema validates it (InputError naming ``simulation.switching.T3``).
        """
        self.config.T3 = value

    @property
    def handle_names(self):
        """Names of the handles (the scene's and those added at run time), sorted."""
        return sorted(self.handle_masks)

    def handle_vertices(self, name):
        """(k,) int64 pool ids of the rest-space vertices a handle holds."""
        if name not in self.handle_masks:
            raise InputError(f"no handle named {name!r}; handles: {sorted(self.handle_masks)}")
        return np.flatnonzero(self.handle_masks[name])

    def add_handle(self, name, vertices=None, region=None, force=(0.0, 0.0, 0.0), torque=(0.0, 0.0, 0.0)):
        """Create a handle at run time on pool ``vertices`` (k,) or a geometric ``region``.

        ``region``: a :class:`~tet_adaptive_ros.material.Region`. The initial force (3,) [N] and
        torque (3,) [N m] act from the next frame on. Takes effect at once for the outputs; the
        handle is part of :meth:`snapshot`. Raises InputError for a taken name or an empty set.
        """
        if not isinstance(name, str):  # add_handle(7) made '7', which set_handle_force(7) could not find
            raise InputError(f"a handle's name must be text, got {type(name).__name__} {name!r}")
        if not name:
            raise InputError("a handle needs a name")
        if name in self.handle_masks:
            raise InputError(f"a handle named {name!r} exists already")
        if (vertices is None) == (region is None):
            raise InputError(f"handle {name!r}: give vertices or a region, not both or neither")
        if vertices is not None:
            given = np.asarray(vertices).reshape(-1)
            if len(given) and not np.issubdtype(given.dtype, np.integer):  # 1.7 was taken as vertex 1
                raise InputError(f"handle {name!r}: vertex ids must be integers, got {given.dtype}")
            vertices = given.astype(np.int64)
        mask = RegionSpec(name=name, region=region, vertices=vertices).select(self.model.rest_positions)
        if not mask.any():
            raise InputError(f"handle {name!r} holds no vertex of the body")
        _, t = check_wrench(force, torque, where=f"handle {name!r}")   # refused before the handle exists
        self._check_torque(name, mask, t)
        self.handle_masks[name] = mask
        self._handle_local[name] = self._handle_nodes(mask)
        self.handle_commands[name] = (np.zeros(3), np.zeros(3))
        self.set_handle_force(name, force, torque)

    def remove_handle(self, name):
        """Remove a handle added with :meth:`add_handle` (its load stops from the next frame on).

        The scene's own handles stay (set their force to zero instead): InputError for those.
        """
        if name not in self.handle_masks:
            raise InputError(f"no handle named {name!r}; handles: {sorted(self.handle_masks)}")
        if name in self._scene_handles:
            raise InputError(f"handle {name!r} belongs to the scene and cannot be removed; set its force to zero")
        del self.handle_masks[name], self._handle_local[name], self.handle_commands[name]
        self._pending.handle_forces.pop(name, None)

    @property
    def front_tets(self):
        """(nF,) int32 global ids of the current front."""
        return self.layout.front_tets

    @property
    def front_positions(self):
        """(n, 3) [m] positions of the front's vertices (``layout.active`` order): the array the kernels step.

        A view, not a copy: what is written here is what the next frame steps, unchecked (for
        kernel tests and benchmarks; :meth:`set_state` validates and keeps hanging vertices on
        their edges).
        """
        return self._x

    @property
    def stepped_tets(self):
        """(k,) int32 global ids of the tets stepped: the quadratic elements (``element: quadratic``), or the front."""
        return self.layout.front_tets if self._elements is None else self._elements.element_tets

    @property
    def quadratic_elements(self):
        """Return the quadratic elements stepped (``element: quadratic``: ``quadratic.QuadraticElements``), or None."""
        return self._elements

    @property
    def front_velocities(self):
        """(n, 3) [m/s] velocities of the front's vertices, a view like :attr:`front_positions`."""
        return self._v

    @property
    def positions(self):
        """(V, 3) [m] positions of the whole vertex pool, read-only: the front's vertices as stepped.

        A vertex off the front keeps the value it had when it left it (:meth:`vertex_positions`
        places every vertex by the front tet that holds it); :meth:`set_state` changes them.
        """
        self._sync_pool()
        return _read_only(self._pool_x)

    @property
    def velocities(self):
        """(V, 3) [m/s] velocities of the whole vertex pool, read-only, as :attr:`positions`."""
        self._sync_pool()
        return _read_only(self._pool_v)

    @property
    def implicit_warm_start(self):
        """(n, 3) [m/s] the last implicit step's velocity change (its CG's warm start; zero on a new front), a copy."""
        return self._dv.copy()

    def explicit_kernel_arguments(self, n_sub, dt, threads=1, f_ext=None, own=False):
        """Return the arguments of :func:`~tet_adaptive_ros.sim.kernels.advance` on this front, a dict in its order.

        ``n_sub`` fine substeps of ``dt`` seconds on ``threads`` numba threads, external forces
        ``f_ext`` (n, 3) [N] (zero if None). With ``own`` False (the default) the arrays the
        kernel steps (state, positions, velocities, force buffers, strains) are fresh copies of
        the simulator's, so ``kernels.advance(*args.values())`` leaves the simulator as it was;
        with True they are its own (what :meth:`step` passes). Entries can be replaced by name
        before the call (another material table: ``C`` with its :func:`kernels.pack_materials`
        views ``Cp``, ``Ciso``, ``iso``).
        """
        lay, cfg, m = self.layout, self.config, self.model
        x, v = (self._x, self._v) if own else (self._x.copy(), self._v.copy())
        if own:
            state, fbuf, f, strain = self._state, self._fbuf, self._f, self._strain
        else:
            state = kernels.make_state(lay.rest, x, v)
            fbuf, f, strain = np.zeros_like(self._fbuf), np.zeros_like(self._f), self._strain.copy()
        return {"n_sub": int(n_sub), "dt": float(dt), "rate_offsets": lay.rate_offsets,
                "vert_offsets": lay.vert_offsets, "vert_rate": lay.vert_rate, "local_tets": lay.local_tets,
                "rest_shape": lay.rest_shape, "tet_mat": lay.tet_mat, "state": state, "x": x, "v": v,
                "X": lay.rest, "C": m.C_table, "Cp": m.C_packed, "Ciso": m.C_lame, "iso": m.C_isotropic,
                "beta": cfg.kelvin_voigt, "fbuf": fbuf, "vlo": self._chunk_vlo, "vhi": self._chunk_vhi, "f": f,
                "f_ext": np.zeros_like(x) if f_ext is None else f_ext, "inv_mass": lay.inv_mass,
                "free": lay.free, "hang": lay.hang, "hang_a": lay.hang_a, "hang_b": lay.hang_b,
                "gravity": cfg.gravity, "mass_damping": cfg.mass_damping, "ground_z": self.ground_z,
                "friction": cfg.friction, "use_ground": cfg.ground_enabled, "strain_out": strain,
                "strain_limit": cfg.strain_limit, "threads": int(threads)}

    def set_front(self, front_tets):
        """Install a front (nF,) of global tet ids that covers the body once, e.g. to pin one in ``mode: level``.

        Covers once: no tet and its ancestor together. Vertices that join the front take the
        position and velocity of their edge midpoint; in ``mode: adaptive`` switching goes on
        from it at the next frame. With ``element: quadratic`` the ids are the elements' (tets
        with finer vertices: the layout's ``front_tets`` are their children), and joining vertices
        take the value of the T10 field that held them.
        """
        front_tets = self._checked_front(front_tets)
        tree = self.model.tree
        if self._elements is not None:
            if tree.tet_level[front_tets].max() >= tree.n_levels - 1:
                raise InputError(f"quadratic elements need tets with finer vertices (levels 0..{tree.n_levels - 2}); "
                                 "the leaves have none")
            front_tets = np.sort(tree.tet_children[front_tets].ravel())
        self._sync_pool()
        self._switch_front(front_tets)

    def _checked_front(self, front_tets):
        """Return ``front_tets`` as sorted unique int32 ids, or an InputError unless they cover the body once."""
        front_tets = np.asarray(front_tets)
        if front_tets.ndim != 1 or not (np.issubdtype(front_tets.dtype, np.integer) or len(front_tets) == 0):
            raise InputError(f"front tet ids must be a 1-d array of integers, got shape {front_tets.shape} "
                             f"of {front_tets.dtype}")
        n_tets = len(self.model.tets)
        if len(front_tets) == 0 or front_tets.min() < 0 or front_tets.max() >= n_tets:
            raise InputError(f"front tet ids must lie in [0, {n_tets})")
        front_tets = np.unique(front_tets.astype(np.int32))
        tree = self.model.tree
        # every leaf must have exactly one front tet among itself and its ancestors
        cover = np.zeros(n_tets, dtype=np.int32)
        cover[front_tets] = 1
        for lev in range(1, tree.n_levels):
            lo, hi = tree.level_offsets[lev], tree.level_offsets[lev + 1]
            cover[lo:hi] += cover[tree.tet_parent[lo:hi]]
        leaves = cover[tree.level_offsets[-2]:tree.level_offsets[-1]]
        if not np.all(leaves == 1):
            raise InputError("the front must cover every leaf exactly once (a tet and its ancestor, or a gap)")
        return front_tets

    def set_state(self, positions=None, velocities=None):
        """Overwrite the pool positions and/or velocities (V, 3) [m, m/s] of the front's vertices.

        E.g. an initial condition. Fixed vertices keep their rest state; hanging vertices are
        put back on their edges, so the state stays one the front can hold.
        """
        lay = self.layout
        for name, new, buf in (("positions", positions, self._x), ("velocities", velocities, self._v)):
            if new is None:
                continue
            new = np.asarray(new, dtype=np.float64)
            if new.shape != self._pool_x.shape or not np.all(np.isfinite(new)):
                raise InputError(f"{name} must be a finite array of shape {self._pool_x.shape}")
            buf[lay.free] = new[lay.active[lay.free]]
            if self._elements is not None:  # on the coarse elements' quadratic faces (buf in both slots)
                quadratic.place_hanging(buf, buf, lay.hang, self._hang_nodes, self._hang_w)
            else:
                for k in range(len(lay.hang)):  # coarsest first: an end may itself hang (few, not a hot path)
                    buf[lay.hang[k]] = 0.5 * (buf[lay.hang_a[k]] + buf[lay.hang_b[k]])
        self._sync_pool()
        self._strain = np.ascontiguousarray(tet_strain(self.model, lay.front_tets, self._pool_x))

    def reset(self):
        """Go back to the state the simulator was created in; handles added at run time are removed.

        That state: rest, the initial front, the scene's handles with their initial commands.
        """
        self.restore(self._initial_state)
        self.last_stats = None

    # ------------------------------------------------------------------ stepping
    def step(self, frame_dt):
        """Advance exactly ``frame_dt`` seconds; returns this frame's :class:`FrameStats`."""
        frame_dt = float(frame_dt)
        if not (frame_dt > 0.0 and math.isfinite(frame_dt)):
            raise InputError(f"frame_dt must be positive and finite, got {frame_dt!r}")
        t_frame = time.perf_counter()
        cfg = self.config
        is_implicit = cfg.integrator == "implicit"
        if self._elements is not None and is_implicit:
            raise InputError("simulation.element quadratic needs the explicit integrator")
        if is_implicit != self._layout_implicit:  # the integrator was changed: rate classes are rebuilt
            self._sync_pool()
            self._set_front(self.layout.front_tets)
        self.implicit_stats[:] = 0
        self.handle_commands.update(self._pending.handle_forces)
        self._pending = _Pending()
        guard_events = guard_resets = 0
        x0, v0 = self._x.copy(), self._v.copy()
        substeps = tet_updates = 0
        step_time = 0.0
        attempt = 0
        while True:
            if is_implicit:
                n_sub = cfg.steps_per_frame * (2 ** attempt)
            else:
                # whole steps of the slowest class per frame, so that every class ends on the frame
                n_sub = self.fine_substeps(frame_dt) * (2 ** attempt)
            dt = frame_dt / n_sub
            f_ext = self._external_forces()
            advance = self._advance_implicit if is_implicit else self._advance
            done, updates, seconds = advance(n_sub, dt, f_ext)
            step_time += seconds
            substeps += done
            tet_updates += updates
            ok = done == n_sub and np.isfinite(self._x).all() and np.isfinite(self._v).all()
            if ok:
                break
            guard_events += 1
            # the switching front's rows that tripped the guard (the elements', for quadratic tets)
            tripped = self._strain if self._elements is None else self._element_strain
            bad = ~np.all(np.abs(tripped) <= cfg.strain_limit, axis=1)
            self._x[:], self._v[:] = x0, v0
            self._dv[:] = 0.0  # a retry's warm start must not carry the failed attempt
            if attempt >= cfg.max_retries:
                # could not step it: keep the last good state and stop its motion
                self._v[:] = 0.0
                guard_resets += 1
                break
            attempt += 1
            if cfg.mode == "adaptive" and bad.any():
                self._sync_pool()
                res = self._update_front(force_refine=bad)
                if res.refined:
                    self.totals["refinements"] += res.refined
                    self._switch_front(res.front_tets)
                    x0, v0 = self._x.copy(), self._v.copy()
        max_strain = float(np.abs(self._strain).max(initial=0.0)) if guard_resets == 0 else float("nan")
        per_rate = np.diff(self.layout.rate_offsets).tolist()
        self.time += frame_dt
        self.frame += 1
        refined = coarsened = 0
        if cfg.mode == "adaptive" and self.frame % cfg.update_every == 0:
            self._sync_pool()
            departed = None
            if len(self._offset_rows):  # offsets hold near the state they were taken in
                departed = np.zeros(len(self.layout.front_tets), dtype=bool)
                departed[self._offset_rows] = offsets.departed(self._strain[self._offset_rows], self._offset_values)
            res = self._update_front(force_refine=departed, dwell=(self._refined_at, self.frame, cfg.min_dwell))
            refined, coarsened = res.refined, res.coarsened
            if refined or coarsened:
                self._switch_front(res.front_tets)
        self.totals["refinements"] += refined
        self.totals["coarsenings"] += coarsened
        self.totals["guard_events"] += guard_events
        self.totals["guard_resets"] += guard_resets
        self.totals["substeps"] += substeps
        self.implicit_totals += self.implicit_stats
        simulated = self.stepped_tets
        levels = np.bincount(self.model.tree.tet_level[simulated], minlength=self.model.n_levels)
        if self._elements is not None:
            per_rate = np.diff(self._element_rate_offsets).tolist()
        self.last_stats = FrameStats(
            frame=self.frame, time=self.time, tets_per_level=levels.tolist(),
            front_tets=int(len(simulated)), refinements=refined, coarsenings=coarsened,
            hanging=int(len(self.layout.hang)), substeps=int(substeps), dt=frame_dt / max(n_sub, 1),
            tets_per_rate=per_rate, tet_updates=int(tet_updates),
            wall_time=time.perf_counter() - t_frame, step_time=step_time,
            max_strain=float(max_strain), guard_events=guard_events, guard_resets=guard_resets)
        return self.last_stats

    def _advance(self, n_sub, dt, f_ext):
        """Step ``n_sub`` fine substeps in the slices (and thread counts) the thread policy picks.

        Returns ``(substeps done, tet updates, seconds)``. Slices start on steps of the slowest
        class, so the result is bitwise that of one call whatever the slicing.
        """
        lay = self.layout
        el = self._elements
        if el is not None:  # quadratic elements: one rate; an update is one Gauss point's evaluation
            cfg = self.config

            def call(n, threads):
                k, _ = quadratic.advance(n, dt, self._element_rate_offsets, el.nodes, el.corner_grads, el.weights,
                                         el.C, el.lame, el.isotropic, cfg.kelvin_voigt, self._x, lay.rest, self._v,
                                         f_ext, lay.inv_mass, lay.free, cfg.gravity, cfg.mass_damping, self.ground_z,
                                         cfg.friction, cfg.ground_enabled, lay.hang, self._hang_nodes, self._hang_w,
                                         self._fbuf, self._f, self._element_strain, cfg.strain_limit, threads)
                return k, 4 * self._tet_updates(k)

            try:
                return self._sliced(n_sub, self._period(),
                                    kernels.can_use_threads(4 * len(el.element_tets), len(lay.active)), call)
            finally:
                self._strain[:] = self._element_strain[self._child_element]
        # the kernel's vertex state (displacements) lives through the frame's slices: x is
        # written out from it after each, and a slice never re-reads it (that would round)
        args = self.explicit_kernel_arguments(n_sub, dt, f_ext=f_ext, own=True)
        kernels.pack_state(lay.rest, self._x, self._v, args["state"])

        def call(n, threads):
            args["n_sub"], args["threads"] = n, threads
            # the kernel's peak strain includes earlier firings; the frame reports each tet's last
            k, _ = kernels.advance(*args.values())
            return k, self._tet_updates(k)

        return self._sliced(n_sub, self._period(), kernels.can_use_threads(len(lay.front_tets), len(lay.active)),
                            call)

    def _sliced(self, n_sub, period, can_thread, call):
        """Run ``call(substeps, threads) -> (done, updates)`` over the slices of a frame the thread policy picks.

        ``period``: slices start on multiples of it (the slowest rate class's step); ``can_thread``:
        whether the front may use more than one thread. Returns ``(done, updates, seconds)``.
        """
        cap = numba.get_num_threads()
        policy = self.thread_policy
        policy.begin_frame(n_sub, period, cap, can_thread)
        done = updates = 0
        seconds = 0.0
        try:
            while True:
                part = policy.next_slice()
                if part is None:
                    break
                n, threads = part
                numba.set_num_threads(threads)
                t0 = time.perf_counter()
                k = u = 0
                longest = max(period, MAX_CALL_SUBSTEPS // period * period)
                while k < n:  # a long slice in calls of bounded memory, signals handled between them
                    want = min(longest, n - k)
                    kk, uu = call(want, threads)
                    k += kk
                    u += uu
                    if kk < want:
                        break
                elapsed = time.perf_counter() - t0
                policy.record(threads, elapsed, u)
                done += k
                updates += u
                seconds += elapsed
                if k < n:  # the guard stopped it
                    break
        finally:
            numba.set_num_threads(cap)
        policy.end_frame()
        return done, updates, seconds

    def _advance_implicit(self, n_sub, dt, f_ext):
        """Step ``n_sub`` backward-Euler steps of ``dt`` seconds (:mod:`~tet_adaptive_ros.sim.implicit`).

        Returns ``(steps done, tet evaluations, seconds)`` like :meth:`_advance`. The measuring
        thread policy is bypassed (a frame of one or a few steps cannot be sliced into probes):
        by default (``set_threads(0)``) every pass runs on the calling thread, the safe choice
        on a shared machine, where a CG iteration's two fork/joins wait for a descheduled
        thread (the bunny ran 4x slower per tet on two threads beside another process);
        ``set_threads(k)`` with k >= 2 lets fronts of ``implicit.PARALLEL_MIN_TETS`` tets or more
        use up to k. Results do not depend on the count.
        """
        lay, cfg, m = self.layout, self.config, self.model
        stats = np.zeros(implicit.N_STATS, dtype=np.int64)
        threads = min(numba.get_num_threads(), max(1, self.thread_policy.threads))
        t0 = time.perf_counter()
        done, _ = implicit.implicit_advance(
            n_sub, dt, lay.local_tets, lay.tet_mat, self._implicit_B, self._implicit_vol, m.C_table, m.C_lame,
            m.C_isotropic, cfg.kelvin_voigt, self._x, self._v, self._dv, f_ext, lay.mass, lay.free,
            lay.hang, lay.hang_a, lay.hang_b, cfg.gravity, cfg.mass_damping, self.ground_z, cfg.friction,
            cfg.ground_enabled, self._strain, cfg.strain_limit, cfg.cg_tolerance, cfg.cg_max_iterations,
            cfg.newton_iterations, cfg.newton_tolerance, threads, stats)
        seconds = time.perf_counter() - t0
        self.implicit_stats += stats
        return int(done), implicit.tet_evaluations(stats, len(lay.front_tets)), seconds

    def set_threads(self, threads=0):
        """Set the numba thread count of the substep loop (see :mod:`~tet_adaptive_ros.sim.threads`).

        0 (the default) chooses, and keeps re-checking, by measuring, between one and the
        calling thread's numba thread count; ``k >= 1`` uses at most k. Results are bitwise the
        same whatever the choice.
        """
        threads = int(threads)
        if threads < 0:
            raise InputError(f"threads must be 0 (measured) or a positive count, got {threads}")
        self.thread_policy = ThreadPolicy(threads=threads, frame_rate=self.config.frame_rate)

    def fine_substeps(self, frame_dt):
        """Fine substeps [count] the next explicit frame of ``frame_dt`` seconds takes on the current front.

        A multiple of 2^R (R the slowest rate class) whose step stays under the front's bound;
        a guard retry takes twice as many.
        """
        period = self._period()
        return period * max(1, math.ceil(frame_dt / (period * self._dt_max) - 1e-9))

    def _rate_offsets(self):
        """(R+2,) int64 rows of each rate class among the stepped tets (the quadratic elements, or the front)."""
        return self.layout.rate_offsets if self._elements is None else self._element_rate_offsets

    def _period(self):
        """Fine substeps of the slowest rate class's step: frames and slices start on its multiples."""
        return 1 << (len(self._rate_offsets()) - 2)

    def _tet_updates(self, n_fine):
        """Count the tet force evaluations in ``n_fine`` fine substeps from a frame start.

        Class r fires at the multiples of 2^r.
        """
        offs = self._rate_offsets().tolist()  # a few classes: Python ints, no numpy temporaries per slice
        n_fine = int(n_fine)
        return sum((offs[r + 1] - offs[r]) * ((n_fine + (1 << r) - 1) >> r) for r in range(len(offs) - 1))

    def _update_front(self, force_refine=None, dwell=None):
        """One switching decision on the synced pool (:func:`front.update_front`); a :class:`SwitchResult`.

        Its ``front_tets`` is the layout's next front; on a change, this frame is recorded as the
        refinement time of the parents of what was refined. Quadratic elements switch as a front
        of their own (force_refine in its rows), each element's children being the layout's tets.
        """
        cfg, tree = self.config, self.model.tree
        if self._elements is None:
            res = update_front(self.model, self.layout.front_tets, self._strain, self._pool_x, cfg,
                               force_refine=force_refine, dwell=dwell, owner=self._owner, index=self._index,
                               residual=self._front_residual())
            index = self._index
        else:
            el, index = self._elements, self._element_index
            jumps = quadratic.face_jumps(self.model, el, self._x, self._element_owner, index.pos_of)
            res = update_front(self.model, el.element_tets, self._element_strain, self._pool_x, cfg,
                               force_refine=force_refine, dwell=dwell, owner=self._element_owner, index=index,
                               element_jumps=jumps)
        if not (res.refined or res.coarsened):
            return SwitchResult(self.layout.front_tets, 0, 0)
        mark_refined(res.front_tets, index.pos_of, tree.tet_parent, self._refined_at, self.frame)
        if self._elements is not None:
            res = SwitchResult(np.sort(tree.tet_children[res.front_tets].ravel()), res.refined, res.coarsened)
        return res

    def front_residual(self):
        """(nF,) each front tet's residual indicator: how far the next finer level would move its edge midpoints.

        In units of the body's longest bounding-box edge, in the front's order (0 on leaves); see
        :mod:`.residual`. It reads the state at the last frame's end, with gravity and the handles'
        current loads; ``switching.indicator: residual`` refines the tets above ``residual_tol``.
        """
        self._sync_pool()
        return self._residual_of_pool()

    def _residual_of_pool(self):
        """front_residual() of the pool state as it is (the caller has synced it)."""
        if self._residual_work is None:
            self._residual_work = residual.ResidualWork(self.model)
        return residual.residual_indicator(self.model, self.layout.front_tets, self._pool_x, self.fixed,
                                           self.config.gravity, self._handle_accelerations(), self._residual_work)

    @property
    def _switches_on_residual(self):
        """Whether the front's switching reads the residual indicator (adaptive, ``indicator: residual``)."""
        return self.config.mode == "adaptive" and self.config.indicator == "residual"

    def _front_residual(self):
        """Return the residual of the synced pool when the switching reads it, else None."""
        return self._residual_of_pool() if self._switches_on_residual else None

    def _handle_accelerations(self):
        """(V, 3) [m/s^2] the handles' current loads per unit mass on the pool vertices, or None without any."""
        out = None
        for name, (force, torque) in self.handle_commands.items():
            if not (np.any(force) or np.any(torque)):
                continue
            ids = np.flatnonzero(self.handle_masks[name])
            weights = self.model.vertex_leaf_mass[ids]
            f = np.zeros((len(self._pool_x), 3))
            handle_forces(self._pool_x, ids, weights, force, torque, f)
            if out is None:
                out = np.zeros((len(self._pool_x), 3))
            out[ids] += f[ids] / np.where(weights > 0, weights, np.inf)[:, None]
        return out

    def _external_forces(self):
        f_ext = np.zeros_like(self._x)
        for name, (force, torque) in self.handle_commands.items():
            if np.any(force) or np.any(torque):
                nodes, weights = self._handle_local[name]
                handle_forces(self._x, nodes, weights, force, torque, f_ext)
        if len(self._offset_rows):
            # the prestress of the offset tets at the frame's start deformation: held for the frame
            # like the handles' loads (it turns with the tet from frame to frame)
            offsets.add_prestress_forces(self._offset_local, self._offset_front_ids, self._x, self.model.Dm_inv,
                                         self.model.rest_volume, self._offset_values, f_ext)
        return f_ext

    def _switch_front(self, new_front):
        """Move from the current front to ``new_front`` (pool state synced): offsets, new vertices, layout.

        With ``switching.stress_offset``, every tet that coarsens takes a stress offset from the
        tets it replaces (:func:`offsets.coarsening_offsets`), and the vertices that leave the
        front keep their offset from their parent edge's midpoint, in the rest space of the
        coarse tet that holds them (``F^-1`` of it), so that refining puts them back where the
        body had them, turned and stretched with it. Offsets of tets that leave the front are
        dropped.
        """
        new_front = np.asarray(new_front, dtype=np.int32)
        m = self.model
        old = self.layout.front_tets
        new_owner = front_owner(m, new_front)  # the new layout's too
        leaving, joining = vertex_changes(m.tets, new_front, self.layout.active, self.layout.local_of,
                                          m.tree.vertex_level)
        keep = new_owner[self._offset_ids] == self._offset_ids  # still on the front
        self._offset_ids, self._offset_values = self._offset_ids[keep], self._offset_values[keep]
        if self.config.stress_offset and self._elements is None:  # offsets are for linear coarse tets
            replaced, coarse, replaced_by = offsets.unique_holders(old, new_owner)  # now inside a coarser tet
            if len(replaced):
                rows, _ = offsets.lookup(self._offset_ids, self._offset_values, replaced)
                had = rows[:, :6]
                new_values, _ = offsets.coarsening_offsets(m, coarse, replaced, replaced_by, self._pool_x, had)
                self._offset_ids, self._offset_values = offsets.merge(self._offset_ids, self._offset_values,
                                                                      coarse, new_values)
                self._keep_details(leaving, new_owner)
        self._initialise_new_vertices(joining)
        self._set_front(new_front, owner=new_owner)

    def _keep_details(self, leaving, new_owner):
        """Store the rest-space offsets from their edge midpoints (k, 3) of the vertices ``leaving`` (k,) the front."""
        m, tree = self.model, self.model.tree
        if len(leaving) == 0:
            return
        holder = new_owner[m.vertex_leaf_tet[leaving]]
        ends = tree.vertex_parent_edge[leaving]
        detail = self._pool_x[leaving] - 0.5 * (self._pool_x[ends[:, 0]] + self._pool_x[ends[:, 1]])
        F = offsets.deformation_gradients(self._pool_x[m.tets[holder]], m.Dm_inv[holder])
        rest_detail = np.linalg.solve(F, detail[:, :, None])[:, :, 0]
        rest_detail[~np.all(np.isfinite(rest_detail), axis=1)] = 0.0
        self._detail_ids, self._detail_values = offsets.merge(self._detail_ids, self._detail_values,
                                                              leaving.astype(np.int32), rest_detail)

    def stress_offsets(self):
        """Return ``(tet_ids (k,) int32, offsets (k, 6) [Pa], strains (k, 6))`` of the front tets holding one (copies).

        Voigt second Piola-Kirchhoff prestress in each tet's material frame and the Green strain
        it was taken at (``switching.stress_offset``; the tet refines when its strain leaves that one,
        :func:`offsets.departed`).
        """
        return (self._offset_ids.copy(), self._offset_values[:, :6].copy(), self._offset_values[:, 6:].copy())

    def _initialise_new_vertices(self, new):
        """Give the vertices ``new`` (k,) that join the front the position and velocity of their edge midpoint.

        With quadratic elements, the value of the T10 field of the element that held each instead.
        ``new`` comes coarsest first (:func:`front.vertex_changes`) so that a new vertex on an edge
        of new vertices sees them set. Momentum is kept: lumped masses integrate the interpolated
        (linear) velocity exactly. A vertex that left the front with ``switching.stress_offset`` on
        gets its kept offset from the midpoint back, mapped by the current ``F`` of the tet that
        held it (see _switch_front).
        """
        if len(new) == 0:
            return
        if self._elements is not None:  # by the T10 field of the element that held each: no jolt
            holder = self._element_owner[self.model.vertex_leaf_tet[new]]
            self._pool_x[new] = quadratic.field_at(self.model, holder, new, self._pool_x)
            self._pool_v[new] = quadratic.field_at(self.model, holder, new, self._pool_v)
        else:
            self._place_on_edges(new)
        # a fixed vertex is held at rest whatever the front: on an edge with a free end its midpoint
        # has moved (the liver's held top, where it meets the free body)
        held = new[self.fixed[new]]
        self._pool_x[held] = self.model.rest_positions[held]
        self._pool_v[held] = 0.0

    def _place_on_edges(self, new):
        """Place the linear front's new vertices (k,) at their edge midpoints, or where they left (stress offsets)."""
        tree = self.model.tree
        detail, kept = offsets.lookup(self._detail_ids, self._detail_values, new)
        back = kept & ~self.fixed[new]
        if not back.any():  # the edge ends are of coarser levels: placing in order is placing level by level
            place_at_midpoints(self._pool_x, self._pool_v, new, tree.vertex_parent_edge)
        else:
            levels = tree.vertex_level[new]
            holder = self._owner[self.model.vertex_leaf_tet[new]]  # the front tet that held each one
            for lev in np.unique(levels):  # a handful of levels, not a loop per vertex
                sel = levels == lev
                place_at_midpoints(self._pool_x, self._pool_v, new[sel], tree.vertex_parent_edge)
                here = sel & back
                if here.any():  # where the body had them when they left (switching.stress_offset)
                    h = holder[here]
                    F = offsets.deformation_gradients(self._pool_x[self.model.tets[h]], self.model.Dm_inv[h])
                    self._pool_x[new[here]] += np.einsum("kij,kj->ki", F, detail[here])
        if kept.any():
            self._detail_ids, self._detail_values = offsets.drop(self._detail_ids, self._detail_values, new)

    # ------------------------------------------------------------------ outputs
    def vertex_positions(self):
        """Return the deformed positions (V, 3) [m] of the whole vertex pool, a copy.

        The front's vertices as stepped, every other vertex placed by the front tet that holds it
        (barycentric at rest).
        """
        self._sync_pool()
        m = self.model
        out = self._pool_x.copy()
        inactive = np.flatnonzero(self.layout.local_of < 0)
        if len(inactive):
            owner = self._owner[m.vertex_leaf_tet[inactive]]
            corners = m.tets[owner]
            X = m.rest_positions
            lam = np.einsum("kij,kj->ki", m.Dm_inv[owner], X[inactive] - X[corners[:, 0]])
            bary = np.concatenate([1.0 - lam.sum(axis=1, keepdims=True), lam], axis=1)
            out[inactive] = np.einsum("kc,kcd->kd", bary, self._pool_x[corners])
        return out

    def vertex_velocities(self):
        """Velocities (V, 3) [m/s] of the vertex pool, a copy (zero off the front)."""
        self._sync_pool()
        out = np.zeros_like(self._pool_v)
        out[self.layout.active] = self._pool_v[self.layout.active]
        return out

    def interpolated_positions(self, tet_per_level, bary_per_level):
        """Positions (R, 3) of embedded points, each placed by the front tet that holds it.

        tet_per_level (R, L) int32 and bary_per_level (R, L, 4) as in the tree's render embedding.
        """
        self._sync_pool()
        owner = self._owner[tet_per_level[:, -1]]
        lev = self.model.tree.tet_level[owner]
        bary = bary_per_level[np.arange(len(owner)), lev]
        corners = self._pool_x[self.model.tets[owner]]
        return np.einsum("rk,rkd->rd", bary, corners)

    def render_positions(self):
        """Deformed render-mesh vertices (R, 3) [m]."""
        if self._render_embedding is None:  # once per front: the node asks for it every published frame
            t = self.model.tree
            owner = self._owner[t.render_tet[:, -1]]
            bary = t.render_bary[np.arange(len(owner)), t.tet_level[owner]]
            self._render_embedding = (self.model.tets[owner], np.ascontiguousarray(bary))
        self._sync_pool()
        corners, bary = self._render_embedding
        return np.einsum("rk,rkd->rd", bary, self._pool_x[corners])

    def render_fields(self):
        """Per render vertex scalars for colouring: dict of (R,) arrays: youngs [Pa], level, strain."""
        t = self.model.tree
        owner = self._owner[t.render_tet[:, -1]]
        strain_full = np.zeros(len(self.model.tets))
        strain_full[self.layout.front_tets] = np.sqrt((self._strain ** 2).sum(axis=1))
        return {"youngs": t.youngs[t.render_tet[:, -1]], "level": t.tet_level[owner].astype(np.float64),
                "strain": strain_full[owner]}

    def energy(self):
        """Return the kinetic, elastic and gravitational potential energy [J] of the front (a dict)."""
        lay = self.layout
        kinetic = 0.5 * float(np.sum(lay.mass * np.sum(self._v ** 2, axis=1)))
        el = self._elements
        if el is not None:
            elastic = float(quadratic.elastic_energy(el.nodes, el.grads, el.weights, el.C, self._x))
        else:
            elastic = float(kernels.elastic_energy(lay.local_tets, lay.front_tets, lay.tet_mat, self._x,
                                                   self.model.Dm_inv, self.model.rest_volume, self.model.C_table))
        if len(self._offset_rows):  # the prestress's work V S_off . e
            ids = self._offset_front_ids
            F = offsets.deformation_gradients(self._x[self._offset_local], self.model.Dm_inv[ids])
            elastic += float(offsets.prestress_energy(F, self.model.rest_volume[ids], self._offset_values).sum())
        potential = -float(np.sum(lay.mass * (self._x @ self.config.gravity)))
        return {"kinetic": kinetic, "elastic": elastic, "potential": potential,
                "total": kinetic + elastic + potential}

    def momentum(self):
        """Return the linear momentum of the front, (3,) [kg m/s]."""
        return (self.layout.mass[:, None] * self._v).sum(axis=0)

    def untrusted_coarse_tets(self):
        """Count the coarse tets above ``switching.max_bounds_gap`` (never on an adaptive front).

        Returns ``{"tets", "volume_fraction" (of the level-0 volume, counted on the coarsest level
        holding each), "max_gap", "on_front" (how many are on the current front: pinned modes)}``.
        """
        m = self.model
        untrusted = ~trusted_tets(m, self.config.max_bounds_gap)
        # a region counts once: where its coarsest untrusted tet covers it
        parent = m.tree.tet_parent
        top = untrusted & ~np.where(parent >= 0, untrusted[np.maximum(parent, 0)], False)
        total = float(m.rest_volume[m.tree.level_range(0).start:m.tree.level_range(0).stop].sum())
        return {"tets": int(untrusted.sum()), "volume_fraction": float(m.rest_volume[top].sum() / total),
                "max_gap": float(m.tree.C_bounds_gap[untrusted].max(initial=0.0)),
                "on_front": int(untrusted[self.layout.front_tets].sum())}

    def warm_up(self, log=None, warn=None):
        """Step one frame and take it back.

        This loads (or compiles) every kernel of the stepping and switching path before the
        first real frame. The state is unchanged afterwards. ``log(message)``, when given, is
        told first if numba's cache is cold (a fresh install: compiling takes minutes), then
        what the user should know before the body moves: nothing holds it (it falls freely),
        coarse tets that cannot carry their leaves; those two go to ``warn(message)`` instead
        when it is given (a node's warning level).
        """
        cold = kernels.cache_is_warm() is False
        if self.config.integrator == "implicit":  # its kernels are compiled on their first use
            cold = cold or implicit.cache_is_warm() is False
        if self._switches_on_residual:
            cold = cold or residual.cache_is_warm() is False
        if self._elements is not None:
            cold = cold or kernels.cached_in_index((quadratic.advance,)) is False
        if log is not None and cold:
            log("compiling the simulation kernels: the first run after an install or upgrade takes a few "
                "minutes, later starts load them from numba's cache in seconds")
        notice = warn if warn is not None else log
        if notice is not None:
            cfg = self.config
            if not self.fixed.any() and not cfg.ground_enabled and np.any(cfg.gravity != 0.0):
                # a tree built from a bare mesh has an empty simulation block: say why it drops away
                notice(f"nothing holds the body (no simulation.fixed region, ground plane off): it falls freely "
                       f"under gravity ({', '.join(f'{g:g}' for g in cfg.gravity)}) m/s^2; set simulation.fixed, or "
                       f"simulation.ground {{enabled: true}} to rest it on the plane z = {self.ground_z:.4g} m")
            # quadratic elements read their leaves' C at their Gauss points, not the estimate
            held = self.untrusted_coarse_tets() if self._elements is None else {"tets": 0}
            if held["tets"]:
                front = "the finest front" if cfg.mode == "finest" else f"the pinned level {cfg.level}"
                where = (f"the {cfg.mode} front keeps them finer" if cfg.mode == "adaptive"
                         else f"{front} holds none of them" if not held["on_front"]
                         else f"{front} holds {held['on_front']} of them: its stiffness there may be off by up "
                              f"to that gap")
                notice(f"{held['tets']} coarse tets ({100 * held['volume_fraction']:.1f} % of the body) cover "
                       f"material a constant-strain tet cannot carry (layers, inclusions, interfaces: leaves' "
                       f"Voigt-Reuss gap up to {held['max_gap']:.3g}, above switching.max_bounds_gap "
                       f"{self.config.max_bounds_gap:g}); {where}")
        if self._elements is not None and self.config.mode == "adaptive":
            # every level an element front can reach, built now: a level's table is an eigenvalue
            # problem per element (3 s for the 12288 of the 98k-leaf box's level 1), which its first
            # refinement into that level would otherwise spend inside a frame
            for level in range(self.model.n_levels - 1):
                self._element_tables.table(level)
        frame_dt = 1.0 / self.config.frame_rate
        n_frame = self.fine_substeps(frame_dt) if self.config.integrator == "explicit" else 0
        if notice is not None and n_frame > STIFF_FRAME_SUBSTEPS:
            notice(self._stiff_step_notice(frame_dt, n_frame))
        snap = self.snapshot()
        last = self.last_stats
        # a few of its slowest steps load every kernel as well as a whole frame: a stiff body's
        # frame can take minutes
        self.step(min(frame_dt, frame_dt * MAX_CALL_SUBSTEPS / max(n_frame, 1)))
        self.restore(snap)
        self.last_stats = last
        # what runs only once the front has coarsening candidates or offset tets, which the
        # warm-up frame may not have: loaded now, not compiled inside a running frame
        load_switching_kernels(self.model, self._pool_x)
        offsets.load_kernels(self.model, self._x, self._pool_x)
        if self._switches_on_residual:
            self.front_residual()  # the warm-up frame reads it only when switching.update_every is 1

    def _stiff_step_notice(self, frame_dt, n_frame):
        """Say why a frame of ``frame_dt`` s takes ``n_frame`` fine substeps, what it costs and what helps."""
        cfg = self.config
        if self._elements is not None:
            damped, undamped = (float(np.min(quadratic.stable_steps(self._element_omega, beta, cfg.cfl)))
                                for beta in (cfg.kelvin_voigt, 0.0))
        else:
            damped, undamped = (float(np.min(stable_steps(self.model, self.layout.front_tets, beta, cfg.cfl)))
                                for beta in (cfg.kelvin_voigt, 0.0))
        cost = n_frame / frame_dt * len(self.stepped_tets) * 20e-9  # ~20 ns a tet update on one core
        why = (f"Kelvin-Voigt damping of {cfg.kelvin_voigt:g} s shortens the stiffest tet's stable step "
               f"{undamped / damped:.3g}x, to {damped:.3g} s (simulation.damping.kelvin_voigt: less lengthens it)"
               if undamped > 1.5 * damped else f"the stiffest tet's stable step is {damped:.3g} s")
        return (f"a frame of {1e3 * frame_dt:.4g} ms takes {n_frame} substeps: {why}; a simulated second costs "
                f"roughly {cost:.3g} s of computing; a stiff body steps at any step length with the implicit "
                f"integrator (simulation.integrator: implicit)")

    # ------------------------------------------------------------------ snapshot / restore
    def snapshot(self):
        """Return a deep copy of the whole dynamic state (dict of arrays and scalars)."""
        self._sync_pool()
        return {"body": self.model.tree.content_hash, "positions": self._pool_x.copy(),
                "velocities": self._pool_v.copy(),
                "front_tets": self.layout.front_tets.copy(), "time": self.time, "frame": self.frame,
                "handle_commands": {k: (f.copy(), t.copy()) for k, (f, t) in self.handle_commands.items()},
                "pending": {k: (f.copy(), t.copy()) for k, (f, t) in self._pending.handle_forces.items()},
                "totals": dict(self.totals), "refined_at": self._refined_at.copy(),
                "runtime_handles": {k: np.flatnonzero(m) for k, m in self.handle_masks.items()
                                    if k not in self._scene_handles},
                "implicit_dv": self._pool_dv(),
                "stress_offsets": (self._offset_ids.copy(), self._offset_values.copy()),
                "vertex_details": (self._detail_ids.copy(), self._detail_values.copy())}

    def _check_snapshot(self, snap):
        """Raise an InputError unless ``snap`` is a :meth:`snapshot` this simulator's body can take."""
        missing = [k for k in ("positions", "velocities", "front_tets", "time", "frame", "handle_commands",
                               "pending", "totals", "refined_at") if not isinstance(snap, dict) or k not in snap]
        if missing:
            raise InputError(f"not a Simulator.snapshot() (it lacks {', '.join(missing)})")
        body = snap.get("body")
        if body and self.model.tree.content_hash and body != self.model.tree.content_hash:
            raise InputError(f"the snapshot was taken on another body (tree {str(body)[:12]}, this simulator's "
                             f"{self.model.tree.content_hash[:12]})")
        V, T = len(self._pool_x), len(self.model.tets)
        for key in ("positions", "velocities", "implicit_dv"):
            if key in snap:
                a = np.asarray(snap[key])
                if a.shape != (V, 3) or not np.all(np.isfinite(a)):
                    raise InputError(f"snapshot {key}: a finite ({V}, 3) array is what this body takes, got "
                                     f"shape {a.shape}: a snapshot of another body")
        if np.shape(snap["refined_at"]) != (T,):
            raise InputError(f"snapshot refined_at: ({T},) for this body's {T} tets, "
                             f"got {np.shape(snap['refined_at'])}")
        for name, ids in snap.get("runtime_handles", {}).items():
            ids = np.asarray(ids)
            if len(ids) and (ids.min() < 0 or ids.max() >= V):
                raise InputError(f"snapshot handle '{name}': vertex ids outside this body's [0, {V})")
        known = set(self._scene_handles) | set(snap.get("runtime_handles", {}))
        unknown = sorted(set(snap["handle_commands"]) - known)
        if unknown:
            raise InputError(f"snapshot commands handles this body does not have: {', '.join(unknown)}")
        self._checked_front(snap["front_tets"])

    def _pool_dv(self):
        """Return the implicit warm start (V, 3) [m/s] over the pool (zero off the front)."""
        out = np.zeros_like(self._pool_x)
        out[self.layout.active] = self._dv
        return out

    def restore(self, snap):
        """Reinstate a state taken by :meth:`snapshot`; stepping on gives the same results.

        A snapshot of another body, or not a snapshot at all, is an InputError that leaves this
        simulator as it was.
        """
        self._check_snapshot(snap)
        self._pool_x = snap["positions"].copy()
        self._pool_v = snap["velocities"].copy()
        self.time = float(snap["time"])
        self.frame = int(snap["frame"])
        self.handle_commands = {k: (f.copy(), t.copy()) for k, (f, t) in snap["handle_commands"].items()}
        self._pending = _Pending({k: (f.copy(), t.copy()) for k, (f, t) in snap["pending"].items()})
        self.totals = dict(snap["totals"])
        self._refined_at = snap["refined_at"].copy()
        self.handle_masks = {k: m for k, m in self.handle_masks.items() if k in self._scene_handles}
        for name, ids in snap.get("runtime_handles", {}).items():
            mask = np.zeros(len(self._pool_x), dtype=bool)
            mask[ids] = True
            self.handle_masks[name] = mask
        ids, values = snap.get("stress_offsets", (np.zeros(0, dtype=np.int32), np.zeros((0, 12))))
        self._offset_ids = np.asarray(ids, dtype=np.int32).copy()
        self._offset_values = np.asarray(values, dtype=np.float64).reshape(-1, 12).copy()
        ids, values = snap.get("vertex_details", (np.zeros(0, dtype=np.int32), np.zeros((0, 3))))
        self._detail_ids = np.asarray(ids, dtype=np.int32).copy()
        self._detail_values = np.asarray(values, dtype=np.float64).reshape(-1, 3).copy()
        self._set_front(np.asarray(snap["front_tets"], dtype=np.int32))
        if "implicit_dv" in snap:  # older snapshots have none: the warm start is zero then
            self._dv[:] = np.asarray(snap["implicit_dv"])[self.layout.active]
