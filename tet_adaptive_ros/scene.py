"""Scene files (YAML) -> typed, validated configuration objects.

A scene file describes what to build (the body, the depth of the tree, the stiffness, the
estimation settings) and, in a ``simulation:`` block, how to simulate it. This module checks
the build part completely (unknown keys, types, ranges -> :class:`InputError` naming the key);
the ``simulation:`` block is kept as a plain dict for the simulator, which validates it.

Layout (SI units: m, Pa, kg/m^3)::

    name: box                      # optional, defaults to the file's stem
    body:
      kind: box                    # box | mesh (surface: OBJ/STL/PLY/OFF) | tetmesh (msh/vtk/vtu/node/ele)
      size: [0.4, 0.1, 0.1]        # box: edge lengths, m
      cells: [16, 4, 4]            # box: cubes along x, y, z (6 tets each)
      origin: [0, 0, 0]            # box: its minimum corner
      # mesh / tetmesh:
      # path: ${mesh}              # relative paths resolve against the scene file's folder
      # up: y                      # the file's up axis (y|z); the tree is z-up (REP-103)
      # scale: 1.0                 # applied first (file units -> m)
      # fit_size: 0.15             # optional: scale so the largest extent is this many m
      # on_ground: true            # optional: translate so min z = 0, centred in x and y
      # cells_along_longest: 8     # mesh only: voxel cells along the longest extent
    levels: 2                      # subdivisions (the tree has levels + 1 levels)
    stiffness: {kind: constant, youngs: 1.0e6, poisson: 0.3, density: 1000}
    estimation: {T1: 1.0e-2, T2: 1.0e-4}   # optional: alphas: [..]
    simulation: {...}              # passed through to the simulator

Placeholders ``${name}`` in string values are replaced from ``variables`` (the CLI's
``--mesh PATH`` sets ``mesh``); ``${name:-default}`` gives a default. A gradient stiffness
may leave out ``start``/``end``: they default to the body's bounds along the axis (filled in
by ``build.py`` once the body is transformed).
"""

from __future__ import annotations

import copy
import math
import re
from dataclasses import dataclass, field, replace
from pathlib import Path

import yaml

from .errors import InputError
from .material import stiffness_from_dict

SURFACE_EXTENSIONS = (".obj", ".stl", ".ply", ".off")
TET_EXTENSIONS = (".msh", ".vtk", ".vtu", ".node", ".ele")

_TOP_KEYS = {"name", "body", "levels", "stiffness", "estimation", "simulation", "description"}
_BOX_KEYS = {"kind", "size", "cells", "origin"}
_MESH_KEYS = {"kind", "path", "up", "scale", "fit_size", "on_ground", "cells_along_longest"}
_EST_KEYS = {"T1", "T2", "alphas"}
_STIFFNESS_KEYS = {
    "constant": {"youngs", "poisson"},
    "gradient": {"axis", "start", "end", "youngs_start", "youngs_end", "poisson", "interpolation"},
    "regions": {"youngs", "poisson", "regions"},
    "voxel": {"file", "bounds", "poisson"},
}
_REGION_KEYS = {"name", "shape", "min", "max", "center", "radius", "a", "b", "youngs", "poisson"}

MAX_LEVELS = 4


class _Loader(yaml.SafeLoader):
    """SafeLoader that also reads ``1e6`` / ``1.0e6`` as floats (YAML 1.2; PyYAML wants ``1.0e+6``)."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
                   |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
                   |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
                   |[-+]?\.(?:inf|Inf|INF)
                   |\.(?:nan|NaN|NAN))$""", re.X),
    list("-+0123456789."))


def read_yaml(text):
    """Parse YAML text with :class:`_Loader` (safe; numbers like ``1e6`` are floats)."""
    return yaml.load(text, Loader=_Loader)  # noqa: S506 - a SafeLoader subclass


