"""The tetrahedra front: its layout (active and hanging vertices, masses) and switching rules.

A front is an int32 array of global tet ids forming a cut through the tree (switching returns
it sorted; the layout orders it by rate class). Everything
here is vectorised numpy over the front (METHOD.md 3.2-3.3); nothing loops per tet in Python.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from ..mesh.topology import tet_face_normals
from ..tree import LOCAL_EDGES
from .model import SimModel, front_row_across
from .quadratic import quadratic_bend


@dataclass
class FrontLayout:
    """Compact index lists of one front (rebuilt on every front change).

    n active vertices; nF front tets; h hanging vertices.
    """

    front_tets: np.ndarray     # (nF,) int32 global tet ids, by rate class, then sorted by id
    rate_offsets: np.ndarray   # (R+2,) int64: front positions of rate class r are rate_offsets[r]..[r+1]-1
    vert_offsets: np.ndarray   # (R+2,) int64: compact vertices of rate class r are vert_offsets[r]..[r+1]-1
    vert_rate: np.ndarray      # (n,) int8 rate class of each compact vertex (steps 2^r fine substeps)
    active: np.ndarray         # (n,) int32 global vertex ids of the compact arrays, by class, then first use
    local_of: np.ndarray       # (V,) int32 global -> compact id, -1 when inactive
    local_tets: np.ndarray     # (nF, 4) int32 compact vertex ids
    tet_mat: np.ndarray        # (nF,) int32 material rows (model.C_table) of the front tets
    rest: np.ndarray           # (n, 3) compact rest positions, m
    rest_shape: np.ndarray     # (nF, 10) float32 the front tets' model.rest_shape rows (Dm^-1, volume)
    hang: np.ndarray           # (h,) int32 compact ids of hanging vertices, coarsest first
    hang_a: np.ndarray         # (h,) int32 compact ids of the ends of their parent edges
    hang_b: np.ndarray         # (h,)
    mass: np.ndarray           # (n,) kg after hanging elimination (0 on hanging vertices)
    inv_mass: np.ndarray       # (n,) 1/kg, 0 on hanging and fixed vertices
    free: np.ndarray           # (n,) bool: integrated (not hanging, not fixed)
    fixed: np.ndarray          # (n,) bool


_WINDOW = 2048  # tet ids per locality window of the layout order
# the local edges whose midpoints are the local vertices m4..m9 (numba reads them as constants)
_EDGE_A = np.ascontiguousarray(LOCAL_EDGES[:, 0])
_EDGE_B = np.ascontiguousarray(LOCAL_EDGES[:, 1])


@dataclass
class FrontIndex:
    """The index arrays of one front that :func:`update_front` reads every frame.

    They change only with the front (:func:`front_index`), so the simulator gathers them with
    each layout (and reads ``pos_of`` for its stress-offset rows). nF front tets, P parents with
    all 8 children on the front (the coarsening candidates), T tets in the tree.
    """

    front_tets: np.ndarray     # (nF,) int32 global tet ids
    pos_of: np.ndarray         # (T,) int32 front row of each front tet, -1 elsewhere
    level: np.ndarray          # (nF,) level of each front tet
    is_leaf: np.ndarray        # (nF,) bool
    cand: np.ndarray           # (P,) int32 coarsening candidates
    kids: np.ndarray           # (P, 8) their children
    cand_range: np.ndarray     # (P, 6, 2) their valid strain ranges
    fine: np.ndarray           # (P, 10) their corner and edge-midpoint vertices (tree.tet_fine_vertices)
    # (nF, 4, 3) unit rest normals of the front's faces: the traction indicator's, filled on its first
    # frame (they depend on the front alone; 0.2 ms a frame to recompute)
    normals: np.ndarray | None = None


def front_index(model: SimModel, front_tets) -> FrontIndex:
    """Gather a front's :class:`FrontIndex` (front_tets (nF,) global ids)."""
    tree = model.tree
    front_tets = np.asarray(front_tets, dtype=np.int32)
    # one pass (a T-sized fill, scatter and bincount each cost 0.05-0.1 ms a front change)
    pos_of, level, is_leaf, cand = _front_index_arrays(front_tets, tree.tet_parent, tree.tet_level,
                                                       tree.tet_children, len(model.tets))
    return FrontIndex(front_tets=front_tets, pos_of=pos_of, level=level, is_leaf=is_leaf, cand=cand,
                      kids=np.take(tree.tet_children, cand, axis=0),
                      cand_range=np.take(tree.valid_range, cand, axis=0),
                      fine=np.take(tree.tet_fine_vertices, cand, axis=0))


