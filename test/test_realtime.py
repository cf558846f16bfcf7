"""RealTimeRunner (ROS-free): pacing without backlog, commands at frame boundaries, GIL release."""

import threading
import time

import numpy as np
import pytest

from tet_adaptive_ros.bodies import resolve_body
from tet_adaptive_ros.commands import CommandScript, CommandSettings, ScriptedCommand
from tet_adaptive_ros.realtime import RealTimeRunner, _rest_stats, node_status
from tet_adaptive_ros.session import run_session
from tet_adaptive_ros.sim import FrameStats, Simulator, sim_config_from_dict, kernels


@pytest.fixture(scope="module")
def body(tmp_path_factory):
    return resolve_body(cache=tmp_path_factory.mktemp("cache"))


def _sim(body):
    sim = Simulator(body.tree, sim_config_from_dict(body.simulation))
    sim.warm_up()
    return sim


def test_rest_stats_has_every_frame_stats_field(body):
    assert set(_rest_stats(_sim(body))) == set(FrameStats.__dataclass_fields__)


def test_paced_to_real_time(body):
    runner = RealTimeRunner(_sim(body), frame_rate=60.0)
    runner.start()
    try:
        time.sleep(1.5)
        out = runner.latest()
    finally:
        assert runner.stop()
    # frames are paced: never (much) ahead of the wall clock
    assert out.time <= 1.5 + 2 / 60
    assert out.stats["frame"] == round(out.time * 60)


def test_slow_frames_fall_behind_without_backlog(body):
    sim = _sim(body)
    step = sim.step
    slow = {"on": True}

    def slow_step(dt):
        if slow["on"]:
            time.sleep(0.03)  # 30 ms per 16.7 ms frame
        return step(dt)

    sim.step = slow_step
    runner = RealTimeRunner(sim, frame_rate=60.0)
    runner.start()
    try:
        time.sleep(1.0)
        behind = runner.latest().time
        slow["on"] = False
        t0 = time.monotonic()
        s0 = runner.latest().time
        time.sleep(1.0)
        caught = runner.latest().time - s0
        elapsed = time.monotonic() - t0
    finally:
        runner.stop()
    assert behind < 0.7  # 30 ms frames: at most ~33 frames in a second
    # once fast again it runs at real time, not faster to make up the lost time
    assert caught <= elapsed + 2 / 60


def test_commands_act_at_frame_boundaries_like_a_headless_session(body):
    """The same command sequence per frame gives bitwise the same body as run_session."""
    frames = 30
    script = CommandScript([ScriptedCommand(time=5 / 60, kind="wrench", handle="tip", force=(0, 1.0, -2.0))])
    ref = _sim(body)
    run_session(ref, frames / 60, script=script, settings=CommandSettings())
    sim = _sim(body)
    runner = RealTimeRunner(sim, CommandSettings(), frame_rate=60.0)
    runner.request("pause", True)
    runner.start()
    try:
        for k in range(frames):
            if k == 5:
                runner.submit("wrench", "tip", (0, 1.0, -2.0), (0, 0, 0), 0, 0)
            ok, msg = runner.request("step").wait()
            assert ok, msg
        out = runner.latest()
    finally:
        runner.stop()
    assert out.stats["frame"] == frames
    assert np.array_equal(sim.vertex_positions(), ref.vertex_positions())


def test_requests_answer_with_reasons(body):
    runner = RealTimeRunner(_sim(body), frame_rate=60.0)
    runner.start()
    try:
        ok, msg = runner.request("step").wait()
        assert not ok and "not paused" in msg
        assert runner.request("pause", True).wait()[0]
        t = runner.latest().time
        time.sleep(0.2)
        assert runner.latest().time == t  # paused: the body stands still
        ok, msg = runner.request("T3", -5.0).wait()
        assert not ok and "T3" in msg
        ok, _ = runner.request("reset").wait()
        assert ok and runner.latest().time == 0.0 and runner.latest().mesh is not None
    finally:
        runner.stop()


