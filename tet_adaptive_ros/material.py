"""Materials: the Voigt convention, isotropic elasticity matrices and stiffness functions.

Voigt convention (the one place it is defined; every module imports it from here):
strain and stress vectors are ordered ``[xx, yy, zz, yz, xz, xy]`` and the strain vector uses
*engineering* shear, ``gamma_yz = 2 * E_yz``; the stress vector holds the plain tensor
components. With that convention ``sigma = C @ eps`` and the energy density is
``0.5 * eps @ C @ eps``.

Stiffness functions map rest positions (N, 3) in metres to Young's modulus (N,) in Pa and
Poisson ratio (N,). They are described by plain dicts (from scene files) so that the tree
file can store the description as JSON and rebuild the function.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputError

VOIGT_ORDER = ("xx", "yy", "zz", "yz", "xz", "xy")
#: (i, j) tensor index pair of each Voigt slot.
VOIGT_PAIRS = np.array([[0, 0], [1, 1], [2, 2], [1, 2], [0, 2], [0, 1]], dtype=np.int64)


def lame(youngs, poisson):
    """Lame parameters ``(lambda, mu)`` in Pa from Young's modulus (Pa) and Poisson ratio."""
    youngs = np.asarray(youngs, dtype=np.float64)
    poisson = np.asarray(poisson, dtype=np.float64)
    lam = youngs * poisson / ((1.0 + poisson) * (1.0 - 2.0 * poisson))
    mu = youngs / (2.0 * (1.0 + poisson))
    return lam, mu


def isotropic_C(youngs, poisson):
    """Isotropic 6x6 elasticity matrices, shape ``(..., 6, 6)`` for inputs of shape ``(...)``.

    Units: Pa. Voigt order and engineering shear as in the module docstring.
    """
    lam, mu = lame(youngs, poisson)
    shape = np.shape(lam)
    C = np.zeros(shape + (6, 6))
    for i in range(3):
        for j in range(3):
            C[..., i, j] = lam
        C[..., i, i] = lam + 2.0 * mu
        C[..., 3 + i, 3 + i] = mu
    return C


def strain_to_voigt(E):
    """Green strain tensors ``(..., 3, 3)`` to Voigt vectors ``(..., 6)`` (engineering shear)."""
    E = np.asarray(E)
    return np.stack([E[..., 0, 0], E[..., 1, 1], E[..., 2, 2],
                     2.0 * E[..., 1, 2], 2.0 * E[..., 0, 2], 2.0 * E[..., 0, 1]], axis=-1)


def voigt_to_strain(eps):
    """Voigt strain vectors ``(..., 6)`` (engineering shear) to symmetric tensors ``(..., 3, 3)``."""
    eps = np.asarray(eps)
    E = np.empty(eps.shape[:-1] + (3, 3))
    E[..., 0, 0], E[..., 1, 1], E[..., 2, 2] = eps[..., 0], eps[..., 1], eps[..., 2]
    E[..., 1, 2] = E[..., 2, 1] = 0.5 * eps[..., 3]
    E[..., 0, 2] = E[..., 2, 0] = 0.5 * eps[..., 4]
    E[..., 0, 1] = E[..., 1, 0] = 0.5 * eps[..., 5]
    return E


def voigt_to_stress(sig):
    """Voigt stress vectors ``(..., 6)`` to symmetric tensors ``(..., 3, 3)`` (no factor 2)."""
    sig = np.asarray(sig)
    S = np.empty(sig.shape[:-1] + (3, 3))
    S[..., 0, 0], S[..., 1, 1], S[..., 2, 2] = sig[..., 0], sig[..., 1], sig[..., 2]
    S[..., 1, 2] = S[..., 2, 1] = sig[..., 3]
    S[..., 0, 2] = S[..., 2, 0] = sig[..., 4]
    S[..., 0, 1] = S[..., 1, 0] = sig[..., 5]
    return S


def stress_to_voigt(S):
    """Stress tensors ``(..., 3, 3)`` to Voigt vectors ``(..., 6)``."""
    S = np.asarray(S)
    return np.stack([S[..., 0, 0], S[..., 1, 1], S[..., 2, 2],
                     S[..., 1, 2], S[..., 0, 2], S[..., 0, 1]], axis=-1)


