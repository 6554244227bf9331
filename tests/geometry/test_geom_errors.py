"""Bad input to the geometry stage raises typed errors; NaN never passes silently."""

from __future__ import annotations

import numpy as np
import pytest

from retnav.errors import ConfigError, GeometryError
from retnav.geometry import ChanceConstraint, Ellipsoid, estimate_geometry, fit_ellipsoid


@pytest.fixture()
def sphere_points() -> np.ndarray:
    rng = np.random.default_rng(0)
    u = rng.standard_normal((50, 3))
    return 5.0 * u / np.linalg.norm(u, axis=1)[:, None] + np.array([1.0, 2.0, 3.0])


def test_too_few_points(sphere_points: np.ndarray) -> None:
    with pytest.raises(GeometryError, match="at least 10 points, got 9"):
        fit_ellipsoid(sphere_points[:9])
    fit_ellipsoid(sphere_points[:10])  # 10 is enough for exact points


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_points(sphere_points: np.ndarray, bad: float) -> None:
    P = sphere_points.copy()
    P[7, 1] = bad
    with pytest.raises(GeometryError, match="NaN or inf"):
        fit_ellipsoid(P)


def test_wrong_point_shape() -> None:
    with pytest.raises(GeometryError, match="shape"):
        fit_ellipsoid(np.zeros((20, 2)))
    with pytest.raises(GeometryError, match="numeric"):
        fit_ellipsoid([["a", "b", "c"]] * 20)


def test_coplanar_and_collinear_points() -> None:
    rng = np.random.default_rng(1)
    xy = rng.uniform(-1, 1, (40, 2))
    plane = np.column_stack([xy, 0.3 * xy[:, 0] - 0.2 * xy[:, 1] + 4.0])
    with pytest.raises(GeometryError, match="plane"):
        fit_ellipsoid(plane)
    with pytest.raises(GeometryError, match="plane"):
        fit_ellipsoid(plane, prior_center=np.array([0, 0, 15.0]), prior_radius=11.0)
    t = rng.uniform(-1, 1, 40)
    line = np.column_stack([t, 2 * t + 1, -t])
    with pytest.raises(GeometryError, match="line"):
        fit_ellipsoid(line)
    with pytest.raises(GeometryError, match="coincide"):
        fit_ellipsoid(np.ones((20, 3)))


def test_bad_weights(sphere_points: np.ndarray) -> None:
    n = len(sphere_points)
    with pytest.raises(GeometryError, match=rf"shape \({n},\)"):
        fit_ellipsoid(sphere_points, np.ones(n - 1))
    with pytest.raises(GeometryError, match="shape"):
        fit_ellipsoid(sphere_points, np.ones((n, 1)))
    w = np.ones(n)
    w[3] = -1.0
    with pytest.raises(GeometryError, match="negative"):
        fit_ellipsoid(sphere_points, w)
    w[3] = np.nan
    with pytest.raises(GeometryError, match="NaN"):
        fit_ellipsoid(sphere_points, w)
    w = np.zeros(n)
    w[:5] = 1.0
    with pytest.raises(GeometryError, match="positive weight"):
        fit_ellipsoid(sphere_points, w)


def _hyperboloid_points(rng: np.random.Generator) -> list[np.ndarray]:
    t = rng.uniform(0, 2 * np.pi, 300)
    u = rng.uniform(-1.5, 1.5, 300)
    one_sheet = np.column_stack(
        [2 * np.cosh(u) * np.cos(t), 3 * np.cosh(u) * np.sin(t), np.sinh(u)]
    )
    x, y = rng.uniform(-2, 2, (2, 300))
    two_sheets = np.column_stack([x, y, np.sqrt(1 + x**2 + y**2) * rng.choice([-1, 1], 300)])
    saddle = np.column_stack([x / 2, y / 2, 0.2 * ((x / 2) ** 2 - (y / 2) ** 2)])
    return [one_sheet, two_sheets, saddle]


@pytest.mark.parametrize("method", ["algebraic", "geometric"])
def test_points_from_a_hyperboloid_are_rejected(method: str) -> None:
    for P in _hyperboloid_points(np.random.default_rng(2)):
        with pytest.raises(GeometryError, match="ellipsoid"):
            fit_ellipsoid(P, method=method)


