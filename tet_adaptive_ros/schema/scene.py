"""The scene file's schema: body, levels, stiffness, estimation and the ``simulation:`` block.

``tet_adaptive_ros.scene`` loads a YAML file (safely), fills ``${name}`` placeholders and
validates the document with :class:`Scene`; a tree file's embedded stiffness description is
validated with :data:`Stiffness` and its simulation block with
:class:`~tet_adaptive_ros.schema.simulation.Simulation`, the same models.
"""

from typing import Optional

from ._compat import pd
from .geometry import (COORD_MAX_M, Coord, Density, Length, Name, Point, Poisson, Youngs,
                       flat_shape_models)
from .simulation import MAX_LEVELS, MAX_REGIONS, Simulation
from .types import Flag, Strict, U, choice, count, fail_at, real, seq, tagged, text, vec3

Field = pd.Field

#: voxel cells along a surface mesh's longest extent (the grid is at most this cubed)
MAX_CELLS_ALONG = 1024
#: longest file path in a scene
MAX_PATH = 4096

BoxKind, MeshKind, UpAxis = choice("box"), choice("mesh", "tetmesh"), choice("y", "z")
ConstantKind, GradientKind, RegionsKind, VoxelKind = (choice("constant"), choice("gradient"), choice("regions"),
                                                      choice("voxel"))
Axis, Interpolation = choice("x", "y", "z"), choice("linear", "log")


class BoxBodySchema(Strict):
    """The built-in box: ``cells`` cubes of 6 tets each over ``size`` from ``origin``."""

    kind: BoxKind = Field("box", description="box")
    size: vec3(gt=0.0, le=COORD_MAX_M, unit=U.m) = Field((0.4, 0.1, 0.1), description="edge lengths [x, y, z]")
    cells: seq(count(ge=1, le=100_000), length=3) = Field((16, 4, 4), description="cubes along x, y, z")
    origin: Point = Field((0.0, 0.0, 0.0), description="the minimum corner")


class MeshBodySchema(Strict):
    """A body read from a file: a surface mesh (``mesh``) voxelised, or a tet mesh (``tetmesh``)."""

    kind: MeshKind = Field(..., description="mesh: OBJ/STL/PLY/OFF surface; tetmesh: msh/vtk/vtu/node/ele")
    path: text(min_len=1, max_len=MAX_PATH) = Field(..., description="the mesh file (relative: to the scene's folder)")
    up: UpAxis = Field("z", description="the file's up axis (the tree is z-up, REP-103)")
    scale: real(gt=0.0, le=1.0e6) = Field(1.0, description="file units -> m, applied first")
    fit_size: Optional[Length] = Field(None, description="scale so that the longest extent is this")
    on_ground: Flag = Field(False, description="translate so that min z = 0, centred in x and y")
    cells_along_longest: count(ge=1, le=MAX_CELLS_ALONG) = Field(
        8, description="surface meshes: voxel cells (6 tets each) along the longest extent")


Body = tagged("kind", {"box": BoxBodySchema, "mesh": MeshBodySchema, "tetmesh": MeshBodySchema}, default="box")


class _MaterialRegion(Strict):
    name: Optional[Name] = Field(None, description="label (default regionN)")
    youngs: Youngs = Field(..., description="Young's modulus inside")
    poisson: Optional[Poisson] = Field(None, description="Poisson ratio inside (default: the background's)")


MaterialRegion = tagged("shape", flat_shape_models(_MaterialRegion, "Material"))


class _StiffnessBase(Strict):
    kind: str
    density: Density = Field(1000.0, description="mass density")


class ConstantStiffness(_StiffnessBase):
    """One material everywhere."""

    kind: ConstantKind = Field("constant", description="constant")
    youngs: Youngs = Field(1.0e6, description="Young's modulus")
    poisson: Poisson = Field(0.3, description="Poisson ratio")


