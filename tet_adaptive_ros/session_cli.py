"""The session subcommands of ``tet-adaptive``.

``run --commands/--record``, ``replay``, ``report``, ``recover`` (registered in
:mod:`tet_adaptive_ros.cli`).
"""

from __future__ import annotations

import sys
from pathlib import Path

from .errors import InputError
from .schema.files import json_text

PROG = "tet-adaptive"


# ------------------------------------------------------------------------------ run

def add_session_run_args(p):
    """Add the ``run`` options of a recorded, scripted session."""
    g = p.add_argument_group("session (scripted commands, recording)")
    g.add_argument("--commands", metavar="FILE.yaml", help="script of handle forces and pokes over time "
                   "(format: tet_adaptive_ros/commands.py, README 'Sessions')")
    g.add_argument("--record", metavar="OUT.mcap", help="record the session as MCAP (ros2 profile)")
    g.add_argument("--no-record-tree", action="store_true", help="record only the tree's content hash")
    g.add_argument("--color-by", choices=["youngs", "level", "strain"], default="youngs", help="mesh colours")
    g.add_argument("--mesh-rate", type=float, default=10.0, metavar="HZ", help="recorded mesh rate (default 10)")


def wants_session(args):
    """Return True when ``run`` was asked for a scripted or recorded session."""
    return bool(getattr(args, "commands", None) or getattr(args, "record", None))


def _tree_bytes(source, tree):
    """Return the tree file's bytes: the file itself, or the tree built from a scene saved to bytes."""
    import os
    import tempfile

    from .tree import save_tree

    path = Path(source)
    if path.suffix.lower() == ".npz":
        return path.read_bytes()
    fd, tmp = tempfile.mkstemp(suffix=".npz")
    os.close(fd)
    try:
        save_tree(tree, tmp)
        return Path(tmp).read_bytes()
    finally:
        os.unlink(tmp)


def say_recorded(stats, path):
    """Print what a recorder wrote (``stats``: its ``close()``; None: no recording); return False if it failed.

    After a write failure (a full disk) the count of messages handed to the writer is not what
    the file holds, and the file has no summary: say it is incomplete and how to recover it.
    """
    if stats is None:
        return True
    if stats.error:
        print(f"{PROG}: error: cannot write the recording {stats.error}; recording stopped, {path} is "
              f"incomplete: run `{PROG} recover {path} FIXED.mcap` to keep its complete chunks", file=sys.stderr)
        return False
    print(f"recorded {stats.message_count} messages, {stats.bytes / 1e6:.2f} MB: {path}")
    return True


def warn_not_applied(summary, duration, what="--duration"):
    """Warn on stderr when scripted commands came after the run's end (never applied nor counted)."""
    late = summary.not_applied
    if late:
        n = len(late)
        print(f"{PROG}: warning: {n} scripted command{'s' if n != 1 else ''} (from t={late[0].time:g} s) "
              f"{'come' if n != 1 else 'comes'} after the run's end at {duration:g} s and {'were' if n != 1 else 'was'}"
              f" not applied: a longer {what} runs {'them' if n != 1 else 'it'}", file=sys.stderr)


def check_session_args(args):
    """Check ``run``'s session options before anything is built or loaded; return the command script.

    Returns None when ``run`` was not asked for a session. A bad ``--commands`` file or
    ``--mesh-rate`` is an :class:`~tet_adaptive_ros.errors.InputError` now, not after a long build.
    """
    import math

    from .commands import CommandScript, load_commands_file

    if not wants_session(args):
        return None
    if not (args.mesh_rate >= 0 and math.isfinite(args.mesh_rate)):
        raise InputError(f"--mesh-rate must be a finite number >= 0, got {args.mesh_rate}")
    return load_commands_file(args.commands) if args.commands else CommandScript()


