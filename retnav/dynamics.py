"""Tool-tip kinematics shared by the simulator (`retnav.sim.robot`) and the controllers.

The tool-tip state is x = (p, R, v, w) (paper, "Problem setup"): tip position p (mm), tool
orientation R in SO(3), linear velocity v (mm/s) and angular velocity w (rad/s), all in the
robot frame. ``R[:, 2]`` is the unit shaft axis pointing from the handle toward the tip (the
insertion direction).

The control is u = (a_v, a_w): a linear acceleration (mm/s^2) and an angular acceleration
(rad/s^2), both in the robot frame, held constant over a step of length dt (zero-order hold).
Under that hold the translational part integrates exactly; the rotation uses the exact
integral of the angle for the rotation vector ``dt w + dt^2/2 a_w`` applied on the left
(robot frame), which is exact whenever w and a_w are parallel and second-order accurate
otherwise, and it is the model both the world and the planner use, so the planner's first
control does what it predicts.

Error states (for Jacobians and DDP) are dx = (dp, dtheta, dv, dw) in R^12, with dtheta a LEFT
(robot-frame) perturbation: R = so3_exp(dtheta) @ R_nominal.

Every function accepting a single vector also accepts a stack: shapes written ``(..., 3)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from retnav.errors import ConfigError, SimulationError

__all__ = [
    "STATE_DIM",
    "ERROR_DIM",
    "CONTROL_DIM",
    "hat",
    "vee",
    "so3_exp",
    "so3_log",
    "left_jacobian",
    "left_jacobian_inverse",
    "exp_and_left_jacobian",
    "TipState",
    "TipDynamics",
]

STATE_DIM = 18
"""Length of ``TipState.as_vector()``: p (3), R row-major (9), v (3), w (3)."""
ERROR_DIM = 12
"""Length of an error state dx = (dp, dtheta, dv, dw)."""
CONTROL_DIM = 6
"""Length of a control u = (a_v, a_w)."""

# Below this angle (rad) the Rodrigues coefficients switch to their Taylor series; the series
# are accurate to ~1e-16 relative there, while the closed forms lose digits to cancellation.
_SMALL_ANGLE = 1e-4


def hat(w: np.ndarray) -> np.ndarray:
    """Skew-symmetric cross-product matrix: ``hat(w) @ x == cross(w, x)``.

    Args:
        w: (..., 3) vector(s).

    Returns:
        (..., 3, 3) skew-symmetric matrices.
    """
    w = np.asarray(w, dtype=float)
    out = np.zeros(w.shape[:-1] + (3, 3))
    out[..., 0, 1] = -w[..., 2]
    out[..., 0, 2] = w[..., 1]
    out[..., 1, 0] = w[..., 2]
    out[..., 1, 2] = -w[..., 0]
    out[..., 2, 0] = -w[..., 1]
    out[..., 2, 1] = w[..., 0]
    return out


def vee(W: np.ndarray) -> np.ndarray:
    """Inverse of :func:`hat` on the skew part: (..., 3, 3) -> (..., 3)."""
    W = np.asarray(W, dtype=float)
    return 0.5 * np.stack(
        [W[..., 2, 1] - W[..., 1, 2], W[..., 0, 2] - W[..., 2, 0], W[..., 1, 0] - W[..., 0, 1]],
        axis=-1,
    )


def _exp_coeffs(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """a = sin(t)/t and b = (1 - cos t)/t^2, elementwise, with Taylor series near 0."""
    t2 = theta * theta
    small = theta < _SMALL_ANGLE
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, (1.0 - np.cos(safe)) / (safe * safe))
    return a, b


def so3_exp(phi: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (Rodrigues): exp(hat(phi)).

    Args:
        phi: (..., 3) rotation vector(s), rad, axis * angle.

    Returns:
        (..., 3, 3) rotation matrices.
    """
    phi = np.asarray(phi, dtype=float)
    if phi.shape == (3,):
        return _so3_exp_single(phi)
    theta = np.linalg.norm(phi, axis=-1)
    a, b = _exp_coeffs(theta)
    K = hat(phi)
    return np.eye(3) + a[..., None, None] * K + b[..., None, None] * (K @ K)


