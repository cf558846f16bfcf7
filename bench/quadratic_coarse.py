#!/usr/bin/env python3
"""Would quadratic coarse tets carry bending? A static study before building them (issue 11, item 3).

    python bench/quadratic_coarse.py --json OUT.json [--png DIR] [--only NAME ...] [--cells 8 2 2] [--levels 2]

The cantilevers of ``inhomogeneous.py`` (0.4 x 0.1 x 0.1 m, fixed at x = 0, gravity), settled:
the small-strain static equilibrium ``K u = f`` (scipy's sparse direct solve), the regime of the
bench's 1 s sag, on the same trees. Per coarse level ``l`` of the tree and per element kind:

- ``linear``: the level's tets as the simulator steps them, each with the tree's estimated ``C``
  (what a pinned level gives);
- ``quadratic_leaves``: each level-``l`` tet a 10-node quadratic tet (T10) on its 10 local
  vertices (``tree.tet_fine_vertices``: its corners and edge midpoints, the vertices of its
  children), its stiffness integrated exactly over its leaves with each leaf's own ``C`` (4 Gauss
  points per leaf): the best a T10 can do with the leaves' materials;
- ``quadratic_4gp``: the same T10 with the 4-point rule a run-time kernel would use, ``C`` at each
  point the leaf's that contains it.

(The element code is :mod:`tet_adaptive_ros.analysis.static`, tested against exact quadratic
fields and beam theory in ``test/test_static.py``.)

Masses are lumped (the row sums for linear tets, HRZ for T10: corners rho V / 36, midpoints
4 rho V / 27; the consistent T10 row sums put negative mass on corners), the load is the lumped
masses times gravity, as an explicit run applies it. Errors are against the finest level's
solution at every vertex of the level's discretisation (which the finest level has), over the
box's longest edge: ``err_avg`` (mean norm) and ``err_max``; ``tip_ratio`` is the mean vertical
sag of the tip face over the finest level's. ``dt_ratio`` is the critical explicit step
``2 / sqrt(lambda_max(M^-1 K))`` (scipy's eigsh) over the finest level's. ``work`` is the
force evaluations per simulated second over the finest level's, single rate: a linear tet is
one evaluation a step, a T10 ``points * 10 / 4`` (a quadrature point gathers and scatters 10
vertices where a linear tet has 4: the kernel's gather and scatter are 60 % of its time);
``speedup_est`` is its inverse (none for ``quadratic_leaves``, an accuracy bound). ``finest`` holds
``tip_over_quadratic``: the finest level's tip sag over that of T10 on the finest vertices (the
level above the leaves, leaf rule): how far the reference itself is from a converged answer.
Not a timed benchmark: it prints figures.
"""

from __future__ import annotations

import argparse

import numpy as np

from _common import cached_tree, parse_bench_args, write_results
from inhomogeneous import LENGTH, bodies, scene_dict
from tet_adaptive_ros.analysis.static import critical_step, linear_level, quadratic_level, static_solve
from tet_adaptive_ros.scene import scene_from_dict

#: a T10 quadrature point's cost in linear-tet evaluations: it gathers and scatters 10 vertices
#: where a linear tet has 4 (gather and scatter are 60 % of the kernel's time)
T10_WORK_PER_POINT = 10 / 4
GRAVITY = np.array([0.0, 0.0, -9.81])


