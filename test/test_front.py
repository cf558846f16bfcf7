"""The front's layout, index and owner kernels against the numpy expressions they replaced."""

import numpy as np
import pytest

from test_sim import box_tree
from test_static import bar_tree
from tet_adaptive_ros.sim import Simulator, sim_config_from_dict
from tet_adaptive_ros.sim import front as F
from tet_adaptive_ros.sim.model import build_model


@pytest.fixture(scope="module")
def layered_bar():
    """Build a three-level bar with two materials (hanging vertices of two levels on a mixed front)."""
    stiffness = {"kind": "regions", "youngs": 1e5, "poisson": 0.3,
                 "regions": [{"shape": "box", "min": [-1, -1, -1], "max": [0.2, 1, 1], "youngs": 1e6}]}
    return build_model(box_tree(cells=(4, 1, 1), levels=2, stiffness=stiffness))


def _mixed_front(m, rng, p_refine=0.5):
    """Return a valid front (sorted int32) with tets of all three levels: random parents refined, twice."""
    tree = m.tree
    front = np.arange(*tree.level_offsets[:2])
    for _ in range(2):
        refine = front[(rng.random(len(front)) < p_refine) & (tree.tet_children[front, 0] >= 0)]
        front = np.concatenate([np.setdiff1d(front, refine), tree.tet_children[refine].reshape(-1)])
    return np.sort(front).astype(np.int32)


