#!/usr/bin/env python3
"""Benchmark of the offline build: the paper's box at about 100k leaves.

    python bench/build.py --json OUT.json

16 x 4 x 4 cubes x 6 tets = 1536 base tets, 2 levels -> 98304 leaves (the paper's cantilever).
Writes ``{"leaves", "seconds", "bytes_per_leaf"}`` (plus details) and prints them.
Goals (2-core machine): under 60 s, under 1 KB per leaf in the tree file.
The numba kernels are compiled (or loaded from cache) by a tiny warm-up build first, so
``seconds`` is the build itself; ``warmup_seconds`` says what the first run paid.
"""

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _common import parse_bench_args, write_results  # noqa: E402
from tet_adaptive_ros.build import build_and_save  # noqa: E402
from tet_adaptive_ros.scene import BoxBody, default_box_scene  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", metavar="OUT.json", help="write the figures here")
    ap.add_argument("--cells", nargs=3, type=int, default=[16, 4, 4])
    ap.add_argument("--levels", type=int, default=2)
    ap.add_argument("--gradient", action="store_true",
                    help="inhomogeneous variant: E from 1e6 to 1e4 Pa (log) along x")
    args = parse_bench_args(ap, argv)

    base = default_box_scene()
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        build_and_save(base.with_overrides(body=BoxBody(cells=(2, 1, 1)), levels=1),
                       Path(tmp) / "warmup.npz", progress=False)
        warmup = time.perf_counter() - t0
        cfg = base.with_overrides(body=BoxBody(cells=tuple(args.cells)), levels=args.levels)
        if args.gradient:
            cfg = cfg.with_overrides(stiffness={"kind": "gradient", "axis": "x", "youngs_start": 1e6,
                                                "youngs_end": 1e4, "interpolation": "log",
                                                "poisson": 0.3, "density": 1000.0})
        out = Path(tmp) / "box.tree.npz"
        t0 = time.perf_counter()
        _tree, s = build_and_save(cfg, out, progress=False)
        seconds = time.perf_counter() - t0
    result = {
        "leaves": s["leaves"],
        "seconds": round(seconds, 3),
        "bytes_per_leaf": round(s["bytes_per_leaf"], 1),
        "file_bytes": s["file_bytes"],
        "tets_per_level": s["tets_per_level"],
        "estimation_seconds": round(s["estimation_seconds"], 3),
        "warmup_seconds": round(warmup, 3),
        "stiffness": cfg.stiffness["kind"],
    }
    for k, v in result.items():
        print(f"{k:>20}: {v}")
    write_results(result, args.json, echo=False)
    return 0


if __name__ == "__main__":
    from _common import bench_main

    raise SystemExit(bench_main(main))
