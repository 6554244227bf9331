"""The mirror augmentation: a reflected light-aligned sample is what the reflected world shows,
with its label and goal pixel moved as geometry says."""

from __future__ import annotations

import numpy as np
import pytest

from retnav.data.bins import BinSpec
from retnav.data.cache import Cache
from retnav.data.config import Augment, DataConfig
from retnav.data.dataset import CacheDataset
from retnav.data.transforms import fovea_views, mirror_light_aligned, to_view_frame
from retnav.errors import ConfigError

SPEC = BinSpec((-8.54, -8.87, -7.0), 0.02, (854, 887, 360))
CENTRE = np.array([319.5, 239.5])
MM_PER_PX = 0.03


def _dot_frame(px: np.ndarray) -> np.ndarray:
    """(480, 640, 3) uint8: black, with a bright Gaussian dot (sigma 1.5 px) at px (u, v)."""
    v, u = np.mgrid[0:480, 0:640]
    g = 250.0 * np.exp(-((u - px[0]) ** 2 + (v - px[1]) ** 2) / (2 * 1.5**2))
    return np.repeat(g[..., None], 3, axis=2).astype(np.uint8)


def _tip_label(q_px: np.ndarray, dz: float) -> np.ndarray:
    """d = goal - tip (1, 3) mm, robot frame, for a tip seen q_px from the goal (image v runs
    along -y of the robot)."""
    return np.array([[-q_px[0] * MM_PER_PX, q_px[1] * MM_PER_PX, dz]])


def _centroid(view: np.ndarray) -> np.ndarray:
    w = view[..., 0].astype(float)
    v, u = np.mgrid[0:w.shape[0], 0:w.shape[1]]
    return np.array([(u * w).sum(), (v * w).sum()]) / w.sum()


@pytest.mark.parametrize("angle_deg", [-160.0, -30.0, 25.0, 110.0])
def test_mirrored_views_and_label_are_those_of_the_reflected_tip(angle_deg):
    goal = np.array([[300.3, 250.7]])
    a = np.radians([angle_deg])
    q = np.array([7.2, -4.1])  # the tip's dot, px from the goal
    co, si = np.cos(2 * a[0]), np.sin(2 * a[0])
    q_ref = np.array([co * q[0] + si * q[1], si * q[0] - co * q[1]])  # reflected about angle
    views = fovea_views(_dot_frame(goal[0] + q), goal, 32, (1, 2), a)
    d = to_view_frame(_tip_label(q, -0.4), a).astype(np.float32)
    y = SPEC.to_index(d)[0]
    imgs, g2, y2, d2 = mirror_light_aligned(views, goal.astype(np.float32), d, a, CENTRE, SPEC,
                                            np.array([True]), y)
    # the reflected world: the dot at goal + q_ref, seen and labelled as usual
    ref_views = fovea_views(_dot_frame(goal[0] + q_ref), goal, 32, (1, 2), a)
    ref_d = to_view_frame(_tip_label(q_ref, -0.4), a)
    for k in range(2):
        np.testing.assert_allclose(_centroid(imgs[0, k]), _centroid(ref_views[0, k]), atol=0.05)
    np.testing.assert_allclose(d2, ref_d, atol=1e-5)
    np.testing.assert_array_equal(y2, SPEC.to_index(ref_d)[0])
    # the goal pixel: the same distance from the principal point, its bearing reflected
    # about the light's direction
    r0, r1 = goal[0] - CENTRE, g2[0] - CENTRE
    assert np.linalg.norm(r1) == pytest.approx(np.linalg.norm(r0), rel=1e-6)
    b0, b1 = np.arctan2(r0[1], r0[0]) - a[0], np.arctan2(r1[1], r1[0]) - a[0]
    assert np.cos(b1) == pytest.approx(np.cos(b0), abs=1e-6)
    assert np.sin(b1) == pytest.approx(-np.sin(b0), abs=1e-6)


def test_goal_on_the_light_line_through_the_centre_stays_put():
    a = np.radians([35.0])
    goal = (CENTRE + 80.0 * np.array([np.cos(a[0]), np.sin(a[0])]))[None].astype(np.float32)
    views = np.zeros((1, 1, 4, 4, 3), np.uint8)
    _, g2, _, _ = mirror_light_aligned(views, goal, np.zeros((1, 3), np.float32), a, CENTRE,
                                       SPEC, np.array([True]))
    np.testing.assert_allclose(g2, goal, atol=1e-3)