@njit(nogil=True, cache=True)
def _front_index_arrays(front_tets, parent, tet_level, children, n_tets):
    """Return pos_of (T,) int32, level (nF,), is_leaf (nF,) bool and the parents (P,) int32 with 8 kids on the front.

    front_tets (nF,) global ids (distinct); the parents come out ascending, as np.flatnonzero gives them.
    """
    nF = front_tets.shape[0]
    pos_of = np.full(n_tets, -1, dtype=np.int32)
    level = np.empty(nF, dtype=tet_level.dtype)
    is_leaf = np.empty(nF, dtype=np.bool_)
    kids_on = np.zeros(n_tets, dtype=np.int32)
    for i in range(nF):
        t = front_tets[i]
        pos_of[t] = i
        level[i] = tet_level[t]
        is_leaf[i] = children[t, 0] < 0
        p = parent[t]
        if p >= 0:
            kids_on[p] += 1
    cand = np.empty(nF // 8 + 1, dtype=np.int32)
    k = 0
    for i in range(nF):  # a front tet's parent is coarser: no full scan of the T counters
        p = parent[front_tets[i]]
        if p >= 0 and kids_on[p] == 8:
            cand[k] = p
            k += 1
            kids_on[p] = 0  # each parent once
    cand = cand[:k].copy()
    cand.sort()
    return pos_of, level, is_leaf, cand


@njit(nogil=True, cache=True)
def _out_of_range(eps, valid_range, ids, out):
    """Set out (k,) bool: a Voigt strain component of row i (eps (k, 6)) at or beyond the range of tet ids[i].

    valid_range (T, 6, 2) is the tree's, read in place (a per-front copy cost 0.2 ms a front change).
    """
    for i in range(eps.shape[0]):
        t = ids[i]
        bad = False
        for c in range(6):
            e = eps[i, c]
            if e <= valid_range[t, c, 0] or e >= valid_range[t, c, 1]:
                bad = True
        out[i] = bad


@njit(nogil=True, cache=True)
def _midpoint_bend(positions, fine, out):
    """Set out (P,) [m]: the farthest of each parent's 6 edge-midpoint vertices from its straight edge.

    positions (V, 3) [m]; fine (P, 10) corner and midpoint vertex ids; NaN if any distance is NaN.
    """
    for p in range(fine.shape[0]):
        worst = 0.0
        nan = False
        for e in range(6):
            a = fine[p, _EDGE_A[e]]
            b = fine[p, _EDGE_B[e]]
            m = fine[p, 4 + e]
            s = 0.0
            for d in range(3):
                dx = positions[m, d] - 0.5 * (positions[a, d] + positions[b, d])
                s += dx * dx
            r = np.sqrt(s)
            nan = nan or r != r
            worst = r if r > worst else worst
        out[p] = np.nan if nan else worst


@njit(nogil=True, cache=True)
def _eliminate_mass(m, hang, hang_a, hang_b):
    for k in range(hang.shape[0] - 1, -1, -1):
        h = hang[k]
        m[hang_a[k]] += 0.5 * m[h]
        m[hang_b[k]] += 0.5 * m[h]
        m[h] = 0.0


@njit(nogil=True, cache=True)
def _by_first_use(ids, n_ids):
    """Return the distinct values (k,) int32 of ``ids`` (m,) in [0, n_ids) by first appearance, and where (k,)."""
    seen = np.zeros(n_ids, dtype=np.bool_)
    values = np.empty(ids.shape[0], dtype=np.int32)
    where = np.empty(ids.shape[0], dtype=np.int64)
    k = 0
    for p in range(ids.shape[0]):
        v = ids[p]
        if not seen[v]:
            seen[v] = True
            values[k] = v
            where[k] = p
            k += 1
    return values[:k], where[:k]


@njit(nogil=True, cache=True)
def _hanging_vertices(ptr, data, rows, on_front):
    """Vertex ids (ascending) on the front (on_front (V,) bool) that lie on the boundary of a tet in rows.

    The CSR ``ptr``, ``data`` lists per tet the finer vertices on its boundary.
    """
    covered = np.zeros(on_front.shape[0], dtype=np.bool_)
    for r in rows:
        for p in range(ptr[r], ptr[r + 1]):
            covered[data[p]] = True
    n = 0
    for v in range(covered.shape[0]):
        if covered[v] and on_front[v]:
            n += 1
    out = np.empty(n, dtype=np.int64)
    n = 0
    for v in range(covered.shape[0]):
        if covered[v] and on_front[v]:
            out[n] = v
            n += 1
    return out


@njit(nogil=True, cache=True)
def _front_arrays(tets, local_of, lumped_mass, rest_shape, front_tets, n):
    """Return ``(local_tets (nF, 4) int32, mass (n,) [kg], rest_shape (nF, 10) float32)`` of an ordered front.

    mass sums each front tet's lumped mass over its 4 corners in front order (the sums of a
    ``np.bincount`` over the corners, bit for bit); rest_shape gathers the model's rows.
    """
    nF = front_tets.shape[0]
    local = np.empty((nF, 4), dtype=np.int32)
    mass = np.zeros(n)
    for i in range(nF):
        t = front_tets[i]
        w = lumped_mass[t]
        for c in range(4):
            v = local_of[tets[t, c]]
            local[i, c] = v
            mass[v] += w
    shape = np.empty((nF, rest_shape.shape[1]), dtype=rest_shape.dtype)
    for i in range(nF):
        for k in range(rest_shape.shape[1]):
            shape[i, k] = rest_shape[front_tets[i], k]
    return local, mass, shape


@njit(nogil=True, cache=True)
def _stable_by_key(keys, n_keys):
    """Return ``(order (m,) int64, starts (n_keys+1,) int64)``: a stable counting sort of keys (m,) in [0, n_keys).

    ``starts[k]`` is where key k begins in the sorted keys (``np.searchsorted(sorted, k)``).
    """
    starts = np.zeros(n_keys + 1, dtype=np.int64)
    for i in range(keys.shape[0]):
        starts[keys[i] + 1] += 1
    for k in range(n_keys):
        starts[k + 1] += starts[k]
    at = starts[:n_keys].copy()
    order = np.empty(keys.shape[0], dtype=np.int64)
    for i in range(keys.shape[0]):
        k = keys[i]
        order[at[k]] = i
        at[k] += 1
    return order, starts


@njit(nogil=True, cache=True)
def _bucket_order(front_tets, mat, rate, n_win, n_mat):
    """Return ``(ok, order (nF,) int64)``: :func:`_layout_order` of ascending ids by a counting sort; ok False else.

    A stable sort by (class, window, material) keeps ascending ids in id order within each key.
    """
    n = front_tets.shape[0]
    for i in range(1, n):
        if front_tets[i] <= front_tets[i - 1]:
            return False, np.empty(0, dtype=np.int64)
    n_rate = 1
    for i in range(n):
        n_rate = max(n_rate, rate[i] + 1)
    keys = np.empty(n, dtype=np.int64)
    for i in range(n):
        keys[i] = (rate[i] * n_win + front_tets[i] // _WINDOW) * n_mat + mat[i]
    return True, _stable_by_key(keys, n_rate * n_win * n_mat)[0]


def _layout_order(front_tets, mat, rate, n_tets, n_materials):
    """Order of the front: by rate class, then window of _WINDOW ids, then material, then id (a lexsort).

    A counting sort where the ids come ascending (switching returns the front sorted) and the
    keys are few (0.7 ms of argsort a front change otherwise); else one argsort of a packed int64
    key where it fits (the ids are distinct: any sort gives the same order), np.lexsort otherwise.
    """
    n_win, n_mat, n_ids = n_tets // _WINDOW + 1, max(n_materials, 1), max(n_tets, 1)
    n_rate = int(rate.max(initial=0)) + 1
    if n_rate * n_win * n_mat <= 4 * len(front_tets) + 4096:
        ok, order = _bucket_order(front_tets, mat, rate, n_win, n_mat)
        if ok:
            return order
    if float(n_rate) * n_win * n_mat * n_ids < 2.0 ** 62:
        return np.argsort(((rate * n_win + front_tets // _WINDOW) * n_mat + mat) * n_ids + front_tets)
    return np.lexsort((front_tets, mat, front_tets // _WINDOW, rate))


def rate_classes(dt, max_ratio):
    """Choose the fine substep and the rate class of each tet of a multi-rate front.

    ``dt`` (nF,) [s] is each tet's own stable step; class r steps ``2^r`` fine substeps at once,
    ``2^r dt_fine <= dt``, r at most ``log2(max_ratio)``. Returns ``(dt_fine [s], rate (nF,)
    int64)``. ``dt_fine`` is the stiffest tet's step or up to 2x below it, whichever makes the
    fewest tet updates per second, ``sum 2^-r / dt_fine``. Quantising from the stiffest tet alone
    can cost almost 2x: on the paper box's front a few hundred leaves bound the step at a third of
    the level-1 bulk's, so the bulk stepped at 2 fine substeps (2/3 of its own step) where at a
    substep a quarter of its own step it takes 4 (all of it), the leaves a few more.
    """
    dt = np.ascontiguousarray(dt, dtype=np.float64)
    n = len(dt)
    if n == 0:
        return 0.0, np.zeros(0, dtype=np.int64)
    cap = int(round(np.log2(max_ratio)))
    below, fold, gain, keys = np.empty(n, dtype=np.int64), np.empty(n), np.empty(n), np.empty(n, dtype=np.int64)
    dt_min, total, packed = _rate_folds(dt, cap, below, fold, gain, keys)
    # numpy's sort of the packed (fold, class) keys: 4-8x faster than numba's argsort of the folds
    by_fold = np.sort(keys) if packed else np.argsort(-fold)
    rate = np.empty(n, dtype=np.int64)
    return float(_rate_pick(dt_min, total, cap, below, fold, gain, by_fold, packed, rate)), rate


_FOLD_BITS = 52  # mantissa bits of a float64 fold in [1, 2): their order is the folds' order
_FOLD_ONE = np.int64(1023 << _FOLD_BITS)  # the biased exponent of 1.0


@njit(nogil=True, cache=True)
def _rate_folds(dt, cap, below, fold, gain, keys):
    """Split each step's ratio to the stiffest (dt (nF,) [s]) for :func:`_rate_pick`; return (dt_min, total, packed).

    The ratio is ``2^below * fold``, fold in [1, 2), from frexp (exact); gain (nF,) is what a
    tet's class saves when lifted, total the cost ``sum 2^-class`` at the stiffest tet's step.
    keys (nF,) packs fold's mantissa over ``min(below, cap)`` (11 bits): sorted, they order the
    folds, and carry each one's gain; ``packed`` is False where some ratio is not finite.
    """
    n = dt.shape[0]
    dt_min = dt.min()
    total = 0.0
    packed = True
    for i in range(n):
        ratio = dt[i] / dt_min * (1.0 + 1e-9)  # 1e-9: exact ratios (a level-0 tet's 4x) stay exact
        m, e = math.frexp(ratio)  # ratio = m 2^e, m in [1/2, 1)
        below[i] = e - 1
        fold[i] = 2.0 * m
        w = math.ldexp(1.0, -min(e - 1, cap))
        total += w
        gain[i] = 0.5 * w if e - 1 < cap else 0.0
        packed = packed and e >= 1 and 1.0 <= fold[i] < 2.0  # NaN and inf fail
    packed = packed and cap >= 0
    if packed:
        bits = fold.view(np.int64)
        for i in range(n):
            keys[i] = ((bits[i] - _FOLD_ONE) << 11) | min(below[i], cap)
    return dt_min, total, packed


@njit(nogil=True, cache=True)
def _rate_pick(dt_min, total, cap, below, fold, gain, by_fold, packed, rate):
    """Fill rate (nF,) and return dt_fine [s] for :func:`rate_classes` from :func:`_rate_folds`' arrays.

    ``by_fold`` is the sorted keys when ``packed``, else the tets' order by fold, largest first.
    At a fine step ``s dt_min``, s in (1/2, 1], a tet is one class higher where ``fold >= 2 s``
    (up to the cap), so the candidates for s are 1 and each fold / 2; the cost of each,
    ``sum 2^-class / s``, is read off the tets by fold, largest first. Any order of equal folds
    gives the same answer: the weights and gains are powers of two, so their partial sums are
    exact and the cost depends only on the chosen s.
    """
    n = below.shape[0]
    folds = ((by_fold >> 11) + _FOLD_ONE).view(np.float64) if packed else fold
    best_cost, s_best = total, 1.0  # s = 1: the stiffest tet's own step; every other candidate is < 1
    acc = 0.0
    for j in range(n):
        if packed:
            s = folds[n - 1 - j] / 2.0
            cls = by_fold[n - 1 - j] & 2047
            acc += 0.5 * math.ldexp(1.0, -cls) if cls < cap else 0.0
        else:
            s = fold[by_fold[j]] / 2.0
            acc += gain[by_fold[j]]
        if s <= 0.5 * (1.0 + 1e-6):  # s = 1/2 lifts every tet a class: twice the substeps, no gain
            continue
        cost = (total - acc) / s
        if cost < best_cost:
            best_cost, s_best = cost, s
    if best_cost >= total * (1.0 - 1e-6):  # no real gain: the fewest substeps
        s_best = 1.0
    lift = s_best < 1.0
    for i in range(n):
        # classes from the same comparison as the cost (not from a log of the new ratio, whose
        # rounding can drop the tet that set dt_fine a class)
        r = below[i] + (1 if lift and fold[i] >= 2.0 * s_best else 0)
        rate[i] = min(max(r, 0), cap)
    return dt_min * s_best / (1.0 + 1e-9)  # the 1e-9 back: within its bound, not 1e-9 beyond it


def build_layout(model: SimModel, front_tets, fixed_mask, rate=None) -> FrontLayout:
    """Active vertices, hanging vertices (ordered coarsest first) and lumped masses of a front.

    front_tets (nF,) global ids; fixed_mask (V,) bool; rate (nF,) optional rate class of each
    tet (it steps 2^rate fine substeps at once; see kernels.advance): the layout orders the
    front by class, then by id, and records the class boundaries in ``rate_offsets``.
    """
    front_tets = np.asarray(front_tets, dtype=np.int32)
    rate = np.zeros(len(front_tets), dtype=np.int64) if rate is None else np.asarray(rate, dtype=np.int64)
    # by class, then by material within windows of _WINDOW consecutive tet ids: a kernel block
    # of one material takes the fast path (C loaded once per block, not gathered per tet), and a
    # window (children of neighbouring parents) stays a compact piece of the body
    order = _layout_order(front_tets, model.material_index[front_tets], rate, len(model.tets), len(model.C_table))
    tree = model.tree
    # one kernel for the rest: each of its former ~40 numpy steps cost 10-300 us a front change
    (front_tets, rate_offsets, active, vert_offsets, vert_rate, local_of, local_tets, mass, rest_shape, hang, hang_a,
     hang_b, broken) = _layout_arrays(model.tets, front_tets, rate, order, len(model.rest_positions),
                                      model.boundary_ptr, model.boundary_vertices, tree.vertex_level,
                                      tree.vertex_parent_edge, model.lumped_mass, model.rest_shape)
    if broken:  # cannot happen for a valid cut; a broken front must not go unnoticed
        raise RuntimeError("hanging vertex whose edge ends are not on the front")
    # a fixed vertex never hangs: it stays at rest, and the coarser tet's edge beside it (a free
    # end moving) is not bent onto it; else the constraint moves it with that end (the liver's held
    # top, 0.3 mm) and it stays off rest once it no longer hangs
    fixed_mask = np.ascontiguousarray(fixed_mask, dtype=np.bool_)
    held = fixed_mask[active[hang]]
    if held.any():
        hang, hang_a, hang_b = hang[~held], hang_a[~held], hang_b[~held]
    fixed, free, inv_mass, rest = _vertex_arrays(active, hang, mass, fixed_mask, model.rest_positions)
    return FrontLayout(front_tets=front_tets, rate_offsets=rate_offsets, vert_offsets=vert_offsets,
                       vert_rate=vert_rate, active=active, local_of=local_of, local_tets=local_tets,
                       tet_mat=np.take(model.material_index, front_tets), rest=rest, rest_shape=rest_shape,
                       hang=hang, hang_a=hang_a, hang_b=hang_b, mass=mass, inv_mass=inv_mass, free=free, fixed=fixed)


@njit(nogil=True, cache=True)
def _layout_arrays(tets, front_tets, rate, order, n_verts, boundary_ptr, boundary_vertices, vertex_level,
                   parent_edge, lumped_mass, rest_shape):
    """Lay out a front (front_tets (nF,), rate (nF,) int64) put in ``order`` (nF,): :func:`build_layout`'s arrays.

    Returns the ordered front, rate_offsets, active, vert_offsets, vert_rate (int8), local_of,
    local_tets, mass [kg] after hanging elimination, rest_shape, hang, hang_a, hang_b (int32
    compact ids) and whether a hanging vertex's edge end is off the front (a broken cut).
    """
    nF = front_tets.shape[0]
    ft = np.empty(nF, dtype=np.int32)
    rt = np.empty(nF, dtype=np.int64)
    n_rates = 1
    for i in range(nF):
        ft[i] = front_tets[order[i]]
        rt[i] = rate[order[i]]
        n_rates = max(n_rates, rt[i] + 1)
    rate_offsets = _stable_by_key(rt, n_rates)[1]
    # compact ids in order of first use along the (ordered) front, not by global id: neighbouring
    # front tets then share nearby compact vertices (cache locality of the kernel's gathers and
    # scatters), and each fixed chunk of front tets touches a narrow vertex range, the only part
    # of its force buffer the kernel zeroes and reduces
    corners = np.empty(4 * nF, dtype=np.int32)
    for i in range(nF):
        for c in range(4):
            corners[4 * i + c] = tets[ft[i], c]
    used, first = _by_first_use(corners, n_verts)
    # a vertex steps with its fastest tet: the first that uses it, the front being by class
    vrate = np.zeros(n_verts, dtype=np.int64)
    on_front = np.zeros(n_verts, dtype=np.bool_)
    for k in range(used.shape[0]):
        vrate[used[k]] = rt[first[k] // 4]
        on_front[used[k]] = True
    by_id = _hanging_vertices(boundary_ptr, boundary_vertices, ft, on_front)
    level = np.empty(by_id.shape[0], dtype=np.int64)
    n_levels = 1
    for j in range(by_id.shape[0]):
        level[j] = vertex_level[by_id[j]]
        n_levels = max(n_levels, level[j] + 1)
    hanging = by_id[_stable_by_key(level, n_levels)[0]]  # coarsest first, by id within a level
    broken = False
    for j in range(hanging.shape[0]):
        broken = broken or not (on_front[parent_edge[hanging[j], 0]] and on_front[parent_edge[hanging[j], 1]])
    # a hanging vertex is placed from its edge ends whenever it steps: they must step then too
    # (finest first, so that an end that itself hangs passes the class on to its own ends; the
    # ends are of coarser levels, so one level's vertices never read what that level writes)
    for j in range(hanging.shape[0] - 1, -1, -1):
        h = hanging[j]
        for k in range(2):
            e = parent_edge[h, k]
            vrate[e] = min(vrate[e], vrate[h])
    # compact ids by class, then in order of first use along the (ordered) front: the vertices
    # that step at a fine substep are a prefix
    used_rate = np.empty(used.shape[0], dtype=np.int64)
    for k in range(used.shape[0]):
        used_rate[k] = vrate[used[k]]
    by_rate, vert_offsets = _stable_by_key(used_rate, n_rates)
    n = used.shape[0]
    active = np.empty(n, dtype=np.int32)
    vert_rate = np.empty(n, dtype=np.int8)
    local_of = np.full(n_verts, -1, dtype=np.int32)
    for j in range(n):
        active[j] = used[by_rate[j]]
        vert_rate[j] = used_rate[by_rate[j]]
        local_of[active[j]] = j
    local_tets, mass, shape = _front_arrays(tets, local_of, lumped_mass, rest_shape, ft, n)
    nh = hanging.shape[0]
    hang = np.empty(nh, dtype=np.int32)
    hang_a = np.empty(nh, dtype=np.int32)
    hang_b = np.empty(nh, dtype=np.int32)
    for j in range(nh):
        hang[j] = local_of[hanging[j]]
        hang_a[j] = local_of[parent_edge[hanging[j], 0]]
        hang_b[j] = local_of[parent_edge[hanging[j], 1]]
    _eliminate_mass(mass, hang, hang_a, hang_b)
    return ft, rate_offsets, active, vert_offsets, vert_rate, local_of, local_tets, mass, shape, hang, hang_a, hang_b, \
        broken


@njit(nogil=True, cache=True)
def _vertex_arrays(active, hang, mass, fixed_mask, rest_positions):
    """Return fixed (n,) bool, free (n,) bool, inv_mass (n,) [1/kg] and rest (n, 3) [m] of a layout's vertices."""
    n = active.shape[0]
    fixed = np.empty(n, dtype=np.bool_)
    free = np.empty(n, dtype=np.bool_)
    inv_mass = np.empty(n)
    rest = np.empty((n, 3))
    for j in range(n):
        fixed[j] = fixed_mask[active[j]]
        free[j] = not fixed[j]
        for d in range(3):
            rest[j, d] = rest_positions[active[j], d]
    for h in hang:
        free[h] = False
    for j in range(n):
        inv_mass[j] = 1.0 / (mass[j] if mass[j] > 0 else 1.0) if free[j] else 0.0
    return fixed, free, inv_mass, rest


def front_owner(model: SimModel, front_tets) -> np.ndarray:
    """(T,) int32: for every tet, the front tet that is it or its ancestor; -1 if it is refined."""
    tree = model.tree
    return _front_owner(np.asarray(front_tets, dtype=np.int32), tree.tet_parent, int(tree.level_offsets[1]),
                        len(model.tets))


@njit(nogil=True, cache=True)
def _front_owner(front_tets, parent, first_child, n_tets):
    """Fill :func:`front_owner` (T,) int32 in one pass over the tets from ``first_child`` (level 1) on.

    The tets are stored level by level, so a parent's owner is final before its children read it.
    """
    owner = np.full(n_tets, -1, dtype=np.int32)
    for i in range(front_tets.shape[0]):
        owner[front_tets[i]] = front_tets[i]
    for t in range(first_child, n_tets):
        if owner[t] < 0:
            owner[t] = owner[parent[t]]
    return owner


def tet_strain(model: SimModel, tet_ids, positions):
    """Voigt Green strain (k, 6) of global tets ``tet_ids`` over pool positions (V, 3)."""
    t = np.ascontiguousarray(tet_ids, dtype=np.int64).reshape(-1)
    out = np.empty((len(t), 6))
    _tet_strain(model.tets, model.Dm_inv, np.ascontiguousarray(positions, dtype=np.float64), t, out)
    return out


def layout_strain(model: SimModel, layout: FrontLayout, x):
    """Voigt Green strain (nF, 6) of a layout's front tets over its compact positions x (n, 3) [m].

    :func:`tet_strain`'s numbers for the pool positions x was gathered from, read through
    ``local_tets`` (a compact array in front order: fewer cache misses than the pool's rows).
    """
    out = np.empty((len(layout.front_tets), 6))
    _local_strain(layout.local_tets, layout.front_tets, model.Dm_inv, np.ascontiguousarray(x, dtype=np.float64), out)
    return out


@njit(nogil=True, cache=True)
def _local_strain(local_tets, front_tets, Dm_inv, x, out):
    for q in range(front_tets.shape[0]):
        _strain_row(x, local_tets[q, 0], local_tets[q, 1], local_tets[q, 2], local_tets[q, 3], Dm_inv, front_tets[q],
                    out, q)


@njit(nogil=True, cache=True)
def _tet_strain(tets, Dm_inv, x, ids, out):
    # one pass with scalars, no temporaries (a small np.zeros per tet was a heap allocation
    # each, 0.4 ms of every 5k-tet front change): runs on every front change and update
    for q in range(ids.shape[0]):
        t = ids[q]
        _strain_row(x, tets[t, 0], tets[t, 1], tets[t, 2], tets[t, 3], Dm_inv, t, out, q)


@njit(nogil=True, cache=True, inline="always")
def _strain_row(x, i0, i1, i2, i3, Dm_inv, t, out, q):
    """Set out[q] (6,) to the Voigt Green strain of tet t (Dm_inv[t]) with corners x[i0..i3] (rows of x (n, 3))."""
    b00 = Dm_inv[t, 0, 0]; b01 = Dm_inv[t, 0, 1]; b02 = Dm_inv[t, 0, 2]
    b10 = Dm_inv[t, 1, 0]; b11 = Dm_inv[t, 1, 1]; b12 = Dm_inv[t, 1, 2]
    b20 = Dm_inv[t, 2, 0]; b21 = Dm_inv[t, 2, 1]; b22 = Dm_inv[t, 2, 2]
    # row r of F = (x_k - x_0)_r over k, times Dm^-1
    a1 = x[i1, 0] - x[i0, 0]; a2 = x[i2, 0] - x[i0, 0]; a3 = x[i3, 0] - x[i0, 0]
    f0 = a1 * b00 + a2 * b10 + a3 * b20
    f1 = a1 * b01 + a2 * b11 + a3 * b21
    f2 = a1 * b02 + a2 * b12 + a3 * b22
    a1 = x[i1, 1] - x[i0, 1]; a2 = x[i2, 1] - x[i0, 1]; a3 = x[i3, 1] - x[i0, 1]
    f3 = a1 * b00 + a2 * b10 + a3 * b20
    f4 = a1 * b01 + a2 * b11 + a3 * b21
    f5 = a1 * b02 + a2 * b12 + a3 * b22
    a1 = x[i1, 2] - x[i0, 2]; a2 = x[i2, 2] - x[i0, 2]; a3 = x[i3, 2] - x[i0, 2]
    f6 = a1 * b00 + a2 * b10 + a3 * b20
    f7 = a1 * b01 + a2 * b11 + a3 * b21
    f8 = a1 * b02 + a2 * b12 + a3 * b22
    out[q, 0] = 0.5 * (f0 * f0 + f3 * f3 + f6 * f6 - 1.0)
    out[q, 1] = 0.5 * (f1 * f1 + f4 * f4 + f7 * f7 - 1.0)
    out[q, 2] = 0.5 * (f2 * f2 + f5 * f5 + f8 * f8 - 1.0)
    out[q, 3] = f1 * f2 + f4 * f5 + f7 * f8
    out[q, 4] = f0 * f2 + f3 * f5 + f6 * f8
    out[q, 5] = f0 * f1 + f3 * f4 + f6 * f7


def trusted_tets(model: SimModel, max_bounds_gap) -> np.ndarray:
    """(T,) bool: the tets that may be on an adaptive front, their leaves' bounds gap at most ``max_bounds_gap``.

    Leaves always may (their gap is 0). See :func:`tet_adaptive_ros.estimate.bounds_gap`.
    """
    return model.tree.C_bounds_gap <= max_bounds_gap


@njit(nogil=True, cache=True, inline="always")
def _trusted(gap, t, max_gap):
    """:func:`trusted_tets` for tet t alone, read from gap (T,) in place (NaN: not trusted), as the kernels ask it."""
    return gap[t] <= max_gap


def descend_to_trusted(model: SimModel, front_tets, trusted) -> np.ndarray:
    """Replace every front tet that is not ``trusted`` (T,) bool by its children, recursively; sorted int32."""
    tree = model.tree
    front = np.asarray(front_tets, dtype=np.int32)
    while True:
        bad = ~trusted[front] & (tree.tet_children[front, 0] >= 0)
        if not bad.any():
            return np.sort(front).astype(np.int32)
        front = np.concatenate([front[~bad], tree.tet_children[front[bad]].reshape(-1)])


def jump_measure(model: SimModel, tet_ids, strain, indicator):
    """Return the quantity whose jumps between front tets the indicator compares, (k, 6) Voigt.

    ``"strain"``: the Green strain itself. ``"traction"``: the second Piola-Kirchhoff stress
    ``C e`` of each tet's own material [Pa]; across a material interface its traction is
    continuous where the strain is not, so an inhomogeneous body that is resolved shows no
    jumps, and one that is not (bending on coarse tets) does. Its jumps are read in strain
    units, over the softer side's modulus (:func:`_jump_sizes`).
    """
    strain = np.asarray(strain, dtype=np.float64)
    if indicator == "strain":
        return strain
    C = model.C_table[model.material_index[np.asarray(tet_ids)]]
    return np.einsum("kij,kj->ki", C, strain)


def _face_normals(model: SimModel, tet_ids):
    """Return the unit rest-space normals (k, 4, 3) of the faces opposite each node of tets ``tet_ids`` (k,)."""
    n = tet_face_normals(model.rest_positions, model.tets[tet_ids])
    return n / np.linalg.norm(n, axis=2, keepdims=True)


@njit(nogil=True, cache=True, inline="always")
def _jump_size(q_a, i, q_b, j, normals, i_n, f, modulus, t_a, t_b, traction):
    """Size of the jump of the measure from row i of q_a (k, 6) to row j of q_b, in strain units.

    The strain: the norm of the difference. The traction: the norm of the stress difference
    (times face f's unit normal ``normals[i_n, f]`` when normals (k, 4, 3) are given: the traction
    on the shared face) over the smaller ``modulus`` of tets t_a and t_b, the strain that error
    makes on the softer side.
    """
    d0 = q_a[i, 0] - q_b[j, 0]
    d1 = q_a[i, 1] - q_b[j, 1]
    d2 = q_a[i, 2] - q_b[j, 2]
    d3 = q_a[i, 3] - q_b[j, 3]
    d4 = q_a[i, 4] - q_b[j, 4]
    d5 = q_a[i, 5] - q_b[j, 5]
    if traction and normals.shape[0] > 0:  # Voigt stress tensor (xx yy zz yz xz xy) times the normal
        n0, n1, n2 = normals[i_n, f, 0], normals[i_n, f, 1], normals[i_n, f, 2]
        t0 = d0 * n0 + d5 * n1 + d4 * n2
        t1 = d5 * n0 + d1 * n1 + d3 * n2
        t2 = d4 * n0 + d3 * n1 + d2 * n2
        size = np.sqrt(t0 * t0 + t1 * t1 + t2 * t2)
    else:
        size = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2 + d3 * d3 + d4 * d4 + d5 * d5)
    return size / min(modulus[t_a], modulus[t_b]) if traction else size


@njit(nogil=True, cache=True)
def _face_jump_indicator(front_tets, q, pos_of, owner, face_neighbors, normals, modulus, traction, scale,
                         indicator):
    """Largest jump (over ``scale``) of each front tet to the front tets across its faces, into indicator (nF,).

    indicator holds front rows (row i is front_tets[i]; pos_of (T,) maps a tet to its row). A
    jump between a fine tet and its coarser neighbour also flags the coarser one. One pass, no
    (nF, 4, 6) temporaries: it runs every frame on fronts of 10^4-10^5 tets.
    """
    for i in range(front_tets.shape[0]):
        t = front_tets[i]
        for f in range(4):
            j = front_row_across(t, f, face_neighbors, owner, pos_of)
            if j < 0:
                continue
            size = _jump_size(q, i, q, j, normals, i, f, modulus, t, front_tets[j], traction) / scale
            indicator[i] = max(indicator[i], size)
            indicator[j] = max(indicator[j], size)


@njit(nogil=True, cache=True)
def _largest_magnitude(q, front_tets, modulus, traction):
    """Largest size of the measure rows q (nF, 6) in strain units (over the tet's modulus for a traction); NaN wins."""
    m = 0.0
    for i in range(q.shape[0]):
        s = 0.0
        for c in range(6):  # numpy's order for a row of 6: the same bits as np.sqrt((q ** 2).sum(axis=1))
            s += q[i, c] * q[i, c]
        r = np.sqrt(s)
        if traction:
            r = r / modulus[front_tets[i]]
        if r != r:
            return r
        m = r if r > m else m
    return m


@njit(nogil=True, cache=True)
def _refine_flags(front_tets, out_of_range, indicator, level, size_weight, is_leaf, gap, max_gap, T3, force, refine):
    """Weight indicator (nF,) by size_weight[level] in place and set refine (nF,) bool; return how many refine.

    A front tet refines unless it is a leaf when it is out of range, its weighted indicator
    exceeds T3, it is not trusted (its bounds gap, gap (T,), above max_gap: :func:`trusted_tets`,
    read in place instead of a (T,) mask a frame) or ``force`` (nF,) bool (empty: none) says so.
    """
    forced = force.shape[0] > 0
    n = 0
    for i in range(front_tets.shape[0]):
        indicator[i] *= size_weight[level[i]]
        r = out_of_range[i] or indicator[i] > T3 or not _trusted(gap, front_tets[i], max_gap) or (forced and force[i])
        refine[i] = r and not is_leaf[i]
        n += refine[i]
    return n


@njit(nogil=True, cache=True)
def _refine_pass(front_tets, eps, valid_range, q, pos_of, owner, face_neighbors, normals, modulus, traction, jumps,
                 strain_floor, indicator, level, size_weight, is_leaf, gap, max_gap, T3, force, refine, use_range):
    """Set refine (nF,) bool as :func:`update_front` does; return ``(scale, refined count)``.

    eps (nF, 6) the front's strains; with ``jumps`` the face jumps of the measure q (nF, 6) over
    ``scale`` (the largest measure, floored at strain_floor) are added to indicator (nF,) first
    (:func:`_face_jump_indicator`), else indicator holds the residual; ``use_range`` False skips
    the valid-range test (quadratic elements: it bounds the estimated C). One call a frame: each
    of the kernels it runs cost a dispatch and a few numpy steps around it.
    """
    out_of_range = np.zeros(front_tets.shape[0], dtype=np.bool_)
    if use_range:
        _out_of_range(eps, valid_range, front_tets, out_of_range)
    scale = 1.0
    if jumps:
        largest = _largest_magnitude(q, front_tets, modulus, traction)
        scale = largest if not strain_floor > largest else strain_floor  # max(), NaN kept
        _face_jump_indicator(front_tets, q, pos_of, owner, face_neighbors, normals, modulus, traction, scale,
                             indicator)
    n = _refine_flags(front_tets, out_of_range, indicator, level, size_weight, is_leaf, gap, max_gap, T3, force,
                      refine)
    return scale, n


@njit(nogil=True, cache=True)
def _coarsen_pass(cand, kids, cand_range, fine, tets, Dm_inv, positions, eps_parent, q_parent, hysteresis, tet_level,
                  size_weight, pos_of, indicator, q, modulus, traction, jumps, scale, limit, bend, bend_limit, refine,
                  gap, max_gap, refined_at, frame, min_dwell):
    """Return the coarsening candidates cand (P,) that coarsen (k,) int32, by :func:`update_front`'s tests.

    eps_parent and q_parent (P, 6) are the parents' strains and measures, or no rows: the
    strains computed here and the measure the strain. indicator (nF,) is weighted; ``jumps``
    False (the residual) skips the children's jumps. ``bend`` (P,) [m] is what coarsening would
    move each parent's vertices by, or no entries: the farthest of its edge midpoints from its
    straight edges, computed here (:func:`_midpoint_bend`). A parent is vetoed where
    ``frame - refined_at (T,) < min_dwell`` (refined_at with no entries: no veto).
    """
    P = cand.shape[0]
    if eps_parent.shape[0] != P:
        eps_parent = np.empty((P, 6))
        _tet_strain(tets, Dm_inv, positions, cand, eps_parent)
        q_parent = eps_parent
    kid_jump = _child_jumps(q_parent, cand, q, pos_of, kids, modulus, traction) if jumps else np.zeros(P)
    if bend.shape[0] != P:
        bend = np.empty(P)
        _midpoint_bend(positions, fine, bend)
    ok = np.empty(P, dtype=np.bool_)
    n = 0
    for p in range(P):
        c = cand[p]
        good = True
        for k in range(6):
            e = eps_parent[p, k]
            good = good and e > cand_range[p, k, 0] * hysteresis and e < cand_range[p, k, 1] * hysteresis
        r = pos_of[kids[p, 0]]
        largest = indicator[r]
        refined = refine[r]
        for k in range(1, kids.shape[1]):
            r = pos_of[kids[p, k]]
            v = indicator[r]
            if v > largest or v != v:  # NaN wins, as in numpy's max
                largest = v
            refined = refined or refine[r]
        w_parent = size_weight[tet_level[c]]
        kj = kid_jump[p] / scale * w_parent if jumps else 0.0
        good = (good and kj < limit and largest / size_weight[tet_level[kids[p, 0]]] * w_parent < limit
                and bend[p] <= bend_limit and not refined and _trusted(gap, c, max_gap))
        if refined_at.shape[0] > 0:
            good = good and frame - refined_at[c] >= min_dwell
        ok[p] = good
        n += good
    out = np.empty(n, dtype=np.int32)
    n = 0
    for p in range(P):
        if ok[p]:
            out[n] = cand[p]
            n += 1
    return out


@njit(nogil=True, cache=True)
def _next_front(front_tets, refine, coarsen, children, pos_of):
    """Return the front (unsorted, int32) after refining front rows ``refine`` (nF,) and coarsening ``coarsen`` (k,).

    The kept tets in front order, the refined tets' children, the coarsened parents (the
    order of the numpy concatenation); a coarsened parent's children are all front tets.
    """
    nF = front_tets.shape[0]
    keep = np.empty(nF, dtype=np.bool_)
    for i in range(nF):
        keep[i] = not refine[i]
    for c in coarsen:
        for k in range(children.shape[1]):
            keep[pos_of[children[c, k]]] = False
    n_keep = 0
    n_ref = 0
    for i in range(nF):
        n_keep += keep[i]
        n_ref += refine[i]
    out = np.empty(n_keep + children.shape[1] * n_ref + coarsen.shape[0], dtype=np.int32)
    n = 0
    for i in range(nF):
        if keep[i]:
            out[n] = front_tets[i]
            n += 1
    for i in range(nF):
        if refine[i]:
            for k in range(children.shape[1]):
                out[n] = children[front_tets[i], k]
                n += 1
    for c in coarsen:
        out[n] = c
        n += 1
    return out


@njit(nogil=True, cache=True)
def _child_jumps(q_parent, parents, q, pos_of, kids, modulus, traction):
    """(k,) largest jump from each parent's measure q_parent (k, 6) to its children's on the front (rows of q)."""
    out = np.zeros(parents.shape[0])
    no_normals = np.empty((0, 4, 3))
    for i in range(parents.shape[0]):
        for c in range(kids.shape[1]):
            kid = kids[i, c]
            out[i] = max(out[i], _jump_size(q_parent, i, q, pos_of[kid], no_normals, 0, 0, modulus, parents[i], kid,
                                            traction))
    return out


# empty arguments of the switching kernels (no force, no veto, no rows)
_NO_TETS = np.zeros(0, dtype=np.int32)
_NO_FLAGS = np.zeros(0, dtype=np.bool_)
_NO_FRAMES = np.zeros(0, dtype=np.int64)
_NO_ROWS = np.zeros((0, 6))
_NO_NORMALS = np.zeros((0, 4, 3))
_NO_BEND = np.zeros(0)


def load_switching_kernels(model: SimModel, positions):
    """Load (or compile) the switching kernels that run only once a coarsening candidate exists or the front changes.

    A front with no parent whose 8 children are all on it (a body that starts at its coarsest
    level) never calls them in the frame ``Simulator.warm_up`` steps, so on a cold numba cache
    the first candidate would compile them inside a running frame (about 1.6 s). They are
    called here on empty rows of the arrays :func:`update_front` passes them (same dtypes and
    layouts: the same compiled versions). positions (V, 3) [m] the vertex pool.
    """
    tree = model.tree
    none, rows = _NO_TETS, _NO_ROWS
    pos_of = np.full(1, -1, dtype=np.int32)
    positions = np.ascontiguousarray(positions, dtype=np.float64)
    _coarsen_pass(none, np.take(tree.tet_children, none, axis=0), np.take(tree.valid_range, none, axis=0),
                  np.take(tree.tet_fine_vertices, none, axis=0), model.tets, model.Dm_inv, positions, rows, rows, 1.0,
                  tree.tet_level, np.ones(model.n_levels), pos_of, np.zeros(0), rows, model.tet_modulus, False, True,
                  1.0, 1.0, np.zeros(0), 1.0, _NO_FLAGS, tree.C_bounds_gap, 1.0, _NO_FRAMES, 0, 0)
    _next_front(none, _NO_FLAGS, none, tree.tet_children, pos_of)
    mark_refined(none, pos_of, tree.tet_parent, np.zeros(1, dtype=np.int64), 0)
    tet_strain(model, none, positions)


@dataclass
class SwitchResult:
    """Outcome of one front update."""

    front_tets: np.ndarray
    refined: int
    coarsened: int


def update_front(model: SimModel, front_tets, front_strain, positions, cfg, force_refine=None,
                 owner=None, index=None, residual=None, dwell=None, element_jumps=None) -> SwitchResult:
    """Apply METHOD.md 3.2 to a front: refine out-of-range or high-indicator tets, coarsen safe parents.

    Tets whose leaves' bounds gap exceeds ``cfg.max_bounds_gap`` (:func:`trusted_tets`) refine
    and are never coarsened to, whatever the strain (a constant-strain tet cannot carry layers
    or an interface inside it: it is too stiff in some load).

    front_tets (nF,) global ids; front_strain (nF, 6) their Voigt strains; positions (V, 3) pool
    positions (used for parents' strains); cfg a SimConfig; force_refine optional (nF,) bool.
    Refinement: any ``alpha^(m)`` outside ``valid_range`` or the jump to a face neighbour on the
    front, over the largest value on the front (floored), above ``T3``; the jump of the strain,
    or with ``cfg.indicator`` "traction" of the stress traction on the shared face
    (:func:`jump_measure`). Coarsening needs
    all three paper conditions plus hysteresis: the parent's strain inside its range shrunk by
    ``coarsen_hysteresis``, all 8 children on the front, and every child's strain jump to the
    parent and its own indicator below ``coarsen_indicator * T3`` (judged at the parent's size),
    and the 6 edge midpoints within ``coarsen_midpoint_tol`` (a fraction of the body's longest
    bounding-box edge) of the parent's straight edges; ``dwell`` ``(refined_at (T,) int64, frame,
    min_dwell)``, if given, vetoes parents refined too recently (``frame - refined_at < min_dwell``,
    the simulator's minimum dwell); ``owner`` (T,) is :func:`front_owner` of this front and
    ``index`` its :func:`front_index` when the caller has them. With ``cfg.indicator`` "residual"
    the indicator is ``residual`` (nF,), each front tet's predicted finer-level midpoint move over
    the body size
    (:func:`~tet_adaptive_ros.sim.residual.residual_indicator`, which needs the loads and supports
    the caller has: ``Simulator.front_residual``), refining above ``cfg.residual_tol``; its
    children coarsen on the midpoint test alone (it measures on them what the residual predicts),
    with the smaller of ``coarsen_midpoint_tol`` and ``coarsen_indicator * residual_tol``.
    An update that refines nothing returns the front unchanged (0, 0) while its coarsenings
    would remove fewer than ``cfg.coarsen_batch`` of its tets: a front change costs a layout
    rebuild, and the coarsenings are applied with the next refinement or once they add up.

    With ``element_jumps`` (nF,) the front is one of T10 elements (:mod:`.quadratic`: each over
    its children's corners), ``front_strain`` their strains at their Gauss point of largest
    strain and element_jumps their strain jumps across faces (:func:`.quadratic.face_jumps`),
    the indicator (over the largest strain, floored, against ``T3``, size-weighted as the
    tets' jumps): the finest elements are those of the last level with finer vertices, neither the
    valid strain ranges nor the bounds gap apply (a T10 reads its leaves' ``C`` at its Gauss
    points, not the tree's estimate: what refines it is the jump indicator and the guard), and
    the midpoint test measures the children's edge midpoints against the parent's quadratic
    field (:func:`.quadratic.quadratic_bend`), which carries the bending a straight edge does not.
    """
    tree = model.tree
    front_tets = np.asarray(front_tets, dtype=np.int32)
    if index is None or not (index.front_tets is front_tets or np.array_equal(index.front_tets, front_tets)):
        index = front_index(model, front_tets)
    eps = np.ascontiguousarray(front_strain, dtype=np.float64)
    kind = cfg.indicator
    by_residual = kind == "residual"
    traction = kind == "traction"
    normals = _NO_NORMALS
    quadratic = element_jumps is not None
    if quadratic and kind != "strain":
        raise ValueError(f"switching.indicator {kind!r} is for linear tets: quadratic elements compare strains")
    if by_residual:
        if residual is None:
            raise ValueError("switching.indicator 'residual' needs the residual (nF,) of the front "
                             "(residual.residual_indicator)")
        indicator = np.array(residual, dtype=np.float64)  # already a length over the body size
        size_weight = np.ones(model.n_levels)
        threshold = float(cfg.residual_tol)
        q, owner = eps, _NO_TETS
    else:
        q = np.ascontiguousarray(jump_measure(model, front_tets, eps, kind))  # rows the kernels read
        if owner is None:
            owner = front_owner(model, front_tets)
        if traction:
            if index.normals is None:
                index.normals = _face_normals(model, front_tets)
            normals = index.normals
        indicator = np.zeros(len(front_tets))  # front rows
        # size weight: a strain error over a tet of size h displaces the body by ~ h times it, so
        # a tet half the size matters 2^-p as much (p = size_exponent; 0 = the plain jump)
        size_weight = 2.0 ** (-cfg.size_exponent * np.arange(model.n_levels))
        threshold = float(cfg.T3)
    refine = np.empty(len(front_tets), dtype=np.bool_)
    force = _NO_FLAGS if force_refine is None else np.ascontiguousarray(force_refine, dtype=np.bool_)
    max_gap = math.inf if quadratic else float(cfg.max_bounds_gap)
    # an element of the last level with finer vertices cannot refine into elements
    finest = index.level >= model.n_levels - 2 if quadratic else index.is_leaf
    jumps = not (by_residual or quadratic)
    if quadratic:  # the face jumps come measured; over the scale the tets' jumps are read at (NaN kept)
        largest = _largest_magnitude(eps, front_tets, model.tet_modulus, False)
        floor = float(cfg.strain_floor)
        indicator = np.asarray(element_jumps, dtype=np.float64) / (largest if not floor > largest else floor)
    scale, n_ref = _refine_pass(front_tets, eps, tree.valid_range, q, index.pos_of, owner, model.face_neighbors,
                                normals, model.tet_modulus, traction, jumps, float(cfg.strain_floor),
                                indicator, index.level, size_weight, finest, tree.C_bounds_gap, max_gap,
                                threshold, force, refine, not quadratic)

    # fine -> coarse candidates: parents with all 8 children on the front, judged at the parent's
    # size (coarsening puts the parent's discretisation on the front, and the children's jumps
    # stand for the jumps it would show); the midpoint test bounds what coarsening moves at once,
    # the 6 edge midpoints snapping onto the parent's straight edges
    cand = index.cand
    coarsen = _NO_TETS
    if len(cand):
        positions = np.ascontiguousarray(positions, dtype=np.float64)
        limit = cfg.coarsen_indicator * threshold
        # the residual predicts the same move the midpoint test measures: coarsening waits until it
        # is below coarsen_indicator of the refinement threshold, or a tet would refine and
        # coarsen by turns whenever residual_tol sits below coarsen_midpoint_tol
        bend_tol = (min(cfg.coarsen_midpoint_tol, limit) if by_residual else cfg.coarsen_midpoint_tol)
        eps_parent = q_parent = _NO_ROWS  # the strain (or the residual): the kernel takes the strains
        if not by_residual and kind != "strain":  # numpy's einsum for the measure (bit for bit)
            eps_parent = tet_strain(model, cand, positions)
            q_parent = np.ascontiguousarray(jump_measure(model, cand, eps_parent, kind))
        refined_at, frame, min_dwell = (_NO_FRAMES, 0, 0) if dwell is None else dwell
        bend = quadratic_bend(model, cand, positions) if quadratic else _NO_BEND
        # a T10 steps its leaves' own C: the estimate's valid strain range does not bound it
        cand_range = np.full(index.cand_range.shape, np.inf) * [-1.0, 1.0] if quadratic else index.cand_range
        coarsen = _coarsen_pass(cand, index.kids, cand_range, index.fine, model.tets, model.Dm_inv, positions,
                                eps_parent, q_parent, float(cfg.coarsen_hysteresis), tree.tet_level, size_weight,
                                index.pos_of, indicator, q, model.tet_modulus, traction, jumps, scale,
                                limit, bend, bend_tol * model.body_size, refine, tree.C_bounds_gap, max_gap,
                                np.ascontiguousarray(refined_at, dtype=np.int64), int(frame), int(min_dwell))

    # 8 children become 1 parent: 7 tets fewer each
    if n_ref == 0 and (len(coarsen) == 0 or 7 * len(coarsen) < cfg.coarsen_batch * len(front_tets)):
        return SwitchResult(front_tets, 0, 0)
    new_front = _next_front(front_tets, refine, coarsen, tree.tet_children, index.pos_of)
    return SwitchResult(np.sort(new_front), int(n_ref), int(len(coarsen)))


@njit(nogil=True, cache=True)
def vertex_changes(tets, new_front, active, local_of, vertex_level):
    """Return ``(leaving, joining)`` int32: the vertices a switch to ``new_front`` (nF,) drops and adds.

    active (n,) and local_of (V,) are the current layout's; ``leaving`` (k,) keeps the order of
    active, ``joining`` (j,) comes by level, then by id (coarsest first: a new vertex on an edge
    of new vertices is placed after them). One pass instead of two (V,) masks filled from a
    (nF, 4) gather each.
    """
    on_new = np.zeros(local_of.shape[0], dtype=np.bool_)
    for i in range(new_front.shape[0]):
        for c in range(4):
            on_new[tets[new_front[i], c]] = True
    n_leave = 0
    for j in range(active.shape[0]):
        n_leave += not on_new[active[j]]
    leaving = np.empty(n_leave, dtype=np.int32)
    k = 0
    for j in range(active.shape[0]):
        if not on_new[active[j]]:
            leaving[k] = active[j]
            k += 1
    n_join = 0
    n_levels = 1
    for v in range(on_new.shape[0]):
        if on_new[v] and local_of[v] < 0:
            n_join += 1
            n_levels = max(n_levels, vertex_level[v] + 1)
    by_id = np.empty(n_join, dtype=np.int32)
    level = np.empty(n_join, dtype=np.int64)
    k = 0
    for v in range(on_new.shape[0]):
        if on_new[v] and local_of[v] < 0:
            by_id[k] = v
            level[k] = vertex_level[v]
            k += 1
    return leaving, by_id[_stable_by_key(level, n_levels)[0]]


@njit(nogil=True, cache=True)
def mark_refined(new_front, pos_of, parent, refined_at, frame):
    """Set refined_at (T,) to ``frame`` at the parents of tets new on ``new_front`` (nF',) that were on the front.

    pos_of (T,) int32 is the current front's :class:`FrontIndex` row of each tet (-1 off it): a
    new tet whose parent is on the current front was refined from it. Reads no (T,) mask.
    """
    for i in range(new_front.shape[0]):
        t = new_front[i]
        if pos_of[t] < 0:
            p = parent[t]
            if p >= 0 and pos_of[p] >= 0:
                refined_at[p] = frame


@njit(nogil=True, cache=True)
def place_at_midpoints(positions, velocities, ids, parent_edge):
    """Set the positions (V, 3) [m] and velocities (V, 3) [m/s] of vertices ``ids`` (k,) to their parent edges' mean.

    In the order of ids: a vertex whose edge ends are earlier ids reads them placed.
    """
    for j in range(ids.shape[0]):
        v = ids[j]
        a, b = parent_edge[v, 0], parent_edge[v, 1]
        for d in range(3):
            positions[v, d] = 0.5 * (positions[a, d] + positions[b, d])
            velocities[v, d] = 0.5 * (velocities[a, d] + velocities[b, d])


def stable_steps(model: SimModel, tet_ids, kelvin_voigt, cfl):
    """Largest stable step [s] (k,) of each of tets ``tet_ids`` (k,): ``cfl`` times CFL ``h / c`` with damping.

    ``omega = 2 c / h`` per tet; for strain-rate (Kelvin-Voigt) damping ``zeta = beta omega / 2``
    the central-difference bound is ``(2 / omega) (sqrt(1 + zeta^2) - zeta)``.
    """
    ids = np.asarray(tet_ids).reshape(-1)
    out = np.empty(len(ids))
    _stable_steps(model.wave_speed, model.min_altitude, ids, 0.5 * kelvin_voigt, float(cfl), out)
    return out


@njit(nogil=True, cache=True)
def _stable_steps(wave_speed, min_altitude, ids, half_beta, cfl, out):
    # the numpy expression's operations in its order, per tet (the same bits, without its 6 temporaries)
    for q in range(ids.shape[0]):
        omega = 2.0 * wave_speed[ids[q]] / min_altitude[ids[q]]
        zeta = half_beta * omega
        out[q] = cfl * ((2.0 / omega) * (np.sqrt(1.0 + zeta * zeta) - zeta))
