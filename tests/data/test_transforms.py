"""Resizing and goal-pixel scaling shared by the cache and the predictor."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from retnav.data.transforms import resize_frame, scale_goal_px, unscale_goal_px
from retnav.errors import DataError


def test_resize_shape_dtype_and_area_average() -> None:
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    out = resize_frame(frame, 128)
    assert out.shape == (128, 128, 3) and out.dtype == np.uint8 and out.flags.c_contiguous
    # INTER_AREA on an integer factor is the block mean: check one block exactly.
    f = rng.integers(0, 256, (256, 256, 3), dtype=np.uint8)
    o = resize_frame(f, 64)
    block = f[8:12, 20:24].reshape(-1, 3).astype(np.float64).mean(axis=0)
    assert np.abs(o[2, 5].astype(np.float64) - block).max() <= 0.5 + 1e-9
    np.testing.assert_array_equal(o, cv2.resize(f, (64, 64), interpolation=cv2.INTER_AREA))
    # A constant image stays constant (no ringing).
    c = np.full((300, 500, 3), 77, dtype=np.uint8)
    assert (resize_frame(c, 96) == 77).all()


def test_resize_rejects_bad_frames() -> None:
    with pytest.raises(DataError, match="uint8"):
        resize_frame(np.zeros((10, 10, 3), np.float32), 8)
    with pytest.raises(DataError, match="shape"):
        resize_frame(np.zeros((10, 10), np.uint8), 8)


def test_goal_scaling_maps_image_extent_and_round_trips() -> None:
    hw = (480, 640)
    s = 128
    corners = np.array([[-0.5, -0.5], [639.5, 479.5], [319.5, 239.5]])
    np.testing.assert_allclose(scale_goal_px(corners, hw, s),
                               [[-0.5, -0.5], [127.5, 127.5], [63.5, 63.5]], atol=1e-12)
    rng = np.random.default_rng(1)
    g = rng.uniform([-0.5, -0.5], [639.5, 479.5], (1000, 2))
    back = unscale_goal_px(scale_goal_px(g, hw, s), hw, s)
    np.testing.assert_allclose(back, g, atol=1e-9)
    # Per-axis scale: u by 128/640, v by 128/480.
    d = scale_goal_px(g[1:], hw, s) - scale_goal_px(g[:-1], hw, s)
    np.testing.assert_allclose(d, (g[1:] - g[:-1]) * [128 / 640, 128 / 480], atol=1e-9)


def test_scaled_goal_follows_the_resized_image_content() -> None:
    # A bright 5x5 square centred on source pixel (402, 151): its intensity centroid in the
    # resized image must sit at the scaled goal (to within a fraction of a pixel).
    frame = np.zeros((480, 640, 3), np.uint8)
    frame[149:154, 400:405] = 255
    small = resize_frame(frame, 128).astype(np.float64)[..., 0]
    vv, uu = np.mgrid[0:128, 0:128]
    centroid = np.array([(uu * small).sum(), (vv * small).sum()]) / small.sum()
    goal = scale_goal_px(np.array([[402.0, 151.0]]), (480, 640), 128)[0]
    assert np.abs(centroid - goal).max() < 0.05


def test_goal_scaling_rejects_nan_and_bad_shapes() -> None:
    with pytest.raises(DataError, match="not finite"):
        scale_goal_px(np.array([[1.0, np.nan]]), (10, 10), 5)
    with pytest.raises(DataError, match=r"\(N, 2\)"):
        scale_goal_px(np.zeros(3), (10, 10), 5)
