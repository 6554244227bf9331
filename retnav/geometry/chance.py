"""The linearised chance constraint keeping the tool tip inside the retina ellipsoid.

The paper asks ``Pr((p - p_c)^T L L^T (p - p_c) <= 1) >= alpha`` with ``y = (p_c, S)`` (9,)
Gaussian, mean ``y_hat = (p_c_hat, S_hat)`` and covariance ``Sigma`` (9, 9).  Linearising
``F(y) = (p - p_c)^T L L^T (p - p_c)`` about ``y_hat``, with ``e = p - p_c_hat``,
``Q = L_hat L_hat^T``, ``w = L_hat^T e``:

* ``dF/dp_c = -2 Q e``                     (the paper's ``2M``, ``M = -e^T Q``);
* ``dF/dL_ij = 2 e_i w_j`` for ``i >= j``  (the paper's ``2K``, ``K`` the lower-triangular
  entries of ``e e^T L_hat`` in the order of ``S``),

so ``F(y) ~ e^T Q e + a^T (y - y_hat)``, ``a = (-2 Q e, 2 K)``.  In the paper's notation
``a^T y <= 1 + b`` with ``b = -2 e^T Q p_c_hat + 2 K S_hat - e^T Q e``, and since ``a^T y`` is
Gaussian with mean ``a^T y_hat`` and variance ``a^T Sigma a``, ``Pr(a^T y <= 1 + b) >= alpha``
is exactly

    g(p) = erfinv(2 alpha - 1) sqrt(2 a^T Sigma a) + a^T y_hat - (1 + b) <= 0,

and ``a^T y_hat - b = e^T Q e``, so ``g(p) = z sqrt(a^T Sigma a) + e^T Q e - 1`` with
``z = sqrt(2) erfinv(2 alpha - 1)`` the standard normal quantile of ``alpha`` (2.326 for
0.99).  ``g <= 0`` is safe: the tip is inside the ellipsoid, on the vitreous side of the
retina, with probability >= alpha (to first order in the parameter errors).

The first-order form is tight for the linearised level but not for the exact one: ``F`` is
a quartic polynomial in ``y``, and at the covariance the bootstrap gives on the paper's case
(surface std ~5 um at the patch, centre std ~20-60 um, strongly correlated with the radius)
points with ``g = 0`` fall outside the sampled ellipsoids 1.1-1.4 % of the time for
alpha = 0.99.  The default ``method="design_point"`` therefore evaluates the exact level at
the design point of the linearisation (first-order reliability, FORM):

    y*(p) = y_hat + z Sigma a / sqrt(a^T Sigma a),    g*(p) = F(p; y*) - 1 <= 0,

the most likely parameters on the linearised alpha-quantile.  To first order in Sigma it is
the paper's ``g`` (``F(y*) = F(y_hat) + z sqrt(a^T Sigma a) + O(Sigma)``); it keeps the
curvature of ``F`` along the critical direction, and ``y*`` is the most probable failure
point of the exact level (re-aiming the direction at ``y*`` changes the level by <= 1e-5,
~0.05 um).  Monte Carlo gives 0.95-1.10 % there (48 boundary points over 12 eyes);
what remains is the transverse curvature of the limit state (second-order reliability:
Breitung's formula with the curvatures at ``y*`` reproduces the Monte Carlo figures), worth
up to ~0.4 um of margin, far below the uncertainty of a 30-replicate ``Sigma`` itself.
``method="linear"`` is the paper's formula exactly.

Frames and units: ``p`` in mm, robot frame (the frame of the fit); ``g`` dimensionless (the
level of the quadratic form minus one, plus the margin); gradients in mm^-1, Hessians mm^-2.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy.special import erfinv

from retnav.errors import ConfigError, GeometryError
from retnav.geometry.ellipsoid import TRIL_I, TRIL_J, Ellipsoid

__all__ = ["METHODS", "ChanceConstraint"]

#: "design_point" (default): exact level at the linearisation's design point;
#: "linear": the paper's first-order formula.
METHODS = ("design_point", "linear")

_SELECT_I = np.zeros((6, 3))
_SELECT_I[np.arange(6), TRIL_I] = 1.0
_SELECT_J = np.zeros((6, 3))
_SELECT_J[np.arange(6), TRIL_J] = 1.0
_SELECT_I2 = 2.0 * _SELECT_I
#: Columns of (e, w) gathered as (w_{J_m}, e_{I_m}), m over the six entries of S.
_IDX_WJ_EI = np.concatenate([3 + TRIL_J, TRIL_I])


class ChanceConstraint:
    """Deterministic form of the ellipsoid chance constraint, vectorised over knots.

    Args:
        center_hat: (3,) mm, robot frame, the estimated centre ``p_c_hat``.
        L_hat: (3, 3) mm^-1, lower-triangular Cholesky factor ``L_hat``.
        Sigma: (9, 9) covariance of ``(p_c mm, S mm^-1)``, symmetric positive semidefinite.
        alpha: confidence in (0, 1); the paper uses 0.99.
        method: "design_point" (default) or "linear" (the paper's formula), see the module
            docstring.
    Raises:
        GeometryError: bad shapes, non-finite values, or a ``Sigma`` that is not PSD.
        ConfigError: ``alpha`` outside (0, 1).
    """

    def __init__(
        self,
        center_hat: np.ndarray,
        L_hat: np.ndarray,
        Sigma: np.ndarray,
        alpha: float = 0.99,
        method: str = "design_point",
    ) -> None:
        if method not in METHODS:
            raise ConfigError("method", method, " | ".join(repr(m) for m in METHODS))
        self.method = method
        ell = Ellipsoid(center_hat, L_hat)  # validates shapes, finiteness, lower-triangular
        try:
            a = float(alpha)
        except (TypeError, ValueError) as exc:
            raise ConfigError("alpha", alpha, "a probability in (0, 1), e.g. 0.99") from exc
        if not (0.0 < a < 1.0):
            raise ConfigError("alpha", alpha, "a probability in (0, 1), e.g. 0.99")
        S = np.asarray(Sigma, dtype=np.float64)
        if S.shape != (9, 9):
            raise GeometryError(
                f"Sigma must have shape (9, 9) (covariance of p_c and S), got {S.shape}"
            )
        if not np.all(np.isfinite(S)):
            raise GeometryError("Sigma contains NaN or inf; expected a finite covariance")
        asym = np.abs(S - S.T).max()
        if asym > 1e-9 * max(np.abs(S).max(), 1e-300):
            raise GeometryError(f"Sigma is not symmetric (max |S - S^T| = {asym:.3g})")
        S = 0.5 * (S + S.T)
        ev = np.linalg.eigvalsh(S)
        if ev[0] < -1e-10 * max(ev[-1], 1e-300):
            raise GeometryError(
                f"Sigma is not positive semidefinite (smallest eigenvalue "
                f"{ev[0]:.3g}, largest {ev[-1]:.3g})"
            )
        self.ellipsoid = ell
        self.center_hat = ell.center
        self.L_hat = ell.L
        self.Sigma = S
        self.alpha = a
        #: the standard normal quantile of alpha: sqrt(2) erfinv(2 alpha - 1)
        self.z = float(np.sqrt(2.0) * erfinv(2.0 * a - 1.0))
        self._L = np.ascontiguousarray(ell.L)
        self._LT = np.ascontiguousarray(ell.L.T)
        Q = ell.L @ ell.L.T
        self._Q2 = 2.0 * Q
        # Rows: a = F D^T with F = (e, K) and D = blockdiag(-2Q, 2 I6), so a^T Sigma a =
        # F G F^T with G = D Sigma D^T.
        D = np.zeros((9, 9))
        D[:3, :3] = -2.0 * Q
        D[3:, 3:] = 2.0 * np.eye(6)
        self._D = D
        G = D @ S @ D.T
        self._G = 0.5 * (G + G.T)
        self._DT = np.ascontiguousarray(D.T)
        self._B = np.ascontiguousarray(D.T @ S)  # F @ B = (Sigma a)^T
        self._LJ_T = np.ascontiguousarray(ell.L[:, TRIL_J].T)  # (6, 3): L[k, J_m]
        # For the design-point value and gradient in one product each: F @ [B | G] gives
        # (Sigma a)^T and G F^T together; (a*/2) @ (2 Sigma D) is the chain rule through y*.
        k = np.array([-0.5] * 3 + [1.0] * 6)
        self._BG = np.ascontiguousarray(np.hstack([self._B, self._G, 2.0 * self._B * k]))
        self._SD2K = np.ascontiguousarray(2.0 * k[:, None] * (S @ D))
        self._M12 = np.ascontiguousarray(np.vstack([_SELECT_I, self._LJ_T]))
        self.y_hat = ell.theta

    @classmethod
    def from_estimate(
        cls, est: Any, alpha: float = 0.99, method: str = "design_point"
    ) -> ChanceConstraint:
        """From a ``GeometryEstimate`` (anything with ``center_hat``, ``L_hat``, ``Sigma``)."""
        return cls(est.center_hat, est.L_hat, est.Sigma, alpha, method)

    def shifted(self, offset: np.ndarray) -> ChanceConstraint:
        """The same constraint for the eye moved by ``offset`` (3,) mm, robot frame (a rigid
        translation: the centre moves, the shape and its uncertainty do not)."""
        off = np.asarray(offset, dtype=np.float64).reshape(3)
        return ChanceConstraint(self.center_hat + off, self.L_hat, self.Sigma, self.alpha,
                                self.method)

    # -- internals ------------------------------------------------------------------------
    def _prep(self, p: Any) -> tuple[np.ndarray, bool]:
        P = np.asarray(p, dtype=np.float64)
        single = P.ndim == 1
        if single:
            P = P[None, :]
        if P.ndim != 2 or P.shape[1] != 3:
            raise GeometryError(f"p must have shape (3,) or (T, 3) mm, got {np.shape(p)}")
        # A finite sum proves every entry finite (one cheap reduction on the common path).
        if not math.isfinite(P.sum()) and not np.isfinite(P).all():
            raise GeometryError("p contains NaN or inf; expected finite mm coordinates")
        return P, single

    def _dp_value_grad(self, P: np.ndarray, grad: bool) -> tuple[np.ndarray, np.ndarray | None]:
        """Design-point ``g`` (T,) and, if ``grad``, ``dg/dp`` (T, 3), in few array operations.

        The arithmetic of ``_design`` and the chain rule of ``value_and_gradient``, arranged
        for the controller's inner loop (a few dozen numpy calls whatever T): the parameters
        ``y*`` enter through ``S*`` (T, 6) and selector products, never as (T, 3, 3) matrices,
        and the constant factors live in the matrices built once in ``__init__``.
        """
        E = P - self.center_hat
        X = np.concatenate((E, E @ self._L), axis=1).take(_IDX_WJ_EI, axis=1)
        WJ, EI = X[:, :6], X[:, 6:]  # w_{J_m}, e_{I_m}
        F = np.concatenate((E, EI * WJ), axis=1)  # a = D F
        SaFG = F @ self._BG
        Sa, FG, Sah = SaFG[:, :9], SaFG[:, 9:18], SaFG[:, 18:]  # Sigma a, G F, 2 K Sigma a
        s2 = np.einsum("ti,ti->t", FG, F)  # a^T Sigma a
        np.maximum(s2, 1e-300, out=s2)
        inv = 1.0 / s2
        zs = np.sqrt(inv)
        zs *= self.z
        if inv.max() >= 1e300:  # a = 0 (the centre) or Sigma a = 0: no margin, subgradient
            zs[s2 <= 1e-300] = 0.0
        ystar = Sa * zs[:, None]
        ystar += self.y_hat
        Ss = ystar[:, 3:]
        esI = (P - ystar[:, :3]).take(TRIL_I, axis=1)
        ws = (esI * Ss) @ _SELECT_J  # w* = L*^T e*
        g = np.einsum("ti,ti->t", ws, ws) - 1.0
        if not grad:
            return g, None
        wsJ = ws.take(TRIL_J, axis=1)
        qs2 = (wsJ * Ss) @ _SELECT_I2  # 2 L* w* = 2 L* L*^T e* = dF/dp at y*
        # dg/dp = 2 L* L*^T e* + J_F^T v,  v = (z/s) D (Sigma - Sigma a a^T Sigma / s^2) a*,
        # a* = dF/dy at y* = (-2 q*, 2 e*_I w*_J) = 2 ah K with ah = (2 q*, e*_I w*_J) and
        # K = diag(-1/2 I3, I6) folded into _SD2K (2 K Sigma D) and Sah (2 K Sigma a).
        ah = np.concatenate((qs2, esI * wsJ), axis=1)
        c2 = np.einsum("ti,ti->t", Sah, ah)
        c2 *= inv
        v = ah @ self._SD2K
        v -= c2[:, None] * FG
        v *= zs[:, None]
        jf = (X.reshape(-1, 2, 6) * v[:, None, 3:]).reshape(-1, 12) @ self._M12
        return g, qs2 + v[:, :3] + jf

    def _terms(self, P: np.ndarray) -> tuple[np.ndarray, ...]:
        E = P - self.center_hat
        W = E @ self._L
        F = np.empty((P.shape[0], 9))
        F[:, :3] = E
        np.multiply(E[:, TRIL_I], W[:, TRIL_J], out=F[:, 3:])
        h = F @ self._G
        s = np.sqrt(np.maximum(np.einsum("ti,ti->t", h, F), 0.0))
        return E, W, F, h, s

    def _grad_q_half(self, E: np.ndarray, W: np.ndarray, h: np.ndarray) -> np.ndarray:
        """(T, 3): half the gradient of a^T Sigma a with respect to p."""
        h6 = h[:, 3:]
        return h[:, :3] + (h6 * W[:, TRIL_J]) @ _SELECT_I + (h6 * E[:, TRIL_I]) @ self._LJ_T

    # -- public API -----------------------------------------------------------------------
    def coefficients(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The paper's ``a`` (T, 9) and ``b`` (T,) at each knot: ``a^T y <= 1 + b``.

        Args:
            p: (3,) or (T, 3) mm, robot frame.
        Returns:
            ``a`` ((9,) or (T, 9)) with units (mm^-1 for p_c, mm for S) and ``b`` (() or (T,)).
        """
        P, single = self._prep(p)
        E, W, F, _, _ = self._terms(P)
        a = F @ self._D.T
        b = a @ self.y_hat - np.einsum("ti,ti->t", W, W)
        return (a[0], b[0]) if single else (a, b)

    def _design(self, P: np.ndarray) -> tuple[np.ndarray, ...]:
        """Nominal terms and the design point: E, W, F, Sa (T, 9), s, y* (T, 9), e*, L*, w*."""
        E = P - self.center_hat
        W = E @ self._L
        F = np.empty((P.shape[0], 9))
        F[:, :3] = E
        np.multiply(E[:, TRIL_I], W[:, TRIL_J], out=F[:, 3:])
        Sa = F @ self._B
        s = np.sqrt(np.maximum(np.einsum("ti,ti->t", Sa, F @ self._DT), 0.0))
        zs = np.divide(self.z, s, out=np.zeros_like(s), where=s > 1e-300)
        ystar = self.y_hat + zs[:, None] * Sa
        Ls = np.zeros((P.shape[0], 3, 3))
        Ls[:, TRIL_I, TRIL_J] = ystar[:, 3:]
        es = P - ystar[:, :3]
        ws = np.einsum("ti,tij->tj", es, Ls)
        return E, W, F, Sa, s, zs, ystar, es, Ls, ws

    def design_point(self, p: np.ndarray) -> np.ndarray:
        """``y*(p) = y_hat + z Sigma a / sqrt(a^T Sigma a)``: (9,) or (T, 9)."""
        P, single = self._prep(p)
        y = self._design(P)[6]
        return y[0] if single else y

    def value(self, p: np.ndarray) -> np.ndarray:
        """``g(p)`` (() or (T,)); <= 0 is safe (inside with probability >= alpha).

        Args:
            p: (3,) or (T, 3) mm, robot frame.
        """
        P, single = self._prep(p)
        if self.method == "linear":
            _, W, _, _, s = self._terms(P)
            g = self.z * s + np.einsum("ti,ti->t", W, W) - 1.0
        else:
            g = self._dp_value_grad(P, False)[0]
        return g[0] if single else g

    def value_and_gradient(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``g(p)`` and its analytic gradient ``dg/dp`` ((3,) or (T, 3), mm^-1)."""
        P, single = self._prep(p)
        if self.method == "linear":
            E, W, _, h, s = self._terms(P)
            g = self.z * s + np.einsum("ti,ti->t", W, W) - 1.0
            # At s = 0 (p at the centre with a = 0) the margin is not differentiable; its
            # subgradient 0 is used.
            inv_s = np.divide(self.z, s, out=np.zeros_like(s), where=s > 1e-300)
            grad = inv_s[:, None] * self._grad_q_half(E, W, h) + 2.0 * (W @ self._LT)
        else:
            # dg/dp = dF/dp at y* + (dF/dy at y*) . dy*/dp, with
            # dy*/dp = (z/s) (Sigma - Sigma a a^T Sigma / s^2) D dF_feat/dp.
            g, grad = self._dp_value_grad(P, True)
        return (g[0], grad[0]) if single else (g, grad)

    def _jf_t(self, E: np.ndarray, W: np.ndarray, v: np.ndarray) -> np.ndarray:
        """(T, 3): ``J_F^T v`` with ``J_F = dF_feat/dp`` (T, 9, 3), without forming it."""
        v6 = v[:, 3:]
        return v[:, :3] + (v6 * W[:, TRIL_J]) @ _SELECT_I + (v6 * E[:, TRIL_I]) @ self._LJ_T

    def gradient(self, p: np.ndarray) -> np.ndarray:
        """Analytic ``dg/dp``: (3,) or (T, 3), mm^-1."""
        return self.value_and_gradient(p)[1]

    def _jf(self, E: np.ndarray, W: np.ndarray) -> np.ndarray:
        """(T, 9, 3): ``J_F = dF_feat/dp``, ``F_feat = (e, e_i w_j)``."""
        T = E.shape[0]
        JF = np.zeros((T, 9, 3))
        JF[:, 0, 0] = JF[:, 1, 1] = JF[:, 2, 2] = 1.0
        JF[:, 3:, :] = E[:, TRIL_I, None] * self._LJ_T[None]
        JF[:, np.arange(3, 9), TRIL_I] += W[:, TRIL_J]
        return JF

    def hessian(self, p: np.ndarray) -> np.ndarray:
        """Gauss-Newton Hessian of ``g``: (3, 3) or (T, 3, 3), mm^-2, positive semidefinite.

        design_point: ``g = |w*|^2 - 1`` with ``w* = L*^T (p - c*)``, ``(c*, L*) = y*(p)``;
        the Gauss-Newton Hessian is ``2 J^T J``, ``J = dw*/dp`` (exact, ``2 L L^T``, when
        Sigma = 0).  linear: ``2 Q`` plus ``z (J^T G J - u u^T / s^2) / s`` for the margin
        ``z s``, ``s = |G^(1/2) F|``, ``J = dF/dp``, ``u = J^T G F``: the Hessian of the norm
        of a linearised ``F``, PSD by Cauchy-Schwarz (dropped when ``z <= 0`` or ``s = 0``).
        """
        P, single = self._prep(p)
        T = P.shape[0]
        if self.method == "linear":
            E, W, _, h, s = self._terms(P)
            H = np.broadcast_to(self._Q2, (T, 3, 3)).copy()
            if self.z > 0:
                JF = self._jf(E, W)
                u = self._grad_q_half(E, W, h)
                inv_s = np.divide(1.0, s, out=np.zeros_like(s), where=s > 1e-300)
                JGJ = np.swapaxes(JF, 1, 2) @ (self._G @ JF)
                Hs = (JGJ - u[:, :, None] * u[:, None, :] * (inv_s**2)[:, None, None]) * inv_s[
                    :, None, None
                ]
                H += self.z * Hs
        else:
            E, W, _, Sa, s, zs, _, es, Ls, ws = self._design(P)
            inv_s2 = np.divide(1.0, s * s, out=np.zeros_like(s), where=s > 1e-300)
            # dy*/dp = (z/s) (Sigma - Sa Sa^T / s^2) D J_F      (T, 9, 3)
            DJ = self._D @ self._jf(E, W)
            proj = self.Sigma[None] - Sa[:, :, None] * Sa[:, None, :] * inv_s2[:, None, None]
            dY = zs[:, None, None] * (proj @ DJ)
            # dw*_j/dp_k = L*_kj - sum_i L*_ij dc*_i/dp_k + sum_{m: J_m = j} e*_{I_m} dS*_m/dp_k
            Jr = np.swapaxes(Ls, 1, 2) - np.swapaxes(Ls, 1, 2) @ dY[:, :3, :]
            contrib = es[:, TRIL_I, None] * dY[:, 3:, :]  # (T, 6, 3)
            Jr += np.swapaxes(_SELECT_J, 0, 1)[None] @ contrib
            H = 2.0 * np.swapaxes(Jr, 1, 2) @ Jr
        return H[0] if single else H

    def exact_level(self, p: np.ndarray) -> np.ndarray:
        """Nominal ``(p - c)^T L L^T (p - c) - 1`` of the estimated ellipsoid: () or (T,)."""
        P, single = self._prep(p)
        W = (P - self.center_hat) @ self._L
        v = np.einsum("ti,ti->t", W, W) - 1.0
        return v[0] if single else v

    def linearized_level(self, p: np.ndarray, y: np.ndarray) -> np.ndarray:
        """First-order model of ``F(p; y) - 1`` about ``y_hat``, at parameters ``y``.

        Args:
            p: (3,) or (T, 3) mm.
            y: (9,) or (K, 9) parameters (centre mm, S mm^-1).
        Returns:
            (K, T) (squeezed like the inputs): ``e^T Q e + a^T (y - y_hat) - 1``.
        """
        P, single = self._prep(p)
        Y = np.atleast_2d(np.asarray(y, dtype=np.float64))
        if Y.shape[1] != 9:
            raise GeometryError(f"y must have shape (9,) or (K, 9), got {np.shape(y)}")
        _, W, F, _, _ = self._terms(P)
        a = F @ self._D.T
        out = (np.einsum("ti,ti->t", W, W) - 1.0)[None, :] + (Y - self.y_hat) @ a.T
        if single:
            out = out[:, 0]
        return out[0] if np.ndim(y) == 1 else out
