"""Goal tracking under head drift: Shi-Tomasi corners + pyramidal Lucas-Kanade (the paper).

A region of ``roi`` (300 x 160 px) around the goal is taken from a reference frame; corners
(``cv2.goodFeaturesToTrack``) are tracked into the current frame
(``cv2.calcOpticalFlowPyrLK``), checked forward-backward, and the eye's image translation is
the robust (iterated median) mean of the surviving flows. The paper compares one snapshot
before and one after the stage moves; :class:`GoalTracker` also runs continuously at the
camera rate, tracking each frame against the reference (no accumulated drift) with the last
estimate as the initial guess. When that fails or jumps (a sudden head movement, an
occlusion), the frame is registered globally against the frame at the click by phase
correlation and the lock regained from there; until then the lock is lost and navigation
holds.

Pixels: u right, v down. Pure OpenCV/numpy; nothing here knows the simulator.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import cv2
import numpy as np

from retnav.errors import ConfigError
from retnav.tracking.config import FlowConfig

__all__ = ["FlowConfig", "GoalTracker", "Shift", "estimate_shift", "register_global"]


#: The re-acquisition's Lucas-Kanade accepts flows this many times further from their mean.
REACQUIRE_INLIER_GAIN = 4.0

#: After a jump, the re-acquisition's Lucas-Kanade (the motion near the goal) may differ from
#: the global registration (the window's mean motion) by this fraction of the shift, beyond
#: ``max_step_px``: an intact eye's optics move the view unevenly (measured: 7 px apart at a
#: 118 px shift, 2.6 mm from the click, on eye 102), and the two are not wrong for differing.
REACQUIRE_REL_TOL = 0.1

#: How far (px) around a changed pixel corners are dropped.
CHANGE_DILATE_PX = 15

#: The global registration's high-pass (Gaussian sigma, px): vessels stay, shading goes.
HIGHPASS_SIGMA_PX = 8.0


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


def register_global(
    ref: np.ndarray,
    cur: np.ndarray,
    center_px: np.ndarray,
    cfg: FlowConfig | None = None,
) -> tuple[np.ndarray, float]:
    """The scene's translation from ``ref`` to ``cur`` by phase correlation over a square
    window of ``cfg.reacquire_size`` px around ``center_px`` (2,) px: whole-view registration
    that needs no initial guess (large jumps, after a lost lock).

    No mask: filling the tool's pixels alike in both frames paints a pattern that does not
    move and votes for zero shift (measured: the peak fell from 0.75 to 0.02); the thin
    needle alone hardly votes. The Lucas-Kanade refinement that follows does mask it.
    Returns ([du, dv] (2,) px, the correlation peak in [0, 1]: its confidence).
    """
    cfg = cfg or FlowConfig()
    g0, g1 = _gray(ref).astype(np.float32), _gray(cur).astype(np.float32)
    n = min(cfg.reacquire_size, g0.shape[0], g0.shape[1])
    x0, y0, w, h = _roi(np.asarray(center_px, float), g0.shape, n, n)
    a = g0[y0:y0 + h, x0:x0 + w].copy()
    b = g1[y0:y0 + h, x0:x0 + w].copy()
    # High-pass: the illumination's fall-off and the view's rim do not move with the eye and
    # would vote for zero shift.
    a = a - cv2.GaussianBlur(a, (0, 0), HIGHPASS_SIGMA_PX)
    b = b - cv2.GaussianBlur(b, (0, 0), HIGHPASS_SIGMA_PX)
    win = cv2.createHanningWindow((w, h), cv2.CV_32F)
    (du, dv), response = cv2.phaseCorrelate(a, b, win)
    return np.array([du, dv], float), float(response)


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
        self.ref0: np.ndarray | None = None  # the frame at the click
        self.locked = True       # False while the goal is lost (navigation holds)
        self.n_reacquired = 0    # global registrations run

    def reset(self, frame: np.ndarray, goal_px: np.ndarray) -> None:
        """Take ``frame`` as the reference with the goal at ``goal_px`` (2,)."""
        self.ref = _gray(frame).copy()
        self.ref0 = self.ref
        self.goal0 = np.asarray(goal_px, float).copy()
        self.shift = np.zeros(2)
        self.base = np.zeros(2)
        self.locked = True
        self.n_reacquired = 0

    @property
    def goal_px(self) -> np.ndarray:
        """The goal's current pixel (2,)."""
        return self.goal0 + self.base + self.shift

    def update(self, frame: np.ndarray, mask: np.ndarray | None = None) -> Shift:
        """Track ``frame`` against the reference; updates :attr:`goal_px` and :attr:`locked`.

        The fast path is Lucas-Kanade from the last estimate. When it fails (too few corners
        survive) or its answer jumps by more than ``max_step_px`` since the last frame, the
        frame is registered globally against the frame at the click
        (:func:`register_global`) and Lucas-Kanade refined from there; if that does not hold
        either, the lock is lost (:attr:`locked` False, the goal where it was last seen) until
        a later frame registers again.
        """
        if self.ref is None:
            raise ConfigError("tracker", None, "reset(frame, goal_px) before update()")
        center = self.goal0 + self.base
        m = self._with_changes(self.ref, frame, mask, self.shift)
        res = estimate_shift(self.ref, frame, center, self.cfg, m, self.shift)
        step = float(np.linalg.norm(res.shift_px - self.shift)) if res.ok else np.inf
        if res.ok and step <= self.cfg.max_step_px:
            self.shift = res.shift_px
            self.locked = True
            return res
        return self._reacquire(frame, mask)

    def _with_changes(self, ref: np.ndarray, frame: np.ndarray, mask: np.ndarray | None,
                      shift: np.ndarray) -> np.ndarray | None:
        """``mask`` and-ed with where the frame differs from ``ref`` moved by ``shift`` (2,)
        px: what moves unlike the eye (the needle, its shadow, wherever the light puts them;
        a floater) is found in the image, not taken from the simulator."""
        if self.cfg.change_threshold <= 0:
            return mask
        g = _gray(frame)
        M = np.float32([[1, 0, shift[0]], [0, 1, shift[1]]])
        moved = cv2.warpAffine(ref, M, (g.shape[1], g.shape[0]), flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REPLICATE)
        diff = cv2.absdiff(cv2.GaussianBlur(moved, (5, 5), 0), cv2.GaussianBlur(g, (5, 5), 0))
        changed = (diff > self.cfg.change_threshold).astype(np.uint8)
        changed = cv2.dilate(changed, np.ones((CHANGE_DILATE_PX, CHANGE_DILATE_PX), np.uint8))
        keep = np.where(changed > 0, 0, 255).astype(np.uint8)
        return keep if mask is None else cv2.bitwise_and(keep, mask)

    def _reacquire(self, frame: np.ndarray, mask: np.ndarray | None) -> Shift:
        """Global registration against the click frame, then Lucas-Kanade from it."""
        self.n_reacquired += 1
        guess, response = register_global(self.ref0, frame, self.goal_px, self.cfg)
        res = Shift(guess, 0, 0, False)
        if response >= self.cfg.min_response:
            m = self._with_changes(self.ref0, frame, mask, guess)
            # Far from the click, an intact eye's optics no longer move the view as one
            # translation: take the motion near the goal, with looser inliers.
            res = estimate_shift(self.ref0, frame, self.goal0, self.cfg, m, guess)
            if not res.ok:
                local = replace(self.cfg, inlier_px=REACQUIRE_INLIER_GAIN * self.cfg.inlier_px)
                res = estimate_shift(self.ref0, frame, self.goal0, local, m, guess)
        tol = self.cfg.max_step_px + REACQUIRE_REL_TOL * float(np.linalg.norm(guess))
        if res.ok and float(np.linalg.norm(res.shift_px - guess)) <= tol:
            self.ref, self.base, self.shift = self.ref0, np.zeros(2), res.shift_px
            self.locked = True
        else:
            self.locked = False
        return res

    def displacement_mm(self) -> np.ndarray:
        """The eye's (dx, dy) (2,) mm, robot frame, since :meth:`reset` (needs px_to_mm)."""
        if self.px_to_mm is None:
            raise ConfigError("tracker.px_to_mm", None, "a pixel -> mm mapping for the RCM update")
        pts = self.px_to_mm(np.stack([self.goal0, self.goal_px]))
        return pts[1] - pts[0]
