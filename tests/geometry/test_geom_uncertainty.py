"""Bootstrap covariance of (p_c, S): shape, conditioning, reproducibility and calibration."""

from __future__ import annotations

import numpy as np
import pytest

from retnav.bench.geometry import paper_case
from retnav.errors import GeometryError
from retnav.geometry import (
    ChanceConstraint,
    Ellipsoid,
    estimate_geometry,
    estimate_geometry_repeated,
    fit_ellipsoid,
)

SIGMA = 0.03


def _redraw(case, rng: np.random.Generator) -> np.ndarray:
    """A fresh noisy sample of the same patch of the same true ellipsoid."""
    xy = case.patch_center + (rng.random((len(case.points), 2)) - 0.5) * case.patch_size
    clean = np.column_stack([xy, case.truth.surface_z(xy)])
    return clean + rng.standard_normal(clean.shape) * SIGMA


def test_estimate_structure_and_reproducibility() -> None:
    case = paper_case(np.random.default_rng(3), sigma=SIGMA)
    prior = dict(prior_center=case.prior_center, prior_radius=case.prior_radius)
    est = estimate_geometry(
        case.points, case.weights, n_boot=30, rng=np.random.default_rng(0), **prior
    )
    full = fit_ellipsoid(case.points, case.weights, **prior)
    np.testing.assert_array_equal(est.center_hat, full.center)
    np.testing.assert_array_equal(est.L_hat, full.L)
    np.testing.assert_array_equal(est.theta_hat, full.theta)
    assert est.Sigma.shape == (9, 9) and est.samples.shape == (30, 9)
    np.testing.assert_array_equal(est.Sigma, est.Sigma.T)
    ev = np.linalg.eigvalsh(est.Sigma)
    assert ev[0] > 0
    # The relative ridge bounds the condition number of the correlation matrix.
    d = np.sqrt(np.diag(est.Sigma))
    corr = est.Sigma / np.outer(d, d)
    assert np.linalg.cond(corr) < 2.0 / 1e-6
    # Replicates scatter around the full fit, not somewhere else.
    spread = np.sqrt(np.diag(np.cov(est.samples, rowvar=False)))
    assert np.all(np.abs(est.samples.mean(axis=0) - est.theta_hat) < 1.0 * spread + 1e-15)
    again = estimate_geometry(
        case.points, case.weights, n_boot=30, rng=np.random.default_rng(0), **prior
    )
    np.testing.assert_array_equal(again.Sigma, est.Sigma)
    other = estimate_geometry(
        case.points, case.weights, n_boot=30, rng=np.random.default_rng(1), **prior
    )
    assert not np.array_equal(other.Sigma, est.Sigma)
    cc = est.chance_constraint(0.99)
    assert isinstance(cc, ChanceConstraint) and cc.alpha == 0.99


def test_bootstrap_is_calibrated_against_repeated_experiments() -> None:
    case = paper_case(np.random.default_rng(21), sigma=SIGMA)
    prior = dict(prior_center=case.prior_center, prior_radius=case.prior_radius)
    w = np.full(len(case.points), 1 / SIGMA**2)
    # Retina height at the patch centre and at a corner of the 3 x 3 mm neighbourhood.
    xy0 = np.array([case.patch_center, case.patch_center + 1.5])

    def heights(theta: np.ndarray) -> np.ndarray:
        return Ellipsoid.from_theta(theta).surface_z(xy0)

    rng = np.random.default_rng(50)
    fits = [fit_ellipsoid(_redraw(case, rng), w, **prior) for _ in range(60)]
    empirical = np.std([f.surface_z(xy0) for f in fits], axis=0, ddof=1)
    ratios = []
    for k in range(4):
        pts = _redraw(case, rng)
        est = estimate_geometry(pts, w, n_boot=100, rng=np.random.default_rng(k), **prior)
        th = est.theta_hat
        J = np.empty((2, 9))
        for i in range(9):
            d = np.zeros(9)
            d[i] = 1e-7 * max(abs(th[i]), 1e-3)
            J[:, i] = (heights(th + d) - heights(th - d)) / (2 * d[i])
        predicted = np.sqrt(np.einsum("ki,ij,kj->k", J, est.Sigma, J))
        ratios.append(predicted / empirical)
    ratios = np.array(ratios)
    # Bootstrap std of the retina height vs the std over repeated experiments: equal up to
    # the sampling error of both (~10 % each) and the dataset-to-dataset spread.
    assert 0.75 <= ratios.mean() <= 1.33, ratios
    assert np.all((ratios > 0.5) & (ratios < 2.0)), ratios


