"""Shared pieces of the run-time benchmarks: cached trees, paired runs, error metric, plots."""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tet_adaptive_ros.build import build_tree  # noqa: E402
from tet_adaptive_ros.errors import InputError  # noqa: E402
from tet_adaptive_ros.schema.files import check_output_file  # noqa: E402
from tet_adaptive_ros.embedding import embed_hierarchy  # noqa: E402
from tet_adaptive_ros.sim import Simulator, sim_config_from_dict  # noqa: E402
from tet_adaptive_ros.sim.model import build_model  # noqa: E402
from tet_adaptive_ros.tree import load_tree, save_tree  # noqa: E402

CACHE = ROOT / "bench" / ".cache"
# the first 3 frames of a run (speedup_first_frames) take some tens of milliseconds adaptive, where
# a 2-core machine's timing noise is large: each is timed as the best of this many repeats
REPEAT_FIRST = 3


def parse_bench_args(ap, argv=None):
    """``ap.parse_args(argv)``, then refuse ``--json`` / ``--png`` paths that cannot be written.

    A bench runs for minutes: a results file in a missing folder or a figure folder that cannot
    be made must stop it at the start (argparse's usage error, exit 2), not at the end with
    nothing saved. ``--png DIR`` is created when missing.
    """
    args = ap.parse_args(argv)
    try:
        if getattr(args, "duration", None) is not None:   # 0 or -1 ran into a ZeroDivisionError or an empty stack
            from tet_adaptive_ros.runner import check_duration
            check_duration(args.duration, "--duration")
        if getattr(args, "switching", None) is not None and isinstance(args.switching, str):
            try:
                if not isinstance(json.loads(args.switching), dict):
                    raise ValueError("not a mapping")
            except ValueError as exc:
                raise InputError(f"--switching must be a JSON mapping such as '{{\"T3\": 0.05}}' ({exc})") from None
        if getattr(args, "replot", None) and not Path(args.replot).is_file():
            raise InputError(f"--replot {args.replot}: no such results file")
        if getattr(args, "json", None):
            check_output_file(args.json, "results file")
        if getattr(args, "png", None):
            folder = Path(args.png)
            try:
                folder.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise InputError(f"cannot make the figure folder {args.png}: {exc.strerror}") from None
            check_output_file(folder / "figure.png", "figure folder")
    except InputError as exc:
        ap.error(str(exc))
    return args


def bench_main(main):
    """Run a bench's ``main()`` and return its exit code; an input error is one line on stderr, exit 2.

    A bad value that the library refuses (``--cells 0``, ``--levels 9``, a results file that is
    not one) ends there with the library's message, not a traceback.
    """
    from tet_adaptive_ros.errors import TetAdaptiveError
    try:
        return main()
    except TetAdaptiveError as exc:
        print(f"{Path(sys.argv[0]).name}: error: {exc}", file=sys.stderr)
        return 2
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:   # --replot given a file that is no results JSON
        print(f"{Path(sys.argv[0]).name}: error: not a results file ({exc})", file=sys.stderr)
        return 2


def write_results(results, path, echo=True):
    """Print ``results`` as indented JSON (unless ``echo`` is False) and write it to ``path`` if given.

    The file is written whole or not at all (a ``.part`` file renamed into place), so an
    interrupted write never leaves half a results file where the last good one was.
    """
    text = json.dumps(results, indent=2) + "\n"
    if echo:
        print(text, end="", flush=True)
    if path:
        part = Path(str(path) + ".part")
        part.write_text(text)
        os.replace(part, path)


def cached_tree(scene, label):
    """Build ``scene`` (a SceneConfig) once; later calls load the cached tree file."""
    from tet_adaptive_ros.mesh.voxel import COVER_REVISION

    # the cover's revision only where the body is voxelised (box trees keep their caches)
    cover = COVER_REVISION if getattr(scene.body, "kind", "box") != "box" else None
    parts = (scene.body, scene.levels, scene.stiffness, scene.estimation) + ((cover,) if cover else ())
    key = hashlib.sha256(repr(parts).encode()).hexdigest()[:12]
    path = CACHE / f"{label}-{key}.tree.npz"
    if path.exists():
        return load_tree(path)
    CACHE.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    tree, _ = build_tree(scene, progress=True)
    tree.simulation = json.dumps(scene.simulation)
    save_tree(tree, path)
    print(f"built {label} tree in {time.perf_counter() - t0:.1f} s -> {path}", file=sys.stderr)
    return tree


