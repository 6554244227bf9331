"""Scleral force at the incision, as an FBG-sensorised tool would read it.

The sclera is a spring-damper attached to the incision point p_s (moving with the eye). The
shaft, a line through the tip p with unit axis a, displaces the port by the perpendicular
offset e = (I - a a^T)(p_s - p) (zero when the remote-centre-of-motion constraint holds); the
tissue pushes back with F = k e + c de/dt (mN), which the tool reports along its own x and y
axes (R[:, 0], R[:, 1]) with sensor noise.

The trocar's valve adds friction along the shaft (:meth:`Sclera.axial_friction`), which the
lateral FBG does not read; the eye carries both loads and turns about its centre under them
(:class:`EyeLoad`), so the port gives way and the retina moves.
"""

from __future__ import annotations

import math

import numpy as np

from retnav.sim.config import ScleraConfig


def rcm_offset(p: np.ndarray, axis: np.ndarray, p_s: np.ndarray) -> np.ndarray:
    """e = (I - a a^T)(p_s - p): (n, 3) mm, from the shaft line to the port (robot frame).

    p: (n, 3) mm tip positions; axis: (n, 3) unit shaft axes; p_s: (3,) or (n, 3) mm.
    """
    d = np.asarray(p_s, float) - np.asarray(p, float)
    a = np.asarray(axis, float)
    return d - np.sum(d * a, axis=-1, keepdims=True) * a


class Sclera:
    """Force model (see module docstring); stiffness in mN/mm, damping in mN s/mm."""

    def __init__(self, cfg: ScleraConfig, rng: np.random.Generator) -> None:
        cfg.validate()
        self.cfg = cfg
        self.rng = rng
        self._last_e: np.ndarray | None = None
        self._last_t: float | None = None
        self._last_s: tuple[float, float] | None = None  # (t s, insertion depth mm)

    def reset(self) -> None:
        self._last_e = None
        self._last_t = None
        self._last_s = None

    def axial_friction(self, t: np.ndarray, p: np.ndarray, axis: np.ndarray, p_s: np.ndarray,
                       lateral_mN: np.ndarray) -> np.ndarray:
        """The trocar's friction on the eye (n, 3) mN, robot frame, along a sub-step trace.

        The shaft slides through the port at ds/dt, s = (p - p_s) . axis the insertion depth;
        the valve drags the port along the sliding, (f0 + mu |F_lat|) tanh((ds/dt) / v0) along
        +axis (into the eye while inserting). Args as :meth:`forces`; lateral_mN: (n, 3) the
        lateral forces there (mN).
        """
        cfg = self.cfg
        t = np.asarray(t, float)
        s = np.sum((np.asarray(p, float) - p_s) * axis, axis=-1)
        t0, s0 = (t[0] - 1.0, s[0]) if self._last_s is None else self._last_s  # at rest before
        ds = np.diff(np.concatenate([[s0], s])) / np.maximum(np.diff(np.concatenate([[t0], t])),
                                                             1e-9)
        self._last_s = (float(t[-1]), float(s[-1]))
        mag = cfg.trocar_friction_mN + cfg.trocar_friction_coeff * np.linalg.norm(lateral_mN,
                                                                                 axis=-1)
        return (mag * np.tanh(ds / cfg.friction_velocity_mm_s))[:, None] * axis

    def _previous_t(self, t: np.ndarray) -> float:
        """The time of the last offset seen (s); before the first, one sub-step back."""
        if self._last_t is not None:
            return self._last_t
        return float(t[0] - (t[1] - t[0] if len(t) > 1 else 1.0))

    def forces(self, t: np.ndarray, p: np.ndarray, axis: np.ndarray, p_s: np.ndarray) -> np.ndarray:
        """True force vectors (n, 3) mN in the robot frame along a sub-step trace.

        t: (n,) s; p: (n, 3) mm; axis: (n, 3); p_s: (n, 3) mm incision points at those times.
        """
        e = rcm_offset(p, axis, p_s)
        prev_e = e[:1] if self._last_e is None else self._last_e[None]
        e_all = np.concatenate([prev_e, e])
        t_all = np.concatenate([[self._previous_t(t)], t])
        de = np.diff(e_all, axis=0) / np.maximum(np.diff(t_all), 1e-9)[:, None]
        self._last_e, self._last_t = e[-1], float(t[-1])
        return self.cfg.stiffness_mN_per_mm * e + self.cfg.damping_mN_s_per_mm * de

    def forces_mounted(self, t: np.ndarray, p: np.ndarray, axis: np.ndarray, p_s: np.ndarray,
                       mount: ToolMount) -> tuple[np.ndarray, np.ndarray]:
        """As :meth:`forces`, for a tool held by ``mount``: (forces (n, 3) mN, slips (n, 3) mm).

        p is where the robot holds the tip; the tool's tip is at p + slip. Each sub-step is
        solved implicitly (backward Euler of the damper), so the force never overshoots the
        mount's law however fast the port moves: F = G - A s with A = k + c / dt and G the
        force were the tool to stay where it was; the mount yields s = sigma G/|G| with
        sigma = (|G| - F_b) / (A + k_m) when |G| > F_b (capped at the travel), else s = 0.
        """
        if not mount.slipped:  # the rigid, vectorised path while the load stays below preload
            saved = (self._last_e, self._last_t)
            f = self.forces(t, p, axis, p_s)
            if float(np.max(np.linalg.norm(f, axis=1))) <= mount.preload:
                return f, np.zeros_like(f)
            self._last_e, self._last_t = saved
        cfg = self.cfg
        k, c = cfg.stiffness_mN_per_mm, cfg.damping_mN_s_per_mm
        t = np.asarray(t, float)
        e0 = rcm_offset(p, axis, p_s)
        e_prev = e0[0] - mount.slip if self._last_e is None else self._last_e
        t_prev = self._previous_t(t)
        f, slips = np.empty_like(e0), np.empty_like(e0)
        for i in range(len(t)):
            dt = max(float(t[i] - t_prev), 1e-9)
            a, stiff = axis[i], k + c / dt  # A: the load's fall per mm of slip
            g = stiff * e0[i] - (c / dt) * e_prev
            g = g - (g @ a) * a  # across the shaft: the mount yields only there
            s = mount.yield_to(g, stiff)
            f[i] = g - stiff * s
            slips[i] = s
            e_prev, t_prev = e0[i] - s, float(t[i])
        self._last_e, self._last_t = e_prev, t_prev
        return f, slips

    def reading(self, force: np.ndarray, R: np.ndarray) -> np.ndarray:
        """The tool's (Fx, Fy) reading (2,) mN of a true force (3,) mN, with noise."""
        f_tool = R.T @ force
        return f_tool[:2] + self.rng.normal(0.0, self.cfg.noise_mN, 2)


