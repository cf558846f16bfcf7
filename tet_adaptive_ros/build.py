"""The offline pipeline: scene config -> :class:`~tet_adaptive_ros.tree.TetTree`.

Steps (METHOD.md §1-2):

1. base tets from the body (built-in box; surface mesh voxelised, the surface kept as the
   render mesh; tet mesh file, its boundary as the render mesh), transformed to the ROS frame
   (scale, up axis -> z, optional fit to size and placement on the ground);
2. ``levels`` rounds of 8-subdivision (``tree.subdivide``);
3. leaf ``C`` from the stiffness function sampled at 5 points per leaf (the centroid and the 4
   points of Keast's degree-2 rule), the isotropic matrices averaged (which is the isotropic
   matrix of the averaged Lame parameters); leaf Young's modulus = the mean of the samples;
4. bottom-up estimation, level ``n-1`` from ``n``, then ``n-2`` from ``n-1`` ... (``estimate``);
   coarse density and Young's modulus are the volume averages of the children;
5. the render mesh embedded at every level (``embedding.embed_hierarchy``).
"""

from __future__ import annotations

import copy
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from .errors import InputError
from .mesh.topology import tet_volumes
from .material import isotropic_C, stiffness_from_dict
from .scene import BoxBody, SceneConfig
from .schema.files import check_output_file, is_stream
from .tree import CHILD_LOCAL, TetTree, quality_report, save_tree, subdivide

#: barycentric sample points per leaf: centroid + Keast's 4-point rule (a, b, b, b)
_KEAST_A = 0.5854101966249685
_KEAST_B = 0.1381966011250105
LEAF_SAMPLE_BARY = np.array([[0.25, 0.25, 0.25, 0.25],
                             [_KEAST_A, _KEAST_B, _KEAST_B, _KEAST_B],
                             [_KEAST_B, _KEAST_A, _KEAST_B, _KEAST_B],
                             [_KEAST_B, _KEAST_B, _KEAST_A, _KEAST_B],
                             [_KEAST_B, _KEAST_B, _KEAST_B, _KEAST_A]])


#: base tets with a smaller dihedral angle [degrees] are refused (or repaired): see check_base_quality.
#: A voxelised surface or the built-in box has 45 degrees; TetGen's quality meshes keep >= 10.
MIN_DIHEDRAL_DEG = 10.0


# ----------------------------------------------------------------------------- base tets

def mesh_path(body):
    """Return a mesh body's file as a Path; InputError (one line) when there is no such file.

    ``build`` and ``schema --check`` both ask here, so a scene is never 'valid' with a mesh that
    build would then refuse.
    """
    path = Path(body.path)
    if not path.exists():
        raise InputError(f"{path}: no such mesh file")
    return path


def base_mesh(body):
    """Build the base tets and render surface of a body, in the ROS frame (z up, metres).

    Returns ``(vertices (N, 3) f64, tets (M, 4) i32, render_vertices (R, 3), render_faces (F, 3))``.
    """
    from .mesh import transform
    from .mesh.topology import surface_from_tets

    if isinstance(body, BoxBody):
        from .mesh.box import box_tets
        verts, tets = box_tets(size=body.size, cells=body.cells, origin=body.origin)
        verts, tets = transform.orient_tets(verts, tets)
        rv, rf, _ = surface_from_tets(verts, tets)
        return verts, tets, rv, rf

    path = mesh_path(body)
    if body.kind == "tetmesh":
        from .mesh.readers import read_tet_mesh
        verts, tets = read_tet_mesh(path)
        verts = _place(transform, transform.to_ros_frame(verts, up=body.up, scale=body.scale), body)
        # the rotation keeps orientation; orient_tets flips an all-negative file and rejects
        # mixed signs (inverted tets)
        try:
            verts, tets = transform.orient_tets(verts, tets)
        except InputError as exc:
            raise InputError(f"{path}: {exc}") from None
        used = np.unique(tets)
        if len(used) != len(verts):  # drop vertices no tet uses (e.g. surface-only nodes)
            remap = np.full(len(verts), -1, dtype=np.int64)
            remap[used] = np.arange(len(used))
            verts, tets = verts[used], remap[tets].astype(np.int32)
        rv, rf, _ = surface_from_tets(verts, tets)
        return verts, tets, rv, rf

    from .mesh.readers import read_surface_mesh
    from .mesh.voxel import voxelize_surface
    sv, sf = read_surface_mesh(path)
    sv = _place(transform, transform.to_ros_frame(sv, up=body.up, scale=body.scale), body)
    try:
        verts, tets = voxelize_surface(sv, sf, cells_along_longest=body.cells_along_longest)
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None
    verts, tets = transform.orient_tets(verts, tets)
    return verts, tets, np.asarray(sv, dtype=np.float64), np.asarray(sf, dtype=np.int32)