@dataclass(frozen=True)
class BoxBody:
    """The built-in box: ``cells`` cubes of 6 tets each over ``size`` metres from ``origin``."""

    size: tuple = (0.4, 0.1, 0.1)
    cells: tuple = (16, 4, 4)
    origin: tuple = (0.0, 0.0, 0.0)
    kind: str = "box"


@dataclass(frozen=True)
class MeshBody:
    """A body read from a file: a surface mesh (``kind='mesh'``) or a tet mesh (``'tetmesh'``)."""

    kind: str
    path: Path
    up: str = "z"
    scale: float = 1.0
    fit_size: float | None = None
    on_ground: bool = False
    cells_along_longest: int = 8


@dataclass(frozen=True)
class EstimationConfig:
    """Bottom-up estimation settings (METHOD.md §2). ``alphas=None``: the estimator's default."""

    T1: float = 1e-2
    T2: float = 1e-4
    alphas: tuple | None = None


@dataclass(frozen=True)
class SceneConfig:
    """A validated scene: what ``build.build_tree`` needs, plus the simulator's raw block."""

    name: str
    body: BoxBody | MeshBody
    levels: int = 2
    stiffness: dict = field(default_factory=lambda: {"kind": "constant", "youngs": 1e6,
                                                     "poisson": 0.3, "density": 1000.0})
    estimation: EstimationConfig = field(default_factory=EstimationConfig)
    simulation: dict = field(default_factory=dict)
    base_dir: Path = field(default_factory=Path.cwd)
    source: Path | None = None

    def with_overrides(self, **changes):
        """A copy with fields replaced (re-validated)."""
        new = replace(self, **changes)
        _check_levels(new.levels)
        return new


# ----------------------------------------------------------------------------- helpers

def _unknown(d, allowed, where):
    extra = sorted(str(k) for k in d if k not in allowed)
    if extra:
        raise InputError(f"{where}: unknown key{'s' if len(extra) > 1 else ''} "
                         f"{', '.join(repr(k) for k in extra)} (allowed: {', '.join(sorted(allowed))})")


def _mapping(value, where):
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise InputError(f"{where} must be a mapping, got {type(value).__name__}: {value!r}")
    return value


def _float(value, where, positive=False, allow_none=False):
    if value is None and allow_none:
        return None
    if isinstance(value, bool):
        raise InputError(f"{where} must be a number, got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{where} must be a number, got {value!r}") from None
    if not math.isfinite(v) or (positive and v <= 0):
        raise InputError(f"{where} must be {'positive and ' if positive else ''}finite, got {value!r}")
    return v


def _int(value, where, minimum=None):
    if isinstance(value, bool) or not isinstance(value, (int, float)) or int(value) != value:
        raise InputError(f"{where} must be an integer, got {value!r}")
    v = int(value)
    if minimum is not None and v < minimum:
        raise InputError(f"{where} must be at least {minimum}, got {v}")
    return v


def _triple(value, where, kind=float, positive=False):
    if not isinstance(value, (list, tuple)) or len(value) != 3:
        raise InputError(f"{where} must be a list of three numbers, got {value!r}")
    if kind is int:
        return tuple(_int(v, f"{where}[{i}]", minimum=1) for i, v in enumerate(value))
    return tuple(_float(v, f"{where}[{i}]", positive=positive) for i, v in enumerate(value))


def _check_levels(levels):
    if not isinstance(levels, int) or isinstance(levels, bool) or not 0 <= levels <= MAX_LEVELS:
        raise InputError(f"levels must be an integer in [0, {MAX_LEVELS}] (tets grow as 8^levels), "
                         f"got {levels!r}")


_PLACEHOLDER = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?::-([^}]*))?\}")


