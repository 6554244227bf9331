"""Labels: the tip-to-goal vector of every frame, its bins, and the paper's goal image.

For a trajectory with tip positions p_0 .. p_{n-1} (robot frame, mm) the goal is the last
frame's tip, and frame t is labelled d_t = p_{n-1} - p_t. The goal layer is the last tip
projected into the image. Bins come from :class:`retnav.data.bins.BinSpec`; labels outside
its range are counted and reported, never clipped.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from retnav.data.bins import BinSpec
from retnav.errors import DataError


def trajectory_labels(tip_p: np.ndarray) -> np.ndarray:
    """d (n, 3) mm robot frame: last tip minus each frame's tip. tip_p: (n, 3) mm."""
    p = np.asarray(tip_p, float)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 1:
        raise DataError(f"tip positions have shape {p.shape}; expected (n >= 1, 3) mm")
    if not np.isfinite(p).all():
        raise DataError("tip positions contain NaN or inf")
    return p[-1] - p


def goal_image(goal_px: np.ndarray, hw: tuple[int, int], radius_px: float = 1.5) -> np.ndarray:
    """The paper's binary goal layer: (H, W) uint8, 1 within ``radius_px`` of goal_px (u, v)."""
    h, w = hw
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    g = np.asarray(goal_px, float)
    return ((u - g[0]) ** 2 + (v - g[1]) ** 2 <= radius_px**2).astype(np.uint8)


@dataclass
class BinReport:
    """How many labels fell outside the bins, per axis and in any axis."""

    n: int
    out_x: int
    out_y: int
    out_z: int
    out_any: int

    def as_dict(self) -> dict[str, int]:
        return {
            "n": self.n,
            "out_of_range_x": self.out_x,
            "out_of_range_y": self.out_y,
            "out_of_range_z": self.out_z,
            "out_of_range_any": self.out_any,
        }


def bin_labels(d: np.ndarray, spec: BinSpec) -> tuple[np.ndarray, np.ndarray, BinReport]:
    """Bin indices (N, 3) int64 (-1 where out of range), in_range (N,), and the report."""
    idx, ok = spec.to_index(d)
    lo = np.asarray(spec.lo_mm)
    hi = np.asarray(spec.hi_mm)
    out = ~((d >= lo) & (d < hi))
    report = BinReport(
        len(d), int(out[:, 0].sum()), int(out[:, 1].sum()), int(out[:, 2].sum()), int((~ok).sum())
    )
    return idx, ok, report
