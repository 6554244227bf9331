"""Sampling points of the retina around a clicked goal through a depth predictor.

The paper collects more than 200 points around the goal: goal pixels around the click are
fed, in one batch, to the goal-conditioned network, which predicts ``d = goal - tip`` (mm,
robot frame) for each; the retina point is ``p_tip + d``.  Each point is weighted by
``1 / sigma^2``, ``sigma^2`` the validation error variance of the network for the predicted
distance's group (``Sigma2Table``).

Pixels: u to the right, v down (image frame).  Points: mm, robot frame.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from itertools import pairwise
from typing import Any, Protocol

import numpy as np

from retnav.errors import ConfigError, DataError, GeometryError

__all__ = [
    "PATTERNS",
    "Predictor",
    "Sigma2Table",
    "points_from_predictions",
    "sample_goal_pixels",
    "sample_points",
]

PATTERNS = ("disc", "grid", "rings", "random")
_GOLDEN_ANGLE = np.pi * (3.0 - np.sqrt(5.0))
_COMBINE = ("max", "sum", "table")


class Predictor(Protocol):
    """Anything that predicts tip-to-goal vectors for a batch of goal pixels."""

    def predict(self, image: np.ndarray, goal_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``image`` (H, W, 3) uint8 RGB, ``goal_px`` (n, 2) pixels (u right, v down) ->
        ``d_mm`` (n, 3) = goal - tip in the robot frame and its std ``std_mm`` (n, 3)."""
        ...


def _unit_normal(normal: Any) -> np.ndarray:
    n = np.asarray(normal, dtype=np.float64)
    if n.shape != (3,) or not np.all(np.isfinite(n)) or np.linalg.norm(n) == 0:
        raise ConfigError("normal", normal, "a finite nonzero 3-vector (robot frame)")
    return n / np.linalg.norm(n)


