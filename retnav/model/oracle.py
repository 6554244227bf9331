"""An oracle depth predictor: the world's ground truth plus a modelled network error.

For controller studies without a trained network. :class:`ErrorModel` describes the
network's error as a per-axis bias and a per-axis Gaussian noise whose standard deviation
(and bias) vary piecewise-linearly with the tip-to-goal distance |d|, as the paper's box
plot shows (errors shrink near the retina). It is fitted from an evaluation table: the
distance-group edges and, per group, the per-axis mean (signed) error and its standard
deviation (:meth:`ErrorModel.from_table`), or the mean absolute error alone
(:meth:`ErrorModel.from_mae`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from retnav.errors import ConfigError, DataError

#: The evaluation's default distance groups (mm): 0-0.5, 0.5-1, 1-2, 2-4, 4+.
DEFAULT_EDGES_MM = (0.0, 0.5, 1.0, 2.0, 4.0, math.inf)


def _array(name: str, value: Any, shape: tuple[int, ...], *, nonneg: bool = False) -> np.ndarray:
    a = np.asarray(value, dtype=np.float64)
    if a.shape != shape:
        raise ConfigError(name, np.asarray(value).tolist(), f"an array of shape {shape}")
    if not np.isfinite(a).all() or (nonneg and (a < 0).any()):
        raise ConfigError(name, a.tolist(), "finite values" + (" >= 0 (mm)" if nonneg else ""))
    return a


@dataclass(frozen=True)
class ErrorModel:
    """Per-axis bias and noise std as piecewise-linear functions of the distance |d|.

    Attributes:
        distance_mm: (K,) strictly increasing knot distances (mm), K >= 1.
        bias_mm: (K, 3) per-axis bias (mm) at the knots, added to the truth.
        std_mm: (K, 3) per-axis noise standard deviation (mm) at the knots, >= 0.

    Between knots the values are interpolated linearly; beyond the ends they are constant.
    """

    distance_mm: np.ndarray
    bias_mm: np.ndarray
    std_mm: np.ndarray

    def __post_init__(self) -> None:
        k = np.asarray(self.distance_mm, dtype=np.float64).reshape(-1)
        if k.size == 0 or not np.isfinite(k).all() or (k < 0).any() or (np.diff(k) <= 0).any():
            raise ConfigError("error_model.distance_mm", k.tolist(),
                              "a non-empty, strictly increasing list of distances >= 0 (mm)")
        object.__setattr__(self, "distance_mm", k)
        object.__setattr__(self, "bias_mm", _array("error_model.bias_mm", self.bias_mm,
                                                   (k.size, 3)))
        object.__setattr__(self, "std_mm", _array("error_model.std_mm", self.std_mm,
                                                  (k.size, 3), nonneg=True))

    # ------------------------------------------------------------------ constructors
    @classmethod
    def zero(cls) -> ErrorModel:
        """No bias, no noise: the oracle returns the truth."""
        return cls(np.zeros(1), np.zeros((1, 3)), np.zeros((1, 3)))

    @classmethod
    def linear(cls, std_at_0_mm: Sequence[float], std_per_mm: Sequence[float],
               bias_per_mm: Sequence[float] = (0.0, 0.0, 0.0),
               max_distance_mm: float = 10.0) -> ErrorModel:
        """std = std_at_0 + std_per_mm * |d| and bias = bias_per_mm * |d| (per axis), held
        constant beyond ``max_distance_mm``."""
        s0 = _array("error_model.std_at_0_mm", std_at_0_mm, (3,), nonneg=True)
        s1 = _array("error_model.std_per_mm", std_per_mm, (3,))
        b1 = _array("error_model.bias_per_mm", bias_per_mm, (3,))
        if not (math.isfinite(max_distance_mm) and max_distance_mm > 0):
            raise ConfigError("error_model.max_distance_mm", max_distance_mm,
                              "a positive distance (mm)")
        if (s0 + s1 * max_distance_mm < 0).any():
            raise ConfigError("error_model.std_per_mm", s1.tolist(),
                              "slopes that keep the std >= 0 up to max_distance_mm")
        k = np.array([0.0, max_distance_mm])
        return cls(k, np.stack([np.zeros(3), b1 * max_distance_mm]),
                   np.stack([s0, s0 + s1 * max_distance_mm]))

    @staticmethod
    def group_knots(edges_mm: Sequence[float]) -> np.ndarray:
        """Representative distance of each group [e_i, e_{i+1}): its midpoint; an open last
        group [e, inf) gets e + half the previous group's width. (G+1,) edges -> (G,) mm."""
        e = np.asarray(edges_mm, dtype=np.float64).reshape(-1)
        if e.size < 2 or np.isnan(e).any() or e[0] < 0 or (np.diff(e) <= 0).any() or (
            not np.isfinite(e[:-1]).all()
        ):
            raise ConfigError("edges_mm", e.tolist(),
                              "at least two increasing edges >= 0 (mm); only the last may be inf")
        knots = 0.5 * (e[:-1] + e[1:])
        if not math.isfinite(e[-1]):
            prev = e[-2] - e[-3] if e.size >= 3 else 0.0
            knots[-1] = e[-2] + 0.5 * prev
        return knots

    @classmethod
    def from_table(cls, edges_mm: Sequence[float], mean_mm: Any, std_mm: Any) -> ErrorModel:
        """Fit from an evaluation table.

        Args:
            edges_mm: (G + 1,) distance-group edges (mm), e.g. (0, 0.5, 1, 2, 4, inf).
            mean_mm: (G, 3) per-group, per-axis mean signed error (prediction - truth, mm).
            std_mm: (G, 3) per-group, per-axis standard deviation of the error (mm).
        """
        knots = cls.group_knots(edges_mm)
        g = knots.size
        return cls(knots, _array("mean_mm", mean_mm, (g, 3)),
                   _array("std_mm", std_mm, (g, 3), nonneg=True))

    @classmethod
    def from_mae(cls, edges_mm: Sequence[float], mae_mm: Any) -> ErrorModel:
        """Fit from per-group mean absolute errors (G, 3) mm alone (as the paper reports):
        zero bias and std = MAE * sqrt(pi / 2), the std of a zero-mean Gaussian with that
        MAE."""
        knots = cls.group_knots(edges_mm)
        mae = _array("mae_mm", mae_mm, (knots.size, 3), nonneg=True)
        return cls(knots, np.zeros_like(mae), mae * math.sqrt(math.pi / 2.0))

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ErrorModel:
        """Inverse of :meth:`to_dict`."""
        try:
            return cls(data["distance_mm"], data["bias_mm"], data["std_mm"])
        except KeyError as exc:
            raise ConfigError("error_model", dict(data),
                              "a mapping with distance_mm, bias_mm and std_mm") from exc

    def to_dict(self) -> dict[str, list]:
        """JSON-friendly dict of the knots."""
        return {"distance_mm": self.distance_mm.tolist(), "bias_mm": self.bias_mm.tolist(),
                "std_mm": self.std_mm.tolist()}

    # ------------------------------------------------------------------ evaluation
    def at(self, distance_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bias (N, 3) mm and std (N, 3) mm at distances (N,) mm."""
        r = np.asarray(distance_mm, dtype=np.float64).reshape(-1)
        bias = np.stack([np.interp(r, self.distance_mm, self.bias_mm[:, a]) for a in range(3)],
                        axis=1)
        std = np.stack([np.interp(r, self.distance_mm, self.std_mm[:, a]) for a in range(3)],
                       axis=1)
        return bias, std

    def sample(self, d_true: np.ndarray, rng: np.random.Generator
               ) -> tuple[np.ndarray, np.ndarray]:
        """Noisy predictions of true vectors.

        Args:
            d_true: (N, 3) mm, true d = goal - tip (robot frame).
            rng: the random generator (seeded by the caller).

        Returns:
            d_mm (N, 3) = d_true + bias + std * N(0, 1), and the std (N, 3) mm used.
        """
        d = np.asarray(d_true, dtype=np.float64)
        bias, std = self.at(np.linalg.norm(d, axis=1))
        return d + bias + std * rng.standard_normal(d.shape), std


class OraclePredictor:
    """A :class:`retnav.model.predictor.Predictor` that knows the truth.

    Args:
        truth_fn: goal_px (N, 2) source px -> true d (N, 3) mm (goal - tip, robot frame) for
            the current frame; supplied by the simulated world.
        error_model: the modelled network error; ``None`` means :meth:`ErrorModel.zero`.
        seed: seed of the noise generator (same seed, same sequence of predictions).
        min_std_mm: floor on the reported std (mm), e.g. so that 1/sigma^2 weights stay
            finite with the zero model; it does not change the noise drawn.
    """

    def __init__(self, truth_fn: Callable[[np.ndarray], np.ndarray],
                 error_model: ErrorModel | None = None, seed: int = 0,
                 min_std_mm: float = 0.0) -> None:
        if not callable(truth_fn):
            raise ConfigError("truth_fn", truth_fn, "a callable goal_px (N, 2) -> d (N, 3) mm")
        if not (math.isfinite(min_std_mm) and min_std_mm >= 0):
            raise ConfigError("min_std_mm", min_std_mm, "a non-negative number of mm")
        self.truth_fn = truth_fn
        self.error_model = error_model if error_model is not None else ErrorModel.zero()
        self.min_std_mm = float(min_std_mm)
        self.seed = seed
        self.rng = np.random.default_rng(seed)

    def reset(self, seed: int | None = None) -> None:
        """Restart the noise sequence (from ``seed``, or the constructor's seed)."""
        self.rng = np.random.default_rng(self.seed if seed is None else seed)

    def predict(self, image: np.ndarray | None, goal_px: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
        """Truth plus modelled error; same contract as ``Predictor.predict``.

        ``image`` (H, W, 3) is not looked at except to check that the goals lie inside it;
        it may be None. Returns d_mm (N, 3) and std_mm (N, 3), float64 mm.
        """
        g = np.asarray(goal_px, dtype=np.float64)
        if g.ndim != 2 or g.shape[1] != 2 or not np.isfinite(g).all():
            raise ConfigError("goal_px", g.tolist() if g.size < 10 else f"shape {g.shape}",
                              "a finite (N, 2) array of px (u, v)")
        if image is not None:
            from retnav.model.predictor import check_predict_args

            check_predict_args(image, g)
        if g.shape[0] == 0:
            return np.zeros((0, 3)), np.zeros((0, 3))
        truth = np.asarray(self.truth_fn(g), dtype=np.float64)
        if truth.shape != (g.shape[0], 3) or not np.isfinite(truth).all():
            raise DataError(
                f"truth_fn returned shape {truth.shape} (finite: {bool(np.isfinite(truth).all())})"
                f"; expected finite ({g.shape[0]}, 3) mm"
            )
        d, std = self.error_model.sample(truth, self.rng)
        return d, np.maximum(std, self.min_std_mm)
