"""SimConfig: the simulator's settings, a flat view of a validated ``simulation:`` block.

Every key (type, range, unit, default) is declared once in
:class:`tet_adaptive_ros.schema.simulation.Simulation`; ``tet-adaptive schema simulation``
lists them. :func:`sim_config_from_dict` validates a block (unknown keys at any depth, types,
ranges: one-line :class:`InputError` naming ``simulation.<path>``) and flattens it into a
:class:`SimConfig`, whose defaults are read from the schema. Assigning an attribute of a
SimConfig validates the new value the same way, so a SimConfig is never invalid;
:func:`validate_sim_update` checks a run-time change (``{"switching": {"T3": 0.2}}``) and
returns a new SimConfig. :func:`check_wrench` validates a handle command.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError
from ..material import Region
from ..schema import simulation as S
from ..schema.geometry import geometry_params
from ..schema.types import Flag, Strict, check_field, is_number, parse, show

MODES = S.Simulation.__fields__["mode"].type_.values

#: each flat SimConfig attribute -> (schema model, key, path in the simulation block)
FLAT_FIELDS = {
    "mode": (S.Simulation, "mode", ("mode",)),
    "level": (S.Simulation, "level", ("level",)),
    "element": (S.Simulation, "element", ("element",)),
    "frame_rate": (S.Simulation, "frame_rate", ("frame_rate",)),
    "duration": (S.Simulation, "duration", ("duration",)),
    "gravity": (S.Simulation, "gravity", ("gravity",)),
    "kelvin_voigt": (S.Damping, "kelvin_voigt", ("damping", "kelvin_voigt")),
    "mass_damping": (S.Damping, "mass", ("damping", "mass")),
    "cfl": (S.Simulation, "cfl", ("cfl",)),
    "multirate": (S.Multirate, "enabled", ("multirate", "enabled")),
    "max_rate_ratio": (S.Multirate, "max_ratio", ("multirate", "max_ratio")),
    "integrator": (S.Integrator, "type", ("integrator", "type")),
    "steps_per_frame": (S.Integrator, "steps_per_frame", ("integrator", "steps_per_frame")),
    "newton_iterations": (S.Integrator, "newton_iterations", ("integrator", "newton_iterations")),
    "newton_tolerance": (S.Integrator, "newton_tolerance", ("integrator", "newton_tolerance")),
    "cg_tolerance": (S.Integrator, "cg_tolerance", ("integrator", "cg_tolerance")),
    "cg_max_iterations": (S.Integrator, "cg_max_iterations", ("integrator", "cg_max_iterations")),
    "ground_enabled": (S.Ground, "enabled", ("ground", "enabled")),
    "ground_z": (S.Ground, "z", ("ground", "z")),
    "friction": (S.Ground, "friction", ("ground", "friction")),
    "T3": (S.Switching, "T3", ("switching", "T3")),
    "strain_floor": (S.Switching, "strain_floor", ("switching", "strain_floor")),
    "coarsen_hysteresis": (S.Switching, "coarsen_hysteresis", ("switching", "coarsen_hysteresis")),
    "coarsen_indicator": (S.Switching, "coarsen_indicator", ("switching", "coarsen_indicator")),
    "max_bounds_gap": (S.Switching, "max_bounds_gap", ("switching", "max_bounds_gap")),
    "stress_offset": (S.Switching, "stress_offset", ("switching", "stress_offset")),
    "indicator": (S.Switching, "indicator", ("switching", "indicator")),
    "residual_tol": (S.Switching, "residual_tol", ("switching", "residual_tol")),
    "coarsen_batch": (S.Switching, "coarsen_batch", ("switching", "coarsen_batch")),
    "update_every": (S.Switching, "update_every", ("switching", "update_every")),
    "min_dwell": (S.Switching, "min_dwell", ("switching", "min_dwell")),
    "size_exponent": (S.Switching, "size_exponent", ("switching", "size_exponent")),
    "coarsen_midpoint_tol": (S.Switching, "coarsen_midpoint_tol", ("switching", "coarsen_midpoint_tol")),
    "strain_limit": (S.Guard, "strain_limit", ("guard", "strain_limit")),
    "max_retries": (S.Guard, "max_retries", ("guard", "max_retries")),
}


def _default(attr):
    model, key, _ = FLAT_FIELDS[attr]
    return model.__fields__[key].default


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

    def to_dict(self, handle=False):
        """Return the region as a ``simulation:`` list entry (flat form)."""
        if self.vertices is not None:
            out = {"name": self.name, "vertices": [int(v) for v in self.vertices]}
        else:
            out = {"name": self.name, "shape": self.region.shape, **copy.deepcopy(self.region.params)}
        if handle:
            out["force"] = [float(v) for v in self.force]
            out["torque"] = [float(v) for v in self.torque]
        return out


#: SimConfig attributes a Simulator reads when it is made (its front, elements, regions, integrator,
#: thread budget and trust rule): fixed on the Simulator's config from then on (SimConfig.fix)
FIXED_AT_CONSTRUCTION = ("mode", "level", "element", "fixed", "handles", "integrator", "frame_rate",
                         "ground_z", "max_bounds_gap", "indicator")


@dataclass
class SimConfig:
    """Validated simulator settings (see the schema: ``tet-adaptive schema simulation``).

    Attributes are the schema's keys, flattened (``T3`` is ``switching.T3``, ``mass_damping``
    is ``damping.mass``); their defaults come from the schema. Assigning one validates it.
    """

    mode: str = _default("mode")
    level: int = _default("level")
    element: str = _default("element")
    frame_rate: float = _default("frame_rate")
    gravity: np.ndarray = field(default_factory=lambda: np.array(_default("gravity"), dtype=np.float64))
    kelvin_voigt: float = _default("kelvin_voigt")
    mass_damping: float = _default("mass_damping")
    cfl: float = _default("cfl")
    multirate: bool = _default("multirate")
    max_rate_ratio: int = _default("max_rate_ratio")
    integrator: str = _default("integrator")
    steps_per_frame: int = _default("steps_per_frame")
    newton_iterations: int = _default("newton_iterations")
    newton_tolerance: float = _default("newton_tolerance")
    cg_tolerance: float = _default("cg_tolerance")
    cg_max_iterations: int = _default("cg_max_iterations")
    fixed: list = field(default_factory=list)
    ground_enabled: bool = False
    ground_z: float | None = _default("ground_z")
    friction: float = _default("friction")
    handles: list = field(default_factory=list)
    T3: float = _default("T3")
    strain_floor: float = _default("strain_floor")
    coarsen_hysteresis: float = _default("coarsen_hysteresis")
    coarsen_indicator: float = _default("coarsen_indicator")
    max_bounds_gap: float = _default("max_bounds_gap")
    stress_offset: bool = _default("stress_offset")
    indicator: str = _default("indicator")
    residual_tol: float = _default("residual_tol")
    coarsen_batch: float = _default("coarsen_batch")
    update_every: int = _default("update_every")
    min_dwell: int = _default("min_dwell")
    size_exponent: float = _default("size_exponent")
    coarsen_midpoint_tol: float = _default("coarsen_midpoint_tol")
    strain_limit: float = _default("strain_limit")
    max_retries: int = _default("max_retries")
    duration: float | None = None

    def __setattr__(self, name, value):
        if name in self.__dict__.get("_fixed", ()):
            _, _, path = FLAT_FIELDS.get(name, (None, None, (name,)))
            raise InputError(f"simulation.{'.'.join(path)}: fixed when the Simulator was made (it keeps "
                             f"{show(getattr(self, name))}); make a new Simulator with the new setting"
                             + ("; Simulator.set_front changes a running one's front" if name in ("mode", "level")
                                else ""))
        object.__setattr__(self, name, _check_attr(name, value))

    def fix(self, names=FIXED_AT_CONSTRUCTION):
        """Refuse, from now on, assignments to ``names``: settings a Simulator read when it was made.

        Assigning them later was validated and then ignored (``mode = "finest"`` left the front as
        it was). The Simulator calls this on its own copy of the config.
        """
        object.__setattr__(self, "_fixed", frozenset(names))

    def __deepcopy__(self, memo):
        """Return a copy whose every setting can be assigned again (a copy is a new Simulator's to fix)."""
        import copy
        new = SimConfig.__new__(SimConfig)
        for key, value in self.__dict__.items():
            if key != "_fixed":
                object.__setattr__(new, key, copy.deepcopy(value, memo))
        return new

    def to_dict(self):
        """Return the settings as a ``simulation:`` block (it validates back into an equal SimConfig)."""
        out = {}
        for attr, (_, _, path) in FLAT_FIELDS.items():
            value = getattr(self, attr)
            if attr == "duration" and value is None:
                continue
            if attr == "ground_z":
                value = "auto" if value is None else value
            if isinstance(value, np.ndarray):
                value = [float(v) for v in value]
            node = out
            for key in path[:-1]:
                node = node.setdefault(key, {})
            node[path[-1]] = value
        out["fixed"] = [r.to_dict() for r in self.fixed]
        out["handles"] = [h.to_dict(handle=True) for h in self.handles]
        return out


def _check_attr(name, value):
    """Validate one SimConfig attribute (InputError naming its ``simulation.`` path)."""
    if name in ("fixed", "handles"):
        items = list(value)
        for i, item in enumerate(items):
            if not isinstance(item, RegionSpec):
                raise InputError(f"simulation.{name}[{i}]: must be a RegionSpec, got {show(item)}")
        if name == "handles":
            names = [h.name for h in items]
            for i, n in enumerate(names):
                if n in names[:i]:
                    raise InputError(f"simulation.handles[{i}].name: duplicate handle name {n!r}")
        return items
    if name == "ground_enabled":
        return check_field(_GroundSwitch, "enabled", value, where="simulation.ground")
    spec = FLAT_FIELDS.get(name)
    if spec is None:
        raise AttributeError(f"SimConfig has no setting {name!r}")
    model, key, path = spec
    where = "simulation" + "".join(f".{p}" for p in path[:-1])
    clean = check_field(model, key, value, where=where)
    if name == "gravity":
        return np.array(clean, dtype=np.float64)
    return clean


class _GroundSwitch(Strict):
    """SimConfig.ground_enabled is a plain flag (the block's "unset" is resolved when parsing)."""

    enabled: Flag


def _region_spec(model, role, index):
    name = model.name or S.default_region_name(role, index)
    load = {}
    if role == "handles":
        load = {"force": np.array(model.force, dtype=np.float64), "torque": np.array(model.torque, dtype=np.float64)}
    if hasattr(model, "vertices"):
        return RegionSpec(name=name, vertices=np.asarray(model.vertices, dtype=np.int64), **load)
    geometry = model
    for shape in S.SHAPES:  # the nested {box: {...}} form
        if getattr(model, shape, None) is not None and not isinstance(getattr(model, shape), str):
            geometry = getattr(model, shape)
    shape, params = geometry_params(geometry)
    return RegionSpec(name=name, region=Region(name=name, shape=shape, youngs=1.0, poisson=0.3, params=params),
                      **load)


def sim_config_from_dict(d: dict | None) -> SimConfig:
    """Validate a ``simulation:`` mapping into a :class:`SimConfig`; raises InputError (one line)."""
    m = parse(S.Simulation, {} if d is None else d, "simulation")
    cfg = SimConfig()
    for attr, (_, _, path) in FLAT_FIELDS.items():
        value = m
        for key in path:
            value = getattr(value, key)
        if attr == "ground_enabled":
            # a ground block that sets any key turns the plane on unless it says enabled: false
            value = bool(m.ground.__fields_set__) if value is None else value
        object.__setattr__(cfg, attr, np.array(value, dtype=np.float64) if attr == "gravity" else value)
    object.__setattr__(cfg, "fixed", [_region_spec(r, "fixed", i) for i, r in enumerate(m.fixed)])
    object.__setattr__(cfg, "handles", [_region_spec(r, "handles", i) for i, r in enumerate(m.handles)])
    return cfg


#: the integrator keys only the implicit integrator reads
IMPLICIT_ONLY = ("steps_per_frame", "newton_iterations", "newton_tolerance", "cg_tolerance", "cg_max_iterations")
#: the switching keys that act only where the front switches (mode adaptive)
FRONT_UPDATE_KEYS = ("T3", "strain_floor", "size_exponent", "coarsen_hysteresis", "coarsen_indicator",
                     "coarsen_midpoint_tol", "indicator", "residual_tol", "coarsen_batch", "update_every", "min_dwell")


def ineffective_settings(simulation: dict | None) -> list[str]:
    """Return one line per setting of a ``simulation:`` block that was set and has no effect, naming its path.

    Only keys the block sets count, never defaults: implicit-only ``integrator`` keys under
    ``type: explicit``; ``multirate`` under the implicit integrator (every tet takes every
    step); ``level`` with ``mode: finest``; the front-update keys of ``switching`` with a pinned
    front (mode finest or level), ``switching.residual_tol`` with another indicator;
    ``ground.z``/``friction`` with ``ground.enabled: false``. Raises InputError for an invalid block.
    """
    m = parse(S.Simulation, {} if simulation is None else simulation, "simulation")
    out = []
    integrator = m.integrator.type
    if integrator == "explicit":
        out += [f"simulation.integrator.{key}: has no effect with integrator.type explicit (the implicit "
                f"integrator's setting)" for key in IMPLICIT_ONLY if key in m.integrator.__fields_set__]
    else:
        out += [f"simulation.multirate.{key}: has no effect with integrator.type {integrator} (every tet "
                f"takes every step)" for key in ("enabled", "max_ratio") if key in m.multirate.__fields_set__
                and not (key == "enabled" and not m.multirate.enabled)]   # enabled: false says what it does
    if m.mode == "finest" and "level" in m.__fields_set__:
        out.append("simulation.level: has no effect with mode finest (its front is the leaves; level is the "
                   "pinned level of mode level or the initial front of mode adaptive)")
    if m.mode != "adaptive":
        out += [f"simulation.switching.{key}: has no effect with mode {m.mode} (the front is pinned; switching "
                f"acts in mode adaptive)" for key in FRONT_UPDATE_KEYS if key in m.switching.__fields_set__]
    elif m.switching.indicator != "residual" and "residual_tol" in m.switching.__fields_set__:
        out.append(f"simulation.switching.residual_tol: has no effect with switching.indicator "
                   f"{m.switching.indicator} (the residual indicator's threshold)")
    if m.ground.enabled is False:
        out += [f"simulation.ground.{key}: has no effect with ground.enabled false (there is no ground plane)"
                for key in ("z", "friction") if key in m.ground.__fields_set__]
    return out


def _merge(base, changes):
    out = dict(base)
    for key, value in changes.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def validate_sim_update(current, changes):
    """Return a new :class:`SimConfig`: ``current`` (a SimConfig or a block) with ``changes`` merged in.

    ``changes`` is a partial ``simulation:`` block, e.g. ``{"switching": {"T3": 0.2}}``;
    mappings merge key by key, lists replace. Raises InputError (one line naming the path)
    and leaves ``current`` untouched; the node calls this for run-time parameter changes.
    """
    if not isinstance(changes, dict):
        raise InputError(f"simulation: a change must be a mapping, got {show(changes)}")
    base = current.to_dict() if isinstance(current, SimConfig) else dict(current or {})
    return sim_config_from_dict(_merge(base, changes))


def check_wrench(force, torque=(0.0, 0.0, 0.0), max_force=None, where="handle"):
    """Validate a handle command: ``(force (3,) [N], torque (3,) [N m])`` float64, or InputError.

    Both must be three finite numbers; with ``max_force`` (the node's ``max_force_n``) their
    magnitudes must not exceed it (N and N m).
    """
    out = []
    for name, value in (("force", force), ("torque", torque)):
        if not _numbers(value):  # ["1", "2", "3"] and [True, False, True] were taken as numbers
            raise InputError(f"{where}.{name}: must be three numbers, got {show(value)}")
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise InputError(f"{where}.{name}: must be three numbers, got {show(value)}") from None
        if arr.shape != (3,) or not np.all(np.isfinite(arr)):
            raise InputError(f"{where}.{name}: must be three finite numbers, got {show(value)}")
        if max_force is not None and np.linalg.norm(arr) > float(max_force):
            raise InputError(f"{where}.{name}: magnitude {np.linalg.norm(arr):.4g} is above the limit "
                             f"{float(max_force):g}")
        out.append(arr.copy())
    return out[0], out[1]


def _numbers(value):
    """Return True if ``value`` holds only numbers: no text, no bools (a numpy array: of a numeric dtype)."""
    if isinstance(value, np.ndarray):
        return value.dtype.kind in "fiu"
    if isinstance(value, (str, bytes)):
        return False
    try:
        items = list(value)
    except TypeError:
        return is_number(value)
    return all(_numbers(v) if isinstance(v, (list, tuple, np.ndarray)) else is_number(v) for v in items)
