"""The ``tet-adaptive`` command line.

Each subcommand is a pair of functions, ``add_<name>_args(parser)`` and ``cmd_<name>(args)``
(returning the exit status), registered in :data:`SUBCOMMANDS`. To add one (e.g. ``run``)::

    def add_run_args(p):
        p.add_argument("tree")
    def cmd_run(args):
        ...
        return 0
    SUBCOMMANDS["run"] = (add_run_args, cmd_run, "simulate a tree file")

Every :class:`~tet_adaptive_ros.errors.TetAdaptiveError` is printed as one line on stderr,
``tet-adaptive: error: ...``, and the process exits with its ``exit_code`` (input 2, tree
file 3, simulation 4); Ctrl-C exits 130. No tracebacks for user errors.
"""

from __future__ import annotations

import argparse
import errno
import json
import math
import os
import sys
import time
from pathlib import Path

from . import __version__
from .errors import InputError, TetAdaptiveError, exc_text
from .schema.files import check_regular_output, json_text, naming, same_file, write_atomic

PROG = "tet-adaptive"


# ------------------------------------------------------------------ inputs and outputs

#: the output options that write an MCAP recording: a regular file only (it is written at offsets it seeks
#: back to); every other output may also be a FIFO or character device, written into as a stream
RECORDING_OUTPUTS = ("--record", "recover")


def check_outputs(outputs, inputs=()):
    """Refuse, before any work, an output that names an input file or another output, or is no regular file.

    ``outputs``: ``(option, path)`` pairs (``path`` None or empty for an option not given);
    ``inputs``: ``(what, path)`` pairs, the files the command reads. Raises
    :class:`~tet_adaptive_ros.errors.InputError` (one line, exit 2), so that an output option
    given the input's name never replaces the input, and an existing device node, socket or
    folder is never replaced by the output written there (a FIFO or character device is written
    into, except by the :data:`RECORDING_OUTPUTS`).
    """
    outs = [(flag, p) for flag, p in outputs if p]
    ins = [(what, p) for what, p in inputs if p]
    for i, (flag, out) in enumerate(outs):
        check_regular_output(out, flag, streams=flag not in RECORDING_OUTPUTS)
        for what, inp in ins:
            if same_file(out, inp):
                raise InputError(f"{flag} needs a new output file, not the {what} itself ({out})")
        for flag_b, out_b in outs[:i]:
            if same_file(out, out_b):
                raise InputError(f"{flag} {out} is also the {flag_b} output: give each output its own file")


def scene_input_files(cfg):
    """Return ``(what, path)`` pairs of the files a loaded scene reads: itself, its mesh, its voxel grid."""
    files = []
    if cfg.source is not None:
        files.append(("scene file", cfg.source))
    path = getattr(cfg.body, "path", None)
    if path:
        files.append(("mesh file", path))
    stiffness = cfg.stiffness if isinstance(cfg.stiffness, dict) else {}
    if stiffness.get("kind") == "voxel" and stiffness.get("file"):
        grid = Path(str(stiffness["file"])).expanduser()
        files.append(("voxel stiffness file", grid if grid.is_absolute() else Path(cfg.base_dir) / grid))
    return files


#: how ``run`` and ``schema --check`` say that a --mesh their scene does not use goes elsewhere
MESH_HINT = "a scene takes --mesh through ${mesh} in its body.path; build --mesh replaces a scene's body instead"


def warn_unused_mesh(source, mesh):
    """Warn on stderr when ``--mesh`` is given with a scene (or a tree file) that does not use it."""
    from .runner import SCENE_SUFFIXES
    from .scene import unused_mesh

    if not mesh:
        return
    if Path(source).suffix.lower() not in SCENE_SUFFIXES:
        unused = f"mesh {mesh} is not used: {source} is a tree file, which holds its body"
    else:
        unused = unused_mesh(source, mesh)
    if unused:
        print(f"{PROG}: warning: {unused} ({MESH_HINT})", file=sys.stderr)


def warn_ineffective(simulation):
    """Warn on stderr, one line each, about the settings of a ``simulation:`` block that have no effect."""
    from .sim.config import ineffective_settings

    for text in ineffective_settings(simulation):
        print(f"{PROG}: warning: {text}", file=sys.stderr)


