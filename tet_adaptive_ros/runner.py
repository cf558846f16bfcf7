"""Headless runs: load a scene or a tree file into a Simulator and step it at a fixed rate.

ROS-free; the CLI's ``run`` subcommand and the benchmarks use it, and the node will drive the
same :class:`~tet_adaptive_ros.sim.Simulator` from a timer.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputError
from .sim import Simulator, sim_config_from_dict
from .tree import load_tree

SCENE_SUFFIXES = (".yaml", ".yml")


def check_duration(duration, what="duration"):
    """Return a run's ``duration`` [s] if it lies in the schema's ``simulation.duration`` range, (0, 1e7].

    Else an InputError naming ``what`` (the CLI's ``--duration``) and the range. ``inf`` is refused
    rather than read as 'until interrupted': a run's per-second lines, progress and JSON are of a
    known length, and Ctrl-C already stops any run keeping what it simulated.
    """
    from .schema.simulation import Simulation
    from .schema.types import check_field

    try:
        return float(check_field(Simulation, "duration", duration))
    except InputError as exc:  # 'duration: must be ...': name what the caller calls it
        raise InputError(f"{what}: {str(exc).split(': ', 1)[-1]}") from None


def load_simulation_source(path, variables=None, sim_overrides=None, progress=True):
    """``(tree, simulation dict)`` from a scene YAML (built now) or a tree file (.npz).

    A tree file carries the ``simulation:`` block of the scene it was built from.
    ``sim_overrides`` (dict) are merged over that block (top-level keys and one level deep).
    """
    path = Path(path)
    if path.suffix.lower() in SCENE_SUFFIXES:
        from .build import build_tree
        from .scene import load_scene
        scene = load_scene(path, variables=variables)
        tree, _ = build_tree(scene, progress=progress)
        sim = dict(scene.simulation or {})
    else:
        tree = load_tree(path)
        sim = json.loads(getattr(tree, "simulation", "{}") or "{}")
    for key, value in (sim_overrides or {}).items():
        if isinstance(value, dict) and isinstance(sim.get(key), dict):
            sim[key] = {**sim[key], **value}
        else:
            sim[key] = value
    return tree, sim


@dataclass
class RunSummary:
    """What a headless run did: per-frame stats and per-second aggregates."""

    frames: list = field(default_factory=list)     # FrameStats.as_dict() per frame
    seconds: list = field(default_factory=list)    # one dict per simulated second
    wall_seconds: float = 0.0
    startup_seconds: float = 0.0


def _peak(values):
    """Return the largest value that is not NaN; NaN when all are (frames a guard event left without a strain).

    ``np.nanmax`` gives the same but warns (``All-NaN slice encountered``) on stderr.
    """
    a = np.asarray(values, dtype=float)
    a = a[~np.isnan(a)]
    return float(a.max()) if a.size else float("nan")


def aggregate_second(frames):
    """Aggregate a simulated second's ``FrameStats.as_dict()`` list (frames, substeps, switches, peaks)."""
    return {
        "time": frames[-1]["time"],
        "frames": len(frames),
        "tets_per_level": frames[-1]["tets_per_level"],
        "substeps": int(sum(f["substeps"] for f in frames)),
        "wall_per_frame_ms": 1e3 * float(np.mean([f["wall_time"] for f in frames])),
        "refinements": int(sum(f["refinements"] for f in frames)),
        "coarsenings": int(sum(f["coarsenings"] for f in frames)),
        "hanging": frames[-1]["hanging"],
        "max_strain": _peak([f["max_strain"] for f in frames]) if frames else 0.0,
        "guard_events": int(sum(f["guard_events"] for f in frames)),
    }


class PerSecond:
    """Collect frames (``FrameStats.as_dict()``) into simulated seconds of ``round(frame_rate)`` frames.

    Each full second, and the partial one that :meth:`finish` closes, is aggregated
    (:func:`aggregate_second`), kept in ``seconds`` and handed to ``on_second(dict)``.
    """

    def __init__(self, frame_rate, on_second=None):
        self.frames_per_second = max(1, int(round(frame_rate)))
        self.on_second = on_second
        self.seconds = []
        self._bucket = []

    def add(self, frame):
        """Add one frame's stats dict; closes a second after every ``frames_per_second`` frames."""
        self._bucket.append(frame)
        if len(self._bucket) == self.frames_per_second:
            self._close()

    def finish(self):
        """Close the partial second at the end of a run, if any."""
        if self._bucket:
            self._close()

    def _close(self):
        agg = aggregate_second(self._bucket)
        self._bucket = []
        self.seconds.append(agg)
        if self.on_second:
            self.on_second(agg)


def run_headless(sim: Simulator, duration, frame_rate=None, on_second=None, on_frame=None):
    """Step ``sim`` for ``duration`` s at ``frame_rate`` Hz (default: the config's).

    ``on_second(dict)`` is called once per simulated second with the aggregate of its frames,
    ``on_frame(FrameStats)`` after every frame. Returns a :class:`RunSummary`.
    """
    rate = float(frame_rate or sim.config.frame_rate)
    if not (rate > 0 and np.isfinite(rate)):
        raise InputError(f"frame rate must be positive, got {frame_rate!r}")
    duration = check_duration(duration)
    n_frames = max(1, int(round(duration * rate)))
    summary = RunSummary()
    per_second = PerSecond(rate, on_second)
    t0 = time.perf_counter()
    for _ in range(n_frames):
        stats = sim.step(1.0 / rate)
        d = stats.as_dict()
        summary.frames.append(d)
        if on_frame:
            on_frame(stats)
        per_second.add(d)
    per_second.finish()
    summary.seconds = per_second.seconds
    summary.wall_seconds = time.perf_counter() - t0
    return summary


def make_simulator(tree, simulation):
    """Return a Simulator for ``tree`` with a ``simulation:`` dict (validated)."""
    return Simulator(tree, sim_config_from_dict(simulation))
