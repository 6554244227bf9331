"""The microscope image: retina, needle, and the needle's shadow from the light pipe.

What does not change between frames is cached per (eye offset, haze level): the retinal
point seen by every pixel (ray cast onto the bumpy height field), the lit and optically
degraded background, and how much light a full shadow removes at each pixel. Per frame, only
pixels in a thin band around the projected needle and its projected shadow are shaded, by
exact ray geometry:

* needle: the distance between each pixel's camera ray and the needle's axis, against the
  (bevel-tapered) radius, gives coverage; defocus (depth of field) and corneal blur widen the
  edge as a disc blur of the strip, which has a closed form.
* shadow: the distance between the segment from the pixel's retinal point to the light pipe
  and the needle's axis gives the occlusion; the light pipe is a disc of finite aperture, so
  the fraction of it hidden by the shaft (again a disc-strip overlap) is the soft penumbra.

Nothing depends on the tip's height except through these physical effects.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from retnav.sim.camera import Camera
from retnav.sim.eye import Eye

_MID = 0.35  # grey level around which contrast is reduced
_HAZE_COLOUR = np.array([0.78, 0.75, 0.70], np.float32)
_STEEL = np.array([0.72, 0.73, 0.76], np.float32)
_SHAFT_SAMPLES_MM = np.array(
    [
        0.0,
        0.05,
        0.12,
        0.25,
        0.4,
        0.6,
        0.9,
        1.3,
        1.8,
        2.5,
        3.3,
        4.3,
        5.5,
        7.0,
        8.8,
        11.0,
        13.5,
        16.5,
        20.0,
        24.0,
        28.0,
    ]
)


def disc_strip_coverage(delta: np.ndarray, half_width: np.ndarray, rho: np.ndarray) -> np.ndarray:
    """Fraction of a disc of radius ``rho`` centred ``delta`` off a strip's axis inside the strip.

    The strip has half-width ``half_width``; all in the same length unit, arrays broadcast.
    It is the coverage of a straight edge blurred by a disc (defocus, or a disc light seen
    past an occluder), exact for an infinite strip.
    """
    rho = np.maximum(rho, 1e-9)
    a = np.clip((half_width - delta) / rho, -1.0, 1.0)
    b = np.clip((-half_width - delta) / rho, -1.0, 1.0)

    def frac(x: np.ndarray) -> np.ndarray:
        return 0.5 + (x * np.sqrt(1.0 - x * x) + np.arcsin(x)) / np.pi

    return np.clip(frac(a) - frac(b), 0.0, 1.0)


def _closest_to_axis(
    origin: np.ndarray, direction: np.ndarray, tip: np.ndarray, axis: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest approach between rays (origin + s dir) and the needle axis (tip - sigma axis).

    Args: origin (N, 3) mm, direction (N, 3) unit, tip (3,) mm, axis (3,) unit (handle -> tip).
    Returns: s (N,) along the rays, sigma (N,) mm behind the tip along the shaft, and the
    offset vectors (N, 3) from the axis to the ray at closest approach.
    """
    w0 = origin - tip
    b = direction @ axis
    d = np.einsum("ij,ij->i", w0, direction)
    e = w0 @ axis
    denom = np.maximum(1.0 - b * b, 1e-12)
    s = (b * e - d) / denom
    t = (e - b * d) / denom
    offset = w0 + s[:, None] * direction - t[:, None] * axis
    return s, -t, offset


