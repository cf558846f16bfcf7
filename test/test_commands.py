"""CommandProcessor (ROS-free): how clicks on the surface (pokes) are judged."""

import pytest

from tet_adaptive_ros.bodies import resolve_body
from tet_adaptive_ros.commands import CommandProcessor, CommandSettings
from tet_adaptive_ros.sim import Simulator, sim_config_from_dict


@pytest.fixture(scope="module")
def body(tmp_path_factory):
    return resolve_body(cache=tmp_path_factory.mktemp("cache"))


def test_active_pokes_sum_to_at_most_max_force_n(body):
    """A flood of clicks must not stack pokes past max_force_n: each poke is a run-time handle pushing the body.

    (1000 stacked pokes tore the node's body and slowed it to 0.09x real time.) Pokes that end free
    their share.
    """
    sim = Simulator(body.tree, sim_config_from_dict(body.simulation))
    settings = CommandSettings(max_force_n=10.0, poke_force_n=2.0, poke_duration_s=0.1)
    proc = CommandProcessor(sim, settings)
    point = sim.render_positions()[0]
    events = [proc.poke("world", point) for _ in range(8)]
    assert [ev.accepted for ev in events] == [True] * 5 + [False] * 3
    assert {ev.reason for ev in events[5:]} == {"force_limit"}
    assert "5 pokes active" in events[5].message and "max_force_n = 10" in events[5].message
    assert sum(name.startswith("poke/") for name in sim.handle_names) == 5
    assert proc.counts["accepted"] == 5 and proc.counts["force_limit"] == 3
    while sim.time < 0.1 + 1e-9:  # the pokes end: the budget is free again
        proc.before_frame()
        sim.step(1.0 / 60.0)
    proc.before_frame()
    assert not any(name.startswith("poke/") for name in sim.handle_names)
    assert proc.poke("world", point).accepted