def finest_vertices(tree):
    """Pool ids (K,) of the finest level's vertices and their embedding at every level."""
    ids = np.unique(tree.level_tets(tree.n_levels - 1))
    tet, bary = embed_hierarchy(tree.rest_positions[ids], tree.rest_positions, tree.tets,
                                tree.level_offsets, tree.tet_children)
    return ids, tet, bary


class _Run:
    """One simulator stepped a frame at a time, recording its wall times, stats and positions."""

    def __init__(self, model, simulation, embed, label, schedule=None, start=None):
        self.sim = Simulator(model, sim_config_from_dict(simulation))
        if start is not None:
            self.sim.restore(start)
        self.sim.warm_up()  # what a node does at start-up: no first-call cost in the timed frames
        self.embed, self.label, self.schedule = embed, label, schedule
        self.walls, self.stats, self.positions = [], [], []
        self.elapsed = 0.0

    def frame(self, k, rate):
        """Step frame ``k``; the first 3 are timed as the best of REPEAT_FIRST runs from the same state."""
        sim = self.sim
        if self.schedule:
            self.schedule(sim, k / rate)
        best = np.inf
        if k < 3:
            before = sim.snapshot()
        t_start = time.perf_counter()
        for attempt in range(REPEAT_FIRST if k < 3 else 1):
            if attempt:  # the same frame again from the same state (bitwise the same result)
                sim.restore(before)
            t0 = time.perf_counter()
            st = sim.step(1.0 / rate)
            best = min(best, time.perf_counter() - t0)
        self.elapsed += time.perf_counter() - t_start
        self.walls.append(best)
        self.stats.append(st.as_dict())
        self.positions.append(sim.interpolated_positions(self.embed[1], self.embed[2]).astype(np.float32))
        if (k + 1) % int(rate) == 0:
            print(f"  {self.label}: t={st.time:.2f} s  tets/level={st.tets_per_level}  substeps={st.substeps}  "
                  f"frame {1e3 * np.mean(self.walls[-int(rate):]):.1f} ms  wall {self.elapsed:.0f} s",
                  file=sys.stderr, flush=True)

    def result(self):
        """Return ``{"wall": (frames,) s, "stats": [FrameStats], "positions": (frames, K, 3) float32, "threads"}``.

        ``threads``: the thread policy's account (:meth:`ThreadPolicy.summary`), how much of the run
        had two threads: on this VM a second thread's worth changes from minute to minute.
        """
        return {"wall": np.array(self.walls), "stats": self.stats, "positions": np.stack(self.positions),
                "threads": self.sim.thread_policy.summary()}


def run_interleaved(model, simulations, duration, rate, embed, schedule=None, start=None):
    """Step several runs of one model in turn, a frame of each, and return ``{label: result}``.

    ``simulations`` maps a label to a ``simulation:`` dict; a result is ``_Run.result()``'s
    per-frame wall times, stats and finest-vertex positions. ``schedule(sim, t)`` is called
    before each frame (commands at frame boundaries); ``start`` is a snapshot to start from (its
    front too, then the mode's own switching). Interleaving makes the wall-time
    ratios fair on a machine whose speed drifts (this VM's changed by up to 2x within
    minutes): frame k of every run is timed within seconds of the others' frame k, not one
    whole run after another. Each run keeps its own simulator, so the results are those of
    separate runs (bitwise: nothing is shared but the read-only model).
    """
    runs = {label: _Run(model, sim, embed, label, schedule, start) for label, sim in simulations.items()}
    for k in range(int(round(duration * rate))):
        for r in runs.values():
            r.frame(k, rate)
    return {label: r.result() for label, r in runs.items()}


