"""Goal-pixel patterns, the sigma^2 table, and points through a Predictor."""

from __future__ import annotations

import numpy as np
import pytest

from retnav.bench.geometry import paper_case, surface_errors
from retnav.errors import ConfigError, DataError, GeometryError
from retnav.geometry import (
    Sigma2Table,
    estimate_from_predictor,
    estimate_geometry,
    fit_ellipsoid,
    points_from_predictions,
    sample_goal_pixels,
    sample_points,
)

GOAL = np.array([320.0, 240.0])


@pytest.mark.parametrize("pattern", ["disc", "grid", "rings", "random"])
@pytest.mark.parametrize("n", [1, 37, 200, 256])
def test_patterns_count_extent_and_distinctness(pattern: str, n: int) -> None:
    px = sample_goal_pixels(GOAL, n=n, pattern=pattern, radius_px=30.0)
    assert px.shape == (n, 2)
    r = np.linalg.norm(px - GOAL, axis=1)
    bound = 30.0 * np.sqrt(2) if pattern == "grid" else 30.0
    assert np.all(r <= bound + 1e-9)
    assert len(np.unique(np.round(px, 9), axis=0)) == n
    if pattern != "random":  # deterministic without rng
        np.testing.assert_array_equal(px, sample_goal_pixels(GOAL, n, pattern, 30.0))


@pytest.mark.parametrize("pattern", ["disc", "random"])
def test_disc_patterns_have_uniform_density(pattern: str) -> None:
    n = 2000
    px = sample_goal_pixels(
        GOAL, n=n, pattern=pattern, radius_px=30.0, rng=np.random.default_rng(0)
    )
    r = np.linalg.norm(px - GOAL, axis=1)
    # Uniform over the disc: the fraction within radius rho is (rho / R)^2.
    for frac in (0.25, 0.5, 0.75):
        inside = np.mean(r <= 30.0 * np.sqrt(frac))
        tol = 2.0 / n if pattern == "disc" else 4 * np.sqrt(frac * (1 - frac) / n)
        assert abs(inside - frac) <= tol
    ang = np.arctan2(*(px - GOAL).T[::-1])
    assert abs(np.mean(np.cos(ang))) < 0.05 and abs(np.mean(np.sin(ang))) < 0.05


def test_disc_rng_rotates_the_same_pattern() -> None:
    a = sample_goal_pixels(GOAL, 200, "disc", 30.0)
    b = sample_goal_pixels(GOAL, 200, "disc", 30.0, rng=np.random.default_rng(1))
    np.testing.assert_allclose(
        np.linalg.norm(a - GOAL, axis=1), np.linalg.norm(b - GOAL, axis=1), rtol=1e-12
    )
    assert not np.allclose(a, b)


def test_grid_is_a_square_lattice_and_rings_are_concentric() -> None:
    px = sample_goal_pixels(GOAL, 225, "grid", 30.0)  # 15 x 15 exactly
    np.testing.assert_allclose(np.sort(np.unique(px[:, 0])) - GOAL[0], np.linspace(-30, 30, 15))
    np.testing.assert_allclose(px.mean(axis=0), GOAL, atol=1e-12)
    px = sample_goal_pixels(GOAL, 200, "grid", 30.0)  # nearest 200 of 15 x 15
    assert np.all(np.abs(px - GOAL) <= 30.0 + 1e-12)
    rings = sample_goal_pixels(GOAL, 200, "rings", 30.0)
    np.testing.assert_array_equal(rings[0], GOAL)
    r = np.linalg.norm(rings - GOAL, axis=1)
    K = len(np.unique(np.round(r, 9))) - 1
    np.testing.assert_allclose(np.unique(np.round(r, 9))[1:], 30.0 * np.arange(1, K + 1) / K)
    # Points per ring grow with the radius, like the circumference.
    counts = [np.sum(np.isclose(r, 30.0 * k / K)) for k in range(1, K + 1)]
    assert all(c1 < c2 for c1, c2 in zip(counts[:-1], counts[1:], strict=True))


def test_pattern_errors() -> None:
    with pytest.raises(ConfigError, match="pattern"):
        sample_goal_pixels(GOAL, 10, "hexagon")
    with pytest.raises(ConfigError, match="n="):
        sample_goal_pixels(GOAL, 0)
    with pytest.raises(ConfigError, match="radius_px"):
        sample_goal_pixels(GOAL, 10, radius_px=-1.0)
    with pytest.raises(ConfigError, match="goal_px"):
        sample_goal_pixels(np.array([np.nan, 1.0]), 10)


