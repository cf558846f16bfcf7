"""The Simulator's run-time API the node leans on: handles made at run time, fronts, reset, outputs."""

import numpy as np
import pytest

from tet_adaptive_ros.errors import InputError
from tet_adaptive_ros.sim import Simulator

from test_sim import WALL, _mixed_front, box_tree

TIP = {"name": "tip", "shape": "sphere", "center": [0.4, 0.05, 0.05], "radius": 0.03}


@pytest.fixture(scope="module")
def tree_l1():
    return box_tree()


def _sim(tree, **cfg):
    return Simulator(tree, dict({"mode": "adaptive", "fixed": WALL, "gravity": [0, 0, 0],
                                 "damping": {"mass": 20.0}, "handles": [TIP]}, **cfg))


def _tip_vertices(sim):
    return np.flatnonzero(sim.model.rest_positions[:, 0] > 0.4 - 1e-9)


def test_runtime_handle_acts_like_a_scene_handle(tree_l1):
    scene = _sim(tree_l1)
    runtime = _sim(tree_l1, handles=[])
    runtime.add_handle("poke", vertices=scene.handle_vertices("tip"))
    assert np.array_equal(runtime.handle_vertices("poke"), scene.handle_vertices("tip"))
    scene.set_handle_force("tip", force=[0, 0, -1.0])
    runtime.set_handle_force("poke", force=[0, 0, -1.0])
    for _ in range(10):
        a, b = scene.step(1 / 60), runtime.step(1 / 60)
        assert a.substeps == b.substeps
    # same vertices, same load: bitwise the same motion
    assert np.array_equal(scene.vertex_positions(), runtime.vertex_positions())
    ids = runtime.handle_vertices("poke")
    assert (runtime.vertex_positions()[ids, 2] - tree_l1.rest_positions[ids, 2]).mean() < -1e-5


def test_add_handle_with_region_and_initial_force(tree_l1):
    from tet_adaptive_ros.material import stiffness_from_dict

    region = stiffness_from_dict({"kind": "regions", "regions": [dict(TIP, youngs=1.0)]})._regions[0]
    sim = _sim(tree_l1, handles=[])
    sim.add_handle("grab", region=region, force=[0, 1.0, 0])
    ref = _sim(tree_l1)
    assert np.array_equal(sim.handle_vertices("grab"), ref.handle_vertices("tip"))
    for _ in range(10):
        sim.step(1 / 60)
    ids = sim.handle_vertices("grab")
    assert (sim.vertex_positions()[ids, 1] - tree_l1.rest_positions[ids, 1]).mean() > 1e-5


def test_remove_handle_stops_its_load_and_scene_handles_stay(tree_l1):
    sim = _sim(tree_l1)
    sim.add_handle("poke", vertices=_tip_vertices(sim), force=[0, 0, -2.0])
    sim.step(1 / 60)
    sim.remove_handle("poke")
    assert "poke" not in sim.handle_names and sim.handle_names == ["tip"]
    free = _sim(tree_l1)
    # with no load the stepped body only rings: after the removal it carries no external force
    snap = sim.snapshot()
    free.restore(snap)
    sim.step(1 / 60)
    free.step(1 / 60)
    assert np.array_equal(sim.vertex_positions(), free.vertex_positions())
    with pytest.raises(InputError, match="belongs to the scene"):
        sim.remove_handle("tip")
    with pytest.raises(InputError, match="no handle named"):
        sim.remove_handle("poke")


@pytest.mark.parametrize("kwargs, message", [
    ({"vertices": []}, "holds no vertex"),
    ({"vertices": [10 ** 9]}, "vertex ids must lie"),
    ({}, "give vertices or a region"),
])
def test_add_handle_rejects_bad_sets(tree_l1, kwargs, message):
    sim = _sim(tree_l1)
    with pytest.raises(InputError, match=message):
        sim.add_handle("bad", **kwargs)
    with pytest.raises(InputError, match="exists already"):
        sim.add_handle("tip", vertices=[0])
    assert sim.handle_names == ["tip"]


