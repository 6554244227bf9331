"""Model-predictive navigation (paper, "Chance Constraint Incorporated DDP and MPC").

Every control period (1/15 s, one camera frame) the controller receives the tip state, the
newest goal prediction and the incision-point estimate; checks the stop conditions; re-solves
the navigation problem over the 5 s horizon, warm-started from the previous solution shifted
by one control period; and returns the plan's first control, which the world holds for the
period (zero-order hold, the same ``TipDynamics``).

Stop conditions (paper, intact-eye experiments; both configurable):
    * predicted distance < ``stop_distance_mm`` (0.1 mm), or
    * predicted distance < ``loose_stop_distance_mm`` (0.3 mm) and the XY tip error
      < ``loose_stop_xy_px`` (2.3 px), when ``use_loose_stop`` and the error is supplied.
Safe stop: a non-finite input, a solve that raises, fails or returns non-finite numbers, or a
plan that violates a constraint beyond tolerance gives the zero-velocity command (the
acceleration that brings v and w to zero over one period, limited radially to the
acceleration limits as the robot limits it) with the reason in the command and a warning in
the log; the ``max_duration_s`` time-out stops the same way. Once done, the controller keeps
returning the zero-velocity command for whatever state it is given (apply it until at rest).

Goal shaping (options of :class:`MPCConfig`, off by default):
    * the funnel: the goal handed to the plan is raised by ``funnel_slope`` times the
      predicted XY distance beyond ``funnel_tolerance_mm``, at most ``funnel_height_mm``, so
      the tip aligns over the goal before it descends into the stop zone;
    * the running pull ``weights.w_track``: a running cost toward the goal, so a receding
      horizon arrives early instead of always planning to arrive at its end.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from retnav.control.constraints import ChanceConstraintLike, lift_to_feasible
from retnav.control.ddp import DDPOptions, DDPResult, DDPSolver, shift_controls
from retnav.control.problem import NavigationConfig, NavigationProblem, project_control
from retnav.dynamics import TipState
from retnav.errors import ConfigError, ControlError
from retnav.validate import boolean, integer, nonneg, number, positive

__all__ = ["MPCConfig", "MPCCommand", "MPCController", "zero_velocity_command"]

log = logging.getLogger(__name__)


@dataclass
class MPCConfig(NavigationConfig):
    """MPC settings; the problem settings (horizon, knots, limits, weights) are inherited.

    Attributes:
        rollout: forward pass of each solve (see NavigationConfig); "model" by default here,
            the cheaper Gauss-Newton update, since an MPC step moves little per iteration.
        control_period_s: time the world holds each command, s (1/15: one camera frame).
        stop_distance_mm: stop when the predicted distance is below this, mm.
        use_loose_stop: also stop on (distance < loose_stop_distance_mm and XY error <
            loose_stop_xy_px) when the caller supplies the XY error.
        loose_stop_distance_mm: mm.
        loose_stop_xy_px: pixels.
        max_duration_s: give up (safe stop, "timeout") after this much time, s.
        hover_offset_mm: the plan targets predicted_goal + hover_offset_mm * hover_direction,
            just above the goal so that the tip stops without touching the retina, mm.
        hover_direction: (3,) unit vector, robot frame ("up", +z, away from the retina).
        use_chance_constraint: False drops the retina constraint (the paper's baseline).
        max_iter_cold: DDP iterations of the first solve.
        max_iter_warm: DDP iterations of each warm-started solve.
        tol_eq_mm: solver tolerance on the RCM residual, mm.
        max_rcm_violation_mm: a plan whose RCM residual exceeds this triggers a safe stop, mm.
        max_plan_failures: consecutive failed plans (solve failed or raised, a violated
            constraint, a non-finite command) before the navigation ends in a safe stop; each
            failed plan before that holds the tip still for the period (zero velocity) and
            the next period re-plans from a cold start. 1 = stop at the first failure.
        max_ineq_violation: a plan whose worst inequality slack is below minus this triggers a
            safe stop (mm for the retina, fraction of the limit for velocities/accelerations).
        funnel_slope: the funnel over the goal (see :meth:`MPCController.shaped_goal`): the
            goal handed to the plan is raised along ``hover_direction`` by this times the
            predicted XY distance beyond ``funnel_tolerance_mm`` (mm per mm), so the tip aligns
            over the goal before it may enter the stop zone, instead of stopping on the
            diagonal as soon as a stop condition holds. 0 (default) = the plain goal.
        funnel_height_mm: the funnel's rim: the most the goal is raised, mm.
        funnel_tolerance_mm: XY distance inside which the funnel is flat, so the tip descends
            once aligned to within it, mm.
        follow_eye_on_failure: during a failed plan, move the tip with the incision point's
            velocity (estimated from successive ``p_s``) plus a horizontal translation that
            closes the port's offset from the shaft (:func:`recentring_translation`), instead
            of holding it still, so a moving or jumping eye does not drag the fixed shaft
            through the sclera; the zero-velocity hold otherwise.
        lift_to_feasible: when the retina constraint forbids the hover point (a fit that puts
            the retina higher than the goal prediction does), aim at the lowest point above
            it that the constraint allows (:func:`retnav.control.constraints.lift_to_feasible`)
            instead: a plan to a forbidden goal fails its line search period after period and
            ends in a safe stop, while the lifted one settles on the constraint's boundary and
            lets the stop rule (or the time-out) end the trial.
        ddp: solver options (the iteration limit and RCM tolerance come from the fields above).

    In ``retnav-navigate`` this is the ``controller`` config group; the control period and
    the robot limits come from ``robot.*`` and the stop rule from ``protocol.*`` (see
    :meth:`retnav.nav.config.NavigateApp.controller_config`).
    """

    rollout: str = "model"
    control_period_s: float = 1.0 / 15.0
    stop_distance_mm: float = 0.1
    use_loose_stop: bool = True
    loose_stop_distance_mm: float = 0.3
    loose_stop_xy_px: float = 2.3
    max_duration_s: float = 60.0
    hover_offset_mm: float = 0.05
    hover_direction: tuple[float, float, float] = (0.0, 0.0, 1.0)
    use_chance_constraint: bool = True
    max_iter_cold: int = 50
    max_iter_warm: int = 1
    tol_eq_mm: float = 1e-6
    max_rcm_violation_mm: float = 0.005
    max_ineq_violation: float = 1e-3
    max_plan_failures: int = 1
    funnel_slope: float = 0.0
    funnel_height_mm: float = 0.6
    funnel_tolerance_mm: float = 0.0
    follow_eye_on_failure: bool = True
    lift_to_feasible: bool = True
    ddp: DDPOptions = field(default_factory=DDPOptions)

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in (
            "control_period_s",
            "stop_distance_mm",
            "loose_stop_distance_mm",
            "loose_stop_xy_px",
            "max_duration_s",
            "tol_eq_mm",
            "max_rcm_violation_mm",
            "max_ineq_violation",
        ):
            positive(name, getattr(self, name))
        for name in ("hover_offset_mm", "funnel_slope", "funnel_height_mm", "funnel_tolerance_mm"):
            nonneg(name, getattr(self, name))
        number("control_period_s", self.control_period_s, 0.0, self.horizon_s, lo_open=True,
               unit=f" s (at most the horizon, {self.horizon_s} s)")
        d = np.asarray(self.hover_direction, dtype=float)
        if d.shape != (3,) or not np.isfinite(d).all() or abs(np.linalg.norm(d) - 1) > 1e-6:
            raise ConfigError("hover_direction", self.hover_direction, "a (3,) unit vector")
        for name in ("max_iter_cold", "max_iter_warm", "max_plan_failures"):
            integer(name, getattr(self, name), lo=1)
        for name in ("use_loose_stop", "use_chance_constraint", "follow_eye_on_failure",
                     "lift_to_feasible"):
            boolean(name, getattr(self, name))
        if isinstance(self.ddp, dict):
            self.ddp = DDPOptions(**self.ddp)
        if not isinstance(self.ddp, DDPOptions):
            raise ConfigError("ddp", self.ddp, "a DDPOptions")

    def stop_command(self, state: TipState | None) -> np.ndarray:
        """(6,) safe-stop accelerations for ``state`` within this config's limits."""
        return zero_velocity_command(
            state, self.control_period_s, self.a_max_mm_s2, self.alpha_max_rad_s2
        )

    def solver_options(self) -> DDPOptions:
        """DDP options (``ddp``) with this config's iteration limit and RCM tolerance."""
        return replace(self.ddp, max_iter=self.max_iter_cold, tol_eq=self.tol_eq_mm)


@dataclass
class MPCCommand:
    """One control command and what produced it.

    Attributes:
        u: (6,) accelerations [mm/s^2 x3, rad/s^2 x3], robot frame, to hold for one period.
        done: navigation finished (reached, timed out or safely stopped): keep still.
        reason: why (e.g. "tracking", "reached: predicted distance 0.081 mm < 0.1 mm",
            "safe_stop: solve failed (line_search_failed)").
        status: "running", "reached", "timeout" or "safe_stop".
        plan: (T+1, 3) planned tip positions, mm (empty (0, 3) when no solve ran).
        solve_ms: wall time of the solve, ms (0 when none ran).
        iterations: accepted DDP steps of the solve.
        rcm_residual_mm: largest RCM residual of the plan (NaN without a solve or RCM).
        chance_max: largest retina-constraint value of the plan (NaN without one).
    """

    u: np.ndarray
    done: bool
    reason: str
    status: str = "running"
    plan: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    solve_ms: float = 0.0
    iterations: int = 0
    rcm_residual_mm: float = float("nan")
    chance_max: float = float("nan")

    @property
    def safe_stop(self) -> bool:
        """True for a safety stop (not for reaching the goal)."""
        return self.status == "safe_stop"


#: How fast (1/s) a failed plan's fallback closes the port's offset from the shaft.
RECENTRE_GAIN_PER_S = 4.0


def recentring_translation(p: np.ndarray, axis: np.ndarray, p_s: np.ndarray) -> np.ndarray:
    """The horizontal translation t (3,) mm (t_z = 0) that puts the shaft line (tip p (3,) mm,
    unit axis (3,), robot frame) back through the port p_s (3,) mm without turning it.

    With d = p_s - p, the shaft passes through the port when d - t is parallel to the axis:
    t = d - (d_z / a_z) a. After a horizontal jump j of an eye whose port was on the shaft,
    t = j exactly: the tool follows the eye rigidly. Zero for a horizontal shaft (a_z = 0).
    """
    d = np.asarray(p_s, float) - np.asarray(p, float)
    a = np.asarray(axis, float)
    if abs(a[2]) < 1e-6:
        return np.zeros(3)
    t = d - (d[2] / a[2]) * a
    t[2] = 0.0
    return t


def zero_velocity_command(
    state: TipState | None,
    period_s: float,
    a_max_mm_s2: float = math.inf,
    alpha_max_rad_s2: float = math.inf,
) -> np.ndarray:
    """(6,) accelerations [mm/s^2, rad/s^2], robot frame, toward zero velocity (safe stop).

    u = -(v, w) / period_s, which stops the tip within one period, radially limited to
    |a_v| <= a_max_mm_s2 and |a_w| <= alpha_max_rad_s2 exactly as the robot limits it (the
    stop then takes ceil(|v| / (a_max period)) periods; keep applying the command). Zeros
    when the state is unknown or not finite.
    """
    if state is None or not state.is_finite():
        return np.zeros(6)
    u = np.concatenate([-state.v, -state.w]) / period_s
    return project_control(u, a_max_mm_s2, alpha_max_rad_s2)


class MPCController:
    """The paper's DDP-based MPC loop.

    Args:
        config: MPC settings (default :class:`MPCConfig`).
    """

    def __init__(self, config: MPCConfig | None = None) -> None:
        self.config = config if config is not None else MPCConfig()
        self.solver = DDPSolver(self.config.solver_options())
        self.problem: NavigationProblem | None = None
        self._us: np.ndarray | None = None
        self._elapsed = 0.0
        self._done: MPCCommand | None = None
        self._failures = 0
        self.last_result: DDPResult | None = None
        self._ps_prev: np.ndarray | None = None
        self.eye_velocity = np.zeros(3)  # mm/s, robot frame, from successive p_s

    # ------------------------------------------------------------------ setup
    def hover_point(self, goal_p: np.ndarray) -> np.ndarray:
        """(3,) mm: the point the plan targets for a predicted goal (3,) mm."""
        c = self.config
        return np.asarray(goal_p, dtype=float) + c.hover_offset_mm * np.asarray(
            c.hover_direction, dtype=float
        )

    def plan_target(self, goal_p: np.ndarray,
                    chance: ChanceConstraintLike | None = None) -> np.ndarray:
        """(3,) mm, robot frame: the hover point of ``goal_p`` (3,) mm, lifted to the lowest
        point the retina constraint allows when it forbids the hover point and
        ``config.lift_to_feasible`` is set. ``chance``: the constraint (default: the current
        problem's)."""
        target = self.hover_point(goal_p)
        if chance is None and self.problem is not None:
            chance = self.problem.chance
        if chance is None or not self.config.lift_to_feasible:
            return target
        lifted, h = lift_to_feasible(chance, target)
        if h > 0.0:
            log.debug("MPC: the hover point lifted by %.3f mm to where the retina constraint "
                      "allows it", h)
        return lifted

    def reset(
        self,
        state: TipState,
        goal_p: np.ndarray,
        p_s: np.ndarray | None = None,
        chance: ChanceConstraintLike | None = None,
    ) -> None:
        """Start a navigation to the predicted goal.

        Args:
            state: current tip state estimate (robot frame: p mm, R, v mm/s, w rad/s).
            goal_p: (3,) predicted goal, mm, robot frame (the plan targets its hover point,
                see :meth:`hover_point`).
            p_s: (3,) incision-point estimate, mm, robot frame, or None (open-sky eye: no
                RCM; later ``step(p_s=...)`` values are then ignored).
            chance: retina constraint (value <= 0 safe, e.g.
                ``retnav.geometry.ChanceConstraint``), or None.

        Raises:
            ControlError: non-finite state, goal or incision point.
        """
        use = chance if self.config.use_chance_constraint else None
        self.problem = NavigationProblem(self.config, state, self.hover_point(goal_p), p_s, use)
        self._us = None
        self._elapsed = 0.0
        self._done = None
        self._failures = 0
        self.last_result = None
        self._ps_prev = None if p_s is None else np.asarray(p_s, float).copy()
        self.eye_velocity = np.zeros(3)

    def set_chance(self, chance: ChanceConstraintLike | None) -> None:
        """Replace the retina constraint mid-run (e.g. after a geometry refit)."""
        if self.problem is None:
            raise ControlError("MPCController.set_chance called before reset()")
        self.problem.set_chance(chance if self.config.use_chance_constraint else None)

    @property
    def elapsed_s(self) -> float:
        """Navigation time so far (control periods stepped), s."""
        return self._elapsed

    # ------------------------------------------------------------------- loop
    def _finish(self, state: TipState | None, status: str, reason: str) -> MPCCommand:
        if status == "safe_stop":
            log.warning("MPC safe stop after %.2f s: %s", self._elapsed, reason)
        else:  # per-trial chatter: the runner reports the outcomes
            log.debug("MPC %s after %.2f s: %s", status, self._elapsed, reason)
        cmd = MPCCommand(u=self.config.stop_command(state), done=True, reason=reason, status=status)
        self._done = cmd
        return cmd

    def _plan_failed(self, state: TipState, reason: str) -> MPCCommand:
        """A failed plan: hold still and re-plan cold next period, or stop for good."""
        self._failures += 1
        if self._failures >= self.config.max_plan_failures:
            return self._finish(state, "safe_stop", reason)
        log.warning("MPC plan failed after %.2f s (%d of %d): %s; %s", self._elapsed,
                    self._failures, self.config.max_plan_failures, reason,
                    "following the eye" if self.config.follow_eye_on_failure else "holding still")
        self._us = None
        return MPCCommand(u=self._hold_command(state), done=False,
                          reason=reason.replace("safe_stop", "hold", 1), status="holding")

    def _hold_command(self, state: TipState) -> np.ndarray:
        """(6,) the command of a failed plan: toward the eye's velocity (translation only)
        or toward rest, within the limits."""
        c = self.config
        if not c.follow_eye_on_failure or state is None or not state.is_finite():
            return c.stop_command(state)
        v = self.eye_velocity.copy()
        p_s = self.problem.p_s if self.problem is not None else None
        if p_s is not None:  # and close what the eye moved the port off the shaft
            v = v + RECENTRE_GAIN_PER_S * recentring_translation(state.p, state.R[:, 2], p_s)
        n = float(np.linalg.norm(v))
        if n > c.v_max_mm_s:
            v *= c.v_max_mm_s / n
        u = np.concatenate([v - state.v, -state.w]) / c.control_period_s
        return project_control(u, c.a_max_mm_s2, c.alpha_max_rad_s2)

    def _track_eye(self, p_s: np.ndarray | None) -> None:
        """Update :attr:`eye_velocity` from a new incision estimate p_s (3,) mm."""
        if p_s is None or self._ps_prev is None:
            return
        p = np.asarray(p_s, float)
        if not np.all(np.isfinite(p)):
            return
        v = (p - self._ps_prev) / self.config.control_period_s
        self.eye_velocity = 0.5 * self.eye_velocity + 0.5 * v
        self._ps_prev = p.copy()

    def shaped_goal(self, state: TipState, goal_p: np.ndarray) -> np.ndarray:
        """(3,) mm, robot frame: the goal the plan aims at, after the funnel.

        The predicted goal ``goal_p`` (3,) mm is raised along ``hover_direction`` by
        ``min(funnel_height_mm, funnel_slope * max(0, |d_xy| - funnel_tolerance_mm))``, with
        d_xy the XY part of ``goal_p - state.p`` (mm): a funnel over the goal, so the tip
        enters the stop zone only once aligned. ``funnel_slope = 0`` returns ``goal_p``.
        """
        c = self.config
        goal = np.asarray(goal_p, dtype=float)
        if c.funnel_slope <= 0.0:
            return goal
        d = goal - state.p
        xy = float(np.hypot(d[0], d[1]))
        raise_mm = min(c.funnel_height_mm, c.funnel_slope * max(0.0, xy - c.funnel_tolerance_mm))
        if raise_mm <= 0.0:
            return goal
        return goal + raise_mm * np.asarray(c.hover_direction, dtype=float)

    def _invalid_input(
        self, state: TipState, goal: np.ndarray, dist: float, p_s: np.ndarray | None
    ) -> MPCCommand | None:
        """A safe stop for a non-finite input, else None (never guess from bad numbers)."""
        if not state.is_finite():
            return self._finish(None, "safe_stop", "safe_stop: state estimate is not finite")
        if goal.shape != (3,) or not np.isfinite(goal).all():
            return self._finish(
                state, "safe_stop", f"safe_stop: predicted goal is not a finite (3,) vector: {goal}"
            )
        if not math.isfinite(dist):
            return self._finish(
                state, "safe_stop", f"safe_stop: predicted distance is not finite: {dist}"
            )
        if p_s is not None and not np.isfinite(np.asarray(p_s, dtype=float)).all():
            return self._finish(
                state, "safe_stop", f"safe_stop: incision point is not finite: {p_s}"
            )
        return None

    def _stop_condition(
        self, state: TipState, dist: float, xy_error_px: float | None
    ) -> MPCCommand | None:
        """The paper's stop rules and the time-out on the newest prediction, else None.

        ``dist``: predicted distance, mm; ``xy_error_px``: XY tip error in the image, px.
        """
        cfg = self.config
        if dist < cfg.stop_distance_mm:
            return self._finish(
                state, "reached", f"reached: predicted distance {dist:.4f} mm < "
                f"{cfg.stop_distance_mm} mm"
            )
        if (
            cfg.use_loose_stop
            and xy_error_px is not None
            and math.isfinite(xy_error_px)
            and dist < cfg.loose_stop_distance_mm
            and xy_error_px < cfg.loose_stop_xy_px
        ):
            return self._finish(
                state,
                "reached",
                f"reached: predicted distance {dist:.4f} mm < "
                f"{cfg.loose_stop_distance_mm} mm and XY error "
                f"{xy_error_px:.2f} px < {cfg.loose_stop_xy_px} px",
            )
        if self._elapsed >= cfg.max_duration_s - 1e-9:
            return self._finish(
                state, "timeout", f"timeout: {self._elapsed:.2f} s >= {cfg.max_duration_s} s"
            )
        return None

    def _solve(
        self, state: TipState, goal: np.ndarray, p_s: np.ndarray | None
    ) -> tuple[DDPResult, float]:
        """Re-plan from ``state`` to the hover point of ``goal`` (3,) mm: warm-started from
        the last plan shifted by one period, or cold. Returns (result, solve wall time ms)."""
        cfg, prob = self.config, self.problem
        prob.set_initial_state(state)
        prob.set_goal(self.plan_target(goal))
        if p_s is not None and prob.p_s is not None:
            prob.set_rcm_point(p_s)
        t0 = time.perf_counter()
        if self._us is None:
            res = self.solver.solve(prob, None, max_iter=cfg.max_iter_cold)
        else:
            warm = shift_controls(self._us, cfg.control_period_s / prob.dt)
            res = self.solver.solve(prob, warm, max_iter=cfg.max_iter_warm)
        return res, (time.perf_counter() - t0) * 1e3

    def _plan_fault(self, res: DDPResult) -> str | None:
        """Why the plan ``res`` must not be executed (a reason string), or None."""
        cfg = self.config
        if not res.ok:
            return f"safe_stop: solve failed ({res.status})"
        ev = res.evaluation
        if ev.eq_max > cfg.max_rcm_violation_mm:
            return (f"safe_stop: plan violates the RCM by {ev.eq_max * 1e3:.2f} um "
                    f"> {cfg.max_rcm_violation_mm * 1e3:.2f} um")
        if ev.ineq_max > cfg.max_ineq_violation:
            return (f"safe_stop: plan violates an inequality by {ev.ineq_max:.3g} "
                    f"> {cfg.max_ineq_violation}")
        if not np.isfinite(res.us[0]).all():
            return "safe_stop: command is not finite"
        return None

    def _tracking_command(self, res: DDPResult, solve_ms: float) -> MPCCommand:
        """The running command from an accepted plan: its first control, within the limits."""
        prob = self.problem
        # radial projection onto the limits (the barrier keeps the plan inside; this guards)
        u = project_control(res.us[0], *prob.accel_limits)
        self._us = res.us
        self._failures = 0
        diag = prob.diagnostics(res.xs, res.us)
        return MPCCommand(
            u=u,
            done=False,
            reason="tracking",
            status="running",
            plan=res.xs.P.copy(),
            solve_ms=solve_ms,
            iterations=res.iterations,
            rcm_residual_mm=float(np.nanmax(diag["rcm_error_mm"]))
            if prob.p_s is not None
            else float("nan"),
            chance_max=float(np.max(diag["chance_value"][1:]))
            if prob.chance is not None
            else float("nan"),
        )

    def step(
        self,
        state_estimate: TipState,
        predicted_goal_p: np.ndarray,
        predicted_distance_mm: float,
        xy_error_px: float | None = None,
        p_s: np.ndarray | None = None,
    ) -> MPCCommand:
        """One MPC iteration: check the inputs and the stop rules, re-plan, command.

        Args:
            state_estimate: tip state now (robot frame: p mm, R, v mm/s, w rad/s).
            predicted_goal_p: (3,) newest goal prediction (tip + network vector d), mm,
                robot frame; the plan aims at its :meth:`shaped_goal` (the funnel).
            predicted_distance_mm: |d|, the network's predicted distance, mm (the stop
                conditions use it).
            xy_error_px: XY tip-to-goal error in the image, px, or None when unknown (the
                loose stop condition needs it).
            p_s: (3,) newest incision-point estimate, mm, robot frame (None keeps the
                previous one).

        Returns:
            The command: ``u`` (6,) accelerations [a_v mm/s^2, a_w rad/s^2], robot frame, to
            hold for ``config.control_period_s`` (``World.step(u)``), within the limits.

        Raises:
            ControlError: called before :meth:`reset`.
        """
        if self.problem is None:
            raise ControlError("MPCController.step called before reset()")
        cfg = self.config
        if self._done is not None:
            prev = self._done
            return MPCCommand(u=cfg.stop_command(state_estimate), done=True,
                              reason=prev.reason, status=prev.status)
        self._track_eye(p_s)
        goal = np.asarray(predicted_goal_p, dtype=float).reshape(-1)
        dist = float(predicted_distance_mm)
        stop = self._invalid_input(state_estimate, goal, dist, p_s) or self._stop_condition(
            state_estimate, dist, xy_error_px
        )
        if stop is not None:
            return stop
        try:
            res, solve_ms = self._solve(state_estimate, self.shaped_goal(state_estimate, goal), p_s)
        except Exception as exc:  # any failure of the plan is a reason to stop, not to crash
            self._elapsed += cfg.control_period_s
            return self._plan_failed(
                state_estimate, f"safe_stop: solve raised {type(exc).__name__}: {exc}"
            )
        self.last_result = res
        self._elapsed += cfg.control_period_s
        fault = self._plan_fault(res)
        if fault is not None:
            return self._plan_failed(state_estimate, fault)
        return self._tracking_command(res, solve_ms)