FULL = "full"  # the label of the full-resolution run in :func:`paired_runs`


def paired_runs(model, simulation, variants, duration, rate, embed, schedule=None, start=None, schedule_key="",
                reuse=False):
    """Run the full-resolution reference and the ``variants`` (label -> simulation dict) interleaved.

    Returns ``(full, {label: result})`` (results as :func:`run_interleaved`'s; ``full["interleaved"]`` says
    whether the full run was stepped with them). The full run is
    ``simulation`` in ``mode: finest``, stepped frame by frame in turn with the variants
    (:func:`run_interleaved`) so that their wall-time ratios compare like with like, and saved
    to bench/.cache. With ``reuse``, an identical earlier full run (tree, settings, duration,
    schedule) is loaded instead and only the variants run: for iterating on the adaptive side;
    its wall times are then those of the earlier run (a different moment of the machine), and a
    change of the simulator's code is not part of the key.
    """
    key = hashlib.sha256(json.dumps([model.tree.content_hash, simulation, duration, rate, schedule_key,
                                     start is not None], sort_keys=True, default=str).encode()).hexdigest()[:16]
    path = CACHE / f"full-{key}.npz"
    if reuse and path.exists():
        data = np.load(path, allow_pickle=False)
        print(f"  full: reused {path.name} (wall times from that run, not interleaved)", file=sys.stderr)
        full = {"wall": data["wall"], "positions": data["positions"], "stats": json.loads(str(data["stats"])),
                "threads": json.loads(str(data["threads"])) if "threads" in data.files else None,
                "interleaved": False}
        return full, run_interleaved(model, variants, duration, rate, embed, schedule, start)
    if FULL in variants:
        raise ValueError(f"the label {FULL!r} is the full run's")
    results = run_interleaved(model, {FULL: dict(simulation, mode="finest"), **variants}, duration, rate, embed,
                              schedule, start)
    full = dict(results.pop(FULL), interleaved=True)
    CACHE.mkdir(parents=True, exist_ok=True)
    np.savez(path, wall=full["wall"], positions=full["positions"], stats=json.dumps(full["stats"]),
             threads=json.dumps(full["threads"]))
    return full, results


