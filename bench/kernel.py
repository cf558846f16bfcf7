"""Kernel benchmark: ns per front tet per substep of the force + integration kernel.

    python bench/kernel.py --json OUT.json [--cells 16 4 4] [--levels 2] [--substeps 40] [--repeats 15]
                           [--threads N] [--no-mid] [--parts]

Builds the paper's box (0.4 x 0.1 x 0.1 m, 16x4x4 cells x 6 tets, 2 levels = 98304 leaves),
pins the front to the finest level and times ``kernels.advance`` (strain, S = C eps with
the per-tet 6x6 C, Kelvin-Voigt damping, per-chunk scatter, reduction, hanging elimination,
integration) after a warm-up, at the current numba thread count; best of ``--repeats``.

Three figures: ``ns_per_tet_substep`` for the homogeneous box (its leaves share one material
row); ``ns_per_tet_substep_distinct_C`` with every front tet given its own isotropic C row
(scaled, what an inhomogeneous body's leaves stream: the kernel reads Lame's two numbers per
tet); ``ns_per_tet_substep_distinct_anisotropic_C`` with every tet its own anisotropic row
(what estimated coarse tets of an inhomogeneous body stream: 21 float32 per tet). The tree is
cached under ``bench/.cache/`` (estimating 100k leaves takes ~30 s); delete the file to rebuild it.
``mid_fronts_ns_per_tet_substep``: the homogeneous figure of pinned one-level boxes of 1536 to
12288 leaves (the same work per timed run), and ``mid_front_ratio_max`` the worst of them over
the big front's (issue 10's goal: within 1.5x). ``us_per_call``: the fixed cost of one call
on the big front, timed with no substep (argument unboxing, packing the vertex state and writing
it back): what a short slice of a frame pays on top of its substeps. ``--parts`` adds
``parts_ns_per_tet_1thread``: the gather, the compute loop, the scatter and the vertex pass, each
timed alone on one thread (their sum is below the kernel's one-thread figure: run alone, each
part has the caches to itself).
"""

import argparse
import time

import numba  # noqa: E402
import numpy as np  # noqa: E402

from _common import cached_tree, parse_bench_args, write_results  # noqa: E402
from tet_adaptive_ros.scene import BoxBody, default_box_scene  # noqa: E402
from tet_adaptive_ros.sim import Simulator, kernels  # noqa: E402

WALL = [{"shape": "box", "min": [-1, -1, -1], "max": [1e-6, 1, 1]}]


def box_tree(cells, levels):
    """Return the paper's box tree (cached under bench/.cache/ by _common.cached_tree)."""
    scene = default_box_scene().with_overrides(body=BoxBody(cells=tuple(cells)), levels=levels)
    return cached_tree(scene, "paper_box")


def pinned_box(tree):
    """Return ``(simulator, rng)``: ``tree``'s finest level pinned, the wall fixed, a small random velocity field.

    The velocities (1 mm/s, from ``np.random.default_rng(0)``, which is returned for further
    draws) make the damping term work on non-zero data.
    """
    sim = Simulator(tree, {"mode": "finest", "fixed": WALL})
    rng = np.random.default_rng(0)
    v = sim.front_velocities  # a view: the state the kernel steps
    v[:] = np.where(sim.layout.free[:, None], 1e-3 * rng.standard_normal(v.shape), 0.0)
    return sim, rng


def anisotropic_table(sim, rng, scale=None):
    """Return a C table (nF, 6, 6) [Pa]: each front tet its own anisotropic row, row i for front tet i.

    The tet's C times ``scale`` (nF,) (default: 1 + 1e-3 uniform draws), plus a small symmetric
    perturbation, as estimated coarse tets of an inhomogeneous body have: the general 21-entry path.
    """
    lay, m = sim.layout, sim.model
    n = len(lay.front_tets)
    scale = 1.0 + 1e-3 * rng.random(n) if scale is None else scale
    C = m.C_table[lay.tet_mat] * scale[:, None, None]
    P = 1e-3 * rng.standard_normal((n, 6, 6))
    return np.ascontiguousarray(C + C[:, :1, :1] * (P + np.swapaxes(P, 1, 2)) * 0.5)