# --------------------------------------------------------------------------- stiffness functions

def _vec3(value, what):
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise InputError(f"{what} must be three finite numbers, got {value!r}")
    return arr


def _positive(value, what):
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{what} must be a number, got {value!r}") from None
    if not np.isfinite(v) or v <= 0.0:
        raise InputError(f"{what} must be positive and finite, got {value!r}")
    return v


def _poisson(value, what="poisson"):
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{what} must be a number, got {value!r}") from None
    if not np.isfinite(v) or not (-1.0 < v < 0.5):
        raise InputError(f"{what} must lie in (-1, 0.5), got {value!r}")
    return v


_AXES = {"x": 0, "y": 1, "z": 2}


@dataclass
class Region:
    """A named region of a different material: a box, a sphere or a capsule (tube)."""

    name: str
    shape: str  # "box" | "sphere" | "capsule"
    youngs: float
    poisson: float
    params: dict = field(default_factory=dict)

    def contains(self, points):
        """Boolean mask (N,) of the points (N, 3) inside the region."""
        p = np.asarray(points, dtype=np.float64)
        if self.shape == "box":
            lo, hi = np.asarray(self.params["min"]), np.asarray(self.params["max"])
            return np.all((p >= lo) & (p <= hi), axis=1)
        if self.shape == "sphere":
            c = np.asarray(self.params["center"])
            return np.sum((p - c) ** 2, axis=1) <= float(self.params["radius"]) ** 2
        # capsule: distance to the segment a-b below the radius
        a, b = np.asarray(self.params["a"]), np.asarray(self.params["b"])
        ab = b - a
        t = np.clip(((p - a) @ ab) / max(float(ab @ ab), 1e-300), 0.0, 1.0)
        d2 = np.sum((p - (a + t[:, None] * ab)) ** 2, axis=1)
        return d2 <= float(self.params["radius"]) ** 2


