"""Materials: isotropic C, the Voigt convention, stiffness functions and their errors."""

import numpy as np
import pytest

from tet_adaptive_ros.errors import InputError
from tet_adaptive_ros.material import (VOIGT_ORDER, isotropic_C, lame, parse_stiffness_flag,
                                       strain_to_voigt, stiffness_from_dict, stress_to_voigt,
                                       voigt_to_strain, voigt_to_stress)

RNG = np.random.default_rng(7)


def _sym(n):
    a = RNG.normal(size=(n, 3, 3))
    return 0.5 * (a + np.swapaxes(a, 1, 2))


def test_isotropic_C_values():
    E, nu = 1e6, 0.3
    lam, mu = lame(E, nu)
    assert lam == pytest.approx(E * nu / ((1 + nu) * (1 - 2 * nu)))
    assert mu == pytest.approx(E / (2 * (1 + nu)))
    C = isotropic_C(E, nu)
    assert C.shape == (6, 6)
    np.testing.assert_allclose(C[:3, :3], lam + 2 * mu * np.eye(3), rtol=1e-15)
    np.testing.assert_allclose(C[3:, 3:], mu * np.eye(3), rtol=1e-15)
    assert np.all(C[:3, 3:] == 0) and np.all(C[3:, :3] == 0)
    assert np.all(np.linalg.eigvalsh(C) > 0)
    # uniaxial stress: the compliance gives back E and nu
    S = np.linalg.inv(C)
    assert 1.0 / S[0, 0] == pytest.approx(E, rel=1e-12)
    assert -S[1, 0] / S[0, 0] == pytest.approx(nu, rel=1e-12)


def test_isotropic_C_broadcasts():
    C = isotropic_C(np.array([[1e5, 2e5]]), np.array([[0.2, 0.4]]))
    assert C.shape == (1, 2, 6, 6)
    np.testing.assert_allclose(C[0, 1], isotropic_C(2e5, 0.4))


def test_voigt_round_trips_and_energy():
    assert VOIGT_ORDER == ("xx", "yy", "zz", "yz", "xz", "xy")
    E = _sym(20)
    eps = strain_to_voigt(E)
    np.testing.assert_allclose(eps[:, 3], 2 * E[:, 1, 2])  # engineering shear
    np.testing.assert_allclose(voigt_to_strain(eps), E, atol=1e-15)
    S = _sym(20)
    np.testing.assert_allclose(voigt_to_stress(stress_to_voigt(S)), S, atol=1e-15)
    # sigma = C eps reproduces S = lam tr(E) I + 2 mu E, and the energy density matches
    lam, mu = lame(3e5, 0.35)
    C = isotropic_C(3e5, 0.35)
    sig = eps @ C.T
    S_ref = lam * np.trace(E, axis1=1, axis2=2)[:, None, None] * np.eye(3) + 2 * mu * E
    np.testing.assert_allclose(voigt_to_stress(sig), S_ref, rtol=1e-12, atol=1e-9)
    W = 0.5 * np.einsum("ni,ij,nj->n", eps, C, eps)
    W_ref = 0.5 * lam * np.trace(E, axis1=1, axis2=2) ** 2 + mu * np.einsum("nij,nij->n", E, E)
    np.testing.assert_allclose(W, W_ref, rtol=1e-12)


def test_constant_and_describe_round_trip():
    fn = stiffness_from_dict({"kind": "constant", "youngs": 5e4, "poisson": 0.4, "density": 900})
    E, nu = fn(np.zeros((3, 3)))
    assert np.all(E == 5e4) and np.all(nu == 0.4) and fn.density == 900
    again = stiffness_from_dict(fn.describe())
    assert again.describe() == fn.describe()


def test_gradient_linear_and_log():
    fn = stiffness_from_dict({"kind": "gradient", "axis": "z", "start": 0.0, "end": 1.0,
                              "youngs_start": 1e5, "youngs_end": 1e3})
    p = np.array([[0, 0, -1.0], [0, 0, 0.0], [0, 0, 0.5], [0, 0, 1.0], [0, 0, 2.0]])
    E, _ = fn(p)
    np.testing.assert_allclose(E, [1e5, 1e5, 0.5 * (1e5 + 1e3), 1e3, 1e3])
    fn = stiffness_from_dict({"kind": "gradient", "axis": "x", "start": 1.0, "end": 3.0,
                              "youngs_start": 1e2, "youngs_end": 1e4, "interpolation": "log"})
    E, _ = fn(np.array([[2.0, 5, 5]]))
    assert E[0] == pytest.approx(1e3)


def test_regions_capsule_box_sphere():
    fn = stiffness_from_dict({"kind": "regions", "youngs": 1e4, "poisson": 0.45, "regions": [
        {"name": "vessel", "shape": "tube", "a": [0, 0, 0], "b": [1, 0, 0], "radius": 0.1, "youngs": 1e6},
        {"name": "cube", "shape": "box", "min": [2, 2, 2], "max": [3, 3, 3], "youngs": 2e5, "poisson": 0.3},
        {"name": "ball", "shape": "sphere", "center": [0, 0, 0], "radius": 0.05, "youngs": 7e5},
    ]})
    p = np.array([[0.5, 0.05, 0.0],    # inside the capsule
                  [0.5, 0.15, 0.0],    # outside it
                  [1.08, 0.0, 0.0],    # inside the capsule's end cap
                  [2.5, 2.5, 2.5],     # in the box
                  [0.0, 0.0, 0.01]])   # ball and capsule overlap: the later region wins
    E, nu = fn(p)
    np.testing.assert_allclose(E, [1e6, 1e4, 1e6, 2e5, 7e5])
    np.testing.assert_allclose(nu, [0.45, 0.45, 0.45, 0.3, 0.45])
    assert stiffness_from_dict(fn.describe())(p)[0].tolist() == E.tolist()