class GradientStiffness(_StiffnessBase):
    """Young's modulus varying along an axis between two positions."""

    kind: GradientKind = Field(..., description="gradient")
    axis: Axis = Field("z", description="the axis")
    start: Optional[Coord] = Field(None, description="position of youngs_start (default: the body's lowest)")
    end: Optional[Coord] = Field(None, description="position of youngs_end (default: the body's highest)")
    youngs_start: Youngs = Field(..., description="Young's modulus at start (and before)")
    youngs_end: Youngs = Field(..., description="Young's modulus at end (and after)")
    poisson: Poisson = Field(0.3, description="Poisson ratio")
    interpolation: Interpolation = Field("linear", description="linear in E, or in log E")

    @pd.root_validator(skip_on_failure=True)
    def _distinct_ends(cls, values):
        if values.get("start") is not None and values.get("start") == values.get("end"):
            fail_at(("end",), f"must differ from start, got {values['end']}")
        return values


class RegionsStiffness(_StiffnessBase):
    """A background material with regions (boxes, spheres, capsules) of other materials."""

    kind: RegionsKind = Field(..., description="regions")
    youngs: Youngs = Field(1.0e6, description="background Young's modulus")
    poisson: Poisson = Field(0.3, description="background Poisson ratio")
    regions: seq(MaterialRegion, max_len=MAX_REGIONS) = Field((), description="later regions win where they overlap")

    @pd.validator("regions", pre=True)
    def _null_is_empty(cls, value):
        return () if value is None else value


class VoxelStiffness(_StiffnessBase):
    """Young's modulus per cell of a 3-D grid (a .npy file) over a box."""

    kind: VoxelKind = Field(..., description="voxel")
    file: text(min_len=1, max_len=MAX_PATH) = Field(..., description=".npy of shape (nx, ny, nz), Pa per cell")
    bounds: seq(Point, length=2) = Field(..., description="[[xmin, ymin, zmin], [xmax, ymax, zmax]]")
    poisson: Poisson = Field(0.3, description="Poisson ratio")
    grid_sha256: Optional[text(min_len=64, max_len=64)] = Field(
        None, description="sha256 of the grid (written by the builder into the tree file)")

    @pd.root_validator(skip_on_failure=True)
    def _box(cls, values):
        lo, hi = values["bounds"]
        if not all(b > a for a, b in zip(lo, hi)):
            fail_at(("bounds",), f"needs max > min on every axis, got {[list(lo), list(hi)]}")
        return values


Stiffness = tagged("kind", {"constant": ConstantStiffness, "gradient": GradientStiffness,
                            "regions": RegionsStiffness, "voxel": VoxelStiffness}, default="constant")


class Estimation(Strict):
    """Bottom-up estimation of the coarse levels' C and valid ranges (METHOD.md section 2)."""

    T1: real(gt=0.0, le=10.0) = Field(1.0e-2, description="relative stress tolerance of a valid sample")
    T2: real(gt=0.0, le=10.0) = Field(1.0e-4, description="tolerance relative to the dominant stress")
    alphas: Optional[seq(real(gt=-0.5, lt=1.0), min_len=2, max_len=64)] = Field(
        None, description="sampled strain magnitudes, nonzero and distinct (default: +-1e-4 .. +-0.3)")

    @pd.validator("alphas")
    def _nonzero_distinct(cls, value):
        if value is None:
            return value
        for i, a in enumerate(value):
            if a == 0.0:
                fail_at((i,), "must not be 0")
            if a in value[:i]:
                fail_at((i,), f"repeats {a} (alphas must be distinct)")
        return value


class Scene(Strict):
    """A scene file: what to build and how to simulate it."""

    name: Optional[Name] = Field(None, description="default: the file's stem")
    description: Optional[text(max_len=10_000)] = Field(None, description="free text")
    body: Body = Field(BoxBodySchema(), description="the body")
    levels: count(ge=0, le=MAX_LEVELS) = Field(2, description="subdivisions: leaves = base tets x 8^levels")
    stiffness: Stiffness = Field(ConstantStiffness(), description="the stiffness function")
    estimation: Estimation = Field(Estimation(), description="estimation settings")
    simulation: Simulation = Field(Simulation(), description="the simulator's settings")


__all__ = ["Scene", "Body", "BoxBodySchema", "MeshBodySchema", "Stiffness", "ConstantStiffness",
           "GradientStiffness", "RegionsStiffness", "VoxelStiffness", "MaterialRegion", "Estimation",
           "MAX_CELLS_ALONG"]
