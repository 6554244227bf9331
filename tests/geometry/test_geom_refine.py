"""The MAP refinement: its residuals and their Jacobian, and its two bookkeepings (one problem
on scalars, a batch on arrays), which agree."""

from __future__ import annotations

import numpy as np
import pytest

from retnav.bench.geometry import paper_case
from retnav.geometry import fit_ellipsoid
from retnav.geometry.ellipsoid import _lm, _MAPProblem, _prior_terms, _residuals, _solve_map


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_one_problem_and_a_batch_of_copies_take_the_same_steps(seed: int) -> None:
    # With the prior: without it the patch leaves the centre ill-determined by millimetres,
    # and round-off alone moves the optimum found.
    case = paper_case(np.random.default_rng(seed), sigma=0.03)
    theta_p, d2 = _prior_terms(case.prior_center, case.prior_radius)
    lam = 4.0
    # A start a few Gauss-Newton steps away, so that line search and damping both act.
    start = np.concatenate([case.prior_center + 0.3, np.array([1, 0, 1, 0, 0, 1]) / 11.0])
    one, cost_one = _lm(start[None], case.points, case.weights[None], theta_p, d2, lam)
    two, cost_two = _lm(
        np.stack([start, start]), case.points, np.stack([case.weights] * 2), theta_p, d2, lam
    )
    # Only the linear solver differs (Cholesky for one, LU for a batch): ~1e-12 relative.
    assert np.allclose(two, one, rtol=1e-8, atol=1e-10)
    assert np.allclose(cost_two, cost_one, rtol=1e-9)
    assert np.all(np.abs(one - start) > 0)  # it did move from the start


def test_a_batch_refines_each_replicate_as_on_its_own() -> None:
    # Replicates stop at different iterations; the finished ones must not move any more.
    cases = [paper_case(np.random.default_rng(s), sigma=0.03) for s in (3, 4)]
    P = np.stack([c.points for c in cases])
    w = np.stack([c.weights for c in cases])
    prior = dict(prior_center=cases[0].prior_center, prior_radius=cases[0].prior_radius)
    theta_p, d2 = _prior_terms(cases[0].prior_center, cases[0].prior_radius)
    fits = [fit_ellipsoid(c.points, c.weights, **prior) for c in cases]
    start = np.stack([fits[0].theta, fits[1].theta + 1e-3])  # one at its optimum, one not
    batch, _ = _lm(start, P, w, theta_p, d2, 4.0, tol=1e-12)
    for b in range(2):
        alone, _ = _lm(start[b][None], P[b], w[b][None], theta_p, d2, 4.0, tol=1e-12)
        assert np.allclose(batch[b], alone[0], rtol=1e-8, atol=1e-10)


def test_the_single_refinement_returns_the_residuals_of_its_result() -> None:
    case = paper_case(np.random.default_rng(5), sigma=0.03)
    theta_p, d2 = _prior_terms(case.prior_center, case.prior_radius)
    prob = _MAPProblem(case.points, case.weights, theta_p, 4.0 * d2)
    start = np.concatenate([case.prior_center, np.array([1, 0, 1, 0, 0, 1]) / 11.0])
    theta, cost, r = _solve_map(prob, start, 30, 1e-6)
    cost_at, r_at, _ = prob.evaluate(theta, False)
    assert np.array_equal(r, r_at) and cost == cost_at
    assert isinstance(cost, float) and r.shape == (len(case.points),)


def test_the_radial_residuals_jacobian_matches_finite_differences() -> None:
    # One surface, a batch sharing the points (bootstrap) and a batch with its own points.
    case = paper_case(np.random.default_rng(6), n=40, sigma=0.03)
    rng = np.random.default_rng(7)
    base = np.concatenate([case.prior_center, np.array([1.0, 0.1, 0.9, 0.05, -0.1, 1.1]) / 11.0])
    thetas = base + 0.01 * rng.standard_normal((3, 9))
    own = case.points + 0.05 * rng.standard_normal((3,) + case.points.shape)
    for theta, P in ((base, case.points), (thetas, case.points), (thetas, own)):
        r, J = _residuals(theta, P, True)
        assert r.shape == theta.shape[:-1] + (len(case.points),) and J.shape == r.shape + (9,)
        assert np.array_equal(_residuals(theta, P, False)[0], r)
        h = 1e-6
        for m in range(9):
            e = np.zeros(9)
            e[m] = h
            fd = (_residuals(theta + e, P, False)[0] - _residuals(theta - e, P, False)[0]) / (2 * h)
            assert np.allclose(J[..., m], fd, rtol=1e-5, atol=1e-7), m


def test_the_radial_residual_is_the_distance_along_the_ray_from_the_centre() -> None:
    # A sphere of radius 11 mm: points at radius rho along any ray have r = rho - 11.
    c = np.array([0.5, -0.3, 11.2])
    theta = np.concatenate([c, np.array([1, 0, 1, 0, 0, 1]) / 11.0])
    u = np.random.default_rng(8).standard_normal((50, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    rho = np.linspace(9.0, 13.0, 50)
    r, _ = _residuals(theta, c + rho[:, None] * u, False)
    assert np.allclose(r, rho - 11.0, atol=1e-12)
