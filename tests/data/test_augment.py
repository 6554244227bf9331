"""Photometric augmentation: each step does what its parameter says, and nothing else."""

from __future__ import annotations

import numpy as np
import pytest

from retnav.data.bins import BinSpec
from retnav.data.cache import Cache
from retnav.data.config import Augment
from retnav.data.dataset import CacheDataset


def _dataset(images: np.ndarray, augment: Augment, seed: int = 0) -> CacheDataset:
    n = len(images)
    arrays = {
        "images": images,
        "goal_px": np.zeros((n, 2), np.float32),
        "d": np.zeros((n, 3), np.float32),
        "y": np.zeros((n, 3), np.int64),
        "traj_id": np.arange(n, dtype=np.int64),
        "in_range": np.ones(n, bool),
    }
    spec = BinSpec((-1.0, -1.0, -1.0), 0.02, (100, 100, 100))
    cache = Cache("mem", {"n_samples": n}, arrays, spec)
    return CacheDataset(cache, np.arange(n), augment, seed=seed)


def _fovea_batch(n: int = 16, level: int = 128, seed: int = 0) -> np.ndarray:
    """(n, 3 views, 24, 24, 3) uint8: a mid-grey ramp, alike in every view."""
    rng = np.random.default_rng(seed)
    ramp = np.linspace(level - 60, level + 60, 24)[None, :, None] * np.ones((24, 1, 3))
    img = np.broadcast_to(ramp, (n, 3, 24, 24, 3)) + rng.uniform(-1, 1, (n, 1, 1, 1, 1))
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def test_inactive_augment_returns_the_images_untouched():
    imgs = _fovea_batch()
    out = _dataset(imgs, Augment()).__getitems__(list(range(len(imgs))))["image"].numpy()
    np.testing.assert_array_equal(out, imgs)


def test_gamma_maps_each_level_by_one_power_per_sample_within_its_range():
    gamma = 0.3
    level = np.full((32, 2, 8, 8, 3), 100, np.uint8)
    level[:, 1] = 200  # a second view at another level gets the same power
    out = _dataset(level, Augment(gamma=gamma)).__getitems__(list(range(32)))["image"].numpy()
    out = out.astype(float)
    assert np.all(out == out[:, :, :1, :1, :1])  # a point map: flat stays flat
    p1 = np.log(out[:, 0, 0, 0, 0] / 255.0) / np.log(100 / 255.0)
    p2 = np.log(out[:, 1, 0, 0, 0] / 255.0) / np.log(200 / 255.0)
    # contrast is off, so the level is the gamma's alone; one power for both views
    np.testing.assert_allclose(p1, p2, atol=0.03)
    assert p1.min() >= 1 / (1 + gamma) - 0.02 and p1.max() <= 1 + gamma + 0.02
    assert p1.max() - p1.min() > 0.2  # drawn per sample, not once


def test_contrast_scales_about_the_sample_mean_and_brightness_shifts_it():
    imgs = _fovea_batch(n=32)
    x = imgs.astype(float).reshape(32, -1)
    out = _dataset(imgs, Augment(contrast=0.2)).__getitems__(list(range(32)))["image"].numpy()
    y = out.astype(float).reshape(32, -1)
    np.testing.assert_allclose(y.mean(1), x.mean(1), atol=0.6)
    ratio = y.std(1) / x.std(1)
    assert ratio.min() >= 0.8 - 0.01 and ratio.max() <= 1.2 + 0.01
    out = _dataset(imgs, Augment(brightness=0.05)).__getitems__(list(range(32)))["image"]
    shift = out.numpy().astype(float).reshape(32, -1) - x
    np.testing.assert_allclose(shift.std(1), 0.0, atol=0.6)  # one offset per sample
    assert np.abs(shift.mean(1)).max() <= 0.05 * 255 + 0.6


def test_colour_gain_is_per_channel_and_shared_by_the_views():
    imgs = np.full((16, 3, 8, 8, 3), 150, np.uint8)
    out = _dataset(imgs, Augment(color=0.1)).__getitems__(list(range(16)))["image"].numpy()
    gains = out[:, :, 0, 0, :].astype(float) / 150.0  # (n, views, 3)
    assert np.all(gains == gains[:, :1])
    assert np.abs(gains - 1).max() <= 0.1 + 0.01
    assert np.ptp(gains[:, 0], axis=1).max() > 0.02  # channels differ: white balance


@pytest.mark.parametrize("std", [2.0, 5.0])
def test_noise_has_its_std_zero_mean_and_differs_between_batches(std):
    imgs = np.full((64, 3, 16, 16, 3), 128, np.uint8)
    ds = _dataset(imgs, Augment(noise_std=std))
    a = ds.__getitems__(list(range(64)))["image"].numpy().astype(float) - 128
    b = ds.__getitems__(list(range(64)))["image"].numpy().astype(float) - 128
    # truncation to uint8 lowers the mean by about half a grey level
    assert abs(a.mean() + 0.5) < 0.1
    assert abs(a.std() - std) < 0.1 * std + 0.1
    assert np.mean(a == b) < 0.5
