#!/usr/bin/env python3
"""Inhomogeneous bodies: the adaptive default against full resolution and uniform levels (issue 11).

    python bench/inhomogeneous.py --json OUT.json [--png DIR] [--duration 1] [--cells 8 2 2]
                                  [--levels 2] [--only NAME ...] [--reuse-full] [--switching JSON] [--start-level N]

Cantilevers of the paper's box shape (0.4 x 0.1 x 0.1 m, fixed at x = 0, sagging from rest
under gravity, 60 Hz, Kelvin-Voigt 1e-4 s and mass damping 12 /s as in paper_box.py), each
with a different inhomogeneity:

- ``gradient``: Young's modulus falling log-linearly from 1e6 Pa at the wall to 2e4 Pa at the tip;
- ``layers_thin``: horizontal layers one leaf thick, 1e7 / 1e6 Pa (bending across fine layers);
- ``segments``: four 0.1 m segments along the beam, alternately 1e7 / 1e6 Pa (an inhomogeneity
  coarser than the level-1 tets: only its three interfaces need the leaves);
- ``inclusion``: a 1e6 Pa beam with a stiff sphere (1e7 Pa, radius 30 mm) at x = 0.25 m.

(1e6 Pa is the paper box's modulus: a softer beam of this shape sags by most of its length,
far outside the small strains the estimated coarse levels are for.)

For each: the full-resolution run (the reference), the adaptive default, the adaptive default
without the bounds-gap rule (``switching.max_bounds_gap`` 1e6: how the simulator behaved before
issue 11), uniform levels 0 and 1, and level 0 as quadratic tets (``simulation.element:
quadratic``, its ``pinned`` entry has ``"element": "quadratic"``), and the adaptive front of
quadratic elements (``adaptive_quadratic``: the default's switching with ``element: quadratic``).
Errors are METHOD.md 4 (every
finest-level vertex against the full run, over the box's longest edge, all frames); speed-ups are
wall time of the full run over the run's, all runs of a body stepped interleaved, a frame of each in turn
(``_common.run_interleaved``), so that the ratios are taken at the same moments of the machine.
Prints and writes a list of ``{"name", "speedup_total", "err_avg", "err_max", "front_tets_mean",
"pinned": [{"level", "speedup_total", "err_avg", "err_max"}], "without_gap_rule": {...}}``.
``--png DIR`` draws the error against the speed-up of every run per body.
"""

import argparse
import json
import sys

import numpy as np

from _common import (body_panels, build_model, cached_tree, compare, finest_vertices, paired_runs, parse_bench_args,
                     public, write_results)
from tet_adaptive_ros.scene import scene_from_dict

RATE = 60.0
ERR_FLOOR_PCT = 1e-3  # where the figure draws an error of 0
LENGTH, WIDTH = 0.4, 0.1


def bodies(cells, levels):
    """Return each bench body's stiffness description by name."""
    leaf_z = WIDTH / cells[2] / 2 ** levels
    n_layers = int(round(WIDTH / leaf_z))
    layers = [{"shape": "box", "min": [-1, -1, k * leaf_z], "max": [1, 1, (k + 1) * leaf_z], "youngs": 1e7}
              for k in range(0, n_layers, 2)]
    segments = [{"shape": "box", "min": [x0, -1, -1], "max": [x0 + 0.1, 1, 1], "youngs": 1e7} for x0 in (0.0, 0.2)]
    common = {"poisson": 0.3, "density": 1000.0}
    return {
        "gradient": {"kind": "gradient", "axis": "x", "youngs_start": 1e6, "youngs_end": 2e4,
                     "interpolation": "log", **common},
        "layers_thin": {"kind": "regions", "youngs": 1e6, "regions": layers, **common},
        "segments": {"kind": "regions", "youngs": 1e6, "regions": segments, **common},
        "inclusion": {"kind": "regions", "youngs": 1e6, **common,
                      "regions": [{"shape": "sphere", "center": [0.25, 0.05, 0.05], "radius": 0.03, "youngs": 1e7}]},
    }


def scene_dict(name, stiffness, cells, levels):
    """Return the scene of one bench body: the box, its stiffness, gravity, the wall, the damping."""
    return {"name": name, "levels": levels, "stiffness": stiffness,
            "body": {"kind": "box", "size": [LENGTH, WIDTH, WIDTH], "cells": list(cells)},
            "simulation": {"gravity": [0.0, 0.0, -9.81], "frame_rate": RATE,
                           "damping": {"kelvin_voigt": 1e-4, "mass": 12.0},
                           "fixed": [{"name": "wall", "box": {"min": [-1, -1, -1], "max": [1e-6, 1, 1]}}]}}


