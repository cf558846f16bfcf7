"""SimConfig: the simulator's settings, validated from a scene's ``simulation:`` block.

Schema (all keys optional; SI units)::

    mode: adaptive            # adaptive | finest | level  (finest = the paper's "existing method")
    level: 0                  # pinned level for mode=level; the initial front for adaptive
    frame_rate: 60            # Hz, used by the CLI and the node
    gravity: [0, 0, -9.81]    # m/s^2
    damping: {kelvin_voigt: 1.0e-4, mass: 0.0}   # s (strain-rate stress) and 1/s (settling only)
    cfl: 0.5                  # fraction of the CFL bound h / c
    multirate: {enabled: true, max_ratio: 8}   # each tet steps at its own CFL step (power of 2)
    fixed: [{shape: box, min: [...], max: [...]}]          # or sphere/capsule, or {vertices: [...]}
    ground: {enabled: false, z: auto, friction: 0.5}       # z: auto = the body's lowest rest point
    handles: [{name: hand, shape: sphere, center: [...], radius: 0.02, force: [0, 0, 0], torque: [0, 0, 0]}]
    switching: {T3: 0.1, strain_floor: 0.05, size_exponent: 2, coarsen_hysteresis: 0.8,
                coarsen_indicator: 0.3, coarsen_midpoint_tol: 1.5e-4, update_every: 1, min_dwell: 10}
        # indicator of a front tet: the largest strain jump to a face neighbour, over
        # max(largest strain on the front, strain_floor), times 2^(-size_exponent * level);
        # refine above T3; children coarsen below coarsen_indicator * T3; min_dwell: frames a
        # refined tet stays refined; coarsen_midpoint_tol: how far (a fraction of the body's
        # longest bounding-box edge) the 8 children's edge midpoints may lie off the parent's
        # straight edges, i.e. how much coarsening may move the body at once
    guard: {strain_limit: 1.0, max_retries: 4}
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError
from ..material import Region

MODES = ("adaptive", "finest", "level")


@dataclass
class RegionSpec:
    """A set of rest-space vertices: a geometric region or an explicit vertex list."""

    name: str
    region: Region | None = None
    vertices: np.ndarray | None = None
    force: np.ndarray = field(default_factory=lambda: np.zeros(3))   # N, initial command (handles)
    torque: np.ndarray = field(default_factory=lambda: np.zeros(3))  # N m

    def select(self, rest_positions):
        """Boolean mask (V,) of the pool vertices in the region."""
        if self.vertices is not None:
            if len(self.vertices) and (self.vertices.min() < 0 or self.vertices.max() >= len(rest_positions)):
                raise InputError(f"region '{self.name}': vertex ids must lie in [0, {len(rest_positions)})")
            mask = np.zeros(len(rest_positions), dtype=bool)
            mask[self.vertices] = True
            return mask
        return self.region.contains(rest_positions)


@dataclass
class SimConfig:
    """Validated simulator settings (see the module docstring for the schema)."""

    mode: str = "adaptive"
    level: int = 0
    frame_rate: float = 60.0
    gravity: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, -9.81]))
    kelvin_voigt: float = 1e-4
    mass_damping: float = 0.0
    cfl: float = 0.5
    multirate: bool = True
    max_rate_ratio: int = 8
    fixed: list = field(default_factory=list)
    ground_enabled: bool = False
    ground_z: float | None = None
    friction: float = 0.5
    handles: list = field(default_factory=list)
    T3: float = 0.1
    strain_floor: float = 0.05
    coarsen_hysteresis: float = 0.8
    coarsen_indicator: float = 0.3
    update_every: int = 1
    min_dwell: int = 10
    size_exponent: float = 2.0
    coarsen_midpoint_tol: float = 1.5e-4
    strain_limit: float = 1.0
    max_retries: int = 4


def _num(d, key, default, what, lo=None, hi=None, integer=False):
    value = d.get(key, default)
    try:
        value = int(value) if integer else float(value)
    except (TypeError, ValueError):
        raise InputError(f"simulation.{what}{key} must be a number, got {d.get(key)!r}") from None
    if not np.isfinite(value) or (lo is not None and value < lo) or (hi is not None and value > hi):
        raise InputError(f"simulation.{what}{key} = {value} is outside [{lo}, {hi}]")
    return value


def _region(spec, what, index):
    if not isinstance(spec, dict):
        raise InputError(f"simulation.{what}[{index}] must be a mapping, got {spec!r}")
    name = str(spec.get("name", f"{what}{index}"))
    spec = dict(spec)
    for shape in ("box", "sphere", "capsule", "tube"):  # {box: {min, max}} form
        if isinstance(spec.get(shape), dict):
            spec.update(spec.pop(shape), shape=shape)
    load = {}
    for key in ("force", "torque"):
        if key in spec:
            value = np.asarray(spec.pop(key), dtype=np.float64)
            if what != "handles" or value.shape != (3,) or not np.all(np.isfinite(value)):
                raise InputError(f"simulation.{what}[{index}] ({name}).{key} must be three finite numbers"
                                 + ("" if what == "handles" else " on a handle"))
            load[key] = value
    if "vertices" in spec:
        ids = np.asarray(spec["vertices"], dtype=np.int64).reshape(-1)
        return RegionSpec(name=name, vertices=ids, **load)
    from ..material import stiffness_from_dict  # reuse the region validation of materials
    geometry = {k: v for k, v in spec.items() if k in ("shape", "min", "max", "center", "radius", "a", "b")}
    unknown = set(spec) - set(geometry) - {"name"}
    if unknown:
        raise InputError(f"simulation.{what}[{index}] ({name}): unknown keys {sorted(unknown)}")
    probe = stiffness_from_dict({"kind": "regions", "regions": [dict(geometry, youngs=1.0, name=name)]})
    return RegionSpec(name=name, region=probe._regions[0], **load)


def sim_config_from_dict(d: dict | None) -> SimConfig:
    """Validate a ``simulation:`` mapping into a :class:`SimConfig`; raises InputError."""
    d = dict(d or {})
    known = {"mode", "level", "frame_rate", "gravity", "damping", "cfl", "multirate", "fixed", "ground", "handles",
             "switching", "guard", "duration"}
    unknown = set(d) - known
    if unknown:
        raise InputError(f"unknown simulation keys {sorted(unknown)}; known: {sorted(known)}")
    cfg = SimConfig()
    cfg.mode = d.get("mode", "adaptive")
    if cfg.mode not in MODES:
        raise InputError(f"simulation.mode must be one of {MODES}, got {cfg.mode!r}")
    cfg.level = _num(d, "level", 0, "", lo=0, integer=True)
    cfg.frame_rate = _num(d, "frame_rate", 60.0, "", lo=1e-3)
    g = np.asarray(d.get("gravity", [0.0, 0.0, -9.81]), dtype=np.float64)
    if g.shape != (3,) or not np.all(np.isfinite(g)):
        raise InputError(f"simulation.gravity must be three numbers, got {d.get('gravity')!r}")
    cfg.gravity = g
    damp = d.get("damping", {}) or {}
    cfg.kelvin_voigt = _num(damp, "kelvin_voigt", 1e-4, "damping.", lo=0.0)
    cfg.mass_damping = _num(damp, "mass", 0.0, "damping.", lo=0.0)
    cfg.cfl = _num(d, "cfl", 0.5, "", lo=1e-3, hi=1.0)
    mr = d.get("multirate")
    if mr is None:
        mr = {}
    if isinstance(mr, bool):
        mr = {"enabled": mr}
    if not isinstance(mr, dict) or set(mr) - {"enabled", "max_ratio"}:
        raise InputError(f"simulation.multirate must be true, false or {{enabled: bool, max_ratio: 1|2|4|..}}, got {mr!r}")
    cfg.multirate = bool(mr.get("enabled", True))
    cfg.max_rate_ratio = _num(mr, "max_ratio", 8, "multirate.", lo=1, hi=1024, integer=True)
    if cfg.max_rate_ratio & (cfg.max_rate_ratio - 1):
        raise InputError(f"simulation.multirate.max_ratio must be a power of 2, got {cfg.max_rate_ratio}")
    cfg.fixed = [_region(s, "fixed", i) for i, s in enumerate(d.get("fixed", []) or [])]
    ground = d.get("ground", {}) or {}
    cfg.ground_enabled = bool(ground.get("enabled", bool(ground)))
    z = ground.get("z", "auto")
    cfg.ground_z = None if z in (None, "auto") else _num(ground, "z", 0.0, "ground.")
    cfg.friction = _num(ground, "friction", 0.5, "ground.", lo=0.0)
    cfg.handles = [_region(s, "handles", i) for i, s in enumerate(d.get("handles", []) or [])]
    names = [h.name for h in cfg.handles]
    if len(set(names)) != len(names):
        raise InputError(f"simulation.handles names must be unique, got {names}")
    sw = d.get("switching", {}) or {}
    cfg.T3 = _num(sw, "T3", 0.1, "switching.", lo=0.0)
    cfg.strain_floor = _num(sw, "strain_floor", 0.05, "switching.", lo=0.0)
    cfg.coarsen_hysteresis = _num(sw, "coarsen_hysteresis", 0.8, "switching.", lo=0.0, hi=1.0)
    cfg.coarsen_indicator = _num(sw, "coarsen_indicator", 0.3, "switching.", lo=0.0, hi=1.0)
    cfg.update_every = _num(sw, "update_every", 1, "switching.", lo=1, integer=True)
    cfg.min_dwell = _num(sw, "min_dwell", 10, "switching.", lo=0, integer=True)
    cfg.size_exponent = _num(sw, "size_exponent", 2.0, "switching.", lo=0.0, hi=4.0)
    cfg.coarsen_midpoint_tol = _num(sw, "coarsen_midpoint_tol", 1.5e-4, "switching.", lo=0.0)
    guard = d.get("guard", {}) or {}
    cfg.strain_limit = _num(guard, "strain_limit", 1.0, "guard.", lo=1e-6)
    cfg.max_retries = _num(guard, "max_retries", 4, "guard.", lo=0, hi=12, integer=True)
    return cfg
