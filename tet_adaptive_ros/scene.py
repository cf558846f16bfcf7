"""Scene files (YAML) -> typed, validated configuration objects.

A scene file describes what to build (the body, the depth of the tree, the stiffness, the
estimation settings) and, in a ``simulation:`` block, how to simulate it. Every key is declared
once, with its type, range, unit and default, in :mod:`tet_adaptive_ros.schema.scene` and
:mod:`tet_adaptive_ros.schema.simulation`; ``tet-adaptive schema`` prints them (the README's
table is generated from the same source). A document is rejected with a one-line
:class:`InputError` naming the key's path (``simulation.handles[0].radius: ...``): unknown keys
at any depth, wrong types, values out of range, duplicate keys. The file is read safely
(regular files only, bounded size, YAML aliases and nesting bounded), and a scene whose build
would exceed the leaf limit is refused before any work (:mod:`tet_adaptive_ros.schema.limits`).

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
    simulation: {...}              # the simulator's settings (validated here, kept as given)

Placeholders ``${name}`` in string values are replaced from ``variables`` (the CLI's
``--mesh PATH`` sets ``mesh``); ``${name:-default}`` gives a default. A gradient stiffness
may leave out ``start``/``end``: they default to the body's bounds along the axis (filled in
by ``build.py`` once the body is transformed).
"""

from __future__ import annotations

import copy
import re
import stat
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from .errors import InputError
from .schema import files as _files
from .schema.limits import check_build, check_voxel_grid
from .schema.scene import Body, BoxBodySchema, Estimation, Scene, Stiffness
from .schema.simulation import MAX_LEVELS  # noqa: F401 - re-exported
from .schema.types import count, parse

SURFACE_EXTENSIONS = (".obj", ".stl", ".ply", ".off")
TET_EXTENSIONS = (".msh", ".vtk", ".vtu", ".node", ".ele")

_Levels = count(ge=0, le=MAX_LEVELS)


def read_yaml(text, where="YAML"):
    """Parse YAML text safely (``1e6`` is a float; duplicate keys, alias bombs, deep nesting refused)."""
    return _files.read_yaml(text, where=where)


@dataclass(frozen=True)
class BoxBody:
    """The built-in box: ``cells`` cubes of 6 tets each over ``size`` metres from ``origin``."""

    size: tuple = BoxBodySchema.__fields__["size"].default
    cells: tuple = BoxBodySchema.__fields__["cells"].default
    origin: tuple = BoxBodySchema.__fields__["origin"].default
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

    T1: float = Estimation.__fields__["T1"].default
    T2: float = Estimation.__fields__["T2"].default
    alphas: tuple | None = None


@dataclass(frozen=True)
class SceneConfig:
    """A validated scene: what ``build.build_tree`` needs, plus the simulator's block as given.

    ``max_leaves``: the leaf limit of the build (None: the default, see ``schema.limits``).
    """

    name: str
    body: BoxBody | MeshBody
    levels: int = 2
    stiffness: dict = field(default_factory=lambda: {"kind": "constant", "youngs": 1e6,
                                                     "poisson": 0.3, "density": 1000.0})
    estimation: EstimationConfig = field(default_factory=EstimationConfig)
    simulation: dict = field(default_factory=dict)
    base_dir: Path = field(default_factory=Path.cwd)
    source: Path | None = None
    max_leaves: int | None = None

    def with_overrides(self, **changes):
        """Return a copy with fields replaced, re-validated (body, levels, estimation, leaf limit)."""
        new = replace(self, **changes)
        parse(_Levels, new.levels, "levels")
        if "body" in changes:
            body = new.body
            if not isinstance(body, (BoxBody, MeshBody)):
                raise InputError(f"body must be a BoxBody or MeshBody, got {type(body).__name__}")
            d = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(body).items()}
            parse_body(d, new.base_dir, where="body")
        if "estimation" in changes and isinstance(new.estimation, EstimationConfig):
            parse_estimation(asdict(new.estimation))
        check_scene_limits(new, where=str(new.source) if new.source else "scene")   # named as scene_from_dict does
        return new


def check_scene_limits(scene, where="scene"):
    """Refuse a scene whose build would exceed the leaf limit, before any work.

    Exact for a box; for a surface mesh the voxel grid is bounded here and the exact count is
    checked once the base tets exist (``build.build_tree``).
    """
    body = scene.body
    if isinstance(body, BoxBody):
        cells = body.cells
        check_build(6 * cells[0] * cells[1] * cells[2], scene.levels, scene.max_leaves, where=where)
    elif body.kind == "mesh":
        check_voxel_grid(body.cells_along_longest, scene.max_leaves, where=f"{where}: body.cells_along_longest")


