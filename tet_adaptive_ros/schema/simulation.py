"""The ``simulation:`` block of a scene (also stored in a tree file): the simulator's settings.

Every key, its type, range, unit and default is declared once here; ``SimConfig``
(``tet_adaptive_ros.sim.config``) is the flat view the simulator reads, and the README table
and ``tet-adaptive schema simulation`` are generated from these declarations.
"""

from typing import Optional

from ._compat import pd
from .geometry import (GEOMETRIES, SHAPES, BoxShape, CapsuleShape, Name, SphereShape, _Named,
                       flat_shape_models)
from .types import (Flag, Leaf, Strict, U, choice, count, fail_at, power_of_two, real, seq, show,
                    vec3)

Field = pd.Field

#: deepest tree the package builds (levels = subdivisions; the tree has levels + 1 levels)
MAX_LEVELS = 4
#: most regions in one list (fixed, handles, stiffness regions)
MAX_REGIONS = 1000
#: largest force (N) or torque (N m) component accepted on a handle
MAX_LOAD = 1.0e6

Load = vec3(ge=-MAX_LOAD, le=MAX_LOAD)
Mode = choice("adaptive", "finest", "level")
Element = choice("linear", "quadratic")
IntegratorType = choice("explicit", "implicit")
Indicator = choice("strain", "traction", "residual")


class Damping(Strict):
    """Damping of the explicit integration."""

    kelvin_voigt: real(ge=0.0, le=1.0, unit=U.s) = Field(
        1.0e-4, description="Kelvin-Voigt time: a stress C * kelvin_voigt * strain rate (leaves rigid motion alone)")
    mass: real(ge=0.0, le=1.0e6, unit=U.per_s) = Field(
        0.0, description="mass-proportional damping rate (damps rigid motion too; for settling)")


class Multirate(Strict):
    """Multi-rate stepping (``multirate: true|false`` is short for ``{enabled: ...}``)."""

    enabled: Flag = Field(True, description="each tet steps at the largest power-of-2 multiple of the fine "
                                            "substep its own CFL bound allows")
    max_ratio: power_of_two(ge=1, le=1024) = Field(8, description="largest step ratio between classes")


class Integrator(Strict):
    """Time integration (``integrator: explicit|implicit`` is short for ``{type: ...}``; see sim/implicit.py)."""

    type: IntegratorType = Field(
        "explicit", description="explicit: CFL-bound multi-rate symplectic Euler; implicit: backward Euler, "
                                "Newton with matrix-free Jacobi-preconditioned conjugate gradients")
    steps_per_frame: count(ge=1, le=4096) = Field(
        1, description="(implicit) backward-Euler steps per frame, whatever the CFL bound")
    newton_iterations: count(ge=1, le=50) = Field(
        1, description="(implicit) most Newton iterations per step (1: one linearised solve, Baraff-Witkin)")
    newton_tolerance: real(ge=0.0, le=1.0) = Field(
        1.0e-3, description="(implicit) Newton stops once the residual force is below this fraction of "
                            "the step's first")
    cg_tolerance: real(gt=0.0, le=1.0) = Field(
        1.0e-3, description="(implicit) conjugate gradients stop at this residual over the right-hand side (2-norm)")
    cg_max_iterations: count(ge=1, le=100_000) = Field(
        200, description="(implicit) most conjugate-gradient iterations per Newton iteration")


class AutoOrCoord(Leaf):
    """A height in m, or ``auto`` (or null): the body's lowest rest point."""

    unit = "m"

    @classmethod
    def type_text(cls):
        return "number | auto"

    @classmethod
    def range_text(cls):
        return "|z| <= 1e4"

    @classmethod
    def validate(cls, value):
        if value is None or value == "auto":
            return None
        from .geometry import Coord
        try:
            return Coord.validate(value)
        except (TypeError, ValueError):
            raise ValueError(f"must be auto or a number in [-1e4, 1e4] (m), got {show(value)}") from None


