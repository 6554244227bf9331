"""Ellipsoid representation, the Li-Griffiths constraint and exact recovery."""

from __future__ import annotations

import numpy as np
import pytest

from retnav.bench.geometry import _random_rotation
from retnav.errors import GeometryError
from retnav.geometry import (
    Ellipsoid,
    ellipsoid_from_quadric,
    fit_ellipsoid,
    li_griffiths_constraint,
)
from retnav.geometry.ellipsoid import prior_sphere_moments, quadric_design


def _random_ellipsoid(rng: np.random.Generator, lo: float = 2.0, hi: float = 6.0) -> Ellipsoid:
    return Ellipsoid.from_axes(
        rng.uniform(-20, 20, 3), rng.uniform(lo, hi, 3), _random_rotation(rng)
    )


def _surface_points(e: Ellipsoid, rng: np.random.Generator, n: int) -> np.ndarray:
    u = rng.standard_normal((n, 3))
    return e.project(e.center + u)


def test_representation_round_trips() -> None:
    rng = np.random.default_rng(0)
    a = np.array([3.0, 4.0, 5.0])
    R = _random_rotation(rng)
    c = np.array([1.0, -2.0, 3.0])
    e = Ellipsoid.from_axes(c, a, R)
    np.testing.assert_allclose(e.L @ e.L.T, R @ np.diag(a**-2) @ R.T, atol=1e-14)
    assert np.all(np.triu(e.L, 1) == 0) and np.all(np.diag(e.L) > 0)
    np.testing.assert_allclose(e.semi_axes, a, rtol=1e-12)
    # Each rotation column is the direction of its semi-axis, up to sign.
    np.testing.assert_allclose(np.abs(np.sum(e.rotation * R, axis=0)), 1.0, atol=1e-10)
    assert np.linalg.det(e.rotation) == pytest.approx(1.0)
    S = e.S
    np.testing.assert_array_equal(
        S, [e.L[0, 0], e.L[1, 0], e.L[1, 1], e.L[2, 0], e.L[2, 1], e.L[2, 2]]
    )
    e2 = Ellipsoid.from_S(c, S)
    np.testing.assert_array_equal(e2.L, e.L)
    np.testing.assert_array_equal(Ellipsoid.from_theta(e.theta).L, e.L)
    # Column signs of a Cholesky factor are normalised away.
    flipped = Ellipsoid(c, e.L * np.array([1.0, -1.0, -1.0]))
    np.testing.assert_allclose(flipped.L, e.L, atol=0)


def test_level_radial_length_project_on_axes() -> None:
    e = Ellipsoid.from_axes(np.array([1.0, 2.0, 3.0]), np.array([2.0, 3.0, 4.0]))
    P = np.array([[3.0, 2.0, 3.0], [1.0, 2.0 + 1.5, 3.0], [1.0, 2.0, 3.0 - 8.0]])
    np.testing.assert_allclose(e.level(P), [1.0, 0.25, 4.0])
    np.testing.assert_allclose(e.radial_length(P), [2.0, 3.0, 4.0])
    np.testing.assert_allclose(e.project(P), [[3, 2, 3], [1, 5, 3], [1, 2, -1]], atol=1e-15)
    assert e.level(P[0]) == pytest.approx(1.0)  # single point -> scalar
    np.testing.assert_array_equal(e.contains(P), [False, True, False])


def test_projection_is_on_surface_along_the_ray() -> None:
    rng = np.random.default_rng(1)
    e = _random_ellipsoid(rng)
    P = e.center + rng.standard_normal((100, 3)) * 5
    Q = e.project(P)
    np.testing.assert_allclose(e.level(Q), 1.0, rtol=1e-12)
    d, dq = P - e.center, Q - e.center
    np.testing.assert_allclose(np.cross(d, dq), 0.0, atol=1e-11)  # same ray
    assert np.all(np.sum(d * dq, axis=1) > 0)  # same side
    np.testing.assert_allclose(e.radial_length(P), np.linalg.norm(dq, axis=1), rtol=1e-12)
    with pytest.raises(GeometryError, match="centre"):
        e.radial_length(e.center[None])


def test_surface_z_lower_and_upper_sheets() -> None:
    rng = np.random.default_rng(2)
    e = _random_ellipsoid(rng)
    xy = e.center[:2] + rng.uniform(-0.5, 0.5, (50, 2))
    for sheet in ("lower", "upper"):
        z = e.surface_z(xy, sheet)
        np.testing.assert_allclose(e.level(np.column_stack([xy, z])), 1.0, rtol=1e-10)
    assert np.all(e.surface_z(xy, "lower") < e.surface_z(xy, "upper"))
    with pytest.raises(GeometryError, match="footprint"):
        e.surface_z(e.center[None, :2] + 100.0)


