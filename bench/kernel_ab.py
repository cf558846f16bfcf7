"""A/B of the explicit kernel: another checkout's ``kernels.advance`` against this one's, call by call, in one process.

    python bench/kernel_ab.py --other OTHER [--json OUT.json] [--threads 2] [--pairs 30]
                              [--fronts big realtime_box]

On a shared VM the speed of separate runs drifts by 1.5x within minutes, so two versions of
the kernel timed one after the other say little about a 10 % change. Here both run in the same
process on the same front and state, alternating: each pair is an old call then a new one
seconds apart, and the figure is the median over the pairs of new / old (with each side's
best and median ns per tet update), and whether both stepped the same bits (``same_bits``, with
the largest position difference).

``--other`` is a ``kernels.py`` file, or a checkout whose ``tet_adaptive_ros/sim/kernels.py``
is meant (a ``git worktree add /tmp/old REV`` makes one). A checkout's package is imported whole
under another name, a lone file as a top-level module ``kernels`` (numba caches it beside its
file).
It may take this checkout's ``advance`` arguments, or those before the displacement state
(``x, v, X`` without ``rest_shape`` and ``state``, before 122a6b9); both are detected.

Fronts: ``big``, the paper box's 98304 leaves pinned (40 substeps, a small random velocity
field); ``big_anisotropic``, the same with every tet its own anisotropic C (``kernel.py``'s
third case); ``realtime_box``, ``realtime_bunny``, ``realtime_armadillo``, the front of that
``bench/realtime.py`` scene at t = 1.83 s of its push (mixed levels, several rate classes,
hanging vertices; the bunny's and armadillo's coarse tets have their own estimated C), one
frame of substeps. Not a
timed test: it prints figures.
"""

import argparse
import importlib
import importlib.util
import os
import subprocess
import sys
import time
from pathlib import Path

import numba
import numpy as np

from _common import parse_bench_args, write_results
from tet_adaptive_ros.sim import Simulator, kernels


def load_other(path):
    """Import the other ``kernels.py`` (a file, or a checkout root).

    Inside a package (a checkout's ``tet_adaptive_ros/sim/``, whose kernels import their
    siblings relatively) the other package is imported whole under the name ``other_tet_adaptive_ros``;
    a lone file as a top-level module ``kernels``.
    """
    path = Path(path).resolve()
    if path.is_dir():
        path = path / "tet_adaptive_ros" / "sim" / "kernels.py"
    if not path.is_file():
        raise SystemExit(f"kernel_ab: no kernels.py at {path}")
    root = path.parent.parent
    if (path.parent / "__init__.py").is_file() and (root / "__init__.py").is_file():
        spec = importlib.util.spec_from_file_location("other_tet_adaptive_ros", root / "__init__.py",
                                                      submodule_search_locations=[str(root)])
        package = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = package
        spec.loader.exec_module(package)
        return importlib.import_module(f"{spec.name}.sim.kernels")
    if "kernels" in sys.modules:
        raise SystemExit("kernel_ab: a module named 'kernels' is already imported")
    sys.path.insert(0, str(path.parent))
    try:
        return importlib.import_module("kernels")
    finally:
        sys.path.pop(0)


def other_rest_shape(other, sim):
    """Return the front's rest data as the other checkout's kernel reads it: its ``model.rest_shape`` of the front tets.

    (10, nF) before the layout's (nF, 10); a lone kernels file is given this checkout's layout.
    """
    package = other.__name__.rpartition(".sim.kernels")[0]
    if not package:
        return sim.layout.rest_shape
    model = importlib.import_module(f"{package}.sim.model")
    ft = sim.layout.front_tets
    return model.rest_shape(sim.model.Dm_inv[ft], sim.model.rest_volume[ft])