class Ground(Strict):
    """A ground plane z = const with Coulomb friction (``ground: true|false`` is short for ``{enabled: ...}``)."""

    enabled: Optional[Flag] = Field(None, description="default: true when the ground block sets any key")
    z: AutoOrCoord = Field(None, description="height of the plane; auto = the body's lowest rest point")
    friction: real(ge=0.0, le=10.0) = Field(0.5, description="Coulomb friction coefficient")


class Switching(Strict):
    """Refinement and coarsening of the front (METHOD.md section 3)."""

    T3: real(ge=0.0, le=1.0e6) = Field(
        0.1, description="refine a front tet whose indicator exceeds T3 (strain jump to a face neighbour over "
                         "max(largest strain, strain_floor), times 2^(-size_exponent * level))")
    strain_floor: real(ge=0.0, le=1.0e3) = Field(0.05, description="floor of the indicator's strain scale")
    size_exponent: real(ge=0.0, le=4.0) = Field(2.0, description="weight of a tet's size in the indicator")
    coarsen_hysteresis: real(ge=0.0, le=1.0) = Field(
        0.8, description="children coarsen only with strains inside this fraction of the parent's valid range")
    coarsen_indicator: real(ge=0.0, le=1.0) = Field(
        0.3, description="children coarsen below coarsen_indicator * T3")
    coarsen_midpoint_tol: real(ge=0.0, le=1.0) = Field(
        3e-4, description="how far (fraction of the body's longest bounding-box edge) the children's edge "
                          "midpoints may lie off the parent's straight edges when it coarsens (the parent's "
                          "quadratic field, for quadratic elements)")
    max_bounds_gap: real(ge=0.0, le=1.0e6) = Field(
        0.1, description="in adaptive mode, tets whose leaves' Voigt-Reuss gap (the tree's C_bounds_gap) exceeds "
                         "this are never on the front, whatever the strain: a constant-strain tet cannot stand for "
                         "layers or an interface in or beside it (1e6 turns the rule off)")
    indicator: Indicator = Field(
        "strain", description="what the refinement indicator compares: the strain jump to a face neighbour, the "
                              "stress traction jump on the shared face (continuous across material interfaces, so "
                              "an inhomogeneous body refines only where it is not resolved), or the residual: how "
                              "far the next finer level would move the tet's edge midpoints (see residual_tol)")
    residual_tol: real(ge=0.0, le=1.0) = Field(
        1e-4, description="with indicator residual: refine a front tet whose edge midpoints the next finer level "
                          "would move by more than this fraction of the body's longest bounding-box edge; its "
                          "children coarsen once theirs lie within coarsen_indicator times it (or within "
                          "coarsen_midpoint_tol, if smaller) of its straight edges")
    stress_offset: Flag = Field(
        True, description="a tet that coarsens keeps the difference between its children's forces and its own as "
                          "a prestress (its stress offset), so that it starts in their equilibrium instead of "
                          "springing back; dropped when it refines or unloads")
    coarsen_batch: real(ge=0.0, le=1.0) = Field(
        0.03, description="a front update that only coarsens waits until its coarsenings would remove this fraction "
                          "of the front's tets (or a refinement rebuilds the front anyway): a front change costs a "
                          "rebuild of the layout that a few coarsened tets do not repay")
    update_every: count(ge=1, le=1_000_000, unit=U.frames) = Field(1, description="frames between front updates")
    min_dwell: count(ge=0, le=1_000_000, unit=U.frames) = Field(10, description="frames a refined tet stays refined")


class Guard(Strict):
    """Divergence guard: a substep whose strains exceed the limit is retried on a finer front."""

    strain_limit: real(ge=1.0e-6, le=1.0e3) = Field(1.0, description="largest strain component accepted")
    max_retries: count(ge=0, le=12) = Field(4, description="retries of a frame before the state is reset")


class _Loaded(Strict):
    force: Load = Field((0.0, 0.0, 0.0), description="initial force on the handle [x, y, z], N (spread "
                                                     "over its vertices by mass)")
    torque: Load = Field((0.0, 0.0, 0.0), description="initial torque about the handle's centre [x, y, z], N m")