def dir_outputs(flag, folder, names):
    """Return ``(option, path)`` pairs of the files ``names`` a command writes into ``folder``."""
    return [(flag, Path(folder) / name) for name in names] if folder else []


# ------------------------------------------------------------------------------- build

def add_build_args(p):
    p.add_argument("scene", nargs="?", help="scene YAML (config/scenes/*.yaml); default: the paper's box")
    p.add_argument("--out", "-o", required=True, help="tree file to write (.npz)")
    body = p.add_argument_group("body (override the scene's)")
    body.add_argument("--box", action="store_true", help="the built-in box (the paper's cantilever)")
    body.add_argument("--box-size", nargs=3, type=float, metavar=("X", "Y", "Z"), help="box size, m")
    body.add_argument("--box-cells", nargs=3, type=int, metavar=("NX", "NY", "NZ"),
                      help="box cubes along x, y, z (6 tets each)")
    body.add_argument("--mesh", metavar="PATH",
                      help="mesh file (surface OBJ/STL/PLY/OFF or tet msh/vtk/vtu/node/ele): "
                           "fills ${mesh} in the scene and replaces its body's path")
    body.add_argument("--tetmesh", metavar="PATH", help="tet mesh file (msh v1/v2/v4, vtk, vtu, .node/.ele)")
    body.add_argument("--up", choices=["y", "z"], help="the mesh file's up axis")
    body.add_argument("--scale", type=float, help="mesh units -> m")
    body.add_argument("--fit-size", type=float, metavar="M", help="scale the mesh so its longest extent is M metres")
    body.add_argument("--cells", type=int, metavar="N", help="voxel cells along the longest extent (surface meshes)")
    p.add_argument("--levels", type=int, help="subdivision levels (tets grow as 8^N)")
    p.add_argument("--stiffness", metavar="SPEC",
                   help="constant:E[,nu] | gradient:AXIS:E_START:E_END[:START:END] | a YAML/JSON file")
    p.add_argument("--min-dihedral", type=float, metavar="DEG",
                   help="refuse base tets with a smaller dihedral angle (slivers; default 10 degrees, 0 accepts all)")
    p.add_argument("--repair-slivers", action="store_true",
                   help="a tet mesh with slivers: voxelise its boundary surface instead of refusing it")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    from .schema.command import add_max_leaves_arg
    add_max_leaves_arg(p)


def _stiffness_from_flag(text):
    from .material import parse_stiffness_flag
    path = Path(text)
    if path.suffix.lower() in (".yaml", ".yml", ".json") or path.is_file():
        from .schema.files import load_yaml_file
        spec = load_yaml_file(path, "stiffness file")  # a regular file, bounded, safe YAML
        if spec is None:  # it gave the default modulus without a word
            raise InputError(f"--stiffness: the stiffness file {path} is empty")
        if isinstance(spec, dict) and "stiffness" in spec and isinstance(spec["stiffness"], dict):
            spec = spec["stiffness"]
        return spec, path.resolve().parent
    return parse_stiffness_flag(text), None