@dataclass
class Background:
    """The cached, needle-free image for one eye offset and haze level.

    q: (H, W, 3) float32 mm robot frame, the retinal point seen by each pixel.
    image: (H, W, 3) float32 in [0, 1], after optics; image_u8 the same as uint8.
    shadow_gain: (H, W, 3) float32, what a complete shadow subtracts at each pixel.
    optics_scale: (H, W) float32, vignette x (1 - haze) x contrast (for the needle's colour).
    optics_offset: (H, W, 3) float32, the additive part of the optics at each pixel.
    """

    q: np.ndarray
    image: np.ndarray
    image_u8: np.ndarray
    shadow_gain: np.ndarray
    optics_scale: np.ndarray
    optics_offset: np.ndarray
    blur_px: float

    def __post_init__(self) -> None:
        # Flat (H*W, 3) views for fast gathers at the band's pixel indices.
        self.q_flat = self.q.reshape(-1, 3)
        self.image_flat = self.image.reshape(-1, 3)
        self.shadow_gain_flat = self.shadow_gain.reshape(-1, 3)
        self.optics_offset_flat = self.optics_offset.reshape(-1, 3)
        self._jac: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self.grid_u: np.ndarray | None = None  # (H, W) float32 pixel grid, with the Jacobian
        self.grid_v: np.ndarray | None = None

    def shift_jacobian(self, camera: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """d u'/d delta for a move of the eye by delta along x, y, z: three (H, W, 2) float32
        px/mm fields, u'(delta) = project(q - delta) (computed once, by central differences
        of 0.01 mm), with the pixel grid (``grid_u``, ``grid_v``)."""
        if self._jac is None:
            h = 0.01
            q = self.q.astype(np.float64)
            out = []
            for k in range(3):
                e = np.zeros(3)
                e[k] = h
                out.append(((camera.project(q - e) - camera.project(q + e)) / (2 * h))
                           .astype(np.float32))
            self._jac = (out[0], out[1], out[2])
            H, W = self.q.shape[:2]
            u, v = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
            self.grid_u, self.grid_v = u, v
        return self._jac


class Renderer:
    """Renders frames of one eye seen by one camera (see the module docstring)."""

    def __init__(
        self,
        eye: Eye,
        camera: Camera,
        needle_radius_mm: float = 0.05,
        bevel_length_mm: float = 0.25,
        cache_size: int = 8,
        reuse_mm: float = 0.0,
    ) -> None:
        self.eye, self.camera = eye, camera
        self.radius = needle_radius_mm
        self.bevel = bevel_length_mm
        self.cache_size = cache_size
        self.reuse_mm = float(reuse_mm)
        self._cache: OrderedDict[tuple, Background] = OrderedDict()
        # Backgrounds built in full, with their offsets: the sources a moved one is made from
        # (never a moved one, so that resampling does not compound).
        self._sources: OrderedDict[tuple, tuple[np.ndarray, Background]] = OrderedDict()
        self._direct = self._direct_fraction()
        rng = np.random.default_rng(np.random.SeedSequence([eye.cfg.seed, 0xF10A7]))
        self._floaters = self._draw_floaters(rng)
        self._noise = self._noise_bank(rng)

    # --- caches ---------------------------------------------------------------------------

    def _direct_fraction(self) -> np.ndarray:
        """(ny, nx) direct light over (ambient + direct) on the eye's height grid."""
        eye = self.eye
        gx, gy = eye.height_grid.coords()
        pts = np.stack([gx, gy, eye.height], axis=-1)
        return eye.irradiance(pts, eye.normal.astype(float)).astype(np.float32)

    def _draw_floaters(self, rng: np.random.Generator) -> np.ndarray | None:
        n = self.eye.cfg.optics.floaters
        if n == 0:
            return None
        h, w = self.camera.height, self.camera.width
        m = np.ones((h, w), np.float32)
        for _ in range(n):
            pts = np.cumsum(rng.normal(0, 6.0, size=(int(rng.integers(8, 30)), 2)), axis=0)
            pts += rng.uniform([0, 0], [w, h])
            cv2.polylines(
                m,
                [pts.astype(np.int32).reshape(-1, 1, 2)],
                False,
                float(rng.uniform(0.6, 0.85)),
                int(rng.integers(3, 9)),
                cv2.LINE_AA,
            )
        return cv2.GaussianBlur(m, (0, 0), 5.0)

    def _noise_bank(self, rng: np.random.Generator) -> list[tuple[np.ndarray, np.ndarray]]:
        cfg = self.camera.cfg
        if cfg.noise_std <= 0:
            return []
        bank = []
        for _ in range(cfg.noise_bank):
            n = np.rint(rng.normal(0.0, cfg.noise_std, (cfg.height, cfg.width, 3)))
            n = np.clip(n, -255, 255)
            bank.append((np.maximum(n, 0).astype(np.uint8), np.maximum(-n, 0).astype(np.uint8)))
        return bank

    def background(self, offset: np.ndarray, minutes: float | None = None) -> Background:
        """The cached background for the eye displaced by ``offset`` (3,) mm (robot frame)."""
        optics = self.eye.cfg.optics
        minutes = optics.minutes_since_preparation if minutes is None else minutes
        offset = np.asarray(offset, float)
        key = (tuple(np.round(offset, 6)), round(minutes * 2.0) / 2.0)
        bg = self._cache.get(key)
        if bg is not None:
            self._cache.move_to_end(key)
            return bg
        src = self._nearest_source(offset, key[1])
        if src is not None:
            bg = self._moved_background(src[1], offset - src[0])
        else:
            bg = self._build_background(offset, key[1])
            self._sources[key] = (offset.copy(), bg)
            if len(self._sources) > self.cache_size:
                self._sources.popitem(last=False)
        self._cache[key] = bg
        if len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return bg

    def _nearest_source(self, offset: np.ndarray, minutes: float
                        ) -> tuple[np.ndarray, Background] | None:
        """The fully built background nearest ``offset`` (3,) mm at ``minutes``, if within
        ``reuse_mm`` on every axis (None when reuse is off or none is near)."""
        if self.reuse_mm <= 0.0:
            return None
        best, best_d = None, self.reuse_mm
        for (_, m), (off, bg) in self._sources.items():
            d = float(np.max(np.abs(offset - off)))
            if m == minutes and d <= best_d:
                best, best_d = (off, bg), d
        return best

    def _moved_background(self, src: Background, delta: np.ndarray) -> Background:
        """``src`` for the eye moved on by ``delta`` (3,) mm, robot frame, without a rebuild.

        The rays are fixed, so pixel u now sees what the source saw where the point q(u) -
        delta projects: u' = project(q(u) - delta), to first order in delta (exact for a
        translation up to the retina's curvature over delta: ~1e-4 mm at 0.05 mm). The
        source's image, shadow gain and retinal points are resampled there (bicubic for the
        images, bilinear for the points, which then move by delta); the optics' vignette and
        haze stay with the camera."""
        cam = self.camera
        J = src.shift_jacobian(cam)
        d = np.asarray(delta, np.float32)
        mx = J[0][..., 0] * d[0] + J[1][..., 0] * d[1] + J[2][..., 0] * d[2] + src.grid_u
        my = J[0][..., 1] * d[0] + J[1][..., 1] * d[1] + J[2][..., 1] * d[2] + src.grid_v

        def at(a: np.ndarray, how: int) -> np.ndarray:
            return cv2.remap(a, mx, my, how, borderMode=cv2.BORDER_REPLICATE)

        q = at(src.q, cv2.INTER_LINEAR) + d
        image = np.clip(at(src.image, cv2.INTER_CUBIC), 0.0, 1.0)
        image_u8 = np.clip(image * 255.0 + 0.5, 0, 255).astype(np.uint8)
        gain = at(src.shadow_gain, cv2.INTER_CUBIC)
        return Background(q, image, image_u8, gain, src.optics_scale, src.optics_offset,
                          src.blur_px)

    def _build_background(self, offset: np.ndarray, minutes: float) -> Background:
        eye, cam = self.eye, self.camera
        lc, optics = eye.cfg.light, eye.cfg.optics
        rays = cam.ray_grid().astype(np.float32)
        origin = (cam.center - offset).astype(np.float32)  # camera centre in the eye frame
        hg = eye.height_grid
        height = eye.height.astype(np.float32)
        # Fixed point z <- H(xy(z)) along each ray; contracts fast as the rays are near vertical.
        z = np.zeros(rays.shape[:2], np.float32)
        tx = rays[..., 0] / rays[..., 2]
        ty = rays[..., 1] / rays[..., 2]
        for _ in range(6):
            x = origin[0] + (z - origin[2]) * tx
            y = origin[1] + (z - origin[2]) * ty
            z = cv2.remap(
                height,
                (x - hg.x0) / hg.step,
                (y - hg.y0) / hg.step,
                cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_REPLICATE,
            )
        x = origin[0] + (z - origin[2]) * tx
        y = origin[1] + (z - origin[2]) * ty
        q = np.stack([x + offset[0], y + offset[1], z + offset[2]], axis=-1).astype(np.float32)

        tg = eye.tex_grid
        albedo = cv2.remap(
            eye.albedo,
            (x - tg.x0) / tg.step,
            (y - tg.y0) / tg.step,
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REFLECT,
        )
        direct = cv2.remap(
            self._direct,
            (x - hg.x0) / hg.step,
            (y - hg.y0) / hg.step,
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        )
        exposure = cam.cfg.exposure
        light = lc.ambient + (1.0 - lc.ambient) * direct
        clean = albedo * (exposure * light)[..., None]
        gain = albedo * (exposure * (1.0 - lc.ambient) * direct)[..., None]
        if self._floaters is not None:
            clean *= self._floaters[..., None]
            gain *= self._floaters[..., None]
        blur = optics.blur_at(minutes)
        if blur > 0.05:
            clean = cv2.GaussianBlur(clean, (0, 0), blur)
        haze = optics.haze_at(minutes)
        vig = np.ones(rays.shape[:2], np.float32)
        if optics.vignette_radius > 0:
            u, v = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
            r = np.hypot(u - cam.cx, v - cam.cy) / np.hypot(cam.cx, cam.cy)
            vig = np.clip(1.0 - ((r - optics.vignette_radius) / 0.12), 0.0, 1.0).astype(np.float32)
            vig = vig * vig * (3 - 2 * vig)
        scale = (vig * (1.0 - haze) * optics.contrast).astype(np.float32)
        off_mid = (1.0 - haze) * (1.0 - optics.contrast) * _MID
        offset_img = (vig[..., None] * (off_mid + haze * _HAZE_COLOUR)).astype(np.float32)
        image = np.clip(clean * scale[..., None] + offset_img, 0.0, 1.0)
        image_u8 = np.clip(image * 255.0 + 0.5, 0, 255).astype(np.uint8)
        return Background(q, image, image_u8, gain * scale[..., None], scale, offset_img, blur)

    # --- geometry helpers -------------------------------------------------------------------

    def light_position(self, offset: np.ndarray) -> np.ndarray:
        """The light pipe's tip (3,) mm in the robot frame, for the eye at ``offset``."""
        return self.eye.light_pos + np.asarray(offset, float)

    def shadow_points(
        self, points: np.ndarray, offset: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Where the light pipe casts robot-frame ``points`` (N, 3) onto the retina.

        Returns (shadow points (N, 3) mm robot frame, valid (N,) bool).
        """
        off = np.asarray(offset, float)
        light = self.eye.light_pos
        pts = np.atleast_2d(points) - off
        hit, ok = self.eye.intersect(np.broadcast_to(light, pts.shape), pts - light)
        # The shadow lies beyond the occluder: the hit must be farther than the point itself.
        beyond = np.einsum("ij,ij->i", hit - light, pts - light) >= (
            np.einsum("ij,ij->i", pts - light, pts - light) - 1e-6
        )
        return hit + off, ok & beyond

    def _radius(self, sigma: np.ndarray) -> np.ndarray:
        """Needle radius (mm) at ``sigma`` mm behind the tip (bevel taper; 0 past the tip)."""
        if self.bevel <= 0:
            return np.where(sigma >= 0, self.radius, 0.0)
        return self.radius * np.clip(sigma / self.bevel, 0.0, 1.0)

    # --- frames ---------------------------------------------------------------------------

    def render(
        self,
        tip: np.ndarray,
        axis: np.ndarray,
        offset: np.ndarray,
        minutes: float | None = None,
        rng: np.random.Generator | None = None,
        shaft_length_mm: float | None = None,
    ) -> np.ndarray:
        """One frame, RGB uint8 (H, W, 3).

        Args:
            tip: (3,) mm robot frame, the needle tip.
            axis: (3,) unit vector, robot frame, along the shaft from the handle to the tip.
            offset: (3,) mm robot frame, the eye's displacement by the stage.
            minutes: minutes since preparation (haze and corneal blur); None = the config's.
            rng: picks the sensor-noise pattern; None = no noise.
            shaft_length_mm: visible shaft length behind the tip (default: up to the incision).
        """
        bg = self.background(offset, minutes)
        frame = bg.image_u8.copy()
        tip = np.asarray(tip, float)
        axis = np.asarray(axis, float)
        axis = axis / np.linalg.norm(axis)
        if shaft_length_mm is None:
            shaft_length_mm = float(np.linalg.norm(self.eye.incision + offset - tip))
        sig = _SHAFT_SAMPLES_MM[_SHAFT_SAMPLES_MM < shaft_length_mm]
        shaft = tip - np.append(sig, shaft_length_mm)[:, None] * axis
        needle_px, shadow_px = self._bands(shaft, offset, bg.blur_px)
        light = self.light_position(offset)
        if shadow_px is not None:
            self._shade_shadow(frame, bg, *shadow_px, tip, axis, shaft_length_mm, light)
        if needle_px is not None:
            self._shade_needle(frame, bg, *needle_px, tip, axis, shaft_length_mm, light)
        if rng is not None and self._noise:
            pos, neg = self._noise[int(rng.integers(len(self._noise)))]
            cv2.add(frame, pos, dst=frame)
            cv2.subtract(frame, neg, dst=frame)
        return frame

    def _bands(
        self, shaft: np.ndarray, offset: np.ndarray, blur_px: float
    ) -> tuple[tuple[np.ndarray] | None, tuple[np.ndarray] | None]:
        """Flat pixel indices near the projected needle, and near its projected shadow."""
        cam = self.camera
        uv = cam.project(shaft)
        mmpp = cam.mm_per_px_at(shaft[:, 2])
        defocus = cam.cfg.dof_blur_px_per_mm * np.abs(shaft[:, 2] - cam.cfg.focus_z_mm)
        # The disc blur has compact support: radius + blur radius bounds the footprint.
        needle_w = self.radius / mmpp + np.sqrt(0.25 + defocus**2 + blur_px**2) + 1.5
        needle = self._polyline_pixels(uv, needle_w)
        hit, ok = self.shadow_points(shaft, offset)
        n_ok = len(ok) if ok.all() else int(np.argmin(ok))  # the run of hits from the tip
        if n_ok == 0:
            return needle, None
        light = self.light_position(offset)
        d_l = np.linalg.norm(shaft[:n_ok] - light, axis=1)
        d_q = np.linalg.norm(hit[:n_ok] - light, axis=1)
        half = self.radius * d_q / d_l
        pen = self.eye.cfg.light.aperture_radius_mm * np.maximum(d_q - d_l, 0.0) / d_l
        shadow_w = (half + pen) / cam.mm_per_px_at(hit[:n_ok, 2]) + blur_px + 2.0
        return needle, self._polyline_pixels(cam.project(hit[:n_ok]), shadow_w)

    def _polyline_pixels(self, uv: np.ndarray, half_width: np.ndarray) -> tuple[np.ndarray] | None:
        """Flat indices (row * W + col) of pixels within ``half_width`` px of polyline ``uv``."""
        cam = self.camera
        wmax = float(np.max(half_width))
        lo = np.maximum(np.floor(np.min(uv, axis=0) - wmax - 1), 0).astype(int)
        hi = np.minimum(np.ceil(np.max(uv, axis=0) + wmax + 1), [cam.width - 1, cam.height - 1])
        hi = hi.astype(int)
        if np.any(hi < lo):
            return None
        mask = np.zeros((hi[1] - lo[1] + 1, hi[0] - lo[0] + 1), np.uint8)
        q = np.round((uv - lo) * 4).astype(np.int32)
        if len(q) == 1:
            cv2.circle(mask, (int(q[0, 0]), int(q[0, 1])), int(4 * half_width[0]), 255, -1, shift=2)
        for i in range(len(q) - 1):
            thick = int(min(2 * max(half_width[i], half_width[i + 1]) + 1, 255))
            cv2.line(
                mask,
                (int(q[i, 0]), int(q[i, 1])),
                (int(q[i + 1, 0]), int(q[i + 1, 1])),
                255,
                thick,
                cv2.LINE_8,
                shift=2,
            )
        vs, us = np.nonzero(mask)
        if len(vs) == 0:
            return None
        return ((vs + lo[1]) * cam.width + (us + lo[0]),)

    def _shade_shadow(
        self,
        frame: np.ndarray,
        bg: Background,
        idx: np.ndarray,
        tip: np.ndarray,
        axis: np.ndarray,
        shaft_length: float,
        light: np.ndarray,
    ) -> None:
        """Darken pixels whose view of the light pipe the shaft hides (soft penumbra)."""
        lc = self.eye.cfg.light
        q = bg.q_flat[idx]
        to_l = light.astype(np.float32) - q
        d_l = np.sqrt(np.einsum("ij,ij->i", to_l, to_l))
        to_l /= d_l[:, None]
        s, sigma, off = _closest_to_axis(q, to_l, tip.astype(np.float32), axis.astype(np.float32))
        between = (s > 0) & (s < d_l) & (sigma <= shaft_length) & (sigma >= 0)
        if not np.any(between):
            return
        idx, s, sigma, off, d_l, q = (a[between] for a in (idx, s, sigma, off, d_l, q))
        delta = np.sqrt(np.einsum("ij,ij->i", off, off))
        rho = lc.aperture_radius_mm * s / d_l
        # Corneal blur and pixel size, mapped to the occluder's distance from the retina.
        px_mm = self.camera.mm_per_px_at(q[:, 2]) * np.float32(np.hypot(0.5, bg.blur_px))
        rho = np.sqrt(rho * rho + (px_mm * (d_l - s) / d_l) ** 2)
        covered = disc_strip_coverage(delta, self._radius(sigma), rho)
        colour = bg.image_flat[idx] - covered[:, None] * bg.shadow_gain_flat[idx]
        frame.reshape(-1, 3)[idx] = np.clip(colour * 255.0 + 0.5, 0, 255).astype(np.uint8)

    def _shade_needle(
        self,
        frame: np.ndarray,
        bg: Background,
        idx: np.ndarray,
        tip: np.ndarray,
        axis: np.ndarray,
        shaft_length: float,
        light: np.ndarray,
    ) -> None:
        """Composite the shaded, defocused needle over the pixels near its projection."""
        cam, eye = self.camera, self.eye
        lc = eye.cfg.light
        rays = cam.ray_grid32().reshape(-1, 3)[idx]
        # Closest approach of each camera ray to the axis; the rays share one origin.
        w0 = cam.center - tip
        b = rays @ axis.astype(np.float32)
        d = rays @ w0.astype(np.float32)
        e = float(w0 @ axis)
        denom = np.maximum(1.0 - b * b, 1e-9)
        s = (b * e - d) / denom
        sigma = -(e - b * d) / denom
        keep = (sigma >= -self.radius) & (sigma <= shaft_length)
        if not np.any(keep):
            return
        idx, rays, s, sigma, b = idx[keep], rays[keep], s[keep], sigma[keep], b[keep]
        p_ax = tip.astype(np.float32) - sigma[:, None] * axis.astype(np.float32)
        off = cam.center.astype(np.float32) + s[:, None] * rays - p_ax
        z = p_ax[:, 2]
        mmpp = cam.mm_per_px_at(z)
        defocus = cam.cfg.dof_blur_px_per_mm * np.abs(z - cam.cfg.focus_z_mm)
        rho_px = np.sqrt(0.25 + defocus * defocus + bg.blur_px**2)
        radius = self._radius(sigma)
        delta = np.sqrt(np.einsum("ij,ij->i", off, off))
        cov = disc_strip_coverage(delta / mmpp, radius / mmpp, rho_px)
        # Shading: the cylinder's normal at the visible point, lit by the light pipe.
        e_v = -rays + b[:, None] * axis.astype(np.float32)
        e_v /= np.sqrt(np.einsum("ij,ij->i", e_v, e_v))[:, None]
        e_p = np.cross(axis.astype(np.float32), e_v)
        t = np.clip(np.einsum("ij,ij->i", off, e_p) / self.radius, -1.0, 1.0)
        n = t[:, None] * e_p + np.sqrt(1.0 - t * t)[:, None] * e_v
        to_light = light.astype(np.float32) - p_ax
        r_l = np.maximum(np.sqrt(np.einsum("ij,ij->i", to_light, to_light)), 1.0)
        l_dir = to_light / r_l[:, None]
        r0 = float(np.linalg.norm(np.asarray(lc.target_mm) - eye.light_pos))
        irr = lc.intensity * np.minimum((r0 / r_l) ** 2, 3.0)
        diffuse = np.maximum(np.einsum("ij,ij->i", n, l_dir), 0.0) * irr
        h = l_dir - rays
        h /= np.sqrt(np.einsum("ij,ij->i", h, h))[:, None]
        spec = np.maximum(np.einsum("ij,ij->i", n, h), 0.0) ** 30 * irr
        shade = lc.ambient * (0.55 + 0.45 * n[:, 2]) + 0.7 * diffuse
        needle = (_STEEL * shade[:, None] + 0.8 * spec[:, None]) * cam.cfg.exposure
        needle = needle * bg.optics_scale.reshape(-1)[idx][:, None] + bg.optics_offset_flat[idx]
        flat = frame.reshape(-1, 3)
        under = flat[idx].astype(np.float32) * (1.0 / 255.0)
        colour = under + cov[:, None] * (needle - under)
        flat[idx] = np.clip(colour * 255.0 + 0.5, 0, 255).astype(np.uint8)


def side_view(
    eye: Eye,
    renderer: Renderer,
    tip: np.ndarray,
    axis: np.ndarray,
    offset: np.ndarray,
    clearance_mm: float,
    path: str,
) -> None:
    """A side-view diagram (PNG at ``path``): retina profile, needle, light and shadow ray.

    The section is the vertical plane through the light pipe and the tip, so the shadow ray
    lies in it; the needle is drawn by its projection onto that plane. Robot frame, mm.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    off = np.asarray(offset, float)
    light = renderer.light_position(off)
    tip = np.asarray(tip, float)
    (shadow,), (ok,) = renderer.shadow_points(tip[None], off)
    horiz = tip[:2] - light[:2]
    e = horiz / max(np.linalg.norm(horiz), 1e-9)
    s_min = -1.0
    s_max = float(np.linalg.norm(horiz)) + 4.0
    s = np.linspace(s_min, s_max, 400)
    xy = light[:2] + s[:, None] * e
    z = eye.surface_z(xy[:, 0] - off[0], xy[:, 1] - off[1]) + off[2]

    def coord(p: np.ndarray) -> tuple[float, float]:
        return float((p[:2] - light[:2]) @ e), float(p[2])

    fig, (ax0, ax1) = plt.subplots(
        1, 2, figsize=(10, 4), dpi=100, gridspec_kw={"width_ratios": [3, 2]}
    )
    for ax in (ax0, ax1):
        ax.fill_between(s, z - 3, z, color="#c8553d", alpha=0.5, lw=0)
        ax.plot(s, z, color="#8c2f1f", lw=1.5, label="retina")
        handle = tip - 14.0 * axis
        ax.plot(*zip(coord(handle), coord(tip), strict=True), color="#444", lw=3, label="needle")
        ax.plot(*coord(light), "o", color="#f5c518", ms=9, mec="k", label="light pipe")
        if ok:
            ax.plot(
                *zip(coord(light), coord(shadow), strict=True),
                "--",
                color="#f5a518",
                lw=1,
                label="shadow ray",
            )
            ax.plot(*coord(shadow), "x", color="k", ms=8, label="shadow tip")
        ax.plot(*coord(tip), "o", color="#1f77b4", ms=5, label="tip")
        ax.set_xlabel("distance from light pipe, horizontal (mm)")
        ax.set_ylabel("robot z (mm)")
    ax0.set_xlim(s_min, s_max)
    ax0.set_ylim(min(z.min(), tip[2]) - 1.0, light[2] + 1.5)
    ax0.set_aspect("equal")
    ax0.set_title("section through light pipe and tip")
    ax0.legend(loc="best", fontsize=7, framealpha=0.8)
    ts, tz = coord(tip)
    w = max(4 * clearance_mm, 0.4)
    ax1.set_xlim(ts - w, ts + w)
    ax1.set_ylim(tz - clearance_mm - 0.6 * w, tz + 0.6 * w)
    ax1.set_title(f"zoom: clearance {clearance_mm:.3f} mm")
    fig.tight_layout()
    tmp = path + ".tmp.png"
    fig.savefig(tmp)
    plt.close(fig)
    import os

    os.replace(tmp, path)


def compose_side_by_side(frame_rgb: np.ndarray, side_png: str, out_path: str) -> None:
    """Write ``frame_rgb`` and the side-view PNG next to each other as one PNG (atomic)."""
    side = cv2.imread(side_png, cv2.IMREAD_COLOR)
    f = cv2.cvtColor(frame_rgb, cv2.COLOR_RGB2BGR)
    scale = f.shape[0] / side.shape[0]
    side = cv2.resize(
        side, (int(math.ceil(side.shape[1] * scale)), f.shape[0]), interpolation=cv2.INTER_AREA
    )
    write_png(out_path, np.hstack([f, side]), bgr=True)


def write_png(path: str, image: np.ndarray, bgr: bool = False) -> None:
    """Write an RGB (or, with ``bgr``, BGR) uint8 image to ``path`` via a temporary file."""
    import os

    img = image if bgr else cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise OSError(f"could not encode PNG for {path}")
    tmp = f"{path}.tmp"
    with open(tmp, "wb") as fh:
        fh.write(buf.tobytes())
    os.replace(tmp, path)