def figures(full, res):
    """Return the figures of one run against the full one."""
    c = public(compare(full, res, length=LENGTH))
    fronts = [s["front_tets"] for s in res["stats"]]
    return {"speedup_total": c["speedup_total"], "speedup_updates": c["speedup_updates"],
            "err_avg": c["err_avg"], "err_max": c["err_max"],
            "front_tets_mean": float(np.mean(fronts)), "seconds": float(res["wall"].sum())}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", metavar="OUT.json")
    ap.add_argument("--png", metavar="DIR", help="write the error / speed-up figure here")
    ap.add_argument("--duration", type=float, default=1.0)
    ap.add_argument("--cells", type=int, nargs=3, default=[8, 2, 2])
    ap.add_argument("--levels", type=int, default=2)
    ap.add_argument("--only", nargs="*", help="run only these bodies")
    ap.add_argument("--reuse-full", action="store_true",
                    help="reuse a cached full-resolution run with the same settings (for iterating)")
    ap.add_argument("--switching", default="{}", metavar="JSON",
                    help='more switching settings of the adaptive runs, e.g. \'{"indicator": "traction"}\'')
    ap.add_argument("--start-level", type=int, default=0,
                    help="initial front of the adaptive runs (simulation.level, held min_dwell frames); default 0")
    ap.add_argument("--no-gap-rule-run", action="store_true", help="skip the run without the bounds-gap rule")
    ap.add_argument("--no-pinned", action="store_true", help="skip the pinned levels' runs")
    ap.add_argument("--no-quadratic", action="store_true",
                    help="skip the quadratic runs (pinned level 0 and adaptive, simulation.element: quadratic)")
    ap.add_argument("--replot", metavar="IN.json", help="only draw --png from an earlier --json file")
    args = parse_bench_args(ap, argv)
    if args.replot:
        with open(args.replot) as fh:
            plot(args.png or ".", json.load(fh))
        return 0

    switching = json.loads(args.switching)
    unknown = sorted(set(args.only or ()) - set(bodies(args.cells, args.levels)))
    if unknown:   # --only bogus printed [] and exited 0
        known = ", ".join(bodies(args.cells, args.levels))
        ap.error(f"--only: no body named {', '.join(unknown)}; the bodies: {known}")
    results = []
    for name, stiffness in bodies(args.cells, args.levels).items():
        if args.only and name not in args.only:
            continue
        scene = scene_from_dict(scene_dict(name, stiffness, args.cells, args.levels))
        tree = cached_tree(scene, f"inhom-{name}")
        model = build_model(tree)
        embed = finest_vertices(tree)
        base = dict(scene.simulation)
        adaptive = dict(base, switching=switching, level=args.start_level)
        variants = {"adaptive": adaptive}
        if not args.no_gap_rule_run:
            variants["no gap rule"] = dict(adaptive, switching=dict(switching, max_bounds_gap=1e6))
        levels = list(range(0 if args.no_pinned else min(2, tree.n_levels - 1)))
        variants.update({f"level {level}": dict(base, mode="level", level=level) for level in levels})
        quadratic = [0] if tree.n_levels > 1 and not (args.no_pinned or args.no_quadratic) else []
        variants.update({f"level {level} quadratic": dict(base, mode="level", level=level, element="quadratic")
                         for level in quadratic})
        if tree.n_levels > 1 and not args.no_quadratic:  # an adaptive front of quadratic elements from level 0
            variants["adaptive quadratic"] = dict(adaptive, element="quadratic")
        full, res = paired_runs(model, base, {f"{name} {k}": v for k, v in variants.items()}, args.duration, RATE,
                                embed, reuse=args.reuse_full)
        out = {"name": name, "levels": args.levels, "leaves": int(tree.level_offsets[-1] - tree.level_offsets[-2]),
               "switching": switching, "start_level": args.start_level, "interleaved": full["interleaved"]}
        out.update(figures(full, res[f"{name} adaptive"]))
        if not args.no_gap_rule_run:
            out["without_gap_rule"] = figures(full, res[f"{name} no gap rule"])
        out["pinned"] = [dict(level=level, **figures(full, res[f"{name} level {level}"])) for level in levels]
        out["pinned"] += [dict(level=level, element="quadratic",
                               **figures(full, res[f"{name} level {level} quadratic"])) for level in quadratic]
        if f"{name} adaptive quadratic" in res:
            out["adaptive_quadratic"] = figures(full, res[f"{name} adaptive quadratic"])
        out["full_seconds"] = float(full["wall"].sum())
        out["goals_met"] = bool(out["err_avg"] < 0.0025 and out["err_max"] < 0.01
                                and all(out["err_max"] < p["err_max"] for p in out["pinned"]
                                        if p["level"] == 1 and "element" not in p))
        print(json.dumps(out), file=sys.stderr, flush=True)
        results.append(out)
    write_results(results, args.json)
    if args.png and results:
        plot(args.png, results)
    return 0


def plot(outdir, results):
    """One panel per body: err_max against speed-up for the adaptive default, without the rule, levels."""
    def draw(ax, r):
        runs = [("adaptive", r, "o")]
        if "without_gap_rule" in r:
            runs.append(("no gap rule", r["without_gap_rule"], "x"))
        if "adaptive_quadratic" in r:
            runs.append(("adaptive quadratic", r["adaptive_quadratic"], "D"))
        runs += [(f"level {p['level']}" + (" quadratic" if "element" in p else ""), p, "^" if "element" in p else "s")
                 for p in r["pinned"]]
        for label, f, marker in runs:
            # a run on the full front has no error at all: drawn on the floor, so that it shows
            err = max(100 * f["err_max"], ERR_FLOOR_PCT)
            ax.plot(f["speedup_total"], err, marker, label=label + (" (exact)" if err == ERR_FLOOR_PCT else ""), ms=8)

    body_panels(outdir, "inhomogeneous.png", results, draw, "speed-up vs full")


if __name__ == "__main__":
    from _common import bench_main

    raise SystemExit(bench_main(main))
