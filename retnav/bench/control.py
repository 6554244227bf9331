"""`retnav-bench control`: DDP/MPC solve times on the navigation problem.

The scenario: a 12 mm spherical eye, the tip 3 mm above the goal at rest with the shaft
through the incision point, the retina constraint ``retnav.geometry.ChanceConstraint``
(alpha 0.99), 50 knots over 5 s. Figures (wall time, time.perf_counter, one thread; the
load average is reported because other jobs on the machine inflate the medians):
    * warm_solve_ms_median (and _p10, _p90): one warm-started MPC solve of the full problem
      (RCM + chance constraint + velocity/acceleration limits), as the MPC runs it along a
      closed-loop approach: shift by one control period, ``max_iter_warm`` iteration(s) with
      the MPC's default "model" forward pass.
    * warm_solve_closed_loop_ms_median: the same with the closed-loop (DDP) forward pass.
    * mpc_step_ms_median: a whole ``MPCController.step`` (checks, solve, diagnostics).
    * warm_solve_cpu_ms_median, mpc_step_cpu_ms_median: the same two in the process's CPU
      time (time.process_time), which other jobs on the machine do not inflate: the figures to
      compare with each other when the two loops may have run under different load.
    * warm_cost_gap_rel_median: (cost of the warm plan - cost after solving the same step to
      convergence) / the latter; warm_rcm_residual_um_max: the warm plans' largest RCM
      residual (um).
    * cold_solve_ms_median: the MPC's first solve (zero controls, to convergence);
      cold_solve_closed_loop_ms_median: the same with the closed-loop forward pass.
    * rcm_residual_um_max, chance_max, u_over_limit_max: constraint figures of the cold
      solution.
    * unconstrained_ms_median: our solver on the unconstrained comparison problem (no RCM, no
      retina; the limit barriers as smooth costs).
    * crocoddyl_ms_median / ratio_vs_crocoddyl / crocoddyl_cost_rel_diff: crocoddyl's
      SolverFDDP with a Python action model on that same problem (only where crocoddyl
      imports).
"""

from __future__ import annotations

import os
import time
from typing import Any

import numpy as np

from retnav.control.constraints import EllipsoidLevelConstraint
from retnav.control.costs import relaxed_log_barrier_scalar
from retnav.control.ddp import DDPOptions, DDPSolver, shift_controls
from retnav.control.mpc import MPCConfig, MPCController
from retnav.control.problem import NavigationConfig, NavigationProblem
from retnav.dynamics import TipDynamics, TipState

__all__ = ["run", "benchmark_scenario", "unconstrained_problem", "build_crocoddyl_problem"]


def _frame(axis: np.ndarray) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    t = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(t, a)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(a, x), a])


def retina_constraint(center: np.ndarray, radius_mm: float) -> Any:
    """The retina constraint of the benchmark: ``retnav.geometry.ChanceConstraint`` (alpha
    0.99, centre std 10 um, shape std 1e-4 / mm) about a sphere, or the deterministic
    :class:`EllipsoidLevelConstraint` where ``retnav.geometry`` does not import."""
    try:
        from retnav.geometry import ChanceConstraint
    except ImportError:  # pragma: no cover - geometry is part of the package
        return EllipsoidLevelConstraint.sphere(center, radius_mm)
    Sigma = np.diag([1e-4] * 3 + [1e-8] * 6)
    return ChanceConstraint(np.asarray(center, float), np.eye(3) / radius_mm, Sigma, alpha=0.99)


def benchmark_scenario() -> dict[str, Any]:
    """12 mm spherical eye; tip 3 mm above the goal at rest; shaft through the incision.

    Returns dict with x0 (TipState), goal (3,) mm on the retina, hover (3,) mm (the plan's
    target: 0.05 mm above the goal, raised in 0.01 mm steps until the chance constraint's
    value there is <= -5e-3, ~30 um of slack), p_s (3,) mm, chance (see
    :func:`retina_constraint`).
    """
    n = np.array([0.05, 0.03, -1.0])
    goal = 12.0 * n / np.linalg.norm(n)
    p0 = goal + np.array([0.5, -0.3, 3.05])
    p_s = 12.0 * np.array([0.6, 0.0, 0.8])
    x0 = TipState(p=p0, R=_frame(p0 - p_s), v=np.zeros(3), w=np.zeros(3))
    chance = retina_constraint(np.zeros(3), 12.0)
    hover = goal + np.array([0.0, 0.0, 0.05])
    while float(np.asarray(chance.value(hover[None]))[0]) > -5e-3:  # ~30 um of slack
        hover[2] += 0.01
    return {"x0": x0, "goal": goal, "hover": hover, "p_s": p_s, "chance": chance}