def _place(transform, points, body):
    if body.fit_size is not None:
        points = transform.fit_to_size(points, body.fit_size)
    if body.on_ground:
        points = transform.place_on_ground(points)
    return points


def resolve_stiffness(spec, vertices, base_dir=None):
    """Build the stiffness function, filling a gradient's missing start/end from the bounds."""
    spec = copy.deepcopy(spec)
    if spec.get("kind") == "gradient":
        ax = {"x": 0, "y": 1, "z": 2}.get(spec.get("axis", "z"))
        if ax is not None:
            lo, hi = float(np.min(vertices[:, ax])), float(np.max(vertices[:, ax]))
            if spec.get("start") is None:
                spec["start"] = lo
            if spec.get("end") is None:
                spec["end"] = hi
    return stiffness_from_dict(spec, base_dir=base_dir)


# ------------------------------------------------------------------------------- stages

def leaf_material(stiffness, positions, leaf_tets):
    """Leaf ``C`` (n, 6, 6), Young's modulus (n,) and Poisson ratio (n,) from 5 samples per leaf."""
    pts = np.einsum("qk,tkd->tqd", LEAF_SAMPLE_BARY, positions[leaf_tets])  # (n, 5, 3)
    E, nu = stiffness(pts.reshape(-1, 3))
    E = E.reshape(len(leaf_tets), -1)
    nu = nu.reshape(len(leaf_tets), -1)
    C = isotropic_C(E, nu).mean(axis=1)
    return C, E.mean(axis=1), nu.mean(axis=1)


class BuildProgress:
    """One tqdm bar over a build on stderr (off when not a tty, under CI or not wanted).

    Its count is the parents estimated (:meth:`set_total`, then the estimation's calls), its text
    the phase (:meth:`phase`): the steps before and after the estimation (subdividing, sampling
    the leaves, the Voigt-Reuss gap, embedding, quality, saving) take seconds each on a big tree
    and are named too, not left silent.
    """

    def __init__(self, enabled, total=None):
        self.enabled = bool(enabled)
        self.bar = None
        self.last = 0
        if self.enabled and sys.stderr.isatty() and not os.environ.get("CI"):
            try:
                from tqdm import tqdm
                # until the number of parents is known, the phase alone (tqdm's count of an unknown total is noise)
                self.bar = tqdm(total=total, file=sys.stderr, unit="tet", desc="building", leave=False,
                                dynamic_ncols=True, bar_format=None if total is not None else "{desc}")
            except Exception:  # pragma: no cover - tqdm missing or broken terminal
                self.bar = None

    def phase(self, text):
        """Show ``text`` as what the build does now."""
        if self.bar is not None:
            self.bar.set_description(text, refresh=True)

    def set_total(self, total):
        """Set the number of parents the estimation will go through."""
        if self.bar is not None:
            self.bar.total = int(total)
            self.bar.bar_format = None
            self.bar.refresh()

    def start_level(self, level, n):
        """Start estimating the ``n`` parents of ``level``."""
        self.phase(f"estimating C, level {level}")
        self.last = 0

    def __call__(self, n_done, n_total):
        """Take the estimation's progress within a level: ``n_done`` of ``n_total`` parents."""
        if self.bar is not None and n_done > self.last:
            self.bar.update(n_done - self.last)
        self.last = n_done

    def end_level(self, n):
        """Finish a level of ``n`` parents."""
        self(n, n)

    def close(self):
        """Remove the bar."""
        if self.bar is not None:
            self.bar.close()
            self.bar = None


