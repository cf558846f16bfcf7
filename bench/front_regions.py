#!/usr/bin/env python3
"""Where do the inhomogeneous cantilevers need their leaves? Hand-made fronts against full resolution (issue 11).

    python bench/front_regions.py --json OUT.json [--png DIR] [--only gradient ...] [--cuts 0 0.05 0.1 ...]
                                  [--reference bench/results/inhomogeneous.json] [--replot IN.json]

The bodies and settings of ``bench/inhomogeneous.py`` (sagging 1 s from rest under gravity,
fixed at x = 0). Each run is pinned to a hand-made front: the leaves from the wall to ``x = a``
and level 1 beyond (``wall side``), or level 1 up to ``a`` and the leaves beyond (``free side``),
for the cuts ``a``; no switching. Whatever an indicator picks, its front is one of such cuts or
a mix of them, so their error against their cost bounds what any indicator can reach with the
tree's linear coarse tets: if no cut reaches err_max < 1 % below some cost, no indicator does.
Errors are METHOD.md 4 against the full run (``_common.paired_runs``, cached with
inhomogeneous.py's); the cost is ``speedup_updates``, the full run's tet updates over the run's
(wall times are not compared: the runs are not interleaved). Prints and writes a list of
``{"name", "fronts": [{"leaves", "cut", "front_tets", "speedup_updates", "err_avg", "err_max"}]}``;
``--png DIR`` draws err_max against speedup_updates per body, with the adaptive default's point
from ``--reference`` (an ``inhomogeneous.py`` results file of the same bodies, if it is there).
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np

import inhomogeneous
from _common import body_panels, build_model, cached_tree, finest_vertices, paired_runs, parse_bench_args, write_results
from tet_adaptive_ros.scene import scene_from_dict
from tet_adaptive_ros.sim import Simulator, sim_config_from_dict


def cut_front(tree, cut, wall_side):
    """Level-1 tets, with the leaves where the centroid's x is below ``cut`` (``wall_side``) or above it."""
    level1 = np.arange(tree.level_offsets[1], tree.level_offsets[2])
    x = tree.rest_positions[tree.tets[level1]].mean(axis=1)[:, 0]
    fine = x < cut if wall_side else x > cut
    return np.sort(np.concatenate([level1[~fine], tree.tet_children[level1[fine]].ravel()])).astype(np.int32)


def pinned_run(model, simulation, front, frames, rate, embed):
    """Step ``frames`` frames pinned to ``front``; return (tet updates, (frames, K, 3) finest-vertex positions)."""
    sim = Simulator(model, sim_config_from_dict(dict(simulation, mode="level", level=1)))
    sim.set_front(front)
    updates, positions = 0, []
    for _ in range(frames):
        updates += sim.step(1.0 / rate).tet_updates
        positions.append(sim.interpolated_positions(embed[1], embed[2]))
    return updates, np.stack(positions)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", metavar="OUT.json")
    ap.add_argument("--png", metavar="DIR")
    ap.add_argument("--only", nargs="*", help="run only these bodies")
    ap.add_argument("--cuts", type=float, nargs="*", default=[0.0, 0.05, 0.1, 0.15, 0.2, 0.3, 0.4])
    ap.add_argument("--cells", type=int, nargs=3, default=[8, 2, 2])
    ap.add_argument("--levels", type=int, default=2)
    ap.add_argument("--reference", default=str(Path(__file__).parent / "results" / "inhomogeneous.json"),
                    help="inhomogeneous.py results whose adaptive default the figure marks (skipped if missing)")
    ap.add_argument("--replot", metavar="IN.json", help="only draw --png from an earlier --json file")
    args = parse_bench_args(ap, argv)
    reference = json.loads(Path(args.reference).read_text()) if Path(args.reference).is_file() else []
    if args.replot:
        plot(args.png or ".", json.loads(Path(args.replot).read_text()), reference)
        return 0
    rate, duration = inhomogeneous.RATE, 1.0
    frames = int(round(rate * duration))
    results = []
    for name, stiffness in inhomogeneous.bodies(args.cells, args.levels).items():
        if args.only and name not in args.only:
            continue
        scene = scene_from_dict(inhomogeneous.scene_dict(name, stiffness, args.cells, args.levels))
        tree = cached_tree(scene, f"inhom-{name}")
        model = build_model(tree)
        embed = finest_vertices(tree)
        base = dict(scene.simulation)
        full, _ = paired_runs(model, base, {}, duration, rate, embed, reuse=True)
        full_updates = sum(s["tet_updates"] for s in full["stats"])
        out = {"name": name, "leaves_total": int(tree.level_offsets[-1] - tree.level_offsets[-2]), "fronts": []}
        for wall_side in (True, False):
            for cut in args.cuts:
                front = cut_front(tree, cut, wall_side)
                updates, positions = pinned_run(model, base, front, frames, rate, embed)
                err = np.linalg.norm(positions - full["positions"], axis=2) / inhomogeneous.LENGTH
                row = {"leaves": "wall side" if wall_side else "free side", "cut": cut, "front_tets": int(len(front)),
                       "speedup_updates": float(full_updates / updates), "err_avg": float(err.mean()),
                       "err_max": float(err.max())}
                print(f"  {name}: leaves on the {row['leaves']} of x = {cut:g}: {row['speedup_updates']:.2f}x, "
                      f"{100 * row['err_avg']:.3f} % / {100 * row['err_max']:.3f} %", file=sys.stderr, flush=True)
                out["fronts"].append(row)
        results.append(out)
    write_results(results, args.json)
    if args.png and results:
        plot(args.png, results, reference)
    return 0


def plot(outdir, results, reference=()):
    """One panel per body: err_max against speedup_updates of the cuts, and the adaptive default of ``reference``."""
    def draw(ax, r):
        for side, marker in (("wall side", "o-"), ("free side", "s--")):
            rows = [f for f in r["fronts"] if f["leaves"] == side and f["err_max"] > 0]
            ax.plot([f["speedup_updates"] for f in rows], [100 * f["err_max"] for f in rows], marker,
                    label=f"leaves on the {side}")
        for ref in reference:  # the same body and tree size only
            if ref.get("name") == r["name"] and ref.get("leaves") == r.get("leaves_total") and ref["err_max"] > 0:
                ax.plot(ref["speedup_updates"], 100 * ref["err_max"], "k*", ms=10, label="adaptive default")

    body_panels(outdir, "front_regions.png", results, draw, "speed-up in tet updates")


if __name__ == "__main__":
    from _common import bench_main

    raise SystemExit(bench_main(main))
