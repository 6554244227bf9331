"""The MAP refinement's two bookkeepings (one problem on scalars, a batch on arrays) agree."""

from __future__ import annotations

import numpy as np
import pytest

from retnav.bench.geometry import paper_case
from retnav.geometry import fit_ellipsoid
from retnav.geometry.ellipsoid import _lm, _MAPProblem, _prior_terms, _solve_map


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