def test_sigma2_table_groups_and_weights() -> None:
    t = Sigma2Table(np.array([0.0, 1.0, 3.0, np.inf]), np.array([1e-4, 4e-4, 9e-4]))
    np.testing.assert_array_equal(
        t.groups_for(np.array([0.0, 0.99, 1.0, 2.5, 40.0])), [0, 0, 1, 1, 2]
    )
    np.testing.assert_allclose(t.weights_for(np.array([0.5, 2.0, 5.0])), [1e4, 2500, 1 / 9e-4])
    # Per-axis variances: the weight is 1 / variance along the normal.
    ta = Sigma2Table(np.array([0.0, np.inf]), np.array([[1e-4, 4e-4, 9e-4]]))
    np.testing.assert_allclose(ta.weights_for(np.array([1.0])), [1 / 9e-4])
    n = np.array([1.0, 1.0, 0.0])
    np.testing.assert_allclose(ta.weights_for(np.array([1.0]), normal=n), [1 / 2.5e-4])
    # Per-prediction std combined with the table.
    std = np.array([[0.0, 0.0, 0.02], [0.0, 0.0, 0.05]])
    d = np.array([0.5, 0.5])
    np.testing.assert_allclose(t.weights_for(d, d_std=std), [1 / 4e-4, 1 / 25e-4])
    np.testing.assert_allclose(t.weights_for(d, d_std=std, combine="sum"), [1 / 5e-4, 1 / 26e-4])
    np.testing.assert_allclose(t.weights_for(d, d_std=std, combine="table"), [1e4, 1e4])
    with pytest.raises(GeometryError, match="outside"):
        Sigma2Table(np.array([0.0, 5.0]), np.array([1e-4])).weights_for(np.array([6.0]))
    with pytest.raises(GeometryError, match="NaN"):
        t.weights_for(np.array([np.nan]))
    with pytest.raises(ConfigError, match="combine"):
        t.weights_for(d, combine="min")
    with pytest.raises(ConfigError):
        Sigma2Table(np.array([0.0, 1.0, 0.5]), np.array([1.0, 1.0]))
    with pytest.raises(ConfigError):
        Sigma2Table(np.array([0.0, 1.0]), np.array([-1.0]))
    with pytest.raises(ConfigError):
        Sigma2Table(np.array([0.0, 1.0]), np.array([1.0, 2.0]))


def test_sigma2_table_from_validation_recovers_variances() -> None:
    rng = np.random.default_rng(0)
    M = 20000
    dist = rng.uniform(0, 6, M)
    sd = np.where(dist < 2, 0.02, 0.05)[:, None] * np.array([1.0, 1.0, 2.0])
    err = rng.standard_normal((M, 3)) * sd
    t = Sigma2Table.from_validation(dist, err, np.array([0.0, 2.0, np.inf]))
    expected = np.array([[0.02**2, 0.02**2, 0.04**2], [0.05**2, 0.05**2, 0.1**2]])
    np.testing.assert_allclose(t.variances_mm2, expected, rtol=0.06)  # ~4 sigma of 1/sqrt(M/6)
    with pytest.raises(DataError, match="group"):
        Sigma2Table.from_validation(dist, err, np.array([0.0, 2.0, 100.0, np.inf]))


def test_points_from_predictions() -> None:
    tip = np.array([1.0, 2.0, 3.0])
    d = np.array([[0.5, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, -4.0]])
    t = Sigma2Table(np.array([0.0, 1.0, 3.0, np.inf]), np.array([1e-4, 4e-4, 9e-4]))
    pts, w = points_from_predictions(tip, d, None, t)
    np.testing.assert_allclose(pts, tip + d)
    np.testing.assert_allclose(w, [1e4, 2500, 1 / 9e-4])
    pts, w = points_from_predictions(tip, d, np.full((3, 3), 0.1), None)
    np.testing.assert_allclose(w, 100.0)
    bad = d.copy()
    bad[1, 2] = np.nan
    with pytest.raises(GeometryError, match="NaN"):
        points_from_predictions(tip, bad, None, t)
    with pytest.raises(ConfigError, match="sigma2_table"):
        points_from_predictions(tip, d, None, None)
    with pytest.raises(GeometryError, match="zero"):
        points_from_predictions(tip, d, np.zeros((3, 3)), None)


