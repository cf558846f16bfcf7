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

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputError, exc_text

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

def _positive(value, what):
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{what} must be a number, got {value!r}") from None
    if not np.isfinite(v) or v <= 0.0:
        raise InputError(f"{what} must be positive and finite, got {value!r}")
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
        """Return the description as a JSON string."""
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
                f"{p[i].tolist()} ({int(bad.sum())} of {len(E)} sample points are negative, zero, "
                f"infinite or NaN); every sample must be positive and finite")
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

    def coverage_warning(self, points):
        """Return a warning if a voxel grid leaves part of the body at ``points`` (N, 3) [m] uncovered, else None.

        Outside its ``bounds`` a voxel grid is extended from its edge cells: a body that reaches
        more than half a cell past them takes moduli the grid does not hold. Other kinds cover all space.
        """
        if self.kind != "voxel" or not len(points):
            return None
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        lo, hi = self._bounds
        half_cell = 0.5 * (hi - lo) / np.array(self._grid.shape)
        outside = np.any((p < lo - half_cell) | (p > hi + half_cell), axis=1)
        if not outside.any():
            return None
        p_lo, p_hi = p.min(axis=0), p.max(axis=0)

        def box(a, b):
            return "[" + ", ".join(f"{x:.4g}" for x in a) + "] .. [" + ", ".join(f"{x:.4g}" for x in b) + "]"

        return (f"the voxel stiffness grid covers {box(lo, hi)} m but the body spans {box(p_lo, p_hi)} m: "
                f"{int(outside.sum())} of {len(p)} vertices ({100 * outside.mean():.0f} %) lie more than half a "
                f"cell outside it and take the modulus of the nearest edge cell (set stiffness.bounds to "
                f"span the body)")

    def _voxel_lookup(self, p):
        grid = self._grid
        lo, hi = self._bounds
        shape = np.array(grid.shape)
        # nearest-cell lookup; points outside the bounds take the nearest boundary cell
        idx = np.floor((p - lo) / (hi - lo) * shape).astype(np.int64)
        idx = np.clip(idx, 0, shape - 1)
        return grid[idx[:, 0], idx[:, 1], idx[:, 2]]


#: most cells of a voxel stiffness grid (256^3; the grid is held as float64)
MAX_VOXEL_CELLS = 256 ** 3


def _read_voxel_grid(path):
    """Read the 3-D grid of a voxel stiffness file (.npy): regular file, header checked before the data."""
    from .schema.files import open_regular
    with open_regular(path, "voxel stiffness file") as fh:
        try:
            version = np.lib.format.read_magic(fh)
            read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                           else np.lib.format.read_array_header_2_0)
            shape, _, dtype = read_header(fh)
        except Exception as exc:  # noqa: BLE001 - numpy's header parser fails in many ways (TokenError ...)
            raise InputError(f"cannot read voxel stiffness file {path}: not a .npy array "
                             f"({exc_text(exc, 120)})") from None
        if dtype.hasobject or dtype.kind not in "fiu":
            raise InputError(f"voxel stiffness file {path} must hold numbers, got dtype {dtype}")
        if len(shape) != 3:
            raise InputError(f"voxel stiffness file {path} must hold a 3-D array, got shape {shape}")
        n = int(np.prod(shape, dtype=object))
        if n == 0 or n > MAX_VOXEL_CELLS:
            raise InputError(f"voxel stiffness file {path} has {n} cells; 1..{MAX_VOXEL_CELLS} are read")
        fh.seek(0)
        try:
            grid = np.lib.format.read_array(fh, allow_pickle=False)
        except Exception as exc:  # noqa: BLE001 - a truncated or damaged file
            raise InputError(f"cannot read voxel stiffness file {path}: {exc_text(exc, 120)}") from None
    _check_voxel_values(grid, path)
    return grid


def _check_voxel_values(grid, path):
    """Refuse a grid with a cell outside the tree's Young's modulus range (what ``load_tree`` accepts).

    One line naming the file, the range and how many cells are out of it, and how (NaN, infinite,
    negative or zero, below or above the range).
    """
    from .schema.geometry import YOUNGS_MAX_PA, YOUNGS_MIN_PA

    g = np.asarray(grid, dtype=np.float64)
    bad = ~((g >= YOUNGS_MIN_PA) & (g <= YOUNGS_MAX_PA))   # NaN too
    n_bad = int(np.count_nonzero(bad))
    if not n_bad:
        return
    finite = np.isfinite(g)
    kinds = (("NaN", np.isnan(g)), ("infinite", np.isinf(g)), ("negative or zero", finite & (g <= 0)),
             (f"below {YOUNGS_MIN_PA:g} Pa", finite & (g > 0) & (g < YOUNGS_MIN_PA)),
             (f"above {YOUNGS_MAX_PA:g} Pa", finite & (g > YOUNGS_MAX_PA)))
    how = ", ".join(f"{int(np.count_nonzero(m))} {name}" for name, m in kinds if m.any())
    raise InputError(f"voxel stiffness file {path}: {n_bad} of {g.size} cells are outside the Young's modulus "
                     f"range [{YOUNGS_MIN_PA:g}, {YOUNGS_MAX_PA:g}] Pa ({how})")