class StiffnessFunction:
    """Young's modulus and Poisson ratio as functions of rest position (SI units).

    Build one with :func:`stiffness_from_dict`; ``describe()`` gives back the dict, so that a
    tree file can store it and rebuild the same function.
    """

    def __init__(self, kind, spec, density):
        self.kind = kind
        self._spec = spec
        self.density = _positive(density, "density")

    def describe(self):
        """JSON-serialisable description of this function (round-trips through from_dict)."""
        out = dict(self._spec)
        out["kind"] = self.kind
        out["density"] = self.density
        return out

    def to_json(self):
        """The description as a JSON string."""
        return json.dumps(self.describe(), sort_keys=True)

    def __call__(self, points):
        """Evaluate at rest positions ``points`` (N, 3) [m]: returns ``(youngs (N,) [Pa], poisson (N,))``."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        E, nu = self._evaluate(p)
        E = np.broadcast_to(np.asarray(E, dtype=np.float64), (p.shape[0],)).copy()
        nu = np.broadcast_to(np.asarray(nu, dtype=np.float64), (p.shape[0],)).copy()
        bad = ~np.isfinite(E) | (E <= 0.0)
        if np.any(bad):
            i = int(np.flatnonzero(bad)[0])
            raise InputError(
                f"stiffness '{self.kind}' gives a Young's modulus of {E[i]!r} Pa at "
                f"{p[i].tolist()} ({int(bad.sum())} of {len(E)} sample points are negative, zero "
                f"or NaN); every sample must be positive and finite")
        badnu = ~np.isfinite(nu) | (nu <= -1.0) | (nu >= 0.5)
        if np.any(badnu):
            i = int(np.flatnonzero(badnu)[0])
            raise InputError(f"stiffness '{self.kind}' gives a Poisson ratio of {nu[i]!r} at "
                             f"{p[i].tolist()}; it must lie in (-1, 0.5)")
        return E, nu

    def _evaluate(self, p):
        s = self._spec
        if self.kind == "constant":
            return s["youngs"], s["poisson"]
        if self.kind == "gradient":
            ax = _AXES[s["axis"]]
            t = (p[:, ax] - s["start"]) / (s["end"] - s["start"])
            t = np.clip(t, 0.0, 1.0)
            if s.get("interpolation", "linear") == "log":
                E = np.exp(np.log(s["youngs_start"]) * (1 - t) + np.log(s["youngs_end"]) * t)
            else:
                E = s["youngs_start"] * (1 - t) + s["youngs_end"] * t
            return E, s["poisson"]
        if self.kind == "regions":
            E = np.full(p.shape[0], s["youngs"])
            nu = np.full(p.shape[0], s["poisson"])
            for r in self._regions:  # later regions win where they overlap
                m = r.contains(p)
                E[m] = r.youngs
                nu[m] = r.poisson
            return E, nu
        if self.kind == "voxel":
            return self._voxel_lookup(p), s["poisson"]
        raise AssertionError(self.kind)

    def _voxel_lookup(self, p):
        grid = self._grid
        lo, hi = self._bounds
        shape = np.array(grid.shape)
        # nearest-cell lookup; points outside the bounds take the nearest boundary cell
        idx = np.floor((p - lo) / (hi - lo) * shape).astype(np.int64)
        idx = np.clip(idx, 0, shape - 1)
        return grid[idx[:, 0], idx[:, 1], idx[:, 2]]


def stiffness_from_dict(spec, base_dir=None):
    """Build a :class:`StiffnessFunction` from a dict (a scene file's ``stiffness`` block).

    Kinds and keys (SI units: Pa, m, kg/m^3):

    - ``constant``: ``youngs``, ``poisson``
    - ``gradient``: ``axis`` (x|y|z), ``start``, ``end`` (positions along the axis),
      ``youngs_start``, ``youngs_end``, ``poisson``, optional ``interpolation`` (linear|log)
    - ``regions``: background ``youngs``, ``poisson`` and ``regions``: a list of dicts with
      ``name``, ``shape`` (box: ``min``, ``max``; sphere: ``center``, ``radius``;
      capsule/tube: ``a``, ``b``, ``radius``), ``youngs``, optional ``poisson``
    - ``voxel``: ``file`` (a .npy of shape (nx, ny, nz), Young's modulus per cell),
      ``bounds`` ([[xmin, ymin, zmin], [xmax, ymax, zmax]]), ``poisson``

    Every kind takes an optional ``density`` (default 1000 kg/m^3).
    Raises :class:`InputError` naming the offending key.
    """
    if not isinstance(spec, dict):
        raise InputError(f"stiffness must be a mapping, got {spec!r}")
    spec = dict(spec)
    kind = spec.pop("kind", "constant")
    density = spec.pop("density", 1000.0)
    clean = {}
    if kind == "constant":
        clean["youngs"] = _positive(spec.get("youngs", 1e6), "stiffness.youngs")
        clean["poisson"] = _poisson(spec.get("poisson", 0.3), "stiffness.poisson")
    elif kind == "gradient":
        axis = spec.get("axis", "z")
        if axis not in _AXES:
            raise InputError(f"stiffness.axis must be x, y or z, got {axis!r}")
        clean["axis"] = axis
        for key in ("start", "end"):
            if key not in spec:
                raise InputError(f"gradient stiffness needs '{key}' (position along the axis, m)")
            clean[key] = float(spec[key])
        if clean["start"] == clean["end"]:
            raise InputError("gradient stiffness: 'start' and 'end' must differ")
        clean["youngs_start"] = _positive(spec.get("youngs_start"), "stiffness.youngs_start")
        clean["youngs_end"] = _positive(spec.get("youngs_end"), "stiffness.youngs_end")
        clean["poisson"] = _poisson(spec.get("poisson", 0.3), "stiffness.poisson")
        interp = spec.get("interpolation", "linear")
        if interp not in ("linear", "log"):
            raise InputError(f"stiffness.interpolation must be linear or log, got {interp!r}")
        clean["interpolation"] = interp
    elif kind == "regions":
        clean["youngs"] = _positive(spec.get("youngs", 1e6), "stiffness.youngs")
        clean["poisson"] = _poisson(spec.get("poisson", 0.3), "stiffness.poisson")
        regions = []
        for i, r in enumerate(spec.get("regions", [])):
            name = str(r.get("name", f"region{i}"))
            shape = r.get("shape")
            shape = "capsule" if shape == "tube" else shape
            what = f"stiffness.regions[{i}] ({name})"
            if shape == "box":
                params = {"min": _vec3(r.get("min"), what + ".min").tolist(),
                          "max": _vec3(r.get("max"), what + ".max").tolist()}
            elif shape == "sphere":
                params = {"center": _vec3(r.get("center"), what + ".center").tolist(),
                          "radius": _positive(r.get("radius"), what + ".radius")}
            elif shape == "capsule":
                params = {"a": _vec3(r.get("a"), what + ".a").tolist(),
                          "b": _vec3(r.get("b"), what + ".b").tolist(),
                          "radius": _positive(r.get("radius"), what + ".radius")}
            else:
                raise InputError(f"{what}: shape must be box, sphere, capsule or tube, got {shape!r}")
            regions.append({"name": name, "shape": shape,
                            "youngs": _positive(r.get("youngs"), what + ".youngs"),
                            "poisson": _poisson(r.get("poisson", clean["poisson"]), what + ".poisson"),
                            **params})
        clean["regions"] = regions
    elif kind == "voxel":
        if "file" not in spec:
            raise InputError("voxel stiffness needs 'file' (a .npy of Young's moduli)")
        path = Path(spec["file"])
        if base_dir is not None and not path.is_absolute():
            path = Path(base_dir) / path
        try:
            grid = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise InputError(f"cannot read voxel stiffness file {path}: {exc}") from None
        if grid.ndim != 3:
            raise InputError(f"voxel stiffness file {path} must hold a 3-D array, got shape {grid.shape}")
        bounds = np.asarray(spec.get("bounds"), dtype=np.float64)
        if bounds.shape != (2, 3) or not np.all(bounds[1] > bounds[0]):
            raise InputError("voxel stiffness 'bounds' must be [[xmin,ymin,zmin],[xmax,ymax,zmax]] with max > min")
        clean["file"] = str(path.resolve())
        clean["bounds"] = bounds.tolist()
        clean["poisson"] = _poisson(spec.get("poisson", 0.3), "stiffness.poisson")
        clean["grid_sha256"] = __import__("hashlib").sha256(np.ascontiguousarray(grid).tobytes()).hexdigest()
    else:
        raise InputError(f"unknown stiffness kind {kind!r} (constant, gradient, regions, voxel)")
    fn = StiffnessFunction(kind, clean, density)
    if kind == "regions":
        fn._regions = [Region(r["name"], r["shape"], r["youngs"], r["poisson"],
                              {k: v for k, v in r.items() if k not in ("name", "shape", "youngs", "poisson")})
                       for r in clean["regions"]]
    if kind == "voxel":
        fn._grid = np.asarray(grid, dtype=np.float64)
        fn._bounds = (bounds[0], bounds[1])
        if not np.all(np.isfinite(fn._grid)) or np.any(fn._grid <= 0):
            raise InputError(f"voxel stiffness file {path} holds values that are negative, zero or NaN")
    return fn


def parse_stiffness_flag(text):
    """Parse the CLI ``--stiffness`` shorthand into a stiffness dict.

    Forms: ``constant:E[,nu]`` and ``gradient:AXIS:E0:E1[:START:END]`` (START/END default to the
    body's bounds, filled in by the caller as ``None``). A YAML/JSON file is read by the CLI.
    """
    parts = text.split(":")
    try:
        if parts[0] == "constant":
            vals = parts[1].split(",")
            return {"kind": "constant", "youngs": float(vals[0]),
                    "poisson": float(vals[1]) if len(vals) > 1 else 0.3}
        if parts[0] == "gradient":
            d = {"kind": "gradient", "axis": parts[1], "youngs_start": float(parts[2]),
                 "youngs_end": float(parts[3]), "poisson": 0.3,
                 "start": float(parts[4]) if len(parts) > 4 else None,
                 "end": float(parts[5]) if len(parts) > 5 else None}
            return d
    except (IndexError, ValueError):
        raise InputError(f"cannot parse --stiffness {text!r}; use constant:E[,nu] or "
                         f"gradient:AXIS:E_START:E_END[:START:END]") from None
    raise InputError(f"cannot parse --stiffness {text!r}; use constant:E[,nu] or "
                     f"gradient:AXIS:E_START:E_END[:START:END]")
