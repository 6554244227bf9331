"""Constraints of the navigation problem: scleral (RCM) equality and retina inequality.

RCM (paper eq. "scleral constraint"): (I - v_o v_o^T)(p_s - p) = 0 with v_o = R[:, 2] the
shaft axis: the incision point p_s lies on the shaft line. Since I - v_o v_o^T = e_1 e_1^T +
e_2 e_2^T with e_1, e_2 = R[:, 0], R[:, 1], the constraint is equivalent to the two equations
h = [e_1 . (p_s - p), e_2 . (p_s - p)] = 0 with |h| = |(I - v_o v_o^T)(p_s - p)|; two full-rank
rows instead of three of rank two is what lets DDP eliminate them exactly.

Retina: any object with the :class:`ChanceConstraintLike` methods (value <= 0 is safe), such
as ``retnav.geometry.chance.ChanceConstraint`` or the deterministic
:class:`EllipsoidLevelConstraint` below.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from retnav.errors import ConfigError, GeometryError

__all__ = [
    "ChanceConstraintLike",
    "EllipsoidLevelConstraint",
    "lift_to_feasible",
    "rcm_residual",
    "rcm_jacobian",
    "rcm_error_mm",
]


@runtime_checkable
class ChanceConstraintLike(Protocol):
    """A scalar inequality g(p) <= 0 on the tip position, evaluated for many points at once.

    Methods take p: (T, 3) mm, robot frame; value -> (T,), gradient -> (T, 3) per mm,
    hessian -> (T, 3, 3) per mm^2 (positive semi-definite, Gauss-Newton is fine).
    """

    def value(self, p: np.ndarray) -> np.ndarray:
        """(T,) constraint values, <= 0 safe."""
        ...

    def gradient(self, p: np.ndarray) -> np.ndarray:
        """(T, 3) gradients."""
        ...

    def hessian(self, p: np.ndarray) -> np.ndarray:
        """(T, 3, 3) PSD Hessians."""
        ...

    def value_and_gradient(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Both at once."""
        ...