def stiffness_from_dict(spec, base_dir=None, where="stiffness"):
    """Build a :class:`StiffnessFunction` from a dict (a scene file's ``stiffness`` block).

    Kinds and keys (SI units: Pa, m, kg/m^3; every key, range and default is declared in
    :mod:`tet_adaptive_ros.schema.scene`, ``tet-adaptive schema scene`` lists them):

    - ``constant``: ``youngs``, ``poisson``
    - ``gradient``: ``axis`` (x|y|z), ``start``, ``end`` (positions along the axis),
      ``youngs_start``, ``youngs_end``, ``poisson``, optional ``interpolation`` (linear|log)
    - ``regions``: background ``youngs``, ``poisson`` and ``regions``: a list of dicts with
      ``name``, ``shape`` (box: ``min``, ``max``; sphere: ``center``, ``radius``;
      capsule/tube: ``a``, ``b``, ``radius``), ``youngs``, optional ``poisson``
    - ``voxel``: ``file`` (a .npy of shape (nx, ny, nz), Young's modulus per cell),
      ``bounds`` ([[xmin, ymin, zmin], [xmax, ymax, zmax]]), ``poisson``

    Every kind takes an optional ``density`` (default 1000 kg/m^3).
    Raises :class:`InputError` naming the offending key (``stiffness.regions[0].radius``).
    """
    from .schema.geometry import geometry_params
    from .schema.scene import Stiffness
    from .schema.types import parse

    m = parse(Stiffness, spec, where)
    kind = m.kind
    clean = {}
    if kind == "constant":
        clean.update(youngs=m.youngs, poisson=m.poisson)
    elif kind == "gradient":
        for key in ("start", "end"):
            if getattr(m, key) is None:
                raise InputError(f"{where}.{key}: gradient stiffness needs '{key}' (position along the axis, m; "
                                 f"a scene fills it from the body's bounds)")
        if m.start == m.end:
            raise InputError(f"{where}.end: gradient stiffness: 'start' and 'end' must differ")
        clean.update(axis=m.axis, start=m.start, end=m.end, youngs_start=m.youngs_start,
                     youngs_end=m.youngs_end, poisson=m.poisson, interpolation=m.interpolation)
    elif kind == "regions":
        clean.update(youngs=m.youngs, poisson=m.poisson)
        regions = []
        for i, r in enumerate(m.regions):
            shape, params = geometry_params(r)
            regions.append({"name": r.name or f"region{i}", "shape": shape, "youngs": r.youngs,
                            "poisson": clean["poisson"] if r.poisson is None else r.poisson, **params})
        clean["regions"] = regions
    else:  # voxel
        path = Path(m.file)
        if base_dir is not None and not path.is_absolute():
            path = Path(base_dir) / path
        grid = _read_voxel_grid(path)
        bounds = np.asarray(m.bounds, dtype=np.float64)
        clean["file"] = str(path.resolve())
        clean["bounds"] = bounds.tolist()
        clean["poisson"] = m.poisson
        clean["grid_sha256"] = hashlib.sha256(np.ascontiguousarray(grid).tobytes()).hexdigest()
        if m.grid_sha256 is not None and m.grid_sha256 != clean["grid_sha256"]:
            raise InputError(f"{where}.grid_sha256: voxel stiffness file {path} changed since the description "
                             f"was written (sha256 {clean['grid_sha256'][:12]}, expected {m.grid_sha256[:12]})")
    fn = StiffnessFunction(kind, clean, m.density)
    if kind == "regions":
        fn._regions = [Region(r["name"], r["shape"], r["youngs"], r["poisson"],
                              {k: v for k, v in r.items() if k not in ("name", "shape", "youngs", "poisson")})
                       for r in clean["regions"]]
    if kind == "voxel":
        fn._grid = np.asarray(grid, dtype=np.float64)
        fn._bounds = (bounds[0], bounds[1])   # the cells' values were checked when read (_read_voxel_grid)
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
            if len(parts) != 2 or len(vals) > 2:  # constant:1e6,0.3,5 dropped the 5 without a word
                raise IndexError
            return {"kind": "constant", "youngs": float(vals[0]),
                    "poisson": float(vals[1]) if len(vals) > 1 else 0.3}
        if parts[0] == "gradient":
            if len(parts) > 6:
                raise IndexError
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
