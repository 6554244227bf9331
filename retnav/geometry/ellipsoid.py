"""Ellipsoids and the regularised, weighted ellipsoid fit of the local retina.

An ellipsoid is stored as its centre ``c`` and the lower-triangular Cholesky factor ``L`` of
its shape matrix, the surface being ``(x - c)^T L L^T (x - c) = 1`` (the paper's form).  The
nine numbers ``theta = (c, S)``, with ``S`` the six lower-triangular entries of ``L`` in the
order ``(L00, L10, L11, L20, L21, L22)``, are the uncertain parameters of the chance
constraint.

Two fits are provided (see ``docs/geometry.md``):

* ``method="algebraic"`` -- the paper's weighted Li-Griffiths fit: minimise
  ``v^T D W D^T v`` subject to ``kJ - I^2 = 1`` through a generalised eigenproblem, with the
  prior sphere ``(x0, y0, z0, r0)`` entering as a regulariser ``3 lam v^T R v`` where ``R``
  is the mean of ``X X^T`` over the prior sphere (the algebraic residual of the candidate
  quadric on the prior sphere; it vanishes exactly for the prior sphere).
* ``method="geometric"`` (the default) -- a MAP estimate: Levenberg-Marquardt on the radial
  point-to-surface distances in mm, weighted 1/sigma^2, with the prior as a Gaussian
  penalty in mm; it starts from the prior sphere (with a prior) or from the algebraic fit
  (without).  On the paper's hard case (200 points on a 1.5 x 2.0 mm patch) the algebraic
  residual is a poor proxy of distance: the refined fit is ~25 % more accurate over the
  3 x 3 mm neighbourhood, and the prior's strength has a meaning in mm.

All lengths are millimetres; points are in whatever frame the caller uses (the robot frame
in retnav) and the result is in that same frame.
"""

from __future__ import annotations

import math
import operator
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np
from scipy.linalg import lapack

from retnav.errors import ConfigError, GeometryError

__all__ = [
    "DEFAULT_LAM",
    "DEFAULT_LAM_ALGEBRAIC",
    "TRIL_I",
    "TRIL_J",
    "Ellipsoid",
    "FitMethod",
    "ellipsoid_from_quadric",
    "fit_ellipsoid",
    "li_griffiths_constraint",
    "prior_sphere_moments",
    "quadric_design",
]

#: Row and column of each entry of ``S`` in ``L``: (L00, L10, L11, L20, L21, L22).
TRIL_I = np.array([0, 1, 1, 2, 2, 2])
TRIL_J = np.array([0, 0, 1, 0, 1, 2])
_DIAG_IN_S = np.array([0, 2, 5])

#: Default regularisation gain of the geometric (default) fit with a prior, mm^-2: an inverse
#: prior variance of the centre and of the radii of 0.5 mm standard deviation, the spread of
#: the anatomical prior.  The accuracy on the paper's case is flat for lam in 2..16 mm^-2;
#: see ``docs/geometry.md``.
DEFAULT_LAM = 4.0
#: Default gain of the paper's algebraic fit (same units; the algebraic residual over-weights
#: the data relative to distances, so it needs a stronger prior; tuned on the paper's case).
DEFAULT_LAM_ALGEBRAIC = 32.0

#: Minimum number of points: a quadric has 9 degrees of freedom, one more gives redundancy.
MIN_POINTS = 10
#: Points whose second (third) singular value is under this times the largest lie on a line
#: (plane): the scatter matrix resolves a singular value only to ~sqrt(eps) of the largest.
DEGENERATE_REL_SV = 1e-6

FitMethod = str  # "default" | "geometric" | "algebraic"
_METHODS = ("default", "geometric", "algebraic")

_DPOSV = lapack.dposv

# Li-Griffiths' k: 4 guarantees an ellipsoid whenever kJ - I^2 > 0.
_K_DEFAULT = 4.0


