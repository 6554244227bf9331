"""The safety supervisor: between the controller and the robot, independent of the MPC.

Every command is checked, before it reaches the robot, against rules that need nothing of
the controller's own model (:class:`Supervisor`):

* the command is finite;
* the kinematic limits: the acceleration and the velocity it leads to;
* the clearance above the fitted retina (the geometry estimate, moved with the tracked drift)
  of the position it leads to;
* the scleral force: the reading, and the reading predicted for the commanded motion from
  the registered RCM point and the sclera's nominal stiffness, against
  ``sclera.safe_limit_mN`` (one constant), with a warning level below it; and the reading
  against the tool mount's preload (``robot.mount_preload_mN``), past which the tool has
  given way and is no longer where the encoders put it;
* the staleness of the image and of the prediction, and the goal tracker's lock;
* the plausibility of the prediction: the goal (a point on the retina) moves only with the
  eye, so a jump of the predicted goal larger than the eye can move in a period (plus the
  network's frame-to-frame spread) is rejected, and the previous prediction is kept.

On a violation it holds the tip (brakes to rest), or, when the force or the clearance is at
stake, retracts it along the shaft while translating the shaft back through the port (what
relieves the sclera), and logs why. ``Supervisor.enabled`` can only be cleared in code
(tests); no config turns it off.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from retnav.control.mpc import RECENTRE_GAIN_PER_S, recentring_translation
from retnav.control.problem import project_control
from retnav.dynamics import TipState, so3_exp
from retnav.nav.config import SupervisorConfig
from retnav.sim.sclera import rcm_offset

logger = logging.getLogger(__name__)

#: Predictions whose median is the plausibility check's reference.
PLAUSIBILITY_WINDOW = 5
#: A command over a kinematic limit by more than this factor is a violation.
LIMIT_TOLERANCE = 1.25


@dataclass
class Verdict:
    """What the supervisor made of one command.

    Attributes:
        u: (6,) the command to send (the controller's, or a hold or a retraction).
        action: "pass", "hold" or "retract".
        reasons: the rules that failed, e.g. ["force: predicted 121.3 mN > 115.0 mN"].
        prediction_ok: False when the prediction was rejected as implausible.
        safe_stop: the trial must end (``max_violations`` held periods in a row).
    """

    u: np.ndarray
    action: str = "pass"
    reasons: tuple[str, ...] = ()
    prediction_ok: bool = True
    safe_stop: bool = False


class Supervisor:
    """Checks each command (see the module docstring).

    Args:
        cfg: the levels; force_limit_mN: ``sclera.safe_limit_mN``; stiffness_mN_per_mm: the
            sclera's nominal stiffness (for the predicted force); robot: the robot's limits
            (``RobotConfig``); period_s: the control period (s).
    """

    def __init__(self, cfg: SupervisorConfig, force_limit_mN: float, stiffness_mN_per_mm: float,
                 robot: Any, period_s: float) -> None:
        cfg.validate()
        self.cfg = cfg
        self.force_limit = float(force_limit_mN)
        self.stiffness = float(stiffness_mN_per_mm)
        self.robot = robot
        self.period = float(period_s)
        self.enabled = True  # a test may clear it; no config can
        self.surface: Any = None      # the fitted retina (Ellipsoid), robot frame at the click
        self.violations = 0
        self.last_goal: np.ndarray | None = None
        self.last_goal_t = 0.0
        self.recent: list[np.ndarray] = []  # the last finite predictions (goals), mm
        self.warned = False
        self.log: list[tuple[float, str, tuple[str, ...]]] = []

    def reset(self, surface: Any = None) -> None:
        """A new trial; ``surface``: the geometry estimate's ellipsoid (or None)."""
        self.surface, self.violations, self.last_goal, self.warned = surface, 0, None, False
        self.recent, self.log = [], []

    # --- the rules ----------------------------------------------------------------------------
    def plausible(self, goal: np.ndarray, t: float) -> bool:
        """Whether a new predicted goal (3,) mm, robot frame, at time t (s) is one the eye
        could have moved to: within ``max_eye_speed_mm_s`` x the time since + ``jump_margin``
        of the reference, the median of the last :data:`PLAUSIBILITY_WINDOW` finite
        predictions (robust to a minority of outliers; a real jump of the eye wins the median
        within a few frames), or of the last accepted goal while that window fills."""
        g = np.asarray(goal, float)
        if not np.all(np.isfinite(g)):
            self.log.append((t, "reject", ("prediction: not finite",)))
            return False
        self.recent.append(g.copy())
        del self.recent[:-PLAUSIBILITY_WINDOW]
        if len(self.recent) >= 3:
            ref = np.median(np.stack(self.recent), axis=0)
            dt = self.period
        elif self.last_goal is not None:
            ref, dt = self.last_goal, max(t - self.last_goal_t, self.period)
        else:
            ref, dt = g, self.period
        reach = self.cfg.max_eye_speed_mm_s * dt + self.cfg.jump_margin_mm
        jump = float(np.linalg.norm(g - ref))
        if jump > reach:
            self.log.append((t, "reject", (f"prediction: jump {jump:.2f} mm > {reach:.2f} mm",)))
            return False
        self.last_goal, self.last_goal_t = g.copy(), float(t)
        return True

    def _next(self, st: TipState, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The pose and velocity a held u (6,) leads to after one period (robot frame)."""
        T = self.period
        p = st.p + T * st.v + 0.5 * T * T * u[:3]
        R = so3_exp(T * st.w + 0.5 * T * T * u[3:]) @ st.R
        return p, R, st.v + T * u[:3]

    def _limits(self, st: TipState, u: np.ndarray, v_next: np.ndarray) -> list[str]:
        # The robot clips a command a little over its limits itself (the MPC's plans touch
        # them); a command far over them means the controller is broken.
        c, T, out = self.robot, self.period, []
        tol = LIMIT_TOLERANCE
        if np.linalg.norm(u[:3]) > c.a_max_mm_s2 * tol:
            out.append(f"acceleration {np.linalg.norm(u[:3]):.2f} > {c.a_max_mm_s2} mm/s^2")
        if np.linalg.norm(u[3:]) > c.alpha_max_rad_s2 * tol:
            out.append(f"angular acceleration {np.linalg.norm(u[3:]):.3f} > "
                       f"{c.alpha_max_rad_s2} rad/s^2")
        if np.linalg.norm(v_next) > c.v_max_mm_s * tol:
            out.append(f"velocity {np.linalg.norm(v_next):.2f} > {c.v_max_mm_s} mm/s")
        if np.linalg.norm(st.w + T * u[3:]) > c.w_max_rad_s * tol:
            out.append(f"angular velocity > {c.w_max_rad_s} rad/s")
        return out

    def _force(self, st: TipState, p: np.ndarray, R: np.ndarray, p_s: np.ndarray,
               force_xy: np.ndarray) -> tuple[list[str], float]:
        """Rules on the reading and on the prediction; returns (failures, predicted mN)."""
        now = float(np.linalg.norm(force_xy))
        e_now = float(np.linalg.norm(rcm_offset(st.p[None], st.R[:, 2][None], p_s)[0]))
        e_next = float(np.linalg.norm(rcm_offset(p[None], R[:, 2][None], p_s)[0]))
        # The reading carries what the model misses (a registration error, friction): add the
        # model's change to it.
        pred = max(now + self.stiffness * (e_next - e_now), self.stiffness * e_next)
        out = []
        preload = getattr(self.robot, "mount_preload_mN", None)
        if now >= self.force_limit:
            out.append(f"force: reading {now:.1f} mN >= {self.force_limit} mN")
        elif pred >= self.force_limit and pred > now:
            out.append(f"force: predicted {pred:.1f} mN >= {self.force_limit} mN")
        elif preload is not None and now >= preload:
            # the tool has given way in its mount: the encoders no longer say where it is
            out.append(f"force: reading {now:.1f} mN >= the tool mount's preload {preload} mN")
        return out, pred

    def _clearance(self, st: TipState, p: np.ndarray, drift_xy: np.ndarray) -> list[str]:
        if self.surface is None or p[2] >= st.p[2]:
            return []
        xy = (p[:2] - drift_xy)[None]
        z = float(np.asarray(self.surface.surface_z(xy)).reshape(-1)[0])
        if not math.isfinite(z):
            return []
        c = float(p[2] - z)
        if c < self.cfg.min_clearance_mm:
            return [f"clearance: {c:.3f} mm < {self.cfg.min_clearance_mm} mm above the "
                    "fitted retina"]
        return []

    # --- the check ----------------------------------------------------------------------------
    def check(self, t: float, st: TipState, u: np.ndarray, p_s: np.ndarray, force_xy: np.ndarray,
              drift_xy: np.ndarray, image_age_s: float, prediction_age_s: float,
              tracking_ok: bool = True) -> Verdict:
        """One command u (6,) at time t (s), from tip state ``st`` (encoders), registered RCM
        point p_s (3,) mm and force reading (2,) mN; ``drift_xy`` (2,) mm: the tracked eye
        displacement since the click; ``tracking_ok``: the goal tracker holds its lock.
        Returns the :class:`Verdict`."""
        u = np.asarray(u, float)
        if not self.enabled:
            return Verdict(u)
        reasons: list[str] = []
        if u.shape != (6,) or not np.all(np.isfinite(u)):
            return self._violate(t, st, ["command: not 6 finite numbers"], False, p_s)
        p, R, v_next = self._next(st, u)
        reasons += self._limits(st, u, v_next)
        if not np.all(np.isfinite(force_xy)):  # the force sensor is out: do not move blind
            reasons.append("force: no reading")
            force_xy = np.zeros(2)
        f_fail, _ = self._force(st, p, R, p_s, force_xy)
        c_fail = self._clearance(st, p, drift_xy)
        retract = bool(f_fail or c_fail)
        reasons += f_fail + c_fail
        if image_age_s > self.cfg.max_image_age_s:
            reasons.append(f"image: {image_age_s:.3f} s old > {self.cfg.max_image_age_s} s")
        if not tracking_ok:
            reasons.append("tracking: the goal's lock is lost")
        if prediction_age_s > self.cfg.max_prediction_age_s:
            reasons.append(f"prediction: {prediction_age_s:.3f} s old > "
                           f"{self.cfg.max_prediction_age_s} s")
        now = float(np.linalg.norm(force_xy))
        if not self.warned and now >= self.cfg.force_warn_frac * self.force_limit:
            self.warned = True
            logger.warning("scleral force %.1f mN passed the warning level %.1f mN", now,
                           self.cfg.force_warn_frac * self.force_limit)
        if not reasons:
            self.violations = 0
            return Verdict(u)
        return self._violate(t, st, reasons, retract, p_s)

    def _violate(self, t: float, st: TipState, reasons: list[str], retract: bool,
                 p_s: np.ndarray) -> Verdict:
        self.violations += 1
        action = "retract" if retract else "hold"
        u = self.retract_u(st, p_s) if retract else self.hold_u(st)
        self.log.append((t, action, tuple(reasons)))
        logger.info("supervisor %s at t=%.2f s: %s", action, t, "; ".join(reasons))
        return Verdict(u, action, tuple(reasons),
                       safe_stop=self.violations >= self.cfg.max_violations)

    def hold_u(self, st: TipState) -> np.ndarray:
        """(6,) accelerations that brake the tip to rest, within the limits."""
        return self._towards(st, np.zeros(3))

    def retract_u(self, st: TipState, p_s: np.ndarray | None = None) -> np.ndarray:
        """(6,) accelerations toward a slow withdrawal along the shaft (``-R[:, 2]``, out
        through the RCM), without rotation, plus the horizontal translation that brings the
        shaft back through the port p_s (3,) mm when given (what relieves the sclera: a
        withdrawal alone does not move the shaft at the port)."""
        v = -self.cfg.retract_speed_mm_s * st.R[:, 2]
        if p_s is not None:
            v = v + RECENTRE_GAIN_PER_S * recentring_translation(st.p, st.R[:, 2], p_s)
        n = float(np.linalg.norm(v))
        if n > self.robot.v_max_mm_s:
            v *= self.robot.v_max_mm_s / n
        return self._towards(st, v)

    def _towards(self, st: TipState, v_target: np.ndarray) -> np.ndarray:
        """(6,) accelerations toward velocity v_target (3,) mm/s and no rotation within one
        period, within the acceleration limits (radially, as the robot clips)."""
        u = np.concatenate([v_target - st.v, -st.w]) / self.period
        return project_control(u, self.robot.a_max_mm_s2, self.robot.alpha_max_rad_s2)