def test_snapshot_restore_carries_runtime_handles(tree_l1):
    a = _sim(tree_l1)
    a.add_handle("poke", vertices=_tip_vertices(a), force=[0, 0, -1.0])
    a.step(1 / 60)
    snap = a.snapshot()
    b = _sim(tree_l1)
    b.restore(snap)
    assert b.handle_names == ["poke", "tip"]
    for _ in range(5):
        a.step(1 / 60)
        b.step(1 / 60)
    assert np.array_equal(a.vertex_positions(), b.vertex_positions())


def test_reset_returns_to_the_initial_state_bitwise(tree_l1):
    sim = _sim(tree_l1, gravity=[0, 0, -9.81])
    fresh = _sim(tree_l1, gravity=[0, 0, -9.81])
    first = [fresh.step(1 / 60).as_dict() for _ in range(5)]
    sim.add_handle("poke", vertices=_tip_vertices(sim), force=[0, 0, -1.0])
    sim.set_handle_force("tip", force=[0, 3.0, 0])
    for _ in range(20):
        sim.step(1 / 60)
    sim.reset()
    assert sim.time == 0.0 and sim.frame == 0 and sim.handle_names == ["tip"]
    np.testing.assert_allclose(sim.vertex_positions(), tree_l1.rest_positions, rtol=0, atol=1e-15)
    again = [sim.step(1 / 60).as_dict() for _ in range(5)]
    for a, b in zip(first, again):
        for key in ("tets_per_level", "substeps", "max_strain", "refinements", "coarsenings"):
            assert a[key] == b[key]
    assert np.array_equal(sim.vertex_positions(), fresh.vertex_positions())


def test_set_front_pins_and_validates(tree_l1):
    sim = Simulator(tree_l1, {"mode": "level", "level": 0, "fixed": WALL})
    sim.set_front(_mixed_front(tree_l1))
    assert len(sim.layout.hang) > 0
    sim.step(1 / 60)
    assert np.array_equal(np.sort(sim.front_tets), _mixed_front(tree_l1))  # pinned: no switching
    base = np.arange(*tree_l1.level_offsets[0:2])
    with pytest.raises(InputError, match="exactly once"):
        sim.set_front(np.concatenate([base, tree_l1.tet_children[base[0]]]))  # a tet and its children
    with pytest.raises(InputError, match="exactly once"):
        sim.set_front(base[1:])  # a gap
    with pytest.raises(InputError, match="must lie"):
        sim.set_front([-1])


def test_strain_output_survives_a_front_change(tree_l1):
    sim = _sim(tree_l1, gravity=[0, 0, -9.81])
    for _ in range(10):
        sim.step(1 / 60)
    before = sim.render_fields()["strain"]
    assert before.max() > 0
    # refine everything: the strain field must describe the same deformation, not read zeros
    sim.set_front(np.arange(*tree_l1.level_offsets[1:3]).astype(np.int32))
    after = sim.render_fields()["strain"]
    assert after.max() > 0.5 * before.max()
    assert np.corrcoef(before, after)[0, 1] > 0.8


def test_vertex_positions_is_a_copy_and_places_every_vertex(tree_l1):
    sim = _sim(tree_l1, gravity=[0, 0, -9.81])
    for _ in range(10):
        sim.step(1 / 60)
    x = sim.vertex_positions()
    x[:] = 0.0
    assert not np.array_equal(sim.vertex_positions(), x)  # the caller's copy is the caller's
    # a level-0 front: the finer vertices are placed on their tets, as the render mesh is
    coarse = Simulator(tree_l1, {"mode": "level", "level": 0, "fixed": WALL})
    for _ in range(10):
        coarse.step(1 / 60)
    x = coarse.vertex_positions()
    tree = coarse.model.tree
    mids = np.flatnonzero(tree.vertex_level == 1)
    a, b = tree.vertex_parent_edge[mids].T
    np.testing.assert_allclose(x[mids], 0.5 * (x[a] + x[b]), atol=1e-12)
    assert np.all(x[:, 2] <= tree.rest_positions[:, 2] + 1e-12)