def test_voxel_field(tmp_path):
    grid = np.arange(1, 9, dtype=np.float64).reshape(2, 2, 2) * 1e4
    np.save(tmp_path / "field.npy", grid)
    fn = stiffness_from_dict({"kind": "voxel", "file": "field.npy", "bounds": [[0, 0, 0], [2, 2, 2]]},
                             base_dir=tmp_path)
    p = np.array([[0.5, 0.5, 0.5], [1.5, 0.5, 0.5], [1.5, 1.5, 1.5], [-5, -5, -5], [9, 9, 9]])
    E, _ = fn(p)
    np.testing.assert_allclose(E, [grid[0, 0, 0], grid[1, 0, 0], grid[1, 1, 1], grid[0, 0, 0], grid[1, 1, 1]])
    assert len(fn.describe()["grid_sha256"]) == 64


@pytest.mark.parametrize("spec, fragment", [
    ({"kind": "constant", "youngs": -1e5}, "youngs"),
    ({"kind": "constant", "youngs": float("nan")}, "youngs"),
    ({"kind": "constant", "youngs": 1e5, "poisson": 0.5}, "poisson"),
    ({"kind": "constant", "youngs": 1e5, "density": -3}, "density"),
    ({"kind": "gradient", "axis": "z", "start": 0, "end": 1, "youngs_start": 1e5, "youngs_end": -1e3}, "youngs_end"),
    ({"kind": "gradient", "axis": "z", "start": 0, "end": 1, "youngs_start": float("nan"), "youngs_end": 1e3},
     "youngs_start"),
    ({"kind": "gradient", "axis": "w", "start": 0, "end": 1, "youngs_start": 1, "youngs_end": 1}, "axis"),
    ({"kind": "regions", "youngs": 1e4, "regions": [
        {"name": "v", "shape": "capsule", "a": [0, 0, 0], "b": [1, 0, 0], "radius": 0.1, "youngs": -5}]}, "youngs"),
    ({"kind": "regions", "youngs": 1e4, "regions": [
        {"name": "v", "shape": "cone", "youngs": 5}]}, "shape"),
    ({"kind": "nonsense"}, r"^stiffness\.kind: must be one of constant, gradient, regions, voxel"),
])
def test_bad_stiffness_is_input_error(spec, fragment):
    with pytest.raises(InputError, match=fragment):
        stiffness_from_dict(spec)


@pytest.mark.parametrize("value, how", [(np.nan, "1 NaN"), (-1.0, "1 negative or zero"), (0.0, "1 negative or zero"),
                                        (np.inf, "1 infinite"), (1e13, "1 above 1e+12 Pa"), (1e-3, "1 below 1 Pa")])
def test_voxel_with_bad_cells_is_input_error(tmp_path, value, how):
    """A cell outside the tree's range [1, 1e12] Pa: build wrote a tree that load_tree refused; inf was 'NaN'."""
    grid = np.full((3, 3, 3), 1e4)
    grid[1, 2, 0] = value
    np.save(tmp_path / "bad.npy", grid)
    with pytest.raises(InputError) as err:
        stiffness_from_dict({"kind": "voxel", "file": str(tmp_path / "bad.npy"),
                             "bounds": [[0, 0, 0], [1, 1, 1]]})
    assert str(err.value) == (f"voxel stiffness file {tmp_path / 'bad.npy'}: 1 of 27 cells are outside the Young's "
                              f"modulus range [1, 1e+12] Pa ({how})")


def test_voxel_grid_at_the_range_ends_is_accepted(tmp_path):
    grid = np.full((2, 1, 1), 1.0)
    grid[1] = 1e12
    np.save(tmp_path / "ends.npy", grid.astype(np.float32))
    fn = stiffness_from_dict({"kind": "voxel", "file": "ends.npy", "bounds": [[0, 0, 0], [2, 1, 1]]},
                             base_dir=tmp_path)
    assert fn(np.array([[0.5, 0.5, 0.5], [1.5, 0.5, 0.5]]))[0] == pytest.approx([1.0, 1e12])


def test_voxel_missing_file_is_input_error(tmp_path):
    with pytest.raises(InputError, match="no such voxel stiffness file"):
        stiffness_from_dict({"kind": "voxel", "file": str(tmp_path / "none.npy"), "bounds": [[0, 0, 0], [1, 1, 1]]})


def test_parse_stiffness_flag():
    assert parse_stiffness_flag("constant:2e5") == {"kind": "constant", "youngs": 2e5, "poisson": 0.3}
    assert parse_stiffness_flag("constant:2e5,0.4")["poisson"] == 0.4
    g = parse_stiffness_flag("gradient:z:2e5:1e4")
    assert g["axis"] == "z" and g["start"] is None and g["end"] is None
    assert parse_stiffness_flag("gradient:x:1:2:0:0.4")["end"] == 0.4
    for bad in ("constant", "constant:abc", "spline:1", "gradient:z:1"):
        with pytest.raises(InputError, match="cannot parse --stiffness"):
            parse_stiffness_flag(bad)
