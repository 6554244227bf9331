"""Cost terms of the navigation problem, evaluated for all knots at once.

Running cost per knot (times the knot length dt, so the sum approximates the paper's integral
of C(x, u) dt):
    1/2 w_accel |a_v|^2 + 1/2 w_angular_accel |a_w|^2          (control effort)
  + 1/2 w_velocity |v|^2 + 1/2 w_angular_velocity |w|^2        (smoothness: damped motion)
  + 1/2 w_track |p - g|^2                                      (optional pull toward the goal)
Terminal cost:
    1/2 w_goal |p_T - g|^2 + 1/2 w_terminal_velocity |v_T|^2 + 1/2 w_terminal_angular_velocity
    |w_T|^2
with g the goal hover point (mm, robot frame).

Inequality constraints enter as relaxed log barriers (Hauser & Saccon 2006; Feller &
Ebenbauer 2017) on a slack s >= 0: a log barrier truncated to vanish (C2) beyond an activation
range s0, with its C2 quadratic extension below delta so the cost stays finite (and
informative) for infeasible iterates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from retnav.errors import ConfigError

__all__ = [
    "CostWeights",
    "relaxed_log_barrier",
    "relaxed_log_barrier_value",
    "relaxed_log_barrier_scalar",
    "running_cost",
    "terminal_cost",
]


@dataclass
class CostWeights:
    """Weights of the navigation cost (units make every term cost-dimensionless).

    Attributes:
        w_accel: effort on a_v, per (mm/s^2)^2 per s.
        w_angular_accel: effort on a_w, per (rad/s^2)^2 per s.
        w_velocity: smoothness on v, per (mm/s)^2 per s.
        w_angular_velocity: smoothness on w, per (rad/s)^2 per s.
        w_track: running pull toward the goal, per mm^2 per s (0 disables).
        w_goal: terminal position error, per mm^2.
        w_terminal_velocity: terminal speed, per (mm/s)^2.
        w_terminal_angular_velocity: terminal rotation rate, per (rad/s)^2.
    """

    w_accel: float = 1.0
    w_angular_accel: float = 1.0
    w_velocity: float = 0.1
    w_angular_velocity: float = 1.0
    w_track: float = 0.0
    w_goal: float = 1000.0
    w_terminal_velocity: float = 10.0
    w_terminal_angular_velocity: float = 10.0

    def __post_init__(self) -> None:
        for name in ("w_accel", "w_angular_accel"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(
                    f"weights.{name}",
                    v,
                    "a positive finite number (keeps the control Hessian positive definite)",
                )
        for name in (
            "w_velocity",
            "w_angular_velocity",
            "w_track",
            "w_goal",
            "w_terminal_velocity",
            "w_terminal_angular_velocity",
        ):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"weights.{name}", v, "a finite number >= 0")


def relaxed_log_barrier(
    s: np.ndarray, delta: np.ndarray | float, s0: np.ndarray | float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Truncated, relaxed log barrier B(s) and its first two derivatives, elementwise.

    For delta <= s <= s0:  B(s) = -log(s/s0) + (s/s0 - 1) - 1/2 (s/s0 - 1)^2, which is convex,
    decreasing, and reaches B = B' = B'' = 0 at s0, so B is C2 and exactly zero for s >= s0:
    the barrier acts only within s0 of the boundary and does not push trajectories that are
    far from it (a plain -log(s) would reward ever larger slack).
    For s < delta: the quadratic that matches B, B', B'' at delta (the relaxation), so the
    cost stays finite and informative for infeasible iterates.

    Args:
        s: (...) slacks (dimensionless or in the constraint's units).
        delta: relaxation threshold(s) (> 0), broadcastable to s, same units.
        s0: activation range(s) (> delta), broadcastable to s, same units.

    Returns:
        (B, dB/ds, d2B/ds2), each shaped like s.
    """
    s = np.asarray(s, dtype=float)
    inv0 = 1.0 / s0
    sc = np.minimum(np.maximum(s, delta), s0)
    x = sc * inv0
    xm1 = x - 1.0
    isc = 1.0 / sc
    b = xm1 - 0.5 * xm1 * xm1 - np.log(x)
    db = 2.0 * inv0 - isc - sc * inv0 * inv0
    ddb = isc * isc - inv0 * inv0
    # below delta: second-order Taylor continuation from delta; above s0 every term is zero
    d = s - sc
    return b + d * (db + 0.5 * d * ddb), db + d * ddb, ddb