def unconstrained_problem(config: NavigationConfig | None = None) -> NavigationProblem:
    """The comparison problem: no RCM, no retina; the tip starts at 2.5 mm/s sideways so the
    speed and acceleration barriers (smooth costs here) are active."""
    sc = benchmark_scenario()
    x0 = TipState(
        p=sc["x0"].p, R=sc["x0"].R, v=np.array([2.5, 0.0, 0.0]), w=np.array([0.0, 0.1, 0.0])
    )
    return NavigationProblem(config or NavigationConfig(), x0, sc["goal"] + [0, 0, 0.05])


class _ComparisonTerms:
    """Costs, barriers and dynamics of the comparison problem on the state x = (p, v, w) (9,)
    mm, mm/s, rad/s and controls u = (a_v, a_w) (6,) mm/s^2, rad/s^2, written independently
    of NavigationProblem's batched code (one knot at a time)."""

    def __init__(self, prob: NavigationProblem) -> None:
        cfg, w, dt = prob.config, prob.config.weights, prob.dt
        h = 0.5 * dt * dt
        self.mu = dt * cfg.barrier_mu_limits
        self.dl, self.r0 = cfg.barrier_delta_limits, cfg.barrier_range_limits
        self.Fx = np.eye(9)
        self.Fx[0:3, 3:6] = dt * np.eye(3)
        self.Fu = np.zeros((9, 6))
        self.Fu[0:3, 0:3] = h * np.eye(3)
        self.Fu[3:6, 0:3] = dt * np.eye(3)
        self.Fu[6:9, 3:6] = dt * np.eye(3)
        self.wu = dt * np.array([w.w_accel] * 3 + [w.w_angular_accel] * 3)
        self.w_run = np.repeat([dt * w.w_track, dt * w.w_velocity, dt * w.w_angular_velocity], 3)
        self.w_term = np.repeat([w.w_goal, w.w_terminal_velocity,
                                 w.w_terminal_angular_velocity], 3)
        self.ref = np.concatenate([prob.goal, np.zeros(6)])
        self.lims = ((slice(3, 6), cfg.v_max_mm_s), (slice(6, 9), cfg.w_max_rad_s))
        self.ulims = ((slice(0, 3), cfg.a_max_mm_s2), (slice(3, 6), cfg.alpha_max_rad_s2))
        self.Lxu0 = np.zeros((9, 6))

    def norm_barrier(self, z: np.ndarray, lim: float, diff: bool) -> tuple[float, Any, Any]:
        """mu B(1 - |z|^2 / lim^2) and, with diff, its gradient (3,) and Hessian (3, 3)."""
        b, db, ddb = relaxed_log_barrier_scalar(1.0 - float(z @ z) / lim**2, self.dl, self.r0)
        if not diff:
            return self.mu * b, None, None
        ds = -2.0 * z / lim**2
        mu = self.mu
        return (mu * b, mu * db * ds, mu * (ddb * np.outer(ds, ds) - 2.0 * db / lim**2 * np.eye(3)))

    def state_terms(self, x: np.ndarray, terminal: bool, first: bool, diff: bool):
        """State cost (and gradient (9,), Hessian (9, 9) with diff) of one node."""
        wx = self.w_term if terminal else self.w_run
        e = x - self.ref
        c = 0.5 * float(wx @ (e * e))
        g = wx * e if diff else None
        H = np.diag(wx) if diff else None
        if not first:  # barriers on states 1..T, as NavigationProblem
            for sl, lim in self.lims:
                bc, bg, bH = self.norm_barrier(x[sl], lim, diff)
                c += bc
                if diff:
                    g[sl] += bg
                    H[sl, sl] += bH
        return c, g, H

    def control_terms(self, u: np.ndarray, diff: bool):
        """Control cost (and gradient (6,), Hessian (6, 6) with diff) of one knot."""
        c = 0.5 * float(self.wu @ (u * u))
        g = self.wu * u if diff else None
        H = np.diag(self.wu) if diff else None
        for sl, lim in self.ulims:
            bc, bg, bH = self.norm_barrier(u[sl], lim, diff)
            c += bc
            if diff:
                g[sl] += bg
                H[sl, sl] += bH
        return c, g, H


