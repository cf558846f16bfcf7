"""The static reference solves of analysis/static.py: linear and quadratic (T10) tets on a tree's levels."""

import numpy as np
import pytest

from tet_adaptive_ros.analysis.static import (barycentric_gradients, linear_level, quadratic_body_load,
                                              quadratic_level, static_solve, strain_matrix, t10_gradients)
from tet_adaptive_ros.build import build_tree
from tet_adaptive_ros.scene import scene_from_dict
from tet_adaptive_ros.tree import LOCAL_EDGES

VOIGT = [(0, 0), (1, 1), (2, 2), (1, 2), (0, 2), (0, 1)]
LENGTH, WIDTH = 0.2, 0.05


def bar_tree(poisson, cells=(4, 1, 1), levels=2):
    """Build a homogeneous 0.2 x 0.05 x 0.05 m bar of 1e6 Pa, 1000 kg/m^3."""
    scene = {"name": "bar", "levels": levels,
             "body": {"kind": "box", "size": [LENGTH, WIDTH, WIDTH], "cells": list(cells)},
             "stiffness": {"kind": "constant", "youngs": 1e6, "poisson": poisson, "density": 1000.0}}
    tree, _ = build_tree(scene_from_dict(scene), progress=False)
    return tree


@pytest.fixture(scope="module")
def bar():
    return bar_tree(0.0)


@pytest.fixture(scope="module")
def cantilever():
    return bar_tree(0.3)


def test_t10_strain_of_a_quadratic_field_is_exact():
    """Nodal values of a quadratic field give its exact strain anywhere in the tet (shape functions, edge order)."""
    rng = np.random.default_rng(3)
    X = np.array([[0.0, 0.0, 0.0], [1.0, 0.1, 0.0], [0.2, 0.9, 0.1], [0.1, 0.2, 1.1]])
    X += 0.05 * rng.standard_normal((4, 3))
    nodes = np.concatenate([X, 0.5 * (X[LOCAL_EDGES[:, 0]] + X[LOCAL_EDGES[:, 1]])])   # (10, 3)
    A, Q = rng.standard_normal((3, 3)), rng.standard_normal((3, 3, 3))

    def field(x):
        return x @ A.T + np.einsum("ijk,...j,...k->...i", Q, x, x)

    def gradient(x):
        return A + np.einsum("ijk,k->ij", Q + Q.transpose(0, 2, 1), x)

    grads, _ = barycentric_gradients(X[None])
    L = rng.dirichlet(np.ones(4), size=5)[None]                                        # (1, 5, 4)
    B = strain_matrix(t10_gradients(L, grads))[0]                                      # (5, 6, 30)
    strain = B @ field(nodes).ravel()
    for q, x in enumerate(L[0] @ X):
        H = gradient(x)
        want = [H[a, b] if a == b else H[a, b] + H[b, a] for a, b in VOIGT]
        np.testing.assert_allclose(strain[q], want, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("rule", ["leaves", "gauss4"])
def test_quadratic_bar_under_axial_gravity_is_exact(bar, rule):
    """Poisson 0, held at x = 0, pulled by gravity along x: u = rho g (L x - x^2 / 2) / E at every node.

    The field is quadratic, so T10 with the consistent load has it exactly.
    """
    g = np.array([9.81, 0.0, 0.0])
    X = bar.rest_positions
    for level in range(bar.n_levels - 1):
        K, mass, nodes, _ = quadratic_level(bar, level, rule)
        assert mass.sum() == pytest.approx(1000.0 * LENGTH * WIDTH * WIDTH, rel=1e-12)
        u = static_solve(K, quadratic_body_load(bar, level, g), X[:, 0] <= 1e-9)
        used = np.unique(nodes)
        x = X[used, 0]
        np.testing.assert_allclose(u[used, 0], 1000.0 * 9.81 * (LENGTH * x - 0.5 * x * x) / 1e6, rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(u[used, 1:], 0.0, atol=1e-15)


def timoshenko_tip_sag(E, poisson, rho, g, length, width):
    """Tip deflection [m] of a square cantilever under its own weight (Timoshenko).

    Bending q L^4 / 8 E I plus shear q L^2 / 2 k G A, k Cowper's shear coefficient of a square.
    """
    area, inertia = width * width, width ** 4 / 12.0
    q, shear_modulus, k = rho * g * area, E / (2.0 * (1.0 + poisson)), 10.0 * (1.0 + poisson) / (12.0 + 11.0 * poisson)
    return q * length ** 4 / (8.0 * E * inertia) + q * length ** 2 / (2.0 * k * shear_modulus * area)


def test_linear_levels_lock_in_bending_and_quadratic_levels_converge(cantilever):
    """A cantilever's sag: linear levels far too stiff (locking), T10 levels converging to beam theory from below."""
    X = cantilever.rest_positions
    held = X[:, 0] <= 1e-9
    g = np.array([0.0, 0.0, -9.81])
    tip = np.isclose(X[:, 0], LENGTH)

    def sag(K, mass, load=None):
        u = static_solve(K, mass[:, None] * g if load is None else load, held)
        return -u[tip & (mass > 0), 2].mean()

    linear = [sag(*linear_level(cantilever, level)[:2]) for level in range(cantilever.n_levels)]
    quadratic = [sag(*quadratic_level(cantilever, level, "leaves")[:2]) for level in range(cantilever.n_levels - 1)]
    beam = timoshenko_tip_sag(1e6, 0.3, 1000.0, 9.81, LENGTH, WIDTH)
    assert linear[0] < linear[1] < linear[2] < quadratic[0] < quadratic[1] < beam
    # the leaves (4 through the thickness) are 20 % stiff; T10 on their vertices is within 5 % of
    # the beam (whose wall is free to contract, where the body's is held)
    assert linear[2] < 0.85 * beam
    assert quadratic[1] == pytest.approx(beam, rel=0.05)
    # consistent and lumped loads: the same total, nearly the same sag
    K, mass, _, _ = quadratic_level(cantilever, 1, "leaves")
    assert sag(K, mass, quadratic_body_load(cantilever, 1, g)) == pytest.approx(quadratic[1], rel=0.01)


def test_gauss4_takes_each_point_in_its_leaf():
    """On a body of two materials split along a level-0 face, the 4-point rule equals the exact leaf integration."""
    scene = {"name": "two", "levels": 2, "body": {"kind": "box", "size": [LENGTH, WIDTH, WIDTH], "cells": [4, 1, 1]},
             "stiffness": {"kind": "regions", "youngs": 1e6, "poisson": 0.3, "density": 1000.0,
                           "regions": [{"shape": "box", "min": [-1, -1, -1], "max": [0.1, 1, 1], "youngs": 1e7}]}}
    tree, _ = build_tree(scene_from_dict(scene), progress=False)
    K_leaves = quadratic_level(tree, 0, "leaves")[0]
    K_gauss = quadratic_level(tree, 0, "gauss4")[0]
    np.testing.assert_allclose(K_gauss.toarray(), K_leaves.toarray(), rtol=1e-9, atol=1e-9 * abs(K_leaves).max())


def test_quadratic_level_refuses_the_leaves_and_unknown_rules(bar):
    with pytest.raises(ValueError, match="no finer vertices"):
        quadratic_level(bar, bar.n_levels - 1)
    with pytest.raises(ValueError, match="rule"):
        quadratic_level(bar, 0, "midpoint")
