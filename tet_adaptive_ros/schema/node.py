"""The ROS node's parameters (``sim_node`` / ``tet-adaptive node``) and their run-time changes.

:class:`NodeParams` declares every parameter once: type, range, unit, default, description and
whether it may change while the node runs (``runtime``). The node declares its ROS parameters
from :func:`parameter_table` and checks a ``set_parameters`` request with :func:`update_params`,
whose InputError message is the reason to put in the ``SetParametersResult``.
"""

from ..errors import InputError
from ._compat import pd
from .types import Flag, Strict, U, choice, count, one_line, real, text

Field = pd.Field


def _rate(lo, hi):
    return real(ge=lo, le=hi, unit=U.Hz)


Path = text(max_len=4096)
ColorBy = choice("youngs", "level", "strain")


class NodeParams(Strict):
    """Parameters of the simulation node (ROS 2 parameters, also ``config/params.yaml``).

    ``runtime=True``: may change while the node runs; any other change is rejected with the reason.
    ``tet_adaptive_ros.node_params`` derives the node's descriptors, config/params.yaml and the
    README's table from it.
    """

    tree_file: Path = Field("", description="tree file (.npz from `tet-adaptive build`) to simulate; wins over "
                                            "scene_file")
    scene_file: Path = Field("", description="scene YAML to build (cached) and simulate; empty and no tree_file: "
                                             "the built-in default body")
    mesh: Path = Field("", description="mesh file that fills ${mesh} in scene_file")
    frame_id: text(min_len=1, max_len=256) = Field("world", description="frame of every published header; "
                                                                        "commands must name it or a handle")
    sim_rate_hz: _rate(1.0, 1000.0) = Field(60.0, description="simulator frames per second of simulated time, "
                                                              "paced to real time", runtime=True)
    publish_rate_hz: _rate(0.5, 240.0) = Field(30.0, description="rate of ~/mesh and ~/front_stats (from the "
                                                                 "latest finished frame)", runtime=True)
    front_wireframe_rate_hz: _rate(0.0, 60.0) = Field(
        2.0, description="rate of ~/front (the front tets' edges); 0 = off", runtime=True)
    publish_clock: Flag = Field(False, description="publish /clock in simulated time", runtime=True)
    T3: real(ge=-1.0, le=100.0) = Field(-1.0, description="refinement threshold of the front's indicator; -1 = "
                                                          "the body's own (simulation.switching.T3)", runtime=True)
    color_by: ColorBy = Field(
        "youngs", description="mesh colour: youngs (log Young's modulus), level (front level) or strain (Green "
                              "strain norm)", runtime=True)
    command_timeout_s: real(ge=0.0, le=3600.0, unit=U.s) = Field(
        0.5, description="a wrench is zeroed after this long without a newer one (simulated time); 0 = never",
        runtime=True)
    max_force_n: real(ge=0.0, le=1.0e6, unit=U.N) = Field(
        100.0, description="largest accepted force (N) and torque (N m) magnitude; also the largest sum of the "
        "active pokes' forces", runtime=True)
    poke_radius: real(ge=1.0e-5, le=10.0, unit=U.m) = Field(
        0.01, description="rest-space radius of the patch a /clicked_point pushes", runtime=True)
    poke_force_n: real(ge=0.0, le=1.0e6, unit=U.N) = Field(
        2.0, description="total force of a poke, along the inward surface normal", runtime=True)
    poke_duration_s: real(ge=0.0, le=60.0, unit=U.s) = Field(0.3, description="how long a poke pushes (simulated "
                                                                              "time)", runtime=True)
    poke_max_distance: real(ge=0.0, le=10.0, unit=U.m) = Field(
        0.02, description="a clicked point farther than this from the surface is rejected", runtime=True)
    numba_threads: count(ge=0, le=256) = Field(
        1, description="threads of the simulation kernels; 0 = one per core. 1 is the safe default on a machine "
                       "whose other cores are busy (a parallel step waits for its slowest thread)", runtime=True)
    record: Flag = Field(False, description="record the session to record_path (MCAP); ~/record toggles it",
                         runtime=True)
    record_path: Path = Field("", description="recording file; empty: tet_adaptive_<date>_<time>.mcap in the "
                                              "working directory")
    record_overwrite: Flag = Field(False, description="replace an existing record_path; false refuses it (as ros2 bag "
                                                      "record does), so a recording is never lost", runtime=True)
    record_mesh_rate_hz: _rate(0.0, 240.0) = Field(10.0, description="rate of ~/mesh in a recording (simulated "
                                                                     "time)")
    record_tree: Flag = Field(True, description="attach the tree file to a recording (replay needs no other file); "
                                                "false records only its content hash", runtime=True)

    @pd.validator("T3")
    def _own_or_threshold(cls, value):  # noqa: N805 (pydantic passes the class)
        # the range [-1, 100] is what a ROS descriptor can say; between -1 and 0 is neither meaning
        if value < 0.0 and value != -1.0:
            raise ValueError("must be -1 (the body's own) or a threshold in [0, 100]")
        return value


def parameter_table(model=NodeParams):
    """List the parameters for ROS parameter descriptors, in declaration order.

    One dict per parameter: ``name, type ('double'|'integer'|'bool'|'string'), default, min, max,
    choices, unit, description, runtime``.
    """
    from .types import Choice, Count, Flag as _Flag, Real, Text
    rows = []
    for name, f in model.__fields__.items():
        t = f.type_
        kind = ("bool" if issubclass(t, _Flag) else "integer" if issubclass(t, Count) else
                "double" if issubclass(t, Real) else "string" if issubclass(t, (Text, Choice)) else "string")
        lo = getattr(t, "ge", None) if getattr(t, "gt", None) is None else t.gt
        hi = getattr(t, "le", None) if getattr(t, "lt", None) is None else t.lt
        rows.append({"name": name, "type": kind, "default": f.default, "min": lo, "max": hi,
                     "choices": list(getattr(t, "values", ())) or None, "unit": getattr(t, "unit", ""),
                     "description": f.field_info.description or "",
                     "runtime": bool(f.field_info.extra.get("runtime", False))})
    return rows


def node_params(values=None):
    """Validate a mapping of parameters into :class:`NodeParams`; InputError naming the parameter."""
    try:
        return NodeParams.validate(dict(values or {}))
    except pd.ValidationError as exc:
        raise InputError(one_line(exc, "", dict(values or {}))) from None


def update_params(current, changes):
    """Return a new :class:`NodeParams` with ``changes`` applied, or raise InputError with the reason.

    A parameter that is not ``runtime`` (e.g. ``tree_file``) cannot change while the node runs;
    setting it to its current value is fine.
    """
    changes = dict(changes)
    for name, value in changes.items():
        field = NodeParams.__fields__.get(name)
        if field is None:
            raise InputError(f"{name}: unknown parameter")
        if not field.field_info.extra.get("runtime", False) and value != getattr(current, name):
            raise InputError(f"{name}: cannot change while the node runs (restart the node)")
    return node_params({**current.dict(), **changes})
