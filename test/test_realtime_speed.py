"""Real time on a busy machine (issue 10).

The measured thread count, bitwise results whatever it is, the liver a surgical user expects,
and slivers refused or repaired at build time.

No test here depends on the machine's speed: the thread policy is driven by a scripted cost
model, and the simulations check what the user sees (strains, guard events, positions, bits).
"""

import subprocess
from pathlib import Path

import numba
import numpy as np
import pytest
from numba import njit, prange

from tet_adaptive_ros.build import MIN_DIHEDRAL_DEG, build_tree
from tet_adaptive_ros.errors import InputError
from tet_adaptive_ros.scene import load_scene, scene_from_dict
from tet_adaptive_ros.sim import Simulator, atomics, kernels
from tet_adaptive_ros.sim.threads import ThreadPolicy

ROOT = Path(__file__).resolve().parents[1]
SCENES = ROOT / "config" / "scenes"
WALL = [{"box": {"min": [-1, -1, -1], "max": [1e-6, 1, 1]}}]
TIP = [{"name": "tip", "box": {"min": [0.39, -1, -1], "max": [1, 1, 1]}}]


# ------------------------------------------------------------------ the thread policy, scripted

def drive(policy, frames, cost, n_sub=64, period=8, cap=2, updates_per_substep=1000, per_call=0.0):
    """Step ``frames`` frames through the policy and return the wall time per frame.

    The machine's cost per tet update [s] is ``cost(frame, threads)``, plus ``per_call`` [s] for
    every slice (a kernel call's fixed cost).
    """
    walls = []
    for f in range(frames):
        policy.begin_frame(n_sub, period, cap)
        wall = 0.0
        while (part := policy.next_slice()) is not None:
            n, k = part
            assert n % period == 0 and n > 0 and 1 <= k <= cap
            seconds = cost(f, k) * n * updates_per_substep + per_call
            policy.record(k, seconds, n * updates_per_substep)
            wall += seconds
        policy.end_frame()
        walls.append(wall)
    return np.array(walls)


def test_policy_takes_two_threads_where_they_pay_and_one_where_a_core_is_busy():
    quiet = drive(ThreadPolicy(), 300, lambda f, k: 10e-9 if k == 2 else 18e-9)
    p = ThreadPolicy()
    busy = drive(p, 300, lambda f, k: 300e-9 if k == 2 else 20e-9)
    assert p.current == 1 and p.stalls == 0
    # probes cost little: within 10 % of one thread all along (the "never worse than one")
    assert busy.sum() < 1.1 * 300 * 64 * 1000 * 20e-9
    # on the quiet machine it runs two threads after the first probes
    assert quiet[30:].mean() < 1.1 * 64 * 1000 * 10e-9


def test_policy_stops_a_probe_on_a_busy_core_within_its_first_step():
    """A busy core makes two threads 150x dearer: no probe, a new simulator's first included, runs on past one step."""
    p = ThreadPolicy()
    walls = drive(p, 300, lambda f, k: 3000e-9 if k == 2 else 20e-9, n_sub=256)
    assert p.current == 1 and p.aborted_probes == p.probes >= 2
    # each probe costs one step (of 32 a frame) at 150x: 5 frames' time
    assert walls.sum() < (300 + 5 * p.probes + 1) * 256 * 1000 * 20e-9


def test_policy_compares_probe_pieces_with_pieces_of_their_size():
    """A fixed cost per kernel call makes short slices dearer per update on any thread count.

    A probe piece of one step (here 8 substeps, 8000 updates: 1.1x the cost of the updates
    themselves at two threads) compared with the frame's long slices would lose; compared with
    reference pieces of its size it wins, as the two threads do on whole frames.
    """
    p = ThreadPolicy()
    walls = drive(p, 120, lambda f, k: 10e-9 if k == 2 else 14e-9, n_sub=192, per_call=90e-6)
    assert p.current == 2 and p.switches == 1
    assert walls[30:].mean() < 0.85 * (192 * 1000 * 14e-9 + 90e-6)  # two threads' frames, probes included
    one = ThreadPolicy()  # where one thread is the cheaper, the pieces say so too
    drive(one, 120, lambda f, k: 14e-9 if k == 2 else 12e-9, n_sub=192, per_call=90e-6)
    assert one.current == 1 and one.switches == 0


