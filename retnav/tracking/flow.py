"""Goal tracking under head drift: Shi-Tomasi corners + pyramidal Lucas-Kanade (the paper).

A region of ``roi`` (300 x 160 px) around the goal is taken from a reference frame; corners
(``cv2.goodFeaturesToTrack``) are tracked into the current frame
(``cv2.calcOpticalFlowPyrLK``), checked forward-backward, and the eye's image translation is
the robust (iterated median) mean of the surviving flows. The paper compares one snapshot
before and one after the stage moves; :class:`GoalTracker` also runs continuously at the
camera rate, tracking each frame against the reference (no accumulated drift) with the last
estimate as the initial guess, and re-anchoring when too few corners survive.

Pixels: u right, v down. Pure OpenCV/numpy; nothing here knows the simulator.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from retnav.errors import ConfigError
from retnav.tracking.config import FlowConfig

__all__ = ["FlowConfig", "GoalTracker", "Shift", "estimate_shift"]


@dataclass
class Shift:
    """A translation estimate: ``shift_px`` (2,) [du, dv], inliers used, and whether it holds."""

    shift_px: np.ndarray
    n_inliers: int
    n_tracked: int
    ok: bool


def _gray(frame: np.ndarray) -> np.ndarray:
    return frame if frame.ndim == 2 else cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY)


def _roi(center: np.ndarray, shape: tuple[int, int], w: int, h: int) -> tuple[int, int, int, int]:
    H, W = shape
    x0 = int(np.clip(round(center[0] - w / 2), 0, max(W - w, 0)))
    y0 = int(np.clip(round(center[1] - h / 2), 0, max(H - h, 0)))
    return x0, y0, min(w, W), min(h, H)


def estimate_shift(
    ref: np.ndarray,
    cur: np.ndarray,
    center_px: np.ndarray,
    cfg: FlowConfig | None = None,
    mask: np.ndarray | None = None,
    guess_px: np.ndarray | None = None,
) -> Shift:
    """Image translation of the scene from ``ref`` to ``cur`` around ``center_px``.

    Args:
        ref, cur: frames (H, W, 3) RGB or (H, W) gray uint8.
        center_px: (2,) px, the centre of the region (the goal).
        cfg: settings; mask: (H, W) uint8, non-zero where corners may be taken (e.g. not on
            the needle); guess_px: (2,) initial flow for Lucas-Kanade.
    Returns:
        :class:`Shift` with [du, dv] px (u right, v down).
    """
    cfg = cfg or FlowConfig()
    g0, g1 = _gray(ref), _gray(cur)
    x0, y0, w, h = _roi(np.asarray(center_px, float), g0.shape, cfg.roi_w, cfg.roi_h)
    sub_mask = None if mask is None else np.ascontiguousarray(mask[y0:y0 + h, x0:x0 + w])
    pts = cv2.goodFeaturesToTrack(g0[y0:y0 + h, x0:x0 + w], cfg.max_corners, cfg.quality,
                                  cfg.min_distance, mask=sub_mask, blockSize=cfg.block_size)
    if pts is None or len(pts) < cfg.min_points:
        return Shift(np.zeros(2), 0, 0 if pts is None else len(pts), False)
    guess = np.zeros(2) if guess_px is None else np.asarray(guess_px, float)
    # Lucas-Kanade on a crop around the region (margin for the motion) keeps pyramids small.
    m = cfg.margin_px + int(np.ceil(np.abs(guess).max()))
    H, W = g0.shape
    cx0, cy0 = max(x0 - m, 0), max(y0 - m, 0)
    cx1, cy1 = min(x0 + w + m, W), min(y0 + h + m, H)
    g0 = np.ascontiguousarray(g0[cy0:cy1, cx0:cx1])
    g1 = np.ascontiguousarray(g1[cy0:cy1, cx0:cx1])
    p0 = (pts.reshape(-1, 2) + [x0 - cx0, y0 - cy0]).astype(np.float32)
    p1_init = (p0 + guess).astype(np.float32)
    lk = dict(winSize=(cfg.win, cfg.win), maxLevel=cfg.levels,
              criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 40, 0.003))
    p1, st1, _ = cv2.calcOpticalFlowPyrLK(g0, g1, p0, p1_init,
                                          flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk)
    p0b, st2, _ = cv2.calcOpticalFlowPyrLK(g1, g0, p1, p0.copy(),
                                           flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk)
    fb = np.linalg.norm(p0b - p0, axis=1)
    good = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb < cfg.fb_max_px)
    flow = (p1 - p0)[good]
    if len(flow) < cfg.min_points:
        return Shift(np.zeros(2), len(flow), int(good.size), False)
    # Iterated median: drop flows off the dominant translation (needle, shadow, floaters).
    est = np.median(flow, axis=0)
    for _ in range(3):
        inl = np.linalg.norm(flow - est, axis=1) < cfg.inlier_px
        if inl.sum() < cfg.min_points:
            break
        est = flow[inl].mean(axis=0)
    inl = np.linalg.norm(flow - est, axis=1) < cfg.inlier_px
    return Shift(est.astype(float), int(inl.sum()), int(good.size),
                 bool(inl.sum() >= cfg.min_points))


class GoalTracker:
    """Keeps a clicked goal pixel (and the RCM point) on the moving eye.

    Args:
        cfg: tracker settings.
        px_to_mm: maps pixels (N, 2) to robot-frame (x, y) mm on the retina's working plane;
            used to turn image motion into the eye's displacement for the RCM update.
    """

    def __init__(self, cfg: FlowConfig | None = None,
                 px_to_mm: Callable[[np.ndarray], np.ndarray] | None = None) -> None:
        self.cfg = cfg or FlowConfig()
        self.cfg.validate()
        self.px_to_mm = px_to_mm
        self.ref: np.ndarray | None = None
        self.goal0 = np.zeros(2)
        self.shift = np.zeros(2)
        self.base = np.zeros(2)  # shift accumulated before the last re-anchoring

    def reset(self, frame: np.ndarray, goal_px: np.ndarray) -> None:
        """Take ``frame`` as the reference with the goal at ``goal_px`` (2,)."""
        self.ref = _gray(frame).copy()
        self.goal0 = np.asarray(goal_px, float).copy()
        self.shift = np.zeros(2)
        self.base = np.zeros(2)

    @property
    def goal_px(self) -> np.ndarray:
        """The goal's current pixel (2,)."""
        return self.goal0 + self.base + self.shift

    def update(self, frame: np.ndarray, mask: np.ndarray | None = None) -> Shift:
        """Track ``frame`` against the reference; updates :attr:`goal_px`."""
        if self.ref is None:
            raise ConfigError("tracker", None, "reset(frame, goal_px) before update()")
        center = self.goal0 + self.base
        res = estimate_shift(self.ref, frame, center, self.cfg, mask, self.shift)
        if res.ok:
            self.shift = res.shift_px
        elif res.n_inliers < self.cfg.min_points:
            # Too few corners left (large motion or occlusion): re-anchor on this frame.
            self.base = self.base + self.shift
            self.shift = np.zeros(2)
            self.ref = _gray(frame).copy()
        return res

    def displacement_mm(self) -> np.ndarray:
        """The eye's (dx, dy) (2,) mm, robot frame, since :meth:`reset` (needs px_to_mm)."""
        if self.px_to_mm is None:
            raise ConfigError("tracker.px_to_mm", None, "a pixel -> mm mapping for the RCM update")
        pts = self.px_to_mm(np.stack([self.goal0, self.goal_px]))
        return pts[1] - pts[0]