def _substitute(obj, variables, where="scene"):
    """Replace ``${name}`` / ``${name:-default}`` in every string of a loaded YAML tree."""
    if isinstance(obj, dict):
        return {k: _substitute(v, variables, f"{where}.{k}") for k, v in obj.items()}
    if isinstance(obj, list):
        return [_substitute(v, variables, f"{where}[{i}]") for i, v in enumerate(obj)]
    if isinstance(obj, str):
        def repl(m):
            name, default = m.group(1), m.group(2)
            if variables.get(name) is not None:
                return str(variables[name])
            if default is not None:
                return default
            hint = f" (pass --{name} PATH)" if name in ("mesh", "tetmesh") else ""
            raise InputError(f"{where} needs a value for ${{{name}}}{hint}")
        return _PLACEHOLDER.sub(repl, obj)
    return obj


def body_kind_for_path(path):
    """'mesh' or 'tetmesh' from a file extension; InputError for anything else."""
    ext = Path(path).suffix.lower()
    if ext in SURFACE_EXTENSIONS:
        return "mesh"
    if ext in TET_EXTENSIONS:
        return "tetmesh"
    raise InputError(f"{path}: unknown mesh file type {ext!r}; surface meshes: "
                     f"{', '.join(SURFACE_EXTENSIONS)}; tet meshes: {', '.join(TET_EXTENSIONS)}")


# ------------------------------------------------------------------------------ parsing

def parse_body(d, base_dir, where="body"):
    """A ``body:`` mapping -> :class:`BoxBody` or :class:`MeshBody`."""
    d = _mapping(d, where)
    kind = d.get("kind", "box")
    if kind == "box":
        _unknown(d, _BOX_KEYS, where)
        defaults = BoxBody()
        return BoxBody(size=_triple(d.get("size", defaults.size), f"{where}.size", positive=True),
                       cells=_triple(d.get("cells", defaults.cells), f"{where}.cells", kind=int),
                       origin=_triple(d.get("origin", defaults.origin), f"{where}.origin"))
    if kind in ("mesh", "tetmesh"):
        _unknown(d, _MESH_KEYS, where)
        if not d.get("path"):
            raise InputError(f"{where}: a '{kind}' body needs 'path' (the mesh file)")
        path = Path(str(d["path"])).expanduser()
        if not path.is_absolute():
            path = Path(base_dir) / path
        up = d.get("up", "z")
        if up not in ("y", "z"):
            raise InputError(f"{where}.up must be 'y' or 'z', got {up!r}")
        on_ground = d.get("on_ground", False)
        if not isinstance(on_ground, bool):
            raise InputError(f"{where}.on_ground must be true or false, got {on_ground!r}")
        return MeshBody(kind=kind, path=path, up=up,
                        scale=_float(d.get("scale", 1.0), f"{where}.scale", positive=True),
                        fit_size=_float(d.get("fit_size"), f"{where}.fit_size", positive=True,
                                        allow_none=True),
                        on_ground=on_ground,
                        cells_along_longest=_int(d.get("cells_along_longest", 8),
                                                 f"{where}.cells_along_longest", minimum=1))
    raise InputError(f"{where}.kind must be box, mesh or tetmesh, got {kind!r}")


def check_stiffness(spec, base_dir, where="stiffness"):
    """Validate a stiffness dict (unknown keys, values); returns a cleaned copy.

    A gradient's ``start``/``end`` may be missing or None (filled from the body's bounds later).
    """
    spec = copy.deepcopy(_mapping(spec, where))
    kind = spec.get("kind", "constant")
    if kind not in _STIFFNESS_KEYS:
        raise InputError(f"{where}.kind must be one of {', '.join(_STIFFNESS_KEYS)}, got {kind!r}")
    _unknown(spec, _STIFFNESS_KEYS[kind] | {"kind", "density"}, where)
    if kind == "regions":
        regions = spec.get("regions", [])
        if not isinstance(regions, list):
            raise InputError(f"{where}.regions must be a list, got {regions!r}")
        for i, r in enumerate(regions):
            _unknown(_mapping(r, f"{where}.regions[{i}]"), _REGION_KEYS, f"{where}.regions[{i}]")
    probe = dict(spec)
    if kind == "gradient":  # validate everything else with stand-in bounds
        if probe.get("start") is None:
            probe["start"] = 0.0 if probe.get("end") != 0.0 else -1.0
        if probe.get("end") is None:
            probe["end"] = probe["start"] + 1.0
        for key in ("start", "end"):
            _float(probe[key], f"{where}.{key}")
    stiffness_from_dict(probe, base_dir=base_dir)
    spec["kind"] = kind
    return spec