def test_repeated_predictions_estimate() -> None:
    case = paper_case(np.random.default_rng(4), sigma=SIGMA)
    prior = dict(prior_center=case.prior_center, prior_radius=case.prior_radius)
    rng = np.random.default_rng(5)
    sets = np.stack([_redraw(case, rng) for _ in range(8)])
    ws = np.full(sets.shape[:2], 1 / SIGMA**2)
    est = estimate_geometry_repeated(sets, ws, **prior)
    assert est.samples.shape == (8, 9) and np.linalg.eigvalsh(est.Sigma)[0] > 0
    # Each replicate is the fit of its own set (a warm-started refit reaches the surface of a
    # fresh fit; parameters along directions the cost barely sees may differ by microns).
    xy = case.patch_center + (rng.random((400, 2)) - 0.5) * case.patch_size
    for r in (0, 5):
        f = fit_ellipsoid(sets[r], ws[r], **prior)
        dz = Ellipsoid.from_theta(est.samples[r]).surface_z(xy) - f.surface_z(xy)
        assert np.abs(dz).max() < 2e-4  # 0.2 um, against ~4 um fit error
    # Pooling 8 sets beats a single set over the patch.
    err_pooled = np.sqrt(np.mean((est.ellipsoid.surface_z(xy) - case.truth.surface_z(xy)) ** 2))
    err_single = [
        np.sqrt(np.mean((Ellipsoid.from_theta(t).surface_z(xy) - case.truth.surface_z(xy)) ** 2))
        for t in est.samples
    ]
    assert err_pooled < np.median(err_single)
    with pytest.raises(Exception, match="weight_sets"):
        estimate_geometry_repeated(sets, ws[:, :-1], **prior)


def test_single_and_batched_refinement_agree() -> None:
    # fit_ellipsoid refines one problem with the 2-D fast path; the bootstrap refines many
    # at once.  Both are the same iteration: replicates of the full data reproduce the fit.
    from retnav.geometry.ellipsoid import _lm, _prior_terms

    case = paper_case(np.random.default_rng(11), sigma=SIGMA)
    prior = dict(prior_center=case.prior_center, prior_radius=case.prior_radius)
    fit = fit_ellipsoid(case.points, case.weights, **prior)
    theta_p, d2 = _prior_terms(case.prior_center, case.prior_radius)
    start = np.concatenate([case.prior_center, np.array([1, 0, 1, 0, 0, 1]) / 11.0])
    batch, _ = _lm(
        np.stack([start, fit.theta]),
        np.stack([case.points] * 2),
        np.stack([case.weights] * 2),
        theta_p,
        d2,
        4.0,
        tol=1e-12,
    )
    xy = case.patch_center + (np.random.default_rng(0).random((400, 2)) - 0.5) * 3.0
    for theta in batch:
        dz = Ellipsoid.from_theta(theta).surface_z(xy) - fit.surface_z(xy)
        assert np.abs(dz).max() < 2e-4  # 0.2 um over the 3 x 3 mm neighbourhood


def _boundary_height(cc: ChanceConstraint, xy: np.ndarray, z_surface: float) -> float:
    """The lowest height above the fitted surface (mm) at xy where the constraint holds."""
    lo, hi = z_surface, z_surface + 1.0
    assert cc.value(np.array([*xy, lo])) > 0 and cc.value(np.array([*xy, hi])) < 0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if cc.value(np.array([*xy, mid])) > 0 else (lo, mid)
    return hi - z_surface


def test_a_shared_shift_adds_its_margin_in_quadrature() -> None:
    """A frame's shared depth error sigma moves every point alike, so the bootstrap cannot see
    it; added as a shift of the centre along z, the margin above the fitted retina grows to
    z_alpha sqrt(sigma_boot^2 + sigma^2): the known optimum of the linear constraint."""
    case = paper_case(np.random.default_rng(3), sigma=SIGMA)
    est = estimate_geometry(case.points, case.weights, n_boot=30, rng=np.random.default_rng(0),
                            prior_center=case.prior_center, prior_radius=case.prior_radius)
    xy = np.asarray(case.patch_center, float)
    z_fit = float(est.ellipsoid.surface_z(xy[None])[0])  # the retina, lower sheet
    base = est.chance_constraint(0.99)
    m0 = _boundary_height(base, xy, z_fit)
    assert 0.0 < m0 < 0.05  # the bootstrap's own margin: small, the points agree
    for sigma in (0.02, 0.05, 0.1):
        cc = est.with_shared_shift(sigma ** 2).chance_constraint(0.99)
        m = _boundary_height(cc, xy, z_fit)
        expected = np.sqrt(m0 ** 2 + (base.z * sigma) ** 2)
        assert abs(m - expected) < 0.03 * expected, (sigma, m, expected)
    # the direction is a direction: its length does not matter
    longer = est.with_shared_shift(0.05 ** 2, direction=(0.0, 0.0, 2.0)).chance_constraint(0.99)
    np.testing.assert_allclose(longer.Sigma, est.with_shared_shift(0.05 ** 2).Sigma)
    # no shift, no change; the estimate itself is left as it was
    same = est.with_shared_shift(0.0).chance_constraint(0.99)
    assert _boundary_height(same, xy, z_fit) == pytest.approx(m0, abs=1e-9)
    np.testing.assert_array_equal(est.chance_constraint(0.99).Sigma, base.Sigma)
    for bad in (-1e-4, float("nan")):
        with pytest.raises(GeometryError, match="variance"):
            est.with_shared_shift(bad)
    with pytest.raises(GeometryError, match="direction"):
        est.with_shared_shift(1e-4, direction=(0.0, 0.0, 0.0))