def compare(full, adaptive, length):
    """Return the figures of issue 3 from a full-resolution and an adaptive run of the same length."""
    wf, wa = full["wall"], adaptive["wall"]
    n = len(wf)
    tenth = max(1, n // 10)
    err = np.linalg.norm(adaptive["positions"].astype(np.float64) - full["positions"], axis=2) / length
    ratios = [wa[i:i + tenth].sum() / wf[i:i + tenth].sum() for i in range(0, n - tenth + 1, tenth)]
    worst_frame, worst_vertex = np.unravel_index(int(np.argmax(err)), err.shape)
    # the same ratio in tet force evaluations: what the speed-up would be on a machine whose
    # speed does not change between the two runs (this VM's does, by up to 2x within minutes)
    updates = [sum(s["tet_updates"] for s in r["stats"]) for r in (full, adaptive)]
    stepping = [sum(s["step_time"] for s in r["stats"]) for r in (full, adaptive)]
    return {
        "speedup_updates": float(updates[0] / max(updates[1], 1)),
        "speedup_first_frames": float(wf[:3].sum() / wa[:3].sum()),
        "speedup_tenth": float(wf[:tenth].sum() / wa[:tenth].sum()),
        "speedup_total": float(wf.sum() / wa.sum()),
        "cost_ratio_worst": float(max(ratios)),
        "err_avg": float(err.mean()),
        "err_max": float(err.max()),
        "err_max_frame": int(worst_frame),
        "err_max_vertex": int(worst_vertex),
        "tets_start": int(adaptive["stats"][0]["front_tets"]),
        "tets_end": int(adaptive["stats"][-1]["front_tets"]),
        "tets_full": int(full["stats"][0]["front_tets"]),
        # the substeps' cost per tet update of each run (the rest of the wall-time gap is switching)
        "ns_per_tet_update": {"full": 1e9 * stepping[0] / max(updates[0], 1),
                              "adaptive": 1e9 * stepping[1] / max(updates[1], 1)},
        "threads": {"full": full.get("threads"), "adaptive": adaptive.get("threads")},
        "err_avg_per_frame": err.mean(axis=1),
        "err_max_per_frame": err.max(axis=1),
    }


def plots(outdir, prefix, full, adaptive, cmp, rate, sweep=None):
    """PNG figures: tets per level over time, time per frame, error over time, the T3 sweep."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    t = np.arange(1, len(full["wall"]) + 1) / rate

    def figure(name, curves, **axes):
        fig, ax = plt.subplots(figsize=(7, 4))
        for y, style, label in curves:
            ax.plot(t, y, style, label=label, lw=2 if label == "adaptive, all" else 1.5)
        ax.set(xlabel="time [s]", **axes)
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(outdir / f"{prefix}_{name}.png", dpi=120)
        plt.close(fig)

    levels = np.array([s["tets_per_level"] for s in adaptive["stats"]])
    figure("tets", [(levels[:, lev], "-", f"adaptive, level {lev}") for lev in range(levels.shape[1])]
           + [(levels.sum(axis=1), "k-", "adaptive, all"),
              ([s["front_tets"] for s in full["stats"]], "k--", "full resolution")],
           ylabel="tets on the front", yscale="log", title="Tets per level (Fig. 7a)")
    figure("time", [(1e3 * adaptive["wall"], "-", "adaptive"), (1e3 * full["wall"], "--", "full resolution")],
           ylabel="wall time per frame [ms]", yscale="log", title="Time per frame (Fig. 8)")
    figure("error", [(100 * cmp["err_avg_per_frame"], "-", "average"),
                     (100 * cmp["err_max_per_frame"], ":", "maximum")],
           ylabel="error [% of longest edge]", title="Error vs full resolution (Fig. 7b)")

    if sweep:
        fig, ax = plt.subplots(figsize=(6, 4))
        e = [100 * s["err_max"] for s in sweep]
        ax.plot(e, [s["speedup_tenth"] for s in sweep], "o-", label="first tenth")
        ax.plot(e, [s["speedup_total"] for s in sweep], "s-", label="whole run")
        for s, x in zip(sweep, e):
            ax.annotate(f"T3={s['T3']:g}", (x, s["speedup_tenth"]), fontsize=7)
        ax.set(xlabel="max error [% of longest edge]", ylabel="speed-up vs full resolution",
               xscale="log", yscale="log", title="T3 trade-off")
        ax.legend()
        fig.tight_layout()
        fig.savefig(outdir / f"{prefix}_sweep.png", dpi=120)
        plt.close(fig)


def body_panels(outdir, filename, results, draw, xlabel):
    """Save ``outdir/filename``: one log-log panel per body of ``results`` (dicts with a "name").

    ``draw(ax, result)`` plots the body's runs as max error [% of length] against ``xlabel``'s
    speed-up; each panel gets the 1 % line, its title, axes and legend.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, len(results), figsize=(3.6 * len(results), 3.4), squeeze=False)
    for ax, r in zip(axes[0], results):
        draw(ax, r)
        ax.axhline(1.0, color="k", lw=0.8, ls=":")
        ax.set(title=r["name"], xlabel=xlabel, ylabel="max error [% of length]", xscale="log", yscale="log")
        ax.legend(fontsize=7)
    fig.tight_layout()
    Path(outdir).mkdir(parents=True, exist_ok=True)
    fig.savefig(Path(outdir) / filename, dpi=120)
    plt.close(fig)


def public(cmp):
    """Return the JSON-able part of compare()'s result."""
    return {k: v for k, v in cmp.items() if not k.endswith("_per_frame")}


__all__ = ["cached_tree", "finest_vertices", "run_interleaved", "paired_runs", "compare", "plots", "body_panels",
           "public", "build_model", "ROOT"]