#: what a build says before numba compiles the estimation kernels (a cold cache: about 40 s here)
ESTIMATION_COMPILE_NOTICE = ("compiling the estimation kernels: the first build after an install or upgrade "
                             "takes about a minute more, later builds load them from numba's cache")


def estimation_cache_is_warm():
    """Return True when numba's cache holds the estimation kernels, False when not, None if unknown."""
    from .estimate import _estimate_chunk
    from .sim.kernels import cached_in_index
    return cached_in_index((_estimate_chunk,))


def estimate_all(tree_fields, C, volumes, density, youngs, estimation, progress=True):
    """Fill ``C``, ``valid_range``, density and youngs of every non-leaf tet, finest first.

    ``progress``: a bool, or the :class:`BuildProgress` of the build this is part of (left open).
    Returns ``(valid_range (T, 6, 2), stats dict)``.
    """
    from .estimate import estimate_level

    offs = tree_fields["level_offsets"]
    L = len(offs) - 1
    T = int(offs[-1])
    valid = np.empty((T, 6, 2))
    valid[:, :, 0] = -np.inf
    valid[:, :, 1] = np.inf
    kwargs = {"T1": estimation.T1, "T2": estimation.T2}
    if estimation.alphas is not None:
        kwargs["alphas"] = np.asarray(estimation.alphas, dtype=np.float64)
    n_parents = int(offs[L - 1]) if L > 1 else 0
    own_bar = not isinstance(progress, BuildProgress)
    bar = BuildProgress(progress, n_parents) if own_bar else progress
    if not own_bar:
        bar.set_total(n_parents)
    stats = {"newton_failures": 0, "max_fit_residual": 0.0, "per_level_seconds": []}
    pos = tree_fields["rest_positions"]
    try:
        for lev in range(L - 2, -1, -1):
            lo, hi = int(offs[lev]), int(offs[lev + 1])
            kids = tree_fields["tet_children"][lo:hi]                      # (P, 8)
            fine_rest = pos[tree_fields["tet_fine_vertices"][lo:hi]]       # (P, 10, 3)
            child_local = CHILD_LOCAL[tree_fields["child_diagonal"][lo:hi]].astype(np.int32)
            t0 = time.perf_counter()
            bar.start_level(lev, hi - lo)
            res = estimate_level(fine_rest, child_local, C[kids], progress=bar, **kwargs)
            bar.end_level(hi - lo)
            stats["per_level_seconds"].append({"level": lev, "parents": hi - lo,
                                               "seconds": time.perf_counter() - t0})
            C[lo:hi] = res.C
            valid[lo:hi] = res.valid_range
            stats["newton_failures"] += int(np.sum(res.n_newton_fail))
            if np.size(res.fit_residual):
                stats["max_fit_residual"] = max(stats["max_fit_residual"],
                                                float(np.max(res.fit_residual)))
            w = volumes[kids]                                              # (P, 8)
            for a in (density, youngs):  # volume averages, clipped to their children's span: rounding can
                # put the mean of 8 equal values 1 ulp above them, past a bound the tree file's loader checks
                a[lo:hi] = np.clip(np.sum(w * a[kids], axis=1) / np.sum(w, axis=1), a[kids].min(axis=1),
                                   a[kids].max(axis=1))
    finally:
        if own_bar:
            bar.close()
    return valid, stats


# ------------------------------------------------------------------------------ pipeline

