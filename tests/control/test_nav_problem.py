"""The navigation problem: derivatives against finite differences, constraints at convergence."""

from __future__ import annotations

import numpy as np
import pytest
from control_scenarios import EYE_RADIUS_MM, make_scenario

from retnav.control.constraints import (
    EllipsoidLevelConstraint,
    rcm_error_mm,
    rcm_jacobian,
    rcm_residual,
)
from retnav.control.costs import relaxed_log_barrier
from retnav.control.ddp import DDPOptions, DDPSolver
from retnav.control.problem import NavigationConfig, NavigationProblem, NavTrajectory
from retnav.dynamics import so3_exp
from retnav.errors import ConfigError, ControlError

RNG = np.random.default_rng(11)


def _perturbed(xs: NavTrajectory, k: int, dx: np.ndarray) -> NavTrajectory:
    P, R, V, W = xs.P.copy(), xs.R.copy(), xs.V.copy(), xs.W.copy()
    P[k] += dx[0:3]
    R[k] = so3_exp(dx[3:6]) @ R[k]
    V[k] += dx[6:9]
    W[k] += dx[9:12]
    return NavTrajectory(P, R, V, W)


def _problem_near_limits(n_knots: int = 8):
    """A short problem whose trajectory sits inside every barrier's active range."""
    sc = make_scenario(start_offset=(0.02, 0.01, 0.06), v0=(0.4, -0.3, -2.4))
    cfg = NavigationConfig(n_knots=n_knots, horizon_s=0.1 * n_knots, barrier_range_chance_mm=0.5)
    prob = NavigationProblem(cfg, sc.x0, sc.hover, sc.p_s, sc.chance)
    us = RNG.uniform(-0.5, 0.5, size=(n_knots, 6))
    us[:, :3] *= cfg.a_max_mm_s2
    us[:, 3:] *= 0.3 * cfg.alpha_max_rad_s2
    return prob, us