def parse_estimation(d, where="estimation"):
    d = _mapping(d, where)
    _unknown(d, _EST_KEYS, where)
    alphas = d.get("alphas")
    if alphas is not None:
        if not isinstance(alphas, (list, tuple)) or len(alphas) < 2:
            raise InputError(f"{where}.alphas must be a list of at least two numbers, got {alphas!r}")
        alphas = tuple(_float(a, f"{where}.alphas[{i}]") for i, a in enumerate(alphas))
        if any(a == 0.0 for a in alphas):
            raise InputError(f"{where}.alphas must not contain 0")
    return EstimationConfig(T1=_float(d.get("T1", 1e-2), f"{where}.T1", positive=True),
                            T2=_float(d.get("T2", 1e-4), f"{where}.T2", positive=True),
                            alphas=alphas)


def scene_from_dict(raw, base_dir=None, name=None, source=None, variables=None):
    """A loaded scene mapping -> :class:`SceneConfig` (raises InputError naming bad keys)."""
    base_dir = Path(base_dir) if base_dir is not None else Path.cwd()
    where = str(source) if source else "scene"
    raw = _mapping(raw, where)
    _unknown(raw, _TOP_KEYS, where)
    raw = _substitute(raw, dict(variables or {}), where)
    levels = raw.get("levels", 2)
    _check_levels(levels)
    simulation = _mapping(raw.get("simulation"), "simulation")
    return SceneConfig(
        name=str(raw.get("name") or name or "scene"),
        body=parse_body(raw.get("body", {"kind": "box"}), base_dir),
        levels=levels,
        stiffness=check_stiffness(raw.get("stiffness", {"kind": "constant"}), base_dir),
        estimation=parse_estimation(raw.get("estimation")),
        simulation=copy.deepcopy(simulation),
        base_dir=base_dir,
        source=Path(source) if source else None,
    )


def load_scene(path, variables=None):
    """Read and validate a scene YAML file. ``variables`` fill ``${name}`` placeholders."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such scene file")
    try:
        raw = read_yaml(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as exc:
        raise InputError(f"{path}: not valid YAML: {exc}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read scene file: {exc}") from None
    if raw is None:
        raise InputError(f"{path}: the scene file is empty")
    return scene_from_dict(raw, base_dir=path.resolve().parent, name=path.stem.split(".")[0],
                           source=path, variables=variables)


def default_box_scene():
    """The paper's cantilever (0.4 x 0.1 x 0.1 m, 16 x 4 x 4 cells, 2 levels, E = 1 MPa)."""
    return scene_from_dict({
        "name": "box",
        "body": {"kind": "box"},
        "levels": 2,
        "stiffness": {"kind": "constant", "youngs": 1.0e6, "poisson": 0.3, "density": 1000.0},
        "simulation": {"gravity": [0.0, 0.0, -9.81],
                       "fixed": [{"name": "wall", "box": {"min": [-1.0, -1.0, -1.0],
                                                          "max": [1e-6, 1.0, 1.0]}}]},
    })


def mesh_body(path, kind=None, up="z", scale=1.0, fit_size=None, on_ground=False,
              cells_along_longest=8, base_dir=None):
    """A :class:`MeshBody` for a file, its kind from the extension unless given."""
    path = Path(path).expanduser()
    if base_dir is not None and not path.is_absolute():
        path = Path(base_dir) / path
    kind = kind or body_kind_for_path(path)
    return parse_body({"kind": kind, "path": str(path), "up": up, "scale": scale,
                       "fit_size": fit_size, "on_ground": on_ground,
                       "cells_along_longest": cells_along_longest}, Path.cwd())
