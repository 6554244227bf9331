"""`retnav-bench geometry`: ellipsoid fit, chance constraint and geometry estimate timings.

Also home of the paper's hard case (``paper_case``): about 200 noisy points on a 1.5 x 2.0 mm
patch near the bottom of a rotated eye-sized ellipsoid, with a prior sphere from anatomy that
is off by up to 1 mm per axis (centre) and 0.5 mm (radius).  The tests and the docs use it.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from retnav.geometry.chance import ChanceConstraint
from retnav.geometry.ellipsoid import Ellipsoid, fit_ellipsoid
from retnav.geometry.sampling import Sigma2Table
from retnav.geometry.uncertainty import estimate_from_predictor, estimate_geometry

__all__ = ["PatchCase", "paper_case", "run", "surface_errors", "surface_rms"]


@dataclass(frozen=True, eq=False)
class PatchCase:
    """One synthetic geometry-estimation problem (all mm, robot frame, camera along -z).

    Attributes:
        truth: the true retina ellipsoid.
        points: (N, 3) noisy surface points.
        weights: (N,) mm^-2, 1/sigma^2.
        sigma: (N,) mm, the per-axis noise standard deviation of each point.
        prior_center: (3,) prior sphere centre.
        prior_radius: prior sphere radius.
        patch_center: (2,) (x, y) of the patch centre.
        patch_size: (2,) (x, y) extent of the patch.
    """

    truth: Ellipsoid
    points: np.ndarray
    weights: np.ndarray
    sigma: np.ndarray
    prior_center: np.ndarray
    prior_radius: float
    patch_center: np.ndarray
    patch_size: np.ndarray


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def paper_case(
    rng: np.random.Generator,
    sigma: float | tuple[float, float] = 0.03,
    n: int = 200,
    semi_axes_range: tuple[float, float] = (10.5, 12.5),
    patch_size: tuple[float, float] = (1.5, 2.0),
    prior_center_err: float = 1.0,
    prior_radius_err: float = 0.5,
    bottom_offset: float = 0.5,
) -> PatchCase:
    """Draw the paper's hard case.

    Args:
        rng: random generator.
        sigma: mm, isotropic noise per axis; a (lo, hi) pair draws each point's sigma
            uniformly in it (the weights follow).
        n: number of points.
        semi_axes_range: mm, each true semi-axis is uniform in it; the rotation is uniform.
        patch_size: mm, (x, y) size of the sampled patch.
        prior_center_err: mm, the prior centre is off by U(-err, err) per axis.
        prior_radius_err: mm, the prior radius is the mean semi-axis + U(-err, err).
        bottom_offset: mm, the patch centre is the lowest point + U(-off, off) in x and y.
    Returns:
        A ``PatchCase``.
    """
    a = rng.uniform(*semi_axes_range, size=3)
    R = _random_rotation(rng)
    c = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), 11.5])
    truth = Ellipsoid.from_axes(c, a, R)
    Minv = np.linalg.inv(truth.M)
    lowest = c - Minv[:, 2] / np.sqrt(Minv[2, 2])
    pc = lowest[:2] + rng.uniform(-bottom_offset, bottom_offset, size=2)
    size = np.asarray(patch_size, dtype=float)
    xy = pc + (rng.random((n, 2)) - 0.5) * size
    z = truth.surface_z(xy)
    sig = np.full(n, float(sigma)) if np.isscalar(sigma) else rng.uniform(*sigma, size=n)
    pts = np.column_stack([xy, z]) + rng.standard_normal((n, 3)) * sig[:, None]
    return PatchCase(
        truth=truth,
        points=pts,
        weights=1.0 / sig**2,
        sigma=sig,
        prior_center=c + rng.uniform(-prior_center_err, prior_center_err, 3),
        prior_radius=float(a.mean() + rng.uniform(-prior_radius_err, prior_radius_err)),
        patch_center=pc,
        patch_size=size,
    )


def surface_rms(fit: Ellipsoid, case: PatchCase, size_mm: np.ndarray, grid: int = 31) -> float:
    """RMS (mm) over a ``grid`` x ``grid`` (x, y) grid of size ``size_mm`` (2,) centred on the
    patch of the lower-sheet z difference fit - truth (the error along the camera axis).

    Raises:
        GeometryError: the fitted ellipsoid does not cover the whole grid.
    """
    gx = np.linspace(-0.5, 0.5, grid) * size_mm[0]
    gy = np.linspace(-0.5, 0.5, grid) * size_mm[1]
    xy = case.patch_center + np.stack(np.meshgrid(gx, gy), -1).reshape(-1, 2)
    dz = fit.surface_z(xy) - case.truth.surface_z(xy)
    return float(np.sqrt(np.mean(dz**2)))


def surface_errors(
    fit: Ellipsoid, case: PatchCase, neighbourhood_mm: float = 3.0, grid: int = 31
) -> tuple[float, float]:
    """RMS (mm) of the lower-sheet z difference fit - truth over the patch and over a square
    neighbourhood (side ``neighbourhood_mm``) centred on it (see ``surface_rms``)."""
    return (
        surface_rms(fit, case, case.patch_size, grid),
        surface_rms(fit, case, np.array([neighbourhood_mm, neighbourhood_mm]), grid),
    )


def _times_ms(fn: Callable[[], object], repeats: int, inner: int = 1) -> np.ndarray:
    """Per-call times (ms) of ``repeats`` batches of ``inner`` calls, after one warm-up."""
    fn()  # warm caches and lazy imports
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(inner):
            fn()
        times.append((time.perf_counter() - t0) / inner)
    return 1e3 * np.asarray(times)


class _ReplayPredictor:
    """A ``Predictor`` that returns precomputed predictions (the network is excluded)."""

    def __init__(self, d_mm: np.ndarray, std_mm: np.ndarray) -> None:
        self.d_mm, self.std_mm = d_mm, std_mm

    def predict(self, image: np.ndarray, goal_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The first ``len(goal_px)`` stored predictions (mm), whatever the image."""
        n = len(goal_px)
        return self.d_mm[:n], self.std_mm[:n]


