"""Resource limits checked before any work: leaves, memory and build time of a scene.

The figures per tet and per leaf are measured with ``tet-adaptive build`` on the 2-core reference
machine (the paper's box, 98304 leaves / 112128 tets: 11 s, 160 MB above the interpreter's own
~250 MB); they are estimates for the message, the limit itself is on the leaf count.
"""

import os
from dataclasses import dataclass

from ..errors import InputError

#: default largest number of leaves a build may make (``--max-leaves`` / the environment variable raise it)
DEFAULT_MAX_LEAVES = 2_000_000
#: environment variable that sets the default limit (for ``run``, the node, scripts)
MAX_LEAVES_ENV = "TET_ADAPTIVE_MAX_LEAVES"
#: peak build memory per tet of the tree (all levels), bytes
BYTES_PER_TET = 1600
#: the interpreter, numpy, numba and the loaded modules, bytes
BASE_BYTES = 250 << 20
#: build time per leaf on the reference machine, s
SECONDS_PER_LEAF = 1.2e-4


@dataclass(frozen=True)
class BuildEstimate:
    """Size and cost of a build: ``base_tets`` x 8^``levels`` leaves."""

    base_tets: int
    levels: int
    leaves: int
    tets: int
    memory_bytes: int
    seconds: float

    def text(self):
        """``1536 base tets x 8^2 = 98304 leaves (~0.4 GB, ~12 s)``."""
        return (f"{self.base_tets} base tets x 8^{self.levels} = {self.leaves} leaves "
                f"(~{self.memory_bytes / 2 ** 30:.2g} GB, ~{_duration(self.seconds)} to build)")


def _duration(s):
    if s < 120:
        return f"{s:.0f} s"
    if s < 7200:
        return f"{s / 60:.0f} min"
    if s < 2 * 86400:
        return f"{s / 3600:.0f} h"
    return f"{s / 86400:.3g} days"


def estimate_build(base_tets, levels):
    """Estimate ``base_tets`` subdivided ``levels`` times: a :class:`BuildEstimate` (exact counts)."""
    base_tets, levels = int(base_tets), int(levels)
    leaves = base_tets * 8 ** levels
    tets = base_tets * (8 ** (levels + 1) - 1) // 7
    return BuildEstimate(base_tets, levels, leaves, tets, BASE_BYTES + BYTES_PER_TET * tets,
                         SECONDS_PER_LEAF * leaves)


def default_max_leaves():
    """Return the leaf limit: ``$TET_ADAPTIVE_MAX_LEAVES`` if set (a positive integer), else the default."""
    raw = os.environ.get(MAX_LEAVES_ENV)
    if not raw:
        return DEFAULT_MAX_LEAVES
    try:
        value = int(float(raw))
    except ValueError:
        raise InputError(f"${MAX_LEAVES_ENV} must be a positive integer, got {raw!r}") from None
    if value < 1:
        raise InputError(f"${MAX_LEAVES_ENV} must be a positive integer, got {raw!r}")
    return value


def physical_memory():
    """Bytes of physical memory of this machine (None when unknown)."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):  # pragma: no cover - not POSIX
        return None


def check_build(base_tets, levels, max_leaves=None, where="scene"):
    """Refuse a build above the leaf limit or above this machine's memory, before allocating.

    Returns the :class:`BuildEstimate`; raises :class:`InputError` naming the estimate and how to
    raise the limit.
    """
    limit = default_max_leaves() if max_leaves is None else int(max_leaves)
    est = estimate_build(base_tets, levels)
    if est.leaves > limit:
        raise InputError(f"{where}: {est.text()} is above the limit of {limit} leaves (fewer cells or "
                         f"levels, or --max-leaves N / ${MAX_LEAVES_ENV} to raise the limit)")
    ram = physical_memory()
    if ram is not None and est.memory_bytes > ram:
        raise InputError(f"{where}: {est.text()} needs more memory than this machine has "
                         f"({ram / 2 ** 30:.3g} GB)")
    return est


def check_voxel_grid(cells_along_longest, max_leaves=None, where="body.cells_along_longest"):
    """Refuse a voxel grid (at most ``n^3`` cells) larger than the leaf limit, before voxelising."""
    limit = default_max_leaves() if max_leaves is None else int(max_leaves)
    n = int(cells_along_longest)
    if n ** 3 > limit:
        raise InputError(f"{where}: a voxel grid of up to {n}^3 = {n ** 3} cells is above the limit of "
                         f"{limit} leaves (--max-leaves N / ${MAX_LEAVES_ENV} raises it)")


def set_max_leaves(n):
    """Set the leaf limit for this process (and its children): the CLI's ``--max-leaves N``."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise InputError(f"--max-leaves must be a positive integer, got {n!r}")
    os.environ[MAX_LEAVES_ENV] = str(n)