class EyeLoad:
    """The eye turning about its centre c under the load at the port, to first order.

    The load on the eye at the port is the reaction to the sclera's force on the shaft plus
    the trocar's friction, f (3,) mN; its torque (p_s - c) x f turns the eye toward
    phi_eq = torque / K (rad, a small rotation vector), reached with time constant tau. A
    small turn phi moves an eye point q by phi x (q - c): the port by ``port_shift`` and the
    retina under the view by ``retina_shift`` (evaluated at the pole and applied to the
    whole view: over the +-3 mm around the goal it differs by under 3/11 of itself).

    Args:
        cfg: the sclera (``eye_rot_stiffness_mN_mm_per_rad``, ``eye_time_constant_s``).
        center, pole, incision: (3,) mm, eye frame: the centre, the retina's lowest point
            and the port.
    """

    def __init__(self, cfg: ScleraConfig, center: np.ndarray, pole: np.ndarray,
                 incision: np.ndarray) -> None:
        self.k = float(cfg.eye_rot_stiffness_mN_mm_per_rad)
        self.tau = float(cfg.eye_time_constant_s)
        self.arm_port = np.asarray(incision, float) - center
        self.arm_pole = np.asarray(pole, float) - center
        self.phi = np.zeros(3)

    def reset(self) -> None:
        self.phi = np.zeros(3)

    @property
    def port_shift(self) -> np.ndarray:
        """(3,) mm the port has moved by, robot frame (the eye frame is a translation)."""
        return np.cross(self.phi, self.arm_port)

    @property
    def retina_shift(self) -> np.ndarray:
        """(3,) mm the retina under the view has moved by, robot frame."""
        return np.cross(self.phi, self.arm_pole)

    def update(self, dt: float, load_mN: np.ndarray) -> None:
        """Advance by ``dt`` s under the load (3,) mN on the eye at the port (robot frame)."""
        if self.k <= 0.0:
            return
        target = np.cross(self.arm_port, np.asarray(load_mN, float)) / self.k
        a = 1.0 if self.tau <= 0.0 else 1.0 - math.exp(-max(dt, 0.0) / self.tau)
        self.phi = self.phi + a * (target - self.phi)


class ToolMount:
    """The tool's mount on the robot: a preloaded spring across the shaft (massless).

    Rigid while the load across the shaft stays within ``preload`` (mN); above it the tool
    gives way toward the port by sigma against ``stiffness`` (mN/mm), so the load is
    preload + stiffness x sigma, up to ``travel`` (mm), where it meets a hard stop. It holds
    no memory: the spring centres the tool again as soon as the load falls. A real mount of
    this kind (a ball detent or a magnetic coupling with a centring spring) is what makes a
    jump of the eye faster than the robot survivable for the sclera.
    """

    def __init__(self, preload_mN: float, stiffness_mN_per_mm: float, travel_mm: float) -> None:
        self.preload = float(preload_mN)
        self.stiffness = float(stiffness_mN_per_mm)
        self.travel = float(travel_mm)
        self.slip = np.zeros(3)  # (3,) mm, robot frame: tool tip minus where the robot holds it

    @property
    def slipped(self) -> bool:
        return bool(np.any(self.slip != 0.0))

    def reset(self) -> None:
        self.slip = np.zeros(3)

    def yield_to(self, g: np.ndarray, a: float) -> np.ndarray:
        """The slip (3,) mm under a load g (3,) mN that falls by a (mN/mm) per mm of slip."""
        n = float(np.linalg.norm(g))
        if n <= self.preload:
            self.slip = np.zeros(3)
        else:
            sigma = min((n - self.preload) / (a + self.stiffness), self.travel)
            self.slip = (sigma / n) * g
        return self.slip
