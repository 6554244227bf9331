"""The tracker's configuration schema (no OpenCV import, so loading a config stays light)."""

from __future__ import annotations

from dataclasses import dataclass

from retnav import validate as check


@dataclass
class FlowConfig:
    """Shi-Tomasi + pyramidal Lucas-Kanade settings (pixels unless stated).

    Attributes:
        roi_w, roi_h: the tracked window around the goal (px; the paper's 300 x 160).
        max_corners, quality, min_distance, block_size: ``cv2.goodFeaturesToTrack``.
        win, levels: Lucas-Kanade window side (px) and pyramid levels.
        fb_max_px: forward-backward disagreement (px) above which a corner is dropped.
        inlier_px: distance (px) from the robust mean within which a flow is an inlier.
        min_points: fewest surviving corners for an estimate that holds.
        margin_px: border (px) kept clear of the image edge.
    """

    roi_w: int = 300
    roi_h: int = 160
    max_corners: int = 150
    quality: float = 0.005
    min_distance: int = 6
    block_size: int = 7
    win: int = 21
    levels: int = 3
    fb_max_px: float = 0.3
    inlier_px: float = 0.6
    min_points: int = 8
    margin_px: int = 48

    def validate(self, prefix: str = "tracking.") -> None:
        for name in ("roi_w", "roi_h", "max_corners", "min_distance", "block_size", "win",
                     "min_points", "margin_px"):
            check.integer(f"{prefix}{name}", getattr(self, name), lo=1)
        check.integer(f"{prefix}levels", self.levels, lo=0)
        for name in ("quality", "fb_max_px", "inlier_px"):
            check.positive(f"{prefix}{name}", getattr(self, name))
