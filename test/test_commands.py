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


@pytest.mark.parametrize("entry, fragment", [
    ({"at": True, "poke": {"point": [0, 0, 0]}}, "commands[0].at must be a number >= 0 (s), got True"),
    ({"at": "1", "poke": {"point": [0, 0, 0]}}, "commands[0].at must be a number >= 0 (s), got '1'"),
    ({"at": 0.1, "wrench": {"handle": "tip", "force": [True, False, True]}},
     "commands[0].wrench.force must be three numbers, got [True, False, True]"),
    ({"at": 0.1, "wrench": {"handle": "tip", "force": ["1", "2", "3"]}},
     "commands[0].wrench.force must be three numbers, got ['1', '2', '3']"),
    ({"at": 0.1, "poke": {"point": "000"}}, "commands[0].poke.point must be three numbers, got '000'"),
])
def test_commands_file_refuses_bools_and_text_as_numbers(entry, fragment):
    """As the scene schema does: YAML true is no number, nor "1" (they were read as 1)."""
    from tet_adaptive_ros.commands import parse_commands
    from tet_adaptive_ros.errors import InputError

    with pytest.raises(InputError) as err:
        parse_commands({"commands": [entry]}, where="c.yaml")
    assert str(err.value) == f"c.yaml: {fragment}"
    # a NaN force still parses: the command is rejected when it acts (not_finite), as the node does
    assert parse_commands([{"at": 0, "wrench": {"handle": "tip", "force": [float("nan"), 0, 0]}}]).commands


def test_commands_after_the_run_end_are_warned_about(body, capsys):
    """A command past --duration was dropped without a word ('accepted 3, rejected 3' of 7)."""
    from tet_adaptive_ros.commands import parse_commands
    from tet_adaptive_ros.session import run_session
    from tet_adaptive_ros.session_cli import warn_not_applied

    script = parse_commands([{"at": 0.0, "wrench": {"handle": "tip", "force": [0, 0, -1]}},
                             {"at": 0.5, "wrench": {"handle": "tip", "force": [0, 0, 0]}},
                             {"at": 99, "poke": {"point": [0, 0, 0]}}])
    sim = Simulator(body.tree, sim_config_from_dict(body.simulation))
    summary = run_session(sim, 0.2, script, frame_rate=30)
    assert summary.commands.get("accepted") == 1 and [c.time for c in summary.not_applied] == [0.5, 99]
    warn_not_applied(summary, 0.2)
    assert capsys.readouterr().err == ("tet-adaptive: warning: 2 scripted commands (from t=0.5 s) come after the "
                                       "run's end at 0.2 s and were not applied: a longer --duration runs them\n")


def test_commands_file_is_read_as_a_scene_file_is(tmp_path):
    """``--commands`` was read by ``yaml.safe_load``: ``5e-1`` a string, duplicate keys taken, a FIFO waited on."""
    import os

    from tet_adaptive_ros.commands import load_commands_file
    from tet_adaptive_ros.errors import InputError

    path = tmp_path / "exp.yaml"
    path.write_text("commands:\n  - at: 5e-1\n    wrench: {handle: tip, force: [0, 1.0e9, -3.0e0]}\n")
    [cmd] = load_commands_file(path).commands
    assert cmd.time == 0.5 and cmd.force == (0.0, 1e9, -3.0)
    dup = tmp_path / "dup.yaml"
    dup.write_text("commands:\n  - at: 0.5\n    at: 5.0\n    wrench: {handle: tip, force: [0, 0, -3]}\n")
    with pytest.raises(InputError, match=r"dup\.yaml: refused: line 3: duplicate key 'at' \(first on line 2\)"):
        load_commands_file(dup)
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    with pytest.raises(InputError, match=r"fifo: is a FIFO \(named pipe\), not a regular commands file"):
        load_commands_file(fifo)
    with pytest.raises(InputError, match=r"missing\.yaml: no such commands file"):
        load_commands_file(tmp_path / "missing.yaml")
    empty = tmp_path / "empty.yaml"
    empty.write_text("")
    assert load_commands_file(empty).commands == []
