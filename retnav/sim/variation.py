"""Eye-to-eye variation: the light pipe's pose and the fundus' appearance drawn per seed.

Real eyes differ in more than their shape: the surgeon places the light pipe differently each
time (so the needle's shadow, the depth cue, falls in another direction and at another
length per mm of height), and pigment, vessel contrast, corneal haze and the microscope's zoom
vary. A network trained on one light pose learns that pose, not the cue. :func:`resolve_eye`
turns an :class:`EyeConfig` whose light pose is left open (null) and whose
:class:`AppearanceVariation` ranges are wide into a concrete one, deterministically from
``cfg.seed`` on an RNG stream of its own (the eye's geometry and texture draws are unchanged).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from retnav.sim.config import EyeConfig

_STREAM = 0x716E7  # the variation's own RNG stream, independent of the eye's geometry


def _u(rng: np.random.Generator, lo_hi: list[float]) -> float:
    lo, hi = (float(v) for v in lo_hi)
    return lo if hi <= lo else float(rng.uniform(lo, hi))


def light_pose(cfg: EyeConfig, rng: np.random.Generator) -> tuple[list[float], list[float]]:
    """Draw the light pipe's tip and aim point, (3,) mm each, eye frame (z up from the pole).

    Always consumes the same draws, so a fixed ``position_mm`` does not shift the aim's draw.
    """
    lc = cfg.light
    az = math.radians(_u(rng, lc.azimuth_deg))
    rad = _u(rng, lc.radius_mm)
    h = _u(rng, lc.height_mm)
    aim_r = lc.aim_radius_mm * math.sqrt(float(rng.uniform(0.0, 1.0)))
    aim_a = float(rng.uniform(0.0, 2.0 * math.pi))
    pos = [rad * math.cos(az), rad * math.sin(az), h]
    target = [aim_r * math.cos(aim_a), aim_r * math.sin(aim_a), 0.0]
    return pos, target


def resolve_eye(cfg: EyeConfig) -> EyeConfig:
    """A copy of ``cfg`` with the per-seed light pose and appearance applied.

    Returns an :class:`EyeConfig` whose ``light.position_mm`` and ``light.target_mm`` are set
    (drawn where null), whose light intensity, optics haze and mm/px carry the drawn
    brightness, haze and magnification, and whose ``variation`` ranges are collapsed to the
    drawn pigment and vessel-contrast factors (read by :class:`retnav.sim.eye.Eye`) and to the
    identity elsewhere, so resolving twice changes nothing.
    """
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, _STREAM]))
    pos, target = light_pose(cfg, rng)
    var = cfg.variation
    brightness = _u(rng, var.brightness)
    vessel = _u(rng, var.vessel_contrast)
    pigment = _u(rng, var.pigment)
    haze = _u(rng, var.haze)
    mag = _u(rng, var.magnification)
    light = dataclasses.replace(
        cfg.light,
        position_mm=list(cfg.light.position_mm) if cfg.light.position_mm is not None else pos,
        target_mm=list(cfg.light.target_mm) if cfg.light.target_mm is not None else target,
        intensity=cfg.light.intensity * brightness,
    )
    optics = dataclasses.replace(
        cfg.optics,
        haze=min(0.9, cfg.optics.haze + haze),
        mm_per_px=cfg.optics.mm_per_px / mag,
    )
    resolved_var = dataclasses.replace(
        var,
        brightness=[1.0, 1.0],
        vessel_contrast=[vessel, vessel],
        pigment=[pigment, pigment],
        haze=[0.0, 0.0],
        magnification=[1.0, 1.0],
    )
    out = dataclasses.replace(cfg, light=light, optics=optics, variation=resolved_var)
    out.validate()
    return out
