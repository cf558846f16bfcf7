"""Recording overhead, size and replay speed on the node's default body (issue 8's benchmark).

    python bench/recording.py --json OUT.json [--duration 30] [--repeats 3]

Runs the node's simulation path (the RealTimeRunner's frame: command boundary, step, the
``on_frame`` hook) unpaced, so every frame costs what it costs, on the node's default body
at default settings, with a scripted push: once without recording and once with the node's
:class:`NodeRecording` on the hook (frame statistics every frame, the mesh at 10 Hz, the
writer thread writing zstd chunks every second). Prints and writes:

- ``overhead_pct``: extra wall time per frame with recording (hook + the writer thread's
  competition for the cores and the GIL), % of the frame cost without it (best of repeats);
- ``overhead_pct_median_frame``: the same with the median frame (less sensitive to a busy machine);
- ``hook_ms_per_frame`` (mean), ``hook_ms_median``, ``hook_pct_of_frame``: the recording's cost
  on the simulation thread (copies of the frame's statistics and, at 10 Hz, of the render arrays;
  the encoding runs on the writer thread);
- ``mb_per_minute``: file size per minute of simulated time (``mb_per_hour`` too);
- ``replay_realtime_factor``: simulated s per wall s of ``replay`` on the recording (no check),
  and ``check_realtime_factor`` for ``replay --check``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _common import parse_bench_args, write_results  # noqa: E402
from tet_adaptive_ros.analysis.replay import load_replay_source, replay  # noqa: E402
from tet_adaptive_ros.bodies import resolve_body  # noqa: E402
from tet_adaptive_ros.commands import CommandProcessor, CommandSettings  # noqa: E402
from tet_adaptive_ros.realtime import SWITCH_INTERVAL_S  # noqa: E402
from tet_adaptive_ros.record.node_session import NodeRecording  # noqa: E402
from tet_adaptive_ros.sim import Simulator, sim_config_from_dict  # noqa: E402

FRAME_RATE = 60.0


def push(t):
    """Return the scripted command at simulated time t: push the tip down 1 s of every 4."""
    return (0.0, 0.0, -2.0) if (t % 4.0) < 1.0 else (0.0, 0.0, 0.0)


def run(body, duration, path=None):
    """Frames of ``duration`` s, recorded to ``path`` when given. Returns (frame costs s, hook s)."""
    import numba

    numba.set_num_threads(1)
    sim = Simulator(body.tree, sim_config_from_dict(body.simulation))
    sim.warm_up()
    proc = CommandProcessor(sim, CommandSettings(command_timeout_s=0.5))
    runner = SimpleNamespace(frame_dt=1.0 / FRAME_RATE, commands=proc,
                             mesh_builder=SimpleNamespace(color_by="youngs"))
    rec = None
    if path is not None:
        rec = NodeRecording(path, body, sim, runner, {"record_mesh_rate_hz": 10.0, "frame_id": "world"})
    costs, hooks = [], []
    last = None
    for _ in range(int(round(duration * FRAME_RATE))):
        t0 = time.perf_counter()
        events = proc.before_frame()
        f = push(sim.time)
        if f != last:
            events.append(proc.wrench("tip", f, (0, 0, 0)))
            last = f
        stats = sim.step(runner.frame_dt)
        t1 = time.perf_counter()
        if rec is not None:
            rec.after_frame(stats, events)
        t2 = time.perf_counter()
        costs.append(t2 - t0)
        hooks.append(t2 - t1)
    if rec is not None:
        rec.close()
    return costs, hooks


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", metavar="OUT.json")
    p.add_argument("--duration", type=float, default=30.0, help="simulated seconds per run (default 30)")
    p.add_argument("--repeats", type=int, default=3, help="paired runs; the best of each is kept")
    args = parse_bench_args(p, argv)
    sys.setswitchinterval(SWITCH_INTERVAL_S)  # as the node sets it (the writer thread shares the GIL)
    body = resolve_body()
    tmp = Path(tempfile.mkdtemp(prefix="tet_rec_bench_"))
    plain, recorded, hook, plain_med, rec_med, hook_med = [], [], [], [], [], []
    path = tmp / "bench.mcap"
    for _ in range(args.repeats):
        c, _ = run(body, args.duration)
        plain.append(sum(c) / len(c))
        plain_med.append(statistics.median(c))
        c, h = run(body, args.duration, path)
        recorded.append(sum(c) / len(c))
        rec_med.append(statistics.median(c))
        hook.append(sum(h) / len(h))
        hook_med.append(statistics.median(h))
    base, with_rec = min(plain), min(recorded)
    size = path.stat().st_size
    source = load_replay_source(path)
    t0 = time.perf_counter()
    result = replay(source)
    replay_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    checked = replay(source, check=True)
    check_s = time.perf_counter() - t0
    sim_s = result.frames[-1]["time"] - result.frames[0]["time"] + 1.0 / FRAME_RATE
    out = {
        "overhead_pct": 100.0 * (with_rec - base) / base,
        "frame_ms_without": 1e3 * base, "frame_ms_with": 1e3 * with_rec,
        "overhead_pct_median_frame": 100.0 * (min(rec_med) - min(plain_med)) / min(plain_med),
        "hook_ms_per_frame": 1e3 * min(hook), "hook_ms_median": 1e3 * min(hook_med),
        "hook_pct_of_frame": 100.0 * min(hook) / base,
        "mb_per_minute": size / 1e6 / (args.duration / 60.0),
        "mb_per_hour": size / 1e6 / (args.duration / 3600.0),
        "replay_realtime_factor": sim_s / replay_s,
        "check_realtime_factor": sim_s / check_s, "check_ok": checked.check.ok,
        "front_tets": result.frames[-1]["front_tets"], "duration_s": args.duration, "repeats": args.repeats,
        "render_points": int(3 * len(body.tree.render_faces)),
    }
    for k, v in out.items():
        print(f"{k:>24}: {v:.4g}" if isinstance(v, float) else f"{k:>24}: {v}")
    write_results(out, args.json, echo=False)
    return 0


if __name__ == "__main__":
    from _common import bench_main

    raise SystemExit(bench_main(main))