def time_advance(sim, C_table, tet_mat, substeps, repeats):
    """Best wall time [s] of ``repeats`` calls of ``advance`` for ``substeps`` substeps.

    Steps copies of the simulator's state (its own stays as it was), with materials ``C_table``
    indexed by ``tet_mat``, the ground off and a strain limit that never trips.
    """
    args = sim.explicit_kernel_arguments(substeps, 1e-5, numba.get_num_threads())
    args.update(zip(("Cp", "Ciso", "iso"), kernels.pack_materials(C_table)), C=C_table, tet_mat=tet_mat,
                ground_z=0.0, friction=0.0, use_ground=False, strain_limit=10.0)
    X = sim.layout.rest

    def run(n):
        kernels.pack_state(X, args["x"], args["v"], args["state"])  # as Simulator._advance does once a frame
        args["n_sub"] = n
        return kernels.advance(*args.values())

    run(5)
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        done, _ = run(substeps)
        best = min(best, time.perf_counter() - t0)
        assert done == substeps
    return best


def kernel_parts(sim, repeats):
    """Return ns per tet of the force pass's parts on one thread, each timed alone.

    ``gather`` (vertex differences into a block's scratch), ``compute`` (the vectorised float32
    loop of one block, its scratch in L1), ``scatter`` (the forces into a chunk buffer), and
    ``vertex_pass`` (reduce and integrate every vertex; per tet of the front): where a
    tet-substep's time goes, for whoever makes the kernel faster next.
    """
    from numba import njit
    K, B = kernels, kernels.BLOCK

    @njit(cache=False)
    def gather(G, local_tets, tet_mat, state, rest_shape, n):
        for start in range(0, n - B + 1, B):
            K._gather(G, start, B, local_tets, tet_mat, tet_mat[start], state, rest_shape, True)

    @njit(cache=False)
    def compute(G, n, C, beta):
        for _ in range(0, n - B + 1, B):
            K._block_uniform(G, B, C, 0, beta, True, 1.0)

    @njit(cache=False)
    def scatter(G, local_tets, buf, n):
        for start in range(0, n - B + 1, B):
            for j in range(B):  # as _chunk_forces scatters
                i = start + j
                i0 = np.uint32(local_tets[i, 0]); i1 = np.uint32(local_tets[i, 1])
                i2 = np.uint32(local_tets[i, 2]); i3 = np.uint32(local_tets[i, 3])
                for d in range(3):
                    g1 = np.float64(G[(K._F + 3 + d) * B + j])
                    g2 = np.float64(G[(K._F + 6 + d) * B + j])
                    g3 = np.float64(G[(K._F + 9 + d) * B + j])
                    buf[i0, d] -= g1 + g2 + g3
                    buf[i1, d] += g1
                    buf[i2, d] += g2
                    buf[i3, d] += g3

    lay = sim.layout
    n, nv = len(lay.front_tets), len(lay.active)
    state = K.make_state(lay.rest, sim.front_positions, sim.front_velocities)
    ka = sim.explicit_kernel_arguments(0, 0.0)
    vlo, vhi = ka["vlo"], ka["vhi"]
    G = np.zeros(K._ROWS * B, dtype=np.float32)
    K._gather(G, 0, B, lay.local_tets, lay.tet_mat, lay.tet_mat[0], state, lay.rest_shape, True)
    buf, fbuf, f = np.zeros((nv, 3)), np.zeros((K.N_CHUNKS, nv, 3)), np.zeros((nv, 3))
    depth = len(lay.rate_offsets) - 2
    runs = {"gather": lambda: gather(G.copy(), lay.local_tets, lay.tet_mat, state, lay.rest_shape, n),
            "compute": lambda: compute(G, n, sim.model.C_table, sim.config.kelvin_voigt),
            "scatter": lambda: scatter(G, lay.local_tets, buf, n),
            "vertex_pass": lambda: K._step_vertices(0, nv, 1e-7, fbuf, f, vlo[depth],
                                                    vhi[depth], f, lay.vert_rate, state.copy(),
                                                    lay.inv_mass, lay.free, sim.config.gravity, 0.0, 0.0, 0.0,
                                                    False, True, True)}
    out = {}
    for name, run in runs.items():
        run()
        best = np.inf
        for _ in range(repeats):
            t0 = time.perf_counter()
            run()
            best = min(best, time.perf_counter() - t0)
        out[name] = best / n * 1e9
    return out