# ----------------------------------------------------------------------------- helpers

_PLACEHOLDER = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?::-([^}]*))?\}")


def placeholder_names(text):
    """Return the names of the ``${name}`` / ``${name:-default}`` placeholders in ``text`` (a scene's YAML)."""
    return {m.group(1) for m in _PLACEHOLDER.finditer(text)}


#: the placeholders a mesh given with a scene fills (the node's ``mesh``, ``run``'s and ``schema --check``'s ``--mesh``)
MESH_PLACEHOLDERS = frozenset({"mesh", "tetmesh"})


def unused_mesh(scene_path, mesh):
    """Return the warning for a ``mesh`` given with the scene file ``scene_path`` that has no ``${mesh}``, or None.

    Such a mesh fills nothing, so it would be ignored without a word. Callers add how to fix it
    in their own terms. The scene is read as :func:`load_scene` reads it (a regular file, bounded).
    """
    text = _files.read_limited(scene_path, _files.MAX_YAML_BYTES, "scene file").decode("utf-8", errors="replace")
    if placeholder_names(text) & MESH_PLACEHOLDERS:
        return None
    return f"mesh {mesh} is not used: the scene {scene_path} has no ${{mesh}}"


#: how a CLI command fills a mesh placeholder (``mesh_hint`` of :func:`load_scene`); ``{name}`` is the placeholder
CLI_MESH_HINT = "pass --{name} PATH"


def _substitute(obj, variables, where="scene", key="", mesh_hint=CLI_MESH_HINT):
    """Replace ``${name}`` / ``${name:-default}`` in every string of a loaded YAML tree.

    ``where`` names the document in errors, ``key`` the path of ``obj`` in it (``body.path``),
    ``mesh_hint`` how the caller fills a missing ``${mesh}`` (``{name}``: the placeholder's name).
    """
    if isinstance(obj, dict):
        return {k: _substitute(v, variables, where, f"{key}.{k}" if key else str(k), mesh_hint)
                for k, v in obj.items()}
    if isinstance(obj, list):
        return [_substitute(v, variables, where, f"{key}[{i}]", mesh_hint) for i, v in enumerate(obj)]
    if isinstance(obj, str):
        def repl(m):
            name, default = m.group(1), m.group(2)
            if variables.get(name) is not None:
                return str(variables[name])
            if default is not None:
                return default
            hint = f" ({mesh_hint.format(name=name)})" if name in MESH_PLACEHOLDERS and mesh_hint else ""
            raise InputError(f"{where}: {key or 'the document'} needs a value for ${{{name}}}{hint}")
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


def _not_regular(path):
    """Say what ``path`` is when it exists and is not a regular file (else None)."""
    try:
        mode = path.stat().st_mode
    except OSError:
        return None
    if stat.S_ISREG(mode):
        return None
    return next((name for test, name in _files._KINDS if test(mode)), "not a regular file")


# ------------------------------------------------------------------------------ parsing

def _body_from_model(m, base_dir, where):
    if isinstance(m, BoxBodySchema):
        return BoxBody(size=tuple(m.size), cells=tuple(m.cells), origin=tuple(m.origin))
    path = Path(m.path).expanduser()
    if not path.is_absolute():
        path = Path(base_dir) / path
    what = _not_regular(path)
    if what is not None:
        raise InputError(f"{where}.path: {path} is {what}, not a regular mesh file")
    return MeshBody(kind=m.kind, path=path, up=m.up, scale=m.scale, fit_size=m.fit_size,
                    on_ground=m.on_ground, cells_along_longest=m.cells_along_longest)


def parse_body(d, base_dir, where="body"):
    """Validate a ``body:`` mapping into a :class:`BoxBody` or :class:`MeshBody` (InputError naming the key)."""
    return _body_from_model(parse(Body, d, where), base_dir, where)


def check_stiffness(spec, base_dir, where="stiffness"):
    """Validate a stiffness dict with the schema; returns a cleaned copy (``kind`` filled in).

    A gradient's ``start``/``end`` may be missing or None (filled from the body's bounds later).
    A voxel stiffness reads its grid now, so a bad file fails before the build.
    """
    model = parse(Stiffness, spec, where)
    spec = copy.deepcopy(dict(spec or {}))
    spec["kind"] = model.kind
    if model.kind == "voxel":
        from .material import stiffness_from_dict
        stiffness_from_dict(spec, base_dir=base_dir, where=where)
    return spec


