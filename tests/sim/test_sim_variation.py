"""Per-eye light pose and appearance (retnav.sim.variation)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from retnav.configs import load as load_config
from retnav.errors import ConfigError
from retnav.sim.config import EyeConfig, LightConfig, WorldConfig
from retnav.sim.variation import resolve_eye
from retnav.sim.world import World


def _yaml_eye(kind: str, seed: int, *overrides: str) -> EyeConfig:
    app = load_config("render", [f"eye={kind}", f"eye.seed={seed}", *overrides])
    return app.eye


@pytest.mark.parametrize("kind", ["open_sky", "intact"])
def test_light_pose_deterministic_and_in_range(kind: str) -> None:
    azimuths = []
    for seed in range(12):
        eye = _yaml_eye(kind, seed)
        a, b = resolve_eye(eye), resolve_eye(eye)
        assert a == b  # same seed, same pose, bit for bit
        assert resolve_eye(a) == a  # idempotent
        lc = eye.light
        x, y, z = a.light.position_mm
        az = math.degrees(math.atan2(y, x))
        lo, hi = lc.azimuth_deg
        az = (az - lo) % 360.0 + lo  # into the range's branch
        assert lo - 1e-9 <= az <= hi + 1e-9
        assert lc.radius_mm[0] - 1e-9 <= math.hypot(x, y) <= lc.radius_mm[1] + 1e-9
        assert lc.height_mm[0] <= z <= lc.height_mm[1]
        tx, ty, tz = a.light.target_mm
        assert math.hypot(tx, ty) <= lc.aim_radius_mm + 1e-12 and tz == 0.0
        m = eye.optics.mm_per_px / a.optics.mm_per_px
        assert eye.variation.magnification[0] <= m <= eye.variation.magnification[1]
        azimuths.append(az)
    # The draw actually spreads over the range (not one pose for every eye).
    assert np.ptp(azimuths) > 0.5 * (eye.light.azimuth_deg[1] - eye.light.azimuth_deg[0])


def test_explicit_position_is_kept_for_every_eye() -> None:
    poses = {
        tuple(resolve_eye(_yaml_eye("open_sky", s, "eye.light.position_mm=[5,1,8]")).light
              .position_mm)
        for s in range(4)
    }
    assert poses == {(5.0, 1.0, 8.0)}


def test_bad_range_is_refused() -> None:
    with pytest.raises(ConfigError, match=r"eye\.light\.azimuth_deg"):
        EyeConfig(light=LightConfig(azimuth_deg=[30.0, -30.0])).validate()


@pytest.mark.parametrize("azimuth", [-30.0, 30.0, 160.0])
def test_shadow_falls_away_from_the_light(azimuth: float) -> None:
    """The tip's shadow lies on the ray from the light through the tip (geometry), and the
    rendered image is darker there than the needle-free background."""
    light = LightConfig(position_mm=None, target_mm=None, azimuth_deg=[azimuth, azimuth],
                        radius_mm=[6.0, 6.0], height_mm=[8.0, 8.0], aim_radius_mm=0.0)
    world = World(WorldConfig(eye=EyeConfig(seed=3, light=light)))
    h = 1.0
    tip = world.default_tip(h)
    world.reset(world.rcm_state(tip))
    shadow, ok = world.shadow_tip()
    assert ok
    lp = world.renderer.light_position(world.offset)
    # Shadow = light + s (tip - light) at the retina: collinear, beyond the tip.
    u = (tip - lp) / np.linalg.norm(tip - lp)
    w = shadow - lp
    assert np.linalg.norm(w - (w @ u) * u) < 1e-3
    assert w @ u > np.linalg.norm(tip - lp)
    # Its direction in the image is opposite the light's azimuth (u = x right, v = -y).
    d_px = world.project(shadow) - world.project(tip)
    ang = math.degrees(math.atan2(-d_px[1], d_px[0]))
    diff = (ang - (azimuth + 180.0) + 180.0) % 360.0 - 180.0
    assert abs(diff) < 3.0
    # The shadow is in the picture: darker near its tip than without the needle.
    frame = world.render(noise=False).astype(float).mean(axis=2)
    bg = world.renderer.background(world.offset).image_u8.astype(float).mean(axis=2)
    # A point of the shaft's shadow on the retina: between the shadows of the tip and of a
    # shaft point 0.3 mm up the shaft (both found by the same ray cast).
    up = tip - 0.3 * world.state.axis
    (s_up,), (ok_up,) = world.renderer.shadow_points(up[None], world.offset)
    assert ok_up
    mid = world.project(0.5 * (shadow + s_up))
    c, r = int(round(mid[0])), int(round(mid[1]))
    patch = (slice(r - 2, r + 3), slice(c - 2, c + 3))
    assert frame[patch].mean() < 0.85 * bg[patch].mean()


def test_appearance_varies_per_seed() -> None:
    a = resolve_eye(_yaml_eye("intact", 0))
    b = resolve_eye(_yaml_eye("intact", 1))
    assert a.light.intensity != b.light.intensity
    assert a.variation.pigment != b.variation.pigment
    assert dataclasses.replace(a, seed=1) != b