class EllipsoidLevelConstraint:
    """Deterministic retina stand-in: g(p) = (p - c)^T L L^T (p - c) - 1 <= 0 (inside = safe).

    The eye interior is the inside of the ellipsoid (x - c)^T L L^T (x - c) = 1, so the tip is
    safe inside. Exact gradient 2 M (p - c) and Hessian 2 M, M = L L^T.

    Args:
        center: (3,) mm, robot frame.
        L: (3, 3) mm^-1, any factor with L L^T positive definite.
    """

    def __init__(self, center: np.ndarray, L: np.ndarray) -> None:
        self.center = np.asarray(center, dtype=float).reshape(3)
        self.L = np.asarray(L, dtype=float).reshape(3, 3)
        self.M = self.L @ self.L.T
        if not np.all(np.isfinite(self.M)) or np.min(np.linalg.eigvalsh(self.M)) <= 0:
            raise GeometryError(f"L L^T must be positive definite; got L={self.L.tolist()}")

    @classmethod
    def sphere(cls, center: np.ndarray, radius_mm: float) -> EllipsoidLevelConstraint:
        """A sphere of radius_mm (> 0) about center (3,) mm."""
        if not (np.isfinite(radius_mm) and radius_mm > 0):
            raise ConfigError("radius_mm", radius_mm, "a positive finite radius in mm")
        return cls(center, np.eye(3) / radius_mm)

    def value(self, p: np.ndarray) -> np.ndarray:
        """(T,) level minus one for p (T, 3) mm."""
        d = np.atleast_2d(p) - self.center
        return np.einsum("ti,ij,tj->t", d, self.M, d) - 1.0

    def gradient(self, p: np.ndarray) -> np.ndarray:
        """(T, 3) = 2 M (p - c), per mm."""
        return 2.0 * (np.atleast_2d(p) - self.center) @ self.M

    def hessian(self, p: np.ndarray) -> np.ndarray:
        """(T, 3, 3) = 2 M, per mm^2."""
        return np.broadcast_to(2.0 * self.M, (np.atleast_2d(p).shape[0], 3, 3)).copy()

    def value_and_gradient(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Both at once, sharing p - c."""
        d = np.atleast_2d(p) - self.center
        Md = d @ self.M
        return np.einsum("ti,ti->t", d, Md) - 1.0, 2.0 * Md


def rcm_residual(P: np.ndarray, R: np.ndarray, p_s: np.ndarray) -> np.ndarray:
    """RCM residual in the tool's transverse frame.

    Args:
        P: (T, 3) tip positions, mm, robot frame.
        R: (T, 3, 3) tool orientations.
        p_s: (3,) incision point, mm.

    Returns:
        (T, 2) h = [R[:,0] . (p_s - p), R[:,1] . (p_s - p)], mm; |h| is the distance of p_s
        from the shaft line.
    """
    d = p_s - P
    return (R[:, :, :2] * d[:, :, None]).sum(axis=1)


def rcm_jacobian(P: np.ndarray, R: np.ndarray, p_s: np.ndarray) -> np.ndarray:
    """Jacobian of :func:`rcm_residual` on the error state (dp, dtheta, dv, dw).

    With a left perturbation R -> exp(dtheta) R, e_i -> e_i + dtheta x e_i, so
    d h_i = -e_i . dp + (e_i x (p_s - p)) . dtheta.

    Returns:
        (T, 2, 12); the velocity columns are zero.
    """
    T = P.shape[0]
    d = p_s - P
    E = R[:, :, :2]  # (T, 3, 2) columns e_1, e_2
    # e_i x d = -hat(d) e_i for both columns in one batched product
    Dh = np.zeros((T, 3, 3))
    Dh[:, 0, 1], Dh[:, 0, 2], Dh[:, 1, 2] = d[:, 2], -d[:, 1], d[:, 0]
    Dh[:, 1, 0], Dh[:, 2, 0], Dh[:, 2, 1] = -d[:, 2], d[:, 1], -d[:, 0]
    H = np.zeros((T, 2, 12))
    H[:, :, 0:3] = -np.swapaxes(E, 1, 2)
    H[:, :, 3:6] = np.swapaxes(Dh @ E, 1, 2)
    return H


def rcm_error_mm(P: np.ndarray, R: np.ndarray, p_s: np.ndarray) -> np.ndarray:
    """(T,) |(I - a a^T)(p_s - p)| with a = R[:, 2], mm: the paper's residual, directly."""
    a = R[:, :, 2]
    d = p_s - P
    perp = d - np.sum(d * a, axis=1, keepdims=True) * a
    return np.linalg.norm(perp, axis=1)


def lift_to_feasible(chance: ChanceConstraintLike, point: np.ndarray, margin_mm: float = 0.01,
                     max_lift_mm: float = 3.0, tol_mm: float = 1e-3) -> tuple[np.ndarray, float]:
    """The lowest point above ``point`` (3,) mm, robot frame, that the retina constraint
    allows (g <= 0), plus ``margin_mm``; the point itself where it is allowed.

    The constraint keeps the tip inside the eye with probability alpha, so it grows
    downward; the boundary is found by bisection to ``tol_mm``. Returns (p + h e_z, h mm);
    h = 0 where the point is allowed, and ``max_lift_mm`` where nothing below that is.
    """
    p = np.asarray(point, dtype=float)
    up = np.array([0.0, 0.0, 1.0])

    def ok(h: float) -> bool:
        return float(np.asarray(chance.value((p + h * up)[None]))[0]) <= 0.0

    if ok(0.0):
        return p, 0.0
    lo, hi = 0.0, max_lift_mm
    if not ok(hi):
        return p + hi * up, hi
    while hi - lo > tol_mm:
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if ok(mid) else (mid, hi)
    h = min(hi + margin_mm, max_lift_mm)
    return p + h * up, h