def _estimation_from_model(m):
    return EstimationConfig(T1=m.T1, T2=m.T2, alphas=tuple(m.alphas) if m.alphas is not None else None)


def parse_estimation(d, where="estimation"):
    """Validate an ``estimation:`` mapping into an :class:`EstimationConfig`."""
    return _estimation_from_model(parse(Estimation, d, where))


def scene_from_dict(raw, base_dir=None, name=None, source=None, variables=None, max_leaves=None,
                    mesh_hint=CLI_MESH_HINT, check_limits=True):
    """Validate a loaded scene mapping into a :class:`SceneConfig` (InputError naming bad keys).

    The whole document, the ``simulation:`` block included, is validated by
    :class:`~tet_adaptive_ros.schema.scene.Scene`; the leaf limit (``max_leaves``, default
    from ``schema.limits``) is checked before anything is built. ``mesh_hint``: how the caller
    fills a ``${mesh}`` that ``variables`` leave empty, said in the error (default the CLI's
    ``--mesh PATH``; the node names its ``mesh`` parameter). ``check_limits=False`` leaves the leaf
    limit to the caller (the CLI checks the scene its flags make, not the one they start from).
    """
    base_dir = Path(base_dir) if base_dir is not None else Path.cwd()
    if not isinstance(raw, dict):
        raise InputError(f"{source or 'scene'}: a scene must be a mapping of keys, got {type(raw).__name__}")
    raw = _substitute(raw, dict(variables or {}), str(source) if source else "scene", mesh_hint=mesh_hint)
    model = parse(Scene, raw, source=source)
    stiffness = check_stiffness(raw.get("stiffness"), base_dir)
    cfg = SceneConfig(
        name=str(model.name or name or "scene"),
        body=_body_from_model(model.body, base_dir, "body"),
        levels=model.levels,
        stiffness=stiffness,
        estimation=_estimation_from_model(model.estimation),
        simulation=copy.deepcopy(raw.get("simulation") or {}),
        base_dir=base_dir,
        source=Path(source) if source else None,
        max_leaves=max_leaves,
    )
    if check_limits:
        check_scene_limits(cfg, where=str(source) if source else "scene")
    return cfg


def load_scene(path, variables=None, max_leaves=None, mesh_hint=CLI_MESH_HINT, check_limits=True):
    """Read and validate a scene YAML file. ``variables`` fill ``${name}`` placeholders.

    ``mesh_hint`` and ``check_limits`` as in :func:`scene_from_dict`.
    """
    path = Path(path)
    raw = _files.load_yaml_file(path, "scene file")
    if raw is None:
        raise InputError(f"{path}: the scene file is empty")
    return scene_from_dict(raw, base_dir=path.resolve().parent, name=path.stem.split(".")[0],
                           source=path, variables=variables, max_leaves=max_leaves, mesh_hint=mesh_hint,
                           check_limits=check_limits)


def default_box_scene(check_limits=True):
    """Return the paper's cantilever (0.4 x 0.1 x 0.1 m, 16 x 4 x 4 cells, 2 levels, E = 1 MPa).

    ``check_limits`` as in :func:`scene_from_dict`.
    """
    return scene_from_dict({
        "name": "box",
        "body": {"kind": "box"},
        "levels": 2,
        "stiffness": {"kind": "constant", "youngs": 1.0e6, "poisson": 0.3, "density": 1000.0},
        "simulation": {"gravity": [0.0, 0.0, -9.81],
                       "fixed": [{"name": "wall", "box": {"min": [-1.0, -1.0, -1.0],
                                                          "max": [1e-6, 1.0, 1.0]}}]},
    }, check_limits=check_limits)


def mesh_body(path, kind=None, up="z", scale=1.0, fit_size=None, on_ground=False,
              cells_along_longest=8, base_dir=None):
    """Return a :class:`MeshBody` for a file, its kind from the extension unless given."""
    path = Path(path).expanduser()
    if base_dir is not None and not path.is_absolute():
        path = Path(base_dir) / path
    kind = kind or body_kind_for_path(path)
    return parse_body({"kind": kind, "path": str(path), "up": up, "scale": scale,
                       "fit_size": fit_size, "on_ground": on_ground,
                       "cells_along_longest": cells_along_longest}, Path.cwd())