def check_base_quality(body, verts, tets, render_v, render_f, min_dihedral=MIN_DIHEDRAL_DEG, repair=False):
    """Refuse or repair base tets whose smallest dihedral angle is below ``min_dihedral`` degrees.

    Slivers cost twice: the explicit step scales with a tet's smallest altitude, so one sliver
    sets the fine substep of the whole front, and a flat tet turns a small motion into a large
    strain. Subdivision keeps the angles, so the base mesh decides. A tet mesh below the bound
    is rebuilt with ``repair`` from its boundary surface, voxelised as a surface mesh is (its
    ``cells_along_longest``; the boundary stays the render mesh); without it InputError. Returns
    ``(verts, tets, report)``, report ``{"base_min_dihedral_deg", "min_dihedral_bound_deg",
    "slivers", "slivers_repaired"}`` (the figures of the mesh as given).
    """
    from .mesh.voxel import voxelize_surface
    from .tree import tet_quality

    dihedral, _ = tet_quality(verts, tets)
    slivers = int(np.sum(dihedral < min_dihedral))
    report = {"base_min_dihedral_deg": float(dihedral.min()), "min_dihedral_bound_deg": float(min_dihedral),
              "slivers": slivers, "slivers_repaired": False}
    if slivers == 0:
        return verts, tets, report
    where = getattr(body, "path", None) or body.kind
    if not repair or isinstance(body, BoxBody) or body.kind != "tetmesh":
        hint = ("pass --repair-slivers (build_tree(..., repair_slivers=True) in Python) to voxelise its boundary "
                "surface instead, as surface meshes are, or --min-dihedral 0 to accept them" if body.kind == "tetmesh"
                else "use more voxel cells or --min-dihedral 0")
        raise InputError(f"{where}: {slivers} of {len(tets)} base tets have a dihedral angle below "
                         f"{min_dihedral:g} degrees (smallest {dihedral.min():.2f}): slivers force tiny time "
                         f"steps and large strains; {hint}")
    try:
        verts, tets = voxelize_surface(render_v, render_f, cells_along_longest=body.cells_along_longest)
    except InputError as exc:
        raise InputError(f"{where}: cannot voxelise the boundary to repair its slivers: {exc}") from None
    from .mesh import transform
    verts, tets = transform.orient_tets(verts, tets)
    report["slivers_repaired"] = True
    return verts, tets, report


def warn_on_stderr(message):
    """Print a build warning on stderr, one line (the default ``warn`` of :func:`build_tree`)."""
    print(f"tet-adaptive: warning: {message}", file=sys.stderr, flush=True)


def build_tree(config: SceneConfig, progress=True, min_dihedral=None, repair_slivers=False, warn=warn_on_stderr):
    """Run the offline pipeline on a validated scene. Returns ``(TetTree, summary dict)``.

    The summary holds tets per level, quality per level, estimation and total seconds, vertex
    counts, the warnings given; ``save`` (or :func:`build_and_save`) adds the file size. Base tets
    with a dihedral angle below ``min_dihedral`` degrees (default :data:`MIN_DIHEDRAL_DEG`) are
    refused, or with ``repair_slivers`` rebuilt from the boundary (:func:`check_base_quality`).
    ``warn(message)`` takes each warning as it arises (a voxelised body far bigger than its mesh),
    before the long estimation. ``progress``: a bool (a bar on a terminal's stderr, and the
    notice that the estimation kernels compile on a cold cache), or a :class:`BuildProgress`
    that the caller goes on with (:func:`build_and_save` saves under it) and closes.
    """
    own_bar = not isinstance(progress, BuildProgress)
    bar = BuildProgress(progress) if own_bar else progress
    try:
        return _build_tree(config, bar, min_dihedral, repair_slivers, warn)
    finally:
        if own_bar:
            bar.close()


