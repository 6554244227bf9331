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
        max_step_px: a change of the estimate larger than this between two frames is
            verified by a global registration before it is believed (px).
        reacquire_size: side (px) of the square window around the goal that the global
            registration (phase correlation against the frame at the click) compares.
        min_response: the least phase-correlation peak for a registration that holds.
        change_threshold: grey levels by which a pixel must differ from the reference moved by
            the last estimate to be masked as moving unlike the eye (the needle and its
            shadow, found in the image); 0 = off.
    """

    # where: the paper's window around the goal
    roi_w: int = 300
    roi_h: int = 160
    margin_px: int = 48
    # the corners and their flow (the fast path)
    max_corners: int = 150
    quality: float = 0.005
    min_distance: int = 6
    block_size: int = 7
    win: int = 21
    levels: int = 3
    # which flows are believed
    fb_max_px: float = 0.3
    inlier_px: float = 0.6
    min_points: int = 8
    change_threshold: float = 12.0
    # when the fast path jumps: the global re-acquisition
    max_step_px: float = 6.0
    reacquire_size: int = 384
    min_response: float = 0.08

    def validate(self, prefix: str = "tracking.") -> None:
        for name in ("roi_w", "roi_h", "max_corners", "min_distance", "block_size", "win",
                     "min_points", "margin_px"):
            check.integer(f"{prefix}{name}", getattr(self, name), lo=1)
        check.positive(f"{prefix}max_step_px", self.max_step_px)
        check.integer(f"{prefix}reacquire_size", self.reacquire_size, lo=32)
        check.number(f"{prefix}min_response", self.min_response, 0.0, 1.0)
        check.number(f"{prefix}change_threshold", self.change_threshold, 0.0, 255.0)
        check.integer(f"{prefix}levels", self.levels, lo=0)
        for name in ("quality", "fb_max_px", "inlier_px"):
            check.positive(f"{prefix}{name}", getattr(self, name))
