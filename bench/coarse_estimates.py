#!/usr/bin/env python3
"""Which coarse ``C`` carries a layered or inclusion body: estimates against the finest level (issue 11).

    python bench/coarse_estimates.py --json OUT.json [--only NAME ...]

The cubes of ``test/test_inhomogeneous.py`` (0.1 m, 2 cells of 6 tets per edge at level 0, 2
levels: leaves 12.5 mm; bottom fixed, 0.5 N down on the top face, settled 0.5 s): layers across
and along the load, one and two leaves thick, contrasts 10 and 100, a stiff and a soft
inclusion. For each, the settled mean displacement of the top face with levels 0 and 1 pinned,
over the finest level's, for three coarse ``C`` on the same tree:

- ``estimate``: the tree's own (METHOD.md 2, each parent from its 8 children, midpoints relaxed
  under the mean-strain condition);
- ``oversampled``: a fit of the coarse tet's response to the leaves' under 6 unit strains, solved
  at the finest level over the tet and every tet of its level sharing a vertex with it, held
  affine on that patch's boundary (the body's surface included: left free, the patch of a tet
  of this small cube is often the whole body, a floating solve), ``C = <sigma> <eps>^-1`` over
  the tet's own leaves (exact for one material);
- ``laminate`` (layered bodies only): the exact effective ``C`` of the infinite laminate of the
  two materials (the Backus average: in-plane strains and out-of-plane tractions continuous),
  every coarse tet given it: what a perfect periodic homogenisation would produce.

Prints and writes a list of ``{"name", "finest_m", "level_0": {...}, "level_1": {...}}``, each
level's ratios by estimate (1 = the finest level's response).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from _common import build_model, parse_bench_args, write_results
from tet_adaptive_ros.estimate import leaf_ancestors
from tet_adaptive_ros.material import isotropic_C
from tet_adaptive_ros.mesh import boundary_faces

# the cubes, their load and settling are the tests' own: the figures here are about the bodies they check
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "test"))
from test_inhomogeneous import CASES, LEVELS, SOFT, cube_tree, settled_top  # noqa: E402

VOIGT = [(0, 0), (1, 1), (2, 2), (1, 2), (0, 2), (0, 1)]
# the layered cases: (layer normal axis, contrast), for their exact laminate C
LAMINATES = {"layers across, 1 leaf, x100": (2, 100.0), "layers across, 2 leaves, x100": (2, 100.0),
             "layers across, 1 leaf, x10": (2, 10.0), "layers along, 1 leaf, x100": (0, 100.0),
             "layers along, 2 leaves, x10": (0, 10.0), "layers along, 2 leaves, x100": (0, 100.0)}
assert set(LAMINATES) <= set(CASES), "a layered case the tests do not have"


def laminate_C(C_phases, fractions, axis):
    """Effective C (6, 6) [Pa] of a laminate of phases C_phases (k, 6, 6) with normal ``axis`` (Backus).

    In-plane strains and the tractions on the layer planes are continuous across the layers;
    ``fractions`` (k,) are the phases' volume fractions.
    """
    out = {0: [0, 4, 5], 1: [1, 3, 5], 2: [2, 3, 4]}[axis]   # the normal and the two shears with it
    inp = [i for i in range(6) if i not in out]
    avg = lambda f: sum(w * f(C) for C, w in zip(C_phases, fractions))  # noqa: E731
    inv = np.linalg.inv
    Soo = avg(lambda C: inv(C[np.ix_(out, out)]))
    SooCoi = avg(lambda C: inv(C[np.ix_(out, out)]) @ C[np.ix_(out, inp)])
    A = inv(Soo)                                   # sigma_out = A (eps_out + SooCoi eps_in)
    Cii = avg(lambda C: C[np.ix_(inp, inp)] - C[np.ix_(inp, out)] @ inv(C[np.ix_(out, out)]) @ C[np.ix_(out, inp)])
    CioSoo = avg(lambda C: C[np.ix_(inp, out)] @ inv(C[np.ix_(out, out)]))
    Ce = np.zeros((6, 6))
    Ce[np.ix_(out, out)] = A
    Ce[np.ix_(out, inp)] = A @ SooCoi
    Ce[np.ix_(inp, out)] = CioSoo @ A
    Ce[np.ix_(inp, inp)] = Cii + CioSoo @ A @ SooCoi
    return 0.5 * (Ce + Ce.T)


def _leaf_B(X, tets):
    """Strain-displacement matrices (n, 6, 12) (Voigt, engineering shear) and volumes (n,) [m^3] of linear tets."""
    P = X[tets]
    Dm = np.transpose(P[:, 1:] - P[:, :1], (0, 2, 1))
    Dinv = np.linalg.inv(Dm)
    g = np.concatenate([-Dinv.sum(axis=1, keepdims=True), Dinv], axis=1)  # (n, 4, 3) shape-function gradients
    B = np.zeros((len(tets), 6, 12))
    for a in range(4):
        for row, (i, j) in enumerate(VOIGT):
            B[:, row, 3 * a + i] += g[:, a, j]
            if i != j:
                B[:, row, 3 * a + j] += g[:, a, i]
    return B, np.abs(np.linalg.det(Dm)) / 6.0


def oversampled_C(tree):
    """Return C (T, 6, 6) [Pa] with every coarse tet's C fitted from a finest-level patch solve (see the docstring)."""
    offs = tree.level_offsets
    L = len(offs) - 1
    X = tree.rest_positions
    first_leaf = int(offs[L - 1])
    leaves = np.asarray(tree.tets[first_leaf:], dtype=np.int64)
    C_leaf = tree.C[first_leaf:]
    B, vol = _leaf_B(X, leaves)
    dof = (3 * leaves[:, :, None] + np.arange(3)).reshape(len(leaves), 12)
    Ke = vol[:, None, None] * np.einsum("nji,njk,nkl->nil", B, C_leaf, B)
    K = sp.csr_matrix((Ke.reshape(-1), (np.repeat(dof, 12, axis=1).reshape(-1), np.tile(dof, (1, 12)).reshape(-1))),
                      shape=(3 * len(X), 3 * len(X)))
    degree = np.bincount(leaves.reshape(-1), minlength=len(X))
    on_surface = np.zeros(len(X), dtype=bool)
    on_surface[boundary_faces(leaves).reshape(-1)] = True
    anc = leaf_ancestors(offs, tree.tet_parent)
    C = tree.C.copy()
    for lev in range(L - 2, -1, -1):
        lo, hi = int(offs[lev]), int(offs[lev + 1])
        level_tets = np.asarray(tree.tets[lo:hi], dtype=np.int64)
        owner = anc[lev] - lo                                   # (nL,) the level-lev tet of each leaf
        by_owner = np.argsort(owner, kind="stable")
        starts = np.searchsorted(owner[by_owner], np.arange(hi - lo + 1))
        touches = np.zeros((hi - lo, len(X)), dtype=bool)
        touches[np.repeat(np.arange(hi - lo), 4), level_tets.reshape(-1)] = True
        for p in range(hi - lo):
            patch = np.flatnonzero(touches[:, level_tets[p]].any(axis=1))
            mine = by_owner[starts[p]:starts[p + 1]]
            patch_leaves = np.concatenate([by_owner[starts[q]:starts[q + 1]] for q in patch])
            inside = np.bincount(leaves[patch_leaves].reshape(-1), minlength=len(X))
            verts = np.flatnonzero(inside)
            held = (inside[verts] < degree[verts]) | on_surface[verts]
            free_d = (3 * verts[~held][:, None] + np.arange(3)).reshape(-1)
            held_d = (3 * verts[held][:, None] + np.arange(3)).reshape(-1)
            U = np.zeros((3 * len(X), 6))
            centre = X[verts].mean(axis=0)
            for m, (i, j) in enumerate(VOIGT):
                H = np.zeros((3, 3))
                H[i, j] = H[j, i] = 1.0 if i == j else 0.5        # engineering shear 1
                U[held_d, m] = ((X[verts[held]] - centre) @ H.T).reshape(-1)
            if len(free_d):
                rows = K[free_d]
                U[free_d] = spla.splu(rows[:, free_d].tocsc()).solve(-(rows[:, held_d] @ U[held_d]))
            eps = np.einsum("kij,kjm->kim", B[mine], U[dof[mine]])   # (k, 6, 6): strain of each load
            sig = np.einsum("kij,kjm->kim", C_leaf[mine], eps)
            w = vol[mine][:, None, None]
            fit = (w * sig).sum(axis=0) @ np.linalg.inv((w * eps).sum(axis=0))
            C[lo + p] = 0.5 * (fit + fit.T)
    return C


