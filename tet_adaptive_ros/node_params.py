"""The node's parameters as the node and its documents need them (ROS-free).

They are declared once, in :class:`tet_adaptive_ros.schema.node.NodeParams` (type, range, unit,
default, description, whether it changes at run time); :data:`PARAMETERS` is that declaration
as a table. The rclpy node declares its parameters from it (``ParameterDescriptor``: type,
range, description) and validates values and changes with :func:`check` and
:func:`check_change` (the schema's own validation); ``config/params.yaml`` and the README's
table are generated from it (:func:`params_yaml`, :func:`markdown_table`), and a test keeps both
in step.
"""

from __future__ import annotations

from dataclasses import dataclass

from .errors import InputError
from .schema.node import node_params, parameter_table, update_params

_KINDS = {"double": "double", "integer": "int", "bool": "bool", "string": "string"}


@dataclass(frozen=True)
class Param:
    """One node parameter.

    ``kind``: bool | int | double | string; ``lo``/``hi`` the inclusive range of a number;
    ``choices`` the values of a string; ``runtime``: may change while the node runs (else a
    change is rejected with the reason).
    """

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
        """Return the reason ``value`` is not acceptable for this parameter, or None."""
        try:
            node_params({self.name: value})
        except InputError as exc:
            return str(exc)
        return None


PARAMETERS = tuple(
    Param(name=r["name"], kind=_KINDS[r["type"]], default=r["default"], description=r["description"],
          unit=r["unit"] or "", lo=r["min"], hi=r["max"], choices=tuple(r["choices"] or ()), runtime=r["runtime"])
    for r in parameter_table())
BY_NAME = {p.name: p for p in PARAMETERS}


def check(values):
    """Validate a full mapping of parameter values (start-up); InputError naming the parameter."""
    return node_params(values)


def check_change(current, changes):
    """Return the reason a run-time change ``{name: value}`` is refused, or None.

    ``current``: the parameters (a mapping) the change applies to. A change is refused when a
    value is out of range, of the wrong type, or of a parameter read at start-up.
    """
    try:
        update_params(node_params(current), changes)
    except InputError as exc:
        return str(exc)
    return None


def _yaml_value(value):
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    return repr(value)


def params_yaml(node_name="tet_adaptive_sim"):
    """Return the text of ``config/params.yaml``: every parameter with its default and a comment."""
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
    """Return the README's parameter table (Markdown)."""
    rows = ["| parameter | type | default | range | run time | description |", "|---|---|---|---|---|---|"]
    for p in PARAMETERS:
        rng = f"[{p.lo:g}, {p.hi:g}] {p.unit}".strip() if p.lo is not None else " \\| ".join(p.choices)
        default = _yaml_value(p.default).strip('"') or '""'
        rows.append(f"| `{p.name}` | {p.kind} | `{default}` | {rng} | {'yes' if p.runtime else 'no'} | "
                    f"{p.description} |")
    return "\n".join(rows) + "\n"


if __name__ == "__main__":  # pragma: no cover
    print(params_yaml(), end="")