@dataclass(frozen=True, eq=False)
class Sigma2Table:
    """Validation error variance of the predictor by distance group.

    Attributes:
        edges_mm: (G + 1,) increasing group edges of the predicted distance ``|d|`` in mm,
            ``edges_mm[0] >= 0``; the last may be ``inf``.  Group g is
            ``edges_mm[g] <= |d| < edges_mm[g + 1]``.
        variances_mm2: (G,) scalar or (G, 3) per-axis (robot x, y, z) variances, mm^2, > 0.
    """

    edges_mm: np.ndarray
    variances_mm2: np.ndarray

    def __post_init__(self) -> None:
        e = np.asarray(self.edges_mm, dtype=np.float64).copy()
        v = np.asarray(self.variances_mm2, dtype=np.float64).copy()
        if e.ndim != 1 or e.size < 2:
            raise ConfigError(
                "Sigma2Table.edges_mm",
                self.edges_mm,
                "at least two increasing edges in mm, e.g. [0, 1, 3, inf]",
            )
        if np.isnan(e).any() or e[0] < 0 or np.isinf(e[:-1]).any() or np.any(np.diff(e) <= 0):
            raise ConfigError(
                "Sigma2Table.edges_mm",
                e.tolist(),
                "strictly increasing, starting >= 0, only the last may be inf",
            )
        G = e.size - 1
        if v.shape not in ((G,), (G, 3)):
            raise ConfigError(
                "Sigma2Table.variances_mm2", v.shape, f"shape ({G},) or ({G}, 3) for {G} groups"
            )
        if not np.all(np.isfinite(v)) or np.any(v <= 0):
            raise ConfigError(
                "Sigma2Table.variances_mm2", v.tolist(), "finite positive variances in mm^2"
            )
        e.setflags(write=False)
        v.setflags(write=False)
        object.__setattr__(self, "edges_mm", e)
        object.__setattr__(self, "variances_mm2", v)

    @classmethod
    def constant(cls, variance_mm2: float | np.ndarray) -> Sigma2Table:
        """One group for every distance, scalar or (3,) per-axis variance in mm^2."""
        v = np.asarray(variance_mm2, dtype=np.float64)
        return cls(np.array([0.0, np.inf]), v[None] if v.ndim else v.reshape(1))

    @classmethod
    def from_validation(
        cls, distances_mm: np.ndarray, errors_mm: np.ndarray, edges_mm: np.ndarray
    ) -> Sigma2Table:
        """Per-axis variances from validation errors grouped by true distance.

        Args:
            distances_mm: (M,) distance of each validation sample, mm.
            errors_mm: (M, 3) prediction error (predicted - true d), mm, robot frame.
            edges_mm: (G + 1,) group edges, mm.
        Raises:
            DataError: a group with fewer than 2 samples, or non-finite data.
        """
        d = np.asarray(distances_mm, dtype=np.float64)
        err = np.asarray(errors_mm, dtype=np.float64)
        if d.ndim != 1 or err.shape != (d.size, 3):
            raise DataError(
                f"validation distances (M,) and errors (M, 3) expected, got "
                f"{d.shape} and {err.shape}"
            )
        if not (np.all(np.isfinite(d)) and np.all(np.isfinite(err))):
            raise DataError("validation distances or errors contain NaN or inf")
        e = np.asarray(edges_mm, dtype=np.float64)
        g = np.searchsorted(e, d, side="right") - 1
        var = np.empty((e.size - 1, 3))
        for k in range(e.size - 1):
            sel = g == k
            if sel.sum() < 2:
                raise DataError(
                    f"distance group [{e[k]}, {e[k + 1]}) mm has {int(sel.sum())} "
                    "validation samples; need at least 2 to estimate a variance"
                )
            var[k] = np.mean(err[sel] ** 2, axis=0)
        return cls(e, np.maximum(var, 1e-12))

    @classmethod
    def from_artifact(cls, table: Mapping[str, Any]) -> Sigma2Table:
        """From a model artifact's ``sigma2_table`` sidecar entry.

        The sidecar format (see ``retnav.model.predictor.group_sigma2``) is
        ``{"edges_mm": [e0, ..., eG], "sigma2_mm2": (G, 3)}``, the last edge possibly the
        string ``"inf"``.  As there, distances below the first edge fall in the first group and
        beyond the last in the last group: the outer edges become 0 and inf.  Variances are
        floored at 1e-12 mm^2 (a zero validation error would give an infinite weight).

        Raises:
            ConfigError: a table without those keys, or with inconsistent shapes.
        """
        try:
            e = np.asarray([float(x) for x in table["edges_mm"]], dtype=np.float64)
            v = np.asarray(table["sigma2_mm2"], dtype=np.float64)
        except (KeyError, TypeError, ValueError) as exc:
            raise ConfigError(
                "sigma2_table", table, '{"edges_mm": [G + 1 edges], "sigma2_mm2": (G, 3)}'
            ) from exc
        if e.ndim != 1 or e.size < 2:
            raise ConfigError("sigma2_table.edges_mm", e.tolist(), "at least two edges in mm")
        e = e.copy()
        e[0], e[-1] = 0.0, np.inf
        # Zeros are floored; negative or non-finite values reach the constructor's check.
        return cls(e, np.where(v == 0.0, 1e-12, v))

    @classmethod
    def robust_from_error_table(cls, table: Mapping[str, Any]) -> Sigma2Table:
        """Per-axis variances (1.4826 x median |error|)^2 by distance group, from a sidecar's
        ``val_error_table`` (``{"groups": [{"lo_mm", "hi_mm", "median_abs_mm": (3,) or
        null}]}``, written by ``retnav-evaluate``): the spread of the errors' core, which the
        validation's few gross misses do not inflate as they do the variance. An empty group
        (null) takes its nearest non-empty group's; outer edges become 0 and inf, as in
        :meth:`from_artifact`. Variances (G, 3) mm^2, robot frame.

        Raises:
            ConfigError: a table without those keys, with groups that do not follow one
                another, or with no group measured.
        """
        try:
            groups = list(table["groups"])
            e = [float(groups[0]["lo_mm"]), *(float(g["hi_mm"]) for g in groups)]
            if any(float(a["hi_mm"]) != float(b["lo_mm"]) for a, b in pairwise(groups)):
                raise ValueError("the groups do not follow one another")
            rows = [None if g["median_abs_mm"] is None else [float(x) for x in g["median_abs_mm"]]
                    for g in groups]
            full = [i for i, r in enumerate(rows) if r is not None]
            if not full or any(len(rows[i]) != 3 for i in full):
                raise ValueError("no group measured, or a median_abs_mm that is not (x, y, z)")
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise ConfigError(
                "val_error_table", str(table)[:200],
                '{"groups": [{"lo_mm", "hi_mm", "median_abs_mm": [x, y, z]}, ...]} '
                f"(run retnav-evaluate on the artifact; {exc})") from exc
        m = np.asarray([rows[min(full, key=lambda j: abs(j - i))] for i in range(len(rows))])
        edges = np.asarray(e, dtype=np.float64)
        edges[0], edges[-1] = 0.0, np.inf
        return cls(edges, np.maximum((1.4826 * m) ** 2, 1e-12))

    def groups_for(self, distances_mm: np.ndarray) -> np.ndarray:
        """Group index (n,) int of each distance (n,) mm.

        Raises:
            GeometryError: a distance that is NaN or outside ``[edges[0], edges[-1])``.
        """
        d = np.asarray(distances_mm, dtype=np.float64)
        if not np.all(np.isfinite(d)):
            raise GeometryError("distances contain NaN or inf; expected finite mm")
        e = self.edges_mm
        bad = (d < e[0]) | (d >= e[-1])
        if np.any(bad):
            raise GeometryError(
                f"distances {d[bad][:3].tolist()} mm fall outside the table's "
                f"groups [{e[0]}, {e[-1]}) mm"
            )
        return np.searchsorted(e, d, side="right") - 1

    def variances_for(self, distances_mm: np.ndarray) -> np.ndarray:
        """Variance of each distance's group: (n,) or (n, 3) mm^2 (as the table)."""
        return self.variances_mm2[self.groups_for(distances_mm)]

    def weights_for(
        self,
        distances_mm: np.ndarray,
        normal: np.ndarray = (0.0, 0.0, 1.0),
        d_std: np.ndarray | None = None,
        combine: str = "max",
    ) -> np.ndarray:
        """Fit weights ``1 / sigma_n^2`` (n,) mm^-2 for points at the given distances.

        ``sigma_n^2`` is the variance along ``normal`` (the retina's normal; the camera axis
        robot z by default, right near the bottom of the eye): ``sum_k n_k^2 var_k`` for
        per-axis variances.

        Args:
            distances_mm: (n,) predicted distances ``|d|``, mm.
            normal: (3,) direction along which errors matter, robot frame.
            d_std: (n, 3) optional per-prediction std, mm (e.g. the spread of the network's
                bins), combined with the table as ``combine`` says: "max" (default; the
                larger of the two variances, no double counting), "sum" (in quadrature)
                or "table" (ignore ``d_std``).
        """
        if combine not in _COMBINE:
            raise ConfigError("combine", combine, " | ".join(repr(c) for c in _COMBINE))
        n2 = _unit_normal(normal) ** 2
        var = self.variances_for(distances_mm)
        var_n = var @ n2 if var.ndim == 2 else var
        if d_std is not None and combine != "table":
            s = np.asarray(d_std, dtype=np.float64)
            if s.shape != (var_n.size, 3):
                raise GeometryError(f"d_std must have shape ({var_n.size}, 3), got {s.shape}")
            if not np.all(np.isfinite(s)) or np.any(s < 0):
                raise GeometryError("d_std must be finite and >= 0 mm")
            s_n = (s * s) @ n2
            var_n = np.maximum(var_n, s_n) if combine == "max" else var_n + s_n
        return 1.0 / var_n