def study(tree):
    """Return the figures of every coarse level and element kind of one tree against its finest level."""
    X = tree.rest_positions
    held = X[:, 0] <= 1e-6
    finest = tree.n_levels - 1
    K, mass, nodes = linear_level(tree, finest)
    u_ref = static_solve(K, mass[:, None] * GRAVITY, held)
    dt_ref = critical_step(K, mass, np.repeat((mass > 0) & ~held, 3))
    work_ref = len(nodes) / dt_ref
    tip = np.isclose(X[:, 0], X[:, 0].max()) & (mass > 0)
    out = {"finest": {"level": finest, "tets": len(nodes), "tip_sag_m": float(u_ref[tip, 2].mean()),
                      "dt_s": float(dt_ref)}, "levels": []}
    for level in range(finest):
        kinds = {"linear": linear_level(tree, level) + (None,),
                 "quadratic_leaves": quadratic_level(tree, level, "leaves"),
                 "quadratic_4gp": quadratic_level(tree, level, "gauss4")}
        row = {"level": level}
        for kind, (K, mass, nodes, points) in kinds.items():
            u = static_solve(K, mass[:, None] * GRAVITY, held)
            dt = critical_step(K, mass, np.repeat((mass > 0) & ~held, 3))
            present = np.unique(nodes)
            err = np.linalg.norm(u[present] - u_ref[present], axis=1) / LENGTH
            # the leaves' rule is an accuracy bound: no run-time kernel would evaluate 4 points a leaf
            evaluations = (len(nodes) if kind == "linear" else
                           len(nodes) * points * T10_WORK_PER_POINT if kind == "quadratic_4gp" else None)
            work = None if evaluations is None else evaluations / dt / work_ref
            row[kind] = {"err_avg": float(err.mean()), "err_max": float(err.max()),
                         "tip_ratio": float(u[tip & (mass > 0), 2].mean() / out["finest"]["tip_sag_m"]),
                         "dt_ratio": float(dt / dt_ref), "work": work,
                         "speedup_est": None if work is None else 1.0 / work,
                         "elements": int(len(nodes)), "vertices": int(len(present))}
        out["levels"].append(row)
    out["finest"]["tip_over_quadratic"] = float(1.0 / out["levels"][-1]["quadratic_leaves"]["tip_ratio"])
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", metavar="OUT.json")
    ap.add_argument("--png", metavar="DIR", help="write quadratic_coarse.png (error against estimated speed-up)")
    ap.add_argument("--only", nargs="*", help="run only these bodies")
    ap.add_argument("--cells", type=int, nargs=3, default=[8, 2, 2])
    ap.add_argument("--levels", type=int, default=2)
    args = parse_bench_args(ap, argv)
    results = []
    for name, stiffness in bodies(args.cells, args.levels).items():
        if args.only and name not in args.only:
            continue
        tree = cached_tree(scene_from_dict(scene_dict(name, stiffness, args.cells, args.levels)), f"inhom-{name}")
        res = dict(name=name, **study(tree))
        print(f"{name:12s} finest level's tip sag / T10 on its vertices: {res['finest']['tip_over_quadratic']:.4f}")
        for row in res["levels"]:
            for kind in ("linear", "quadratic_leaves", "quadratic_4gp"):
                f = row[kind]
                speed = "" if f["speedup_est"] is None else f"  est. speed-up {f['speedup_est']:6.2f}"
                print(f"{name:12s} level {row['level']} {kind:17s} err_avg {100 * f['err_avg']:6.3f} % "
                      f"err_max {100 * f['err_max']:6.3f} %  tip {f['tip_ratio']:.4f}  dt x{f['dt_ratio']:.2f}{speed}",
                      flush=True)
        results.append(res)
    write_results(results, args.json)
    if args.png and results:
        plot(args.png, results)
    return 0


def plot(outdir, results):
    """One panel per body: static err_max against the estimated speed-up, per level and element kind."""
    from _common import body_panels

    marks = {"linear": "s", "quadratic_4gp": "^"}

    def draw(ax, r):
        for row in r["levels"]:
            for kind, marker in marks.items():
                f = row[kind]
                ax.plot(f["speedup_est"], 100 * f["err_max"], marker, ms=8, label=f"level {row['level']} {kind}")

    body_panels(outdir, "quadratic_coarse.png", results, draw, "estimated speed-up vs finest (static)")


if __name__ == "__main__":
    from _common import bench_main

    raise SystemExit(bench_main(main))