def test_constraint_matrix_encodes_kJ_minus_I_squared() -> None:
    # The paper: I = a + b + c, J = ab + bc + ac - f^2 - g^2 - h^2; constraint kJ - I^2 = 1.
    rng = np.random.default_rng(3)
    for k in (4.0, 7.5):
        C = li_griffiths_constraint(k)
        np.testing.assert_array_equal(C, C.T)
        for _ in range(20):
            v = rng.standard_normal(10)
            a, b, c, f, g, h = v[:6]
            I = a + b + c
            J = a * b + b * c + a * c - f * f - g * g - h * h
            assert v @ C @ v == pytest.approx(k * J - I * I, rel=1e-12, abs=1e-12)
        # A constraint encoding only kJ (diagonal of the 3x3 block 0) differs on a = 1 alone.
        e_a = np.zeros(10)
        e_a[0] = 1.0
        assert e_a @ C @ e_a == -1.0
    # The unit sphere satisfies 4J - I^2 = 12 - 9 = 3 > 0, as it must for an ellipsoid.
    s = np.array([1, 1, 1, 0, 0, 0, 0, 0, 0, -1.0])
    assert s @ li_griffiths_constraint(4.0) @ s == pytest.approx(3.0)


def test_design_row_matches_paper_quadric() -> None:
    rng = np.random.default_rng(4)
    P = rng.standard_normal((5, 3))
    v = rng.standard_normal(10)
    a, b, c, f, g, h, p, q, r, d = v
    x, y, z = P.T
    expected = (
        a * x**2
        + b * y**2
        + c * z**2
        + 2 * f * y * z
        + 2 * g * x * z
        + 2 * h * x * y
        + 2 * p * x
        + 2 * q * y
        + 2 * r * z
        + d
    )
    np.testing.assert_allclose(quadric_design(P) @ v, expected, rtol=1e-12)


def test_prior_sphere_moments_are_exact() -> None:
    R = prior_sphere_moments()
    # Null vector: the unit sphere itself has zero residual on the unit sphere.
    s = np.array([1, 1, 1, 0, 0, 0, 0, 0, 0, -1.0])
    np.testing.assert_allclose(R @ s, 0.0, atol=1e-15)
    assert np.all(np.linalg.eigvalsh(R) > -1e-15)
    # Against a dense quadrature (Fibonacci sphere, error ~1/n^2 on smooth integrands).
    n = 20000
    k = np.arange(n) + 0.5
    zc = 1 - 2 * k / n
    t = np.pi * (3 - np.sqrt(5)) * k
    U = np.column_stack([np.sqrt(1 - zc**2) * np.cos(t), np.sqrt(1 - zc**2) * np.sin(t), zc])
    X = quadric_design(U)
    np.testing.assert_allclose(R, X.T @ X / n, atol=2e-6)


def test_quadric_conversion_rejects_non_ellipsoids() -> None:
    e = ellipsoid_from_quadric(np.array([1, 1, 1, 0, 0, 0, -1, 0, 0, -3.0]))  # (x-1)^2+.. = 4
    np.testing.assert_allclose(e.center, [1, 0, 0])
    np.testing.assert_allclose(e.semi_axes, [2, 2, 2])
    # Overall sign is irrelevant.
    e2 = ellipsoid_from_quadric(-np.array([1, 1, 1, 0, 0, 0, -1, 0, 0, -3.0]))
    np.testing.assert_allclose(e2.L, e.L)
    with pytest.raises(GeometryError, match="hyperboloid"):
        ellipsoid_from_quadric(np.array([1, 1, -1, 0, 0, 0, 0, 0, 0, -1.0]))
    with pytest.raises(GeometryError, match="paraboloid"):
        ellipsoid_from_quadric(np.array([1, 1, 0, 0, 0, 0, 0, 0, -0.5, 0.0]))
    with pytest.raises(GeometryError, match="imaginary"):
        ellipsoid_from_quadric(np.array([1, 1, 1, 0, 0, 0, 0, 0, 0, 1.0]))
    with pytest.raises(GeometryError, match="NaN"):
        ellipsoid_from_quadric(np.array([1, 1, 1, 0, 0, 0, 0, 0, 0, np.nan]))


@pytest.mark.parametrize("method", ["algebraic", "geometric", "default"])
def test_exact_points_recovered(method: str) -> None:
    rng = np.random.default_rng(5)
    for _ in range(10):
        # Ratios up to 3: beyond Li-Griffiths' k = 4 guarantee, exercising the k search.
        e = _random_ellipsoid(rng, 2.0, 6.0)
        P = _surface_points(e, rng, 60)
        w = rng.uniform(0.5, 2.0, len(P))
        f = fit_ellipsoid(P, w, method=method)
        np.testing.assert_allclose(f.center, e.center, rtol=0, atol=1e-9)
        np.testing.assert_allclose(f.L, e.L, rtol=0, atol=1e-9)
        np.testing.assert_allclose(f.semi_axes, e.semi_axes, rtol=0, atol=1e-9)


def test_exact_points_recovered_from_a_cap_and_with_lam_zero() -> None:
    rng = np.random.default_rng(6)
    e = Ellipsoid.from_axes(
        np.array([0.4, -0.3, 11.5]), np.array([10.6, 11.3, 12.4]), _random_rotation(rng)
    )
    u = rng.standard_normal((200, 3))
    u[:, 2] = -np.abs(u[:, 2]) - 1.5  # a cap around the bottom, ~35 degrees
    P = e.project(e.center + u)
    for kw in ({}, {"prior_center": e.center + 0.5, "prior_radius": 11.0, "lam": 0.0}):
        f = fit_ellipsoid(P, **kw)
        np.testing.assert_allclose(f.center, e.center, atol=1e-9)
        np.testing.assert_allclose(f.L, e.L, atol=1e-9)