def sample_goal_pixels(
    goal_px: np.ndarray,
    n: int = 200,
    pattern: str = "disc",
    radius_px: float = 30.0,
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """Goal pixels around a clicked goal.

    Patterns (all within ``radius_px`` of the goal):
      * "disc": Vogel (sunflower) spiral, uniform density, deterministic; the first pixel is
        nearest the goal.
      * "grid": square lattice over the square of half-width ``radius_px``, the ``n`` nodes
        nearest the goal kept.
      * "rings": the goal and concentric rings, points per ring proportional to its radius.
      * "random": uniform in the disc (``rng``; a fixed seed 0 when None).
    For "disc" and "rings" a given ``rng`` also rotates the pattern at random.

    Args:
        goal_px: (2,) pixels (u right, v down).
        n: number of pixels, >= 1.
        pattern: one of ``PATTERNS``.
        radius_px: > 0, pixels.
        rng: random generator or None.
    Returns:
        (n, 2) pixels, float.
    """
    g = np.asarray(goal_px, dtype=np.float64)
    if g.shape != (2,) or not np.all(np.isfinite(g)):
        raise ConfigError("goal_px", goal_px, "a finite (u, v) pixel pair")
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
        raise ConfigError("n", n, "a positive integer number of pixels (the paper uses 200)")
    if not np.isfinite(radius_px) or radius_px <= 0:
        raise ConfigError("radius_px", radius_px, "a positive number of pixels")
    if pattern not in PATTERNS:
        raise ConfigError("pattern", pattern, " | ".join(repr(p) for p in PATTERNS))
    R = float(radius_px)
    phase = 0.0 if rng is None else float(rng.uniform(0.0, 2.0 * np.pi))
    if pattern == "disc":
        k = np.arange(n)
        r = R * np.sqrt((k + 0.5) / n)
        t = k * _GOLDEN_ANGLE + phase
        off = np.column_stack([r * np.cos(t), r * np.sin(t)])
    elif pattern == "grid":
        m = int(np.ceil(np.sqrt(n)))
        lin = np.linspace(-R, R, m) if m > 1 else np.zeros(1)
        uu, vv = np.meshgrid(lin, lin)
        off = np.column_stack([uu.ravel(), vv.ravel()])
        # Stable order: nearest first, ties broken by angle, so the kept set is symmetric.
        order = np.lexsort((np.arctan2(off[:, 1], off[:, 0]), np.round(np.hypot(*off.T), 9)))
        off = off[order[:n]]
    elif pattern == "rings":
        off = [np.zeros((1, 2))]
        if n > 1:
            K = max(1, int(round(np.sqrt((n - 1) / np.pi))))
            counts = np.floor((n - 1) * np.arange(1, K + 1) / (K * (K + 1) / 2)).astype(int)
            counts[-1] += (n - 1) - counts.sum()
            for k, c in enumerate(counts, start=1):
                if c == 0:
                    continue
                t = 2.0 * np.pi * np.arange(c) / c + phase + 0.5 * k
                off.append(R * k / K * np.column_stack([np.cos(t), np.sin(t)]))
        off = np.concatenate(off)
    else:  # random
        gen = rng if rng is not None else np.random.default_rng(0)
        r = R * np.sqrt(gen.random(n))
        t = 2.0 * np.pi * gen.random(n)
        off = np.column_stack([r * np.cos(t), r * np.sin(t)])
    return g + off


def points_from_predictions(
    tip_p: np.ndarray,
    d_hat: np.ndarray,
    d_std: np.ndarray | None,
    sigma2_table: Sigma2Table | None,
    *,
    normal: np.ndarray = (0.0, 0.0, 1.0),
    combine: str = "max",
) -> tuple[np.ndarray, np.ndarray]:
    """Retina points ``p_tip + d_hat`` and their weights.

    Args:
        tip_p: (3,) mm, robot frame, tool tip when the image was taken.
        d_hat: (n, 3) mm, predicted goal - tip for each sampled pixel.
        d_std: (n, 3) mm, per-prediction std, or None.
        sigma2_table: variances by distance group; None to weight by ``d_std`` alone.
        normal, combine: see ``Sigma2Table.weights_for``.
    Returns:
        points (n, 3) mm and weights (n,) mm^-2.
    Raises:
        GeometryError: bad shapes, NaN/inf predictions, or no way to weight the points.
    """
    tip = np.asarray(tip_p, dtype=np.float64)
    d = np.asarray(d_hat, dtype=np.float64)
    if tip.shape != (3,) or not np.all(np.isfinite(tip)):
        raise GeometryError(f"tip_p must be a finite (3,) mm vector, got {tip_p!r}")
    if d.ndim != 2 or d.shape[1] != 3:
        raise GeometryError(f"d_hat must have shape (n, 3) mm, got {d.shape}")
    if not np.all(np.isfinite(d)):
        bad = np.flatnonzero(~np.all(np.isfinite(d), axis=1))[:5].tolist()
        raise GeometryError(f"predictions d_hat contain NaN or inf (rows {bad})")
    points = tip + d
    dist = np.linalg.norm(d, axis=1)
    if sigma2_table is not None:
        w = sigma2_table.weights_for(dist, normal=normal, d_std=d_std, combine=combine)
    else:
        if d_std is None:
            raise ConfigError(
                "sigma2_table", None, "a Sigma2Table, or per-prediction d_std to weight by"
            )
        s = np.asarray(d_std, dtype=np.float64)
        if s.shape != d.shape or not np.all(np.isfinite(s)):
            raise GeometryError(f"d_std must be a finite array of shape {d.shape}, got {s.shape}")
        var_n = (s * s) @ (_unit_normal(normal) ** 2)
        if np.any(var_n <= 0):
            raise GeometryError(
                "d_std is zero along the normal for some points: weights "
                "would be infinite; pass a sigma2_table"
            )
        w = 1.0 / var_n
    return points, w


def sample_points(
    predictor: Predictor,
    image: np.ndarray,
    tip_p: np.ndarray,
    goal_px: np.ndarray,
    n: int = 200,
    *,
    pattern: str = "disc",
    radius_px: float = 30.0,
    sigma2_table: Sigma2Table | None = None,
    rng: np.random.Generator | None = None,
    normal: np.ndarray = (0.0, 0.0, 1.0),
    combine: str = "max",
) -> tuple[np.ndarray, np.ndarray]:
    """Sample ``n`` goal pixels around ``goal_px`` and turn them into weighted points.

    Calls ``predictor.predict(image, goal_px_batch)`` once, with the (n, 2) pixel batch.

    Args:
        predictor: a ``Predictor``.
        image: (H, W, 3) uint8 RGB top-down frame.
        tip_p: (3,) mm, robot frame, the tip when ``image`` was taken.
        goal_px: (2,) the clicked goal, pixels (u right, v down).
        n, pattern, radius_px, rng: see ``sample_goal_pixels``.
        sigma2_table, normal, combine: see ``points_from_predictions``.
    Returns:
        points (n, 3) mm and weights (n,) mm^-2.
    Raises:
        GeometryError: an image of the wrong kind, pixels outside it, or bad predictions.
    """
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise GeometryError(
            f"image must be an (H, W, 3) uint8 RGB array, got shape {img.shape} dtype {img.dtype}"
        )
    px = sample_goal_pixels(goal_px, n=n, pattern=pattern, radius_px=radius_px, rng=rng)
    H, W = img.shape[:2]
    outside = (px[:, 0] < 0) | (px[:, 0] > W - 1) | (px[:, 1] < 0) | (px[:, 1] > H - 1)
    if np.any(outside):
        raise GeometryError(
            f"{int(outside.sum())} sampled pixels fall outside the {W}x{H} "
            f"image (e.g. {px[outside][0].tolist()}); move the goal or reduce "
            f"radius_px={radius_px}"
        )
    out = predictor.predict(img, px)
    try:
        d_hat, d_std = out
    except (TypeError, ValueError) as exc:
        raise GeometryError("predictor.predict must return (d_mm (n, 3), std_mm (n, 3))") from exc
    d_hat = np.asarray(d_hat, dtype=np.float64)
    if d_hat.shape != (n, 3):
        raise GeometryError(f"predictor returned d of shape {d_hat.shape}, expected ({n}, 3)")
    return points_from_predictions(
        tip_p, d_hat, d_std, sigma2_table, normal=normal, combine=combine
    )