def run_case(name):
    """Return the figures of one case."""
    tree = cube_tree(CASES[name][0])
    t0 = time.perf_counter()
    variants = {"estimate": tree.C, "oversampled": oversampled_C(tree)}
    fit_seconds = time.perf_counter() - t0
    if name in LAMINATES:
        axis, contrast = LAMINATES[name]
        C = tree.C.copy()
        C[:int(tree.level_offsets[-2])] = laminate_C(isotropic_C(np.array([SOFT, contrast * SOFT]), 0.3),
                                                     [0.5, 0.5], axis)
        variants["laminate"] = C
    finest = settled_top(build_model(tree), mode="finest")[0]
    out = {"name": name, "finest_m": finest, "oversampled_fit_seconds": fit_seconds}
    for level in range(LEVELS):
        out[f"level_{level}"] = {label: settled_top(build_model(dataclasses.replace(tree, C=C)), mode="level",
                                                    level=level)[0] / finest for label, C in variants.items()}
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", metavar="OUT.json")
    ap.add_argument("--only", nargs="*", help="run only the cases whose name contains one of these")
    args = parse_bench_args(ap, argv)
    names = [n for n in CASES if not args.only or any(o in n for o in args.only)]
    if not names:
        ap.error(f"no case matches {args.only}; cases: {list(CASES)}")
    results = []
    for name in names:
        r = run_case(name)
        print(f"{name:30s} " + "  ".join(f"L{lv} " + " ".join(f"{k} {v:.3f}" for k, v in r[f"level_{lv}"].items())
                                         for lv in range(LEVELS)), file=sys.stderr, flush=True)
        results.append(r)
    write_results(results, args.json)


if __name__ == "__main__":
    from _common import bench_main

    raise SystemExit(bench_main(main))