def test_set_state_keeps_hanging_vertices_on_their_edges(tree_l1):
    sim = Simulator(tree_l1, {"mode": "level", "level": 0, "gravity": [0, 0, 0]})
    sim.set_front(_mixed_front(tree_l1))
    rng = np.random.default_rng(3)
    x = sim.vertex_positions()
    sim.set_state(positions=x + rng.normal(scale=1e-3, size=x.shape),
                  velocities=rng.normal(size=x.shape))
    lay = sim.layout
    got = sim.vertex_positions()[lay.active]
    np.testing.assert_allclose(got[lay.hang], 0.5 * (got[lay.hang_a] + got[lay.hang_b]), atol=1e-15)
    with pytest.raises(InputError, match="finite array"):
        sim.set_state(velocities=np.full(x.shape, np.nan))


def test_explicit_kernel_arguments_step_a_frame_as_step_does(tree_l1):
    """One call of the kernel with the public arguments is bitwise the frame step() takes, and touches nothing.

    On a mixed front (rate classes, hanging vertices), with gravity and a kick: what kernel tests and
    benchmarks call instead of the simulator's private buffers.
    """
    from tet_adaptive_ros.sim import kernels

    sim = Simulator(tree_l1, {"mode": "level", "fixed": WALL, "damping": {"kelvin_voigt": 1e-3}})
    sim.set_front(_mixed_front(tree_l1))
    assert len(sim.layout.hang) and len(sim.layout.rate_offsets) > 2
    free = sim.layout.free
    sim.front_velocities[free] = np.random.default_rng(3).normal(scale=0.05, size=(int(free.sum()), 3))
    sim.step(1 / 60)  # a deformed, moving start
    x0, v0 = sim.front_positions.copy(), sim.front_velocities.copy()
    n_sub = sim.fine_substeps(1 / 60)
    args = sim.explicit_kernel_arguments(n_sub, 1 / 60 / n_sub)
    assert list(args) == list(kernels.advance.py_func.__code__.co_varnames[:len(args)])
    done, _ = kernels.advance(*args.values())
    assert done == n_sub
    assert np.array_equal(sim.front_positions, x0) and np.array_equal(sim.front_velocities, v0)  # copies
    st = sim.step(1 / 60)
    assert st.substeps == n_sub
    assert np.array_equal(sim.front_positions, args["x"]) and np.array_equal(sim.front_velocities, args["v"])
    assert not args["fbuf"].any()  # the kernel leaves its buffers zero
    # the front state is the simulator's own (a view): a velocity written there is stepped
    assert sim.front_positions is sim.front_positions and not np.shares_memory(args["x"], sim.front_positions)


@pytest.mark.parametrize("mode", ["level", "finest", "adaptive"])
def test_positions_and_velocities_are_current_and_read_only(tree_l1, mode):
    # in level and finest modes no front change syncs the pool: sim.positions stayed at rest
    sim = _sim(tree_l1, mode=mode, level=0, gravity=[0, 0, -9.81])
    for _ in range(10):
        sim.step(1 / 60)
    active = sim.layout.active
    assert np.abs(sim.positions[active] - tree_l1.rest_positions[active]).max() > 1e-5
    assert np.array_equal(sim.positions[active], sim.vertex_positions()[active])
    assert np.array_equal(sim.velocities[active], sim.vertex_velocities()[active])
    assert np.array_equal(sim.positions[active], sim.front_positions)
    with pytest.raises(ValueError):  # writing into it would not reach the stepped state: set_state does
        sim.positions[0, 0] = 1.0
    with pytest.raises(ValueError):
        sim.velocities[0, 0] = 1.0