def run_session_cli(args, tree, simulation, sim, startup, script=None):
    """``run`` with ``--commands``/``--record``: a headless session, recorded if asked.

    ``script``: the command script from :func:`check_session_args` (read again when None).
    """
    from .commands import CommandSettings
    from .record.writer import SessionRecorder
    from .session import run_session, session_metadata

    if script is None:
        script = check_session_args(args)
    settings = CommandSettings(frame_id=script.frame_id)
    rate = float(args.frame_rate or sim.config.frame_rate)
    recorded_settings = dict(simulation, frame_rate=rate)
    recorder = None
    if args.record:
        tree_bytes = None if args.no_record_tree else _tree_bytes(args.source, tree)
        recorder = SessionRecorder(args.record, tree=tree_bytes, settings=recorded_settings,
                                   tree_hash=tree.content_hash or tree.compute_hash(),
                                   record_tree=not args.no_record_tree, frame_rate=rate, source="headless",
                                   deterministic=True, block_when_full=True,
                                   metadata=session_metadata(settings, args.color_by, args.mesh_rate))
    from .cli import RunProgress, format_second, write_interrupted_json

    # one line per simulated second, as a run without a session prints; progress on a slow run
    progress = RunProgress(args.duration, rate, on_second=lambda second: print(format_second(second), flush=True),
                           progress=not getattr(args, "no_progress", False))
    stats = None
    try:
        try:
            summary = run_session(sim, args.duration, script, recorder, settings, frame_rate=rate,
                                  color_by=args.color_by, mesh_rate_hz=args.mesh_rate, on_frame=progress.frame)
            seconds = progress.finish()
        finally:
            stats = recorder.close() if recorder is not None else None
    except KeyboardInterrupt:  # the recording is closed (readable); the JSON holds the frames so far
        if stats is not None and not stats.error:
            print(f"{PROG}: recording closed: {stats.message_count} messages: {args.record}", file=sys.stderr)
        else:
            say_recorded(stats, args.record)
        if args.json:
            write_interrupted_json(args.json, progress, startup)
        raise
    frames = summary.frames
    sim_s = frames[-1]["time"] if frames else 0.0
    rtf = sim_s / summary.wall_seconds if summary.wall_seconds > 0 else float("inf")
    c = summary.commands
    rejected = sum(v for k, v in c.items() if k != "accepted")
    print(f"simulated {sim_s:.2f} s in {summary.wall_seconds:.2f} s wall ({rtf:.2f}x real time); "
          f"commands accepted {c.get('accepted', 0)}, rejected {rejected}")
    for ev in summary.events:
        if not ev.accepted:
            print(f"  rejected {ev.kind} at t={ev.time_ns * 1e-9:.3f} s: {ev.message}", file=sys.stderr)
    warn_not_applied(summary, args.duration)
    say_recorded(stats, args.record)
    if args.json:
        from .cli import write_json
        write_json(args.json, {"interrupted": False, "simulated_seconds": sim_s, "duration": args.duration,
                               "startup_seconds": startup, "wall_seconds": summary.wall_seconds, "seconds": seconds,
                               "frames": frames, "commands": c})
    return 0 if stats is None or not stats.error else 2


# ---------------------------------------------------------------------------- replay

def add_replay_args(p):
    p.add_argument("recording", help="MCAP recorded by tet-adaptive run --record, the node, or ros2 bag record")
    p.add_argument("--tree", metavar="FILE.npz", help="the tree, when the recording carries none")
    p.add_argument("--check", action="store_true", help="compare the replayed outputs with the recorded ones")
    p.add_argument("--tolerance", type=float, default=None, metavar="M",
                   help="mesh point tolerance for a node recording's --check (default 1e-6 m)")
    p.add_argument("--compare", metavar="CONFIG", help="also run the commands on full | level:N | T3:X and "
                   "write the comparison figures")
    p.add_argument("--out", metavar="DIR", help="where --compare writes figures (default: next to the recording)")
    p.add_argument("--record", metavar="OUT.mcap", help="record the replayed session")