def test_policy_decides_in_the_first_frames_of_a_new_simulator():
    """The first probe only warms the counts up (first slices are not measurements): the next frame decides.

    Waiting a whole probe interval instead kept every new simulator on one thread for 0.25 s.
    """
    p = ThreadPolicy()
    walls = drive(p, 30, lambda f, k: 10e-9 if k == 2 else 18e-9)
    assert p.current == 2 and p.switches == 1
    # the later probes of one thread (a warming step, a reference and a probe piece, every 0.25 s
    # at first) cost a little
    assert walls[2:].mean() < 1.1 * 64 * 1000 * 10e-9


def test_policy_first_slice_of_two_threads_decides_nothing():
    """The first two-thread slice starts numba's thread pool (6x dearer on the paper's box): the next frame probes.

    Taken as a busy core, it kept two threads off for 4 s; here two threads run from the third frame.
    """
    p = ThreadPolicy()
    started = []

    def cost(f, k):
        if k == 2 and not started:
            started.append(f)
            return 110e-9  # the pool's start: 6x a one-thread update
        return 10e-9 if k == 2 else 18e-9

    walls = drive(p, 60, cost)
    assert p.current == 2 and p.aborted_probes == 1
    assert walls[5:].mean() < 1.1 * 64 * 1000 * 10e-9


def test_policy_probes_through_the_warming_step_of_idle_threads():
    """Waking idle threads makes a probe's first step 2-4x dearer than a quiet thread's: not a busy core.

    The warming step stops a probe only beyond ``warm_abort_factor`` (a busy core costs 5-200x);
    at ``abort_factor`` (2x) every probe stopped there and two threads, 1.8x cheaper, never ran.
    """
    p = ThreadPolicy()
    warmed = set()

    def cost(f, k):
        if k == 2 and p.current == 1 and f not in warmed:  # a probe's first step
            warmed.add(f)
            return 40e-9
        return 10e-9 if k == 2 else 18e-9

    walls = drive(p, 120, cost)
    assert p.current == 2 and p.aborted_probes == 0
    assert walls[10:].mean() < 1.1 * 64 * 1000 * 10e-9


def test_policy_falls_back_within_the_frame_a_core_is_taken_and_comes_back():
    p = ThreadPolicy()

    def cost(f, k):
        if k == 1:
            return 18e-9
        return 300e-9 if 100 <= f < 200 else 10e-9

    walls = drive(p, 600, cost)
    assert p.stalls >= 1
    # the frame the core is taken: two slices of four at the stalled cost (one could be a host
    # hiccup), the rest on one thread
    assert walls[100] < (0.5 * 300e-9 + 0.5 * 18e-9) * 64 * 1000 * 1.01
    assert walls[101:200].mean() < 1.1 * 64 * 1000 * 18e-9   # one thread while the core is busy
    # two again once it is free, at the latest one longest probe interval (4 s = 240 frames) later
    assert walls[200 + 240 + 10:].mean() < 1.1 * 64 * 1000 * 10e-9
    assert p.current == 2


def test_policy_stays_on_two_threads_through_a_single_dear_slice():
    """One slice in a hundred meets a host hiccup (3x its cost): not a busy core, no stall."""
    p = ThreadPolicy()
    slices = iter(range(10**6))
    walls = drive(p, 300, lambda f, k: (30e-9 if next(slices) % 100 == 99 else 10e-9) if k == 2 else 18e-9)
    assert p.current == 2 and p.stalls == 0
    assert walls[30:].mean() < 1.15 * 64 * 1000 * 10e-9