def _crocoddyl_model_class(crocoddyl: Any, terms: _ComparisonTerms) -> type:
    """A crocoddyl action model class over :class:`_ComparisonTerms` (one knot or the
    terminal node, state (p, v, w))."""

    class Model(crocoddyl.ActionModelAbstract):
        def __init__(self, terminal: bool, first: bool) -> None:
            crocoddyl.ActionModelAbstract.__init__(
                self, crocoddyl.StateVector(9), 0 if terminal else 6
            )
            self.terminal, self.first = terminal, first

        def calc(self, data: Any, x: np.ndarray, u: np.ndarray | None = None) -> None:
            """Next state and cost."""
            c = terms.state_terms(x, self.terminal, self.first, False)[0]
            if self.terminal or u is None:
                data.xnext = x
                data.cost = c
                return
            data.xnext = terms.Fx @ x + terms.Fu @ u
            data.cost = c + terms.control_terms(u, False)[0]

        def calcDiff(  # noqa: N802 (crocoddyl's name)
            self, data: Any, x: np.ndarray, u: np.ndarray | None = None
        ) -> None:
            """Dynamics Jacobians and cost derivatives."""
            _, g, H = terms.state_terms(x, self.terminal, self.first, True)
            data.Lx = g
            data.Lxx = H
            if self.terminal or u is None:
                return
            _, gu, Hu = terms.control_terms(u, True)
            data.Fx = terms.Fx
            data.Fu = terms.Fu
            data.Lu = gu
            data.Luu = Hu
            data.Lxu = terms.Lxu0

    return Model


def build_crocoddyl_problem(prob: NavigationProblem) -> Any:
    """crocoddyl.ShootingProblem equal to ``prob`` (which must have no RCM and no retina).

    The rotation carries no cost and does not feed back into (p, v, w), so the crocoddyl
    state is x = (p, v, w) in R^9 with the same costs, barriers and dynamics, written
    independently of NavigationProblem's batched code.
    """
    import crocoddyl  # optional extra: retnav[compare]

    if prob.p_s is not None or prob.chance is not None:
        raise ValueError("build_crocoddyl_problem needs a problem without RCM and retina")
    Model = _crocoddyl_model_class(crocoddyl, _ComparisonTerms(prob))
    x0 = np.concatenate([prob.x0.p, prob.x0.v, prob.x0.w])
    running = [Model(False, k == 0) for k in range(prob.n_knots)]
    return crocoddyl.ShootingProblem(x0, running, Model(True, False))


def _median_ms(fn, repeats: int) -> float:
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(ts))


def _mpc_config(sc: dict[str, Any], **kw: Any) -> MPCConfig:
    """MPC settings whose hover point is the scenario's (feasible) hover point."""
    return MPCConfig(hover_offset_mm=float(sc["hover"][2] - sc["goal"][2]), **kw)


def _warm_states(cfg: MPCConfig, steps: int, sc: dict[str, Any]):
    """Closed-loop MPC run of `steps` periods on the pure dynamics.

    Returns (controller, [(state, plan controls (T, 6))] before each step, MPC step wall
    times ms, MPC step CPU times ms).
    """
    ctrl = MPCController(cfg)
    ctrl.reset(sc["x0"], sc["goal"], sc["p_s"], sc["chance"])
    world = TipDynamics(cfg.control_period_s)
    x = sc["x0"]
    states, step_ms, step_cpu_ms = [], [], []
    for _ in range(steps):
        t0, c0 = time.perf_counter(), time.process_time()
        cmd = ctrl.step(x, sc["goal"], float(np.linalg.norm(sc["goal"] - x.p)), None, sc["p_s"])
        step_ms.append((time.perf_counter() - t0) * 1e3)
        step_cpu_ms.append((time.process_time() - c0) * 1e3)
        if cmd.done:
            raise RuntimeError(f"benchmark MPC run stopped early: {cmd.reason}")
        states.append((x, ctrl._us.copy()))
        x = world.step(x, cmd.u)
    return ctrl, states, step_ms[1:], step_cpu_ms[1:]  # the first step is the cold solve


