"""Image and goal-pixel transforms shared by the training cache and the predictor.

Both the cache writer (offline) and :class:`retnav.model.predictor.NetworkPredictor` (online)
call these functions, so a network sees bit-for-bit the same inputs in training and in
navigation. They are numpy/OpenCV only; the torch side (normalisation, goal layer) lives in
:mod:`retnav.model.inputs`.

Pixel convention: u to the right, v down, integer coordinates at pixel centres, so the image
spans [-0.5, W - 0.5) x [-0.5, H - 0.5). Resizing maps the image extent onto the new extent,
which moves a point g to (g + 0.5) * s - 0.5 with s = new size / old size per axis.
"""

from __future__ import annotations

import cv2
import numpy as np

from retnav import validate as check
from retnav.data.bins import BinSpec
from retnav.errors import ConfigError, DataError


def _check_size(size: int) -> int:
    if isinstance(size, bool) or not isinstance(size, int | np.integer) or size < 1:
        raise ConfigError("input_size", size, "a positive integer number of pixels")
    return int(size)


def _check_frame(frame: np.ndarray) -> np.ndarray:
    if not isinstance(frame, np.ndarray) or frame.dtype != np.uint8:
        kind = getattr(frame, "dtype", type(frame).__name__)
        raise DataError(f"frame has dtype {kind}; expected a uint8 (H, W, 3) RGB array")
    if frame.ndim != 3 or frame.shape[2] != 3 or frame.shape[0] < 1 or frame.shape[1] < 1:
        raise DataError(f"frame has shape {frame.shape}; expected (H, W, 3) RGB")
    return frame


