"""Which body a node (or a session) simulates, built once and cached (ROS-free).

:func:`resolve_body` turns the node's ``tree_file`` / ``scene_file`` (+ ``mesh``) parameters
into a tree and its ``simulation:`` block. A scene is built on first use and cached under the
user's cache directory (``$XDG_CACHE_HOME/tet_adaptive_ros/trees``, default
``~/.cache/tet_adaptive_ros/trees``), keyed by the sha256 of the scene file's bytes, the mesh
file's bytes and the package version: a changed scene, mesh or builder rebuilds, an unchanged
one loads in well under a second. With no parameter the body is the package's own
``scenes/node_default.yaml`` (a soft cantilever with a handle ``tip``), so the node needs no
file outside the package.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

from . import __version__
from .errors import InputError

DEFAULT_SCENE = Path(__file__).resolve().parent / "scenes" / "node_default.yaml"


@dataclass
class Body:
    """A resolved body and where it came from.

    ``tree`` (TetTree), ``simulation`` (dict, the scene's block), ``source`` (the file it came
    from), ``tree_path`` (the tree file loaded), ``built`` (True when it was built now rather
    than loaded) and ``seconds`` (time to build or load).
    """

    tree: object
    simulation: dict
    source: Path
    tree_path: Path
    built: bool
    seconds: float


def cache_dir():
    """Return the folder cached trees go to (created on demand)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "tet_adaptive_ros" / "trees"


def _digest(paths):
    from .mesh.voxel import COVER_REVISION

    # the voxel cover's revision too: a cover fixed within a version is rebuilt, not loaded from the cache
    h = hashlib.sha256(f"tet_adaptive_ros {__version__} cover {COVER_REVISION}\n".encode())
    for p in paths:
        h.update(b"\0" if p is None else Path(p).read_bytes())
    return h.hexdigest()


def _regular_file(path, what):
    path = Path(path).expanduser()
    if not path.exists():
        raise InputError(f"{what} {path}: no such file")
    if not path.is_file():
        raise InputError(f"{what} {path}: not a regular file")
    return path


#: how the node fills a scene's ``${mesh}`` (said when a scene needs one and the ``mesh`` parameter is empty)
NODE_MESH_HINT = "set the node's mesh parameter: -p mesh:=PATH"


def resolve_body(tree_file="", scene_file="", mesh="", cache=None, log=None, progress=False, warn=None):
    """Load or build the body the parameters name; returns a :class:`Body`.

    ``tree_file`` (a tree .npz) wins; else ``scene_file`` (a scene YAML; ``mesh`` fills its
    ``${mesh}``; a scene given as ``tree_file`` is taken as ``scene_file``); else the default
    scene. ``cache`` overrides :func:`cache_dir`; ``log(str)``
    receives one line saying what was built or loaded and how long it took, ``warn(str)`` what
    is wrong but not fatal (a ``mesh`` the scene does not use; default: ``log`` with a
    ``warning:`` prefix). The parameters are the node's, and errors name them (a scene needing
    a ``${mesh}`` says ``-p mesh:=PATH``).
    """
    from .runner import SCENE_SUFFIXES, load_simulation_source
    from .scene import unused_mesh
    from .tree import load_tree

    log = log or (lambda msg: None)
    warn = warn or (lambda msg: log(f"warning: {msg}"))
    if tree_file and scene_file:
        raise InputError("give tree_file or scene_file, not both")
    t0 = time.perf_counter()
    if tree_file and Path(tree_file).suffix.lower() in SCENE_SUFFIXES:
        # a scene given as the tree: built (and cached) as scene_file would be, and said so
        log(f"tree_file {tree_file} is a scene file: building it as scene_file")
        tree_file, scene_file = "", tree_file
    if tree_file:
        path = _regular_file(tree_file, "tree_file")
        tree, simulation = load_simulation_source(path)
        seconds = time.perf_counter() - t0
        log(f"loaded tree file {path} in {seconds:.2f} s")
        return Body(tree, simulation, path, path, False, seconds)
    scene = _regular_file(scene_file, "scene_file") if scene_file else DEFAULT_SCENE
    mesh_path = _regular_file(mesh, "mesh") if mesh else None
    unused = unused_mesh(scene, mesh_path) if mesh_path is not None else None
    if unused:
        # said, and kept out of the cache key: an unused mesh would only rebuild the same body
        warn(f"{unused} (give scene_file a scene whose body.path is ${{mesh}})")
        mesh_path = None
    variables = {"mesh": str(mesh_path.resolve()), "tetmesh": str(mesh_path.resolve())} if mesh_path else None
    folder = Path(cache) if cache else cache_dir()
    key = _digest([scene, mesh_path])[:20]
    cached = folder / f"{scene.stem}-{key}.tree.npz"
    if cached.is_file():
        try:
            tree = load_tree(cached)
        except Exception as exc:  # a damaged cache entry is rebuilt, never fatal  # noqa: BLE001
            log(f"cached tree {cached} is unreadable ({exc}); rebuilding")
        else:
            simulation = json.loads(getattr(tree, "simulation", "{}") or "{}")
            seconds = time.perf_counter() - t0
            log(f"loaded cached tree of {scene} from {cached} in {seconds:.2f} s")
            return Body(tree, simulation, scene, cached, False, seconds)
    from .build import build_tree
    from .scene import load_scene
    from .tree import save_tree

    log(f"building {scene} (first use; cached as {cached}) ...")
    config = load_scene(scene, variables=variables, mesh_hint=NODE_MESH_HINT)
    tree, _summary = build_tree(config, progress=progress)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        save_tree(tree, cached)   # atomic, through a temporary file of its own: a second node never shares it
    except OSError as exc:
        log(f"could not cache the tree in {folder} ({exc}); it will be built again next time")
    seconds = time.perf_counter() - t0
    log(f"built {scene} in {seconds:.2f} s ({len(tree.tets)} tets over {tree.n_levels} levels)")
    return Body(tree, dict(config.simulation or {}), scene, cached, True, seconds)