def _as_float_array(name: str, value: Any, shape: tuple[int | None, ...]) -> np.ndarray:
    """Convert ``value`` to a finite float64 array of the given shape (None = any length)."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise GeometryError(
            f"{name} must be a numeric array of shape {shape}, got {value!r}"
        ) from exc
    if arr.ndim != len(shape) or any(
        s is not None and a != s for a, s in zip(arr.shape, shape, strict=True)
    ):
        raise GeometryError(f"{name} must have shape {shape}, got {arr.shape}")
    # A finite sum proves every entry finite (one cheap reduction on the common path).
    if not np.isfinite(arr.sum()) and not np.isfinite(arr).all():
        bad = np.argwhere(~np.isfinite(arr))[:3].tolist()
        raise GeometryError(
            f"{name} contains NaN or inf (first at index {bad}); expected finite values"
        )
    return arr


# ----------------------------------------------------------------------------------------
# The Ellipsoid
# ----------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Ellipsoid:
    """An ellipsoid ``(x - center)^T L L^T (x - center) = 1``.

    Attributes:
        center: (3,) mm, the frame of the points it was fitted to (robot frame in retnav).
        L: (3, 3) mm^-1, lower-triangular with a positive diagonal.  Columns of a Cholesky
            factor may be sign-flipped without changing ``L L^T``; the constructor
            normalises them so that the diagonal is positive (unique factor).
    """

    center: np.ndarray
    L: np.ndarray

    def __post_init__(self) -> None:
        c = _as_float_array("Ellipsoid.center", self.center, (3,)).copy()
        L = _as_float_array("Ellipsoid.L", self.L, (3, 3)).copy()
        d = L.diagonal()
        scale = float(np.abs(L).max())
        if scale == 0.0:
            raise GeometryError("Ellipsoid.L is all zeros; expected a nonsingular factor")
        upper = max(abs(L[0, 1]), abs(L[0, 2]), abs(L[1, 2]))
        if upper > 1e-12 * scale:
            raise GeometryError(
                f"Ellipsoid.L must be lower-triangular, got upper entries up "
                f"to {upper:.3g}: {L.tolist()}"
            )
        if float(np.abs(d).min()) <= 1e-12 * scale:
            raise GeometryError(
                f"Ellipsoid.L is singular (diagonal {d.tolist()}); "
                "expected a positive diagonal: the quadric is not an ellipsoid"
            )
        L[0, 1] = L[0, 2] = L[1, 2] = 0.0
        if d.min() < 0:
            L *= np.sign(d)[None, :]
        c.setflags(write=False)
        L.setflags(write=False)
        object.__setattr__(self, "center", c)
        object.__setattr__(self, "L", L)

    # -- constructors ---------------------------------------------------------------------
    @classmethod
    def from_matrix(cls, center: np.ndarray, M: np.ndarray) -> Ellipsoid:
        """Ellipsoid ``(x-c)^T M (x-c) = 1`` from a symmetric positive definite ``M``.

        Args:
            center: (3,) mm.
            M: (3, 3) mm^-2, symmetric positive definite.
        Raises:
            GeometryError: if ``M`` is not finite, symmetric or positive definite.
        """
        M = _as_float_array("M", M, (3, 3))
        M = 0.5 * (M + M.T)
        try:
            L = np.linalg.cholesky(M)
        except np.linalg.LinAlgError as exc:
            raise GeometryError(
                f"shape matrix is not positive definite (eigenvalues "
                f"{np.linalg.eigvalsh(M).tolist()}): not an ellipsoid"
            ) from exc
        return cls(center, L)

    @classmethod
    def from_axes(
        cls, center: np.ndarray, semi_axes: np.ndarray, rotation: np.ndarray | None = None
    ) -> Ellipsoid:
        """Ellipsoid with the given semi-axes along the columns of ``rotation``.

        Args:
            center: (3,) mm.
            semi_axes: (3,) mm, positive.
            rotation: (3, 3) orthonormal; column k is the direction of semi-axis k.
                Identity when None.
        """
        a = _as_float_array("semi_axes", semi_axes, (3,))
        if np.any(a <= 0):
            raise GeometryError(f"semi_axes must be positive mm, got {a.tolist()}")
        R = np.eye(3) if rotation is None else _as_float_array("rotation", rotation, (3, 3))
        if np.abs(R.T @ R - np.eye(3)).max() > 1e-9:
            raise GeometryError(f"rotation must be orthonormal, got {R.tolist()}")
        return cls.from_matrix(center, (R / a**2) @ R.T)

    @classmethod
    def from_S(cls, center: np.ndarray, S: np.ndarray) -> Ellipsoid:
        """Ellipsoid from its centre (3,) mm and ``S`` (6,) mm^-1, the entries of ``L``.

        ``S`` is ordered (L00, L10, L11, L20, L21, L22).
        """
        S = _as_float_array("S", S, (6,))
        L = np.zeros((3, 3))
        L[TRIL_I, TRIL_J] = S
        return cls(center, L)

    @classmethod
    def from_theta(cls, theta: np.ndarray) -> Ellipsoid:
        """Ellipsoid from ``theta`` (9,) = (center mm, S mm^-1)."""
        theta = _as_float_array("theta", theta, (9,))
        return cls.from_S(theta[:3], theta[3:])

    @classmethod
    def sphere(cls, center: np.ndarray, radius: float) -> Ellipsoid:
        """Sphere of ``radius`` mm (> 0) about ``center`` (3,) mm."""
        if not np.isfinite(radius) or radius <= 0:
            raise GeometryError(f"radius must be a positive finite mm value, got {radius!r}")
        return cls(center, np.eye(3) / float(radius))

    # -- parameters -----------------------------------------------------------------------
    @property
    def S(self) -> np.ndarray:
        """(6,) mm^-1: (L00, L10, L11, L20, L21, L22)."""
        return self.L[TRIL_I, TRIL_J]

    @property
    def theta(self) -> np.ndarray:
        """(9,) the chance constraint's parameter vector (center mm, S mm^-1)."""
        return np.concatenate([self.center, self.S])

    @cached_property
    def M(self) -> np.ndarray:
        """(3, 3) mm^-2: the shape matrix ``L L^T``."""
        M = self.L @ self.L.T
        M.setflags(write=False)
        return M

    @cached_property
    def _eig(self) -> tuple[np.ndarray, np.ndarray]:
        mu, R = np.linalg.eigh(self.M)  # ascending mu = descending semi-axes
        order = np.argsort(mu)[::-1]  # ascending semi-axes
        mu, R = mu[order], R[:, order]
        if np.linalg.det(R) < 0:
            R[:, 2] = -R[:, 2]
        a = 1.0 / np.sqrt(mu)
        a.setflags(write=False)
        R.setflags(write=False)
        return a, R

    @property
    def semi_axes(self) -> np.ndarray:
        """(3,) mm, ascending."""
        return self._eig[0]

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) proper rotation; column k is the direction of ``semi_axes[k]``."""
        return self._eig[1]

    # -- evaluation -----------------------------------------------------------------------
    def _points(self, points: np.ndarray) -> tuple[np.ndarray, bool]:
        p = np.asarray(points, dtype=np.float64)
        single = p.ndim == 1
        p2 = p.reshape(1, -1) if single else p
        if p2.ndim != 2 or p2.shape[1] != 3:
            raise GeometryError(f"points must have shape (3,) or (N, 3), got {p.shape}")
        if not np.all(np.isfinite(p2)):
            raise GeometryError("points contain NaN or inf; expected finite mm coordinates")
        return p2, single

    def level(self, points: np.ndarray) -> np.ndarray:
        """Quadratic form ``(x-c)^T L L^T (x-c)``: < 1 inside, 1 on, > 1 outside.

        Args:
            points: (N, 3) or (3,) mm.
        Returns:
            (N,) or () dimensionless.
        """
        p, single = self._points(points)
        w = (p - self.center) @ self.L
        out = np.einsum("ij,ij->i", w, w)
        return out[0] if single else out

    def contains(self, points: np.ndarray) -> np.ndarray:
        """(N,) bool: points strictly inside (``level < 1``)."""
        return self.level(points) < 1.0

    def _rays(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
        """Offsets ``e = p - c`` (N, 3) mm of points (N, 3) or (3,) mm, ``F = |L^T e|^2`` (N,)
        (the level, > 0), and whether a single point was given.  Raises at the centre."""
        p, single = self._points(points)
        e = p - self.center
        w = e @ self.L
        F = np.einsum("ij,ij->i", w, w)
        if np.any(F <= 0):
            raise GeometryError(
                f"points {p[F <= 0][:3].tolist()} coincide with the centre "
                f"{self.center.tolist()}: the radial direction is undefined"
            )
        return e, F, single

    def radial_length(self, points: np.ndarray) -> np.ndarray:
        """The paper's ``l(t)``: distance from the centre to the surface along the ray
        through each point.

        Args:
            points: (N, 3) or (3,) mm; none may coincide with the centre.
        Returns:
            (N,) or () mm.
        Raises:
            GeometryError: a point at the centre (the ray is undefined).
        """
        e, F, single = self._rays(points)
        out = np.linalg.norm(e, axis=1) / np.sqrt(F)
        return out[0] if single else out

    def project(self, points: np.ndarray) -> np.ndarray:
        """The paper's ``p_proj``: radial projection of points onto the surface.

        Args:
            points: (N, 3) or (3,) mm; none may coincide with the centre.
        Returns:
            (N, 3) or (3,) mm, on the surface, on the ray from the centre through each point.
        """
        e, F, single = self._rays(points)
        out = self.center + e / np.sqrt(F)[:, None]
        return out[0] if single else out

    def surface_z(self, xy: np.ndarray, sheet: str = "lower") -> np.ndarray:
        """Height of the surface above each (x, y), along the frame's z axis.

        In retnav the camera looks down robot -z, so the retina is the lower sheet.

        Args:
            xy: (K, 2) mm.
            sheet: "lower" or "upper".
        Returns:
            (K,) mm.
        Raises:
            GeometryError: an (x, y) outside the ellipsoid's footprint (no intersection).
        """
        if sheet not in ("lower", "upper"):
            raise ConfigError("sheet", sheet, '"lower" or "upper"')
        q = _as_float_array("xy", xy, (None, 2))
        M = self.M
        d = q - self.center[:2]
        beta = d @ M[:2, 2]
        gamma = np.einsum("ij,jk,ik->i", d, M[:2, :2], d) - 1.0
        disc = beta * beta - M[2, 2] * gamma
        if np.any(disc < 0):
            raise GeometryError(
                f"xy {q[disc < 0][:3].tolist()} lie outside the footprint of "
                "the ellipsoid: no surface above or below them"
            )
        root = np.sqrt(disc)
        dz = (-beta - root) / M[2, 2] if sheet == "lower" else (-beta + root) / M[2, 2]
        return self.center[2] + dz

    def __repr__(self) -> str:
        return (
            f"Ellipsoid(center={np.round(self.center, 4).tolist()}, "
            f"semi_axes={np.round(self.semi_axes, 4).tolist()})"
        )


# ----------------------------------------------------------------------------------------
# The algebraic (Li-Griffiths) fit
# ----------------------------------------------------------------------------------------


def quadric_design(points: np.ndarray) -> np.ndarray:
    """The paper's ``X_i`` rows: (x^2, y^2, z^2, 2yz, 2xz, 2xy, 2x, 2y, 2z, 1).

    Args:
        points: (N, 3).
    Returns:
        (N, 10) so that ``X @ v`` is the quadric ``ax^2+by^2+cz^2+2fyz+2gxz+2hxy+2px+2qy+2rz+d``
        for ``v = (a, b, c, f, g, h, p, q, r, d)``.
    """
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    one = np.ones_like(x)
    return np.stack(
        [x * x, y * y, z * z, 2 * y * z, 2 * x * z, 2 * x * y, 2 * x, 2 * y, 2 * z, one], axis=1
    )


def li_griffiths_constraint(k: float = _K_DEFAULT) -> np.ndarray:
    """Constraint matrix ``C`` (10, 10) with ``v^T C v = k J - I^2``.

    ``I = a + b + c`` and ``J = ab + bc + ac - f^2 - g^2 - h^2`` (the paper's definitions), so
    ``kJ - I^2 = -(a^2+b^2+c^2) + (k-2)(ab+bc+ac) - k(f^2+g^2+h^2)``: the diagonal of the
    upper 3x3 block is -1 (from ``-I^2``), not 0 as when only ``kJ`` is encoded.
    """
    if not np.isfinite(k) or k <= 0:
        raise ConfigError("k", k, "a positive number (Li-Griffiths use 4)")
    C = np.zeros((10, 10))
    C[:3, :3] = (k - 2.0) / 2.0
    C[[0, 1, 2], [0, 1, 2]] = -1.0
    C[[3, 4, 5], [3, 4, 5]] = -k
    return C


def _sphere_moment(ex: int, ey: int, ez: int) -> float:
    """Mean of ``x^ex y^ey z^ez`` over the unit sphere's surface."""
    if ex % 2 or ey % 2 or ez % 2:
        return 0.0

    def dfact(n: int) -> int:
        out = 1
        while n > 1:
            out *= n
            n -= 2
        return out

    return dfact(ex - 1) * dfact(ey - 1) * dfact(ez - 1) / dfact(ex + ey + ez + 1)


# Monomials of the design row X: coefficient and exponent (x, y, z).
_X_MONOMIALS = [
    (1, (2, 0, 0)),
    (1, (0, 2, 0)),
    (1, (0, 0, 2)),
    (2, (0, 1, 1)),
    (2, (1, 0, 1)),
    (2, (1, 1, 0)),
    (2, (1, 0, 0)),
    (2, (0, 1, 0)),
    (2, (0, 0, 1)),
    (1, (0, 0, 0)),
]


def prior_sphere_moments() -> np.ndarray:
    """``R`` (10, 10): the exact mean of ``X X^T`` over the unit sphere.

    In coordinates normalised by the prior sphere (``x' = (x - c0) / r0``), ``v^T R v`` is the
    mean squared algebraic residual of the quadric ``v`` on the prior sphere, zero exactly for
    ``v`` proportional to the unit sphere ``(1, 1, 1, 0, 0, 0, 0, 0, 0, -1)``.
    """
    R = np.empty((10, 10))
    for i, (ci, ei) in enumerate(_X_MONOMIALS):
        for j, (cj, ej) in enumerate(_X_MONOMIALS):
            R[i, j] = ci * cj * _sphere_moment(*(a + b for a, b in zip(ei, ej, strict=True)))
    return R


_R_SPHERE = prior_sphere_moments()


def ellipsoid_from_quadric(v: np.ndarray) -> Ellipsoid:
    """Ellipsoid of the quadric ``v = (a, b, c, f, g, h, p, q, r, d)`` (any scale, any sign).

    Args:
        v: (10,) coefficients in the paper's order (see ``quadric_design``).
    Raises:
        GeometryError: if the quadric is not a real, non-degenerate ellipsoid (a hyperboloid,
            a paraboloid or cylinder, an imaginary ellipsoid or a single point).
    """
    v = _as_float_array("quadric coefficients", v, (10,))
    a, b, c, f, g, h, p, q, r, d = v
    A = np.array([[a, h, g], [h, b, f], [g, f, c]])
    eig = np.linalg.eigvalsh(A)
    scale = np.abs(eig).max()
    if scale == 0 or not (np.all(eig > 1e-12 * scale) or np.all(eig < -1e-12 * scale)):
        raise GeometryError(
            f"quadric is not an ellipsoid: eigenvalues of its quadratic part "
            f"{eig.tolist()} are not all of one sign (a hyperboloid, paraboloid "
            "or cylinder)"
        )
    bvec = np.array([p, q, r])
    center = -np.linalg.solve(A, bvec)
    rho = float(center @ A @ center - d)
    if (
        rho == 0
        or np.sign(rho) != np.sign(eig[0])
        or abs(rho) < 1e-14 * scale * (1.0 + center @ center)
    ):
        raise GeometryError(
            f"quadric is an imaginary ellipsoid or a point "
            f"(c^T A c - d = {rho:.3g} with eigenvalues {eig.tolist()}): "
            "no real surface"
        )
    return Ellipsoid.from_matrix(center, A / rho)


def _normalisation(
    P: np.ndarray, w: np.ndarray, prior_center: np.ndarray | None, prior_radius: float | None
) -> tuple[np.ndarray, float]:
    """Origin and scale that make the problem O(1): the prior sphere if any, else the data."""
    if prior_center is not None and prior_radius is not None:
        return prior_center, float(prior_radius)
    m = (w @ P) / w.sum()
    s = float(np.sqrt((w @ np.sum((P - m) ** 2, axis=1)) / w.sum()))
    return m, s


#: Li-Griffiths' k values tried, from the guaranteed k = 4 up (a factor 4 each).
_K_SEARCH = tuple(_K_DEFAULT * 4.0**j for j in range(6))
_C1 = {k: li_griffiths_constraint(k)[:6, :6] for k in _K_SEARCH}
_C1_INV = {k: np.linalg.inv(c) for k, c in _C1.items()}


def _li_griffiths_solve(Mred: np.ndarray, k: float) -> np.ndarray | None:
    """Quadratic part (6,) minimising ``v^T Mred v`` subject to ``kJ - I^2 = 1``, or None."""
    if k in _C1:
        C1, C1_inv = _C1[k], _C1_INV[k]
    else:
        C1 = li_griffiths_constraint(k)[:6, :6]
        C1_inv = np.linalg.inv(C1)
    _, V = np.linalg.eig(C1_inv @ Mred)
    V = V.real
    cv = np.einsum("ij,ik,kj->j", V, C1, V)
    ok = cv > 0
    if not np.any(ok):
        return None
    # Among the admissible eigenvectors the minimiser of v^T M v / v^T C v is the one with the
    # smallest Rayleigh quotient (Li-Griffiths' unique positive eigenvalue; ~0 for exact data).
    ray = np.where(ok, np.einsum("ij,ik,kj->j", V, Mred, V) / np.where(ok, cv, 1.0), np.inf)
    return V[:, int(np.argmin(ray))]


def _is_real_ellipsoid(v: np.ndarray) -> bool:
    """Cheap test of what ``ellipsoid_from_quadric`` would accept."""
    a, b, c, f, g, h, p, q, r, d = v
    A = np.array([[a, h, g], [h, b, f], [g, f, c]])
    eig = np.linalg.eigvalsh(A)
    scale = np.abs(eig).max()
    if scale == 0 or not (np.all(eig > 1e-12 * scale) or np.all(eig < -1e-12 * scale)):
        return False
    center = -np.linalg.solve(A, np.array([p, q, r]))
    rho = float(center @ A @ center - d)
    return bool(
        np.sign(rho) == np.sign(eig[0]) and abs(rho) >= 1e-14 * scale * (1.0 + center @ center)
    )


def _algebraic_fit(
    P: np.ndarray,
    w: np.ndarray,
    prior_center: np.ndarray | None,
    prior_radius: float | None,
    lam: float,
    k: float | None = None,
) -> Ellipsoid:
    """The regularised weighted Li-Griffiths fit (see module docstring). Inputs validated.

    ``k = None`` follows Li and Griffiths: start at k = 4 (an ellipsoid is guaranteed, but only
    those with shortest semi-axis >= half the longest satisfy the constraint) and relax k by
    factors of 4 while the solution stays a real ellipsoid (up to k = 4^6), which recovers
    more elongated ellipsoids exactly.
    """
    origin, scale = _normalisation(P, w, prior_center, prior_radius)
    X = quadric_design((P - origin) / scale)
    Mdata = (X * w[:, None]).T @ X
    if lam > 0:
        # Both terms approximate (2/r0)^2 times squared distances in mm when v is normalised
        # like the unit sphere, so lam keeps roughly the meaning it has in the geometric fit:
        # lam * |centre offset|^2 + 3 lam * (radius offset)^2.
        Mdata = Mdata + 3.0 * lam * _R_SPHERE
    S12, S22 = Mdata[:6, 6:], Mdata[6:, 6:]
    try:
        T = -np.linalg.solve(S22, S12.T)  # linear part as a function of the quadratic part
    except np.linalg.LinAlgError as exc:
        raise GeometryError(
            "algebraic fit is singular: the points do not determine the "
            "linear part of the quadric (coplanar points?)"
        ) from exc
    Mred = Mdata[:6, :6] + S12 @ T
    ks = [float(k)] if k is not None else list(_K_SEARCH)
    best: np.ndarray | None = None
    for kk in ks:
        v1 = _li_griffiths_solve(Mred, kk)
        if v1 is None:
            break
        v = np.concatenate([v1, T @ v1])
        if not _is_real_ellipsoid(v):
            break
        best = v
    if best is None:
        raise GeometryError(
            f"Li-Griffiths fit (k = {ks[0]}) found no real ellipsoid through the points"
        )
    best = ellipsoid_from_quadric(best)
    return Ellipsoid(origin + scale * best.center, best.L / scale)


# ----------------------------------------------------------------------------------------
# The geometric (MAP) refinement, batched over replicates for the bootstrap
# ----------------------------------------------------------------------------------------


def _prior_terms(prior_center: np.ndarray, prior_radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Prior mean ``theta_p`` (9,) and diagonal precision scale ``d2`` (9,) for lam = 1.

    The penalty is ``lam * (|c - c0|^2 + ||Delta||_F^2)`` with ``Delta`` the symmetric matrix
    of radius deviations in mm, ``Delta = -r0^2 (E + E^T) / 2``, ``E = L - I / r0``: a sphere of
    radius ``r0 + dr`` costs ``3 lam dr^2``, any rotation of the same ellipsoid costs the same
    (to first order).  Diagonal entries of L weigh r0^4, off-diagonal ones r0^4 / 2.
    """
    r4 = prior_radius**4
    theta_p = np.concatenate([prior_center, np.array([1, 0, 1, 0, 0, 1]) / prior_radius])
    d2 = np.array([1.0, 1.0, 1.0, r4, r4 / 2, r4, r4 / 2, r4 / 2, r4])
    return theta_p, d2


def _residuals(theta: np.ndarray, P: np.ndarray, jac: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """Radial distances from points to the surfaces of ``theta``, and their Jacobian.

    ``r = |e| - l``, ``e = p - c``, ``l = |e| / sqrt(F)`` the radial length, ``F = |L^T e|^2``:
    the signed distance along the ray from the centre, positive outside.  Near the bottom of
    the eye the ray is within a few degrees of the surface normal.

    Args:
        theta: (..., 9) parameters (centre mm, S mm^-1): (9,) for one surface, (B, 9) for B.
        P: (N, 3) points shared by all surfaces, or (..., N, 3) one set per surface, mm.
        jac: also return the Jacobian.
    Returns:
        r (..., N) mm, and d r / d theta (..., N, 9) (mm per parameter unit; a transposed
        view of (..., 9, N) rows) or None.
    """
    L = np.zeros(theta.shape[:-1] + (3, 3))
    L[..., TRIL_I, TRIL_J] = theta[..., 3:]
    # Coordinates run along rows (3, N): the elementwise work then runs on contiguous rows of
    # N, not on strided triples, which makes a fit ~10 % and a bootstrap ~15 % faster.
    Et = P.swapaxes(-1, -2) - theta[..., :3, None]  # (..., 3, N): columns e = p - c
    Wt = L.mT @ Et  # columns w = L^T e
    # A singular candidate L gives F = 0: keep it finite so the step is simply rejected.
    inv_s = 1.0 / np.sqrt(np.maximum(np.einsum("...in,...in->...n", Wt, Wt), 1e-300))
    n = np.sqrt(np.einsum("...in,...in->...n", Et, Et))
    r = n - n * inv_s
    if not jac:
        return r, None
    k = (n * inv_s**3)[..., None, :]
    Jt = np.empty(theta.shape[:-1] + (9, P.shape[-2]))
    # d r / d c = -(1 - 1/s) e / |e| - |e| / s^3 L L^T e;  d r / d S_m = |e| / s^3 e_i w_j.
    np.multiply(((inv_s - 1.0) / np.maximum(n, 1e-300))[..., None, :], Et, out=Jt[..., :3, :])
    Jt[..., :3, :] -= k * (L @ Wt)
    np.multiply(k * Et[..., TRIL_I, :], Wt[..., TRIL_J, :], out=Jt[..., 3:, :])
    return r, Jt.swapaxes(-1, -2)


def _spd_solve(H: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Solve the damped normal equations ``H x = b`` (symmetric positive definite).

    Args:
        H: (9, 9) for one problem or (B, 9, 9) for a batch; b: (9,) or (B, 9).
    Returns:
        x of the shape of ``b``; zeros where a system is singular.

    One system goes to LAPACK ``dposv`` (Cholesky, a few microseconds), with a general solve
    when ``H`` is not numerically positive definite; a batch to the batched LU solver.
    """
    if H.ndim == 2:
        _, x, info = _DPOSV(H, b)
        if info == 0:
            return x
        try:
            return np.linalg.solve(H, b)
        except np.linalg.LinAlgError:
            return np.zeros_like(b)
    try:
        return np.linalg.solve(H, b[..., None])[..., 0]
    except np.linalg.LinAlgError:
        return np.zeros_like(b)


class _Batch:
    """Per-replicate bookkeeping of ``_solve_map`` for B problems: values are arrays (B,)."""

    select = staticmethod(np.where)
    maximum = staticmethod(np.maximum)

    @staticmethod
    def full(value: Any, theta: np.ndarray) -> np.ndarray:
        return np.full(theta.shape[0], value)

    @staticmethod
    def rows(x: np.ndarray) -> np.ndarray:
        return x[:, None]  # a per-replicate value against (B, ...) arrays

    @staticmethod
    def any(x: np.ndarray) -> bool:
        return bool(np.any(x))

    @staticmethod
    def all_active(x: np.ndarray, active: np.ndarray) -> bool:
        return bool(np.all(x[active]))

    @staticmethod
    def not_(x: np.ndarray) -> np.ndarray:
        return ~x

    @staticmethod
    def value(x: np.ndarray) -> np.ndarray:
        return np.where(np.isfinite(x), x, np.inf)

    @staticmethod
    def dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return np.einsum("bi,bi->b", a, b)  # row by row: (B, n), (B, n) -> (B,)

    @staticmethod
    def vecmat(v: np.ndarray, M: np.ndarray) -> np.ndarray:
        return (v[:, None, :] @ M)[:, 0, :]  # (B, n), (B, n, m) -> (B, m)


class _One:
    """The same bookkeeping for one problem on Python scalars: numpy calls on (1,) arrays
    would cost ~40 us an iteration, more than the problem's arithmetic."""

    maximum = staticmethod(max)
    not_ = staticmethod(operator.not_)
    any = staticmethod(bool)

    @staticmethod
    def select(cond: bool, a: Any, b: Any) -> Any:
        return a if cond else b

    @staticmethod
    def full(value: Any, theta: np.ndarray) -> Any:
        return value

    @staticmethod
    def rows(x: Any) -> Any:
        return x

    @staticmethod
    def all_active(x: bool, active: bool) -> bool:
        return bool(x)

    @staticmethod
    def value(x: Any) -> float:
        x = float(x)
        return x if math.isfinite(x) else math.inf

    @staticmethod
    def dot(a: np.ndarray, b: np.ndarray) -> float:
        return float(a @ b)  # a Python float: the bookkeeping then runs on Python scalars

    @staticmethod
    def vecmat(v: np.ndarray, M: np.ndarray) -> np.ndarray:
        return v @ M


@dataclass(frozen=True)
class _MAPProblem:
    """One or B weighted radial least-squares problems with an optional Gaussian prior

    ``cost(theta) = sum_n w_n r_n(theta)^2 + (theta - theta_p)^T diag(pd2) (theta - theta_p)``,
    dimensionless (~chi^2 with weights 1/sigma^2).

    Attributes:
        P: (N, 3) points (shared by a batch: bootstrap reweighting), or (B, N, 3), mm.
        w: (N,) weights 1/sigma^2 for one problem, or (B, N) for a batch, mm^-2.
        theta_p: (9,) prior mean (centre mm, S mm^-1), or None (no prior).
        pd2: (9,) prior precision ``lam * d2`` (mm^-2 on the centre, mm^2 on S), or None.
    """

    P: np.ndarray
    w: np.ndarray
    theta_p: np.ndarray | None
    pd2: np.ndarray | None

    @property
    def ops(self) -> type[_Batch] | type[_One]:
        return _Batch if self.w.ndim == 2 else _One

    def evaluate(self, theta: np.ndarray, jac: bool) -> tuple[Any, np.ndarray, np.ndarray | None]:
        """Cost (a float, or (B,) for a batch; non-finite -> inf), residuals (N,) or (B, N) mm
        and, if ``jac``, their Jacobian (N, 9) or (B, N, 9) at ``theta`` (9,) or (B, 9)."""
        ops = self.ops
        r, J = _residuals(theta, self.P, jac)
        cost = ops.dot(self.w * r, r)
        if self.theta_p is not None:
            dt = theta - self.theta_p
            cost = cost + (dt * dt) @ self.pd2
        return ops.value(cost), r, J

    def gauss_newton_step(
        self, theta: np.ndarray, r: np.ndarray, J: np.ndarray, mu: Any
    ) -> tuple[np.ndarray, Any]:
        """The damped Gauss-Newton step and the cost decrease the quadratic model predicts.

        Args:
            theta: (9,) or (B, 9) current parameters; r: (N,) or (B, N) mm and J: (N, 9) or
                (B, N, 9), residuals and Jacobian there; mu: float or (B,), Marquardt damping
                relative to ``diag(H)``.
        Returns:
            step (9,) or (B, 9) in parameter units, and the predicted decrease, float or (B,).
        """
        ops = self.ops
        Jw = J * self.w[..., None]
        H = Jw.mT @ J  # (..., 9, 9), C-contiguous (mT: the batch transpose)
        g = ops.vecmat(r, Jw)  # (..., 9), half the cost's gradient
        diag = H.reshape(H.shape[:-2] + (81,))[..., ::10]  # a view of the diagonal(s)
        if self.theta_p is not None:
            diag += self.pd2
            g += self.pd2 * (theta - self.theta_p)
        diag *= 1.0 + ops.rows(mu)  # Marquardt's scaling by diag(H)
        step = _spd_solve(H, -g)
        return step, -0.5 * ops.dot(g, step)


def _line_search(
    prob: _MAPProblem,
    theta: np.ndarray,
    step: np.ndarray,
    pred: Any,
    current: tuple[Any, np.ndarray],
    full: tuple[Any, np.ndarray],
    active: Any,
) -> tuple[Any, Any, np.ndarray]:
    """Armijo backtracking along ``step``: halve it (at most 5 times) until the cost falls by
    at least a quarter of the model's prediction for the full step, keeping the best point.

    Args:
        prob: the problem(s); theta: (9,) or (B, 9); step: the full step(s), zero where
            inactive; pred: predicted decrease of the full step(s), float or (B,);
        current: cost and residuals ((N,) or (B, N) mm) at ``theta``;
        full: the same at ``theta + step``;
        active: bool or (B,) bool, the problems still iterating.
    Returns:
        the best fraction of the step (0: no point lowered the cost), its cost and residuals.
    """
    ops = prob.ops
    cost, r = current
    cost_c, r_c = full
    better = active & (cost_c < cost)
    best_t = ops.select(better, 1.0, 0.0)
    best_c = ops.select(better, cost_c, cost)
    best_r = ops.select(ops.rows(better), r_c, r)
    todo = active & ops.not_(cost - cost_c >= 0.5 * pred)  # Armijo, c = 1/4 of -g.step
    t = 1.0
    for _ in range(5):
        if not ops.any(todo):
            break
        t *= 0.5
        c_t, r_t, _ = prob.evaluate(theta + t * step, False)
        ok = todo & (c_t < best_c)
        best_c = ops.select(ok, c_t, best_c)
        best_t = ops.select(ok, t, best_t)
        best_r = ops.select(ops.rows(ok), r_t, best_r)
        todo &= ops.not_(cost - c_t >= 0.5 * t * pred)
    return best_t, best_c, best_r


def _solve_map(
    prob: _MAPProblem, theta0: np.ndarray, max_iter: int, tol: float
) -> tuple[np.ndarray, Any, np.ndarray]:
    """Damped Gauss-Newton (Levenberg-Marquardt with a line search) on one or B problems.

    Each iteration solves the (slightly Levenberg-Marquardt damped) normal equations and
    backtracks along the step until the Armijo condition holds.  Far from the optimum the
    Gauss-Newton model misses the curvature of the radial residuals in the directions the
    prior alone pins (the centre across the patch), so full steps overshoot there; halving
    them is much cheaper than raising the damping step by step.  A problem stops when an
    accepted step lowers its cost by less than ``tol`` times the cost (or is predicted to):
    the cost is ~chi^2 ~ N, so 1e-6 leaves the parameters ~1e-2 standard errors from the
    optimum; or when the cost is ~0 (exact data).  A batch runs in lockstep, each replicate
    with its own damping, step length and stop.

    Args:
        prob: the problem(s).
        theta0: (9,) or (B, 9) starting parameters (centre mm, S mm^-1).
        max_iter: iterations (each one Jacobian, plus residuals when backtracking).
        tol: relative cost decrease that ends the iterations.
    Returns:
        theta (9,) or (B, 9), the final cost (float or (B,)) and residuals ((N,) or (B, N) mm).
    """
    ops = prob.ops
    floor = 1e-26 * ops.maximum(prob.w.sum(axis=-1), 1.0)
    theta = theta0.copy()
    cost, r, J = prob.evaluate(theta, True)
    mu = ops.full(1e-9, theta)
    active = ops.full(True, theta)
    for _ in range(max_iter):
        step, pred = prob.gauss_newton_step(theta, r, J, mu)
        step = ops.select(ops.rows(active), step, 0.0)
        # When even the full step is predicted to gain less than the tolerance it is the last
        # one and its Jacobian is not needed.
        final = active & (pred <= tol * cost)
        need_jac = ops.any(active & ops.not_(final))
        cost_c, r_c, J_c = prob.evaluate(theta + step, need_jac)
        best_t, best_c, r = _line_search(prob, theta, step, pred, (cost, r), (cost_c, r_c), active)
        moved = best_t > 0
        decrease = cost - best_c
        theta = ops.select(ops.rows(moved), theta + ops.rows(best_t) * step, theta)
        cost = best_c
        mu = ops.select(moved, ops.maximum(mu * 0.2, 1e-12), mu * 100.0)
        active &= ops.not_(
            (moved & (final | (decrease <= tol * cost))) | (cost <= floor) | (mu > 1e6)
        )
        if not ops.any(active):
            break
        # Inactive replicates have a zero step, so the candidate's Jacobian is theirs too.
        if need_jac and ops.all_active(best_t == 1.0, active):
            J = J_c
        elif ops.any(moved):
            _, r, J = prob.evaluate(theta, True)
    return theta, cost, r


def _lm(
    theta0: np.ndarray,
    P: np.ndarray,
    w: np.ndarray,
    theta_p: np.ndarray | None,
    d2: np.ndarray | None,
    lam: float,
    max_iter: int = 30,
    tol: float = 1e-6,
) -> tuple[np.ndarray, np.ndarray]:
    """Batched MAP refinement of ``sum w r^2 + lam (theta-theta_p)^T diag(d2) (...)``.

    Args:
        theta0: (B, 9) starting parameters (centre mm, S mm^-1).
        P: (N, 3) or (B, N, 3) points, mm.
        w: (B, N) weights, mm^-2.
        theta_p, d2: prior mean (9,) and precision scale (9,) from ``_prior_terms``.
        lam: prior gain, mm^-2 (0: no prior).
        max_iter, tol: as in ``_solve_map``.
    Returns:
        theta (B, 9) and the final costs (B,).
    """
    prior = lam > 0 and theta_p is not None and d2 is not None
    theta_p, pd2 = (theta_p, lam * d2) if prior else (None, None)
    if theta0.shape[0] == 1 and P.ndim == 2:  # one problem: the scalar bookkeeping
        th, cost, _ = _solve_map(_MAPProblem(P, w[0], theta_p, pd2), theta0[0], max_iter, tol)
        return th[None, :], np.array([cost])
    theta, cost, _ = _solve_map(_MAPProblem(P, w, theta_p, pd2), theta0, max_iter, tol)
    return theta, cost


# ----------------------------------------------------------------------------------------
# The public fit
# ----------------------------------------------------------------------------------------


def _validate_inputs(points: Any, weights: Any) -> tuple[np.ndarray, np.ndarray]:
    P = _as_float_array("points", points, (None, 3))
    N = P.shape[0]
    if N < MIN_POINTS:
        raise GeometryError(f"fit_ellipsoid needs at least {MIN_POINTS} points, got {N}")
    if weights is None:
        w = None
    else:
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != (N,):
            raise GeometryError(f"weights must have shape ({N},) to match points, got {w.shape}")
        if not np.isfinite(w.sum()) and not np.isfinite(w).all():
            raise GeometryError("weights contain NaN or inf; expected finite 1/sigma^2 mm^-2")
        if w.min() < 0:
            raise GeometryError(
                f"weights must be >= 0 (1/sigma^2, mm^-2), got negative values "
                f"{w[w < 0][:3].tolist()}"
            )
        if np.count_nonzero(w) < MIN_POINTS:
            raise GeometryError(
                f"only {np.count_nonzero(w)} points have a positive weight; "
                f"need at least {MIN_POINTS}"
            )
    # Degenerate configurations: coplanar or collinear points define no ellipsoid.
    Q = P if w is None or w.min() > 0 else P[w > 0]
    Q = Q - Q.mean(axis=0)
    # Singular values of the centred points from their 3x3 scatter (cheaper than an SVD).
    # The scatter squares them, so a zero one comes back as up to ~sqrt(eps) x the largest
    # (6e-8 mm for coplanar points spanning 4 mm, on an AMD EPYC's LAPACK): hence the
    # tolerance, still a million times under any retina patch's sag.
    sv = np.sqrt(np.maximum(np.linalg.eigvalsh(Q.T @ Q), 0.0))[::-1]
    if sv[0] == 0:
        raise GeometryError(f"all {N} points coincide at {P[0].tolist()}")
    if sv[1] <= DEGENERATE_REL_SV * sv[0]:
        raise GeometryError(
            f"all points lie on a line (singular values {sv.tolist()} mm); "
            "an ellipsoid needs points spread over a surface"
        )
    if sv[2] <= DEGENERATE_REL_SV * sv[0]:
        raise GeometryError(
            f"all points lie on a plane (singular values {sv.tolist()} mm); "
            "an ellipsoid needs curvature in the data"
        )
    if w is None:
        # Equal weights whose scale (which sets the balance with a prior) is the scatter of
        # the points about their best general quadric, corrected for its 9 parameters.
        rms_u, _ = _general_quadric_rms(P, np.ones(N))
        sigma = max(rms_u * np.sqrt(N / (N - 9.0)), 1e-9 * sv[0] / np.sqrt(N), 1e-15)
        w = np.full(N, 1.0 / sigma**2)
    return P, w


def _validate_prior(
    prior_center: Any, prior_radius: Any, lam: Any, default_lam: float
) -> tuple[np.ndarray | None, float | None, float]:
    if (prior_center is None) != (prior_radius is None):
        raise ConfigError(
            "prior_center/prior_radius",
            (prior_center, prior_radius),
            "both given (the prior sphere) or both None",
        )
    if prior_center is None:
        if lam not in (None, 0, 0.0):
            raise ConfigError("lam", lam, "None or 0 without a prior sphere")
        return None, None, 0.0
    c0 = _as_float_array("prior_center", prior_center, (3,))
    try:
        r0 = float(prior_radius)
    except (TypeError, ValueError) as exc:
        raise ConfigError("prior_radius", prior_radius, "a positive number of mm") from exc
    if not np.isfinite(r0) or r0 <= 0:
        raise ConfigError("prior_radius", prior_radius, "a positive finite number of mm")
    if lam is None:
        lam_f = default_lam
    else:
        try:
            lam_f = float(lam)
        except (TypeError, ValueError) as exc:
            raise ConfigError("lam", lam, "a non-negative number (mm^-2) or None") from exc
        if not np.isfinite(lam_f) or lam_f < 0:
            raise ConfigError("lam", lam, "a non-negative finite number (mm^-2) or None")
    return c0, r0, lam_f


def _quadric_kind(v: np.ndarray) -> str:
    a, b, c, f, g, h = v[:6]
    eig = np.linalg.eigvalsh(np.array([[a, h, g], [h, b, f], [g, f, c]]))
    tol = 1e-6 * np.abs(eig).max()
    pos, neg = int(np.sum(eig > tol)), int(np.sum(eig < -tol))
    if pos + neg < 3:
        return "a paraboloid or cylinder"
    if pos in (0, 3):
        return "an ellipsoid"
    return "a hyperboloid"


def _radial_rms(theta: np.ndarray, P: np.ndarray, w: np.ndarray) -> float:
    r, _ = _residuals(theta[None, :], P, False)
    rms = float(np.sqrt(w @ r[0] ** 2 / w.sum()))
    return rms if np.isfinite(rms) else np.inf


def _general_quadric_rms(P: np.ndarray, w: np.ndarray) -> tuple[float, np.ndarray]:
    """Weighted RMS Sampson distance (mm) of the points to their best general quadric
    (unconstrained weighted algebraic fit in normalised coordinates), and that quadric."""
    m = (w @ P) / w.sum()
    scale = float(np.sqrt((w @ np.sum((P - m) ** 2, axis=1)) / w.sum()))
    xn = (P - m) / scale
    X = quadric_design(xn)
    v = np.linalg.eigh((X * w[:, None]).T @ X)[1][:, 0]
    A = np.array([[v[0], v[5], v[4]], [v[5], v[1], v[3]], [v[4], v[3], v[2]]])
    gn = np.maximum(np.linalg.norm(2.0 * (xn @ A + v[6:9]), axis=1), 1e-300)
    return scale * float(np.sqrt(w @ ((X @ v) / gn) ** 2 / w.sum())), v


def _check_result(
    e: Ellipsoid, P: np.ndarray, w: np.ndarray, r: np.ndarray | None = None
) -> Ellipsoid:
    """Reject results that are not a real, bounded ellipsoid explaining the points.

    Two checks: the semi-axes are bounded (a near-plane or near-cylinder is an ellipsoid
    only numerically), and the points are consistent with an ellipsoid at all.  With weights
    1/sigma^2 a fit whose weighted RMS distance is within 3 sigma is consistent by definition.
    Otherwise the best ellipsoid's weighted RMS distance must not exceed ten times that of the
    best general quadric: noisy points from an ellipsoid, even on a small patch where the
    general quadric overfits, pass (ratio ~1); points from a hyperboloid fail.  When the fit
    itself (pulled by a prior, say) misses the bound, the ellipsoid fitted without the prior
    decides, so that very precise data and a slightly wrong prior are not mistaken for a
    non-ellipsoid.  ``r`` (N,): the radial residuals of ``e`` if already known.
    """
    extent = float(np.ptp(P, axis=0).max())
    mu = np.linalg.eigvalsh(e.M)
    if not np.all(np.isfinite(mu)) or mu[0] <= 0 or mu[0] ** -0.5 > 1e4 * max(extent, 1e-6):
        raise GeometryError(
            f"fit degenerated to an unbounded quadric (semi-axes "
            f"{(np.abs(mu) ** -0.5).tolist()} mm for points spanning "
            f"{extent:.3g} mm): not an ellipsoid"
        )
    if w.min() > 0:
        Ps, ws = P, w
    else:
        sel = w > 0
        Ps, ws = P[sel], w[sel]
        r = None if r is None else r[sel]
    if r is None:
        rms_e = _radial_rms(e.theta, Ps, ws)
    else:
        rms_e = float(np.sqrt((ws * r) @ r / ws.sum()))
        rms_e = rms_e if np.isfinite(rms_e) else np.inf
    if rms_e <= 3.0 * np.sqrt(ws.size / ws.sum()):
        return e
    rms_u, v = _general_quadric_rms(Ps, ws)
    bound = 10.0 * rms_u + 1e-6 * extent
    if rms_e > bound:
        theta, _ = _lm(e.theta[None, :], Ps, ws[None, :], None, None, 0.0, max_iter=30, tol=1e-12)
        rms_e = min(rms_e, _radial_rms(theta[0], Ps, ws))
    if rms_e > bound:
        raise GeometryError(
            f"points are not consistent with an ellipsoid: the best ellipsoid "
            f"leaves an RMS distance of {rms_e:.3g} mm, while a general quadric "
            f"({_quadric_kind(v)}) fits them to {rms_u:.3g} mm"
        )
    return e


def fit_ellipsoid(
    points: np.ndarray,
    weights: np.ndarray | None = None,
    *,
    prior_center: np.ndarray | None = None,
    prior_radius: float | None = None,
    lam: float | None = None,
    method: FitMethod = "default",
) -> Ellipsoid:
    """Fit an ellipsoid to points with weights 1/sigma^2 and an optional prior sphere.

    Args:
        points: (N, 3) mm, N >= 10, any frame (robot frame in retnav); the result is in it.
        weights: (N,) mm^-2, ``1/sigma^2`` of each point's distance error; >= 0.  None: equal
            weights ``1/sigma^2`` with sigma estimated from the scatter of the points about
            their best general quadric (only matters relative to a prior).
        prior_center: (3,) mm, centre of the prior sphere (eye anatomy), or None.
        prior_radius: mm, radius of the prior sphere, or None (both or neither).
        lam: regularisation gain, mm^-2 (an inverse prior variance, see below).  None: no
            regularisation without a prior, and with one ``DEFAULT_LAM`` (4, geometric) or
            ``DEFAULT_LAM_ALGEBRAIC`` (32, algebraic).  Must be None or 0 without a prior.
        method: "geometric" (= "default"): Levenberg-Marquardt (from the prior sphere, or
            from the algebraic fit without a prior) on the weighted squared radial distances
            in mm plus ``lam * (|c - c0|^2 + ||Delta||_F^2)``, where
            ``Delta`` (mm) is the deviation of the radii from ``r0`` (a MAP estimate).
            "algebraic": the paper's regularised Li-Griffiths generalised eigenproblem alone,
            the regulariser ``3 lam v^T R v`` scaled to mean nearly the same.
    Returns:
        The fitted ``Ellipsoid``.
    Raises:
        GeometryError: fewer than 10 points, NaN/inf, coplanar or collinear points, weights of
            the wrong shape or negative, or a result that is not a real bounded ellipsoid.
        ConfigError: an invalid prior, ``lam`` or ``method``.
    """
    if method not in _METHODS:
        raise ConfigError("method", method, " | ".join(repr(m) for m in _METHODS))
    P, w = _validate_inputs(points, weights)
    c0, r0, lam_f = _validate_prior(
        prior_center,
        prior_radius,
        lam,
        DEFAULT_LAM_ALGEBRAIC if method == "algebraic" else DEFAULT_LAM,
    )
    if method == "algebraic":
        return _check_result(_algebraic_fit(P, w, c0, r0, lam_f), P, w)
    if c0 is not None:
        # Start from the prior sphere, its radius moved onto the data: the MAP optimum is a
        # few Gauss-Newton steps away (the algebraic fit is no better a start and costs more).
        r_init = float(w @ np.sqrt(np.einsum("ni,ni->n", P - c0, P - c0)) / w.sum())
        theta0 = np.concatenate([c0, np.array([1.0, 0.0, 1.0, 0.0, 0.0, 1.0]) / r_init])
    else:
        theta0 = _algebraic_fit(P, w, None, None, 0.0).theta
    prior = c0 is not None and lam_f > 0
    theta_p, pd2 = (None, None)
    if prior:
        theta_p, d2 = _prior_terms(c0, r0)
        pd2 = lam_f * d2
    theta, cost, r = _solve_map(_MAPProblem(P, w, theta_p, pd2), theta0, 30, 1e-6)
    if not np.isfinite(cost):
        raise GeometryError("geometric refinement diverged (non-finite cost)")
    return _check_result(Ellipsoid.from_theta(theta), P, w, r)