def resize_frame(frame: np.ndarray, size: int) -> np.ndarray:
    """Resize an RGB frame to the network's square input.

    Args:
        frame: (H, W, 3) uint8 RGB, a full-resolution microscope frame.
        size: side of the square network input (px).

    Returns:
        (size, size, 3) uint8 RGB, C-contiguous, resized with ``cv2.INTER_AREA`` (pixel-area
        averaging: no aliasing when shrinking). Non-square frames are stretched per axis;
        :func:`scale_goal_px` applies the same per-axis scale to goal pixels.
    """
    frame = _check_frame(frame)
    size = _check_size(size)
    if frame.shape[0] == size and frame.shape[1] == size:
        return np.ascontiguousarray(frame).copy()
    out = cv2.resize(np.ascontiguousarray(frame), (size, size), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(out)


def _scales(src_hw: tuple[int, int], size: int) -> np.ndarray:
    size = _check_size(size)
    try:
        h, w = (int(v) for v in src_hw)
    except (TypeError, ValueError) as exc:
        raise ConfigError("src_hw", src_hw, "a pair (H, W) of positive integers") from exc
    if h < 1 or w < 1:
        raise ConfigError("src_hw", src_hw, "a pair (H, W) of positive integers")
    return np.array([size / w, size / h], dtype=np.float64)  # (u scale, v scale)


def _check_goals(goal_px: np.ndarray) -> np.ndarray:
    g = np.asarray(goal_px, dtype=np.float64)
    if g.ndim != 2 or g.shape[1] != 2:
        raise DataError(f"goal_px has shape {g.shape}; expected (N, 2) pixels (u, v)")
    if not np.isfinite(g).all():
        row = int(np.argwhere(~np.isfinite(g).all(axis=1))[0, 0])
        raise DataError(f"goal_px row {row} is not finite: {g[row].tolist()}")
    return g


def scale_goal_px(goal_px: np.ndarray, src_hw: tuple[int, int], size: int) -> np.ndarray:
    """Map goal pixels from the source frame into the resized network input.

    Args:
        goal_px: (N, 2) float px (u right, v down) in the source frame of shape ``src_hw``.
        src_hw: (H, W) of the source frame (px).
        size: side of the square network input (px).

    Returns:
        (N, 2) float64 px (u, v) in the (size, size) image: ``(g + 0.5) * s - 0.5`` with
        ``s = (size / W, size / H)``.
    """
    g = _check_goals(goal_px)
    return (g + 0.5) * _scales(src_hw, size) - 0.5


def unscale_goal_px(goal_px: np.ndarray, src_hw: tuple[int, int], size: int) -> np.ndarray:
    """Inverse of :func:`scale_goal_px`: (N, 2) resized px -> (N, 2) float64 source px."""
    g = _check_goals(goal_px)
    return (g + 0.5) / _scales(src_hw, size) - 0.5


#: The fovea's default levels: native scale, x2 and x4 coarser, each ``size`` px square.
FOVEA_FACTORS = (1, 2, 4)


def _check_factors(factors: tuple[int, ...] | list[int]) -> tuple[int, ...]:
    return tuple(check.factors("fovea_factors", factors))


def fovea_pyramid(frame: np.ndarray, factors: tuple[int, ...] | list[int] = FOVEA_FACTORS
                  ) -> list[np.ndarray]:
    """The frame at each fovea level: ``frame`` shrunk by each factor with pixel-area
    averaging (exact integer factors, so level k's pixel j covers source pixels
    [k j, k j + k)). Computed once per frame and shared by all its goals.

    Args:
        frame: (H, W, 3) uint8 RGB, full resolution.
        factors: increasing integer shrink factors (1 = native).

    Returns:
        one (ceil(H / k), ceil(W / k), 3) uint8 array per factor (the frame is edge-padded
        to a multiple of the factor first).
    """
    frame = _check_frame(frame)
    out = []
    for k in _check_factors(factors):
        if k == 1:
            out.append(np.ascontiguousarray(frame))
            continue
        h, w = frame.shape[:2]
        ph, pw = (-h) % k, (-w) % k
        src = np.pad(frame, ((0, ph), (0, pw), (0, 0)), mode="edge") if ph or pw else frame
        out.append(cv2.resize(np.ascontiguousarray(src), ((w + pw) // k, (h + ph) // k),
                              interpolation=cv2.INTER_AREA))
    return out


def check_light_px(light_px: np.ndarray) -> np.ndarray:
    """The light pipe's tip as (2,) float64 px; :class:`ConfigError` unless two finite."""
    lp = np.asarray(light_px, np.float64).reshape(-1)
    if lp.shape != (2,) or not np.isfinite(lp).all():
        raise ConfigError("light_px", np.asarray(light_px).tolist(), "two finite pixels (u, v)")
    return lp


def light_angle(goal_px: np.ndarray, light_px: np.ndarray) -> np.ndarray:
    """The image direction in which the tip's shadow falls at each goal: the angle of
    goal - light, where the light pipe's tip projects to ``light_px``.

    Args:
        goal_px: (N, 2) px (u right, v down); light_px: (2,) px, the light pipe's tip.
    Returns:
        (N,) rad, atan2(dv, du) of goal - light (u right, v down).
    """
    g = _check_goals(goal_px)
    lp = check_light_px(light_px)
    return np.arctan2(g[:, 1] - lp[1], g[:, 0] - lp[0])


def check_light_mm(light_mm: np.ndarray) -> np.ndarray:
    """The light pipe's tip as (3,) float64 mm; :class:`ConfigError` unless three finite."""
    lp = np.asarray(light_mm, np.float64).reshape(-1)
    if lp.shape != (3,) or not np.isfinite(lp).all():
        raise ConfigError("light_mm", np.asarray(light_mm).tolist(),
                          "three finite numbers (mm, robot frame)")
    return lp


def light_geometry(tip_mm: np.ndarray, light_mm: np.ndarray) -> np.ndarray:
    """Where the light pipe is relative to the tip, as the network's conditioning input.

    A tip at height h above a locally flat retina, lit by a pipe at horizontal distance L and
    height H above the retina, casts its shadow L h / (H - h) away from its foot: near the
    retina the shadow moves about s = L / H mm per mm of height, and s differs from eye to
    eye (the pipe's pose) and across the view. The image shows the shadow's direction but not
    s, so a network that reads height from the tip-shadow gap without it learns an average s.

    Only the tip's horizontal position is used. Its height (H - h, from the encoders) would
    hand the network the answer: with the fundus at a fixed height the network learns the
    tip's height above it per training eye, and misses every new eye by a constant (measured:
    -0.9 mm on the held-out open-sky eye; docs/perception.md). H is the pipe's height above
    the eye's fundus as placed (z = 0 of the eye frame, the untilted bowl's bottom), which a
    real system takes from the pipe's insertion depth; its calibration error enters through
    ``light_mm``.

    Args:
        tip_mm: (N, 3) mm, robot frame (from the encoders in navigation, the recorded tip in
            training); only x and y are read. light_mm: (3,) mm, robot frame, the pipe's
            calibrated tip.
    Returns:
        (N, 3) float32: L / 10 mm, H / 10 mm and log(L / H), with H floored at 1 mm and L / H
        clipped to [0.05, 20] (bounded inputs for any pose).
    """
    tip = np.asarray(tip_mm, np.float64).reshape(-1, 3)
    lp = check_light_mm(light_mm)
    if not np.isfinite(tip[:, :2]).all():
        raise DataError("light_geometry: a tip position is not finite")
    horiz = np.linalg.norm(tip[:, :2] - lp[:2], axis=1)
    height = max(float(lp[2]), 1.0)
    scale = np.clip(horiz / height, 0.05, 20.0)
    return np.stack([horiz / 10.0, np.full_like(horiz, height / 10.0), np.log(scale)],
                    axis=1).astype(np.float32)


def to_view_frame(d: np.ndarray, angle: np.ndarray, inverse: bool = False) -> np.ndarray:
    """Tip-to-goal vectors from the robot frame into a light-aligned view's frame (or back).

    A view turned by ``angle`` (see :func:`fovea_views`) shows an image direction at angle
    a at a - angle. The image's v runs along -y of the robot, so in the robot's (x, y) the
    view frame is the robot frame turned by +angle: d_view_xy = R(angle) d_xy; z is untouched.

    Args:
        d: (N, 3) mm (robot frame, or the view frame with ``inverse``); angle: (N,) rad.
    Returns:
        (N, 3) mm in the view frame (robot frame with ``inverse``).
    """
    d = np.asarray(d, np.float64)
    a = -np.asarray(angle, np.float64) if inverse else np.asarray(angle, np.float64)
    c, s = np.cos(a), np.sin(a)
    out = d.copy()
    out[:, 0] = c * d[:, 0] - s * d[:, 1]
    out[:, 1] = s * d[:, 0] + c * d[:, 1]
    return out


def mirror_light_aligned(
    images: np.ndarray,
    goal_px: np.ndarray,
    d: np.ndarray,
    angle: np.ndarray,
    centre: np.ndarray,
    spec: BinSpec,
    flip: np.ndarray,
    y: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Reflect the ``flip`` samples of a light-aligned batch across their light axis.

    The world reflected in the vertical plane through the goal and the light pipe's tip is
    another possible eye, seen by the same camera: the pipe keeps its distance and height,
    so the shadow still falls along the view's +u, and the needle comes from the other side.
    A view turned by ``angle`` (:func:`fovea_views`) shows that plane along u, so the
    reflected views are the views flipped top to bottom (the goal and the tip stay at their
    views' centres), view-frame Y changes sign (image v runs along -Y, :func:`to_view_frame`),
    and the goal's pixel is reflected about the plane's image line through the principal
    point's reflection, which keeps its distance from the principal point (the perspective
    and the fall-off the network reads from it).

    Args:
        images: (N, K, S, S, 3) uint8 views. goal_px: (N, 2) float32 px, full frame.
        d: (N, 3) float32 mm, view frame. angle: (N,) rad, the views' turn.
        centre: (2,) px, the principal point. spec: the label bins.
        flip: (N,) bool, which samples to reflect. y: (N, 3) int64 bin indices of ``d``, or
            None to compute them.
    Returns:
        (images, goal_px, y, d), new arrays where a sample is reflected (the inputs as they
        are when none is); y of a reflected sample recomputed from its reflected d. A sample
        whose reflection leaves the bins, or puts the goal outside the frame
        (2 * centre + 1 px wide and high), stays as it was.
    """
    if y is None:
        y = spec.to_index(np.asarray(d, np.float64))[0]
    rows = np.flatnonzero(np.asarray(flip, bool))
    d_new = d[rows].copy()
    d_new[:, 1] = -d_new[:, 1]
    y_new, ok = spec.to_index(d_new)
    a2 = 2.0 * np.asarray(angle, np.float64)[rows]
    q = goal_px[rows].astype(np.float64) - centre
    c, s = np.cos(a2), np.sin(a2)
    # reflection across the direction angle: R(2 angle) diag(1, -1)
    g_new = centre + np.stack([c * q[:, 0] + s * q[:, 1], s * q[:, 0] - c * q[:, 1]], axis=1)
    # a goal reflected out of the frame (its corners) is no picture this camera takes
    keep = ok & ((g_new >= -0.5) & (g_new < 2.0 * centre + 0.5)).all(axis=1)
    if not keep.any():
        return images, goal_px, y, d
    rows = rows[keep]
    images, goal_px, y, d = images.copy(), goal_px.copy(), y.copy(), d.copy()
    images[rows] = images[rows][:, :, ::-1]
    goal_px[rows] = g_new[keep].astype(goal_px.dtype)
    y[rows] = y_new[keep]
    d[rows] = d_new[keep]
    return images, goal_px, y, d


def std_to_robot(std: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Per-axis standard deviations (N, 3) mm of a view-frame prediction as robot-frame ones:
    independent errors along the view axes, turned by -angle (N,) rad; the cross term is
    dropped (the navigation reads per-axis variances)."""
    sd = np.asarray(std, np.float64)
    c2, s2 = np.cos(angle) ** 2, np.sin(angle) ** 2
    out = sd.copy()
    out[:, 0] = np.sqrt(c2 * sd[:, 0] ** 2 + s2 * sd[:, 1] ** 2)
    out[:, 1] = np.sqrt(s2 * sd[:, 0] ** 2 + c2 * sd[:, 1] ** 2)
    return out


def fovea_views(
    frame: np.ndarray | list[np.ndarray],
    goal_px: np.ndarray,
    size: int,
    factors: tuple[int, ...] | list[int] = FOVEA_FACTORS,
    angle: np.ndarray | None = None,
) -> np.ndarray:
    """Goal-centred crops at several scales: the network's fovea input.

    Level k is a ``size`` x ``size`` window of the frame shrunk by ``factors[k]``, centred
    (sub-pixel, bilinear) on the goal, so it covers ``size * factors[k]`` source pixels: the
    finest level keeps native resolution around the goal, the coarser ones the context where
    the tip and its shadow are when far away. The goal sits at pixel ((size - 1) / 2,
    (size - 1) / 2) of every level; outside the frame the edge is replicated.

    Args:
        frame: (H, W, 3) uint8 RGB full-resolution frame, or its :func:`fovea_pyramid`.
        goal_px: (N, 2) float px (u right, v down) in the full-resolution frame.
        size: side of each view (px).
        factors: increasing integer shrink factors.
        angle: (N,) rad or None. Turn each goal's views so that the image direction
            ``angle`` (e.g. :func:`light_angle`, where the shadow falls) points along +u of
            the view: a source offset q from the goal appears at R(-angle) q / factor. The
            labels turn with it (:func:`to_view_frame`).

    Returns:
        (N, K, size, size, 3) uint8 RGB, K = len(factors).
    """
    size = _check_size(size)
    factors = _check_factors(factors)
    levels = frame if isinstance(frame, list) else fovea_pyramid(frame, factors)
    if len(levels) != len(factors):
        raise DataError(f"{len(levels)} pyramid levels for {len(factors)} fovea factors")
    g = _check_goals(goal_px)
    if angle is not None:
        angle = np.asarray(angle, np.float64).reshape(-1)
        if angle.shape != (len(g),) or not np.isfinite(angle).all():
            raise ConfigError("angle", f"shape {angle.shape}", f"({len(g)},) finite radians")
    out = np.empty((len(g), len(factors), size, size, 3), np.uint8)
    h = (size - 1) / 2.0
    for k, (lvl, f) in enumerate(zip(levels, factors, strict=True)):
        # A source pixel centre u maps to (u + 0.5) / f - 0.5 in the level shrunk by f.
        c = (g + 0.5) / f - 0.5
        for i in range(len(g)):
            if angle is None:
                out[i, k] = cv2.getRectSubPix(lvl, (size, size),
                                              (float(c[i, 0]), float(c[i, 1])))
                continue
            # view pixel q (from the centre) samples the level at c + R(angle) q
            co, si = float(np.cos(angle[i])), float(np.sin(angle[i]))
            m = np.array([[co, -si, c[i, 0] - co * h + si * h],
                          [si, co, c[i, 1] - si * h - co * h]])
            out[i, k] = cv2.warpAffine(lvl, m, (size, size),
                                       flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                       borderMode=cv2.BORDER_REPLICATE)
    return out


def fovea_input(
    frame: np.ndarray | list[np.ndarray],
    goal_px: np.ndarray,
    size: int,
    factors: tuple[int, ...] | list[int] = FOVEA_FACTORS,
    angle: np.ndarray | None = None,
    tip_factors: tuple[int, ...] | list[int] = (),
    tip_px: np.ndarray | None = None,
) -> np.ndarray:
    """The fovea network's views: the goal-centred ones (:func:`fovea_views`) and, with
    ``tip_factors``, views of the same frame centred on the tip's pixel.

    Within the last millimetres the tip is often outside the finest goal-centred view, where
    the gap between the tip and its shadow (the height) is read at full resolution; a view
    centred on the tip keeps that gap at native scale wherever the tip is. Each goal's tip
    views are turned by that goal's ``angle``, so that all its views share one frame.

    Args:
        frame, goal_px, size, factors, angle: as :func:`fovea_views`.
        tip_factors: shrink factors of the tip views, a subset of ``factors``.
        tip_px: (2,) px, the tip in the full-resolution frame (u right, v down); required
            with ``tip_factors``.

    Returns:
        (N, K + M, size, size, 3) uint8 RGB: K = len(factors) goal views, then
        M = len(tip_factors) tip views.
    """
    factors = _check_factors(factors)
    levels = frame if isinstance(frame, list) else fovea_pyramid(frame, factors)
    views = fovea_views(levels, goal_px, size, factors, angle)
    if not len(tip_factors):
        return views
    tf = check.tip_factors("tip_factors", list(tip_factors), factors)
    if tip_px is None:
        raise DataError("fovea_input: tip views need the tip's pixel (tip_px)")
    tip = np.asarray(tip_px, np.float64).reshape(-1)
    if tip.shape != (2,) or not np.isfinite(tip).all():
        raise ConfigError("tip_px", np.asarray(tip_px).tolist(), "two finite pixels (u, v)")
    n = len(views)
    tips = np.repeat(tip[None], n, axis=0)
    tip_views = fovea_views([levels[factors.index(f)] for f in tf], tips, size, tf, angle)
    return np.concatenate([views, tip_views], axis=1)
