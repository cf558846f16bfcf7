"""Kernel benchmark: ns per front tet per substep of the force + integration kernel.

    python bench/kernel.py --json OUT.json [--cells 16 4 4] [--levels 2] [--substeps 200]

Builds the paper's box (0.4 x 0.1 x 0.1 m, 16x4x4 cells x 6 tets, 2 levels = 98304 leaves),
pins the front to the finest level and times ``kernels.advance`` (strain, S = C eps with
the per-tet 6x6 C, Kelvin-Voigt damping, per-chunk scatter, reduction, hanging elimination,
integration) after a warm-up, at the current numba thread count; best of ``--repeats``.

Three figures: ``ns_per_tet_substep`` for the homogeneous box (its leaves share one material
row); ``ns_per_tet_substep_distinct_C`` with every front tet given its own isotropic C row
(scaled, what an inhomogeneous body's leaves stream: the kernel reads Lame's two numbers per
tet); ``ns_per_tet_substep_distinct_anisotropic_C`` with every tet its own anisotropic row
(what estimated coarse tets of an inhomogeneous body stream: 21 numbers per tet). The tree is
cached under ``bench/.cache/`` (estimating 100k leaves takes ~30 s); delete the file to rebuild it.
"""

import argparse
import json
import time

import numba  # noqa: E402
import numpy as np  # noqa: E402

from _common import cached_tree  # noqa: E402
from tet_adaptive_ros.scene import BoxBody, default_box_scene  # noqa: E402
from tet_adaptive_ros.sim import Simulator, kernels  # noqa: E402

WALL = [{"shape": "box", "min": [-1, -1, -1], "max": [1e-6, 1, 1]}]


def box_tree(cells, levels):
    """Return the paper's box tree (cached under bench/.cache/ by _common.cached_tree)."""
    scene = default_box_scene().with_overrides(body=BoxBody(cells=tuple(cells)), levels=levels)
    return cached_tree(scene, "paper_box")


def time_advance(sim, C_table, tet_mat, substeps, repeats):
    """Best wall time [s] of ``repeats`` calls of ``advance`` for ``substeps`` substeps."""
    lay, cfg = sim.layout, sim.config
    f_ext = np.zeros_like(sim._x)
    packed = kernels.pack_materials(C_table)

    def run(n):
        # same arguments as Simulator.step (ground off, a strain limit that never trips)
        return kernels.advance(n, 1e-5, lay.rate_offsets, lay.vert_offsets, lay.vert_rate, lay.local_tets, tet_mat,
                               sim._x, sim._v, lay.rest, C_table,
                               *packed,
                               cfg.kelvin_voigt, sim._fbuf, sim._f, f_ext, lay.inv_mass, lay.free,
                               lay.hang, lay.hang_a, lay.hang_b, cfg.gravity, cfg.mass_damping,
                               0.0, 0.0, False, sim._strain, 10.0, numba.get_num_threads())

    run(5)
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        done, _ = run(substeps)
        best = min(best, time.perf_counter() - t0)
        assert done == substeps
    return best


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", help="write the figures to this file")
    ap.add_argument("--cells", type=int, nargs=3, default=(16, 4, 4))
    ap.add_argument("--levels", type=int, default=2)
    ap.add_argument("--substeps", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    tree = box_tree(tuple(args.cells), args.levels)
    sim = Simulator(tree, {"mode": "finest", "fixed": WALL})
    lay, m = sim.layout, sim.model
    n_front = len(lay.front_tets)
    # a small random velocity field so that the damping term works on non-zero data
    rng = np.random.default_rng(0)
    sim._v[:] = np.where(lay.free[:, None], 1e-3 * rng.standard_normal(sim._v.shape), 0.0)
    v0, x0 = sim._v.copy(), sim._x.copy()

    t_homog = time_advance(sim, m.C_table, lay.tet_mat, args.substeps, args.repeats)
    sim._x[:], sim._v[:] = x0, v0
    # every front tet its own row: C scaled by a distinct factor close to 1 (stays isotropic
    # and SPD), as an inhomogeneous body's leaves have
    scale = 1.0 + 1e-3 * rng.random(n_front)
    C_distinct = np.ascontiguousarray(m.C_table[lay.tet_mat] * scale[:, None, None])
    mat_distinct = np.arange(n_front, dtype=np.int32)
    t_dist = time_advance(sim, C_distinct, mat_distinct, args.substeps, args.repeats)
    sim._x[:], sim._v[:] = x0, v0
    # every tet its own anisotropic row (a small symmetric perturbation), as estimated coarse
    # tets of an inhomogeneous body have: the general 21-entry path
    P = 1e-3 * rng.standard_normal((n_front, 6, 6))
    C_aniso = np.ascontiguousarray(C_distinct + C_distinct[:, :1, :1] * (P + np.swapaxes(P, 1, 2)) * 0.5)
    t_aniso = time_advance(sim, C_aniso, mat_distinct, args.substeps, args.repeats)

    per = args.substeps * n_front
    out = {"ns_per_tet_substep": t_homog / per * 1e9,
           "ns_per_tet_substep_distinct_C": t_dist / per * 1e9,
           "ns_per_tet_substep_distinct_anisotropic_C": t_aniso / per * 1e9,
           "front_tets": n_front, "vertices": int(len(lay.active)), "materials": int(len(m.C_table)),
           "threads": numba.get_num_threads(), "substeps": args.substeps, "repeats": args.repeats}
    print(json.dumps(out, indent=2))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=2)


if __name__ == "__main__":
    main()
