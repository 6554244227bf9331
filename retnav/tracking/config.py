"""The tracker's configuration schema (no OpenCV import, so loading a config stays light)."""

from __future__ import annotations

from dataclasses import dataclass

from retnav import validate as check
from retnav.validate import spec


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
            verified by a global registration before it is believed (px); the refined
            answer must then agree with the registration's within this plus
            ``flow.REACQUIRE_REL_TOL`` (10 %) of the shift.
        reacquire_size: side (px) of the square window around the goal that the global
            registration (phase correlation against the frame at the click) compares.
        min_response: the least phase-correlation peak for a registration that holds.
        change_threshold: grey levels by which a pixel must differ from the reference moved by
            the last estimate to be masked as moving unlike the eye (the needle and its
            shadow, found in the image); 0 = off.
    """

    # where: the paper's window around the goal
    roi_w: int = spec(300, check.integer, 1)
    roi_h: int = spec(160, check.integer, 1)
    margin_px: int = spec(48, check.integer, 1)
    # the corners and their flow (the fast path)
    max_corners: int = spec(150, check.integer, 1)
    quality: float = spec(0.005, check.positive)
    min_distance: int = spec(6, check.integer, 1)
    block_size: int = spec(7, check.integer, 1)
    win: int = spec(21, check.integer, 1)
    levels: int = spec(3, check.integer, 0)
    # which flows are believed
    fb_max_px: float = spec(0.3, check.positive, " px")
    inlier_px: float = spec(0.6, check.positive, " px")
    min_points: int = spec(8, check.integer, 1)
    change_threshold: float = spec(12.0, check.number, 0.0, 255.0, unit=" grey levels")
    # when the fast path jumps: the global re-acquisition
    max_step_px: float = spec(6.0, check.positive, " px")
    reacquire_size: int = spec(384, check.integer, 32)
    min_response: float = spec(0.08, check.number, 0.0, 1.0)

    def validate(self, prefix: str = "tracking.") -> None:
        check.check_fields(self, prefix)