def _warm_ms(rollout: str, repeats: int, sc: dict[str, Any]) -> dict[str, float]:
    """Median, 10th and 90th percentiles of one warm MPC solve (shift + solve), and the
    median MPC step (solve + checks + diagnostics), ms wall time; the two medians also in
    CPU time (``cpu_median``, ``step_cpu_median``)."""
    cfg = _mpc_config(sc, rollout=rollout)
    ctrl, states, step_ms, step_cpu_ms = _warm_states(cfg, max(repeats // 4, 3), sc)
    prob = ctrl.problem
    period = cfg.control_period_s
    world = TipDynamics(period)
    ts, cpu, gaps, rcm = [], [], [], []
    for i in range(repeats):
        x, us = states[1 + i % (len(states) - 1)]
        prob.set_initial_state(world.step(x, us[0]))
        t0, c0 = time.perf_counter(), time.process_time()
        warm = shift_controls(us, period / prob.dt)
        res = ctrl.solver.solve(prob, warm, max_iter=cfg.max_iter_warm)
        ts.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.process_time() - c0) * 1e3)
        if i < len(states) - 1:  # how far the warm plan is from the converged one
            full = ctrl.solver.solve(prob, warm, max_iter=cfg.max_iter_cold)
            gaps.append((res.evaluation.cost - full.evaluation.cost) / abs(full.evaluation.cost))
            rcm.append(res.evaluation.eq_max)
    return {
        "median": float(np.median(ts)),
        "p10": float(np.percentile(ts, 10)),
        "p90": float(np.percentile(ts, 90)),
        "step_median": float(np.median(step_ms)),
        "cpu_median": float(np.median(cpu)),
        "step_cpu_median": float(np.median(step_cpu_ms)),
        "cost_gap_median": float(np.median(gaps)),
        "rcm_max_um": float(np.max(rcm) * 1e3),
    }


def run(small: bool = False) -> list[dict]:
    """Run the control benchmark; one result row (see the module docstring)."""
    repeats = 5 if small else 400
    cold_repeats = 2 if small else 40
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    sc = benchmark_scenario()
    # the cold solve as the MPC's first step runs it (its rollout, tolerance, iterations)
    mcfg = _mpc_config(sc)
    prob = NavigationProblem(mcfg, sc["x0"], sc["hover"], sc["p_s"], sc["chance"])
    solver = DDPSolver(mcfg.solver_options())
    res = solver.solve(prob)
    diag = prob.diagnostics(res.xs, res.us)
    cl_prob = NavigationProblem(NavigationConfig(), sc["x0"], sc["hover"], sc["p_s"], sc["chance"])
    cl_res = solver.solve(cl_prob)
    warm = _warm_ms("model", repeats, sc)
    warm_cl = _warm_ms("closed_loop", repeats, sc)
    row: dict[str, Any] = {
        "benchmark": "control",
        "load_avg_1min": load,
        "cpu_count": os.cpu_count(),
        "n_knots": mcfg.n_knots,
        "horizon_s": mcfg.horizon_s,
        "chance_model": type(sc["chance"]).__name__,
        "warm_solve_ms_median": warm["median"],
        "warm_solve_ms_p10": warm["p10"],
        "warm_solve_ms_p90": warm["p90"],
        "warm_solve_closed_loop_ms_median": warm_cl["median"],
        "mpc_step_ms_median": warm["step_median"],
        "warm_solve_cpu_ms_median": warm["cpu_median"],
        "mpc_step_cpu_ms_median": warm["step_cpu_median"],
        "warm_cost_gap_rel_median": warm["cost_gap_median"],
        "warm_rcm_residual_um_max": warm["rcm_max_um"],
        "warm_iterations": mcfg.max_iter_warm,
        "cold_solve_ms_median": _median_ms(lambda: solver.solve(prob), cold_repeats),
        "cold_iterations": res.iterations,
        "cold_status": res.status,
        "cold_solve_closed_loop_ms_median": _median_ms(lambda: solver.solve(cl_prob), cold_repeats),
        "cold_closed_loop_iterations": cl_res.iterations,
        "cold_closed_loop_status": cl_res.status,
        "rcm_residual_um_max": float(np.max(diag["rcm_error_mm"]) * 1e3),
        "chance_max": float(np.max(diag["chance_value"])),
        "u_over_limit_max": float(np.max(diag["u_over_limit"])),
        "speed_max_mm_s": float(np.max(diag["speed_mm_s"])),
    }
    uprob = unconstrained_problem()
    usolver = DDPSolver(DDPOptions(tol_cost=1e-12))
    ures = usolver.solve(uprob)
    row["unconstrained_ms_median"] = _median_ms(lambda: usolver.solve(uprob), cold_repeats)
    row["unconstrained_iterations"] = ures.iterations
    try:
        import crocoddyl
    except ImportError:
        return [row]
    cprob = build_crocoddyl_problem(uprob)
    csolver = crocoddyl.SolverFDDP(cprob)
    csolver.th_stop = 1e-12

    def croc() -> None:
        """One cold crocoddyl solve."""
        csolver.solve([], [], 100)

    croc()
    row["crocoddyl_ms_median"] = _median_ms(croc, cold_repeats)
    row["crocoddyl_iterations"] = int(csolver.iter)
    row["crocoddyl_cost_rel_diff"] = float(
        abs(csolver.cost - ures.evaluation.cost) / abs(csolver.cost)
    )
    row["ratio_vs_crocoddyl"] = row["unconstrained_ms_median"] / row["crocoddyl_ms_median"]
    return [row]
