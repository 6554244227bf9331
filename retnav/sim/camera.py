"""The fixed top-down microscope camera.

The camera centre is at (0, 0, ``height_mm``) in the robot frame and looks along robot -z.
Camera frame (OpenCV): x right = robot +x, y down = robot -y, z forward = robot -z. Pixels:
u to the right, v down, (0, 0) the centre of the top-left pixel.

Radial distortion (the intact eye's wide-angle lens) is parametrised relative to the image
corner: with rho = r / r_corner in normalised coordinates, the distorted radius is
r * (1 + k1 rho^2 + k2 rho^4). :meth:`Camera.opencv_model` gives the equivalent OpenCV (K,
dist) so users can call ``cv2.projectPoints`` with the same model.
"""

from __future__ import annotations

import numpy as np

from retnav.sim.config import CameraConfig, OpticsConfig


class Camera:
    """Pinhole + radial distortion; magnification ``optics.mm_per_px`` at robot z = 0."""

    def __init__(self, cfg: CameraConfig, optics: OpticsConfig) -> None:
        self.cfg = cfg
        self.width, self.height = cfg.width, cfg.height
        self.center = np.array([0.0, 0.0, cfg.height_mm])
        self.f = cfg.height_mm / optics.mm_per_px
        self.cx = (cfg.width - 1) / 2.0
        self.cy = (cfg.height - 1) / 2.0
        self.r_corner = np.hypot(self.cx, self.cy) / self.f
        self.k1, self.k2 = optics.k1, optics.k2
        self._rays: np.ndarray | None = None

    @property
    def K(self) -> np.ndarray:  # noqa: N802 - the conventional name
        """(3, 3) intrinsic matrix in pixels."""
        return np.array([[self.f, 0, self.cx], [0, self.f, self.cy], [0, 0, 1.0]])

    def opencv_model(self) -> tuple[np.ndarray, np.ndarray]:
        """(K (3, 3), dist (5,)) for OpenCV, equivalent to this camera's distortion."""
        rc2 = self.r_corner**2
        return self.K, np.array([self.k1 / rc2, self.k2 / rc2**2, 0.0, 0.0, 0.0])

    def to_camera(self, points: np.ndarray) -> np.ndarray:
        """Robot-frame points (..., 3) mm -> camera-frame points (..., 3) mm."""
        p = np.asarray(points, float)
        return np.stack(
            [p[..., 0] - self.center[0], -(p[..., 1] - self.center[1]), self.center[2] - p[..., 2]],
            axis=-1,
        )

    def _distort(self, xn: np.ndarray, yn: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        rho2 = (xn * xn + yn * yn) / self.r_corner**2
        s = 1.0 + self.k1 * rho2 + self.k2 * rho2 * rho2
        return xn * s, yn * s

    def project(self, points: np.ndarray) -> np.ndarray:
        """Robot-frame points (..., 3) mm -> pixels (..., 2) [u, v] (with distortion)."""
        c = self.to_camera(points)
        xn, yn = self._distort(c[..., 0] / c[..., 2], c[..., 1] / c[..., 2])
        return np.stack([self.f * xn + self.cx, self.f * yn + self.cy], axis=-1)

    def undistort_normalised(self, uv: np.ndarray) -> np.ndarray:
        """Pixels (..., 2) -> undistorted normalised coordinates (..., 2), by fixed point."""
        uv = np.asarray(uv, float)
        xd = (uv[..., 0] - self.cx) / self.f
        yd = (uv[..., 1] - self.cy) / self.f
        xn, yn = xd.copy(), yd.copy()
        if self.k1 or self.k2:
            for _ in range(20):
                rho2 = (xn * xn + yn * yn) / self.r_corner**2
                s = 1.0 + self.k1 * rho2 + self.k2 * rho2 * rho2
                xn, yn = xd / s, yd / s
        return np.stack([xn, yn], axis=-1)

    def pixel_rays(self, uv: np.ndarray) -> np.ndarray:
        """Pixels (..., 2) -> unit ray directions (..., 3) in the robot frame (pointing down)."""
        n = self.undistort_normalised(uv)
        d = np.stack([n[..., 0], -n[..., 1], -np.ones(n.shape[:-1])], axis=-1)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def ray_grid(self) -> np.ndarray:
        """Unit ray directions (H, W, 3), robot frame, for every pixel centre (cached)."""
        if self._rays is None:
            u, v = np.meshgrid(
                np.arange(self.width, dtype=float), np.arange(self.height, dtype=float)
            )
            self._rays = self.pixel_rays(np.stack([u, v], axis=-1))
        return self._rays

    def ray_grid32(self) -> np.ndarray:
        """:meth:`ray_grid` as float32 (cached), for per-pixel shading."""
        if getattr(self, "_rays32", None) is None:
            self._rays32 = self.ray_grid().astype(np.float32)
        return self._rays32

    def mm_per_px_at(self, z: np.ndarray | float) -> np.ndarray | float:
        """Size (mm) of one pixel at robot height ``z`` (mm), at the image centre."""
        return (self.center[2] - np.asarray(z, float)) / self.f

    def in_view(self, uv: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """(...,) bool: pixel positions inside the image, ``margin`` px from the border."""
        uv = np.asarray(uv, float)
        return (
            (uv[..., 0] >= margin)
            & (uv[..., 0] <= self.width - 1 - margin)
            & (uv[..., 1] >= margin)
            & (uv[..., 1] <= self.height - 1 - margin)
        )
