"""Kernel benchmark: ns per front tet per substep of the force + integration kernel.

    python bench/kernel.py --json OUT.json [--cells 16 4 4] [--levels 2] [--substeps 200]

Builds the paper's box (0.4 x 0.1 x 0.1 m, 16x4x4 cells x 6 tets, 2 levels = 98304 leaves),
pins the front to the finest level and times ``kernels.advance`` (strain, sigma = C eps with
the per-tet 6x6 C, Kelvin-Voigt damping, per-chunk scatter, reduction, hanging elimination,
integration) after a warm-up, at the current numba thread count.
"""

import argparse
import json
import time

import numba
import numpy as np

from tet_adaptive_ros.build import build_box_tree_for_bench
from tet_adaptive_ros.sim import Simulator
from tet_adaptive_ros.sim import kernels


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", help="write the figures to this file")
    ap.add_argument("--cells", type=int, nargs=3, default=(16, 4, 4))
    ap.add_argument("--levels", type=int, default=2)
    ap.add_argument("--substeps", type=int, default=200)
    args = ap.parse_args()
    tree = build_box_tree_for_bench(cells=tuple(args.cells), levels=args.levels)
    sim = Simulator(tree, {"mode": "finest", "fixed": [{"shape": "box", "min": [-1, -1, -1], "max": [1e-6, 1, 1]}]})
    lay, cfg, m = sim.layout, sim.config, sim.model
    f_ext = np.zeros_like(sim._x)

    def run(n):
        return kernels.advance(n, 1e-5, lay.local_tets, lay.front_tets, sim._x, sim._v, m.Dm_inv,
                               m.rest_volume, m.C, cfg.kelvin_voigt, sim._fbuf, sim._f, f_ext,
                               lay.inv_mass, lay.free, lay.hang, lay.hang_a, lay.hang_b, cfg.gravity,
                               cfg.mass_damping, 0.0, 0.0, False, sim._strain, 10.0)

    run(5)
    best = np.inf
    for _ in range(3):
        t0 = time.perf_counter()
        run(args.substeps)
        best = min(best, time.perf_counter() - t0)
    n_front = len(lay.front_tets)
    ns = best / (args.substeps * n_front) * 1e9
    out = {"ns_per_tet_substep": ns, "front_tets": n_front, "vertices": int(len(lay.active)),
           "threads": numba.get_num_threads(), "substeps": args.substeps}
    print(json.dumps(out, indent=2))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=2)


if __name__ == "__main__":
    main()