def test_barrier_derivatives_and_continuity() -> None:
    delta, s0 = 0.01, 0.5
    s = np.array([-0.05, 0.0, 0.005, 0.0099, 0.0101, 0.03, 0.2, 0.4999, 0.5001, 2.0])
    b, db, ddb = relaxed_log_barrier(s, delta, s0)
    eps = 1e-7
    bp, dbp, _ = relaxed_log_barrier(s + eps, delta, s0)
    bm, dbm, _ = relaxed_log_barrier(s - eps, delta, s0)
    np.testing.assert_allclose(db, (bp - bm) / (2 * eps), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(ddb, (dbp - dbm) / (2 * eps), rtol=1e-5, atol=1e-4)
    # exactly zero beyond the range, C2 at both junctions, convex and decreasing inside
    assert b[-1] == 0.0 and db[-1] == 0.0 and ddb[-1] == 0.0
    for j in (delta, s0):
        lo = relaxed_log_barrier(np.array([j - 1e-9]), delta, s0)
        hi = relaxed_log_barrier(np.array([j + 1e-9]), delta, s0)
        for a, c in zip(lo, hi, strict=True):
            np.testing.assert_allclose(a, c, rtol=1e-6, atol=1e-6)
    assert np.all(ddb >= 0) and np.all(db <= 0)
    # inside (delta, s0) it differs from -log(s) by a function with bounded slope
    assert b[5] == pytest.approx(-np.log(0.03 / s0) + (0.03 / s0 - 1) - 0.5 * (0.03 / s0 - 1) ** 2)


def test_cost_gradient_and_hessian_match_finite_differences() -> None:
    prob, us = _problem_near_limits()
    xs = prob.rollout(us)
    slack = prob.slacks(xs, us)
    # the test is only meaningful if barriers are active: check some are inside their range
    assert np.any(slack[:, 0] < prob._chance_range)
    assert np.any(slack[:, 1] < 0.5) and np.any(slack[:, 3] < 0.5)
    lq = prob.lq_model(xs, us)
    T = prob.n_knots
    eps = 1e-6

    def cost(x: NavTrajectory, u: np.ndarray) -> float:
        return prob.evaluate(x, u).cost

    for k in (1, T // 2, T):
        g = np.zeros(12)
        for i in range(12):
            d = np.zeros(12)
            d[i] = eps
            g[i] = (cost(_perturbed(xs, k, d), us) - cost(_perturbed(xs, k, -d), us)) / (2 * eps)
        np.testing.assert_allclose(lq.lx[k], g, rtol=1e-5, atol=1e-6)
        Hfd = np.zeros((12, 12))
        for i in range(12):
            d = np.zeros(12)
            d[i] = eps
            lp = prob.lq_model(_perturbed(xs, k, d), us).lx[k]
            lm = prob.lq_model(_perturbed(xs, k, -d), us).lx[k]
            Hfd[:, i] = (lp - lm) / (2 * eps)
        # the stand-in's Hessian is exact, so Gauss-Newton = exact here (angles excepted:
        # the rotation carries no cost)
        np.testing.assert_allclose(lq.lxx[k], Hfd, rtol=1e-4, atol=1e-5)
    for k in (0, T - 1):
        g = np.zeros(6)
        for i in range(6):
            d = np.zeros(6)
            d[i] = eps
            up, um = us.copy(), us.copy()
            up[k] += d
            um[k] -= d
            g[i] = (cost(xs, up) - cost(xs, um)) / (2 * eps)
        np.testing.assert_allclose(lq.lu[k], g, rtol=1e-5, atol=1e-6)
        Hfd = np.zeros((6, 6))
        for i in range(6):
            up, um = us.copy(), us.copy()
            up[k, i] += eps
            um[k, i] -= eps
            Hfd[:, i] = (prob.lq_model(xs, up).lu[k] - prob.lq_model(xs, um).lu[k]) / (2 * eps)
        np.testing.assert_allclose(lq.luu[k], Hfd, rtol=1e-4, atol=1e-5)


def test_rcm_jacobian_and_stage_constraint_match_finite_differences() -> None:
    prob, us = _problem_near_limits()
    xs = prob.rollout(us)
    lq = prob.lq_model(xs, us)
    H = rcm_jacobian(xs.P, xs.R, prob.p_s)
    eps = 1e-6
    for k in (0, 3, prob.n_knots):
        Hfd = np.zeros((2, 12))
        for i in range(12):
            d = np.zeros(12)
            d[i] = eps
            xp, xm = _perturbed(xs, k, d), _perturbed(xs, k, -d)
            Hfd[:, i] = (
                rcm_residual(xp.P[k : k + 1], xp.R[k : k + 1], prob.p_s)[0]
                - rcm_residual(xm.P[k : k + 1], xm.R[k : k + 1], prob.p_s)[0]
            ) / (2 * eps)
        np.testing.assert_allclose(H[k], Hfd, atol=1e-8)
    # stage k constrains x_{k+1} = f(x_k, u_k): C = dh/dx_k, D = dh/du_k through the dynamics
    k = 2
    xk = xs.state(k)

    def h_next(x, u):
        y = prob.dynamics.step(x, u)
        return rcm_residual(y.p[None], y.R[None], prob.p_s)[0]

    Cfd = np.zeros((2, 12))
    for i in range(12):
        d = np.zeros(12)
        d[i] = eps
        xp = _perturbed(xs, k, d).state(k)
        xm = _perturbed(xs, k, -d).state(k)
        Cfd[:, i] = (h_next(xp, us[k]) - h_next(xm, us[k])) / (2 * eps)
    Dfd = np.zeros((2, 6))
    for i in range(6):
        d = np.zeros(6)
        d[i] = eps
        Dfd[:, i] = (h_next(xk, us[k] + d) - h_next(xk, us[k] - d)) / (2 * eps)
    np.testing.assert_allclose(lq.eq_C[k], Cfd, atol=1e-8)
    np.testing.assert_allclose(lq.eq_D[k], Dfd, atol=1e-8)
    # |h| is the paper's residual |(I - a a^T)(p_s - p)|
    np.testing.assert_allclose(
        np.linalg.norm(rcm_residual(xs.P, xs.R, prob.p_s), axis=1),
        rcm_error_mm(xs.P, xs.R, prob.p_s),
        atol=1e-12,
    )


def test_rollout_matches_dynamics_and_forward_reproduces_nominal() -> None:
    prob, us = _problem_near_limits()
    xs = prob.rollout(us)
    x = prob.x0
    for k in range(prob.n_knots):
        x = prob.dynamics.step(x, us[k])
        np.testing.assert_allclose(xs.P[k + 1], x.p, atol=1e-12)
        np.testing.assert_allclose(xs.R[k + 1], x.R, atol=1e-12)
    # zero step with any feedback reproduces the nominal trajectory exactly
    K = RNG.normal(size=(prob.n_knots, 6, 12))
    xn, un = prob.forward(xs, us, np.zeros_like(us), K, 1.0)
    np.testing.assert_allclose(un, us, atol=1e-12)
    np.testing.assert_allclose(xn.P, xs.P, atol=1e-12)


def _converged(scenario, chance=True, **cfg_kw):
    cfg = NavigationConfig(**cfg_kw)
    prob = NavigationProblem(
        cfg, scenario.x0, scenario.hover, scenario.p_s, scenario.chance if chance else None
    )
    res = DDPSolver(DDPOptions(tol_eq=1e-7)).solve(prob)
    return prob, res


@pytest.mark.parametrize("rollout", ["closed_loop", "model"])
def test_constraints_hold_at_convergence(rollout: str) -> None:
    # moving toward the retina at 2 mm/s, 0.5 mm above the goal: without the chance
    # constraint the optimal plan overshoots through the retina
    sc = make_scenario(start_offset=(0.2, 0.1, 0.5), v0=(0.0, 0.0, -2.0))
    prob_free, res_free = _converged(sc, chance=False, rollout=rollout)
    assert res_free.converged
    assert np.max(sc.chance.value(res_free.xs.P)) > 0.05  # the test is not vacuous
    prob, res = _converged(sc, rollout=rollout)
    assert res.converged, res.status
    d = prob.diagnostics(res.xs, res.us)
    assert np.max(d["rcm_error_mm"][1:]) <= 1e-3  # <= 1 um at every knot
    assert np.max(d["rcm_error_mm"]) <= 1e-6  # (the start satisfies it exactly)
    assert np.all(d["chance_value"] <= 0.0)
    cfg = prob.config
    assert np.all(d["speed_mm_s"] <= cfg.v_max_mm_s + 1e-12)
    assert np.all(d["rate_rad_s"] <= cfg.w_max_rad_s)
    assert np.all(d["u_over_limit"] <= 1.0)
    # the plan still ends at the hover point, at rest
    assert np.linalg.norm(res.xs.P[-1] - sc.hover) < 0.02
    assert np.linalg.norm(res.xs.V[-1]) < 0.05


def test_model_and_closed_loop_rollouts_reach_the_same_optimum() -> None:
    sc = make_scenario(start_offset=(0.4, -0.2, 1.5), v0=(0.5, 0.0, -1.0))
    _, res_cl = _converged(sc, rollout="closed_loop")
    _, res_m = _converged(sc, rollout="model")
    assert res_cl.converged and res_m.converged
    assert res_m.evaluation.cost == pytest.approx(res_cl.evaluation.cost, rel=1e-8)
    np.testing.assert_allclose(res_m.xs.P, res_cl.xs.P, atol=1e-6)


def test_rcm_ramp_brings_a_displaced_incision_point_back() -> None:
    sc = make_scenario()
    moved = sc.p_s + np.array([0.05, -0.04, 0.0])  # head drift moved the incision point
    prob = NavigationProblem(NavigationConfig(rcm_ramp_knots=5), sc.x0, sc.hover, moved, sc.chance)
    res = DDPSolver(DDPOptions(tol_eq=1e-7)).solve(prob)
    assert res.converged
    err = rcm_error_mm(res.xs.P, res.xs.R, moved)
    assert err[0] > 0.03
    np.testing.assert_allclose(err[1:5], err[0] * (1 - np.arange(1, 5) / 5), rtol=1e-4)
    assert np.max(err[5:]) <= 1e-6


def test_with_the_real_chance_constraint() -> None:
    from retnav.geometry import chance as chance_mod  # part of the package: must import
    sc = make_scenario(start_offset=(0.2, 0.1, 0.5), v0=(0.0, 0.0, -2.0))
    Sigma = np.diag([1e-4] * 3 + [1e-8] * 6)  # 10 um centre std, small shape uncertainty
    cc = chance_mod.ChanceConstraint(np.zeros(3), np.eye(3) / EYE_RADIUS_MM, Sigma, alpha=0.99)
    # the hover point must be feasible for the 99 % constraint: raise it if needed
    hover = sc.hover.copy()
    while cc.value(hover[None])[0] > -1e-3:
        hover[2] += 0.01
    prob = NavigationProblem(NavigationConfig(), sc.x0, hover, sc.p_s, cc)
    res = DDPSolver(DDPOptions(tol_eq=1e-7)).solve(prob)
    assert res.converged, res.status
    d = prob.diagnostics(res.xs, res.us)
    assert np.all(d["chance_value"] <= 0.0)
    assert np.max(d["rcm_error_mm"]) <= 1e-3


def test_config_and_input_validation() -> None:
    with pytest.raises(ConfigError):
        NavigationConfig(n_knots=1)
    with pytest.raises(ConfigError):
        NavigationConfig(v_max_mm_s=-1.0)
    with pytest.raises(ConfigError):
        NavigationConfig(rollout="magic")
    with pytest.raises(ConfigError):
        NavigationConfig(barrier_range_chance_mm=0.001)
    sc = make_scenario()
    with pytest.raises(ControlError):
        NavigationProblem(NavigationConfig(), sc.x0, np.array([np.nan, 0, 0]), sc.p_s)
    with pytest.raises(ControlError):
        NavigationProblem(NavigationConfig(), sc.x0, sc.hover, np.array([0, np.inf, 0]))
    bad = EllipsoidLevelConstraint.sphere(np.zeros(3), 1.0)
    assert bad.value(np.zeros((1, 3)))[0] == -1.0