def test_policy_rechecks_soon_after_a_narrow_loss():
    """A probe that met noise (two threads 5 % dearer once) does not keep two threads off for long."""
    p = ThreadPolicy()

    def cost(f, k):
        if k == 1:
            return 18e-9
        return 19e-9 if f < 240 else 10e-9  # two threads lose narrowly for 4 s, then pay

    walls = drive(p, 480, cost)
    assert p.current == 2
    # two threads within one narrow interval (1 s = 60 frames) of the change; backing off as
    # after a busy core (up to 4 s) would keep one thread until frame ~465
    assert walls[240 + 60 + 10:].mean() < 1.1 * 64 * 1000 * 10e-9


def test_policy_fixed_count_and_fronts_too_small_for_threads():
    p = ThreadPolicy(threads=3)
    p.begin_frame(64, 8, cap=2)
    assert p.next_slice() == (64, 2)  # at most the caller's numba threads
    p = ThreadPolicy()
    p.begin_frame(64, 8, cap=2, parallel_possible=False)
    assert p.next_slice() == (64, 1)
    with pytest.raises(ValueError):
        ThreadPolicy(threads=-1)


# ------------------------------------------------------------------ the same bits whatever the threads

def _graded_box():
    # big enough for the thread policy to try two threads (kernels.THREADS_MIN_FRONT_TETS)
    cfg = scene_from_dict({"body": {"kind": "box", "size": [0.4, 0.1, 0.1], "cells": [8, 4, 4]}, "levels": 1,
                           "stiffness": {"kind": "gradient", "axis": "x", "youngs_start": 1e6, "youngs_end": 5e4,
                                         "poisson": 0.3}})
    return build_tree(cfg, progress=False)[0]


@pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2, reason="needs two numba threads")
def test_same_bits_whatever_the_threads_and_the_slices_of_a_frame():
    tree = _graded_box()
    base = np.arange(tree.level_offsets[0], tree.level_offsets[1])
    half = len(base) // 2   # the wall half refined: hanging vertices, several rate classes
    front = np.sort(np.concatenate([base[half:], tree.tet_children[base[:half]].reshape(-1)])).astype(np.int32)

    def run(cap, policy):
        before = numba.get_num_threads()
        numba.set_num_threads(cap)
        try:
            sim = Simulator(tree, {"mode": "level", "fixed": WALL, "handles": TIP})
            sim.set_front(front)
            sim.thread_policy = policy
            for k in range(12):
                sim.set_handle_force("tip", force=[0.0, 3.0 * (k > 2), -20.0])
                stats = sim.step(1 / 60)
            return sim.vertex_positions(), sim.vertex_velocities(), sim.render_fields()["strain"], stats, sim
        finally:
            numba.set_num_threads(before)

    one = run(1, ThreadPolicy(threads=1))
    assert kernels.can_use_threads(len(one[4].front_tets), len(one[4].layout.active))
    assert len(one[4].layout.rate_offsets) > 2 and len(one[4].layout.hang) > 0
    two = run(2, ThreadPolicy(threads=2))
    # measured, with a probe (one thread) every frame and the two-thread frames cut in three slices
    sliced = run(2, ThreadPolicy(current=2, probe_interval_s=0.0, max_interval_s=0.0, max_interval_narrow_s=0.0,
                                 slices_when_parallel=3, margin=-1e9, stall_factor=1e9, abort_factor=1e9))
    assert sliced[4].thread_policy.probes >= 10 and sliced[4].thread_policy.current == 2
    for other in (two, sliced):
        for a, b in zip(one[:3], other[:3]):
            assert np.array_equal(a, b)
        assert one[3].substeps == other[3].substeps and one[3].tet_updates == other[3].tet_updates


def _advance_from(sim, n_sub, threads, cap, strain_limit):
    """Run the substep kernel once from the simulator's state; return (done, peak, x, v, strains, force buffers)."""
    f_ext = np.zeros_like(sim.front_positions)
    f_ext[:, 2] = -0.5
    args = sim.explicit_kernel_arguments(n_sub, 2e-5, threads, f_ext)  # copies: the simulator is not touched
    args["strain_out"][:] = 0.0
    args["strain_limit"] = strain_limit
    before = numba.get_num_threads()
    numba.set_num_threads(cap)
    try:
        done, peak = kernels.advance(*args.values())
    finally:
        numba.set_num_threads(before)
    return done, peak, args["x"], args["v"], args["strain_out"], args["fbuf"]


@pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2, reason="needs two numba threads")
def test_guard_stops_two_threads_at_the_one_thread_substep_with_its_bits():
    tree = _graded_box()
    base = np.arange(tree.level_offsets[0], tree.level_offsets[1])
    front = np.sort(np.concatenate([base[4:], tree.tet_children[base[:4]].reshape(-1)])).astype(np.int32)
    sim = Simulator(tree, {"mode": "level", "fixed": WALL, "handles": TIP})
    sim.set_front(front)
    for _ in range(3):
        sim.set_handle_force("tip", force=[0.0, 0.0, -40.0])
        sim.step(1 / 60)
    n_sub = 8 * (1 << (len(sim.layout.rate_offsets) - 2))
    free_run = _advance_from(sim, n_sub, 1, 1, 1.0)
    assert free_run[0] == n_sub
    # a strain limit the pushed box passes during the call: the guard stops every variant there
    limit = 0.995 * free_run[1]
    one = _advance_from(sim, n_sub, 1, 1, limit)
    assert 0 < one[0] < n_sub and one[1] > limit
    variants = {"two threads": _advance_from(sim, n_sub, 2, 2, limit),
                # two threads asked for while numba has one: its parallel loops run on the caller
                "two asked, one there": _advance_from(sim, n_sub, 2, 1, limit),
                # three workers on two threads: one thread runs two workers' loops, one after the other
                "three asked, two there": _advance_from(sim, n_sub, 3, 2, limit),
                "two threads, no guard": _advance_from(sim, n_sub, 2, 2, 1.0)}
    for name, other in variants.items():
        ref = free_run if name.endswith("no guard") else one
        assert other[0] == ref[0] and other[1] == ref[1], name
        for a, b in zip(ref[2:], other[2:]):
            assert np.array_equal(a, b), name
        assert not other[5].any(), name  # the force buffers are left zero, guard or not: no call clears them


def test_set_threads_validates_and_a_fixed_count_runs():
    cfg = scene_from_dict({"body": {"kind": "box", "size": [0.2, 0.05, 0.05], "cells": [2, 1, 1]}, "levels": 1,
                           "stiffness": {"kind": "constant", "youngs": 1e5}})
    sim = Simulator(build_tree(cfg, progress=False)[0], {"fixed": WALL})
    with pytest.raises(InputError):
        sim.set_threads(-1)
    sim.set_threads(1)
    assert sim.step(1 / 60).substeps > 0
    assert sim.thread_policy.summary()["mode"] == "fixed"


# ------------------------------------------------------------------ slivers at build time

def _liver(models_dir, mesh, **body):
    from dataclasses import replace

    from tet_adaptive_ros.scene import body_kind_for_path
    scene = load_scene(SCENES / "liver.yaml", variables={"mesh": str(models_dir / mesh)})
    return scene.with_overrides(body=replace(scene.body, kind=body_kind_for_path(mesh), **body))


def test_build_refuses_slivers_and_repairs_them_on_request(models_dir):
    scene = _liver(models_dir, "liver_sofa_tet596.msh", cells_along_longest=4)
    with pytest.raises(InputError, match=rf"dihedral angle below {MIN_DIHEDRAL_DEG:g} degrees.*--repair-slivers"):
        build_tree(scene, progress=False)
    tree, summary = build_tree(scene, progress=False, repair_slivers=True)
    assert summary["slivers_repaired"] and summary["slivers"] > 0
    assert summary["base_min_dihedral_deg"] < MIN_DIHEDRAL_DEG        # the mesh as given ...
    assert summary["quality"][0]["min_dihedral_deg"] > 44.9           # ... and as built: voxel tets
    assert len(tree.render_positions) == 140                          # the tet mesh's boundary renders
    _, accepted = build_tree(scene.with_overrides(levels=0), progress=False, min_dihedral=0.0)
    assert not accepted["slivers_repaired"] and accepted["quality"][0]["min_dihedral_deg"] < 10