def test_a_goal_reflected_out_of_the_frame_is_not_mirrored():
    # near a corner, reflected about the horizontal: the reflection lies above the frame
    goal = np.array([[600.0, 470.0], [400.0, 300.0]], np.float32)
    views = np.arange(2 * 4 * 4 * 3, dtype=np.uint8).reshape(2, 1, 4, 4, 3)
    imgs, g2, _, d2 = mirror_light_aligned(views, goal, np.ones((2, 3), np.float32) * -0.5,
                                           np.radians([45.0, 0.0]), CENTRE, SPEC,
                                           np.array([True, True]))
    np.testing.assert_array_equal(imgs[0], views[0])
    np.testing.assert_array_equal(g2[0], goal[0])
    assert d2[0, 1] == -0.5 and d2[1, 1] == 0.5
    np.testing.assert_allclose(g2[1], [400.0, 179.0], atol=1e-4)


def _cache(n: int, aligned: bool = True) -> Cache:
    rng = np.random.default_rng(0)
    d = rng.uniform(-2, 2, (n, 3)).astype(np.float32)
    d[:, 2] = -np.abs(d[:, 2])  # the z bins end 0.2 mm below the goal
    arrays = {
        "images": rng.integers(0, 255, (n, 2, 8, 8, 3), dtype=np.uint8),
        "goal_px": rng.uniform(50, 400, (n, 2)).astype(np.float32),
        "d": d,
        "y": SPEC.to_index(d)[0],
        "traj_id": np.arange(n, dtype=np.int64),
        "in_range": np.ones(n, bool),
    }
    if aligned:
        arrays["angle"] = np.zeros(n)  # views not turned: the robot and view frames agree
    manifest = {"n_samples": n, "sources": [{"src_hw": [480, 640]}, {"src_hw": [480, 640]}]}
    return Cache("mem", manifest, arrays, SPEC)


def test_dataset_mirrors_about_the_given_fraction_and_each_sample_consistently():
    cache = _cache(4000)
    a = cache.arrays
    batch = CacheDataset(cache, np.arange(4000), Augment(mirror=0.5)).__getitems__(
        list(range(4000)))
    flipped = (batch["image"].numpy() != a["images"]).any(axis=(1, 2, 3, 4))
    assert abs(flipped.mean() - 0.5) < 0.03
    np.testing.assert_array_equal(batch["image"].numpy()[flipped], a["images"][flipped][:, :, ::-1])
    np.testing.assert_array_equal(batch["image"].numpy()[~flipped], a["images"][~flipped])
    d = batch["d"].numpy()
    np.testing.assert_array_equal(d[flipped, 1], -a["d"][flipped, 1])
    np.testing.assert_array_equal(d[:, [0, 2]], a["d"][:, [0, 2]])
    np.testing.assert_array_equal(batch["y"].numpy(), SPEC.to_index(d)[0])
    # angle 0: the reflection is about the horizontal line through the centre
    g = batch["goal_px"].numpy()
    np.testing.assert_allclose(g[flipped, 1], 2 * 239.5 - a["goal_px"][flipped, 1], atol=1e-4)
    np.testing.assert_array_equal(g[~flipped], a["goal_px"][~flipped])


def test_mirror_off_leaves_the_batch_alone_and_a_frame_cache_refuses_it():
    cache = _cache(50)
    out = CacheDataset(cache, np.arange(50)).__getitems__(list(range(50)))
    np.testing.assert_array_equal(out["image"].numpy(), cache.arrays["images"])
    with pytest.raises(ConfigError, match="augment.mirror.*not light-aligned"):
        CacheDataset(_cache(50, aligned=False), np.arange(50), Augment(mirror=0.5))


@pytest.mark.parametrize("bad", [-0.1, 1.5, float("nan")])
def test_mirror_probability_is_validated(bad):
    with pytest.raises(ConfigError, match="data.augment.mirror"):
        DataConfig(augment=Augment(mirror=bad)).validate()