def _so3_exp_single(phi: np.ndarray) -> np.ndarray:
    """Scalar-math Rodrigues for one (3,) vector: ~5x faster than the stacked path."""
    x, y, z = float(phi[0]), float(phi[1]), float(phi[2])
    t2 = x * x + y * y + z * z
    if t2 < _SMALL_ANGLE * _SMALL_ANGLE:
        a = 1.0 - t2 / 6.0 + t2 * t2 / 120.0
        b = 0.5 - t2 / 24.0 + t2 * t2 / 720.0
    else:
        t = math.sqrt(t2)
        a = math.sin(t) / t
        b = (1.0 - math.cos(t)) / t2
    bxy, bxz, byz = b * x * y, b * x * z, b * y * z
    return np.array(
        [
            [1.0 - b * (y * y + z * z), bxy - a * z, bxz + a * y],
            [bxy + a * z, 1.0 - b * (x * x + z * z), byz - a * x],
            [bxz - a * y, byz + a * x, 1.0 - b * (x * x + y * y)],
        ]
    )


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector of a rotation matrix, the inverse of :func:`so3_exp` for angles < pi.

    Args:
        R: (..., 3, 3) rotation matrices (orthonormal, det +1; not re-checked).

    Returns:
        (..., 3) rotation vectors, rad, with angle in [0, pi].
    """
    R = np.asarray(R, dtype=float)
    if R.shape == (3, 3):
        out1 = _so3_log_single(R)
        if out1 is not None:
            return out1
    cos_t = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) * 0.5, -1.0, 1.0)
    theta = np.arccos(cos_t)
    skew = vee(R)  # = sin(theta) * axis
    small = theta < _SMALL_ANGLE
    near_pi = theta > math.pi - 1e-3
    sin_t = np.sin(theta)
    scale = np.where(small, 1.0 + theta * theta / 6.0, theta / np.where(small, 1.0, sin_t))
    out = scale[..., None] * skew
    if np.any(near_pi):
        # sin(theta) -> 0 near pi makes the skew part useless; take the axis from the
        # symmetric part, R + I = 2 cos^2(theta/2) I + 2 sin^2(theta/2) a a^T ... up to sign,
        # and fix the sign with the (small but informative) skew part.
        Rp = R[near_pi]
        th = theta[near_pi]
        B = (Rp + np.swapaxes(Rp, -1, -2)) * 0.5 - np.cos(th)[..., None, None] * np.eye(3)
        col = np.argmax(np.abs(np.diagonal(B, axis1=-2, axis2=-1)), axis=-1)
        axis = np.take_along_axis(B, col[..., None, None].repeat(3, axis=-1), axis=-2)[..., 0, :]
        axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
        sk = skew[near_pi]
        sign = np.where(np.sum(axis * sk, axis=-1) < 0.0, -1.0, 1.0)
        out[near_pi] = (sign * th)[..., None] * axis
    return out


def _so3_log_single(R: np.ndarray) -> np.ndarray | None:
    """Scalar-math log of one rotation away from pi (None near pi: use the stacked path)."""
    r = R.tolist()
    sx = 0.5 * (r[2][1] - r[1][2])
    sy = 0.5 * (r[0][2] - r[2][0])
    sz = 0.5 * (r[1][0] - r[0][1])
    c = 0.5 * (r[0][0] + r[1][1] + r[2][2] - 1.0)
    s = math.sqrt(sx * sx + sy * sy + sz * sz)
    theta = math.atan2(s, c)
    if theta > math.pi - 1e-3:
        return None
    if theta < _SMALL_ANGLE:
        scale = 1.0 + theta * theta / 6.0
    else:
        scale = theta / s
    return np.array([scale * sx, scale * sy, scale * sz])


def left_jacobian(phi: np.ndarray) -> np.ndarray:
    """Left Jacobian of SO(3): exp(phi + d) ~= exp(J_l(phi) d) exp(phi) for small d.

    J_l(phi) = I + (1 - cos t)/t^2 hat(phi) + (t - sin t)/t^3 hat(phi)^2, t = |phi|.

    Args:
        phi: (..., 3) rotation vector(s), rad.

    Returns:
        (..., 3, 3) Jacobians (dimensionless).
    """
    phi = np.asarray(phi, dtype=float)
    theta = np.linalg.norm(phi, axis=-1)
    t2 = theta * theta
    small = theta < _SMALL_ANGLE
    safe = np.where(small, 1.0, theta)
    b = np.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, (1.0 - np.cos(safe)) / (safe * safe))
    c = np.where(
        small, 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0, (safe - np.sin(safe)) / (safe**3)
    )
    K = hat(phi)
    return np.eye(3) + b[..., None, None] * K + c[..., None, None] * (K @ K)


def left_jacobian_inverse(phi: np.ndarray) -> np.ndarray:
    """Inverse of :func:`left_jacobian`: (..., 3) rad -> (..., 3, 3).

    J_l^-1 = I - hat/2 + (1/t^2 - (1 + cos t)/(2 t sin t)) hat^2, valid for t < 2 pi.
    """
    phi = np.asarray(phi, dtype=float)
    theta = np.linalg.norm(phi, axis=-1)
    t2 = theta * theta
    small = theta < 1e-3
    safe = np.where(small, 1.0, theta)
    d = np.where(
        small,
        1.0 / 12.0 + t2 / 720.0 + t2 * t2 / 30240.0,
        1.0 / (safe * safe) - (1.0 + np.cos(safe)) / (2.0 * safe * np.sin(safe)),
    )
    K = hat(phi)
    return np.eye(3) - 0.5 * K + d[..., None, None] * (K @ K)


# hat(phi).ravel() == phi @ _HAT9 (row-major: entries 1, 2, 3, 5, 6, 7 are -z, y, z, -x, -y, x)
_HAT9 = np.zeros((3, 9))
_HAT9[2, 1], _HAT9[1, 2], _HAT9[2, 3] = -1.0, 1.0, 1.0
_HAT9[0, 5], _HAT9[1, 6], _HAT9[0, 7] = -1.0, -1.0, 1.0


def exp_and_left_jacobian(phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """so3_exp(phi) and left_jacobian(phi) together, for a stack of rotation vectors.

    Uses hat(phi)^2 = phi phi^T - t^2 I (t = |phi|), so both are combinations of I, K =
    hat(phi) and phi phi^T: R = (1 - b t^2) I + a K + b phi phi^T and
    J = (1 - c t^2) I + b K + c phi phi^T, with a = sin t / t, b = (1 - cos t) / t^2 and
    c = (t - sin t) / t^3.

    Args:
        phi: (T, 3) rotation vectors, rad.

    Returns:
        (T, 3, 3) rotations and (T, 3, 3) left Jacobians.
    """
    phi = np.asarray(phi, dtype=float)
    T = phi.shape[0]
    t2 = np.einsum("ti,ti->t", phi, phi)
    # branch-free coefficients: a = sin t / t and b = (1 - cos t) / t^2 = (sin(t/2) / t)^2 / 2
    # are accurate for every t; c = (1 - a) / t^2 loses relative accuracy as t -> 0, but only
    # c t^2 enters J, and its absolute error stays at round-off (c is irrelevant at t = 0)
    y = np.maximum(np.sqrt(t2), 1e-100)
    a = np.sin(y) / y
    sh = np.sin(0.5 * y) / y
    b = 2.0 * sh * sh
    c = (1.0 - a) / (y * y)
    outer = np.matmul(phi[:, :, None], phi[:, None, :]).reshape(T, 9)
    K = phi @ _HAT9
    R = b[:, None] * outer
    R += a[:, None] * K
    R[:, ::4] += (1.0 - b * t2)[:, None]
    J = c[:, None] * outer
    J += b[:, None] * K
    J[:, ::4] += (1.0 - c * t2)[:, None]
    return R.reshape(T, 3, 3), J.reshape(T, 3, 3)


@dataclass(frozen=True)
class TipState:
    """Tool-tip state, robot frame.

    Attributes:
        p: (3,) tip position, mm.
        R: (3, 3) tool orientation; ``R[:, 2]`` is the shaft axis, handle -> tip.
        v: (3,) linear velocity of the tip, mm/s.
        w: (3,) angular velocity, rad/s.
    """

    p: np.ndarray
    R: np.ndarray
    v: np.ndarray
    w: np.ndarray

    def __post_init__(self) -> None:
        for name, shape in (("p", (3,)), ("R", (3, 3)), ("v", (3,)), ("w", (3,))):
            arr = np.asarray(getattr(self, name), dtype=float)
            if arr.shape != shape:
                raise SimulationError(f"TipState.{name} has shape {arr.shape}; expected {shape}")
            object.__setattr__(self, name, arr)

    @property
    def axis(self) -> np.ndarray:
        """(3,) unit shaft axis ``R[:, 2]``, pointing from the handle toward the tip."""
        return self.R[:, 2]

    def as_vector(self) -> np.ndarray:
        """(18,) ``[p, R.ravel() (row-major), v, w]``."""
        return np.concatenate([self.p, self.R.ravel(), self.v, self.w])

    @classmethod
    def from_vector(cls, x: np.ndarray) -> TipState:
        """Inverse of :meth:`as_vector`: x (18,) -> TipState."""
        x = np.asarray(x, dtype=float)
        if x.shape != (STATE_DIM,):
            raise SimulationError(f"state vector has shape {x.shape}; expected ({STATE_DIM},)")
        return cls(
            p=x[0:3].copy(), R=x[3:12].reshape(3, 3).copy(), v=x[12:15].copy(), w=x[15:18].copy()
        )

    def is_finite(self) -> bool:
        """True when every entry of p, R, v, w is finite."""
        return bool(
            np.isfinite(self.p).all()
            and np.isfinite(self.R).all()
            and np.isfinite(self.v).all()
            and np.isfinite(self.w).all()
        )


class TipDynamics:
    """Zero-order-hold double-integrator kinematics of the tool tip on R^3 x SO(3).

    Over one step of length ``dt`` with constant u = (a_v, a_w):
        v' = v + dt a_v;   p' = p + dt v + dt^2/2 a_v
        w' = w + dt a_w;   R' = so3_exp(dt w + dt^2/2 a_w) @ R

    Args:
        dt: step length, s (> 0, finite).
    """

    def __init__(self, dt: float) -> None:
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0.0):
            raise ConfigError("dt", dt, "a positive finite number of seconds")
        self.dt = float(dt)

    def step(self, x: TipState, u: np.ndarray) -> TipState:
        """One step: x (TipState), u (6,) [mm/s^2, rad/s^2] robot frame -> next TipState."""
        u = np.asarray(u, dtype=float)
        if u.shape != (CONTROL_DIM,):
            raise SimulationError(f"control has shape {u.shape}; expected ({CONTROL_DIM},)")
        dt = self.dt
        h = 0.5 * dt * dt
        av, aw = u[:3], u[3:]
        return TipState(
            p=x.p + dt * x.v + h * av,
            R=so3_exp(dt * x.w + h * aw) @ x.R,
            v=x.v + dt * av,
            w=x.w + dt * aw,
        )

    def jacobians(self, x: TipState, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Linearisation on the error state dx = (dp, dtheta, dv, dw), left dtheta.

        Args:
            x: linearisation state.
            u: (6,) control [mm/s^2, rad/s^2].

        Returns:
            A (12, 12) = d dx' / d dx and B (12, 6) = d dx' / du.
        """
        A, B = self.jacobians_batch(x.w[None], np.asarray(u, dtype=float)[None])
        return A[0], B[0]

    def jacobians_batch(
        self,
        w: np.ndarray,
        u: np.ndarray,
        rotation_terms: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Jacobians at T knots at once (only w and u matter).

        With phi = dt w + dt^2/2 a_w: d dtheta'/d dtheta = exp(phi) (a left perturbation is
        carried through the left multiplication by the adjoint of exp(phi)), and
        d dtheta'/d phi = J_l(phi).

        Args:
            w: (T, 3) angular velocities, rad/s.
            u: (T, 6) controls.
            rotation_terms: optional precomputed ``exp_and_left_jacobian(phi)`` ((T, 3, 3)
                each), e.g. kept from a rollout; computed here when None.

        Returns:
            A (T, 12, 12), B (T, 12, 6).
        """
        dt = self.dt
        h = 0.5 * dt * dt
        T = w.shape[0]
        if rotation_terms is None:
            Rphi, Jl = exp_and_left_jacobian(dt * w + h * u[:, 3:])
        else:
            Rphi, Jl = rotation_terms
        A0, B0 = self._templates(T)
        A = A0.copy()
        B = B0.copy()
        A[:, 3:6, 3:6] = Rphi
        A[:, 3:6, 9:12] = dt * Jl
        B[:, 3:6, 3:6] = h * Jl
        return A, B

    def _templates(self, T: int) -> tuple[np.ndarray, np.ndarray]:
        """Cached constant parts of A and B for T knots (copied before filling)."""
        cache = getattr(self, "_tmpl", None)
        if cache is not None and cache[0].shape[0] == T:
            return cache
        dt = self.dt
        h = 0.5 * dt * dt
        eye = np.eye(3)
        A = np.zeros((T, 12, 12))
        A[:, 0:3, 0:3] = eye
        A[:, 0:3, 6:9] = dt * eye
        A[:, 6:9, 6:9] = eye
        A[:, 9:12, 9:12] = eye
        B = np.zeros((T, 12, 6))
        B[:, 0:3, 0:3] = h * eye
        B[:, 6:9, 0:3] = dt * eye
        B[:, 9:12, 3:6] = dt * eye
        self._tmpl = (A, B)
        return A, B

    def rollout(self, x0: TipState, us: np.ndarray) -> list[TipState]:
        """States x_0..x_T under controls us (T, 6); returns T+1 TipStates."""
        xs = [x0]
        for u in np.asarray(us, dtype=float):
            xs.append(self.step(xs[-1], u))
        return xs