class _VertexIds(_Named):
    vertices: seq(count(ge=0, le=2 ** 31 - 1), min_len=1, max_len=10_000_000) = Field(
        ..., description="pool vertex ids (instead of a shape)")


class _Nested(_Named):
    box: Optional[BoxShape] = Field(None, description="{min, max}: the keys of shape box")
    sphere: Optional[SphereShape] = Field(None, description="{center, radius}: the keys of shape sphere")
    capsule: Optional[CapsuleShape] = Field(None, description="{a, b, radius}: the keys of shape capsule")
    tube: Optional[CapsuleShape] = Field(None, description="same as capsule")

    @pd.root_validator(skip_on_failure=True)
    def _one_shape(cls, values):
        given = [k for k in SHAPES if values.get(k) is not None]
        if len(given) != 1:
            fail_at((), f"needs exactly one of box, sphere, capsule, tube; got {', '.join(given) or 'none'}")
        return values


_FIXED_FORMS = {"flat": flat_shape_models(_Named, "Fixed"), "nested": type("FixedNested", (_Nested,), {}),
                "vertices": type("FixedVertices", (_VertexIds,), {})}
_HANDLE_FORMS = {"flat": flat_shape_models(type("_NamedLoaded", (_Named, _Loaded), {}), "Handle"),
                 "nested": type("HandleNested", (_Nested, _Loaded), {}),
                 "vertices": type("HandleVertices", (_VertexIds, _Loaded), {})}


class _RegionForm(Leaf):
    """A set of vertices: ``shape:`` with its keys, a ``box:``/``sphere:``/``capsule:`` mapping, or ``vertices:``."""

    forms = _FIXED_FORMS
    role = "fixed region"
    variant_word = "form"

    @classmethod
    def type_text(cls):
        return "mapping"

    @classmethod
    def variants(cls):
        """(label, model) of each accepted form, for the docs."""
        out = [(f"shape {k}", m) for k, m in cls.forms["flat"].items() if k != "tube"]
        return out + [("box:/sphere:/capsule: mapping", cls.forms["nested"]), ("vertices", cls.forms["vertices"])]

    @classmethod
    def validate(cls, value):
        if not isinstance(value, dict):
            raise TypeError(f"a {cls.role} must be a mapping, got {show(value)}")
        if cls.forms is _FIXED_FORMS:
            for key in ("force", "torque"):
                if key in value:
                    fail_at((key,), "is only for handles (simulation.handles), not for fixed regions")
        if "vertices" in value:
            return cls.forms["vertices"].validate(value)
        if any(k in value for k in SHAPES):
            return cls.forms["nested"].validate(value)
        if "shape" in value:
            shape = value["shape"]
            if not isinstance(shape, str) or shape not in GEOMETRIES:
                fail_at(("shape",), f"must be one of {', '.join(SHAPES)}, got {show(shape)}")
            return cls.forms["flat"][shape].validate(value)
        raise ValueError(f"a {cls.role} needs 'shape' (box, sphere, capsule) with its keys, a box:/sphere:/"
                         f"capsule: mapping, or 'vertices'")


class FixedRegion(_RegionForm):
    """Vertices pinned at rest."""


class HandleRegion(_RegionForm):
    """Vertices that carry a commanded force and torque (a handle)."""

    forms = _HANDLE_FORMS
    role = "handle"


def _bool_is_enabled(value):
    return {"enabled": bool(value)} if isinstance(value, bool) else value