def test_non_ellipsoid_parameters_are_rejected() -> None:
    with pytest.raises(GeometryError, match="lower-triangular"):
        Ellipsoid(np.zeros(3), np.array([[1.0, 0.5, 0], [0, 1, 0], [0, 0, 1]]))
    with pytest.raises(GeometryError, match="singular"):
        Ellipsoid(np.zeros(3), np.diag([1.0, 0.0, 1.0]))
    with pytest.raises(GeometryError, match="NaN"):
        Ellipsoid(np.array([0.0, np.nan, 0.0]), np.eye(3))
    with pytest.raises(GeometryError, match="positive definite"):
        Ellipsoid.from_matrix(np.zeros(3), np.diag([1.0, 1.0, -1.0]))  # a hyperboloid
    with pytest.raises(GeometryError, match="positive"):
        Ellipsoid.from_axes(np.zeros(3), np.array([1.0, -2.0, 3.0]))
    e = Ellipsoid.sphere(np.zeros(3), 2.0)
    with pytest.raises(GeometryError, match="NaN"):
        e.level(np.array([[0.0, np.nan, 1.0]]))


def test_bad_prior_and_options(sphere_points: np.ndarray) -> None:
    c0 = np.array([1.0, 2.0, 3.0])
    with pytest.raises(ConfigError, match="both"):
        fit_ellipsoid(sphere_points, prior_center=c0)
    with pytest.raises(ConfigError, match="prior_radius"):
        fit_ellipsoid(sphere_points, prior_center=c0, prior_radius=-1.0)
    with pytest.raises(GeometryError, match="prior_center"):
        fit_ellipsoid(sphere_points, prior_center=np.array([1.0, np.nan, 3.0]), prior_radius=5)
    with pytest.raises(ConfigError, match="lam"):
        fit_ellipsoid(sphere_points, lam=1.0)  # a gain without a prior means nothing
    with pytest.raises(ConfigError, match="lam"):
        fit_ellipsoid(sphere_points, prior_center=c0, prior_radius=5.0, lam=-1.0)
    with pytest.raises(ConfigError, match="lam"):
        fit_ellipsoid(sphere_points, prior_center=c0, prior_radius=5.0, lam=np.nan)
    with pytest.raises(ConfigError, match="method"):
        fit_ellipsoid(sphere_points, method="ransac")
    with pytest.raises(ConfigError, match="n_boot"):
        estimate_geometry(sphere_points, None, prior_center=c0, prior_radius=5.0, n_boot=1)


def test_chance_constraint_inputs() -> None:
    L = np.eye(3) / 10
    with pytest.raises(ConfigError, match="alpha"):
        ChanceConstraint(np.zeros(3), L, np.eye(9) * 1e-6, alpha=1.0)
    with pytest.raises(ConfigError, match="alpha"):
        ChanceConstraint(np.zeros(3), L, np.eye(9) * 1e-6, alpha=0.0)
    with pytest.raises(GeometryError, match=r"\(9, 9\)"):
        ChanceConstraint(np.zeros(3), L, np.eye(6))
    bad = np.eye(9)
    bad[0, 0] = -1.0
    with pytest.raises(GeometryError, match="semidefinite"):
        ChanceConstraint(np.zeros(3), L, bad)
    asym = np.eye(9)
    asym[0, 1] = 0.5
    with pytest.raises(GeometryError, match="symmetric"):
        ChanceConstraint(np.zeros(3), L, asym)
    with pytest.raises(GeometryError, match="NaN"):
        ChanceConstraint(np.zeros(3), L, np.full((9, 9), np.nan))
    cc = ChanceConstraint(np.zeros(3), L, np.eye(9) * 1e-6)
    for fn in (cc.value, cc.gradient, cc.hessian, cc.value_and_gradient, cc.exact_level):
        with pytest.raises(GeometryError, match="NaN"):
            fn(np.array([[0.0, 0.0, 1.0], [np.nan, 0.0, 0.0]]))
        with pytest.raises(GeometryError, match="shape"):
            fn(np.zeros((4, 2)))


def test_hyperboloid_rejected_with_given_weights_and_precise_data_accepted() -> None:
    rng = np.random.default_rng(3)
    P = _hyperboloid_points(rng)[0]
    # Stated noise of 10 um: a ~1 mm misfit is no noise.
    with pytest.raises(GeometryError, match="not consistent with an ellipsoid"):
        fit_ellipsoid(P, np.full(len(P), 1e4))
    # Noise-free points of an eye-sized ellipsoid on a small patch with a prior that is off:
    # the MAP fit leaves a small misfit the general quadric does not, but an ellipsoid does
    # explain the points, so this is no error (with or without weights).
    e = Ellipsoid.from_axes(np.array([0.2, -0.1, 11.5]), np.array([10.8, 11.6, 12.3]))
    xy = rng.uniform(-0.75, 0.75, (200, 2)) * np.array([1.0, 4 / 3])
    pts = np.column_stack([xy, e.surface_z(xy)])
    prior = dict(prior_center=e.center + np.array([0.8, -0.9, 0.7]), prior_radius=11.9)
    for w in (None, np.full(200, 1 / 0.03**2)):
        fit = fit_ellipsoid(pts, w, **prior)
        assert np.abs(fit.surface_z(xy) - e.surface_z(xy)).max() < 0.01
