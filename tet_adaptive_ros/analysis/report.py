"""Figures and tables of recordings and comparisons (matplotlib, Agg backend; ROS-free).

:func:`recording_series` reads a recording's statistics without simulating (FrontStats of
every frame, or the ``~/front_stats`` DiagnosticArray values when the typed channel is
absent, and the command log); :func:`report` plots them and returns a summary;
:func:`compare_figures` plots two replayed runs of the same commands against each other (the
paper's figures: tets per level over time, time per frame, average and maximum error).

A recording (or a replay) that spans a reset, or starts mid-session, has frame times that
restart at 0 or do not start at 0: the simulated time and the plots' time axis come from a
:class:`~tet_adaptive_ros.analysis.timeline.Timeline` of its segments, so ``simulated_s`` is
the sum of the segments' spans and the plots run along a continuous session time, the lines broken
(and a vertical line drawn) at each reset.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import topics
from ..commands import event_from_status
from ..msgs import decode_diagnostic_array, decode_front_stats
from ..schema.files import json_text, write_atomic
from .timeline import Timeline


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def recording_series(rec):
    """Return the per-frame arrays of a recording.

    A dict with ``time`` (s), ``tets_per_level`` (n, L), ``front_tets``, ``substeps``,
    ``wall_time`` (s), ``dt`` (s), ``tet_updates``, ``guard_events``, ``log_time_ns`` (the
    messages' log times) (n,), ``commands``: list of (time s, kind, accepted, reason) in recorded
    order, and ``command_log_time_ns`` (their messages' log times) and ``command_stock`` (True: a
    stock command topic, its time the receive time after the recording's start) beside them.
    A stock command was received, not judged: its ``accepted`` is None. The stock command topics
    are the node's own (:meth:`~tet_adaptive_ros.record.reader.Recording.node_topic`: its
    ``~/wrench`` and ``/clicked_point``), not any topic whose name ends the same.

    A statistics or command-log message that cannot be read (another tool's: a DiagnosticArray
    without a status, values that are not numbers, bytes that do not decode) is skipped and
    counted in ``unreadable`` (topic -> messages skipped).
    """
    meta = rec.metadata
    node = meta.get("node_name", topics.NODE_NAME)
    ns = meta.get("namespace", "/")
    typed = rec.topic(topics.FRONT_STATS_TYPED.resolved(node, ns)) or rec.topic("front_stats_typed")
    diag = rec.topic(topics.FRONT_STATS.resolved(node, ns)) or rec.topic("front_stats")
    rows = []
    log_times = []
    unreadable = {}

    def skip(topic):
        unreadable[topic] = unreadable.get(topic, 0) + 1

    if typed:
        for m in rec.messages([typed]):
            try:
                row = decode_front_stats(m.data)[2]
            except Exception:  # noqa: BLE001 (struct, index and text errors of bytes another tool wrote)
                skip(typed)
                continue
            rows.append(row)
            log_times.append(m.log_time)
    elif diag:
        for m in rec.messages([diag]):
            row = _diagnostic_row(m.data)
            if row is None:
                skip(diag)
                continue
            rows.append(row)
            log_times.append(m.log_time)
    commands = []
    log = rec.topic(topics.COMMAND_LOG.resolved(node, ns)) or rec.topic("command_log")
    if log:
        for m in rec.messages([log]):
            try:
                events = [event_from_status(st) for st in decode_diagnostic_array(m.data)[2]]
            except Exception:  # noqa: BLE001 (a status without the command log's keys, or bytes that do not decode)
                skip(log)
                continue
            commands += [(m.log_time, False, (ev.time_ns * 1e-9, ev.kind, ev.accepted, ev.reason)) for ev in events]
    else:
        for spec, kind in ((topics.WRENCH, "wrench"), (topics.CLICKED_POINT, "poke")):
            t = rec.node_topic(spec)
            if t:   # received, not judged: no command log says what the node made of it
                commands += [(m.log_time, True, ((m.log_time - rec.start_ns) * 1e-9, kind, None, ""))
                             for m in rec.messages([t])]
    commands.sort(key=lambda c: c[0])   # recorded order (a command log's times restart at a reset)
    n_levels = max((len(r.get("tets_per_level", [])) for r in rows), default=0)
    tpl = np.zeros((len(rows), n_levels), dtype=np.int64)
    for i, r in enumerate(rows):
        lv = r.get("tets_per_level", [])
        tpl[i, :len(lv)] = lv

    def col(name, dtype=float):
        return np.array([r.get(name, 0) for r in rows], dtype=dtype)

    return {"time": col("time"), "tets_per_level": tpl, "front_tets": col("front_tets", np.int64),
            "substeps": col("substeps", np.int64), "wall_time": col("wall_time"), "dt": col("dt"),
            "tet_updates": col("tet_updates", np.int64), "guard_events": col("guard_events", np.int64),
            "log_time_ns": np.array(log_times, dtype=np.int64), "commands": [c[2] for c in commands],
            "command_log_time_ns": np.array([c[0] for c in commands], dtype=np.int64),
            "command_stock": np.array([c[1] for c in commands], dtype=bool), "unreadable": unreadable}


#: the ``~/front_stats`` values a report reads, and their types (integers as such: counts and levels)
_DIAGNOSTIC_FIELDS = {"time": float, "wall_time": float, "dt": float, "front_tets": int, "substeps": int,
                      "tet_updates": int, "guard_events": int}


def _diagnostic_row(data):
    """Return a frame's values from a ``~/front_stats`` DiagnosticArray's CDR ``data``, or None if it holds none.

    None for bytes that do not decode, an array without a status, a status without ``time``,
    or a value the report reads (:data:`_DIAGNOSTIC_FIELDS`, ``tets_per_level``) that is not a
    finite number (a whole one for a count); other values are kept as numbers where they are
    ones, else as text.
    """
    try:
        statuses = decode_diagnostic_array(data)[2] if data else []
    except Exception:  # noqa: BLE001 (struct, index and text errors of bytes another tool wrote)
        return None
    if not statuses:
        return None
    vals = dict(statuses[0]["values"])
    if "time" not in vals:
        return None
    row = {}
    for k, v in vals.items():
        if k in ("tets_per_level", "tets_per_rate"):
            try:
                row[k] = [int(x) for x in v.split()]
            except ValueError:
                return None
        elif k in _DIAGNOSTIC_FIELDS:
            x = _num(v)
            if isinstance(x, str) or not np.isfinite(x) or (_DIAGNOSTIC_FIELDS[k] is int and x != int(x)):
                return None
            row[k] = _DIAGNOSTIC_FIELDS[k](x)
        else:
            row[k] = _num(v)
    return row


def _num(text):
    try:
        return int(text)
    except ValueError:
        try:
            return float(text)
        except ValueError:
            return text


def _recording_period(series, rec):
    rate = rec.frame_rate
    if rate:
        return 1.0 / rate
    t = series["time"]
    d = np.diff(t)
    d = d[d > 0]   # not across a reset
    return float(np.median(d)) if len(d) else 1.0 / 60.0


def frame_periods(series, rec):
    """Return each frame's period [s], (n,): its substeps times its step, where the frame says both.

    A node's ``sim_rate_hz`` can change during a session, so the recording's starting frame rate
    is only the fallback (for frames without ``substeps``/``dt``, e.g. another tool's recording).
    """
    fallback = _recording_period(series, rec)
    substeps = np.asarray(series.get("substeps", ()), dtype=float)
    dt = np.asarray(series.get("dt", ()), dtype=float)
    if substeps.shape != dt.shape:
        return np.full(len(series["time"]), fallback)
    own = substeps * dt
    return np.where(np.isfinite(own) & (own > 0), own, fallback)


def headroom(wall_time, period):
    """Return ``(per frame, overall)``: the frame ``period`` over the frames' compute ``wall_time`` [s].

    ``period`` [s] is one number or (n,) per frame (:func:`frame_periods`).

    This is headroom, how many times faster than real time the frames were computed (below 1: a
    frame took longer than its period), not the rate achieved: a recording's log times are
    simulated time (headless and node alike), so it holds no wall clock to set the simulated time
    against, and a node paced to real time runs at 1x whatever its headroom. Per frame NaN where
    no time was measured; overall the period over the mean compute time (0 without frames).
    """
    wall = np.asarray(wall_time, dtype=float)
    measured = wall > 0
    per_frame = np.full(len(wall), np.nan)
    periods = np.broadcast_to(np.asarray(period, dtype=float), wall.shape)
    per_frame[measured] = periods[measured] / wall[measured]
    total = float(wall.sum())
    return per_frame, (float(periods.sum() / total) if total > 0 else 0.0)


def timeline_summary(timeline):
    """Return the summary fields of a :class:`Timeline`: simulated time, resets, segments and their spans."""
    return {"simulated_s": timeline.simulated_s, "start_s": timeline.start_s, "resets": timeline.resets,
            "segments": timeline.n_segments, "segment_spans_s": [list(span) for span in timeline.spans]}


def summarize(rec, series):
    """Return the summary dict of a recording (what ``report`` prints and writes as JSON).

    ``simulated_s`` is the sum of the segments' spans (:mod:`~tet_adaptive_ros.analysis.timeline`),
    with ``resets``, ``segments``, ``segment_spans_s`` (each segment's own times) and ``start_s``
    (the simulated time the recording started at).

    Commands: ``commands_received`` counts the wrenches and pokes recorded; ``commands_accepted``
    and ``commands_rejected`` what a command log says the node made of them, and
    ``commands_judged`` whether one did (False for a stock bag's command topics, whose commands
    were received but not judged: none of them counts as accepted). ``unreadable_messages``:
    topic -> statistics or command-log messages skipped as unreadable (another tool's).
    """
    n = len(series["time"])
    period = frame_periods(series, rec)
    timeline = Timeline.of(series["time"], period)
    wall = series["wall_time"]
    per_frame, overall = headroom(wall, period)
    measured = per_frame[~np.isnan(per_frame)]
    cmds = series["commands"]
    return {
        "file": str(rec.path), "source": rec.metadata.get("source", "ros2 bag"),
        "complete": rec.complete, "messages": rec.message_count,
        "topics": {t: c["count"] for t, c in sorted(rec.channels.items())},
        "frames": n, **timeline_summary(timeline),
        "front_tets_mean": float(series["front_tets"].mean()) if n else 0.0,
        "front_tets_max": int(series["front_tets"].max()) if n else 0,
        "tets_per_level_last": series["tets_per_level"][-1].tolist() if n else [],
        "substeps_mean": float(series["substeps"].mean()) if n else 0.0,
        "frame_wall_ms_mean": 1e3 * float(wall.mean()) if n else 0.0,
        "frame_wall_ms_max": 1e3 * float(wall.max()) if n else 0.0,
        "headroom_mean": overall,
        "headroom_min": float(measured.min()) if len(measured) else 0.0,
        "guard_events": int(series["guard_events"].sum()) if n else 0,
        "commands_received": sum(1 for c in cmds if c[1] in ("wrench", "poke")),
        "commands_judged": not any(c[2] is None for c in cmds),
        "commands_accepted": sum(1 for c in cmds if c[2] is not None and c[2] and c[1] in ("wrench", "poke")),
        "commands_rejected": sum(1 for c in cmds if c[2] is not None and not c[2]),
        "unreadable_messages": dict(series.get("unreadable", {})),
    }


def format_summary(s):
    """Return the summary table as text."""
    lines = [f"{s['file']}: {s['source']} recording{'' if s['complete'] else ' (cut short)'}, "
             f"{s['messages']} messages, {s['frames']} frames, {s['simulated_s']:.2f} s simulated"
             + _segments_text(s)]
    rows = [("front tets (mean / max)", f"{s['front_tets_mean']:.0f} / {s['front_tets_max']}"),
            ("tets per level (last frame)", "/".join(map(str, s["tets_per_level_last"]))),
            ("substeps per frame (mean)", f"{s['substeps_mean']:.1f}"),
            ("frame wall time (mean / max)", f"{s['frame_wall_ms_mean']:.2f} / {s['frame_wall_ms_max']:.2f} ms"),
            ("headroom (period / compute, mean / worst)",
             f"{s['headroom_mean']:.2f}x / {s['headroom_min']:.2f}x"),
            ("guard events", str(s["guard_events"])),
            ("commands (accepted / rejected)", f"{s['commands_accepted']} / {s['commands_rejected']}")
            if s.get("commands_judged", True) else
            ("commands (received, not judged)", f"{s['commands_received']} (a stock bag: no command log says "
                                                f"what the node made of them)")]
    width = max(len(k) for k, _ in rows)
    lines += [f"  {k:<{width}}  {v}" for k, v in rows]
    lines += [f"  {count} {topic} message{'s' if count > 1 else ''} could not be read (skipped)"
              for topic, count in s.get("unreadable_messages", {}).items()]
    lines.append("  topics: " + ", ".join(f"{t} {c}" for t, c in s["topics"].items()))
    return "\n".join(lines)


def _segments_text(s):
    resets = s.get("resets", 0)
    text = f" in {s['segments']} segments ({resets} reset{'s' if resets > 1 else ''})" if resets else ""
    if abs(s.get("start_s", 0.0)) > 1e-6:
        text += f", from t = {s['start_s']:.2f} s"
    return text


def _reset_lines(ax, timeline):
    for t in timeline.reset_times:
        ax.axvline(t, color="tab:red", lw=1.0, ls="-", alpha=0.6)


def command_session_times(series, timeline):
    """Return the commands of ``series`` with their times on the session axis of ``timeline``.

    A command goes to the segment of the first frame logged after it (the frame it acted
    before); a command-log time is then continued as that segment's, a stock command (its time
    the receive time) is put one frame period before that frame.
    """
    commands = series.get("commands", [])
    n = len(timeline.time)
    log_ns, cmd_ns = series.get("log_time_ns", ()), series.get("command_log_time_ns", ())
    if not n or not commands or len(log_ns) != n or len(cmd_ns) != len(commands):
        return sequential_command_times(commands, timeline)
    j = np.minimum(np.searchsorted(log_ns, cmd_ns, side="right"), n - 1)
    own = np.array([c[0] for c in commands], dtype=float)
    placed = timeline.place(own, timeline.segment[j])
    stock = np.asarray(series.get("command_stock", np.zeros(len(commands), dtype=bool)), dtype=bool)
    placed = np.where(stock, timeline.session[j] - timeline.periods[j], placed)
    return [(float(t), *c[1:]) for t, c in zip(placed, commands)]


def sequential_command_times(commands, timeline):
    """Return ``commands`` (in recorded order, resets among them) with their times on the session axis.

    Each ``reset`` command starts the next segment of ``timeline``.
    """
    seg, out = 0, []
    for c in commands:
        if c[1] == "reset":
            seg += 1
        out.append((float(timeline.place(c[0], seg)), *c[1:]))
    return out


def _command_lines(ax, commands):
    for t, kind, accepted, _ in commands:   # accepted None: received, not judged (a stock bag)
        if kind in ("wrench", "poke"):
            ax.axvline(t, color="tab:red" if accepted is not None and not accepted else
                       ("tab:green" if kind == "poke" else "0.5"), lw=0.6, ls="--" if kind == "poke" else ":")


def _save_figure(fig, path):
    """Write ``fig`` as a PNG at ``path``, whole or not at all (a full disk leaves no truncated image)."""
    write_atomic(path, lambda fh: fig.savefig(fh, dpi=100, format="png"))


def _save_json(data, path):
    """Write ``data`` as strict JSON at ``path``, whole or not at all."""
    write_atomic(path, lambda fh: fh.write(json_text(data, indent=2)), mode="w")


def report(rec, out_dir):
    """Plot a recording's statistics into ``out_dir`` (``report.png``, ``summary.json``).

    The figure is :func:`report_figure`'s, the summary :func:`summarize`'s. Returns ``(summary
    dict, [paths written])``.
    """
    plt = _plt()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    s = recording_series(rec)
    summary = summarize(rec, s)
    fig = report_figure(s, frame_periods(s, rec), Path(rec.path).name)
    png = out_dir / "report.png"
    _save_figure(fig, png)
    plt.close(fig)
    js = out_dir / "summary.json"
    _save_json(summary, js)
    return summary, [png, js]


def _period_line(ax, timeline, period, label):
    """Draw the frame ``period`` [s] (one, or (n,) per frame) in ms: a line that follows it where it changed."""
    periods = np.broadcast_to(np.asarray(period, dtype=float), np.shape(timeline.time))
    if len(periods) and np.ptp(periods) > 1e-9 * periods.max():   # the frame rate changed: the period as a line
        ax.plot(*timeline.lines(1e3 * periods), color="k", lw=0.8, ls="--", label=label)
    else:
        first = float(np.asarray(period, dtype=float).flat[0]) if np.size(period) else 1.0 / 60.0
        ax.axhline(1e3 * first, color="k", lw=0.8, ls="--", label=label)


def report_figure(s, period, name):
    """Return the figure of :func:`report` for a :func:`recording_series` ``s`` (frame ``period`` s, one or (n,)).

    Four panels on one session-time axis (simulated time, continued across resets, each reset a
    solid red vertical line where the plotted lines break): front tets per level, substeps per
    frame, frame wall time, headroom (:func:`headroom`); commands as dashed (pokes) or dotted (wrenches) lines.
    """
    plt = _plt()
    timeline = Timeline.of(s["time"], period)
    t = timeline.session
    lines = timeline.lines
    fig, axes = plt.subplots(4, 1, figsize=(9, 10), sharex=True)
    ax = axes[0]
    if len(t):
        for lev in range(s["tets_per_level"].shape[1]):
            ax.plot(*lines(s["tets_per_level"][:, lev]), label=f"level {lev}")
        ax.plot(*lines(s["front_tets"]), "k-", lw=1, label="front")
    ax.set_ylabel("front tets")
    ax.set_title(f"{name}: front size per level (dashed/dotted lines: commands"
                 + ("; solid red: resets" if timeline.resets else "") + ")")
    if len(t):
        ax.legend(fontsize=8, ncol=4)
    axes[1].plot(*lines(s["substeps"]), color="tab:purple")
    axes[1].set_ylabel("substeps per frame")
    axes[2].plot(*lines(1e3 * s["wall_time"]), color="tab:orange", label="frame wall time")
    _period_line(axes[2], timeline, period, "frame period (real time)")
    axes[2].set_ylabel("ms")
    if len(t):
        axes[2].legend(fontsize=8)
    axes[3].semilogy(*lines(headroom(s["wall_time"], period)[0]), color="tab:blue")
    axes[3].axhline(1.0, color="k", lw=0.8, ls="--")
    axes[3].set_ylabel("headroom\n(frame period / compute time)")
    axes[3].set_xlabel("simulated time [s]" + (", continued across resets" if timeline.resets else ""))
    commands = command_session_times(s, timeline)
    for ax in axes:
        _command_lines(ax, commands)
        _reset_lines(ax, timeline)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def run_periods(run, frame_dt):
    """Return each frame's period [s] of a replayed ``run``, (n,): the one it was stepped with.

    A ReplayResult holds them (``frame_periods``: a recorded ``frame_rate`` change, the node's
    ``sim_rate_hz``, is replayed); a run without them has the one period ``frame_dt`` throughout.
    """
    own = getattr(run, "periods", None)
    if own is not None and len(own) == len(run.frames):
        return np.asarray(own, dtype=float)
    return np.full(len(run.frames), float(frame_dt))


def compare_figures(label_a, run_a, label_b, run_b, frame_dt, out_dir, commands=()):
    """Write the paper's comparison figures of two runs of the same commands into ``out_dir``.

    ``tets_per_level.png``, ``frame_time.png`` (each run's wall time per frame, and the frame
    period each frame had: :func:`run_periods`, ``frame_dt`` for a run without them),
    ``error.png`` (mean and max distance of the render vertices of run A from run B, the
    reference) and ``compare.json``. ``run_a``/``run_b`` are ReplayResults with positions;
    ``commands``: (time s, kind, accepted, reason) in recorded order, each ``reset`` among them
    starting the next segment. Plotted against session time, as :func:`report`. Returns
    ``(summary dict, [paths])``.
    """
    plt = _plt()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    n = min(len(run_a.frames), len(run_b.frames))
    periods = run_periods(run_a, frame_dt)[:n]
    timeline = Timeline.of([f["time"] for f in run_a.frames[:n]], periods)
    lines = timeline.lines
    xlabel = "simulated time [s]" + (", continued across resets" if timeline.resets else "")
    commands = sequential_command_times(commands, timeline)
    paths = []

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for label, run, style in ((label_a, run_a, "-"), (label_b, run_b, "--")):
        tpl = [f["tets_per_level"] for f in run.frames[:n]]
        L = max(len(x) for x in tpl)
        arr = np.array([x + [0] * (L - len(x)) for x in tpl])
        for lev in range(L):
            if arr[:, lev].any():
                ax.plot(*lines(arr[:, lev]), style, label=f"{label}: level {lev}")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("front tets")
    ax.set_title("tets per level over time")
    ax.legend(fontsize=7, ncol=2)
    _command_lines(ax, commands)
    _reset_lines(ax, timeline)
    fig.tight_layout()
    paths.append(out_dir / "tets_per_level.png")
    _save_figure(fig, paths[-1])
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(8, 4.5))
    wall = {}
    for label, run in ((label_a, run_a), (label_b, run_b)):
        w = np.array([f["wall_time"] for f in run.frames[:n]])
        wall[label] = w
        ax.plot(*lines(1e3 * w), label=f"{label} (mean {1e3 * w.mean():.2f} ms)")
    _period_line(ax, timeline, periods if n else frame_dt, "frame period")
    _reset_lines(ax, timeline)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("wall time per frame [ms]")
    ax.set_title("time per frame")
    ax.legend(fontsize=8)
    fig.tight_layout()
    paths.append(out_dir / "frame_time.png")
    _save_figure(fig, paths[-1])
    plt.close(fig)

    d = [np.linalg.norm(a - b, axis=1) for a, b in zip(run_a.positions[:n], run_b.positions[:n])]
    mean_err = np.array([x.mean() for x in d])
    max_err = np.array([x.max() for x in d])
    fig, ax = plt.subplots(figsize=(8, 4.5))
    ax.plot(*lines(1e3 * mean_err), label="average error")
    ax.plot(*lines(1e3 * max_err), label="maximum error")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(f"distance from {label_b} [mm]")
    ax.set_title(f"render-surface error of {label_a} against {label_b}")
    ax.legend(fontsize=8)
    _command_lines(ax, commands)
    _reset_lines(ax, timeline)
    fig.tight_layout()
    paths.append(out_dir / "error.png")
    _save_figure(fig, paths[-1])
    plt.close(fig)

    summary = {
        "frames": n, **timeline_summary(timeline), "a": label_a, "b": label_b,
        "frame_wall_ms_mean": {k: 1e3 * float(v.mean()) for k, v in wall.items()},
        "speedup_a_over_b": float(wall[label_b].sum() / wall[label_a].sum()) if wall[label_a].sum() > 0 else None,
        "front_tets_mean": {label_a: float(np.mean([f["front_tets"] for f in run_a.frames[:n]])),
                            label_b: float(np.mean([f["front_tets"] for f in run_b.frames[:n]]))},
        "error_mean_m": float(mean_err.mean()) if n else 0.0,
        "error_max_m": float(max_err.max()) if n else 0.0,
    }
    paths.append(out_dir / "compare.json")
    _save_json(summary, paths[-1])
    return summary, paths
