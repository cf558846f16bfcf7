#!/usr/bin/env python3
"""A local push on the inhomogeneous bunny: where adaptivity should shine.

    python bench/local_push.py --json OUT.json --png DIR [--mesh PATH] [--duration 2]
                               [--sweep 1e-4 2e-4 4e-4] [--switching JSON] [--reuse-full] [--quadratic]

The bunny (``../shared/data/models/bunny_6.6k.obj``, 15 cm, stiff bottom 2e5 Pa to soft top
1e4 Pa, log gradient) rests on the ground under gravity; a handle on its back (a 2 cm sphere)
is pushed down with ``--force`` N for 0.5 s, then released; 2 s in all, 60 Hz. Both runs start
from the same state, settled for ``--settle`` s at full resolution (the adaptive front then
starts at the leaves and coarsens where it may). Adaptive vs full resolution on the same
2-level tree; the figures and keys are those of paper_box.py, errors
over the bunny's longest bounding-box edge. Damping as in paper_box.py (Kelvin-Voigt 1e-4 s,
mass 8 /s to settle the drop onto the ground). ``sweep`` repeats the adaptive run for values
of ``switching.coarsen_midpoint_tol``, the setting that trades speed for accuracy here (how far
coarsening may move the settled, sagging body at once). The full run and every adaptive one step
interleaved, a frame of each in turn (``_common.run_interleaved``): their wall-time ratios are
taken at the same moments of the machine. ``--quadratic`` adds the adaptive front of quadratic
elements (``adaptive_quadratic``: the default's switching with ``element: quadratic``).
"""

import argparse
import json
import pickle
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from _common import (CACHE, ROOT, build_model, cached_tree, compare, finest_vertices, paired_runs, parse_bench_args,
                     plots, public, write_results)
from tet_adaptive_ros.sim import Simulator, sim_config_from_dict
from tet_adaptive_ros.sim.config import SimConfig
from tet_adaptive_ros.mesh.voxel import winding_numbers
from tet_adaptive_ros.scene import load_scene