def relaxed_log_barrier_value(
    s: np.ndarray, delta: np.ndarray | float, s0: np.ndarray | float
) -> np.ndarray:
    """B(s) of :func:`relaxed_log_barrier` alone (fewer operations), shaped like s."""
    s = np.asarray(s, dtype=float)
    inv0 = 1.0 / s0
    x = np.minimum(np.maximum(s, delta), s0) * inv0
    xm1 = x - 1.0
    b = xm1 - 0.5 * xm1 * xm1 - np.log(x)
    below = s < delta
    if below.any():  # the quadratic continuation (infeasible or nearly so), rare
        b = relaxed_log_barrier(s, delta, s0)[0]
    return b


def relaxed_log_barrier_scalar(s: float, delta: float, s0: float) -> tuple[float, float, float]:
    """:func:`relaxed_log_barrier` for one float (math module; for per-knot callbacks)."""
    inv0 = 1.0 / s0
    sc = min(max(s, delta), s0)
    x = sc * inv0
    xm1 = x - 1.0
    isc = 1.0 / sc
    b = xm1 - 0.5 * xm1 * xm1 - math.log(x)
    db = 2.0 * inv0 - isc - sc * inv0 * inv0
    ddb = isc * isc - inv0 * inv0
    d = s - sc
    return b + d * (db + 0.5 * d * ddb), db + d * ddb, ddb


def running_cost(
    w: CostWeights,
    dt: float,
    P: np.ndarray,
    V: np.ndarray,
    W: np.ndarray,
    U: np.ndarray,
    goal: np.ndarray,
) -> tuple[float, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Quadratic running cost over T knots and its gradients (Hessians are constant).

    Args:
        w: weights; dt: knot length, s.
        P, V, W: (T, 3) positions (mm), velocities (mm/s), angular velocities (rad/s).
        U: (T, 6) controls [mm/s^2, rad/s^2].
        goal: (3,) goal hover point, mm.

    Returns:
        total cost, and gradients g_p, g_v, g_w (T, 3), g_av, g_aw (T, 3).
    """
    e = P - goal
    av, aw = U[:, :3], U[:, 3:]
    total = (
        0.5
        * dt
        * (
            w.w_track * np.sum(e * e)
            + w.w_velocity * np.sum(V * V)
            + w.w_angular_velocity * np.sum(W * W)
            + w.w_accel * np.sum(av * av)
            + w.w_angular_accel * np.sum(aw * aw)
        )
    )
    return (
        float(total),
        dt * w.w_track * e,
        dt * w.w_velocity * V,
        dt * w.w_angular_velocity * W,
        dt * w.w_accel * av,
        dt * w.w_angular_accel * aw,
    )


def terminal_cost(
    w: CostWeights, p: np.ndarray, v: np.ndarray, wv: np.ndarray, goal: np.ndarray
) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """Terminal cost at the last knot and its gradients.

    Args:
        p: (3,) mm; v: (3,) mm/s; wv: (3,) rad/s; goal: (3,) mm.

    Returns:
        cost, g_p, g_v, g_w (each (3,)).
    """
    e = p - goal
    c = 0.5 * (
        w.w_goal * e @ e + w.w_terminal_velocity * v @ v + w.w_terminal_angular_velocity * wv @ wv
    )
    return float(c), w.w_goal * e, w.w_terminal_velocity * v, w.w_terminal_angular_velocity * wv
