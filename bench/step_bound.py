#!/usr/bin/env python3
"""How long an explicit substep can be: the step bound's margin on the shipped scenes (issue 10 item 3).

    python bench/step_bound.py --json OUT.json [--png DIR] [--scenes bunny armadillo ...]
                               [--cfl 0.25 0.5 0.7 0.9 1.2 1.5 1.8] [--duration 5] [--mode adaptive|finest]
                               [--undamped] [--no-bound]

Two parts per scene (the scenes, trees and scripted push of ``realtime.py``):

``bound``: per tree level, the step each tet gets from the simulator's bound ``h / c`` (METHOD 3.1,
undamped, ``cfl`` 1) against two exact linear bounds at rest: the tet's own, ``2 / omega_e`` with
``omega_e^2`` the largest eigenvalue of its 12x12 stiffness over its lumped masses (what ``h / c``
approximates), and the whole level's, ``2 / omega`` with ``omega^2`` the largest eigenvalue of the
assembled stiffness over the assembled lumped masses (scipy ``eigsh``): beyond it symplectic Euler
on that level is unstable. The level's bound is at least every tet's own (the element eigenvalue
theorem); the ratio between them is the margin a step at ``cfl`` near 1 still has for the stiffening
of large strains and for the multi-rate schedule.

``sweep``: the scene run as ``realtime.py`` runs it (``--duration`` s at 60 Hz with its push) at each
``cfl``: fine substeps per simulated second, tet updates per frame, real-time factor, guard events,
peak strain, and the largest distance of any vertex from the run at the smallest ``cfl``, over the
body's size, halfway and at the end (``deviation_mid``, ``deviation_end``). Adaptive runs also differ
in their switching decisions; ``--mode finest`` shows the time step's own error. Runs are sequential:
compare real-time factors within one scene of one file. ``--undamped`` takes all damping off (the
scenes' Kelvin-Voigt and mass damping), where step resonances of the nonlinear body show. Not a timed
test: it only prints figures.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

import realtime
from _common import parse_bench_args, write_results
from tet_adaptive_ros.analysis import step_bound
from tet_adaptive_ros.sim.model import build_model


def level_bounds(model, level):
    """Undamped step bounds [s] of one level: each tet's ``h / c`` (T,) and exact ``2 / omega_e`` (T,), the level's."""
    ids = np.arange(model.tree.level_offsets[level], model.tree.level_offsets[level + 1])
    return (model.min_altitude[ids] / model.wave_speed[ids], step_bound.element_bounds(model, ids),
            step_bound.front_bound(model, ids))


def bound_rows(tree):
    """Per level: tets, the simulator's ``h / c`` and both exact bounds (smallest over the level) and their ratios."""
    model = build_model(tree)
    rows = []
    for level in range(tree.n_levels):
        h_over_c, element, whole = level_bounds(model, level)
        ratio = element / h_over_c
        rows.append({"level": level, "tets": int(len(h_over_c)), "h_over_c_min_s": float(h_over_c.min()),
                     "element_bound_min_s": float(element.min()), "level_bound_s": float(whole),
                     "element_over_h_over_c": [float(ratio.min()), float(np.median(ratio)), float(ratio.max())],
                     "level_over_smallest_element": float(whole / element.min()),
                     "level_over_smallest_h_over_c": float(whole / h_over_c.min())})
    return rows


def sweep_rows(tree, simulation, spec, cfls, duration, mode):
    """One run per ``cfl`` (ascending); deviations from the first run's positions over the body's size."""
    n = int(round(duration * realtime.RATE))
    marks = (n // 2, n)
    rows, ref = [], None
    for cfl in sorted(cfls):
        sim_block = dict(simulation, cfl=cfl, **({"mode": mode} if mode else {}))
        r = realtime.run_once(tree, sim_block, spec, duration, snapshots=marks)
        pos, size = r.pop("positions"), r.pop("body_size")
        ref = ref or pos
        row = {"cfl": cfl, **{k: r[k] for k in ("substeps_per_s", "tet_updates_per_frame", "real_time_factor",
                                                "guard_events", "guard_resets", "max_strain", "front_tets_mean")}}
        for key, frame in zip(("deviation_mid", "deviation_end"), marks):
            row[key] = float(np.abs(pos[frame] - ref[frame]).max() / size)
        print(json.dumps(row), flush=True)
        rows.append(row)
    return rows


def plot(out, path):
    """Substeps per simulated second and deviation against ``cfl``, one line per scene; unstable runs crossed."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    for scene in out:
        rows = scene["sweep"]
        c = np.array([r["cfl"] for r in rows])
        bad = np.array([r["guard_events"] > 0 for r in rows])
        line, = ax1.plot(c, [r["substeps_per_s"] for r in rows], "o-", label=scene["scene"])
        dev = np.array([max(r["deviation_end"], 1e-7) for r in rows])
        ax2.plot(c[1:], dev[1:], "o-", color=line.get_color())
        ax1.plot(c[bad], np.array([r["substeps_per_s"] for r in rows])[bad], "kx", ms=10)
        ax2.plot(c[bad], dev[bad], "kx", ms=10)
    for ax in (ax1, ax2):
        ax.axvline(0.7, color="0.6", ls="--", lw=1)  # the default
        ax.set_xlabel("cfl (fraction of each tet's h / c)")
        ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
    ax1.set_ylabel("fine substeps per simulated second")
    ax2.set_ylabel("largest vertex deviation / body size")
    ax1.set_title("substeps (x: guard events, unstable)")
    ax2.set_title("deviation from the smallest cfl's run")
    ax1.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    print(f"wrote {path}", file=sys.stderr)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", metavar="OUT.json")
    ap.add_argument("--png", metavar="DIR", help="write step_bound.png here")
    ap.add_argument("--scenes", nargs="*", default=["bunny", "armadillo", "liver", "node_default", "box_1level"],
                    choices=list(realtime.SCENES))
    ap.add_argument("--cfl", nargs="*", type=float, default=[0.25, 0.5, 0.7, 0.9, 1.2, 1.5, 1.8])
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--mode", choices=("adaptive", "finest"), default=None, help="front mode (default: the scene's)")
    ap.add_argument("--no-bound", action="store_true", help="skip the eigenvalue bounds")
    ap.add_argument("--undamped", action="store_true", help="no damping at all (Kelvin-Voigt and mass 0)")
    args = parse_bench_args(ap, argv)
    out = []
    for name in args.scenes:
        tree, simulation, spec = realtime.load(name)
        if args.undamped:
            simulation = dict(simulation, damping={"kelvin_voigt": 0.0, "mass": 0.0})
        row = {"scene": name, "mode": args.mode or simulation.get("mode", "adaptive"), "undamped": args.undamped}
        if not args.no_bound:
            row["bound"] = bound_rows(tree)
            print(json.dumps({"scene": name, "bound": row["bound"]}), flush=True)
        row["sweep"] = sweep_rows(tree, simulation, spec, args.cfl, args.duration, args.mode)
        out.append(row)
    write_results(out, args.json, echo=False)
    if args.png:
        from pathlib import Path
        plot(out, Path(args.png) / "step_bound.png")
    return 0


if __name__ == "__main__":
    from _common import bench_main

    raise SystemExit(bench_main(main))
