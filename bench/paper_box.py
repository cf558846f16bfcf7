#!/usr/bin/env python3
"""The paper's box experiment (Figs. 6-8): adaptive vs full resolution, sagging from rest.

    python bench/paper_box.py --json OUT.json --png DIR [--duration 2]
        [--sweep 0.04 0.1 0.15 0.25] [--pinned 0 1] [--reuse-full] [--switching JSON] [--start-level N]
        [--quadratic]

A 0.4 x 0.1 x 0.1 m box (E 1e6 Pa, nu 0.3, rho 1000), fixed to a wall at x = 0, sags under
gravity from rest; 16 x 4 x 4 cubes x 6 tets = 1536 base tets, 2 levels = 98304 leaves.
Both runs use the same tree, 60 Hz frames, the same damping: Kelvin-Voigt 1e-4 s plus a
mass-proportional 12 /s that only serves to bring the sag to equilibrium within the run
(the paper's box reaches equilibrium in about 2 s). Errors are METHOD.md 4: every finest-level
vertex, placed by the front tet that holds it, against the full-resolution run, over the
box's longest edge. All runs (full, the T3 sweep, the pinned levels) step interleaved, a
frame of each in turn, so that their wall-time ratios are taken at the same moments of the
machine (``_common.run_interleaved``). ``--quadratic`` adds the adaptive front of quadratic
elements (``adaptive_quadratic``: the default's switching with ``element: quadratic``).
"""

import argparse
import json

from _common import (build_model, cached_tree, compare, finest_vertices, paired_runs, parse_bench_args, plots, public,
                     write_results)
from tet_adaptive_ros.scene import BoxBody, default_box_scene
from tet_adaptive_ros.sim.config import SimConfig

RATE = 60.0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", metavar="OUT.json")
    ap.add_argument("--png", metavar="DIR", help="write the figures here")
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--cells", type=int, nargs=3, default=[16, 4, 4])
    ap.add_argument("--levels", type=int, default=2)
    ap.add_argument("--T3", type=float, default=SimConfig().T3,
                    help="the threshold reported at top level (default: the simulator's)")
    ap.add_argument("--sweep", type=float, nargs="*", default=[0.04, 0.1, 0.15, 0.25])
    ap.add_argument("--pinned", type=int, nargs="*", default=[],
                    help="also run these levels pinned (mode=level) as reference points")
    ap.add_argument("--reuse-full", action="store_true",
                    help="reuse a cached full-resolution run with the same settings (for iterating)")
    ap.add_argument("--switching", default="{}", metavar="JSON",
                    help='more switching settings of the adaptive runs, e.g. \'{"indicator": "traction"}\'')
    ap.add_argument("--start-level", type=int, default=0,
                    help="initial front of the adaptive runs (simulation.level, held min_dwell frames); default 0")
    ap.add_argument("--quadratic", action="store_true",
                    help="also run the adaptive front of quadratic elements (simulation.element: quadratic)")
    args = parse_bench_args(ap, argv)
    extra_switching = json.loads(args.switching)
    if "T3" in extra_switching:
        ap.error("set T3 with --T3 and --sweep, not in --switching")

    scene = default_box_scene().with_overrides(body=BoxBody(cells=tuple(args.cells)), levels=args.levels)
    tree = cached_tree(scene, "paper_box")
    model = build_model(tree)
    embed = finest_vertices(tree)
    base = dict(scene.simulation, damping={"kelvin_voigt": 1e-4, "mass": 12.0}, frame_rate=RATE)
    length = max(scene.body.size)

    def adaptive(T3):
        return dict(base, mode="adaptive", level=args.start_level,
                    switching=dict(base.get("switching", {}), **extra_switching, T3=T3))

    T3s = [args.T3] + [T3 for T3 in args.sweep if T3 != args.T3]
    variants = {f"adaptive T3={T3:g}": adaptive(T3) for T3 in T3s}
    variants.update({f"level {level}": dict(base, mode="level", level=level) for level in args.pinned})
    if args.quadratic:  # T10 elements on the adaptive front (the default's switching)
        variants["adaptive quadratic"] = dict(adaptive(args.T3), element="quadratic")
    full, results = paired_runs(model, base, variants, args.duration, RATE, embed, reuse=args.reuse_full)
    sweep = []
    for T3 in T3s:
        cmp = compare(full, results[f"adaptive T3={T3:g}"], length=length)
        cmp["T3"] = T3
        sweep.append(cmp)
    main_res, main_cmp = results[f"adaptive T3={args.T3:g}"], sweep[0]
    sweep.sort(key=lambda c: c["T3"])
    pinned = [dict(public(compare(full, results[f"level {level}"], length=length)), level=level)
              for level in args.pinned]
    out = public(main_cmp)
    out["full_seconds"] = float(full["wall"].sum())
    out["interleaved"] = full["interleaved"]
    out["adaptive_seconds"] = float(main_res["wall"].sum())
    at_tip = tree.rest_positions[embed[0], 0] > 0.4 - 1e-9
    out["final_tip_deflection_m"] = float(
        (full["positions"][-1, :, 2] - tree.rest_positions[embed[0], 2])[at_tip].mean())
    out["switching"] = extra_switching
    out["start_level"] = args.start_level
    out["sweep"] = [public(c) for c in sweep]
    if pinned:
        out["pinned_levels"] = pinned
    if args.quadratic:
        out["adaptive_quadratic"] = public(compare(full, results["adaptive quadratic"], length=length))
    write_results(out, args.json)
    if args.png:
        plots(args.png, "paper_box", full, main_res, main_cmp, RATE, sweep=sweep)
    return 0


if __name__ == "__main__":
    from _common import bench_main

    raise SystemExit(bench_main(main))
