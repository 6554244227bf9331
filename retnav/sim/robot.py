"""The SHER-like needle robot: tool-tip double integrator with limits and noisy encoders.

State and control are those of :mod:`retnav.dynamics` (robot frame): x = (p, R, v, w),
u = (a_v mm/s^2, a_w rad/s^2). Within a control period the control is held and the state is
integrated at ``sim_rate_hz`` (>= 1 kHz) with exactly the model the planner uses,
``TipDynamics(1 / sim_rate_hz)``. Limits are enforced as the robot's servo would: the
accelerations are clipped to their norms' limits, then scaled so that the velocity at the end
of the period (and so, by convexity, all along it) stays within the velocity limits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from retnav.dynamics import TipDynamics, TipState, so3_exp
from retnav.errors import SimulationError
from retnav.sim.config import RobotConfig


@dataclass(frozen=True)
class Trace:
    """Sub-steps of one control period: t (n,) s, p (n, 3) mm, axis (n, 3) unit, robot frame."""

    t: np.ndarray
    p: np.ndarray
    axis: np.ndarray


def _clip_norm(x: np.ndarray, limit: float) -> np.ndarray:
    n = float(np.linalg.norm(x))
    return x if n <= limit else x * (limit / n)


def limit_control(u: np.ndarray, v: np.ndarray, w: np.ndarray, cfg: RobotConfig,
                  duration: float) -> np.ndarray:
    """u (6,) [mm/s^2, rad/s^2] as the robot applies it from velocities v, w (3,) (mm/s,
    rad/s, robot frame) over ``duration`` s: accelerations clipped to ``a_max``/``alpha_max``,
    then so that the velocities end within ``v_max``/``w_max`` (norms, radially)."""
    a_v = _clip_norm(u[:3], cfg.a_max_mm_s2)
    a_w = _clip_norm(u[3:], cfg.alpha_max_rad_s2)
    v_end = _clip_norm(v + duration * a_v, cfg.v_max_mm_s)
    w_end = _clip_norm(w + duration * a_w, cfg.w_max_rad_s)
    return np.concatenate([(v_end - v) / duration, (w_end - w) / duration])


class Robot:
    """Holds the true tool-tip state and advances it under held accelerations."""

    def __init__(self, cfg: RobotConfig, rng: np.random.Generator) -> None:
        cfg.validate()
        self.cfg = cfg
        self.rng = rng
        self.n_sub = int(math.ceil(cfg.sim_rate_hz / cfg.control_rate_hz - 1e-9))
        self.period = 1.0 / cfg.control_rate_hz
        self.dt_sub = self.period / self.n_sub
        self.model = TipDynamics(self.dt_sub)
        self.state = TipState(np.zeros(3), np.eye(3), np.zeros(3), np.zeros(3))

    def reset(self, state: TipState) -> None:
        if not state.is_finite():
            raise SimulationError(f"robot reset to a non-finite state: p={state.p}, v={state.v}")
        self.state = state

    def limit_control(self, u: np.ndarray, duration: float) -> np.ndarray:
        """Clip u (6,) to the acceleration and velocity limits over ``duration`` s."""
        u = np.asarray(u, float)
        if u.shape != (6,) or not np.all(np.isfinite(u)):
            raise SimulationError(f"control u must be 6 finite numbers, got {u!r}")
        return limit_control(u, self.state.v, self.state.w, self.cfg, duration)

    def advance(self, u: np.ndarray, t0: float, n_sub: int | None = None) -> Trace:
        """Advance one control period (``n_sub`` sub-steps) under held control u (6,).

        Returns the sub-step trace (times after each sub-step, from t0). The result equals
        ``n_sub`` calls of ``TipDynamics(dt_sub).step`` (tested), computed in closed form for
        p, v, w and by one batched exponential for R.
        """
        n = self.n_sub if n_sub is None else n_sub
        dt = self.dt_sub
        u = self.limit_control(u, n * dt)
        x = self.state
        k = np.arange(1, n + 1, dtype=float)[:, None]
        a_v, a_w = u[:3], u[3:]
        v = x.v + k * dt * a_v
        p = x.p + k * dt * x.v + 0.5 * (k * dt) ** 2 * a_v
        w = x.w + k * dt * a_w
        w_prev = x.w + (k - 1) * dt * a_w
        steps = so3_exp(dt * w_prev + 0.5 * dt * dt * a_w)
        axes = np.empty((n, 3))
        R = x.R
        for i in range(n):
            R = steps[i] @ R
            axes[i] = R[:, 2]
        self.state = TipState(p[-1], R, v[-1], w[-1])
        return Trace(t0 + k[:, 0] * dt, p, axes)

    def encoders(self) -> tuple[np.ndarray, np.ndarray]:
        """Measured (p (3,) mm, R (3, 3)) from forward kinematics, with encoder noise."""
        c = self.cfg
        p = self.state.p + self.rng.normal(0.0, c.encoder_noise_mm, 3)
        R = so3_exp(self.rng.normal(0.0, c.encoder_noise_rad, 3)) @ self.state.R
        return p, R
