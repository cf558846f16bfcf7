#!/usr/bin/env python3
"""Real-time factor of every shipped scene, as a new user runs it (issue 10).

    python bench/realtime.py --json OUT.json [--busy] [--scenes box bunny ...] [--duration 5]
                             [--repeats 1] [--liver-mesh PATH]
                             [--integrator explicit|implicit] [--steps-per-frame K] [--cg-tolerance X]
                             [--element linear|quadratic]
                             [--newton-iterations N] [--switching JSON]

Each scene (its mesh from ``../shared/data/models/``) is built once (cached under
``bench/.cache/``) and run unpaced for ``--duration`` s at 60 Hz at its defaults, with a scripted
push: a probe handle (the scene's own where it has one, else a sphere made at run time) is
pushed with the force of the table below, ramped in over 0.25 s from t = 1 s, held until
t = 3 s, then released. The simulator starts with ``warm_up()`` as a node does.

Per scene: ``real_time_factor`` (simulated s / wall s of the frames, front updates included),
``front_tets_mean``, ``substeps_per_s`` (fine substeps per simulated second),
``ns_per_tet_update`` (step time / tet force evaluations), ``max_strain`` (largest Green strain
component of any frame), ``guard_events``, ``non_kernel_ms_per_frame`` (the frame's time outside the
substep kernel: switching, layouts, loads) and ``front_changes`` (frames that refined or coarsened);
with ``--busy`` also ``real_time_factor_busy`` (the same run at the default threads with a
busy-loop process pinned to one core beside it) and
``real_time_factor_busy_1thread`` (the same with one numba thread). Scenes: ``box`` is the
shipped box scene, the paper's box (98304 leaves, 1 MPa); ``box_1level`` the same box at one
level (12288 leaves); ``node_default`` the ROS node's default body.

``--integrator implicit`` runs the scenes with the backward-Euler integrator
(``simulation.integrator``, with ``--steps-per-frame``, ``--cg-tolerance``, ``--newton-iterations``; the scene's
other keys unchanged) and adds the implicit counts per frame (``implicit``: force passes,
tangent products, CG iterations, unconverged solves; ``tet_updates_per_frame`` counts them all).
``--element quadratic`` runs the scenes' fronts as 10-node elements (``simulation.element``;
``box_1level`` has no finer vertices for them and fails); a tet update is then one Gauss point's.

Timings on a shared machine are noisy: ``--repeats N`` runs each case N times and reports
the best (``*_runs`` hold all); with ``--busy`` the default-thread and one-thread runs alternate.
Not a timed test: it only prints figures.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import time
from dataclasses import replace

import numba
import numpy as np

from _common import ROOT, cached_tree, parse_bench_args, write_results
from tet_adaptive_ros.material import Region
from tet_adaptive_ros.scene import load_scene
from tet_adaptive_ros.sim import Simulator, implicit, sim_config_from_dict

MODELS = ROOT.parent / "shared" / "data" / "models"
RATE = 60.0
PUSH_START, PUSH_RAMP, PUSH_END = 1.0, 0.25, 3.0  # s

#: name -> scene file, mesh, level override, probe: the scene's handle or a sphere made at run
#: time (centre, radius m), and the push force (3,) N
SCENES = {
    "box": dict(scene="config/scenes/box.yaml", mesh=None, levels=None,
                probe=dict(center=[0.39, 0.0, 0.1], radius=0.02), force=[0.0, 0.0, -5.0]),
    "box_1level": dict(scene="config/scenes/box.yaml", mesh=None, levels=1,
                       probe=dict(center=[0.39, 0.0, 0.1], radius=0.02), force=[0.0, 0.0, -5.0]),
    "bunny": dict(scene="config/scenes/bunny.yaml", mesh="bunny_6.6k.obj", levels=None,
                  probe=dict(center=[0.03, -0.01, 0.093], radius=0.02), force=[0.0, 0.0, -3.0]),
    "armadillo": dict(scene="config/scenes/armadillo.yaml", mesh="armadillo_7k.obj", levels=None,
                      probe=dict(center=[0.0, -0.04, 0.12], radius=0.02), force=[0.0, 0.5, 0.0]),
    "liver": dict(scene="config/scenes/liver.yaml", mesh="liver_sofa_5k_remeshed.obj", levels=None,
                  probe="probe", force=[0.0, 1.0, 0.0]),
    "node_default": dict(scene="tet_adaptive_ros/scenes/node_default.yaml", mesh=None, levels=None,
                         probe="tip", force=[0.0, 0.0, -1.0]),
}


@contextlib.contextmanager
def busy_core():
    """Run a busy-loop process pinned to one core for the duration of the block."""
    core = min(os.sched_getaffinity(0))
    code = f"import os\nos.sched_setaffinity(0, {{{core}}})\nwhile True:\n    pass\n"
    proc = subprocess.Popen([sys.executable, "-c", code])
    time.sleep(0.3)  # let it start spinning
    try:
        yield core
    finally:
        proc.terminate()
        proc.wait()


def load(name, liver_mesh=None):
    """Return ``(tree, simulation dict, spec)`` of a bench scene."""
    spec = SCENES[name]
    mesh = spec["mesh"]
    if name == "liver" and liver_mesh:
        mesh = liver_mesh
    variables = {"mesh": str((MODELS / mesh).resolve())} if mesh else None
    scene = load_scene(ROOT / spec["scene"], variables=variables)
    if mesh and scene.body.kind in ("mesh", "tetmesh"):  # the kind follows the file, as the CLI does
        from tet_adaptive_ros.scene import body_kind_for_path
        scene = scene.with_overrides(body=replace(scene.body, kind=body_kind_for_path(mesh)))
    if spec["levels"] is not None:
        scene = scene.with_overrides(levels=spec["levels"])
    tree = cached_tree(scene, f"rt-{name}")
    return tree, dict(scene.simulation or {}), spec


def add_probe(sim, spec):
    """Return the name of the handle a scene's scripted push acts on, adding it to ``sim`` when needed.

    The scene's own handle where ``spec["probe"]`` names one it has; else a sphere made at run
    time (a center and radius, or on the topmost rest point for a name the scene lacks).
    """
    probe = spec["probe"]
    if isinstance(probe, str) and probe in sim.handle_names:
        return probe
    if isinstance(probe, str):
        rest = sim.model.rest_positions
        probe = dict(center=rest[np.argmax(rest[:, 2])].tolist(), radius=0.1 * sim.model.body_size)
    handle = "bench_probe"
    sim.add_handle(handle, region=Region(name=handle, shape="sphere", youngs=1.0, poisson=0.3,
                                         params={"center": list(probe["center"]), "radius": probe["radius"]}))
    return handle


def push_force(spec, t):
    """Return the scripted push (3,) [N] at time ``t`` [s]: ramped in from PUSH_START, held, released at PUSH_END."""
    ramp = np.clip((t - PUSH_START) / PUSH_RAMP, 0.0, 1.0) if t < PUSH_END else 0.0
    return ramp * np.asarray(spec["force"], dtype=np.float64)


def run_once(tree, simulation, spec, duration, threads=None, snapshots=()):
    """Run a scene once, unpaced, and return its figures; ``threads``: numba threads (None: as they are).

    ``snapshots``: frame numbers after which the vertex pool's positions (V, 3) [m] are kept, returned
    under ``"positions"`` ({frame: array}; not JSON).
    """
    before = numba.get_num_threads()
    if threads is not None:
        numba.set_num_threads(threads)
    try:
        sim = Simulator(tree, sim_config_from_dict(simulation))
        handle = add_probe(sim, spec)
        sim.warm_up()
        n = int(round(duration * RATE))
        walls, stats, positions = [], [], {}
        for k in range(n):
            sim.set_handle_force(handle, force=push_force(spec, k / RATE))
            t0 = time.perf_counter()
            st = sim.step(1.0 / RATE)
            walls.append(time.perf_counter() - t0)
            stats.append(st)
            if k + 1 in snapshots:
                positions[k + 1] = sim.vertex_positions()
        wall = float(np.sum(walls))
        step = float(sum(s.step_time for s in stats))
        updates = int(sum(s.tet_updates for s in stats))
        policy = getattr(sim, "thread_policy", None)
        return {
            "real_time_factor": n / RATE / wall,
            "front_tets_mean": float(np.mean([s.front_tets for s in stats])),
            "front_tets_max": int(max(s.front_tets for s in stats)),
            "substeps_per_s": float(sum(s.substeps for s in stats) / (n / RATE)),
            "ns_per_tet_update": 1e9 * step / max(updates, 1),
            "max_strain": float(np.nanmax([s.max_strain for s in stats])),
            "guard_events": int(sum(s.guard_events for s in stats)),
            "guard_resets": int(sum(s.guard_resets for s in stats)),
            "wall_seconds": wall,
            "kernel_fraction": step / wall,   # the rest: front updates, loads, Python per frame
            "non_kernel_ms_per_frame": 1e3 * (wall - step) / n,
            "front_changes": int(sum(1 for s in stats if s.refinements or s.coarsenings)),
            "worst_frame_ms": 1e3 * float(np.max(walls)),
            "threads": numba.get_num_threads(),
            "integrator": sim.config.integrator,
            "tet_updates_per_frame": updates / n,
            "implicit": ({k: v / n for k, v in implicit.stats_dict(sim.implicit_totals).items()}
                         if sim.config.integrator == "implicit" else None),
            "thread_choices": policy.summary() if policy is not None and hasattr(policy, "summary") else None,
            **({"positions": positions, "body_size": sim.model.body_size} if snapshots else {}),
        }
    finally:
        numba.set_num_threads(before)


def with_integrator(simulation, kind=None, steps_per_frame=None, cg_tolerance=None, newton_iterations=None):
    """Return a copy of a ``simulation:`` block with its integrator keys overridden (None: kept)."""
    out = dict(simulation)
    integ = out.get("integrator", {})
    integ = dict({"type": integ} if isinstance(integ, str) else integ)
    for key, value in (("type", kind), ("steps_per_frame", steps_per_frame), ("cg_tolerance", cg_tolerance),
                       ("newton_iterations", newton_iterations)):
        if value is not None:
            integ[key] = value
    out["integrator"] = integ
    return out


def best_of(runs):
    """Return the run with the highest real-time factor, plus every run's factor."""
    best = max(runs, key=lambda r: r["real_time_factor"])
    return dict(best, real_time_factor_runs=[r["real_time_factor"] for r in runs])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", metavar="OUT.json")
    ap.add_argument("--scenes", nargs="*", default=list(SCENES), choices=list(SCENES))
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--busy", action="store_true",
                    help="also run each scene beside a busy-loop process pinned to one core (default and 1 thread)")
    ap.add_argument("--integrator", choices=("explicit", "implicit"), default=None,
                    help="override the scenes' simulation.integrator.type")
    ap.add_argument("--element", choices=("linear", "quadratic"), default=None,
                    help="override the scenes' simulation.element (quadratic: the adaptive front of T10 elements)")
    ap.add_argument("--steps-per-frame", type=int, default=None, help="implicit steps per frame (default: the key's)")
    ap.add_argument("--cg-tolerance", type=float, default=None, help="implicit CG tolerance (default: the key's)")
    ap.add_argument("--newton-iterations", type=int, default=None, help="implicit Newton iterations (default: 1)")
    ap.add_argument("--liver-mesh", help="another liver mesh from ../shared/data/models (e.g. liver_sofa_tet596.msh)")
    ap.add_argument("--switching", default="{}", metavar="JSON",
                    help='switching settings over the scenes\' own, e.g. \'{"indicator": "residual"}\'')
    args = parse_bench_args(ap, argv)
    switching = json.loads(args.switching)

    out = []
    for name in args.scenes:
        tree, simulation, spec = load(name, args.liver_mesh)
        simulation = with_integrator(simulation, args.integrator, args.steps_per_frame, args.cg_tolerance,
                                     args.newton_iterations)
        if args.element:
            simulation = dict(simulation, element=args.element)
        if switching:
            simulation = dict(simulation, switching={**simulation.get("switching", {}), **switching})
        runs = [run_once(tree, simulation, spec, args.duration) for _ in range(args.repeats)]
        row = {"scene": name, **best_of(runs), "leaves": int(tree.level_offsets[-1] - tree.level_offsets[-2]),
               "min_dihedral_deg": float(_min_dihedral(tree))}
        row["real_time_factor_busy"] = row["real_time_factor_busy_1thread"] = None
        if args.busy:
            busy, one = [], []
            with busy_core():
                # alternating, so that both see the same stretch of a drifting machine (run in two
                # blocks, the node's body kept 0.76 of its one-thread factor with one thread in both)
                for _ in range(args.repeats):
                    busy.append(run_once(tree, simulation, spec, args.duration))
                    one.append(run_once(tree, simulation, spec, args.duration, threads=1))
            b, o = best_of(busy), best_of(one)
            row.update(real_time_factor_busy=b["real_time_factor"],
                       real_time_factor_busy_runs=b["real_time_factor_runs"],
                       real_time_factor_busy_1thread=o["real_time_factor"],
                       real_time_factor_busy_1thread_runs=o["real_time_factor_runs"],
                       busy_thread_choices=b["thread_choices"], worst_frame_ms_busy=b["worst_frame_ms"])
            row["busy_keeps"] = row["real_time_factor_busy"] / row["real_time_factor_busy_1thread"]
        print(json.dumps(row), flush=True)
        out.append(row)
    write_results(out, args.json, echo=False)
    return 0


def _min_dihedral(tree):
    from tet_adaptive_ros.tree import tet_quality
    lo, hi = int(tree.level_offsets[-2]), int(tree.level_offsets[-1])
    return tet_quality(tree.rest_positions, tree.tets[lo:hi])[0].min()


if __name__ == "__main__":
    from _common import bench_main

    raise SystemExit(bench_main(main))