def _layout_numpy(m, front_tets, fixed_mask, rate):
    """Build the layout with numpy (build_layout's earlier form): the reference for its kernels."""
    tree = m.tree
    V = len(m.rest_positions)
    mat = m.material_index[front_tets].astype(np.int64)
    order = np.lexsort((front_tets, mat, front_tets // F._WINDOW, rate))
    front_tets, rate = front_tets[order], rate[order]
    n_rates = int(rate.max(initial=0)) + 1
    rate_offsets = np.searchsorted(rate, np.arange(n_rates + 1)).astype(np.int64)
    corners = m.tets[front_tets].reshape(-1)
    active, first = np.unique(corners, return_index=True)
    by_use = np.argsort(first, kind="stable")
    active, first = active[by_use].astype(np.int32), first[by_use]
    vrate = np.zeros(V, dtype=np.int64)
    vrate[active] = rate[first // 4]
    on_front = np.zeros(V, dtype=bool)
    on_front[active] = True
    covered = np.zeros(V, dtype=bool)
    for t in front_tets:
        covered[m.boundary_vertices[m.boundary_ptr[t]:m.boundary_ptr[t + 1]]] = True
    hanging = np.flatnonzero(covered & on_front)
    hanging = hanging[np.argsort(tree.vertex_level[hanging], kind="stable")]
    edge = tree.vertex_parent_edge[hanging]
    assert on_front[edge].all()
    hl = tree.vertex_level[hanging]
    for lev in np.unique(hl)[::-1]:
        sel = hl == lev
        for k in (0, 1):
            np.minimum.at(vrate, edge[sel, k], vrate[hanging[sel]])
    active = active[np.argsort(vrate[active], kind="stable")]
    vert_rate = vrate[active]
    local_of = np.full(V, -1, dtype=np.int32)
    local_of[active] = np.arange(len(active), dtype=np.int32)
    local_tets = local_of[m.tets[front_tets]]
    mass = np.bincount(local_tets.reshape(-1), weights=np.repeat(m.lumped_mass[front_tets], 4),
                       minlength=len(active)).astype(np.float64)  # float also when empty
    ends, hang = local_of[edge], local_of[hanging]
    for k in range(len(hang) - 1, -1, -1):
        mass[ends[k]] += 0.5 * mass[hang[k]]
        mass[hang[k]] = 0.0
    fixed = fixed_mask[active]
    # a fixed vertex does not hang (its mass went to the edge ends all the same)
    keep = ~fixed[hang]
    hang, ends = hang[keep], ends[keep]
    is_hang = np.zeros(len(active), dtype=bool)
    is_hang[hang] = True
    free = ~is_hang & ~fixed
    return dict(front_tets=front_tets, rate_offsets=rate_offsets,
                vert_offsets=np.searchsorted(vert_rate, np.arange(n_rates + 1)).astype(np.int64),
                vert_rate=vert_rate.astype(np.int8), active=active, local_of=local_of, local_tets=local_tets,
                tet_mat=m.material_index[front_tets], rest=m.rest_positions[active],
                rest_shape=m.rest_shape[front_tets], hang=hang.astype(np.int32),
                hang_a=ends[:, 0].astype(np.int32), hang_b=ends[:, 1].astype(np.int32), mass=mass,
                inv_mass=np.where(free, 1.0 / np.where(mass > 0, mass, 1.0), 0.0), free=free, fixed=fixed)


def _assert_same(got, want):
    for name, value in want.items():
        have = getattr(got, name)
        assert have.dtype == value.dtype and have.shape == value.shape, name
        np.testing.assert_array_equal(have, value, err_msg=name)


def test_layout_kernel_gives_the_numpy_layout(layered_bar):
    """Random mixed fronts, rates, fixed sets (sorted and shuffled input), one class and an empty front."""
    m = layered_bar
    rng = np.random.default_rng(11)
    V = len(m.rest_positions)
    seen_hanging_levels = set()
    for trial in range(12):
        front = _mixed_front(m, rng)
        rate = rng.integers(0, 4, len(front)) if trial % 3 else np.zeros(len(front), dtype=np.int64)
        fixed = rng.random(V) < (0.0 if trial % 4 == 0 else 0.2)
        if trial % 2:
            perm = rng.permutation(len(front))  # restore() hands a front in layout order, not sorted
            front, rate = front[perm], rate[perm]
        want = _layout_numpy(m, front, fixed, rate.astype(np.int64))
        _assert_same(F.build_layout(m, front, fixed, rate), want)
        seen_hanging_levels |= set(m.tree.vertex_level[want["active"][want["hang"]]].tolist())
    assert seen_hanging_levels == {1, 2}  # hanging vertices of both finer levels, classes handed down twice
    empty = np.zeros(0, dtype=np.int32)
    _assert_same(F.build_layout(m, empty, np.zeros(V, dtype=bool)),
                 _layout_numpy(m, empty, np.zeros(V, dtype=bool), np.zeros(0, dtype=np.int64)))


def test_a_broken_cut_is_flagged(layered_bar):
    """A hanging vertex whose parent edge ends off the front (an invalid cut) is flagged, a valid cut is not."""
    m = layered_bar
    tree = m.tree
    front = _mixed_front(m, np.random.default_rng(15))
    lay = F.build_layout(m, front, np.zeros(len(m.rest_positions), dtype=bool))
    assert len(lay.hang)
    off = np.flatnonzero(lay.local_of < 0)[0]
    for edge, broken in ((tree.vertex_parent_edge, False), (tree.vertex_parent_edge.copy(), True)):
        edge[lay.active[lay.hang[0]], 1] = off if broken else edge[lay.active[lay.hang[0]], 1]
        out = F._layout_arrays(m.tets, front, np.zeros(len(front), dtype=np.int64), np.arange(len(front)),
                               len(m.rest_positions), m.boundary_ptr, m.boundary_vertices, tree.vertex_level, edge,
                               m.lumped_mass, m.rest_shape)
        assert out[-1] == broken


def test_counting_sorts_give_argsort_and_lexsort(layered_bar):
    """_stable_by_key is a stable argsort with searchsorted starts; _bucket_order a lexsort; unsorted ids refused."""
    rng = np.random.default_rng(12)
    for n, n_keys in ((0, 1), (1, 1), (500, 1), (500, 7), (3000, 300)):
        keys = rng.integers(0, n_keys, n)
        order, starts = F._stable_by_key(keys, n_keys)
        np.testing.assert_array_equal(order, np.argsort(keys, kind="stable"))
        np.testing.assert_array_equal(starts, np.searchsorted(keys[order], np.arange(n_keys + 1)))
    m = layered_bar
    front = _mixed_front(m, rng)
    mat = m.material_index[front]
    rate = rng.integers(0, 3, len(front))
    want = np.lexsort((front, mat, front // F._WINDOW, rate))
    ok, order = F._bucket_order(front, mat, rate, len(m.tets) // F._WINDOW + 1, len(m.C_table))
    assert ok
    np.testing.assert_array_equal(order, want)
    np.testing.assert_array_equal(F._layout_order(front, mat, rate, len(m.tets), len(m.C_table)), want)
    assert not F._bucket_order(front[::-1].copy(), mat[::-1].copy(), rate, 1, len(m.C_table))[0]
    # with a window of 1: ids past the window of 2048 order within their class
    ids = np.sort(rng.choice(10000, 700, replace=False)).astype(np.int32)
    mat, rate = rng.integers(0, 3, 700).astype(np.int32), rng.integers(0, 2, 700)
    np.testing.assert_array_equal(F._layout_order(ids, mat, rate, 10000, 3),
                                  np.lexsort((ids, mat, ids // F._WINDOW, rate)))


def _front_index_numpy(m, front_tets):
    """Return pos_of, level, is_leaf and candidates of front_index, in numpy (its earlier form)."""
    tree = m.tree
    T = len(m.tets)
    pos_of = np.full(T, -1, dtype=np.int32)
    pos_of[front_tets] = np.arange(len(front_tets), dtype=np.int32)
    parents = tree.tet_parent[front_tets]
    cand = np.flatnonzero(np.bincount(parents[parents >= 0], minlength=T) == 8).astype(np.int32)
    return pos_of, tree.tet_level[front_tets], tree.tet_children[front_tets, 0] < 0, cand


def _front_owner_numpy(m, front_tets):
    tree = m.tree
    owner = np.full(len(m.tets), -1, dtype=np.int32)
    owner[front_tets] = front_tets
    offs = tree.level_offsets
    for lev in range(1, tree.n_levels):
        lo, hi = offs[lev], offs[lev + 1]
        owner[lo:hi] = np.where(owner[lo:hi] >= 0, owner[lo:hi], owner[tree.tet_parent[lo:hi]])
    return owner


def test_front_index_and_owner_kernels_give_the_numpy_answer(layered_bar):
    """Mixed fronts (shuffled too), the coarsest and the finest level, and an empty front."""
    m = layered_bar
    tree = m.tree
    rng = np.random.default_rng(13)
    fronts = [_mixed_front(m, rng, p) for p in (0.3, 0.6, 0.9)]
    fronts += [rng.permutation(fronts[1]), np.arange(*tree.level_offsets[:2]).astype(np.int32),
               np.arange(*tree.level_offsets[-2:]).astype(np.int32), np.zeros(0, dtype=np.int32)]
    n_cand = 0
    for front in fronts:
        index = F.front_index(m, front)
        pos_of, level, is_leaf, cand = _front_index_numpy(m, front)
        for got, want in ((index.pos_of, pos_of), (index.level, level), (index.is_leaf, is_leaf), (index.cand, cand),
                          (index.kids, tree.tet_children[cand]), (index.cand_range, tree.valid_range[cand]),
                          (index.fine, tree.tet_fine_vertices[cand])):
            assert got.dtype == want.dtype and got.shape == want.shape
            np.testing.assert_array_equal(got, want)
        n_cand += len(cand)
        owner = F.front_owner(m, front)
        assert owner.dtype == np.int32
        np.testing.assert_array_equal(owner, _front_owner_numpy(m, front))
    assert n_cand > 0


def test_rate_classes_packed_sort_gives_the_argsort_answer():
    """The packed-key path and the argsort path (non-finite steps take it) pick the same step and classes."""
    rng = np.random.default_rng(14)
    for n, cap in ((1, 3), (7, 0), (400, 3), (400, 6), (2000, 2)):
        dt = rng.choice([1e-4, 1.3e-4, 2.2e-4, 3e-4, 7e-4], n) * (1 + 1e-3 * rng.integers(0, 3, n))
        out = []
        for packed in (True, False):
            below, fold, gain, keys = np.empty(n, dtype=np.int64), np.empty(n), np.empty(n), np.empty(n, dtype=np.int64)
            dt_min, total, ok = F._rate_folds(dt, cap, below, fold, gain, keys)
            assert ok
            rate = np.empty(n, dtype=np.int64)
            by_fold = np.sort(keys) if packed else np.argsort(-fold)
            out.append((F._rate_pick(dt_min, total, cap, below, fold, gain, by_fold, packed, rate), rate))
        assert out[0][0] == out[1][0] and np.array_equal(out[0][1], out[1][1])
        np.testing.assert_array_equal(((np.sort(keys) >> 11) + F._FOLD_ONE).view(np.float64), np.sort(fold))
    for bad in (np.inf, np.nan):
        dt = np.array([1e-4, bad, 3e-4])
        below, fold, gain, keys = np.empty(3, dtype=np.int64), np.empty(3), np.empty(3), np.empty(3, dtype=np.int64)
        assert not F._rate_folds(dt, 3, below, fold, gain, keys)[2]
        F.rate_classes(dt, 8)  # the argsort path: no error


def test_vertex_changes_and_midpoints_give_the_numpy_answer(layered_bar):
    """Leaving and joining vertices of switches between random fronts, the midpoint placement, the stable steps."""
    m = layered_bar
    tree = m.tree
    rng = np.random.default_rng(16)
    V = len(m.rest_positions)
    fronts = [_mixed_front(m, rng, p) for p in (0.2, 0.7, 0.9)] + [np.arange(*tree.level_offsets[:2]).astype(np.int32)]
    n_join = n_leave = 0
    for old, new in zip(fronts, fronts[1:] + fronts[:1]):
        lay = F.build_layout(m, old, np.zeros(V, dtype=bool))
        leaving, joining = F.vertex_changes(m.tets, new, lay.active, lay.local_of, tree.vertex_level)
        now = np.zeros(V, dtype=bool)
        now[m.tets[new]] = True
        want_join = np.flatnonzero(now & (lay.local_of < 0))
        want_join = want_join[np.argsort(tree.vertex_level[want_join], kind="stable")]
        np.testing.assert_array_equal(leaving, lay.active[~now[lay.active]])
        np.testing.assert_array_equal(joining, want_join)
        n_join, n_leave = n_join + len(joining), n_leave + len(leaving)
        # placed in order (coarsest first) = placed level by level with numpy
        x, v = rng.standard_normal((V, 3)), rng.standard_normal((V, 3))
        want_x, want_v = x.copy(), v.copy()
        levels = tree.vertex_level[joining]
        for lev in np.unique(levels):
            ids = joining[levels == lev]
            a, b = tree.vertex_parent_edge[ids, 0], tree.vertex_parent_edge[ids, 1]
            want_x[ids] = 0.5 * (want_x[a] + want_x[b])
            want_v[ids] = 0.5 * (want_v[a] + want_v[b])
        F.place_at_midpoints(x, v, joining, tree.vertex_parent_edge)
        np.testing.assert_array_equal(x, want_x)
        np.testing.assert_array_equal(v, want_v)
    assert n_join > 0 and n_leave > 0 and len(np.unique(tree.vertex_level[joining])) > 1
    empty = np.zeros(0, dtype=np.int32)
    leaving, joining = F.vertex_changes(m.tets, empty, empty, np.full(V, -1, dtype=np.int32), tree.vertex_level)
    assert len(leaving) == len(joining) == 0
    ids = rng.integers(0, len(m.tets), 300)
    for beta, cfl in ((0.0, 0.5), (3e-3, 0.9)):
        omega = 2.0 * m.wave_speed[ids] / m.min_altitude[ids]
        zeta = 0.5 * beta * omega
        want = cfl * ((2.0 / omega) * (np.sqrt(1.0 + zeta ** 2) - zeta))
        np.testing.assert_array_equal(F.stable_steps(m, ids, beta, cfl), want)
        np.testing.assert_array_equal(F.stable_steps(m, ids.astype(np.int32)[:0], beta, cfl), want[:0])


def _update_front_numpy(m, front_tets, front_strain, positions, cfg, force_refine=None, may_coarsen=None,
                        residual=None):
    """Return (front, refined, coarsened) of update_front in its earlier form (numpy around the per-piece kernels)."""
    tree = m.tree
    T = len(m.tets)
    pos_of, level, is_leaf, cand = _front_index_numpy(m, front_tets)
    eps = np.ascontiguousarray(front_strain, dtype=np.float64)
    vr = tree.valid_range[front_tets]
    out_of_range = np.any((eps <= vr[:, :, 0]) | (eps >= vr[:, :, 1]), axis=1)
    by_residual = cfg.indicator == "residual"
    traction = cfg.indicator == "traction"
    if by_residual:
        indicator, size_weight, threshold = np.array(residual, dtype=np.float64), np.ones(m.n_levels), cfg.residual_tol
    else:
        q = np.ascontiguousarray(F.jump_measure(m, front_tets, eps, cfg.indicator))
        size = np.sqrt((q ** 2).sum(axis=1))
        largest = (size / m.tet_modulus[front_tets] if traction else size).max(initial=0.0)
        scale = largest if not cfg.strain_floor > largest else cfg.strain_floor
        normals = F._face_normals(m, front_tets) if traction else np.empty((0, 4, 3))
        indicator = np.zeros(len(front_tets))
        F._face_jump_indicator(front_tets, q, pos_of, F.front_owner(m, front_tets), m.face_neighbors, normals,
                               m.tet_modulus, traction, scale, indicator)
        size_weight = 2.0 ** (-cfg.size_exponent * np.arange(m.n_levels))
        threshold = cfg.T3
    trusted = F.trusted_tets(m, cfg.max_bounds_gap)
    indicator = indicator * size_weight[level]
    forced = np.zeros(len(front_tets), dtype=bool) if force_refine is None else force_refine
    refine = (out_of_range | (indicator > threshold) | ~trusted[front_tets] | forced) & ~is_leaf
    coarsen = np.zeros(0, dtype=np.int32)
    if len(cand):
        kids = tree.tet_children[cand]
        eps_parent = F.tet_strain(m, cand, positions)
        pr = tree.valid_range[cand] * cfg.coarsen_hysteresis
        in_range = np.all((eps_parent > pr[:, :, 0]) & (eps_parent < pr[:, :, 1]), axis=1)
        w_parent = size_weight[tree.tet_level[cand]]
        w_kids = size_weight[tree.tet_level[kids[:, 0]]]
        kid_rows = pos_of[kids]
        kid_indicator = indicator[kid_rows].max(axis=1) / w_kids * w_parent
        limit = cfg.coarsen_indicator * threshold
        if by_residual:
            kid_jump = np.zeros(len(cand))
        else:
            q_parent = F.jump_measure(m, cand, eps_parent, cfg.indicator)
            kid_jump = F._child_jumps(np.ascontiguousarray(q_parent), cand, q, pos_of, kids, m.tet_modulus,
                                      traction) / scale * w_parent
        corners = positions[tree.tet_fine_vertices[cand, :4]]
        straight = 0.5 * (corners[:, F._EDGE_A] + corners[:, F._EDGE_B])
        bend = np.sqrt(((positions[tree.tet_fine_vertices[cand, 4:]] - straight) ** 2).sum(axis=2)).max(axis=1)
        bend_tol = min(cfg.coarsen_midpoint_tol, limit) if by_residual else cfg.coarsen_midpoint_tol
        ok = (in_range & (kid_jump < limit) & (kid_indicator < limit) & (bend <= bend_tol * m.body_size)
              & ~refine[kid_rows].any(axis=1) & trusted[cand])
        if may_coarsen is not None:
            ok &= may_coarsen[cand]
        coarsen = cand[ok]
    if not refine.any() and (len(coarsen) == 0 or 7 * len(coarsen) < cfg.coarsen_batch * len(front_tets)):
        return front_tets, 0, 0
    keep = ~refine
    gone = np.zeros(T, dtype=bool)
    gone[tree.tet_children[coarsen].reshape(-1)] = True
    keep &= ~gone[front_tets]
    new_front = np.concatenate([front_tets[keep], tree.tet_children[front_tets[refine]].reshape(-1), coarsen])
    return np.sort(new_front).astype(np.int32), int(refine.sum()), len(coarsen)


@pytest.mark.parametrize("indicator", ["strain", "traction", "residual"])
def test_update_front_kernels_give_the_numpy_answer(layered_bar, indicator):
    """Random deformations of mixed fronts, NaN strains and positions, forced refinement and dwell vetoes."""
    from tet_adaptive_ros.sim.config import sim_config_from_dict

    m = layered_bar
    tree = m.tree
    rng = np.random.default_rng(17)
    n_ref = n_coarse = 0
    fronts = [_mixed_front(m, rng, p) for p in (0.3, 0.8)]
    fronts += [rng.permutation(fronts[1]), np.arange(*tree.level_offsets[-2:]).astype(np.int32)]  # all leaves
    for case in range(24):
        front = fronts[case % len(fronts)]
        noise = (0.0, 1e-6, 1e-4, 3e-3)[case % 4]
        cfg = sim_config_from_dict({"switching": {"indicator": indicator, "T3": (0.02, 0.1, 0.5)[case % 3],
                                                  "max_bounds_gap": (1e6, 0.05)[case % 2],
                                                  "strain_floor": (0.0, 1e-3)[(case // 2) % 2],
                                                  "residual_tol": 1e-3,
                                                  "coarsen_batch": (0.0, 0.03, 1.0)[(case // 2) % 3]}})
        pos = m.rest_positions * [1.0 + 1e-3 * (case % 5), 1.0, 1.0]
        pos = pos + rng.normal(scale=noise, size=pos.shape)
        strain = F.tet_strain(m, front, pos)
        if case % 6 == 5:
            strain[rng.integers(len(front))] = np.nan
            pos[rng.integers(len(pos))] = np.nan
        res_ind = rng.random(len(front)) * 2e-3 * (case % 3 == 0) if indicator == "residual" else None
        force = rng.random(len(front)) < 0.05 if case % 4 == 1 else None
        refined_at = rng.integers(-20, 11, len(m.tets))
        may = 10 - refined_at >= 5 if case % 3 == 2 else None
        want = _update_front_numpy(m, front, strain, pos, cfg, force, may, res_ind)
        args = dict(force_refine=force, residual=res_ind)
        dwell = (refined_at, 10, 5) if may is not None else None
        for extra in (dict(dwell=dwell), dict(dwell=dwell, index=F.front_index(m, front))):
            got = F.update_front(m, front, strain, pos, cfg, **args, **extra)
            assert got.front_tets.dtype == np.int32
            np.testing.assert_array_equal(got.front_tets, want[0])
            assert (got.refined, got.coarsened) == want[1:]
        n_ref, n_coarse = n_ref + want[1], n_coarse + want[2]
    assert n_ref > 0 and n_coarse > 0
    empty = np.zeros(0, dtype=np.int32)
    cfg = sim_config_from_dict({"switching": {"indicator": indicator}})
    got = F.update_front(m, empty, np.zeros((0, 6)), m.rest_positions, cfg, residual=np.zeros(0))
    assert len(got.front_tets) == got.refined == got.coarsened == 0


def test_mark_refined_gives_the_numpy_answer(layered_bar):
    """Parents of the tets new on the next front that were on this one get the frame; nothing else changes."""
    m = layered_bar
    tree = m.tree
    rng = np.random.default_rng(18)
    fronts = [_mixed_front(m, rng, p) for p in (0.2, 0.6, 0.9)] + [np.arange(*tree.level_offsets[:2]).astype(np.int32)]
    for old, new in zip(fronts, fronts[1:] + fronts[:1]):
        was = np.zeros(len(m.tets), dtype=bool)
        was[old] = True
        fresh = new[~was[new]]
        parents = tree.tet_parent[fresh]
        parents = parents[parents >= 0]
        want = rng.integers(-5, 5, len(m.tets))
        got = want.copy()
        want[parents[was[parents]]] = 7
        F.mark_refined(new, F.front_index(m, old).pos_of, tree.tet_parent, got, 7)
        np.testing.assert_array_equal(got, want)


def _handle_node_weights_numpy(model, front_owner_of, vertex_ids, vertex_weights, local_of):
    leaf = model.vertex_leaf_tet[vertex_ids]
    owner = front_owner_of[leaf]
    X = model.rest_positions
    corners = model.tets[owner]
    lam = np.einsum("kij,kj->ki", model.Dm_inv[owner], X[vertex_ids] - X[corners[:, 0]])
    bary = np.clip(np.concatenate([1.0 - lam.sum(axis=1, keepdims=True), lam], axis=1), 0.0, None)
    bary /= bary.sum(axis=1, keepdims=True)
    local = local_of[corners].reshape(-1)
    w = np.bincount(local, weights=(bary * vertex_weights[:, None]).reshape(-1), minlength=local_of.max() + 1)
    nodes = np.flatnonzero(w > 0)
    return nodes, w[nodes]


def test_handle_node_weights_kernel_gives_the_numpy_answer(layered_bar):
    """Handles of random vertex sets on mixed fronts, all leaves and level 0; NaN and zero weights; no vertices."""
    from tet_adaptive_ros.sim.loads import handle_node_weights

    m = layered_bar
    tree = m.tree
    rng = np.random.default_rng(19)
    V = len(m.rest_positions)
    fronts = [_mixed_front(m, rng, p) for p in (0.3, 0.8)]
    fronts += [np.arange(*tree.level_offsets[i:i + 2]).astype(np.int32) for i in (tree.n_levels - 1, 0)]
    for front in fronts:
        owner = F.front_owner(m, front)
        local_of = F.build_layout(m, front, np.zeros(V, dtype=bool)).local_of
        for k in (0, 1, 30, V):
            ids = np.sort(rng.choice(V, k, replace=False))
            weights = m.vertex_leaf_mass[ids] * rng.choice([0.0, 1.0, 3.0], k)
            if k > 2:
                weights[1] = np.nan
            got = handle_node_weights(m, owner, ids, weights, local_of)
            want = _handle_node_weights_numpy(m, owner, ids, weights, local_of)
            for a, b in zip(got, want):
                assert a.dtype == b.dtype or k == 0  # numpy's bincount of no entries is int64: float64 now
                np.testing.assert_array_equal(a, b)


def test_layout_strain_gives_tet_strain(layered_bar):
    """The strains read through a layout's compact corners are tet_strain's over the pool, bit for bit (NaN too)."""
    m = layered_bar
    rng = np.random.default_rng(20)
    V = len(m.rest_positions)
    for front in [_mixed_front(m, rng, p) for p in (0.3, 0.8)] + [np.zeros(0, dtype=np.int32)]:
        lay = F.build_layout(m, front, np.zeros(V, dtype=bool))
        pos = m.rest_positions + rng.normal(scale=1e-2, size=(V, 3))
        pos[rng.integers(V)] = np.nan
        got = F.layout_strain(m, lay, np.take(pos, lay.active, axis=0))
        np.testing.assert_array_equal(got, F.tet_strain(m, lay.front_tets, pos))


def test_a_fixed_vertex_never_hangs_and_stays_at_rest():
    """A front whose fixed region ends inside a coarse tet's edge: the fixed midpoint does not hang, nor move."""
    tree = bar_tree(0.3)
    X = tree.rest_positions
    fixed = [{"box": {"min": [-1, -1, -1], "max": [0.03, 1, 1]}}]   # the wall and the first cell's midpoints
    sim = Simulator(tree, sim_config_from_dict({"mode": "level", "level": 0, "fixed": fixed,
                                                "gravity": [0.0, 0.0, -9.81]}))
    level0 = np.arange(tree.level_offsets[0], tree.level_offsets[1])
    first = level0[X[tree.tets[level0]][:, :, 0].max(axis=1) < 0.051]           # the tets of the first cell
    front = np.concatenate([np.setdiff1d(level0, first[:1]), tree.tet_children[first[0]]])
    sim.set_front(front)
    lay = sim.layout
    assert len(lay.hang) and not sim.fixed[lay.active[lay.hang]].any()
    held = lay.active[lay.fixed]
    assert (X[held, 0] > 0.02).any()                                              # midpoints beside a free end
    for _ in range(30):
        sim.step(1.0 / 60.0)
    x = sim.vertex_positions()
    assert np.array_equal(x[held], X[held]) and (np.abs(x - X).max() > 1e-5)
