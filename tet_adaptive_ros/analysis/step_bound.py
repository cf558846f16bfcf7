"""Exact linear step bounds of explicit stepping, to check the simulator's ``h / c`` against (ROS-free).

The simulator steps each front tet at ``cfl * h / c`` (METHOD 3.1, damping aside). Two exact
bounds at rest say how much margin that leaves: a tet's own, ``2 / omega_e`` with ``omega_e^2`` the
largest eigenvalue of its 12x12 stiffness over its lumped masses, and a whole front's (or level's),
``2 / omega`` with ``omega^2`` the largest eigenvalue of the assembled stiffness over the assembled
lumped masses, beyond which symplectic Euler on it is unstable. The element eigenvalue theorem puts
the front's bound at or above the smallest of its tets' own. ``bench/step_bound.py`` reports both
for the shipped scenes.
"""

from __future__ import annotations

import numpy as np

from .static import assemble, critical_step, strain_matrix


def strain_matrices(Dm_inv):
    """Strain-displacement matrices B (T, 6, 12) [1/m] of linear tets from Dm^-1 (T, 3, 3).

    Voigt order and engineering shear of :mod:`tet_adaptive_ros.material`; columns are node k's
    x, y, z at 3 k, 3 k + 1, 3 k + 2.
    """
    return strain_matrix(np.concatenate([-Dm_inv.sum(axis=1, keepdims=True), Dm_inv], axis=1))


def element_stiffness(model, tet_ids):
    """Linear stiffness matrices (k, 12, 12) [N/m] at rest of global tets ``tet_ids`` (k,) of a SimModel."""
    ids = np.asarray(tet_ids, dtype=np.int64)
    B = strain_matrices(model.Dm_inv[ids])
    return model.rest_volume[ids, None, None] * np.einsum("tji,tjk,tkl->til", B, model.C[ids], B)


def element_bounds(model, tet_ids):
    """Each tet's own exact undamped step bound ``2 / omega_e`` [s] (k,), its lumped masses a quarter each."""
    ids = np.asarray(tet_ids, dtype=np.int64)
    lam = np.linalg.eigvalsh(element_stiffness(model, ids))[:, -1]
    return 2.0 / np.sqrt(lam / model.lumped_mass[ids])


def front_bound(model, tet_ids):
    """Return the exact undamped step bound [s] of the tets ``tet_ids`` stepped together (no vertex held).

    ``2 / sqrt(lambda_max(M^-1 K))`` over the assembled stiffness K and lumped masses M of those
    tets (scipy ``eigsh``). Hanging vertices count as free: eliminating them only lowers
    ``lambda_max`` (a constrained Rayleigh quotient), so on a front with hanging vertices the
    step returned is at most the front's true bound.
    """
    ids = np.asarray(tet_ids, dtype=np.int64)
    n = len(model.rest_positions)
    K = assemble(model.tets[ids], element_stiffness(model, ids), n)
    mass = np.bincount(model.tets[ids].ravel(), weights=np.repeat(model.lumped_mass[ids], 4), minlength=n)
    return critical_step(K, mass)