def scene_from_args(args):
    """Return the scene file (or a default) with the command line's overrides applied."""
    from dataclasses import replace

    from . import scene as sc

    mesh_arg = args.mesh or args.tetmesh
    if args.mesh and args.tetmesh:
        raise InputError("give --mesh or --tetmesh, not both")
    if args.box and mesh_arg:
        raise InputError("give --box or a mesh, not both")
    mesh_path = str(Path(mesh_arg).expanduser().resolve()) if mesh_arg else None
    # the leaf limit is checked on the scene the flags make (with_overrides below), not on the one they start
    # from: --box-cells 2 1 1 --levels 0 --max-leaves 100 was refused for the default box's 98304 leaves
    if args.scene:
        cfg = sc.load_scene(args.scene, variables={"mesh": mesh_path, "tetmesh": mesh_path}, check_limits=False)
    elif mesh_arg:
        cfg = sc.scene_from_dict({"name": Path(mesh_arg).stem, "levels": 1,
                                  "body": {"kind": sc.body_kind_for_path(mesh_arg), "path": mesh_path}},
                                 check_limits=False)
    else:
        cfg = sc.default_box_scene(check_limits=False)

    body = cfg.body
    if args.box:
        body = body if isinstance(body, sc.BoxBody) else sc.BoxBody()
    if mesh_arg:
        kind = "tetmesh" if args.tetmesh else sc.body_kind_for_path(mesh_arg)
        if isinstance(body, sc.MeshBody):
            body = replace(body, kind=kind, path=Path(mesh_path))
        else:
            body = sc.mesh_body(mesh_path, kind=kind)
    if args.box_size or args.box_cells:
        if not isinstance(body, sc.BoxBody):
            raise InputError("--box-size/--box-cells need a box body (add --box)")
        d = {"kind": "box", "size": list(args.box_size or body.size),
             "cells": list(args.box_cells or body.cells), "origin": list(body.origin)}
        body = sc.parse_body(d, cfg.base_dir, where="--box-size/--box-cells")
    mesh_changes = {k: v for k, v in (("up", args.up), ("scale", args.scale),
                                      ("fit_size", args.fit_size),
                                      ("cells_along_longest", args.cells)) if v is not None}
    if mesh_changes:
        flag_of = {k: "--cells" if k == "cells_along_longest" else "--" + k.replace("_", "-") for k in mesh_changes}
        flags = list(flag_of.values())
        if not isinstance(body, sc.MeshBody):
            raise InputError(f"{'/'.join(flags)} {'applies' if len(flags) == 1 else 'apply'} only to a mesh body")
        d = {"kind": body.kind, "path": str(body.path), "up": body.up, "scale": body.scale,
             "fit_size": body.fit_size, "on_ground": body.on_ground,
             "cells_along_longest": body.cells_along_longest}
        d.update(mesh_changes)
        if args.cells is not None:
            d["cells_along_longest"] = args.cells
        where = "mesh flags"
        try:
            body = sc.parse_body(d, cfg.base_dir, where=where)
        except InputError as exc:  # name the flag the user typed, not the scene key it sets
            text = str(exc)
            for key, flag in flag_of.items():
                if text.startswith(f"{where}.{key}:"):
                    raise InputError(flag + text[len(f"{where}.{key}"):]) from None
            raise
    changes = {"body": body}
    if args.levels is not None:
        changes["levels"] = args.levels
    if args.stiffness is not None:  # --stiffness '' is refused, not the default
        spec, base = _stiffness_from_flag(args.stiffness)
        changes["stiffness"] = sc.check_stiffness(spec, base or cfg.base_dir, where="--stiffness")
        if base is not None:
            changes["base_dir"] = base
    return cfg.with_overrides(**changes)


def _fmt_bytes(n):
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1024 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024.0


def format_summary(s):
    """Return the human-readable summary table of a build or a tree file."""
    lines = []
    head = s.get("scene") or s.get("file") or "tree"
    lines.append(f"{head}: {s['levels']} levels, {s['tets']} tets, {s['vertices']} vertices, "
                 f"render mesh {s['render_vertices']} vertices / {s['render_faces']} faces")
    lines.append(f"  {'level':>5} {'tets':>10} {'min dihedral':>13} {'max aspect':>11} {'mean aspect':>12}")
    for q in s["quality"]:
        lines.append(f"  {q['level']:>5} {q['tets']:>10} {q['min_dihedral_deg']:>12.2f}\u00b0 "
                     f"{q['max_aspect']:>11.3f} {q['mean_aspect']:>12.3f}")
    lo, hi = s["bounds"]
    ext = [high - low for low, high in zip(lo, hi)]
    ratio = s.get("cover_ratio")
    cover = f" ({ratio:.2f}x the render surface's {s['surface_volume_m3']:.4g})" if ratio and ratio > 1.005 else ""
    lines.append(f"  extent {ext[0]:.4g} x {ext[1]:.4g} x {ext[2]:.4g} m, volume {s['volume_m3']:.4g} m^3{cover}, "
                 f"E {s['youngs_range_pa'][0]:.4g}..{s['youngs_range_pa'][1]:.4g} Pa ({s['stiffness_kind']})")
    if "base_min_dihedral_deg" in s:
        fixed = (f"; repaired: the tet mesh's {s['slivers']} slivers (smallest {s['base_min_dihedral_deg']:.2f}\u00b0) "
                 f"replaced by its voxelised boundary" if s.get("slivers_repaired") else "")
        lines.append(f"  base tets: smallest dihedral {s['quality'][0]['min_dihedral_deg']:.2f}\u00b0 "
                     f"(bound {s['min_dihedral_bound_deg']:g}\u00b0){fixed}")
    for g in s.get("bounds_gap", ()):
        lines.append(f"  level {g['level']}: Voigt-Reuss bounds gap max {g['max']:.3g} (90 % below {g['p90']:.3g}); "
                     + (f"{g['held']} tets ({100 * g['held_volume_fraction']:.1f} % of the volume) above "
                        f"{g['max_bounds_gap']:g} stay finer on adaptive fronts" if g["held"] else
                        f"none above {g['max_bounds_gap']:g}"))
    if "estimation_seconds" in s:
        lines.append(f"  estimation {s['estimation_seconds']:.2f} s "
                     f"(Newton failures {s['newton_failures']}), total {s['total_seconds']:.2f} s")
    if s.get("file_bytes") is None and s.get("file"):
        lines.append(f"  file {s['file']}: written as a stream")
    elif "file_bytes" in s:
        lines.append(f"  file {s.get('file')}: {_fmt_bytes(s['file_bytes'])}, "
                     f"{s['bytes_per_leaf']:.0f} bytes per leaf")
    return "\n".join(lines)