def check_replay_args(args):
    """Refuse ``replay`` options that cannot apply (one line, exit 2), before the recording is read.

    ``--tolerance`` is the tolerance of ``--check`` (a finite number >= 0 of metres), ``--out``
    the folder of ``--compare``'s figures: without those they would be ignored.
    """
    import math

    if args.tolerance is not None and not (args.tolerance >= 0 and math.isfinite(args.tolerance)):
        raise InputError(f"--tolerance must be a finite number >= 0 (metres), got {args.tolerance}")
    if args.tolerance is not None and not args.check:
        raise InputError("--tolerance needs --check: it is the mesh point tolerance of the check")
    if args.out is not None and not args.compare:
        raise InputError("--out needs --compare: it is the folder of --compare's figures")


def cmd_replay(args):
    from .analysis.replay import NODE_TOLERANCE_M, load_replay_source, parse_compare, replay
    from .record.writer import SessionRecorder
    from .session import session_metadata

    from .cli import check_outputs, dir_outputs

    check_replay_args(args)
    overrides_b = parse_compare(args.compare) if args.compare else None
    compare_out = None
    if args.compare:  # an --out that cannot be written: said now, not after both replays
        from .schema.files import check_output_dir

        compare_out = check_output_dir(Path(args.out) if args.out else Path(args.recording).with_suffix("").parent / (
            Path(args.recording).stem + f"_compare_{args.compare.replace(':', '_')}"), "figure folder")
    figures = dir_outputs("--out" if args.out else "--compare", compare_out, COMPARE_FILES)
    if args.record:
        from .schema.files import check_output_file
        check_output_file(args.record, "recording")
    check_outputs([("--record", args.record)] + figures,
                  [("input recording", args.recording), ("tree file", args.tree)])
    source = load_replay_source(args.recording, tree_path=args.tree, check=args.check)
    if source.n_frames == 0 and not source.stock:  # ~/record on and off at once, or recovered before a frame
        print(f"{PROG}: warning: {args.recording} holds no frame: nothing to replay or check", file=sys.stderr)
        return 1
    if args.compare:  # a level the tree lacks: said now, not after the replay
        parse_compare(args.compare, source.tree)
    if args.tolerance is not None and source.deterministic:
        print(f"{PROG}: warning: --tolerance does not apply: {args.recording} is a headless recording, checked "
              f"bitwise", file=sys.stderr)
    rec = source.recording
    recorder = None
    if args.record:
        recorder = SessionRecorder(args.record, tree=source.recording.tree_bytes or _tree_bytes_of(source.tree),
                                   settings=source.settings, tree_hash=source.tree.content_hash,
                                   frame_rate=source.frame_rate, source="replay", deterministic=True,
                                   node_name=source.node_name, block_when_full=True,
                                   metadata={**session_metadata(source.command_settings, source.color_by,
                                                                source.mesh_rate_hz),
                                             "replayed_from": str(rec.path)})
        if source.initial_state is not None:
            from .record.state import STATE_ATTACHMENT, snapshot_to_bytes
            recorder.attach(STATE_ATTACHMENT, snapshot_to_bytes(source.initial_state))
    tol = NODE_TOLERANCE_M if args.tolerance is None else args.tolerance
    try:
        result = replay(source, check=args.check, recorder=recorder, tolerance=tol,
                        keep_positions=bool(args.compare))
    finally:
        rstats = recorder.close() if recorder is not None else None
    n = len(result.frames)
    sim_s = result.simulated_s  # summed over the segments a ~/reset splits it in
    kind = "stock ros2 bag" if source.stock else rec.metadata.get("source", "session")
    print(f"replayed {n} frames ({sim_s:.2f} s simulated) of a {kind} recording in {result.wall_seconds:.2f} s "
          f"({sim_s / result.wall_seconds if result.wall_seconds > 0 else float('inf'):.2f}x real time)")
    status = 0
    if result.check is not None:
        c = result.check
        if c.ok:
            print(f"check: {c.compared} outputs reproduced ({c.mode}"
                  + (f", max mesh point error {c.max_point_error_m:.3g} m" if c.mode != "bitwise" else "") + ")")
        else:
            print(f"check: outputs differ after {c.compared} compared ({c.mode}): first at {c.first_difference}")
            status = 1
    if not say_recorded(rstats, args.record):
        status = 2
    if args.compare:
        from .analysis.report import compare_figures

        run_b = replay(source, overrides=overrides_b, keep_positions=True)
        out = compare_out
        # run A is this replay of the recorded settings: its wall times were measured here, as run B's
        label_a = f"replayed ({source.settings.get('mode', 'adaptive')})"
        commands = [(ev.time_ns * 1e-9, ev.kind, ev.accepted, ev.reason)
                    for evs in source.events.values() for ev in evs]
        summary, paths = compare_figures(label_a, result, args.compare, run_b, 1.0 / source.frame_rate, out,
                                         commands)
        print(f"compare {label_a} vs {args.compare}: error mean {summary['error_mean_m'] * 1e3:.3f} mm, "
              f"max {summary['error_max_m'] * 1e3:.3f} mm; wall per frame "
              + ", ".join(f"{k} {v:.2f} ms" for k, v in summary["frame_wall_ms_mean"].items()))
        print("figures: " + ", ".join(str(p) for p in paths))
    return status