def _stepped_twin(tree, frames):
    sim = _sim(tree, gravity=[0, 0, -9.81])
    for _ in range(frames):
        sim.step(1 / 60)
    return sim


def test_restore_refuses_another_bodys_snapshot_and_keeps_its_own_state(tree_l1):
    from tet_adaptive_ros.record.state import snapshot_from_bytes, snapshot_to_bytes

    other = Simulator(box_tree(cells=(2, 1, 1), levels=1), {"mode": "adaptive", "fixed": WALL})
    other.step(1 / 60)
    foreign = other.snapshot()
    sim, twin = _stepped_twin(tree_l1, 3), _stepped_twin(tree_l1, 3)
    with pytest.raises(InputError, match="another body"):
        sim.restore(foreign)
    with pytest.raises(InputError, match="another body"):  # through a recording's state attachment too
        sim.restore(snapshot_from_bytes(snapshot_to_bytes(foreign)))
    anonymous = {k: v for k, v in foreign.items() if k != "body"}  # a snapshot without its body's hash
    with pytest.raises(InputError, match="a snapshot of another body"):
        sim.restore(anonymous)
    with pytest.raises(InputError, match="not a Simulator.snapshot"):
        sim.restore({"positions": sim.positions})
    own = sim.snapshot()
    bad_front = dict(own, front_tets=own["front_tets"][:-1])
    with pytest.raises(InputError, match="cover every leaf"):
        sim.restore(bad_front)
    # nothing was changed by the refused restores: it steps on bitwise as its twin
    for _ in range(3):
        sim.step(1 / 60)
        twin.step(1 / 60)
    assert np.array_equal(sim.vertex_positions(), twin.vertex_positions())
    sim.restore(snapshot_from_bytes(snapshot_to_bytes(own)))  # its own state still restores


def test_a_frame_in_calls_of_bounded_length_gives_the_same_bits(tree_l1, monkeypatch):
    from tet_adaptive_ros.sim import simulator

    def run():
        sim = _sim(tree_l1, gravity=[0, 0, -9.81])
        sim.set_handle_force("tip", force=[0, 0, -3.0])
        for _ in range(6):
            st = sim.step(1 / 60)
        return sim, st

    ref, st_ref = run()
    assert len(st_ref.tets_per_rate) > 1 and st_ref.substeps > 16  # multi-rate, many periods a frame
    monkeypatch.setattr(simulator, "MAX_CALL_SUBSTEPS", 8)  # every frame in calls of a period or two
    sliced, st = run()
    assert np.array_equal(sliced.vertex_positions(), ref.vertex_positions())
    assert st.substeps == st_ref.substeps and st.tet_updates == st_ref.tet_updates


def test_a_stiff_body_is_named_before_it_moves_and_warms_up_in_a_short_frame():
    # steel-like: E 2e11 Pa with the default Kelvin-Voigt damping takes ~1e8 substeps a frame
    stiff = box_tree(cells=(2, 1, 1), levels=0, youngs=2e11, size=(0.1, 0.02, 0.02))
    sim = Simulator(stiff, {"mode": "adaptive", "fixed": WALL})
    n_frame = sim.fine_substeps(1 / 60)
    assert n_frame > 1e6
    frames = []
    step = sim.step
    sim.step = lambda dt: frames.append(dt) or step(dt)
    said = []
    sim.warm_up(log=said.append)
    assert any(f"takes {n_frame} substeps" in m and "Kelvin-Voigt" in m and "implicit" in m for m in said)
    assert len(frames) == 1 and sim.fine_substeps(frames[0]) <= 1 << 16
    assert sim.time == 0.0 and np.array_equal(sim.vertex_positions(), stiff.rest_positions)
    quiet = []
    Simulator(box_tree(cells=(2, 1, 1), levels=0), {"fixed": WALL}).warm_up(log=quiet.append)  # soft: nothing said
    assert not any("substeps" in m for m in quiet)