def cmd_build(args):
    from .build import build_and_save

    stiffness_file = args.stiffness if args.stiffness and Path(args.stiffness).is_file() else None
    inputs = [("scene file", args.scene), ("mesh file", args.mesh), ("tet mesh file", args.tetmesh),
              ("stiffness file", stiffness_file)]
    check_outputs([("--out", args.out)], inputs)  # before the scene is even read
    cfg = scene_from_args(args)
    check_outputs([("--out", args.out)], scene_input_files(cfg))
    if args.min_dihedral is not None and not (0.0 <= args.min_dihedral < 90.0):
        raise InputError(f"--min-dihedral must lie in [0, 90) degrees, got {args.min_dihedral}")
    _tree, summary = build_and_save(cfg, args.out, progress=not args.no_progress, min_dihedral=args.min_dihedral,
                                    repair_slivers=args.repair_slivers)
    if args.json:
        print(json_text(summary, indent=2, default=str))
    else:
        print(format_summary(summary))
    return 0


# -------------------------------------------------------------------------------- info

def add_info_args(p):
    p.add_argument("file", help="tree file (.npz) written by tet-adaptive build (a scene: build it first)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    from .schema.command import add_max_leaves_arg
    add_max_leaves_arg(p)


def _not_a_tree(path):
    """Say what ``path`` is when it is a scene or a recording (not a tree file ``info`` reads), else None."""
    from .record.reader import MCAP_MAGIC
    from .runner import SCENE_SUFFIXES

    path = Path(path)
    if path.suffix.lower() in SCENE_SUFFIXES:
        tree = path.name[:-len(path.suffix)] + ".tree.npz"
        return (f"{path} is a scene, not a tree file: build it first with `{PROG} build {path} --out {tree}` "
                f"and give info the tree file")
    head = b""
    try:
        if path.is_file():  # only a regular file is opened: a FIFO would block
            with open(path, "rb") as fh:
                head = fh.read(len(MCAP_MAGIC))
    except OSError:  # unreadable: load_tree says so
        pass
    if head == MCAP_MAGIC:
        return (f"{path} is an MCAP recording, not a tree file: summarise it with `{PROG} report {path}`; "
                f"info takes a tree file (.npz from {PROG} build)")
    return None


def cmd_info(args):
    from .build import tree_summary
    from .tree import load_tree

    what = _not_a_tree(args.file)
    if what:
        raise InputError(what)
    tree = load_tree(args.file)
    summary = tree_summary(tree, path=args.file)
    summary["stiffness"] = tree.stiffness_description()
    if args.json:
        print(json_text(summary, indent=2, default=str))
    else:
        print(format_summary(summary))
        print(f"  stiffness {json.dumps(summary['stiffness'], sort_keys=True)}")
        print(f"  content hash {tree.content_hash}")
    return 0


# --------------------------------------------------------------------------------- run

def add_run_args(p):
    p.add_argument("source", help="scene YAML (built first) or tree file (.npz) from tet-adaptive build")
    p.add_argument("--duration", type=float,
                   help=f"simulated seconds, in (0, 1e7] (default: the scene's simulation.duration, else "
                        f"{DEFAULT_RUN_DURATION_S:g})")
    p.add_argument("--mesh", metavar="PATH", help="fills ${mesh} in a scene file")
    p.add_argument("--mode", choices=["adaptive", "finest", "level"], help="front selection (default: the scene's)")
    p.add_argument("--level", type=int, help="the pinned level for --mode level, or the initial front (adaptive: held "
                                             "min_dwell frames before it may coarsen)")
    p.add_argument("--element", choices=["linear", "quadratic"],
                   help="the front's tets (modes level and adaptive): linear, or quadratic (10-node, bend "
                        "without locking; default: the scene's)")
    p.add_argument("--T3", type=float, help="refinement threshold of the strain-jump indicator")
    p.add_argument("--frame-rate", type=float, help="frames per second (default: the scene's, else 60)")
    p.add_argument("--json", metavar="OUT.json", help="write per-frame and per-second statistics here")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress output on stderr: the bar while building a scene, the progress line "
                        f"printed after {PROGRESS_INTERVAL_S:g} s of wall time without output")
    from .session_cli import add_session_run_args
    add_session_run_args(p)
    from .schema.command import add_max_leaves_arg
    add_max_leaves_arg(p)