RATE = 60.0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", metavar="OUT.json")
    ap.add_argument("--png", metavar="DIR")
    ap.add_argument("--mesh", default=str(ROOT.parent / "shared" / "data" / "models" / "bunny_6.6k.obj"))
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--push", type=float, default=0.5, help="seconds of pushing")
    ap.add_argument("--force", type=float, default=3.0, help="N, downwards")
    ap.add_argument("--cells", type=int, default=8, help="voxel cells along the longest extent")
    ap.add_argument("--levels", type=int, default=2)
    ap.add_argument("--T3", type=float, default=SimConfig().T3)
    ap.add_argument("--coarsen-indicator", type=float, default=SimConfig().coarsen_indicator,
                    help="children coarsen when their jumps stay below this fraction of T3")
    ap.add_argument("--switching", default="{}", metavar="JSON",
                    help='more switching settings, e.g. \'{"coarsen_midpoint_tol": 3e-4}\'')
    ap.add_argument("--sweep", type=float, nargs="*", default=[1e-4, 2e-4, 4e-4],
                    help="also run these switching.coarsen_midpoint_tol values")
    ap.add_argument("--reuse-full", action="store_true",
                    help="reuse the cached settled state and full-resolution run (for iterating)")
    ap.add_argument("--settle", type=float, default=1.0,
                    help="seconds of full-resolution settling under gravity before the timed runs (not timed)")
    ap.add_argument("--quadratic", action="store_true",
                    help="also run the adaptive front of quadratic elements (simulation.element: quadratic)")
    args = parse_bench_args(ap, argv)
    extra_switching = json.loads(args.switching)
    flagged = sorted({"T3", "coarsen_indicator"} & set(extra_switching))
    if flagged:
        ap.error(f"set {', '.join(flagged)} with their flags (--T3, --coarsen-indicator), not in --switching")

    scene = load_scene(ROOT / "config" / "scenes" / "bunny.yaml", variables={"mesh": str(Path(args.mesh).resolve())})
    scene = scene.with_overrides(body=replace(scene.body, cells_along_longest=args.cells), levels=args.levels)
    tree = cached_tree(scene, "bunny")
    model = build_model(tree)
    embed = finest_vertices(tree)
    handle = {"name": "back", "shape": "sphere", "center": [0.03, -0.01, 0.093], "radius": 0.02}
    base = dict(scene.simulation, damping={"kelvin_voigt": 1e-4, "mass": 8.0}, frame_rate=RATE,
                handles=[handle])

    def schedule(sim, t):
        sim.set_handle_force("back", force=[0.0, 0.0, -args.force if t < args.push else 0.0])

    length = model.body_size
    start = None
    if args.settle > 0:  # the bunny rests on the ground: both runs start from the same settled state
        settled = CACHE / f"bunny-settled-{tree.content_hash[:12]}-{args.settle:g}.pkl"
        if args.reuse_full and settled.exists():
            start = pickle.loads(settled.read_bytes())
        else:
            settler = Simulator(model, sim_config_from_dict(dict(base, mode="finest")))
            settler.warm_up()
            for _ in range(int(round(args.settle * RATE))):
                settler.step(1.0 / RATE)
            start = settler.snapshot()
            CACHE.mkdir(parents=True, exist_ok=True)
            settled.write_bytes(pickle.dumps(start))
            print(f"  settled {args.settle:g} s, max speed {np.abs(settler.velocities).max():.2e} m/s",
                  file=sys.stderr)
    inside = winding_numbers(tree.rest_positions[embed[0]], tree.render_positions, tree.render_faces) > 0.5

    def adaptive(extra):
        # the sweep's coarsen_midpoint_tol overrides one given in --switching (that one is the default run's)
        switching = dict(extra_switching, T3=args.T3, coarsen_indicator=args.coarsen_indicator)
        switching.update(extra)
        return dict(base, mode="adaptive", switching=switching)

    tols = [None] + list(args.sweep or [])  # None: the default
    labels = ["adaptive" if tol is None else f"adaptive coarsen_midpoint_tol={tol:g}" for tol in tols]
    variants = {label: adaptive({} if tol is None else {"coarsen_midpoint_tol": tol})
                for label, tol in zip(labels, tols)}
    if args.quadratic:  # T10 elements on the adaptive front, from the settled leaves' parents
        variants["adaptive quadratic"] = dict(adaptive({}), element="quadratic")
    full, results = paired_runs(model, base, variants, args.duration, RATE, embed, schedule=schedule, start=start,
                                schedule_key=f"push {args.force} N for {args.push} s, settled {args.settle} s",
                                reuse=args.reuse_full)

    def figures(label):
        res = results[label]
        cmp = compare(full, res, length)
        out = public(cmp)
        # METHOD.md 4 measures every finest vertex, including the voxel cover's corners outside
        # the bunny; the same figures over the vertices inside its surface say how the body fares
        err = np.linalg.norm(res["positions"][:, inside].astype(np.float64) - full["positions"][:, inside],
                             axis=2) / length
        out["err_avg_inside_surface"] = float(err.mean())
        out["err_max_inside_surface"] = float(err.max())
        worst = embed[0][cmp["err_max_vertex"]]
        worst_rest = tree.rest_positions[worst]
        out["err_max_where"] = {"time_s": (cmp["err_max_frame"] + 1) / RATE,
                                "rest_position_m": worst_rest.round(4).tolist(),
                                "inside_surface_bbox": bool(np.all((worst_rest >= tree.render_positions.min(0))
                                                                   & (worst_rest <= tree.render_positions.max(0))))}
        out.update({"switching": variants[label]["switching"], "adaptive_seconds": float(res["wall"].sum())})
        return res, cmp, out

    res, cmp, out = figures(labels[0])
    out.update({"full_seconds": float(full["wall"].sum()), "interleaved": full["interleaved"], "length_m": length,
                "leaves": int(tree.level_offsets[-1] - tree.level_offsets[-2])})
    if args.sweep:  # the accuracy / speed trade-off of coarsening
        out["sweep"] = [figures(label)[2] for label in labels[1:]]
    if args.quadratic:
        out["adaptive_quadratic"] = figures("adaptive quadratic")[2]
    write_results(out, args.json)
    if args.png:
        plots(args.png, "local_push", full, res, cmp, RATE)
    return 0


if __name__ == "__main__":
    from _common import bench_main

    raise SystemExit(bench_main(main))