@pytest.mark.parametrize("cfg, message", [
    ({"fixed": [{"name": "wall", "shape": "box", "min": [2, 2, 2], "max": [3, 3, 3]}]},
     "simulation.fixed region 'wall' holds no vertex"),
    ({"fixed": WALL + [{"shape": "sphere", "center": [5, 5, 5], "radius": 0.1}]},
     "simulation.fixed region 'fixed1' holds no vertex"),
    ({"fixed": WALL, "ground": {"z": 0.05}}, "above the body's lowest rest point"),
])
def test_scene_settings_that_cannot_act_are_refused(tree_l1, cfg, message):
    # an empty fixed region was accepted (a warning then said there was none); a plane above the
    # body started it inside the ground: a guard event every frame
    with pytest.raises(InputError, match=message):
        Simulator(tree_l1, cfg)
    Simulator(tree_l1, {"fixed": WALL, "ground": {"z": 0.0}})  # the plane at the lowest point is fine


def test_add_handle_refuses_fractional_vertex_ids(tree_l1):
    sim = _sim(tree_l1)
    with pytest.raises(InputError, match="vertex ids must be integers"):  # 1.7 became vertex 1
        sim.add_handle("poke", vertices=[1.7])
    sim.add_handle("poke", vertices=np.array([1, 2], dtype=np.int32))


def test_quadratic_elements_on_a_one_level_tree_say_why_not():
    # it said "the tree's levels 0..-1 do"
    with pytest.raises(InputError, match="a tree of one level has none: build it with levels: 1 or more"):
        Simulator(box_tree(cells=(2, 1, 1), levels=0), {"mode": "level", "level": 0, "element": "quadratic"})


def test_a_handle_on_a_line_carries_the_torque_across_it_and_refuses_the_rest(tree_l1):
    """A collinear handle's J is singular: the whole torque was dropped, even the part a lever carries."""
    from tet_adaptive_ros.sim.loads import handle_forces, torque_axes
    X = tree_l1.rest_positions
    tip = np.flatnonzero(X[:, 0] > 0.4 - 1e-9)
    edge = np.flatnonzero((np.abs(X[:, 1] - X[:, 1].max()) < 1e-9) & (np.abs(X[:, 2] - X[:, 2].max()) < 1e-9)
                          & (X[:, 0] > 0.2))   # the top back edge, along x
    assert len(edge) >= 3
    w = np.ones(len(edge))
    axes = torque_axes(X[edge], w)
    assert axes.shape == (1, 3) and abs(abs(axes[0, 0]) - 1.0) < 1e-12
    assert torque_axes(X[edge[:1]], w[:1]).shape == (3, 3)
    assert torque_axes(X[tip], np.ones(len(tip))).shape == (0, 3)
    # the kernel's loads: across the line its moment is the torque, along it nothing, the force sum zero
    tau = np.array([0.0, 0.5, -0.2])
    out = np.zeros((len(X), 3))
    handle_forces(X, edge, w, np.zeros(3), tau, out)
    r = X[edge] - X[edge].mean(axis=0)
    np.testing.assert_allclose(np.cross(r, out[edge]).sum(axis=0), tau, atol=1e-12)
    np.testing.assert_allclose(out[edge].sum(axis=0), 0.0, atol=1e-12)
    # the simulator: the part across moves the body, a part along the line is refused, nothing made
    sim = _sim(tree_l1, handles=[])
    sim.add_handle("edge", vertices=edge, torque=[0.0, 0.05, 0.0])
    for _ in range(5):
        sim.step(1 / 60)
    assert np.abs(sim.positions[edge] - X[edge]).max() > 1e-6
    with pytest.raises(InputError, match=r"handle 'edge'.torque: the handle's \d+ vertices lie on a line along "
                                         r"\[-?1, -?0, -?0\].*0.05 N m along it cannot act"):
        sim.set_handle_force("edge", torque=[0.05, 0.05, 0.0])
    with pytest.raises(InputError, match="lie on a line"):
        sim.add_handle("edge2", vertices=edge, torque=[0.05, 0.0, 0.0])
    assert "edge2" not in sim.handle_names
    sim.add_handle("point", vertices=edge[:1])
    sim.set_handle_force("point", force=[0, 0, -1.0])   # a force, yes
    with pytest.raises(InputError, match="holds a single point .* takes a force but no torque"):
        sim.set_handle_force("point", torque=[0, 0, 0.1])