#: simulated seconds of a ``run`` when neither ``--duration`` nor the scene's ``simulation.duration`` says
DEFAULT_RUN_DURATION_S = 2.0


def run_duration(requested, scene_duration, frame_rate):
    """Return a run's simulated seconds: ``requested`` (``--duration``), else the scene's, else the default.

    ``scene_duration`` is ``simulation.duration`` [s] (None when unset); ``frame_rate`` [Hz]. A
    duration shorter than half a frame is refused (InputError naming where it came from).
    """
    if requested is not None:
        duration, what = float(requested), "--duration"
    elif scene_duration is not None:
        duration, what = float(scene_duration), "the scene's simulation.duration"
    else:
        duration, what = DEFAULT_RUN_DURATION_S, "the default duration"
    if duration * frame_rate < 0.5:
        raise InputError(f"{what} {duration:g} s is shorter than one frame at {frame_rate:g} Hz "
                         f"({1.0 / frame_rate:g} s)")
    return duration


def format_second(s):
    """One line of a simulated second's aggregate (:func:`runner.aggregate_second`), as ``run`` prints it."""
    levels = "/".join(str(n) for n in s["tets_per_level"])
    return (f"t={s['time']:6.2f} s  tets {levels:>18}  substeps {s['substeps']:6d}  "
            f"frame {s['wall_per_frame_ms']:8.2f} ms  +{s['refinements']}/-{s['coarsenings']}  "
            f"hanging {s['hanging']:5d}  max strain {s['max_strain']:.3g}  guard {s['guard_events']}")


#: wall seconds without a line from ``run`` after which it prints a progress line on stderr
PROGRESS_INTERVAL_S = 5.0


def _fmt_wall(seconds):
    if not math.isfinite(seconds):
        return "?"
    if seconds < 10:
        return f"{seconds:.1f} s"
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