#: the files ``replay --compare`` writes into its folder (analysis.report.compare_figures)
COMPARE_FILES = ("tets_per_level.png", "frame_time.png", "error.png", "compare.json")
#: the files ``report`` writes into its folder (analysis.report.report)
REPORT_FILES = ("report.png", "summary.json")


def _tree_bytes_of(tree):
    import os
    import tempfile

    from .tree import save_tree

    fd, tmp = tempfile.mkstemp(suffix=".npz")
    os.close(fd)
    try:
        save_tree(tree, tmp)
        return Path(tmp).read_bytes()
    finally:
        os.unlink(tmp)


# ---------------------------------------------------------------------------- report

def add_report_args(p):
    p.add_argument("recording", help="MCAP recording")
    p.add_argument("--out", metavar="DIR", help="figure directory (default: RECORDING_report/ beside it)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--allow-incomplete", action="store_true", help="read a cut-short file up to its last chunk")


def cmd_report(args):
    from .analysis.report import format_summary, report
    from .record.reader import open_recording

    from .schema.files import check_output_dir

    from .cli import check_outputs, dir_outputs

    out = Path(args.out) if args.out else Path(args.recording).parent / (Path(args.recording).stem + "_report")
    check_output_dir(out, "figure folder")
    check_outputs(dir_outputs("--out", out, REPORT_FILES), [("input recording", args.recording)])
    rec = open_recording(args.recording, allow_incomplete=args.allow_incomplete)
    summary, paths = report(rec, out)
    if args.json:
        print(json_text(summary, indent=2))
    else:
        print(format_summary(summary))
        print("figures: " + ", ".join(str(p) for p in paths))
    return 0


# --------------------------------------------------------------------------- recover

def add_recover_args(p):
    p.add_argument("input", help="MCAP recording, typically cut short (SIGKILL, power loss)")
    p.add_argument("output", help="the rewritten, whole MCAP")


def cmd_recover(args):
    from .cli import check_outputs
    from .record.reader import recover

    from .schema.files import check_output_file

    check_output_file(args.output, "recovered recording")  # its folder, and never a device or FIFO
    check_outputs([("recover", args.output)], [("input recording", args.input)])
    kept, whole = recover(args.input, args.output)
    if kept == 0 and not whole:  # an empty output would read as a success
        print(f"{PROG}: warning: no message of {args.input} could be recovered: it was cut before its first "
              f"complete chunk; {args.output} holds no message", file=sys.stderr)
        return 1
    print(f"recovered {kept} messages into {args.output}"
          + (" (the input was already whole)" if whole else
             " (the input was cut short or damaged; kept every complete chunk)"))
    return 0


# ------------------------------------------------------------------------------ demo

#: the demo's script: push the tip down, let go, poke the top, push sideways (s, N, m)
DEMO_COMMANDS = """\
# tet-adaptive commands file (format: tet_adaptive_ros/commands.py, README "Sessions")
frame_id: world
commands:
  - at: 0.5
    wrench: {handle: tip, force: [0, 0, -3]}
  - at: 2.0
    wrench: {handle: tip, force: [0, 0, 0]}
  - at: 3.0
    poke: {point: [0.1, 0.04, 0.08]}
  - at: 4.0
    wrench: {handle: tip, force: [0, 2, 0]}
  - at: 5.0
    wrench: {handle: tip, force: [0, 0, 0]}
"""