def test_handle_names_are_text_and_wrenches_numbers(tree_l1):
    """add_handle(7) made '7', which set_handle_force(7) could not find; '1' and True were taken as numbers."""
    sim = _sim(tree_l1)
    ids = sim.handle_vertices("tip")
    for name in (7, None, 1.5):
        with pytest.raises(InputError, match="a handle's name must be text"):
            sim.add_handle(name, vertices=ids)
    assert sim.handle_names == ["tip"]
    for bad in (["1", "2", "3"], [True, False, True], "123", np.array([True, True, True]), [1, 2, "3"]):
        with pytest.raises(InputError, match=r"handle 'tip'.force: must be three numbers"):
            sim.set_handle_force("tip", force=bad)
    sim.set_handle_force("tip", force=np.array([0, 0, -1], dtype=np.float32), torque=(0, 0, 0))   # numbers all
    sim.set_handle_force("tip", force=[np.float64(0.0), 0, -1])


def test_a_scene_handle_with_a_torque_it_cannot_carry_is_refused(tree_l1):
    corner = int(np.argmax(tree_l1.rest_positions.sum(axis=1)))
    with pytest.raises(InputError, match=r"simulation.handles\[0\]: handle 'p'.torque: the handle holds a single "
                                         r"point"):
        _sim(tree_l1, handles=[{"name": "p", "vertices": [corner], "torque": [0, 0, 0.1]}])
    _sim(tree_l1, handles=[{"name": "p", "vertices": [corner], "force": [0, 0, -0.1]}])   # a force it takes


def test_settings_read_at_construction_cannot_be_assigned_on_a_running_simulator(tree_l1):
    """``sim.config.mode = "finest"`` was validated, accepted and ignored (the front froze); so was level 3 of 2."""
    import copy
    from tet_adaptive_ros.sim import sim_config_from_dict
    from tet_adaptive_ros.sim.config import FIXED_AT_CONSTRUCTION
    sim = _sim(tree_l1)
    sim.step(1 / 60)
    for name, value in (("mode", "finest"), ("level", 1), ("element", "quadratic"), ("handles", []), ("fixed", []),
                        ("integrator", "implicit"), ("indicator", "traction")):
        assert name in FIXED_AT_CONSTRUCTION
        before = copy.deepcopy(getattr(sim.config, name))
        with pytest.raises(InputError, match=r"^simulation\.[a-z_.]+: fixed when the Simulator was made"):
            setattr(sim.config, name, value)
        after = getattr(sim.config, name)
        assert (after == before) if not isinstance(before, list) else len(after) == len(before)
    with pytest.raises(InputError, match="Simulator.set_front changes a running one's front"):
        sim.config.mode = "level"
    sim.config.T3 = 2.0              # the live settings stay assignable
    sim.config.gravity = [0, 0, -1.0]
    sim.set_T3(3.0)
    sim.step(1 / 60)
    # the caller's config is not fixed by the Simulator made from it, nor is a copy
    cfg = sim_config_from_dict({"mode": "adaptive", "fixed": WALL})
    Simulator(tree_l1, cfg)
    cfg.mode = "finest"
    variant = copy.deepcopy(sim.config)
    variant.mode = "finest"
    assert Simulator(tree_l1, variant).config.mode == "finest"