MID_CELLS = [(8, 2, 2), (8, 4, 2), (8, 4, 4), (16, 4, 4)]  # one level: 1536, 3072, 6144, 12288 leaves


def mid_fronts(substeps, repeats):
    """Return ns per tet-substep of pinned one-level boxes of 1.5k-12k leaves (homogeneous)."""
    from tet_adaptive_ros.build import build_tree
    out = {}
    for cells in MID_CELLS:
        scene = default_box_scene().with_overrides(body=BoxBody(cells=cells), levels=1)
        sim, _ = pinned_box(build_tree(scene, progress=False)[0])
        n = len(sim.layout.front_tets)
        # the same work per run as the big front, so that timer and call overheads weigh the same
        k = max(substeps, substeps * 98304 // n)
        t = time_advance(sim, sim.model.C_table, sim.layout.tet_mat, k, repeats)
        out[str(n)] = t / (k * n) * 1e9
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", help="write the figures to this file")
    ap.add_argument("--cells", type=int, nargs=3, default=(16, 4, 4))
    ap.add_argument("--levels", type=int, default=2)
    ap.add_argument("--substeps", type=int, default=40)
    ap.add_argument("--repeats", type=int, default=15, help="best of this many (short runs: a shared machine's "
                    "quiet moments are short)")
    ap.add_argument("--threads", type=int, help="numba threads (default: numba's)")
    ap.add_argument("--no-mid", action="store_true", help="skip the mid-sized fronts")
    ap.add_argument("--parts", action="store_true", help="also time the force pass's parts alone on one thread "
                    "(compiles four small kernels, ~30 s)")
    args = parse_bench_args(ap)
    if args.threads:
        numba.set_num_threads(args.threads)
    tree = box_tree(tuple(args.cells), args.levels)
    sim, rng = pinned_box(tree)
    lay, m = sim.layout, sim.model
    n_front = len(lay.front_tets)
    t_homog = time_advance(sim, m.C_table, lay.tet_mat, args.substeps, args.repeats)
    # every front tet its own row: C scaled by a distinct factor close to 1 (stays isotropic
    # and SPD), as an inhomogeneous body's leaves have
    scale = 1.0 + 1e-3 * rng.random(n_front)
    C_distinct = np.ascontiguousarray(m.C_table[lay.tet_mat] * scale[:, None, None])
    mat_distinct = np.arange(n_front, dtype=np.int32)
    t_dist = time_advance(sim, C_distinct, mat_distinct, args.substeps, args.repeats)
    C_aniso = anisotropic_table(sim, rng, scale)
    t_aniso = time_advance(sim, C_aniso, mat_distinct, args.substeps, args.repeats)

    t_call = time_advance(sim, m.C_table, lay.tet_mat, 0, 20 * args.repeats)

    per = args.substeps * n_front
    parts = kernel_parts(sim, args.repeats) if args.parts else None
    mid = {} if args.no_mid else mid_fronts(args.substeps, args.repeats)
    big = t_homog / per * 1e9
    out = {"ns_per_tet_substep": t_homog / per * 1e9,
           "ns_per_tet_substep_distinct_C": t_dist / per * 1e9,
           "ns_per_tet_substep_distinct_anisotropic_C": t_aniso / per * 1e9,
           "us_per_call": t_call * 1e6,
           "front_tets": n_front, "vertices": int(len(lay.active)), "materials": int(len(m.C_table)),
           "threads": numba.get_num_threads(), "substeps": args.substeps, "repeats": args.repeats,
           "mid_fronts_ns_per_tet_substep": mid,
           "mid_front_ratio_max": max(mid.values()) / big if mid else None,
           "parts_ns_per_tet_1thread": parts}
    write_results(out, args.json)


if __name__ == "__main__":
    from _common import bench_main

    raise SystemExit(bench_main(main))