def _build_tree(config, bar, min_dihedral, repair_slivers, warn):
    from .embedding import embed_hierarchy

    from .sim.config import sim_config_from_dict

    sim_config_from_dict(config.simulation)  # a bad simulation block fails now, not after the build
    t_start = time.perf_counter()
    bar.phase("meshing the body" if getattr(config.body, "path", None) is None else "reading the mesh")
    base_v, base_t, render_v, render_f = base_mesh(config.body)
    from .schema.limits import check_build
    check_build(len(base_t), config.levels, getattr(config, "max_leaves", None),
                where=str(config.source or config.name))  # exact leaf count, before subdividing
    base_v, base_t, quality = check_base_quality(
        config.body, base_v, base_t, render_v, render_f,
        MIN_DIHEDRAL_DEG if min_dihedral is None else float(min_dihedral), repair_slivers)
    bar.set_total(len(base_t) * sum(8 ** level for level in range(config.levels)))   # the parents to estimate
    if quality["slivers_repaired"]:  # the voxelised mesh has its own count
        check_build(len(base_t), config.levels, getattr(config, "max_leaves", None),
                    where=str(config.source or config.name))
    warnings = []
    if quality["slivers_repaired"] or not (isinstance(config.body, BoxBody) or config.body.kind == "tetmesh"):
        from .mesh.voxel import cover_warning, enclosed_volume
        from .schema.scene import MAX_CELLS_ALONG
        text = cover_warning(render_v, float(tet_volumes(base_v, base_t).sum()), enclosed_volume(render_v, render_f),
                             config.body.cells_along_longest, MAX_CELLS_ALONG)
        if text:
            warnings.append(f"{getattr(config.body, 'path', None) or config.name}: {text}")
            if warn is not None:
                warn(warnings[-1])
    stiffness = resolve_stiffness(config.stiffness, base_v, base_dir=config.base_dir)
    t_base = time.perf_counter()

    bar.phase(f"subdividing {len(base_t)} base tets to level {config.levels}")
    topo = subdivide(base_v, base_t, config.levels)
    pos, tets, offs = topo["rest_positions"], topo["tets"], topo["level_offsets"]
    T = len(tets)
    leaf_lo = int(offs[-2])
    t_sub = time.perf_counter()

    C = np.empty((T, 6, 6))
    youngs = np.empty(T)
    density = np.full(T, stiffness.density)
    bar.phase(f"sampling the stiffness of {T - leaf_lo} leaves")
    C[leaf_lo:], youngs[leaf_lo:], _ = leaf_material(stiffness, pos, tets[leaf_lo:])
    t_leaf = time.perf_counter()
    text = stiffness.coverage_warning(pos)
    if text:
        warnings.append(f"{config.source or config.name}: {text}")
        if warn is not None:
            warn(warnings[-1])

    volumes = tet_volumes(pos, tets)
    if bar.enabled and config.levels > 0 and estimation_cache_is_warm() is False:
        print(f"tet-adaptive: {ESTIMATION_COMPILE_NOTICE}", file=sys.stderr, flush=True)
        bar.phase("compiling the estimation kernels")
    valid, est_stats = estimate_all(topo, C, volumes, density, youngs, config.estimation, bar)
    t_est = time.perf_counter()

    bar.phase("embedding the surface")
    render_tet, render_bary = embed_hierarchy(render_v, pos, tets, offs, topo["tet_children"])
    t_embed = time.perf_counter()

    from .estimate import bounds_gap
    bar.phase("Voigt-Reuss gap of every tet")
    gap = bounds_gap(offs, topo["tet_parent"], tets, C, volumes)
    tree = TetTree(**topo, C=C, valid_range=valid, density=density, youngs=youngs, C_bounds_gap=gap,
                   render_positions=np.ascontiguousarray(render_v, dtype=np.float64),
                   render_faces=np.ascontiguousarray(render_f, dtype=np.int32),
                   render_tet=np.ascontiguousarray(render_tet, dtype=np.int32),
                   render_bary=np.ascontiguousarray(render_bary, dtype=np.float64),
                   stiffness=stiffness.to_json(),
                   simulation=json.dumps(config.simulation or {}, sort_keys=True))
    bar.phase("hashing, quality per level")
    tree.content_hash = tree.compute_hash()
    summary = tree_summary(tree)
    summary.update({
        "scene": config.name,
        "body": config.body.kind,
        **quality,
        "base_seconds": t_base - t_start,
        "subdivide_seconds": t_sub - t_base,
        "leaf_material_seconds": t_leaf - t_sub,
        "estimation_seconds": t_est - t_leaf,
        "estimation_per_level": est_stats["per_level_seconds"],
        "newton_failures": est_stats["newton_failures"],
        "max_fit_residual": est_stats["max_fit_residual"],
        "embed_seconds": t_embed - t_est,
        "total_seconds": time.perf_counter() - t_start,
        "warnings": warnings,
    })
    return tree, summary


