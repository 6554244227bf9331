"""Uncertainty of the fitted ellipsoid: the 9x9 covariance of ``(p_c, S)``.

The paper derives ``p_c_hat``, ``L_hat`` and ``Sigma`` "by running geometry estimation
several times".  ``estimate_geometry`` does it by the bootstrap over the points (each
replicate reweights the points by multinomial resampling counts and is refitted, warm-started
from the full fit, all replicates in one batched Levenberg-Marquardt);
``estimate_geometry_repeated`` does it over repeated prediction sets.

With a prior, the bootstrap measures the data's contribution to the uncertainty: it is what
moves the surface near the sampled patch, which is where the chance constraint acts; the
directions fixed by the prior alone (e.g. the centre along the patch's tangent plane) barely
vary between replicates.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from retnav.errors import ConfigError, GeometryError
from retnav.geometry.chance import ChanceConstraint
from retnav.geometry.ellipsoid import (
    DEFAULT_LAM,
    Ellipsoid,
    _as_float_array,
    _lm,
    _prior_terms,
    _validate_inputs,
    _validate_prior,
    fit_ellipsoid,
)
from retnav.geometry.sampling import Predictor, Sigma2Table, sample_points

__all__ = [
    "GeometryEstimate",
    "estimate_from_predictor",
    "estimate_geometry",
    "estimate_geometry_repeated",
]

# Replicates converge tighter than a single fit: their scatter *is* the result, and at 1e-6
# the stopping error reaches ~2 % of the parameter standard deviations (1e-8: ~0.06 %).
_REFIT_TOL = 1e-8


@dataclass(frozen=True, eq=False)
class GeometryEstimate:
    """A fitted ellipsoid with the covariance of its parameters.

    Attributes:
        ellipsoid: the fit on all points (robot frame, mm).
        center_hat: (3,) mm, ``ellipsoid.center``.
        L_hat: (3, 3) mm^-1, ``ellipsoid.L``.
        Sigma: (9, 9) covariance of ``(p_c mm, S mm^-1)`` over the replicates, with a relative
            ridge on its diagonal.
        samples: (B, 9) the replicates' parameters.
    """

    ellipsoid: Ellipsoid
    center_hat: np.ndarray
    L_hat: np.ndarray
    Sigma: np.ndarray
    samples: np.ndarray

    @property
    def theta_hat(self) -> np.ndarray:
        """(9,) ``(center_hat, S_hat)``."""
        return self.ellipsoid.theta

    def chance_constraint(self, alpha: float = 0.99) -> ChanceConstraint:
        """The linearised chance constraint of this estimate at confidence ``alpha``."""
        return ChanceConstraint(self.center_hat, self.L_hat, self.Sigma, alpha)

    def with_shared_shift(self, variance_mm2: float,
                          direction: np.ndarray = (0.0, 0.0, 1.0)) -> GeometryEstimate:
        """This estimate with an error shared by all its points added: a shift of the whole
        surface along ``direction`` (3,) (robot frame; normalised), of variance
        ``variance_mm2`` mm^2, which moves the centre alone. The bootstrap over the points
        cannot see it: every replicate carries the same shift. A point's margin along the
        direction then grows in quadrature with the bootstrap's (to first order). ``samples``
        stay the bootstrap's, unshifted.

        Raises:
            GeometryError: a negative or non-finite variance, or a zero or non-finite
                direction.
        """
        v = float(variance_mm2)
        if not (np.isfinite(v) and v >= 0.0):
            raise GeometryError(f"shared shift variance must be finite and >= 0 mm^2, got {v}")
        n = np.asarray(direction, dtype=np.float64)
        if n.shape != (3,) or not np.all(np.isfinite(n)) or np.linalg.norm(n) == 0.0:
            raise GeometryError(f"shared shift direction must be a finite nonzero (3,), got {n}")
        n = n / np.linalg.norm(n)
        Sigma = self.Sigma.copy()
        Sigma[:3, :3] += v * np.outer(n, n)
        return replace(self, Sigma=Sigma)


def _covariance(samples: np.ndarray, jitter: float) -> np.ndarray:
    if not np.all(np.isfinite(samples)):
        raise GeometryError("a replicate fit produced NaN/inf parameters")
    S = np.cov(samples, rowvar=False)
    S = 0.5 * (S + S.T)
    # A relative ridge: variances change by ``jitter`` (negligible) but the correlation matrix
    # gets a condition number below ~1/jitter, whatever the replicates' degeneracies.
    d = np.diag(S).copy()
    floor = 1e-30 + 1e-12 * np.abs(samples).mean(axis=0) ** 2  # all-identical replicates
    S[np.diag_indices(9)] += jitter * d + floor
    return S


def _make(ell: Ellipsoid, samples: np.ndarray, jitter: float) -> GeometryEstimate:
    return GeometryEstimate(
        ellipsoid=ell,
        center_hat=ell.center,
        L_hat=ell.L,
        Sigma=_covariance(samples, jitter),
        samples=samples,
    )


def _check_common(n_boot: int, jitter: float) -> None:
    if isinstance(n_boot, bool) or not isinstance(n_boot, int | np.integer) or n_boot < 2:
        raise ConfigError("n_boot", n_boot, "an integer >= 2 (the paper-scale default is 30)")
    if not np.isfinite(jitter) or jitter < 0:
        raise ConfigError("jitter", jitter, "a small non-negative relative ridge, e.g. 1e-6")


def estimate_geometry(
    points: np.ndarray,
    weights: np.ndarray | None,
    *,
    prior_center: np.ndarray | None,
    prior_radius: float | None,
    n_boot: int = 30,
    rng: np.random.Generator | None = None,
    lam: float | None = None,
    jitter: float = 1e-6,
) -> GeometryEstimate:
    """Fit the ellipsoid and estimate the covariance of ``(p_c, S)`` by the bootstrap.

    Args:
        points: (N, 3) mm, robot frame.
        weights: (N,) mm^-2 (1/sigma^2), or None (equal, scale estimated, see
            ``fit_ellipsoid``).
        prior_center: (3,) mm, prior sphere centre (None: unregularised, not advised on a
            small patch).
        prior_radius: mm, prior sphere radius (None with ``prior_center``).
        n_boot: number of bootstrap replicates, >= 2.
        rng: random generator for the resampling (seed 0 when None, for reproducibility).
        lam: regularisation gain, mm^-2, as in ``fit_ellipsoid`` (default fit).
        jitter: relative ridge added to the diagonal of ``Sigma``.
    Returns:
        A ``GeometryEstimate``; ``center_hat`` and ``L_hat`` are those of the fit on all
        points (the bootstrap mean of a nonlinear estimator is biased), ``Sigma`` the
        covariance of the replicates about their mean.
    """
    _check_common(n_boot, jitter)
    ell = fit_ellipsoid(
        points, weights, prior_center=prior_center, prior_radius=prior_radius, lam=lam
    )
    P, w = _validate_inputs(points, weights)
    c0, r0, lam_f = _validate_prior(prior_center, prior_radius, lam, DEFAULT_LAM)
    gen = rng if rng is not None else np.random.default_rng(0)
    N = P.shape[0]
    # Resampling with replacement = reweighting by multinomial counts; all replicates share
    # the points, so the refits batch into one solver call.
    counts = gen.multinomial(N, np.full(N, 1.0 / N), size=n_boot)
    wb = w[None, :] * counts
    theta_p, d2 = (None, None) if c0 is None else _prior_terms(c0, r0)
    theta0 = np.broadcast_to(ell.theta, (n_boot, 9)).copy()
    samples, _ = _lm(theta0, P, wb, theta_p, d2, lam_f, max_iter=25, tol=_REFIT_TOL)
    return _make(ell, samples, jitter)


def estimate_geometry_repeated(
    point_sets: np.ndarray,
    weight_sets: np.ndarray | None,
    *,
    prior_center: np.ndarray | None,
    prior_radius: float | None,
    lam: float | None = None,
    jitter: float = 1e-6,
) -> GeometryEstimate:
    """Fit on all sets pooled; ``Sigma`` from one refit per set of repeated predictions.

    Args:
        point_sets: (R, N, 3) mm, R >= 2 repeated sets of N points (e.g. several frames).
        weight_sets: (R, N) mm^-2, or None (equal within a set, scale estimated per set).
        prior_center, prior_radius, lam, jitter: as in ``estimate_geometry``.
    Returns:
        A ``GeometryEstimate`` whose ``ellipsoid`` is the fit on all R*N points.
    """
    Ps = _as_float_array("point_sets", point_sets, (None, None, 3))
    R, N = Ps.shape[:2]
    _check_common(R, jitter)
    if weight_sets is not None:
        Ws = np.asarray(weight_sets, dtype=np.float64)
        if Ws.shape != (R, N):
            raise GeometryError(f"weight_sets must have shape ({R}, {N}), got {Ws.shape}")
    # Validates every set; None weights are estimated per set as in ``fit_ellipsoid``.
    Ws = np.stack(
        [_validate_inputs(Ps[r], None if weight_sets is None else Ws[r])[1] for r in range(R)]
    )
    ell = fit_ellipsoid(
        Ps.reshape(-1, 3),
        Ws.reshape(-1),
        prior_center=prior_center,
        prior_radius=prior_radius,
        lam=lam,
    )
    c0, r0, lam_f = _validate_prior(prior_center, prior_radius, lam, DEFAULT_LAM)
    theta_p, d2 = (None, None) if c0 is None else _prior_terms(c0, r0)
    theta0 = np.broadcast_to(ell.theta, (R, 9)).copy()
    samples, _ = _lm(theta0, Ps, Ws, theta_p, d2, lam_f, max_iter=25, tol=_REFIT_TOL)
    return _make(ell, samples, jitter)


def estimate_from_predictor(
    predictor: Predictor,
    image: np.ndarray,
    tip_p: np.ndarray,
    goal_px: np.ndarray,
    *,
    prior_center: np.ndarray | None,
    prior_radius: float | None,
    sigma2_table: Sigma2Table | None = None,
    n: int = 200,
    pattern: str = "disc",
    radius_px: float = 30.0,
    n_boot: int = 30,
    lam: float | None = None,
    rng: np.random.Generator | None = None,
    normal: np.ndarray = (0.0, 0.0, 1.0),
    combine: str = "max",
    jitter: float = 1e-6,
) -> GeometryEstimate:
    """The paper's geometry step in one call: sample, predict, fit, bootstrap.

    ``n`` goal pixels around ``goal_px`` go through ``predictor.predict`` in one batch
    (``sample_points``); the points ``tip_p + d_hat``, weighted ``1/sigma^2`` by distance group,
    are fitted with the prior and bootstrapped (``estimate_geometry``).  Use
    ``result.chance_constraint(alpha)`` for the controller.

    Args:
        predictor: a ``Predictor`` (``retnav.model.predictor`` or the oracle).
        image: (H, W, 3) uint8 RGB top-down frame.
        tip_p: (3,) mm, robot frame, the tip when ``image`` was taken.
        goal_px: (2,) clicked goal, pixels (u right, v down).
        prior_center, prior_radius: the prior sphere (mm, robot frame), e.g. from anatomy.
        sigma2_table: variances by distance group (``Sigma2Table.from_artifact``), or None to
            weight by the predictor's own std.
        n, pattern, radius_px: see ``sample_goal_pixels`` (the paper: >= 200 pixels).
        n_boot, lam, jitter: see ``estimate_geometry``.
        rng: random generator for the pattern's rotation and the bootstrap (seed 0 if None).
        normal, combine: see ``Sigma2Table.weights_for``.
    Returns:
        A ``GeometryEstimate`` (robot frame, mm).
    Raises:
        GeometryError: bad image, pixels off the image, bad predictions, or a failed fit.
    """
    gen = rng if rng is not None else np.random.default_rng(0)
    pts, w = sample_points(
        predictor,
        image,
        tip_p,
        goal_px,
        n,
        pattern=pattern,
        radius_px=radius_px,
        sigma2_table=sigma2_table,
        rng=gen,
        normal=normal,
        combine=combine,
    )
    return estimate_geometry(
        pts,
        w,
        prior_center=prior_center,
        prior_radius=prior_radius,
        n_boot=n_boot,
        rng=gen,
        lam=lam,
        jitter=jitter,
    )
