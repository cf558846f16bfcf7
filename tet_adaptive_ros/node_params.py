"""The node's parameters, written once (ROS-free): name, type, default, range, unit, whether it
changes at run time, and what it does.

The rclpy node declares its parameters (with ``ParameterDescriptor``: type, range, description)
from :data:`PARAMETERS`; ``config/params.yaml`` and the README's table are generated from it
(:func:`params_yaml`, :func:`markdown_table`), and a test keeps both in step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .commands import CommandSettings
from .render import COLOR_BY

_CMD = CommandSettings()


@dataclass(frozen=True)
class Param:
    """One node parameter. ``kind``: bool | int | double | string; ``lo``/``hi`` the inclusive
    range of a number; ``choices`` the values of a string; ``runtime``: may change while the
    node runs (else a change is rejected with the reason)."""

    name: str
    kind: str
    default: object
    description: str
    unit: str = ""
    lo: float | None = None
    hi: float | None = None
    choices: tuple = ()
    runtime: bool = False

    def check(self, value):
        """The reason ``value`` is not acceptable, or None."""
        types = {"bool": (bool,), "int": (int,), "double": (float, int), "string": (str,)}[self.kind]
        if isinstance(value, bool) and self.kind != "bool" or not isinstance(value, types):
            return f"{self.name} must be of type {self.kind}, got {value!r}"
        if self.kind in ("int", "double"):
            if not math.isfinite(value):
                return f"{self.name} must be finite, got {value!r}"
            if (self.lo is not None and value < self.lo) or (self.hi is not None and value > self.hi):
                return f"{self.name} = {value!r} is outside [{self.lo:g}, {self.hi:g}]"
        if self.choices and value not in self.choices:
            return f"{self.name} must be one of {', '.join(self.choices)}, got {value!r}"
        return None


PARAMETERS = (
    Param("tree_file", "string", "", "tree file (.npz from `tet-adaptive build`) to simulate; wins over scene_file"),
    Param("scene_file", "string", "", "scene YAML to build (cached) and simulate; empty and no tree_file: "
          "the built-in default body"),
    Param("mesh", "string", "", "mesh file that fills ${mesh} in scene_file"),
    Param("frame_id", "string", "world", "frame of every published header; commands must name it or a handle"),
    Param("sim_rate_hz", "double", 60.0, "simulator frames per second of simulated time, paced to real time",
          "Hz", 1.0, 1000.0, runtime=True),
    Param("publish_rate_hz", "double", 30.0, "rate of ~/mesh and ~/front_stats (from the latest finished frame)",
          "Hz", 0.5, 240.0, runtime=True),
    Param("front_wireframe_rate_hz", "double", 2.0, "rate of ~/front (the front tets' edges); 0 = off",
          "Hz", 0.0, 60.0, runtime=True),
    Param("publish_clock", "bool", False, "publish /clock in simulated time", runtime=True),
    Param("T3", "double", -1.0, "refinement threshold of the front's indicator; -1 = the body's own "
          "(simulation.switching.T3)", "", -1.0, 100.0, runtime=True),
    Param("color_by", "string", "youngs", "mesh colour: youngs (log Young's modulus), level (front level) "
          "or strain (Green strain norm)", choices=COLOR_BY, runtime=True),
    Param("command_timeout_s", "double", 0.5, "a wrench is zeroed after this long without a newer one "
          "(simulated time); 0 = never", "s", 0.0, 3600.0, runtime=True),
    Param("max_force_n", "double", _CMD.max_force_n, "largest accepted force (N) and torque (N m) magnitude",
          "N", 0.0, 1.0e6, runtime=True),
    Param("poke_radius", "double", _CMD.poke_radius, "rest-space radius of the patch a /clicked_point pushes",
          "m", 1.0e-5, 10.0, runtime=True),
    Param("poke_force_n", "double", _CMD.poke_force_n, "total force of a poke, along the inward surface normal",
          "N", 0.0, 1.0e6, runtime=True),
    Param("poke_duration_s", "double", _CMD.poke_duration_s, "how long a poke pushes (simulated time)",
          "s", 0.0, 60.0, runtime=True),
    Param("poke_max_distance", "double", _CMD.poke_max_distance, "a clicked point farther than this from the "
          "surface is rejected", "m", 0.0, 10.0, runtime=True),
    Param("numba_threads", "int", 1, "threads of the simulation kernels; 0 = one per core. 1 is the safe "
          "default on a machine whose other cores are busy (a parallel step waits for its slowest thread)",
          "", 0, 256, runtime=True),
    Param("record", "bool", False, "record the session to record_path (MCAP); ~/record toggles it", runtime=True),
    Param("record_path", "string", "", "recording file; empty: tet_adaptive_<date>_<time>.mcap in the "
          "working directory"),
    Param("record_mesh_rate_hz", "double", 10.0, "rate of ~/mesh in a recording (simulated time)", "Hz",
          0.0, 240.0),
)

BY_NAME = {p.name: p for p in PARAMETERS}


def _yaml_value(value):
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    return repr(value)


def params_yaml(node_name="tet_adaptive_sim"):
    """The text of ``config/params.yaml``: every parameter with its default and a comment."""
    lines = ["# Parameters of the tet_adaptive_ros node (generated from tet_adaptive_ros/node_params.py;",
             "# `python -m tet_adaptive_ros.node_params > config/params.yaml` rewrites it).",
             "# (r) marks those that may change while the node runs (ros2 param set).",
             f"{node_name}:", "  ros__parameters:"]
    for p in PARAMETERS:
        rng = f" [{p.lo:g}, {p.hi:g}]" if p.lo is not None else ""
        rng += f" ({' | '.join(p.choices)})" if p.choices else ""
        unit = f" {p.unit}" if p.unit else ""
        lines.append(f"    # {p.description}{rng}{unit}{' (r)' if p.runtime else ''}")
        lines.append(f"    {p.name}: {_yaml_value(p.default)}")
    return "\n".join(lines) + "\n"


def markdown_table():
    """The README's parameter table (Markdown)."""
    rows = ["| parameter | type | default | range | run time | description |", "|---|---|---|---|---|---|"]
    for p in PARAMETERS:
        rng = f"[{p.lo:g}, {p.hi:g}] {p.unit}".strip() if p.lo is not None else " \\| ".join(p.choices)
        default = _yaml_value(p.default).strip('"') or '""'
        rows.append(f"| `{p.name}` | {p.kind} | `{default}` | {rng} | {'yes' if p.runtime else 'no'} | "
                    f"{p.description} |")
    return "\n".join(rows) + "\n"


if __name__ == "__main__":  # pragma: no cover
    print(params_yaml(), end="")