def run(small: bool = False) -> list[dict]:
    """Time the geometry stage; returns one row of medians over repeats (``*_min_ms``: the
    fastest repeat, less sensitive to other load on the machine).

    ``fit_ms``: ``fit_ellipsoid`` (default method, with the prior) on 200 points.
    ``fit_algebraic_ms``: the paper's algebraic fit alone.
    ``constraint_ms``: ``value_and_gradient`` of the default (design-point) chance constraint
    on a 50-knot trajectory; ``constraint_linear_ms``: the same for the paper's formula.
    ``hessian_ms``: the default constraint's Gauss-Newton ``hessian`` on that trajectory.
    ``estimate_ms``: ``estimate_from_predictor`` with 200 goal pixels, 30 bootstrap refits
    and a predictor that replays precomputed predictions: goal-pixel sampling + points and
    weights + fit + uncertainty, excluding the network.
    """
    rng = np.random.default_rng(0)
    n, knots, n_boot = 200, 50, 30
    repeats = 5 if small else 50
    case = paper_case(rng, n=n)
    prior = dict(prior_center=case.prior_center, prior_radius=case.prior_radius)

    fit_t = _times_ms(lambda: fit_ellipsoid(case.points, case.weights, **prior), repeats, 5)
    alg_t = _times_ms(
        lambda: fit_ellipsoid(case.points, case.weights, method="algebraic", **prior), repeats
    )

    est = estimate_geometry(case.points, case.weights, n_boot=n_boot, rng=rng, **prior)
    cc = ChanceConstraint.from_estimate(est, alpha=0.99)
    cc_lin = ChanceConstraint.from_estimate(est, alpha=0.99, method="linear")
    top = case.points.mean(axis=0) + np.array([0.0, 0.0, 2.0])
    traj = top + np.linspace(0.0, 1.0, knots)[:, None] * (case.points.mean(axis=0) - top)
    inner = 20 if small else 200
    con_t = _times_ms(lambda: cc.value_and_gradient(traj), repeats, inner)
    lin_t = _times_ms(lambda: cc_lin.value_and_gradient(traj), repeats, inner)
    hess_t = _times_ms(lambda: cc.hessian(traj), repeats, inner)

    # Predictions the network would have returned for the sampled pixels: d = surface
    # point - tip, with the table's group variances (the network itself is excluded).
    tip = top
    predictor = _ReplayPredictor(case.points - tip, np.full((n, 3), 0.03))
    table = Sigma2Table(
        edges_mm=np.array([0.0, 1.0, 3.0, np.inf]), variances_mm2=np.array([0.02, 0.03, 0.05]) ** 2
    )
    image = np.zeros((480, 640, 3), dtype=np.uint8)
    goal = np.array([320.0, 240.0])

    def estimate() -> object:
        """One geometry step as navigation runs it, minus the network."""
        return estimate_from_predictor(
            predictor, image, tip, goal, sigma2_table=table, n=n, n_boot=n_boot, rng=rng, **prior
        )

    est_t = _times_ms(estimate, 3 if small else 15)
    med = {
        k: float(np.median(v))
        for k, v in dict(fit=fit_t, alg=alg_t, con=con_t, lin=lin_t, hess=hess_t, est=est_t).items()
    }
    row = {
        "benchmark": "geometry",
        "n_points": n,
        "n_knots": knots,
        "n_boot": n_boot,
        "fit_ms": med["fit"],
        "fit_min_ms": float(fit_t.min()),
        "fit_algebraic_ms": med["alg"],
        "constraint_ms": med["con"],
        "constraint_min_ms": float(con_t.min()),
        "constraint_linear_ms": med["lin"],
        "hessian_ms": med["hess"],
        "estimate_ms": med["est"],
        "estimate_min_ms": float(est_t.min()),
        "fit_goal_ms": 1.0,
        "constraint_goal_ms": 0.1,
        "estimate_goal_ms": 50.0,
        "load_avg_1min": float(os.getloadavg()[0]),
    }
    return [row]