def tree_summary(tree: TetTree, path=None):
    """Return the counts, quality, bounds and (when ``path`` is given) the file size of a tree."""
    levels = tree.n_levels
    counts = [int(tree.level_offsets[i + 1] - tree.level_offsets[i]) for i in range(levels)]
    stiff = tree.stiffness_description()
    lo, hi = tree.rest_positions.min(axis=0), tree.rest_positions.max(axis=0)
    from .mesh.voxel import enclosed_volume
    volume = float(tree.rest_volumes()[tree.level_range(0)].sum())
    surface = enclosed_volume(tree.render_positions, tree.render_faces)
    out = {
        "levels": levels,
        "tets_per_level": counts,
        "leaves": counts[-1],
        "tets": int(len(tree.tets)),
        "vertices": int(len(tree.rest_positions)),
        "render_vertices": int(len(tree.render_positions)),
        "render_faces": int(len(tree.render_faces)),
        "quality": quality_report(tree),
        "bounds": [lo.tolist(), hi.tolist()],
        "volume_m3": volume,
        # the body against the render surface it was built from: over 1 for a voxel cover
        # (mesh.voxel.COVER_WARN_RATIO), 1 for a box or a tet mesh (their surface is their boundary)
        "surface_volume_m3": surface,
        "cover_ratio": volume / surface if surface > 0 else None,
        "youngs_range_pa": [float(tree.youngs.min()), float(tree.youngs.max())],
        "stiffness_kind": stiff.get("kind"),
        "bounds_gap": bounds_gap_report(tree),
        "content_hash": tree.content_hash,
    }
    if path is not None:
        size = Path(path).stat().st_size
        out["file"] = str(path)
        out["file_bytes"] = int(size)
        out["bytes_per_leaf"] = size / max(counts[-1], 1)
    return out


def bounds_gap_report(tree: TetTree):
    """Per coarse level: the largest and 90th-percentile bounds gap, and the tets an adaptive front keeps off.

    The bound is the tree's own ``simulation.switching.max_bounds_gap`` (or the default); returns a
    list of ``{"level", "max", "p90", "max_bounds_gap", "held", "held_volume_fraction"}``.
    """
    from .sim.config import sim_config_from_dict
    try:
        bound = sim_config_from_dict(json.loads(tree.simulation or "{}")).max_bounds_gap
    except (InputError, ValueError):
        bound = sim_config_from_dict({}).max_bounds_gap
    vols = tree.rest_volumes()
    out = []
    for lev in range(tree.n_levels - 1):
        r = tree.level_range(lev)
        gap, v = tree.C_bounds_gap[r.start:r.stop], vols[r.start:r.stop]
        held = gap > bound
        out.append({"level": lev, "max": float(gap.max()), "p90": float(np.percentile(gap, 90)),
                    "max_bounds_gap": float(bound), "held": int(held.sum()),
                    "held_volume_fraction": float(v[held].sum() / v.sum())})
    return out


def build_and_save(config: SceneConfig, out, progress=True, min_dihedral=None, repair_slivers=False):
    """Build, save to ``out`` and return ``(tree, summary)`` with the file size filled in.

    ``min_dihedral`` and ``repair_slivers`` as in :func:`build_tree`.
    """
    out = check_output_file(out, "tree file", streams=True)  # say so before spending the build's time
    bar = BuildProgress(progress)
    try:
        tree, summary = build_tree(config, progress=bar, min_dihedral=min_dihedral, repair_slivers=repair_slivers)
        t0 = time.perf_counter()
        bar.phase(f"saving {out.name}")
        save_tree(tree, out)
    except OSError as exc:
        raise InputError(f"cannot write the tree file {out}: {exc.strerror or exc}") from None
    finally:
        bar.close()
    summary["save_seconds"] = time.perf_counter() - t0
    summary["total_seconds"] += summary["save_seconds"]
    summary["file"] = str(out)
    if is_stream(out):   # /dev/null, a pipe: no file to measure
        summary["file_bytes"] = summary["bytes_per_leaf"] = None
        return tree, summary
    size = out.stat().st_size
    summary["file_bytes"] = int(size)
    summary["bytes_per_leaf"] = size / max(summary["leaves"], 1)
    return tree, summary