class _SurfacePredictor:
    """A noise-free oracle: pixel -> (x, y) on a 0.025 mm/px grid, z on the true retina."""

    def __init__(self, case, tip: np.ndarray) -> None:
        self.case, self.tip, self.calls = case, tip, []

    def xy(self, px: np.ndarray) -> np.ndarray:
        return self.case.patch_center + (px - GOAL) * 0.025

    def predict(self, image: np.ndarray, goal_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self.calls.append((image.shape, image.dtype, goal_px.shape))
        xy = self.xy(goal_px)
        goal = np.column_stack([xy, self.case.truth.surface_z(xy)])
        return goal - self.tip, np.full((len(goal_px), 3), 0.03)


def test_sample_points_calls_predictor_once_and_fits() -> None:
    case = paper_case(np.random.default_rng(0))
    tip = np.array([*case.patch_center, case.truth.surface_z(case.patch_center[None])[0] + 2.0])
    pred = _SurfacePredictor(case, tip)
    image = np.zeros((480, 640, 3), dtype=np.uint8)
    table = Sigma2Table.constant(0.03**2)
    pts, w = sample_points(pred, image, tip, GOAL, n=200, radius_px=40.0, sigma2_table=table)
    assert pred.calls == [((480, 640, 3), np.uint8, (200, 2))]
    assert pts.shape == (200, 3) and w.shape == (200,)
    np.testing.assert_allclose(case.truth.level(pts), 1.0, rtol=1e-12)
    np.testing.assert_allclose(w, 1 / 0.03**2)
    # End to end: noise-free points and the anatomical prior give the retina to < 1 um.
    fit = fit_ellipsoid(pts, w, prior_center=case.prior_center, prior_radius=case.prior_radius)
    patch, _ = surface_errors(fit, case)
    assert patch < 1e-3


def test_sample_points_rejects_bad_input() -> None:
    case = paper_case(np.random.default_rng(0))
    tip = np.array([0.0, 0.0, 5.0])
    pred = _SurfacePredictor(case, tip)
    image = np.zeros((480, 640, 3), dtype=np.uint8)
    with pytest.raises(GeometryError, match="outside"):
        sample_points(pred, image, tip, np.array([5.0, 5.0]), n=50)
    with pytest.raises(GeometryError, match="uint8"):
        sample_points(pred, image.astype(float), tip, GOAL, n=50)
    with pytest.raises(GeometryError, match="uint8"):
        sample_points(pred, image[..., 0], tip, GOAL, n=50)

    class Short:
        def predict(self, image, goal_px):
            return np.zeros((len(goal_px) - 1, 3)), None

    with pytest.raises(GeometryError, match="shape"):
        sample_points(Short(), image, tip, GOAL, n=50, sigma2_table=Sigma2Table.constant(1e-3))

    class Nan:
        def predict(self, image, goal_px):
            d = np.ones((len(goal_px), 3))
            d[3] = np.nan
            return d, np.ones_like(d)

    with pytest.raises(GeometryError, match="NaN"):
        sample_points(Nan(), image, tip, GOAL, n=50, sigma2_table=Sigma2Table.constant(1e-3))


def test_sigma2_table_from_artifact_matches_the_sidecar_semantics() -> None:
    table = {
        "edges_mm": [0.5, 1.0, 3.0, "inf"],
        "sigma2_mm2": [[1e-4, 1e-4, 4e-4], [2e-4, 2e-4, 9e-4], [0.0, 3e-4, 16e-4]],
    }
    t = Sigma2Table.from_artifact(table)
    d = np.array([0.1, 0.7, 2.0, 50.0])  # below the first edge: the first group
    np.testing.assert_array_equal(t.groups_for(d), [0, 0, 1, 2])
    np.testing.assert_allclose(t.variances_for(d)[:, 2], [4e-4, 4e-4, 9e-4, 16e-4])
    assert t.variances_mm2.min() > 0  # a zero variance is floored, never an infinite weight
    from retnav.model.predictor import group_sigma2  # in the package: a broken import fails

    np.testing.assert_allclose(t.variances_for(d), np.maximum(group_sigma2(table, d), 1e-12))
    with pytest.raises(ConfigError, match="sigma2_table"):
        Sigma2Table.from_artifact({"edges": [0, 1]})
    with pytest.raises(ConfigError):
        Sigma2Table.from_artifact({"edges_mm": [0, 1, 2], "sigma2_mm2": [[1e-4] * 3]})


def test_estimate_from_predictor_is_sample_then_estimate() -> None:
    case = paper_case(np.random.default_rng(0))
    tip = np.array([*case.patch_center, case.truth.surface_z(case.patch_center[None])[0] + 2.0])
    pred = _SurfacePredictor(case, tip)
    image = np.zeros((480, 640, 3), dtype=np.uint8)
    table = Sigma2Table.constant(0.03**2)
    prior = dict(prior_center=case.prior_center, prior_radius=case.prior_radius)
    est = estimate_from_predictor(
        pred,
        image,
        tip,
        GOAL,
        sigma2_table=table,
        n=200,
        radius_px=40.0,
        n_boot=10,
        rng=np.random.default_rng(3),
        **prior,
    )
    assert len(pred.calls) == 1 and pred.calls[0][2] == (200, 2)
    gen = np.random.default_rng(3)
    pts, w = sample_points(pred, image, tip, GOAL, 200, radius_px=40.0, sigma2_table=table, rng=gen)
    ref = estimate_geometry(pts, w, n_boot=10, rng=gen, **prior)
    np.testing.assert_array_equal(est.theta_hat, ref.theta_hat)
    np.testing.assert_array_equal(est.Sigma, ref.Sigma)
    assert est.samples.shape == (10, 9)
    cc = est.chance_constraint(0.99)
    above = np.array([[*case.patch_center, case.truth.surface_z(case.patch_center[None])[0] + 1]])
    assert cc.value(above)[0] < 0  # 1 mm above the retina is safe


def test_sigma2_table_from_artifact_rejects_negative_variances() -> None:
    with pytest.raises(ConfigError, match="variances"):
        Sigma2Table.from_artifact({"edges_mm": [0, "inf"], "sigma2_mm2": [[1e-4, -1e-4, 1e-4]]})


def test_the_robust_error_table_reads_the_core_of_the_errors_not_the_misses() -> None:
    """1.4826 x median |e| is sigma for Gaussian errors; 2 % gross misses of 1 mm inflate the
    variance about 8x but barely move it. Groups as the sidecar's table says, outer edges
    open, an empty group filled from its nearest measured one."""
    rng = np.random.default_rng(0)
    e = rng.normal(0.0, 0.05, (20_000, 3))
    e[:400] = 1.0  # the validation's few gross misses
    med = np.median(np.abs(e), axis=0)
    table = {"groups": [{"lo_mm": 0.1, "hi_mm": 0.5, "median_abs_mm": med.tolist()},
                        {"lo_mm": 0.5, "hi_mm": 1.0, "median_abs_mm": (2 * med).tolist()},
                        {"lo_mm": 1.0, "hi_mm": 4.0, "median_abs_mm": None}]}
    t = Sigma2Table.robust_from_error_table(table)
    v = t.variances_for(np.array([0.0, 0.2, 0.7, 2.0, 50.0]))
    assert np.allclose(np.sqrt(v[1]), 0.05, rtol=0.05)  # sigma, within 5 %
    assert np.var(e[:, 2]) > 8 * v[1, 2]                   # what the plain variance reads
    np.testing.assert_allclose(v[0], v[1])  # below the first edge: the first group
    np.testing.assert_allclose(v[2], 4 * v[1])
    np.testing.assert_allclose(v[3], v[2])  # the empty group: its nearest measured one's
    np.testing.assert_allclose(v[4], v[2])  # beyond the last edge: the last group
    for bad in ({}, {"groups": []}, {"groups": [{"lo_mm": 0, "hi_mm": 1}]},
                {"groups": [{"lo_mm": 0, "hi_mm": 1, "median_abs_mm": [1, 1, 1]},
                            {"lo_mm": 2, "hi_mm": 3, "median_abs_mm": [1, 1, 1]}]},
                {"groups": [{"lo_mm": 0, "hi_mm": 1, "median_abs_mm": None}]},
                {"groups": [{"lo_mm": 0, "hi_mm": 1, "median_abs_mm": [1, 1]}]}):
        with pytest.raises(ConfigError, match="val_error_table"):
            Sigma2Table.robust_from_error_table(bad)