def test_cli_build_reports_refuses_and_repairs(tet_adaptive_exe, models_dir, tmp_path):
    def build(*extra):
        return subprocess.run([tet_adaptive_exe, "build", str(SCENES / "liver.yaml"), "--mesh",
                               str(models_dir / "liver_sofa_tet596.msh"), "--cells", "4", "--levels", "0",
                               "--out", str(tmp_path / "l.npz"), "--no-progress", *extra],
                              capture_output=True, text=True, timeout=300)

    refused = build()
    assert refused.returncode == 2 and "Traceback" not in refused.stderr
    assert refused.stderr.startswith("tet-adaptive: error:") and len(refused.stderr.strip().splitlines()) == 1
    assert "dihedral" in refused.stderr and "--repair-slivers" in refused.stderr
    repaired = build("--repair-slivers")
    assert repaired.returncode == 0, repaired.stderr
    assert "smallest dihedral 45.00" in repaired.stdout and "repaired" in repaired.stdout
    assert build("--min-dihedral", "0").returncode == 0
    assert build("--min-dihedral", "95").returncode == 2


# ------------------------------------------------------------------ the liver, as a surgeon finds it

def test_liver_hangs_from_its_top_and_takes_a_probe_push(models_dir):
    scene = _liver(models_dir, "liver_sofa_5k_remeshed.obj")
    tree, summary = build_tree(scene, progress=False)
    assert summary["quality"][-1]["min_dihedral_deg"] > 44.9
    sim = Simulator(tree, scene.simulation)
    rest = sim.model.rest_positions
    probe = sim.handle_vertices("probe")
    strains, guard = [], 0
    for k in range(90):   # 0.5 s sagging in under gravity, then 1 N on the probe (ramped over 0.25 s)
        sim.set_handle_force("probe", force=[0.0, min(1.0, max(0.0, (k - 30) / 15)), 0.0])
        stats = sim.step(1 / 60)
        strains.append(stats.max_strain)
        guard += stats.guard_events + stats.guard_resets
    x = sim.vertex_positions()
    assert guard == 0
    assert max(strains) < 0.3, max(strains)
    held = sim.layout.active[sim.layout.fixed]
    assert len(held) > 50 and np.array_equal(x[held], rest[held])        # held over its top
    sag = rest[:, 2] - x[:, 2]
    assert 1e-3 < sag.max() < 0.02                                        # it sags, but stays whole
    dent = (x[probe] - rest[probe]).mean(axis=0)
    assert dent[1] > 2e-3                                                 # pushed in along +y
    assert np.all(x[sim.layout.active, 2] > sim.ground_z - 1e-6)          # nothing through the plane


@njit(nogil=True, parallel=True)
def _count_claims(ctl, owner, n_workers):
    """Claim ids 0..len(owner)-1 from ``n_workers`` workers through ctl[0]; count each claim in ctl[8]."""
    for w in prange(n_workers):
        while True:
            t = atomics.fetch_add(ctl, 0, 1)
            if t >= owner.shape[0]:
                break
            owner[t] += 1
            atomics.fetch_add(ctl, 8, 1)
    return atomics.load_acquire(ctl, 8)


@pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2, reason="needs two numba threads")
def test_atomic_claims_hand_out_every_id_once_between_threads():
    # the substep loop's schedule rests on these: a plain (non-atomic) add loses increments
    # and hands ids out twice once two threads race on it
    before = numba.get_num_threads()
    numba.set_num_threads(2)
    try:
        for n_workers in (1, 2, 3):
            ctl = np.zeros(24, dtype=np.int64)
            owner = np.zeros(200_000, dtype=np.int64)
            assert _count_claims(ctl, owner, n_workers) == len(owner)
            assert (owner == 1).all() and ctl[0] == len(owner) + n_workers
    finally:
        numba.set_num_threads(before)
    with pytest.raises(numba.core.errors.TypingError):
        njit(lambda a: atomics.fetch_add(a, 0, 1))(np.zeros(4, dtype=np.float64))
