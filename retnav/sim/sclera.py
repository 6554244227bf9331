"""Scleral force at the incision, as an FBG-sensorised tool would read it.

The sclera is a spring-damper attached to the incision point p_s (moving with the eye). The
shaft, a line through the tip p with unit axis a, displaces the port by the perpendicular
offset e = (I - a a^T)(p_s - p) (zero when the remote-centre-of-motion constraint holds); the
tissue pushes back with F = k e + c de/dt (mN), which the tool reports along its own x and y
axes (R[:, 0], R[:, 1]) with sensor noise.
"""

from __future__ import annotations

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

    def reset(self) -> None:
        self._last_e = None
        self._last_t = None

    def forces(self, t: np.ndarray, p: np.ndarray, axis: np.ndarray, p_s: np.ndarray) -> np.ndarray:
        """True force vectors (n, 3) mN in the robot frame along a sub-step trace.

        t: (n,) s; p: (n, 3) mm; axis: (n, 3); p_s: (n, 3) mm incision points at those times.
        """
        e = rcm_offset(p, axis, p_s)
        prev_e = e[:1] if self._last_e is None else self._last_e[None]
        prev_t = (
            t[:1] - (t[1] - t[0] if len(t) > 1 else 1.0) if self._last_t is None else [self._last_t]
        )
        e_all = np.concatenate([prev_e, e])
        t_all = np.concatenate([np.asarray(prev_t, float), t])
        de = np.diff(e_all, axis=0) / np.maximum(np.diff(t_all), 1e-9)[:, None]
        self._last_e, self._last_t = e[-1], float(t[-1])
        return self.cfg.stiffness_mN_per_mm * e + self.cfg.damping_mN_s_per_mm * de

    def reading(self, force: np.ndarray, R: np.ndarray) -> np.ndarray:
        """The tool's (Fx, Fy) reading (2,) mN of a true force (3,) mN, with noise."""
        f_tool = R.T @ force
        return f_tool[:2] + self.rng.normal(0.0, self.cfg.noise_mN, 2)