class RunProgress:
    """Follow a ``run``: keep its frames, close its simulated seconds, say how far it got.

    :meth:`frame` takes each frame's ``FrameStats`` (or its dict): it is kept in ``frames``,
    each simulated second goes to ``on_second(aggregate)`` (``run``'s stdout line), and when
    ``interval`` wall seconds (default :data:`PROGRESS_INTERVAL_S`) passed without a line, a
    progress line goes to ``out`` (default stderr): simulated time, real-time factor, the wall
    time left. A slow body (a second of simulated time taking minutes) is not silent.
    ``progress=False`` prints no progress line; ``clock`` is the wall clock (tests give a fake).
    """

    def __init__(self, duration, frame_rate, on_second=None, progress=True, interval=None, clock=None, out=None):
        from .runner import PerSecond

        self.duration = float(duration)
        self.on_second = on_second
        self.progress = progress
        self.interval = PROGRESS_INTERVAL_S if interval is None else float(interval)
        self.clock = clock or time.perf_counter
        self.out = out
        self.frames = []
        self._per_second = PerSecond(frame_rate, self._second)
        self.start()

    def start(self):
        """Start the wall clock (the run's first frame comes next)."""
        self.t0 = self.last_line = self.clock()

    @property
    def sim_time(self):
        """Return the simulated time reached, s (0 before the first frame)."""
        return float(self.frames[-1]["time"]) if self.frames else 0.0

    def wall_seconds(self):
        """Return the wall seconds since :meth:`start`."""
        return self.clock() - self.t0

    def frame(self, stats):
        """Take one frame's stats; print a progress line when the output has been quiet too long."""
        d = stats if isinstance(stats, dict) else stats.as_dict()
        self.frames.append(d)
        self._per_second.add(d)
        if self.progress:
            now = self.clock()
            if now - self.last_line >= self.interval:
                self.last_line = now
                print(self.progress_line(now), file=self.out or sys.stderr, flush=True)

    def progress_line(self, now=None):
        """Return the progress line: simulated time, real-time factor, estimated wall time left."""
        now = self.clock() if now is None else now
        t, wall = self.sim_time, now - self.t0
        rtf = t / wall if wall > 0 else math.inf
        left = max(0.0, self.duration - t) / rtf if rtf > 0 else math.inf
        return (f"{PROG}: progress: t={t:.3f} of {self.duration:g} s simulated ({100 * t / self.duration:.0f} %), "
                f"{rtf:.3g}x real time, {_fmt_wall(wall)} wall, about {_fmt_wall(left)} left")

    def _second(self, aggregate):
        if self.on_second:
            self.on_second(aggregate)
        self.last_line = self.clock()

    def finish(self, quiet=False):
        """Close the partial last second (printed unless ``quiet``); return every second's aggregate."""
        if quiet:
            self._per_second.on_second = None
        self._per_second.finish()
        return self._per_second.seconds


def write_json(path, data):
    """Write ``data`` as strict JSON to ``path``, whole or not at all; a Ctrl-C during the write waits for it."""
    import signal
    import threading

    text = json_text(data, indent=1)
    caught = []
    main = threading.current_thread() is threading.main_thread()
    old = signal.signal(signal.SIGINT, lambda *_: caught.append(1)) if main else None
    try:
        write_atomic(path, lambda fh: fh.write(text), mode="w")
    finally:
        if main:
            signal.signal(signal.SIGINT, old)
    if caught:
        raise KeyboardInterrupt


def write_interrupted_json(path, progress, startup, **extra):
    """Write ``run``'s JSON after a Ctrl-C: the frames and seconds simulated so far, marked interrupted."""
    t = progress.sim_time
    write_json(path, {"interrupted": True, "simulated_seconds": t, "duration": progress.duration,
                      "startup_seconds": startup, "wall_seconds": progress.wall_seconds(),
                      "seconds": progress.finish(quiet=True), "frames": progress.frames, **extra})
    print(f"{PROG}: interrupted at t={t:.3f} of {progress.duration:g} s simulated; wrote the "
          f"{len(progress.frames)} frames so far to {path}", file=sys.stderr)


