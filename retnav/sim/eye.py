"""A procedural porcine eye: retinal surface, appearance, incision point and light pipe.

Eye frame: origin at the lowest point of the untilted retinal bowl (the posterior pole), z up
toward the microscope, x and y parallel to the robot's when the stage is at rest. Millimetres.

The retina is the lower sheet of a tilted ellipsoid (semi-axes drawn per eye) plus smooth
Gaussian bumps and elongated folds, sampled on a regular height grid, so a local ellipsoid fit
is an approximation, as in tissue. Appearance is an albedo texture on the same (x, y) extent.
Everything is drawn from one ``numpy.random.Generator`` seeded by ``cfg.seed`` in a fixed
order, so the same seed gives the same eye bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from retnav.sim.config import EyeConfig
from retnav.sim.variation import resolve_eye

HEIGHT_STEP_MM = 0.025


def _rotation_xy(rx: float, ry: float) -> np.ndarray:
    """Rotation about x by ``rx`` then about y by ``ry`` (radians) -> (3, 3)."""
    cx, sx, cy, sy = math.cos(rx), math.sin(rx), math.cos(ry), math.sin(ry)
    rot_x = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    rot_y = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    return rot_y @ rot_x


@dataclass(frozen=True)
class Grid:
    """A regular (x, y) grid: ``x = x0 + i * step`` (columns), ``y = y0 + j * step`` (rows)."""

    x0: float
    y0: float
    step: float
    nx: int
    ny: int

    def coords(self) -> tuple[np.ndarray, np.ndarray]:
        """X, Y: (ny, nx) mm, eye frame."""
        xs = self.x0 + self.step * np.arange(self.nx)
        ys = self.y0 + self.step * np.arange(self.ny)
        return np.meshgrid(xs, ys)

    def to_index(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Fractional (column, row) indices of eye-frame points (mm)."""
        return (x - self.x0) / self.step, (y - self.y0) / self.step