def add_demo_args(p):
    p.add_argument("--out", default="tet_adaptive_demo", metavar="DIR", help="where the session goes "
                   "(default ./tet_adaptive_demo)")
    p.add_argument("--duration", type=float, default=6.0, help="simulated seconds, in (0, 1e7] (default 6)")


def cmd_demo(args):
    """Run a whole session on the node's default body: a scripted push, recorded, then reported."""
    import time

    from .analysis.report import format_summary, report
    from .bodies import resolve_body
    from .commands import CommandSettings, parse_commands
    from .record.reader import open_recording
    from .record.writer import SessionRecorder
    from .runner import check_duration
    from .session import run_session, session_metadata
    from .sim import Simulator, sim_config_from_dict

    import yaml

    check_duration(args.duration, "--duration")
    from .schema.files import check_output_dir

    out = check_output_dir(args.out, "demo folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:  # a folder check_output_dir allowed but the system refuses (/proc, /sys)
        raise InputError(f"cannot create the demo folder {out}: {exc.strerror or exc}") from None
    script_path = out / "push.yaml"
    script_path.write_text(DEMO_COMMANDS)
    script = parse_commands(yaml.safe_load(DEMO_COMMANDS), where=str(script_path))
    t0 = time.perf_counter()
    body = resolve_body(log=lambda m: print(m, file=sys.stderr))
    sim = Simulator(body.tree, sim_config_from_dict(body.simulation))
    sim.warm_up(log=lambda m: print(f"{PROG}: {m}", file=sys.stderr),
                warn=lambda m: print(f"{PROG}: warning: {m}", file=sys.stderr))
    print(f"{PROG}: default body ({len(sim.front_tets)} front tets, handles {', '.join(sim.handle_names)}), "
          f"start-up {time.perf_counter() - t0:.2f} s", file=sys.stderr)
    settings = CommandSettings(frame_id=script.frame_id)
    rate = float(sim.config.frame_rate)
    mcap = out / "session.mcap"
    recorder = SessionRecorder(mcap, tree=body.tree_path, settings=dict(body.simulation, frame_rate=rate),
                               tree_hash=body.tree.content_hash or body.tree.compute_hash(), frame_rate=rate,
                               source="headless", deterministic=True, block_when_full=True,
                               metadata=session_metadata(settings))
    try:
        summary = run_session(sim, args.duration, script, recorder, settings, frame_rate=rate)
    finally:
        stats = recorder.close()
    if stats.error:  # the recording has no summary: nothing to report
        say_recorded(stats, mcap)
        return 2
    sim_s = summary.frames[-1]["time"]
    print(f"simulated {sim_s:.2f} s in {summary.wall_seconds:.2f} s wall "
          f"({sim_s / summary.wall_seconds:.2f}x real time) with the script {script_path}")
    # the script is the demo's fixed one (written out to be edited and reused), not scaled to the
    # duration: a short demo says which of its pushes it did not get to
    warn_not_applied(summary, args.duration)
    rep, paths = report(open_recording(mcap), out / "report")
    print(format_summary(rep))
    print(f"\nrecording: {mcap.resolve()} ({stats.bytes / 1e6:.2f} MB, {stats.message_count} messages)")
    print("figures:   " + ", ".join(str(p.resolve()) for p in paths))
    print("open it:   Foxglove (app.foxglove.dev or the desktop app): Open local file -> session.mcap; add a "
          "3D panel (topic /tet_adaptive_sim/mesh) and a Plot panel (/tet_adaptive_sim/front_stats_typed.front_tets)")
    print(f"           on a ROS 2 Jazzy machine: ros2 bag play {mcap} --topics /tet_adaptive_sim/mesh /clock "
          "(and RViz with a Marker display on /tet_adaptive_sim/mesh)")
    print(f"again:     {PROG} replay {mcap} --check    |    {PROG} replay {mcap} --compare full")
    return 0
