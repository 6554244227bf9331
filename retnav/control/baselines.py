"""The paper's comparison controllers.

* :class:`NoChanceMPC` - the MPC loop without the retina chance constraint ("without chance
  constraint" rows of Table I).
* :class:`OpenSkyController` - the open-sky scheme: a straight-line approach until the tip is
  ``switch_distance_mm`` (2 mm) from the predicted goal, then ONE DDP trajectory, planned with
  the goal predicted at that moment and followed to its end with the DDP feedback gains but
  without re-prediction. Where the chance constraint forbids the hover point itself (the
  depth is too uncertain to be 99 % sure of it), the plan ends at the nearest point above it
  that the constraint allows (:func:`retnav.control.constraints.lift_to_feasible`), instead
  of failing.

  Beyond the paper, ``replan_distance_mm`` gives the scheme a second look: the first period
  in which the predicted distance has fallen to it, and again whenever a re-fitted retina
  constraint arrives (:meth:`OpenSkyController.set_chance`), the plan is made anew from
  where the tip is, to the goal predicted then. ``replan_then_mm`` adds further looks,
  nearer, and a plan that ends before the next look's distance looks from where it ends.
  The network's depth is biased where the one plan is made (2 mm) and nearly right 1 mm
  away (docs/perception.md).

Both expose the :class:`retnav.control.mpc.MPCController` interface (``reset``, ``step``) and
return :class:`retnav.control.mpc.MPCCommand`.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, replace
from dataclasses import fields as dataclass_fields

import numpy as np

from retnav.control.constraints import ChanceConstraintLike
from retnav.control.mpc import MPCCommand, MPCConfig, MPCController
from retnav.control.problem import NavigationProblem, project_control
from retnav.dynamics import TipDynamics, TipState, so3_log
from retnav.errors import ConfigError, ControlError
from retnav.validate import decreasing, positive

__all__ = [
    "CONTROLLER_KINDS",
    "LOOK_TOLERANCE_MM",
    "NoChanceMPC",
    "OpenSkyConfig",
    "OpenSkyController",
    "make_controller",
]

log = logging.getLogger(__name__)

#: A look (a re-fit and re-plan nearer the goal) is due once the predicted distance is within
#: this of its distance, mm: the controller and the loop test it alike, so that neither looks
#: a period before the other.
LOOK_TOLERANCE_MM = 1e-3


class NoChanceMPC(MPCController):
    """MPC navigation with the retina constraint switched off (the paper's baseline)."""

    def __init__(self, config: MPCConfig | None = None) -> None:
        super().__init__(
            replace(config if config is not None else MPCConfig(), use_chance_constraint=False)
        )


@dataclass
class OpenSkyConfig(MPCConfig):
    """Open-sky scheme settings (MPC settings are reused for the one DDP plan).

    Attributes:
        switch_distance_mm: the straight-line phase ends this far from the predicted goal, mm.
        approach_speed_mm_s: straight-line cruise speed, mm/s (at most v_max_mm_s).
        approach_gain_per_s: velocity-servo bandwidth of the straight-line phase, 1/s.
        replan_distance_mm: beyond the paper: plan again, from the tip, to the goal
            predicted when the predicted distance first falls to this (mm), and on each new
            retina constraint; ``None`` is the paper's one plan. Below switch_distance_mm.
        replan_then_mm: further looks after it, each when the predicted distance first
            falls to it (mm, decreasing, each under the one before; empty: one look).
    """

    switch_distance_mm: float = 2.0
    approach_speed_mm_s: float = 1.0
    approach_gain_per_s: float = 5.0
    replan_distance_mm: float | None = None
    replan_then_mm: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("switch_distance_mm", "approach_speed_mm_s", "approach_gain_per_s"):
            positive(name, getattr(self, name))
        if self.approach_speed_mm_s > self.v_max_mm_s:
            raise ConfigError(
                "approach_speed_mm_s",
                self.approach_speed_mm_s,
                f"at most v_max_mm_s ({self.v_max_mm_s})",
            )
        r = self.replan_distance_mm
        if r is not None and not (0.0 < r < self.switch_distance_mm):
            raise ConfigError(
                "replan_distance_mm", r,
                f"a distance in (0, switch_distance_mm = {self.switch_distance_mm}) mm, or "
                "None for the paper's one plan",
            )
        then = self.replan_then_mm
        if r is None:
            if not (isinstance(then, list | tuple) and len(then) == 0):
                raise ConfigError("replan_then_mm", list(then) if isinstance(then, tuple)
                                  else then, "() while replan_distance_mm is None (the looks "
                                  "follow it)")
            self.replan_then_mm = ()
        else:
            self.replan_then_mm = tuple(decreasing("replan_then_mm", then, r,
                                                   "replan_distance_mm"))

    @property
    def replan_distances_mm(self) -> tuple[float, ...]:
        """Every look, farthest first (mm; empty: the paper's one plan)."""
        r = self.replan_distance_mm
        return () if r is None else (float(r), *self.replan_then_mm)


class OpenSkyController:
    """Straight line to 2 mm from the goal, then one DDP trajectory without re-prediction.

    Args:
        config: settings (default :class:`OpenSkyConfig`).
    """

    def __init__(self, config: OpenSkyConfig | None = None) -> None:
        self.config = config if config is not None else OpenSkyConfig()
        self._mpc = MPCController(self.config)  # owns the solver settings and hover point
        self.phase = "idle"
        self._t_plan = 0.0
        self._elapsed = 0.0
        self._done: MPCCommand | None = None
        self._p_s: np.ndarray | None = None
        self._chance: ChanceConstraintLike | None = None
        self._plan = None
        self._failures = 0
        self._replan = False          # a new constraint came: plan again at the next step
        self._looks: list[float] = []  # the looks still to come, mm, farthest first
        #: plans made after the first one (the second look and the re-fits), this trial
        self.replans = 0

    @property
    def elapsed_s(self) -> float:
        """Navigation time so far, s."""
        return self._elapsed

    def reset(
        self,
        state: TipState,
        goal_p: np.ndarray,
        p_s: np.ndarray | None = None,
        chance: ChanceConstraintLike | None = None,
    ) -> None:
        """Start a navigation (arguments as :meth:`MPCController.reset`)."""
        if not state.is_finite():
            raise ControlError("OpenSkyController.reset: state is not finite")
        g = np.asarray(goal_p, dtype=float)
        if g.shape != (3,) or not np.isfinite(g).all():
            raise ControlError(f"OpenSkyController.reset: goal is not a finite (3,): {g}")
        self._p_s = None if p_s is None else np.asarray(p_s, dtype=float)
        self._chance = chance if self.config.use_chance_constraint else None
        self.phase = "approach"
        self._elapsed = 0.0
        self._done = None
        self._plan = None
        self._replan = False
        self._looks = list(self.config.replan_distances_mm)
        self.replans = 0
        self._failures = 0

    def set_chance(self, chance: ChanceConstraintLike | None) -> None:
        """Replace the retina constraint (a re-fit nearer the goal). It shapes the plan, so
        it takes effect at the next plan: the one plan if it is not made yet; after it, only
        with ``replan_distance_mm`` set, when the next step plans again under it."""
        if self.phase == "idle":
            raise ControlError("OpenSkyController.set_chance called before reset()")
        self._chance = chance if self.config.use_chance_constraint else None
        if self.phase == "follow" and self.config.replan_distance_mm is not None:
            self._replan = True

    def _finish(self, state: TipState | None, status: str, reason: str) -> MPCCommand:
        (log.warning if status == "safe_stop" else log.debug)("open-sky %s: %s", status, reason)
        self._done = MPCCommand(
            u=self.config.stop_command(state), done=True, reason=reason, status=status
        )
        return self._done

    def _approach(self, x: TipState, goal: np.ndarray) -> np.ndarray:
        """Velocity servo along the straight line to the switch point; keeps the RCM."""
        cfg = self.config
        Tc = cfg.control_period_s
        to_goal = goal - x.p
        dist = float(np.linalg.norm(to_goal))
        remaining = max(dist - cfg.switch_distance_mm, 0.0)
        # cruise, then brake so as to arrive at the switch point at rest
        speed = min(cfg.approach_speed_mm_s, math.sqrt(2.0 * 0.5 * cfg.a_max_mm_s2 * remaining))
        v_des = speed * to_goal / max(dist, 1e-12)
        a_v = cfg.approach_gain_per_s * (v_des - x.v)
        if self._p_s is None:
            w_des = np.zeros(3)
        else:
            # rotate the shaft toward the line through the incision point and the tip's next
            # position: the remote-centre-of-motion condition, servoed at the same bandwidth
            p_next = x.p + Tc * x.v + 0.5 * Tc * Tc * a_v
            a_star = p_next - self._p_s
            a_star /= np.linalg.norm(a_star)
            axis = x.R[:, 2]
            c = np.cross(axis, a_star)
            ang = math.atan2(float(np.linalg.norm(c)), float(axis @ a_star))
            phi = c / np.linalg.norm(c) * ang if np.linalg.norm(c) > 1e-12 else np.zeros(3)
            w_des = phi / Tc
        a_w = (
            (w_des - x.w) / Tc if self._p_s is not None else cfg.approach_gain_per_s * (w_des - x.w)
        )
        return project_control(np.concatenate([a_v, a_w]), cfg.a_max_mm_s2, cfg.alpha_max_rad_s2)

    def _solve(self, x: TipState, goal: np.ndarray) -> tuple | str:
        """A plan (problem, result) from x to the goal's target, or why there is none."""
        cfg = self.config
        target = self._mpc.plan_target(goal, self._chance)  # the MPC's lift, one policy
        prob = NavigationProblem(cfg, x, target, self._p_s, self._chance)
        res = self._mpc.solver.solve(prob, None, max_iter=cfg.max_iter_cold)
        if (
            not res.ok
            or res.evaluation.eq_max > cfg.max_rcm_violation_mm
            or (res.evaluation.ineq_max > cfg.max_ineq_violation)
        ):
            return (f"{res.status}, rcm {res.evaluation.eq_max:.3g} mm, "
                    f"ineq {res.evaluation.ineq_max:.3g}")
        # the plan is followed with feedback: make sure its gains are at the solution
        return prob, self._mpc.solver.feedback_gains(prob, res)

    def _plan_once(self, x: TipState, goal: np.ndarray) -> MPCCommand | None:
        """The one plan, from the switch point; None when made. A failed plan brakes the tip
        toward rest (it arrives there slowing, at about the approach speed) and plans again
        next period with that frame's goal; after ``max_plan_failures`` failed first plans
        in all, a safe stop. Unlike the MPC's hold it does not follow the eye
        (``follow_eye_on_failure``): the open-sky rows have no head drift."""
        t0 = time.perf_counter()
        plan = self._solve(x, goal)
        if isinstance(plan, str):
            self._failures += 1
            if self._failures >= self.config.max_plan_failures:
                return self._finish(x, "safe_stop", f"safe_stop: open-sky plan failed ({plan})")
            log.warning("open-sky plan failed after %.2f s (%d of %d): %s; braking, to plan "
                        "again", self._elapsed, self._failures, self.config.max_plan_failures,
                        plan)
            self._elapsed += self.config.control_period_s
            return MPCCommand(u=self.config.stop_command(x), done=False,
                              reason=f"hold: open-sky plan failed ({plan})", status="holding",
                              solve_ms=(time.perf_counter() - t0) * 1e3)
        self._failures = 0
        self._plan = plan
        self._t_plan = 0.0
        self.phase = "follow"
        return None

    @property
    def wants_look(self) -> bool:
        """True when the plan being followed has ended with a look still to come: the next
        step looks from where the tip rests, however far it reads (a plan ending above the
        next look's distance would otherwise end the navigation there). The loop fits the
        retina again first, as at a look's distance."""
        if self.phase != "follow" or not self._looks or self._done is not None:
            return False
        prob, _ = self._plan
        return int(self._t_plan / prob.dt + 1e-9) >= prob.n_knots

    def _maybe_replan(self, x: TipState, goal: np.ndarray, distance_mm: float) -> None:
        """The second look: plan again from x (a new constraint, the first period at
        ``replan_distance_mm`` or at one of ``replan_then_mm``, the looks already passed
        going with it, or the next look at the plan's end: :attr:`wants_look`). A failed
        re-plan keeps the plan being followed, which was feasible: the tip is no less safe
        for the look."""
        ended = self.wants_look
        near = (bool(self._looks) and math.isfinite(distance_mm)
                and distance_mm <= self._looks[0] + LOOK_TOLERANCE_MM)
        if not (self._replan or near or ended):
            return
        self._replan = False
        if ended and not near:
            self._looks.pop(0)
        while near and self._looks and distance_mm <= self._looks[0] + LOOK_TOLERANCE_MM:
            self._looks.pop(0)
        if goal.shape != (3,) or not np.isfinite(goal).all():
            return
        plan = self._solve(x, goal)
        if isinstance(plan, str):
            log.info("open-sky re-plan failed (%s); the first plan goes on", plan)
            return
        self._plan = plan
        self._t_plan = 0.0
        self.replans += 1

    def _follow(self, x: TipState) -> np.ndarray | None:
        """Feedback tracking of the stored plan at the current plan time (None: finished)."""
        prob, res = self._plan
        dt = prob.dt
        k = int(self._t_plan / dt + 1e-9)
        if k >= prob.n_knots:
            return None
        tau = self._t_plan - k * dt
        xk = res.xs.state(k)
        xr = TipDynamics(tau).step(xk, res.us[k]) if tau > 1e-12 else xk
        dx = np.concatenate([x.p - xr.p, so3_log(x.R @ xr.R.T), x.v - xr.v, x.w - xr.w])
        u = res.us[k] + res.K[k] @ dx
        return project_control(u, *prob.accel_limits)

    def step(
        self,
        state_estimate: TipState,
        predicted_goal_p: np.ndarray,
        predicted_distance_mm: float,
        xy_error_px: float | None = None,
        p_s: np.ndarray | None = None,
    ) -> MPCCommand:
        """One control period (arguments as :meth:`MPCController.step`).

        In the follow phase the goal prediction is ignored, as in the paper, except for the
        looks (``replan_distance_mm``, ``replan_then_mm``); the plan's end ends the
        navigation ("reached: open-sky plan completed") unless a look is still to come
        (:attr:`wants_look`): then the next step looks from there.
        """
        cfg = self.config
        if self.phase == "idle":
            raise ControlError("OpenSkyController.step called before reset()")
        if self._done is not None:
            return MPCCommand(
                u=cfg.stop_command(state_estimate),
                done=True,
                reason=self._done.reason,
                status=self._done.status,
            )
        if not state_estimate.is_finite():
            return self._finish(None, "safe_stop", "safe_stop: state estimate is not finite")
        if self._elapsed >= cfg.max_duration_s - 1e-9:
            return self._finish(state_estimate, "timeout", f"timeout: {self._elapsed:.2f} s")
        t0 = time.perf_counter()
        if p_s is not None and self._p_s is not None:
            self._p_s = np.asarray(p_s, dtype=float)  # the tracked incision, for any plan
        if self.phase == "approach":
            goal = np.asarray(predicted_goal_p, dtype=float).reshape(-1)
            if (
                goal.shape != (3,)
                or not np.isfinite(goal).all()
                or not math.isfinite(float(predicted_distance_mm))
            ):
                return self._finish(
                    state_estimate, "safe_stop", "safe_stop: goal prediction is not finite"
                )
            if float(np.linalg.norm(goal - state_estimate.p)) > cfg.switch_distance_mm + 1e-3:
                u = self._approach(state_estimate, goal)
                self._elapsed += cfg.control_period_s
                return MPCCommand(
                    u=u,
                    done=False,
                    reason="approach",
                    status="running",
                    solve_ms=(time.perf_counter() - t0) * 1e3,
                )
            stop = self._plan_once(state_estimate, goal)
            if stop is not None:
                return stop
        elif self.config.replan_distance_mm is not None:
            self._maybe_replan(state_estimate, np.asarray(predicted_goal_p, float).reshape(-1),
                               float(predicted_distance_mm))
        u = self._follow(state_estimate)
        if u is None:
            return self._finish(state_estimate, "reached", "reached: open-sky plan completed")
        if not np.isfinite(u).all():
            return self._finish(state_estimate, "safe_stop", "safe_stop: command not finite")
        self._t_plan += cfg.control_period_s
        self._elapsed += cfg.control_period_s
        prob, res = self._plan
        return MPCCommand(
            u=u,
            done=False,
            reason="follow",
            status="running",
            plan=res.xs.P.copy(),
            solve_ms=(time.perf_counter() - t0) * 1e3,
            iterations=res.iterations,
            rcm_residual_mm=res.evaluation.eq_max,
        )


#: The controllers a protocol can name (``protocol.controller``).
CONTROLLER_KINDS = ("mpc", "no_cc", "open_sky", "open_sky_no_cc")


def make_controller(
    kind: str, config: MPCConfig, approach_speed_mm_s: float = 1.0,
    replan_distance_mm: float | None = None,
    replan_then_mm: tuple[float, ...] = (),
) -> MPCController | OpenSkyController:
    """The controller of a protocol, from one :class:`MPCConfig`.

    Args:
        kind: ``mpc`` (chance-constrained MPC), ``no_cc`` (MPC without the chance
            constraint), ``open_sky`` (straight line to 2 mm, then one DDP plan, with the
            chance constraint) or ``open_sky_no_cc``.
        config: the MPC settings; the open-sky scheme reuses them for its plan (it does not
            re-plan every period, so the funnel does not apply to it).
        approach_speed_mm_s: the open-sky straight-line speed, mm/s (capped at
            ``config.v_max_mm_s``).
        replan_distance_mm: the open-sky scheme's second look
            (:attr:`OpenSkyConfig.replan_distance_mm`; None: the paper's one plan). The MPC
            kinds re-plan every period and ignore it.
        replan_then_mm: the scheme's further looks (:attr:`OpenSkyConfig.replan_then_mm`).

    Raises:
        ConfigError: an unknown ``kind``.
    """
    if kind == "mpc":
        return MPCController(replace(config, use_chance_constraint=True))
    if kind == "no_cc":
        return NoChanceMPC(config)
    if kind in ("open_sky", "open_sky_no_cc"):
        fields = {f.name: getattr(config, f.name) for f in dataclass_fields(MPCConfig)}
        fields.update(use_chance_constraint=kind == "open_sky",
                      approach_speed_mm_s=min(approach_speed_mm_s, config.v_max_mm_s),
                      replan_distance_mm=replan_distance_mm,
                      replan_then_mm=tuple(replan_then_mm))
        return OpenSkyController(OpenSkyConfig(**fields))
    raise ConfigError("protocol.controller", kind, "one of " + ", ".join(CONTROLLER_KINDS))