def cmd_run(args):
    from .runner import SCENE_SUFFIXES, check_duration, load_simulation_source, make_simulator, run_headless

    if args.duration is not None:
        check_duration(args.duration, "--duration")
    overrides = {}
    if args.frame_rate is not None:
        from .sim import sim_config_from_dict

        try:  # the simulation block's own range, said before any work
            sim_config_from_dict({"frame_rate": args.frame_rate})
        except InputError as exc:
            raise InputError(f"--frame-rate: {exc}") from None
        if args.duration is not None:
            run_duration(args.duration, None, args.frame_rate)
        overrides["frame_rate"] = args.frame_rate
    from .schema.files import check_output_file
    outputs = [("--json", args.json), ("--record", getattr(args, "record", None))]
    is_scene = Path(args.source).suffix.lower() in SCENE_SUFFIXES
    source_what = "scene file" if is_scene else "tree file"
    if args.json:  # first: these name the output as the user knows it (JSON file, recording)
        check_output_file(args.json, "JSON file", streams=True)
    if getattr(args, "record", None):
        check_output_file(args.record, "recording")
    check_outputs(outputs, [(source_what, args.source), ("mesh file", args.mesh),
                            ("commands file", getattr(args, "commands", None))])
    from .session_cli import check_session_args, run_session_cli, wants_session
    script = check_session_args(args)  # a bad --commands file or --mesh-rate: said before the build
    if args.mode:
        overrides["mode"] = args.mode
    if args.level is not None:
        overrides["level"] = args.level
    if args.element:
        overrides["element"] = args.element
    if args.T3 is not None:
        overrides["switching"] = {"T3": args.T3}
    t0 = time.perf_counter()
    variables = {"mesh": str(Path(args.mesh).expanduser().resolve())} if args.mesh else None
    if is_scene and any(p for _, p in outputs):  # the scene's mesh and voxel grid are inputs too
        from .scene import load_scene
        check_outputs(outputs, scene_input_files(load_scene(args.source, variables=variables)))
    warn_unused_mesh(args.source, args.mesh)
    tree, simulation = load_simulation_source(args.source, variables=variables, sim_overrides=overrides,
                                              progress=not args.no_progress)
    sim = make_simulator(tree, simulation)
    warn_ineffective(simulation)
    args.duration = run_duration(args.duration, sim.config.duration, float(args.frame_rate or sim.config.frame_rate))
    # loads (or compiles) the kernels now, so start-up is measured apart
    sim.warm_up(log=lambda m: print(f"{PROG}: {m}", file=sys.stderr),
                warn=lambda m: print(f"{PROG}: warning: {m}", file=sys.stderr))
    startup = time.perf_counter() - t0
    shape = f"{len(sim.stepped_tets)} {'quadratic ' if sim.quadratic_elements is not None else ''}tets"
    print(f"{PROG}: {sim.config.mode} front, {shape}, start-up {startup:.2f} s", file=sys.stderr)
    if wants_session(args):
        return run_session_cli(args, tree, simulation, sim, startup, script)
    rate = float(args.frame_rate or sim.config.frame_rate)
    progress = RunProgress(args.duration, rate, on_second=lambda s: print(format_second(s), flush=True),
                           progress=not args.no_progress)
    try:
        summary = run_headless(sim, args.duration, frame_rate=rate, on_frame=progress.frame)
    except KeyboardInterrupt:
        if args.json:
            write_interrupted_json(args.json, progress, startup, totals=sim.totals)
        raise
    seconds = progress.finish()
    sim_s = summary.frames[-1]["time"]
    rtf = sim_s / summary.wall_seconds if summary.wall_seconds > 0 else float("inf")
    print(f"simulated {sim_s:.2f} s in {summary.wall_seconds:.2f} s wall "
          f"({rtf:.2f}x real time); refinements {sim.totals['refinements']}, coarsenings "
          f"{sim.totals['coarsenings']}, guard events {sim.totals['guard_events']}")
    if args.json:
        write_json(args.json, {"interrupted": False, "simulated_seconds": sim_s, "duration": args.duration,
                               "startup_seconds": startup, "wall_seconds": summary.wall_seconds,
                               "seconds": seconds, "frames": summary.frames, "totals": sim.totals})
    return 0


# -------------------------------------------------------------------------------- node

def add_node_args(p):
    p.add_argument("--tree", metavar="FILE", help="tree file to simulate (parameter tree_file)")
    p.add_argument("--scene", metavar="FILE", help="scene YAML to build and simulate (parameter scene_file)")
    p.add_argument("--mesh", metavar="PATH", help="fills ${mesh} in the scene (parameter mesh)")
    p.add_argument("--record", metavar="OUT.mcap", help="record the session (parameters record, record_path)")
    # everything from --ros-args on is split off in main() (argparse cannot take it as a remainder)
    p.set_defaults(ros_args=[])
    p.epilog = "ROS arguments go last and are passed on as they are: --ros-args -p publish_rate_hz:=20.0"


def cmd_node(args):
    """Run the ROS 2 node (same as ``ros2 run tet_adaptive_ros sim_node``); needs rclpy."""
    from .ros import require_rclpy

    check_outputs([("--record", args.record)], [("tree file", args.tree), ("scene file", args.scene),
                                                ("mesh file", args.mesh)])
    require_rclpy()
    from .ros.node import run as node_main

    params = []
    for flag, name in ((args.tree, "tree_file"), (args.scene, "scene_file"), (args.mesh, "mesh")):
        if flag:
            params += ["-p", f"{name}:={Path(flag).expanduser().resolve()}"]
    if args.record:
        params += ["-p", "record:=true", "-p", f"record_path:={Path(args.record).expanduser().resolve()}"]
    ros_args = list(args.ros_args)
    if params:
        if "--ros-args" not in ros_args:
            ros_args += ["--ros-args"]
        ros_args += params
    return node_main([f"{PROG} node"] + ros_args)


# ------------------------------------------------------------------------- registration