def bilinear(grid: Grid, values: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear lookup of ``values`` (ny, nx[, C]) at eye-frame (x, y) mm; clamped at the edges."""
    ci, rj = grid.to_index(np.asarray(x, float), np.asarray(y, float))
    ci = np.clip(ci, 0.0, grid.nx - 1.000001)
    rj = np.clip(rj, 0.0, grid.ny - 1.000001)
    i0 = ci.astype(np.int64)
    j0 = rj.astype(np.int64)
    fx = ci - i0
    fy = rj - j0
    if values.ndim == 3:
        fx = fx[..., None]
        fy = fy[..., None]
    v00 = values[j0, i0]
    v01 = values[j0, i0 + 1]
    v10 = values[j0 + 1, i0]
    v11 = values[j0 + 1, i0 + 1]
    return (v00 * (1 - fx) + v01 * fx) * (1 - fy) + (v10 * (1 - fx) + v11 * fx) * fy


class Eye:
    """One procedurally generated porcine eye (see module docstring for the frame).

    Attributes:
        center: (3,) mm, eye frame, centre of the retinal ellipsoid.
        semi_axes: (3,) mm, semi-axes of the retinal ellipsoid before the bumps.
        rotation: (3, 3) the ellipsoid's axes (columns) in the eye frame.
        height_grid / height: (ny, nx) mm, z of the retina over the grid (eye frame).
        normal: (ny, nx, 3) unit surface normals pointing into the eye (up).
        tex_grid / albedo: (ny, nx, 3) float32 RGB albedo in [0, 1].
        incision: (3,) mm, eye frame, the scleral incision point p_s.
        light_pos, light_dir: (3,) the light pipe's tip (mm) and unit pointing direction.
        globe_radius: mm, radius of the spherical globe (axial length / 2).
    """

    def __init__(self, cfg: EyeConfig) -> None:
        cfg.validate()
        cfg = resolve_eye(cfg)  # the per-seed light pose and appearance (idempotent)
        self.cfg = cfg
        rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 0x5E7A]))
        lo, hi = cfg.semi_axes_mm
        self.semi_axes = rng.uniform(lo, hi, size=3)
        tilt = math.radians(cfg.tilt_max_deg)
        self.rotation = _rotation_xy(rng.uniform(-tilt, tilt), rng.uniform(-tilt, tilt))
        # The untilted bowl's bottom is at the origin: centre one z-semi-axis above it.
        self.center = np.array([0.0, 0.0, self.semi_axes[2]])
        self.globe_radius = cfg.axial_length_mm / 2.0

        ex, ey = cfg.extent_mm
        n_x = int(round(2 * ex / HEIGHT_STEP_MM)) + 1
        n_y = int(round(2 * ey / HEIGHT_STEP_MM)) + 1
        self.height_grid = Grid(-ex, -ey, HEIGHT_STEP_MM, n_x, n_y)
        self._bumps = self._draw_bumps(rng)
        gx, gy = self.height_grid.coords()
        self._bump_scale = 1.0
        bumps = self._bump_field(gx, gy)
        # Overlapping bumps must not exceed the configured height anywhere.
        peak = float(np.abs(bumps).max()) if bumps.size else 0.0
        if peak > cfg.bump_height_mm > 0:
            self._bump_scale = cfg.bump_height_mm / peak
            bumps *= self._bump_scale
        self.height = (self._ellipsoid_z(gx, gy) + bumps).astype(np.float64)
        gy_grad, gx_grad = np.gradient(self.height, HEIGHT_STEP_MM)
        # Height and its slopes in one grid, so a ray step costs one interpolation.
        self._h_and_slopes = np.stack([self.height, gx_grad, gy_grad], axis=-1)
        n = np.stack([-gx_grad, -gy_grad, np.ones_like(gx_grad)], axis=-1)
        self.normal = (n / np.linalg.norm(n, axis=-1, keepdims=True)).astype(np.float32)

        self.incision = self._incision_point()
        self.light_pos = np.asarray(cfg.light.position_mm, float)
        target = np.asarray(cfg.light.target_mm, float)
        d = target - self.light_pos
        self.light_dir = d / np.linalg.norm(d)

        n_tx = int(round(2 * ex / cfg.texture_mm_per_px)) + 1
        n_ty = int(round(2 * ey / cfg.texture_mm_per_px)) + 1
        self.tex_grid = Grid(-ex, -ey, cfg.texture_mm_per_px, n_tx, n_ty)
        self.albedo = self._draw_albedo(rng)

    # --- geometry -------------------------------------------------------------------------

    def _ellipsoid_z(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Lower-sheet z (mm) of the tilted ellipsoid above eye-frame (x, y); clamped outside."""
        m = self.rotation @ np.diag(1.0 / self.semi_axes**2) @ self.rotation.T
        dx = x - self.center[0]
        dy = y - self.center[1]
        a = m[2, 2]
        b = 2.0 * (m[0, 2] * dx + m[1, 2] * dy)
        c = m[0, 0] * dx * dx + 2 * m[0, 1] * dx * dy + m[1, 1] * dy * dy - 1.0
        disc = np.maximum(b * b - 4 * a * c, 0.0)
        return self.center[2] + (-b - np.sqrt(disc)) / (2 * a)

    def _draw_bumps(self, rng: np.random.Generator) -> list[tuple[float, ...]]:
        cfg = self.cfg
        ex, ey = cfg.extent_mm
        w_lo, w_hi = cfg.bump_width_mm
        bumps = []
        for _ in range(cfg.n_bumps):  # round bumps and dips
            h = rng.uniform(0.3, 1.0) * cfg.bump_height_mm * rng.choice([-1.0, 1.0])
            s = rng.uniform(w_lo, w_hi) / 2.0
            bumps.append(
                (rng.uniform(-ex, ex), rng.uniform(-ey, ey), h, s, s, rng.uniform(0, np.pi))
            )
        for _ in range(cfg.n_folds):  # long, narrow folds
            h = rng.uniform(0.3, 0.8) * cfg.bump_height_mm
            s_across = rng.uniform(w_lo, 2 * w_lo) / 2.0
            bumps.append(
                (
                    rng.uniform(-ex, ex) / 2,
                    rng.uniform(-ey, ey) / 2,
                    h,
                    rng.uniform(2.0, 5.0),
                    s_across,
                    rng.uniform(0, np.pi),
                )
            )
        return bumps

    def _bump_field(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        out = np.zeros(np.broadcast(x, y).shape)
        for bx, by, h, s_along, s_across, ang in self._bumps:
            c, s = math.cos(ang), math.sin(ang)
            u = (x - bx) * c + (y - by) * s
            v = -(x - bx) * s + (y - by) * c
            out += h * np.exp(-0.5 * ((u / s_along) ** 2 + (v / s_across) ** 2))
        return out * self._bump_scale

    def surface_z(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """z (mm, eye frame) of the retina above eye-frame (x, y) mm; shapes broadcast."""
        return bilinear(self.height_grid, self.height, x, y)

    def surface_z_exact(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Analytic z of the retina (ellipsoid + bumps), not interpolated; for tests."""
        return self._ellipsoid_z(np.asarray(x), np.asarray(y)) + self._bump_field(x, y)

    def surface_normal(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Unit normals (..., 3) of the retina at eye-frame (x, y), pointing into the eye."""
        n = bilinear(self.height_grid, self.normal, x, y)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)

    def clearance(self, points: np.ndarray) -> np.ndarray:
        """Signed clearance (mm) of eye-frame points (N, 3) above the retina, along its normal.

        Positive above the surface (in the vitreous), negative below. Uses the vertical gap
        times the normal's z component, the first-order normal distance on a smooth surface.
        """
        p = np.atleast_2d(points)
        gap = p[:, 2] - self.surface_z(p[:, 0], p[:, 1])
        nz = self.surface_normal(p[:, 0], p[:, 1])[..., 2]
        return gap * nz

    def intersect(
        self, origin: np.ndarray, direction: np.ndarray, iters: int = 5
    ) -> tuple[np.ndarray, np.ndarray]:
        """Where rays hit the retina, by Newton steps on the height field.

        Args:
            origin: (N, 3) mm, eye frame.
            direction: (N, 3) ray directions (need not be unit), eye frame; must point down.
        Returns:
            points (N, 3) mm eye frame, valid (N,) bool (False: ray does not point down, or
            the hit lies outside the height grid).
        """
        o = np.atleast_2d(np.asarray(origin, float))
        d = np.atleast_2d(np.asarray(direction, float))
        dz = d[:, 2]
        down = dz < -1e-9
        safe_dz = np.where(down, dz, -1.0)
        # Start on the plane of the surface below the origin, then Newton on f(t) = z(t) - H.
        t = (self.surface_z(o[:, 0], o[:, 1]) - o[:, 2]) / safe_dz
        for _ in range(iters):
            p = o + t[:, None] * d
            hs = bilinear(self.height_grid, self._h_and_slopes, p[:, 0], p[:, 1])
            df = dz - (hs[:, 1] * d[:, 0] + hs[:, 2] * d[:, 1])
            df = np.where(np.abs(df) < 1e-9, -1e-9, df)
            t = t - (p[:, 2] - hs[:, 0]) / df
        p = o + t[:, None] * d
        g = self.height_grid
        inside = (
            (p[:, 0] >= g.x0)
            & (p[:, 0] <= g.x0 + g.step * (g.nx - 1))
            & (p[:, 1] >= g.y0)
            & (p[:, 1] <= g.y0 + g.step * (g.ny - 1))
        )
        return p, down & inside & (t > 0)

    def _incision_point(self) -> np.ndarray:
        """p_s on a spherical globe: ``incision_behind_limbus_mm`` of arc behind the limbus."""
        cfg = self.cfg
        r = self.globe_radius
        theta = math.asin(min(cfg.limbus_radius_mm / r, 0.99)) + cfg.incision_behind_limbus_mm / r
        phi = math.radians(cfg.incision_azimuth_deg)
        return np.array(
            [
                r * math.sin(theta) * math.cos(phi),
                r * math.sin(theta) * math.sin(phi),
                r + r * math.cos(theta),
            ]
        )

    # --- appearance -----------------------------------------------------------------------

    def _smooth_noise(self, rng: np.random.Generator, scale_mm: float, channels: int) -> np.ndarray:
        """Zero-mean, unit-ish noise with features of ``scale_mm``, on the texture grid."""
        g = self.tex_grid
        ny = max(2, int(g.ny * g.step / scale_mm) + 2)
        nx = max(2, int(g.nx * g.step / scale_mm) + 2)
        coarse = rng.standard_normal((ny, nx, channels)).astype(np.float32)
        fine = cv2.resize(coarse, (g.nx, g.ny), interpolation=cv2.INTER_CUBIC)
        return fine.reshape(g.ny, g.nx, channels)

    def _draw_albedo(self, rng: np.random.Generator) -> np.ndarray:
        g = self.tex_grid
        base = np.array([0.78, 0.36, 0.17]) * rng.uniform(0.85, 1.1, size=3)
        base = base * self.cfg.variation.pigment[0]
        self._base_albedo = base
        albedo = np.empty((g.ny, g.nx, 3), np.float32)
        albedo[:] = base.astype(np.float32)
        # Low-frequency colour variation (a few mm) and choroidal mottling (tenths of mm).
        albedo *= 1.0 + 0.10 * self._smooth_noise(rng, 3.0, 3)
        albedo *= 1.0 + 0.07 * self._smooth_noise(rng, 0.25, 1)
        fine = rng.standard_normal((g.ny, g.nx)).astype(np.float32)
        fine = cv2.GaussianBlur(fine, (0, 0), 2.5)
        albedo *= (1.0 + 0.35 * fine)[..., None]
        self._draw_disc(albedo, rng)
        self._draw_vessels(albedo, rng)
        return np.clip(albedo, 0.0, 1.0)

    def _to_tex_px(self, xy: np.ndarray) -> np.ndarray:
        g = self.tex_grid
        return np.stack([(xy[..., 0] - g.x0) / g.step, (xy[..., 1] - g.y0) / g.step], axis=-1)

    def _draw_disc(self, albedo: np.ndarray, rng: np.random.Generator) -> None:
        cfg = self.cfg
        g = self.tex_grid
        cx, cy = cfg.disc_offset_mm
        self.disc_center = np.array([cx, cy]) + rng.uniform(-0.5, 0.5, size=2)
        gx, gy = g.coords()
        rr = cfg.disc_radius_mm * rng.uniform(0.85, 1.15)
        ell = rng.uniform(0.8, 1.0)
        d = np.sqrt(
            ((gx - self.disc_center[0]) / rr) ** 2 + ((gy - self.disc_center[1]) / (rr * ell)) ** 2
        )
        rim = np.clip(1.2 - d, 0, 1)[..., None] ** 0.7
        disc_col = np.array([0.92, 0.72, 0.55], np.float32)
        albedo[:] = albedo * (1 - rim) + disc_col * rim
        cup = np.clip(1.0 - d / 0.45, 0, 1)[..., None]
        albedo[:] = albedo * (1 - 0.6 * cup) + np.array([0.97, 0.9, 0.8], np.float32) * 0.6 * cup
        self.disc_radius = rr

    def _draw_vessels(self, albedo: np.ndarray, rng: np.random.Generator) -> None:
        """A branching tree from the optic disc: curved random walks with shrinking width."""
        cfg = self.cfg
        w_lo, w_hi = cfg.vessel_width_mm
        step_mm = 0.08
        segments: list[tuple[np.ndarray, float, bool]] = []
        stack = []
        n_trunks = int(rng.integers(5, 8))
        for k in range(n_trunks):
            ang = 2 * np.pi * (k + rng.uniform(-0.3, 0.3)) / n_trunks
            vein = bool(k % 2)
            stack.append((self.disc_center.copy(), ang, w_hi * rng.uniform(0.75, 1.0), 0, vein))
        ex, ey = cfg.extent_mm
        while stack:
            start, ang, width, depth, vein = stack.pop()
            length = rng.uniform(2.0, 6.0) * (0.75**depth) + 1.0
            n = max(3, int(length / step_mm))
            curv = rng.normal(0.0, 0.15)
            pts = [start]
            p = start.copy()
            for i in range(n):
                curv += rng.normal(0.0, 0.05)
                ang += curv * step_mm
                p = p + step_mm * np.array([math.cos(ang), math.sin(ang)])
                pts.append(p)
                if abs(p[0]) > ex or abs(p[1]) > ey:
                    break
                if i > 6 and depth < 6 and width > 1.4 * w_lo and rng.random() < 0.035:
                    side = rng.choice([-1.0, 1.0])
                    stack.append(
                        (
                            p.copy(),
                            ang + side * rng.uniform(0.5, 1.1),
                            width * rng.uniform(0.55, 0.75),
                            depth + 1,
                            vein,
                        )
                    )
                    width *= rng.uniform(0.85, 0.95)
            segments.append((np.array(pts), max(width, w_lo), vein))
        scale = 1.0 / self.tex_grid.step
        # Draw widest last so main trunks lie over their branches, with a central light reflex.
        for pts, width, vein in sorted(segments, key=lambda s: s[1]):
            px = np.round(self._to_tex_px(pts) * 16).astype(np.int32).reshape(-1, 1, 2)
            col = (0.42, 0.07, 0.05) if vein else (0.62, 0.14, 0.08)
            c = self.cfg.variation.vessel_contrast[0]
            if c != 1.0:
                col = tuple(float(np.clip(b + c * (v - b), 0.0, 1.0))
                            for v, b in zip(col, self._base_albedo, strict=True))
            thick = max(1, int(round(width * scale)))
            cv2.polylines(albedo, [px], False, col, thick, cv2.LINE_AA, shift=4)
            if width > 0.18:
                refl = tuple(min(1.0, c * 1.25 + 0.03) for c in col)
                cv2.polylines(albedo, [px], False, refl, max(1, thick // 5), cv2.LINE_AA, shift=4)

    # --- lighting -------------------------------------------------------------------------

    def irradiance(self, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """Direct light from the light pipe at eye-frame points (..., 3) with normals (..., 3).

        Lambertian cosine, a smooth cone around the pipe's axis and inverse-square falloff
        normalised to 1 at the pipe's target; no shadows (the needle's shadow is added later).
        """
        lc = self.cfg.light
        to_light = self.light_pos - points
        r = np.linalg.norm(to_light, axis=-1)
        l_dir = to_light / r[..., None]
        cos_s = np.clip(np.sum(l_dir * normals, axis=-1), 0.0, None)
        cos_e = np.clip(np.sum(-l_dir * self.light_dir, axis=-1), -1.0, 1.0)
        # A smooth beam (light pipes have no hard edge): Gaussian in the emission angle.
        theta = np.arccos(cos_e) / math.radians(lc.cone_half_angle_deg)
        cone = np.exp(-1.5 * theta * theta)
        r0 = np.linalg.norm(np.asarray(lc.target_mm) - self.light_pos)
        return lc.intensity * cos_s * cone * (r0 / r) ** 2
