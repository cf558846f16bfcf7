"""Shapes of regions (stiffness regions, fixed regions, handles) and the physical bounds.

The bounds here are the package's statement of what a sane body is; the scene schema, the
simulation schema and the tree-file validator all read them from this one place.
"""

from typing import ClassVar, Optional

from ._compat import pd
from .types import Strict, choice, fail_at, real, text, vec3

Field = pd.Field

#: |coordinate| of any rest position, region point or box origin, m
COORD_MAX_M = 1.0e4
#: Young's modulus bounds, Pa (a soft gel ~1e2 Pa, diamond ~1.2e12 Pa)
YOUNGS_MIN_PA, YOUNGS_MAX_PA = 1.0, 1.0e12
#: density bounds, kg/m^3 (air-filled foams ~10, osmium 22590)
DENSITY_MIN, DENSITY_MAX = 1.0, 1.0e5
#: largest |entry| of an elasticity matrix C, Pa (E_max with Poisson ratios close to 0.5)
C_MAX_PA = 1.0e16

Point = vec3(ge=-COORD_MAX_M, le=COORD_MAX_M, unit="m")
Coord = real(ge=-COORD_MAX_M, le=COORD_MAX_M, unit="m")
Length = real(gt=0.0, le=COORD_MAX_M, unit="m")
Youngs = real(ge=YOUNGS_MIN_PA, le=YOUNGS_MAX_PA, unit="Pa")
Poisson = real(gt=-1.0, lt=0.5)
Density = real(ge=DENSITY_MIN, le=DENSITY_MAX, unit="kg/m^3")
Name = text(min_len=1, max_len=128)

#: region shapes; ``tube`` is another word for ``capsule``
SHAPES = ("box", "sphere", "capsule", "tube")


class BoxShape(Strict):
    """An axis-aligned box."""

    doc_inline: ClassVar[bool] = True  # the docs list its keys where a shape is chosen

    min: Point = Field(..., description="lowest corner [x, y, z]")
    max: Point = Field(..., description="highest corner [x, y, z] (>= min on every axis)")

    @pd.root_validator(skip_on_failure=True)
    def _ordered(cls, values):
        lo, hi = values["min"], values["max"]
        if any(a > b for a, b in zip(lo, hi)):
            fail_at(("max",), f"must be >= min on every axis, got min {list(lo)}, max {list(hi)}")
        return values


class SphereShape(Strict):
    """A ball."""

    doc_inline: ClassVar[bool] = True  # the docs list its keys where a shape is chosen

    center: Point = Field(..., description="centre [x, y, z]")
    radius: Length = Field(..., description="radius")


class CapsuleShape(Strict):
    """The points within ``radius`` of the segment a-b (a tube with round ends)."""

    doc_inline: ClassVar[bool] = True  # the docs list its keys where a shape is chosen

    a: Point = Field(..., description="one end of the axis [x, y, z]")
    b: Point = Field(..., description="the other end of the axis [x, y, z]")
    radius: Length = Field(..., description="radius")


#: the model of each shape word
GEOMETRIES = {"box": BoxShape, "sphere": SphereShape, "capsule": CapsuleShape, "tube": CapsuleShape}


def geometry_params(model):
    """``(shape, params)`` of a validated shape model, as :class:`~tet_adaptive_ros.material.Region` takes them."""
    if isinstance(model, BoxShape):
        return "box", {"min": list(model.min), "max": list(model.max)}
    if isinstance(model, SphereShape):
        return "sphere", {"center": list(model.center), "radius": model.radius}
    return "capsule", {"a": list(model.a), "b": list(model.b), "radius": model.radius}


class _Named(Strict):
    name: Optional[Name] = Field(None, description="label used in messages and commands")


class _ShapeTag(Strict):
    shape: choice(*SHAPES) = Field(..., description="box | sphere | capsule (tube)")


def flat_shape_models(base, prefix):
    """``{shape word: model}`` of ``base`` + ``shape: <word>`` + that shape's keys (flat form)."""
    out = {}
    for word, geom in (("box", BoxShape), ("sphere", SphereShape), ("capsule", CapsuleShape)):
        tags = ("capsule", "tube") if word == "capsule" else (word,)
        model = type(f"{prefix}{geom.__name__}", (base, geom),
                     {"__annotations__": {"shape": choice(*tags)},
                      "shape": Field(..., description=" | ".join(tags)),
                      "__doc__": f"{prefix} region: {geom.__doc__}"})
        for tag in tags:
            out[tag] = model
    return out