#: name -> (add_arguments(parser), run(args) -> exit status, one-line help)
SUBCOMMANDS = {
    "build": (add_build_args, cmd_build, "build a tetrahedra tree file from a scene, a box or a mesh"),
    "info": (add_info_args, cmd_info, "summarise a tree file (and validate it)"),
    "run": (add_run_args, cmd_run, "simulate a scene or tree file headless, printing a per-second summary"),
    "node": (add_node_args, cmd_node, "run the ROS 2 node (ros2 run tet_adaptive_ros sim_node)"),
}
from .session_cli import (add_demo_args, add_recover_args, add_replay_args, add_report_args, cmd_demo,  # noqa: E402
                          cmd_recover, cmd_replay, cmd_report)
SUBCOMMANDS.update({
    "demo": (add_demo_args, cmd_demo, "a whole session on the default body: a scripted push, recorded, reported"),
    "replay": (add_replay_args, cmd_replay, "re-run a recording: --check its outputs, --compare settings, --record"),
    "report": (add_report_args, cmd_report, "plot a recording's statistics and print a summary (no simulation)"),
    "recover": (add_recover_args, cmd_recover, "rewrite a cut-short MCAP recording whole"),
})
from .schema.command import HELP as _SCHEMA_HELP, add_schema_args, apply_max_leaves, cmd_schema  # noqa: E402
SUBCOMMANDS["schema"] = (add_schema_args, cmd_schema, _SCHEMA_HELP)


def make_parser():
    parser = argparse.ArgumentParser(
        prog=PROG, description="Adaptive tetrahedral FEM of inhomogeneous soft bodies.")
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, (add_args, run, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        add_args(p)
        p.set_defaults(_run=run)
    return parser


def main(argv=None):
    parser = make_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    ros_args = []
    if argv[:1] == ["node"] and "--ros-args" in argv:
        i = argv.index("--ros-args")
        argv, ros_args = argv[:i], argv[i:]
    stdout, sys.stdout = sys.stdout, _NamedStdout(sys.stdout)
    try:
        args = parser.parse_args(argv)
        if ros_args:
            args.ros_args = ros_args
        apply_max_leaves(args)  # --max-leaves of build/run/info, before any scene or tree is read
        status = int(args._run(args) or 0)
        sys.stdout.flush()  # here, not at exit, where a full disk would give a traceback
        return status
    except TetAdaptiveError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # stdout piped into head: quiet, as other tools are
        _drop_stdout()
        return 141
    except OSError as exc:  # a full disk, an output folder gone: one line, whichever command wrote
        print(f"{PROG}: error: {os_error_text(exc)}", file=sys.stderr)
        return 1
    finally:
        sys.stdout = stdout


#: errno values that mean a write failed for lack of room or rights (said "cannot write ...")
_WRITE_ERRNOS = {getattr(errno, name) for name in ("ENOSPC", "EFBIG", "EDQUOT", "EROFS") if hasattr(errno, name)}


def _drop_stdout():
    """Point stdout at /dev/null, so that its unwritable buffer fails no second time at exit."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError, AttributeError):  # stdout closed or replaced (tests): nothing to flush to
        pass


class _NamedStdout:
    """``sys.stdout`` while :func:`main` runs: a failed write or flush names the standard output.

    A print to a full disk raises an OSError naming no file; through here it names stdout, and
    main says so on one line. Everything else is the wrapped stream's.
    """

    def __init__(self, stream):
        self._stream = stream

    def write(self, text):
        """Write ``text``; an OSError names the standard output."""
        with naming("the standard output"):
            return self._stream.write(text)

    def flush(self):
        """Flush; an OSError names the standard output."""
        with naming("the standard output"):
            self._stream.flush()

    def __getattr__(self, name):
        return getattr(self._stream, name)


def os_error_text(exc):
    """Return the one-line text of an OSError that reached :func:`main`: the file it names, and why."""
    name = exc.filename
    if name == "the standard output":  # what it held cannot be written at exit either
        _drop_stdout()
    why = exc.strerror or exc_text(exc) or type(exc).__name__
    if name is None:
        return f"cannot write an output: {why}" if exc.errno in _WRITE_ERRNOS else why
    return f"cannot write {name}: {why}" if exc.errno in _WRITE_ERRNOS else f"{name}: {why}"


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
