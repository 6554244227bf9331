"""The light-aligned fovea: views turned so that the tip's shadow falls along +u, labels that
turn with the image, and the light pipe's pixel from a recording's metadata."""

from __future__ import annotations

import math

import numpy as np
import pytest

from retnav.data.transforms import fovea_views, light_angle, std_to_robot, to_view_frame
from retnav.errors import ConfigError

H, W = 480, 640


def _blob(u0: float, v0: float, sigma: float = 2.0) -> np.ndarray:
    uu, vv = np.meshgrid(np.arange(W), np.arange(H))
    img = np.exp(-((uu - u0) ** 2 + (vv - v0) ** 2) / (2 * sigma**2))
    return np.repeat((img * 255 + 0.5).astype(np.uint8)[..., None], 3, axis=2)


def _centroid(a: np.ndarray) -> np.ndarray:
    a = a.astype(np.float64)
    y, x = np.mgrid[: a.shape[0], : a.shape[1]]
    return np.array([(a * x).sum(), (a * y).sum()]) / a.sum()


def _rot(a: float) -> np.ndarray:
    return np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])


@pytest.mark.parametrize("angle", [0.0, 0.7, -2.0, math.pi])
def test_a_marker_lands_at_its_offset_turned_and_scaled(angle: float) -> None:
    s, goal, off = 48, np.array([300.3, 250.7]), np.array([12.0, -7.0])
    views = fovea_views(_blob(*(goal + off)), goal[None], s, (1, 2), np.array([angle]))
    for k, f in enumerate((1, 2)):
        c = _centroid(views[0, k, :, :, 0]) - (s - 1) / 2
        assert np.allclose(c, _rot(-angle) @ off / f, atol=0.05), (angle, f, c)


def test_no_turn_is_the_plain_fovea() -> None:
    frame = np.random.default_rng(0).integers(0, 256, (H, W, 3), dtype=np.uint8)
    g = np.array([[320.4, 240.6], [100.0, 400.25]])
    plain = fovea_views(frame, g, 32, (1, 2, 4)).astype(int)
    turned = fovea_views(frame, g, 32, (1, 2, 4), np.zeros(2)).astype(int)
    # warpAffine interpolates at 1/32 px, getRectSubPix exactly: a grey level or two apart
    assert np.abs(plain - turned).max() <= 3


def test_the_label_turns_with_the_image() -> None:
    """A point at robot-frame offset d_xy from the goal is drawn at image offset (d_x, -d_y)
    (v runs along -y); in the turned view it appears where the view-frame label says."""
    rng = np.random.default_rng(1)
    for _ in range(20):
        a = rng.uniform(-math.pi, math.pi)
        d = rng.normal(size=(1, 3))
        dv = to_view_frame(d, np.array([a]))
        q = _rot(-a) @ np.array([d[0, 0], -d[0, 1]])  # where the view shows it (u, v)
        assert np.allclose(dv[0, :2], [q[0], -q[1]]) and dv[0, 2] == d[0, 2]
        assert np.allclose(to_view_frame(dv, np.array([a]), inverse=True), d)
        # lengths are kept, and so is the total variance
        sd = np.abs(rng.normal(size=(1, 3)))
        sr = std_to_robot(sd, np.array([a]))
        assert np.isclose((sr[0, :2] ** 2).sum(), (sd[0, :2] ** 2).sum())


def test_light_angle_points_from_the_light_to_the_goal_and_refuses_bad_input() -> None:
    a = light_angle(np.array([[10.0, 10.0], [-5.0, 0.0]]), np.array([0.0, 0.0]))
    assert np.allclose(a, [math.pi / 4, math.pi])
    with pytest.raises(ConfigError, match="light_px"):
        light_angle(np.array([[1.0, 1.0]]), np.array([np.nan, 0.0]))
    with pytest.raises(ConfigError, match="angle"):
        fovea_views(np.zeros((H, W, 3), np.uint8), np.array([[1.0, 1.0]]), 8, (1,),
                    np.zeros(2))


@pytest.mark.parametrize("kind,seed", [("open_sky", 5), ("intact", 7)])
def test_the_shadow_falls_along_the_light_angle_from_the_metadata(kind: str, seed: int) -> None:
    """Geometry: the light pipe's pixel recorded in a shard's metadata gives the direction in
    which the rendered tip's shadow lies from the tip, for a per-seed light pose; the
    navigation's calibrated light pixel (no error) is the same pixel."""
    from retnav.configs import load
    from retnav.data.cache import light_px_from_metadata
    from retnav.data.collect import shard_metadata
    from retnav.nav.sensors import Sensors
    from retnav.sim.world import World

    app = load("collect", [f"eye={kind}", f"eye.seed={seed}"])
    wcfg = app.world_config()
    world = World(wcfg)
    light_px = light_px_from_metadata(shard_metadata(world, wcfg, app.collect, "test"))
    assert np.allclose(light_px, world.project(world.eye.light_pos), atol=1e-6)
    assert np.allclose(Sensors(world).light_px(), light_px, atol=1e-9)
    for xy in ((0.0, 0.0), (1.0, -0.5), (-1.2, 0.8)):
        tip = world.default_tip(1.0, xy)
        world.reset(world.rcm_state(tip))
        shadow, ok = world.shadow_tip()
        assert ok
        tip_px = world.project(tip)
        d_px = world.project(shadow) - tip_px
        want = light_angle(tip_px[None], light_px)[0]
        diff = (math.atan2(d_px[1], d_px[0]) - want + math.pi) % (2 * math.pi) - math.pi
        assert abs(math.degrees(diff)) < 3.0, (xy, math.degrees(diff))
    # a calibration error moves the pixel by at most its size over the magnification there
    err = Sensors(world, light_error_mm=0.5, light_rng=np.random.default_rng(3)).light_px()
    mm_per_px = float(world.camera.mm_per_px_at(world.eye.light_pos[2] + 0.5))
    assert 0.0 < np.linalg.norm(err - light_px) * mm_per_px <= 0.5 + 1e-6
