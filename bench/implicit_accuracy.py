#!/usr/bin/env python3
"""Implicit (backward Euler) against explicit: accuracy, damping, frequency and cost (issue 10, item 3).

    python bench/implicit_accuracy.py [--json OUT.json] [--bodies node_default box_l0 box_l1]
                                      [--duration S] [--steps 1 2 4] [--cg-tolerances 1e-3 1e-5]
                                      [--threads 1]

Bodies: ``node_default`` (the ROS node's default body as shipped: adaptive, mass damping 4 /s),
``box_l0`` and ``box_l1`` (the paper's box, 0.4 x 0.1 x 0.1 m, E 1 MPa, fronts pinned to level 0,
1536 tets, and level 1, 12288 tets; Kelvin-Voigt 1e-4 s only, as in the box scene), and
``box_l0_stiff`` (level 0 at E 100 MPa, a stiff body: 10x the explicit substeps). Each starts
at rest, released under gravity at t = 0 (a free vibration about the static sag), at 60 Hz.
The explicit run at the scene's defaults is the reference; each implicit run takes
``steps_per_frame`` in ``--steps`` and ``cg_tolerance`` in ``--cg-tolerances`` (one Newton
iteration, the default). Figures per run:

- ``tip_err_max``, ``tip_err_mean``: |tip sag implicit - explicit| over the frames, divided by the
  explicit run's largest tip sag (the tip: mean z of the rest end face x = max);
- ``sag_settled``: the oscillation centre of a damped-cosine fit of the tip sag,
  ``z(t) = z_s + A exp(-zeta w t) cos(w_d t + phi)`` (m), and ``sag_settled_diff`` relative to
  the explicit fit's; ``freq_hz`` (w_d / 2 pi) and ``freq_shift`` relative to explicit;
  ``decay_per_cycle`` the amplitude ratio from one cycle to the next (1 = undamped) and
  ``log_decrement`` its minus log (NaN where the fit finds no mode: damped out within a
  cycle, or above the frames' Nyquist rate of 30 Hz);
- ``tet_updates_per_frame`` (explicit: tet force evaluations; implicit: forces, tangent
  products, diagonals and strain passes, each over the front), ``cg_per_frame``,
  ``cg_unconverged``, ``ms_per_frame`` (wall, stepping and front updates).

Timings are noisy on a shared machine: compare work counts as well. ``--threads`` sets numba's
threads for every run (default 1, the fair comparison on a 2-core machine that is shared).
"""

from __future__ import annotations

import argparse
import json
import time

import numba
import numpy as np

from _common import ROOT, cached_tree, parse_bench_args, write_results
from tet_adaptive_ros.scene import load_scene
from tet_adaptive_ros.sim import Simulator, implicit, sim_config_from_dict

RATE = 60.0
BODIES = {
    "node_default": dict(scene="tet_adaptive_ros/scenes/node_default.yaml", levels=None, sim={}),
    "box_l0": dict(scene="config/scenes/box.yaml", levels=1, sim={"mode": "level", "level": 0}),
    "box_l1": dict(scene="config/scenes/box.yaml", levels=1, sim={"mode": "level", "level": 1}),
    # the same box 100x stiffer (E 100 MPa, a hard rubber or soft plastic): 10x the explicit substeps
    "box_l0_stiff": dict(scene="config/scenes/box.yaml", levels=1, sim={"mode": "level", "level": 0}, youngs=1e8),
}


def load(name):
    """Return ``(tree, simulation dict)`` of a body."""
    spec = BODIES[name]
    scene = load_scene(ROOT / spec["scene"])
    if spec["levels"] is not None:
        scene = scene.with_overrides(levels=spec["levels"])
    if "youngs" in spec:
        scene = scene.with_overrides(stiffness={**scene.stiffness, "youngs": spec["youngs"]})
    tree = cached_tree(scene, f"impl-{name.split('_')[0]}-{scene.levels}")
    return tree, {**dict(scene.simulation or {}), **spec["sim"]}


def run(tree, simulation, duration):
    """Run from rest; returns the tip sag per frame (m), per-frame stats and the implicit counts."""
    sim = Simulator(tree, sim_config_from_dict(simulation))
    rest = sim.model.rest_positions
    tip = rest[:, 0] > rest[:, 0].max() - 1e-9
    sim.warm_up()
    n = int(round(duration * RATE))
    sag, walls, stats = [], [], []
    for _ in range(n):
        t0 = time.perf_counter()
        st = sim.step(1.0 / RATE)
        walls.append(time.perf_counter() - t0)
        stats.append(st)
        sag.append(float((sim.vertex_positions()[tip, 2] - rest[tip, 2]).mean()))
    return np.array(sag), walls, stats, implicit.stats_dict(sim.implicit_totals)