class Simulation(Strict):
    """The simulator's settings: a scene's ``simulation:`` block (all keys optional)."""

    mode: Mode = Field(
        "adaptive", description="adaptive front; finest = all leaves (the paper's existing method); "
                                "level = pinned to `level`")
    level: count(ge=0, le=MAX_LEVELS) = Field(
        0, description="the pinned level (mode level) or the initial front (adaptive: held min_dwell frames before "
                       "it may coarsen, so that its first coarsening sees the body deformed)")
    element: Element = Field(
        "linear", description="the front's tets: linear (constant strain, the tree's estimated C) or quadratic "
                              "(10-node tets on a tet's corners and edge midpoints, the C of the leaf under each "
                              "of 4 Gauss points: they bend without the locking of linear tets; modes level and "
                              "adaptive, explicit integrator, in rate classes, down to the last level with finer "
                              "vertices)")
    frame_rate: real(ge=1.0e-3, le=1.0e4, unit=U.Hz) = Field(60.0, description="frames per second (CLI, node)")
    duration: Optional[real(gt=0.0, le=1.0e7, unit=U.s)] = Field(
        None, description=("the run length of `tet-adaptive run` without --duration (else 2 s; the simulator "
                           "and the node do not use it)"))
    gravity: vec3(ge=-1.0e4, le=1.0e4, unit=U.m_per_s2) = Field((0.0, 0.0, -9.81), description="[x, y, z]")
    damping: Damping = Field(Damping(), description="damping")
    cfl: real(ge=1.0e-3, le=2.0) = Field(
        0.7, description="fraction of each tet's CFL bound h / c used as its step (h / c is within 6 % of the "
                         "tet's own exact bound; undamped bodies drift from 0.8, damped scenes go unstable near "
                         "1.6: README 'Substeps', bench/step_bound.py)")
    multirate: Multirate = Field(Multirate(), description="multi-rate stepping (explicit integrator)")
    integrator: Integrator = Field(Integrator(), description="time integration")
    fixed: seq(FixedRegion, max_len=MAX_REGIONS) = Field((), description="regions pinned at rest")
    ground: Ground = Field(Ground(), description="ground plane")
    handles: seq(HandleRegion, max_len=MAX_REGIONS) = Field((), description="regions that take force commands")
    switching: Switching = Field(Switching(), description="front switching")
    guard: Guard = Field(Guard(), description="divergence guard")

    _bools = pd.validator("multirate", "ground", pre=True, allow_reuse=True)(_bool_is_enabled)

    @pd.validator("integrator", pre=True)
    def _name_is_type(cls, value):
        return {"type": value} if isinstance(value, str) else value

    @pd.validator("fixed", "handles", pre=True)
    def _null_is_empty(cls, value):
        return () if value is None else value

    @pd.root_validator(skip_on_failure=True)
    def _quadratic_is_pinned(cls, values):
        if values.get("element") == "quadratic":
            if values.get("mode") == "finest":
                fail_at(("element",), "quadratic elements need mode: level or adaptive (the leaves of mode finest "
                                      "have no finer vertices for their edge midpoints)")
            if values["integrator"].type != "explicit":
                fail_at(("element",), "quadratic elements need the explicit integrator")
            switching = values["switching"]
            if values.get("mode") == "adaptive" and switching.indicator != "strain":
                fail_at(("switching", "indicator"), f"indicator {switching.indicator} is for linear tets: quadratic "
                                                    "elements refine on their strain jumps across faces (strain)")
            # on by default for linear tets, off for quadratic ones: refused only where asked for
            if values.get("mode") == "adaptive" and switching.stress_offset and "stress_offset" in \
                    switching.__fields_set__:
                fail_at(("switching", "stress_offset"), "stress offsets are taken for linear coarse tets: not with "
                                                        "quadratic elements")
        return values

    @pd.root_validator(skip_on_failure=True)
    def _unique_handle_names(cls, values):
        seen = {}
        for i, h in enumerate(values.get("handles", ())):
            name = h.name or f"handles{i}"
            if name in seen:
                fail_at(("handles", i, "name"), f"duplicate handle name {name!r} (also handles[{seen[name]}])")
            seen[name] = i
        return values


def default_region_name(role, index):
    """Name an unnamed region by its place: ``fixed0``, ``handles2``."""
    return f"{role}{index}"


__all__ = ["Simulation", "Damping", "Multirate", "Integrator", "Ground", "Switching", "Guard", "FixedRegion",
           "HandleRegion", "MAX_LEVELS", "MAX_REGIONS", "MAX_LOAD", "Name", "default_region_name"]