def commit_of(folder):
    """Return the short commit of the git checkout holding ``folder`` (None if it is not one)."""
    try:
        res = subprocess.run(["git", "-C", str(folder), "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return res.stdout.strip() or None if res.returncode == 0 else None


def big_front():
    """Return ``(simulator, n_sub, dt, None)``: the paper box's leaves pinned, a small random velocity field."""
    from kernel import box_tree, pinned_box
    return pinned_box(box_tree((16, 4, 4), 2))[0], 40, 1e-5, None


def big_anisotropic_front():
    """Return the big front with every tet its own anisotropic C (kernel.py's third case), its C table last."""
    from kernel import anisotropic_table
    sim, n_sub, dt, _ = big_front()
    return sim, n_sub, dt, anisotropic_table(sim, np.random.default_rng(0))


def realtime_front(scene="box", frames=110):
    """Return ``(simulator, n_sub, dt, None)`` at frame ``frames`` of a ``bench/realtime.py`` scene and its push."""
    import realtime as rt
    from tet_adaptive_ros.sim import sim_config_from_dict
    tree, simulation, spec = rt.load(scene)
    sim = Simulator(tree, sim_config_from_dict(simulation))
    handle = rt.add_probe(sim, spec)
    sim.warm_up()
    for k in range(frames):
        sim.set_handle_force(handle, force=rt.push_force(spec, k / rt.RATE))
        sim.step(1.0 / rt.RATE)
    n_sub = sim.fine_substeps(1.0 / rt.RATE)
    return sim, n_sub, 1.0 / rt.RATE / n_sub, None


def compare(other, sim, n_sub, dt, threads, pairs, C_table=None):
    """Time ``pairs`` alternating calls of the other and this ``advance`` from the same state; return figures.

    ``C_table`` (nF, 6, 6) [Pa], if given, replaces the materials: one row per front tet.
    """
    lay = sim.layout
    args = sim.explicit_kernel_arguments(n_sub, dt, threads)  # copies: each run starts from x0, v0
    args["strain_limit"] = 10.0
    tet_mat = lay.tet_mat
    if C_table is not None:
        tet_mat = np.arange(len(lay.front_tets), dtype=np.int32)
        args.update(zip(("Cp", "Ciso", "iso"), kernels.pack_materials(C_table)), C=C_table, tet_mat=tet_mat)
    x0, v0 = args["x"].copy(), args["v"].copy()
    tail = list(args.values())[list(args).index("C"):]
    other_rest = other_rest_shape(other, sim)
    other_state = other.make_state(lay.rest, x0, v0) if hasattr(other, "make_state") else None

    def run(mod, st):
        x, v = x0.copy(), v0.copy()
        t0 = time.perf_counter()
        if st is None:  # the arguments before the displacement state
            mod.advance(n_sub, dt, lay.rate_offsets, lay.vert_offsets, lay.vert_rate, lay.local_tets, tet_mat,
                        x, v, lay.rest, *tail)
        else:  # packing the state once a frame is part of the cost, as in Simulator._advance
            mod.pack_state(lay.rest, x, v, st)
            mod.advance(n_sub, dt, lay.rate_offsets, lay.vert_offsets, lay.vert_rate, lay.local_tets,
                        other_rest if mod is other else lay.rest_shape, tet_mat, st, x, v, lay.rest, *tail)
        return time.perf_counter() - t0, x, v

    R = len(lay.rate_offsets) - 2
    updates = sum((n_sub >> r) * int(lay.rate_offsets[r + 1] - lay.rate_offsets[r]) for r in range(R + 1))
    _, x_other, v_other = run(other, other_state)  # compiles or loads both before timing
    _, x_this, v_this = run(kernels, args["state"])
    t_other, t_this = np.empty(pairs), np.empty(pairs)
    for k in range(pairs):
        t_other[k] = run(other, other_state)[0]
        t_this[k] = run(kernels, args["state"])[0]
    ns_other, ns_this = t_other / updates * 1e9, t_this / updates * 1e9
    return {"front_tets": int(len(lay.front_tets)), "rate_classes": np.diff(lay.rate_offsets).tolist(),
            "hanging": int(len(lay.hang)), "substeps": int(n_sub), "tet_updates": int(updates),
            "other_ns_per_tet_update": {"best": float(ns_other.min()), "median": float(np.median(ns_other))},
            "this_ns_per_tet_update": {"best": float(ns_this.min()), "median": float(np.median(ns_this))},
            "this_over_other_median": float(np.median(t_this / t_other)),
            # a pure speed change steps the same bits; a changed rounding shows here
            "same_bits": bool(np.array_equal(x_this, x_other) and np.array_equal(v_this, v_other)),
            "max_position_difference_m": float(np.abs(x_this - x_other).max())}


FRONTS = {"big": big_front, "big_anisotropic": big_anisotropic_front, "realtime_box": realtime_front,
          "realtime_bunny": lambda: realtime_front("bunny"), "realtime_armadillo": lambda: realtime_front("armadillo")}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--other", required=True, help="the other kernels.py, or a checkout holding one")
    ap.add_argument("--json", help="write the figures to this file")
    ap.add_argument("--threads", type=int, default=2, help="numba threads of both kernels")
    ap.add_argument("--pairs", type=int, default=30)
    ap.add_argument("--fronts", nargs="+", choices=sorted(FRONTS), default=["big", "realtime_box"])
    args = parse_bench_args(ap, argv)
    if args.pairs < 1 or not 1 <= args.threads <= numba.config.NUMBA_NUM_THREADS:
        ap.error(f"--pairs must be >= 1 and --threads in [1, {numba.config.NUMBA_NUM_THREADS}]")
    other = load_other(args.other)
    out = {"other": os.path.abspath(other.__file__), "other_commit": commit_of(Path(other.__file__).parent),
           "this_commit": commit_of(Path(__file__).parent), "threads": args.threads, "pairs": args.pairs}
    for name in args.fronts:
        sim, n_sub, dt, C_table = FRONTS[name]()
        numba.set_num_threads(args.threads)
        out[name] = compare(other, sim, n_sub, dt, args.threads, args.pairs, C_table)
        print(f"{name}: this / other {out[name]['this_over_other_median']:.3f}", file=sys.stderr, flush=True)
    write_results(out, args.json)


if __name__ == "__main__":
    from _common import bench_main

    raise SystemExit(bench_main(main))