def fit_vibration(t, z):
    """Fit ``z_s + A exp(-a t) cos(w t + phi)``; returns (z_s [m], freq [Hz], decay per cycle) or NaNs."""
    from scipy.optimize import curve_fit

    z_s0 = 0.5 * (z.min() + z.max()) if len(z) else 0.0
    spec = np.abs(np.fft.rfft(z - z.mean()))
    freqs = np.fft.rfftfreq(len(z), t[1] - t[0])
    f0 = freqs[1 + np.argmax(spec[1:])] if len(spec) > 1 else 1.0

    def model(tt, zs, amp, a, w, phi):
        return zs + amp * np.exp(-a * tt) * np.cos(w * tt + phi)

    try:
        p, _ = curve_fit(model, t, z, p0=[z_s0, z[0] - z_s0, 1.0, 2 * np.pi * f0, 0.0], maxfev=20000)
    except (RuntimeError, ValueError):
        return float("nan"), float("nan"), float("nan")
    zs, _, a, w, _ = p
    w = abs(w)
    f, decay = w / (2 * np.pi), np.exp(-a * 2 * np.pi / w)
    if not (f < 0.5 / (t[1] - t[0]) and 1e-3 < decay <= 1.0 + 1e-6):
        # above the frames' Nyquist rate, or damped out within a cycle: no frequency to read
        f, decay = float("nan"), float("nan")
    return float(zs), float(f), float(decay)


def figures(t, sag, walls, stats, counts, ref=None):
    """Return the row of one run (``ref``: the explicit row, for the differences)."""
    n = len(stats)
    zs, f, decay = fit_vibration(t, sag)
    row = {"tip_sag_final": float(sag[-1]), "tip_sag_peak": float(sag.min()),
           "sag_settled": zs, "freq_hz": f, "decay_per_cycle": decay,
           "log_decrement": float(-np.log(decay)) if decay > 0 else float("nan"),
           "tet_updates_per_frame": sum(s.tet_updates for s in stats) / n,
           "substeps_per_frame": sum(s.substeps for s in stats) / n,
           "front_tets_mean": float(np.mean([s.front_tets for s in stats])),
           "ms_per_frame": 1e3 * float(np.sum(walls)) / n,
           "ms_per_frame_median": 1e3 * float(np.median(walls)),
           "guard_events": int(sum(s.guard_events for s in stats)),
           "cg_per_frame": counts["cg_iterations"] / n, "cg_unconverged": counts["cg_unconverged"],
           "cg_breakdowns": counts["cg_breakdowns"]}
    if ref is not None:
        scale = np.abs(ref["_sag"]).max()
        err = np.abs(sag - ref["_sag"]) / scale
        row.update(tip_err_max=float(err.max()), tip_err_mean=float(err.mean()),
                   sag_settled_diff=(zs - ref["sag_settled"]) / abs(ref["sag_settled"]),
                   freq_shift=f / ref["freq_hz"] - 1.0,
                   work_ratio=row["tet_updates_per_frame"] / ref["tet_updates_per_frame"],
                   wall_ratio=row["ms_per_frame"] / ref["ms_per_frame"])
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", metavar="OUT.json")
    ap.add_argument("--bodies", nargs="*", default=list(BODIES), choices=list(BODIES))
    ap.add_argument("--duration", type=float, default=1.0, help="simulated seconds per run")
    ap.add_argument("--steps", type=int, nargs="*", default=[1, 2, 4], help="implicit steps per frame")
    ap.add_argument("--cg-tolerances", type=float, nargs="*", default=[1e-3, 1e-5])
    ap.add_argument("--threads", type=int, default=1)
    args = parse_bench_args(ap, argv)
    numba.set_num_threads(min(args.threads, numba.config.NUMBA_NUM_THREADS))

    out = []
    for name in args.bodies:
        tree, simulation = load(name)
        t = np.arange(1, int(round(args.duration * RATE)) + 1) / RATE
        sag, walls, stats, counts = run(tree, {**simulation, "integrator": {"type": "explicit"}}, args.duration)
        ref = figures(t, sag, walls, stats, counts)
        ref["_sag"] = sag
        row = {k: v for k, v in ref.items() if k != "_sag"}
        row.update(body=name, integrator="explicit")
        print(json.dumps(row), flush=True)
        out.append(row)
        for k in args.steps:
            for tol in args.cg_tolerances:
                integ = {"type": "implicit", "steps_per_frame": k, "cg_tolerance": tol}
                sag_i, walls_i, stats_i, counts_i = run(tree, {**simulation, "integrator": integ}, args.duration)
                row = figures(t, sag_i, walls_i, stats_i, counts_i, ref)
                row.update(body=name, integrator="implicit", steps_per_frame=k, cg_tolerance=tol)
                print(json.dumps(row), flush=True)
                out.append(row)
    write_results(out, args.json, echo=False)
    return 0


if __name__ == "__main__":
    from _common import bench_main

    raise SystemExit(bench_main(main))