def test_kernels_release_the_gil(body):
    """While a long advance() runs in a thread, this thread keeps executing Python."""
    sim = _sim(body)
    lay, m, c = sim.layout, sim.model, sim.config
    x = sim.vertex_positions()[lay.active].copy()
    v = np.zeros_like(x)
    strain = np.zeros((len(lay.front_tets), 6))
    fbuf = np.zeros((kernels.N_CHUNKS, len(x), 3))
    args = (lay.rate_offsets, lay.vert_offsets, lay.vert_rate, lay.local_tets, lay.rest_shape, lay.tet_mat,
            kernels.make_state(lay.rest, x, v), x, v, lay.rest, m.C_table, m.C_packed, m.C_lame, m.C_isotropic,
            c.kelvin_voigt, fbuf,
            *kernels.chunk_vertex_ranges(lay.rate_offsets, lay.local_tets, len(x), kernels.N_CHUNKS), np.zeros_like(x),
            np.zeros_like(x), lay.inv_mass, lay.free, lay.hang, lay.hang_a, lay.hang_b, c.gravity, 0.0, 0.0,
            0.5, False, strain, 10.0, 1)
    period = 1 << (len(lay.rate_offsets) - 2)
    n_sub = period * 20000
    done = threading.Event()
    elapsed = {}

    def work():
        t0 = time.perf_counter()
        kernels.advance(n_sub, 1e-7, *args)
        elapsed["s"] = time.perf_counter() - t0
        done.set()

    worker = threading.Thread(target=work)
    spins = 0
    worker.start()
    t0 = time.perf_counter()
    while not done.is_set():
        spins += 1
        time.sleep(0)
    held = time.perf_counter() - t0
    worker.join()
    assert elapsed["s"] > 0.05, "the kernel call was too short to tell"
    # a GIL-holding kernel would let this loop run only a handful of times (switch interval 5 ms)
    assert spins > 200 * held / 0.05, (spins, held)


@pytest.mark.parametrize("args, level, words", [
    ((30.0, 30, 1.0, 0, False), 0, "running in real time"),
    ((30.0, 30, 0.0, 0, True), 0, "paused"),
    ((25.0, 30, 1.0, 0, False), 1, "publishing at 25.0 Hz of 30 Hz"),
    ((30.0, 30, 0.5, 0, False), 1, "real-time factor 0.50"),
    ((30.0, 30, 1.0, 2, False), 2, "2 guard resets"),
    ((10.0, 30, 0.2, 1, False), 2, "publishing at 10.0 Hz"),
])
def test_node_status_levels(args, level, words):
    got_level, message = node_status(*args)
    assert got_level == level and words in message


def test_real_time_factor_stays_positive_across_a_reset(body):
    """~/reset sends simulated time back to 0: the factor must not be taken across the jump (it read -32)."""
    runner = RealTimeRunner(_sim(body), frame_rate=60.0)
    runner.start()
    try:
        time.sleep(2.6)  # longer than the factor's window: its oldest point is then past t = 0
        assert runner.latest().time > 1.0
        assert runner.request("reset").wait()[0]
        for _ in range(10):  # within the factor's window of the jump
            assert runner.real_time_factor() >= 0.0
            time.sleep(0.05)
    finally:
        runner.stop()


def test_guard_resets_reach_the_frame_output(body):
    sim = _sim(body)
    step = sim.step

    def resetting_step(dt):
        stats = step(dt)
        stats.guard_resets = 1  # as a frame whose motion the guard had to stop reports it
        return stats

    sim.step = resetting_step
    runner = RealTimeRunner(sim, frame_rate=60.0)
    runner.request("pause", True)
    runner.start()
    try:
        runner.request("step").wait()
        assert runner.latest().guard_resets == 1
        runner.request("reset").wait()
        assert runner.latest().guard_resets == 0  # ~/reset clears the ERROR
    finally:
        runner.stop()


def test_mesh_time_is_the_time_of_the_state_the_mesh_shows(body):
    """Before a publisher asks, frames make no mesh: the output keeps the last one, with its own time."""
    sim = _sim(body)
    runner = RealTimeRunner(sim, frame_rate=60.0)
    runner.start()
    try:
        time.sleep(0.3)
        out = runner.latest()  # nobody asked: the start-up mesh, at t = 0
        assert out.time > 0.1 and out.mesh_time == 0.0
        runner.latest(want_mesh=True)
        time.sleep(0.2)
    finally:
        assert runner.stop()
    out = runner.latest()  # the last frame stepped
    # asked once: every frame makes it (the output's mesh is of its own frame)
    assert out.mesh_time == out.time
    np.testing.assert_array_equal(out.mesh[0], runner.mesh_builder.from_simulator(sim)[0])


def test_a_guard_reset_names_the_loads_and_the_limit_that_let_them_through():
    """The node said the body stopped, not why: a 100 N push on a 0.2 MPa body is the usual cause."""
    from tet_adaptive_ros.realtime import guard_reset_message
    text = guard_reset_message(1.25, 1.0, {"tip": (np.array([0, 0, -100.0]), np.zeros(3)),
                                           "idle": (np.zeros(3), np.zeros(3)),
                                           "poke": (np.array([3.0, 4.0, 0]), np.array([0, 0, 0.5]))}, 100.0)
    assert text.startswith("guard reset at t = 1.250 s: the body could not be stepped within strain_limit 1 ")
    assert text.endswith("; the loads on it then: 'poke' 5 N 0.5 N m, 'tip' 100 N: more than this body bears "
                         "(max_force_n 100 lets them through: lower it)")
    assert "loads" not in guard_reset_message(0.5, 1.0, {"tip": (np.zeros(3), np.zeros(3))}, 100.0)
