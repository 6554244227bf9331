"""The ``Predictor`` interface of navigation and its network implementation.

A predictor answers, for one full-resolution frame and N goal pixels, the tip-to-goal vector
d = goal - tip (robot frame, mm) of each goal and a per-axis standard deviation (mm).
:class:`NetworkPredictor` runs an exported network (:mod:`retnav.model.export`);
:class:`retnav.model.oracle.OraclePredictor` returns the simulator's truth plus a modelled
error, for controller studies without a network.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

import numpy as np

from retnav.data.bins import BinSpec
from retnav.data.config import FOVEA_ALIGNS
from retnav.data.transforms import (
    check_light_mm,
    check_light_px,
    fovea_input,
    fovea_pyramid,
    light_angle,
    light_geometry,
    resize_frame,
    scale_goal_px,
    std_to_robot,
    to_view_frame,
)
from retnav.errors import ConfigError, DataError

#: Runs the exported graph: image (1, S, S, 3) uint8, goal_px (N, 2) float32 resized px (and,
#: light-conditioned, light (N, 3) float32, else None) -> d_mm (N, 3), std_mm (N, 3),
#: logits_x (N, n_x), logits_y (N, n_y), logits_z (N, n_z).
Runner = Callable[[np.ndarray, np.ndarray, np.ndarray | None], tuple[np.ndarray, ...]]


@runtime_checkable
class Predictor(Protocol):
    """Depth perception as navigation sees it."""

    def predict(self, image: np.ndarray, goal_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Predict tip-to-goal vectors for N goals on one frame.

        Args:
            image: (H, W, 3) uint8 RGB, the full-resolution microscope frame.
            goal_px: (N, 2) float px (u right, v down) in that frame.

        Returns:
            d_mm: (N, 3) float64 mm, d = goal - tip in the robot frame.
            std_mm: (N, 3) float64 mm, per-axis standard deviation of each prediction.
        """
        ...


def check_predict_args(image: np.ndarray, goal_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Validate the arguments of :meth:`Predictor.predict`; returns (image, goals float64).

    Raises:
        DataError: the image is not a uint8 (H, W, 3) array.
        ConfigError: a goal is not a finite pixel inside the frame
            ([-0.5, W - 0.5) x [-0.5, H - 0.5)).
    """
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim != 3 or (
        image.shape[2] != 3
    ):
        raise DataError(
            f"image has dtype {getattr(image, 'dtype', type(image).__name__)} and shape "
            f"{getattr(image, 'shape', None)}; expected a uint8 (H, W, 3) RGB frame"
        )
    g = np.asarray(goal_px, dtype=np.float64)
    if g.ndim != 2 or g.shape[1] != 2:
        raise ConfigError("goal_px", f"array of shape {g.shape}", "an (N, 2) array of px (u, v)")
    h, w = image.shape[:2]
    ok = np.isfinite(g).all(axis=1) & (g >= -0.5).all(axis=1)
    ok &= (g[:, 0] < w - 0.5) & (g[:, 1] < h - 0.5)
    if not ok.all():
        row = int(np.argwhere(~ok)[0, 0])
        raise ConfigError(
            f"goal_px[{row}]", g[row].tolist(),
            f"finite pixels inside the {w}x{h} frame (u in [-0.5, {w - 0.5}), "
            f"v in [-0.5, {h - 0.5}))",
        )
    return image, g


class NetworkPredictor:
    """A :class:`Predictor` backed by an exported network (see ``load_predictor``).

    The frame is resized once (:func:`retnav.data.transforms.resize_frame`, the training
    cache's transform), the goals are mapped into the resized image
    (:func:`scale_goal_px`), and the N goals go through the graph in chunks of
    ``max_batch`` (one forward for N <= max_batch). With a late-fusion artifact the graph
    computes the image features once per chunk. With a fovea artifact the predictor cuts
    each goal's views from the full frame (:func:`retnav.data.transforms.fovea_views`, the
    cache's own function), so no caller can crop differently from training. A light-aligned
    fovea artifact (sidecar ``fovea.align = "light"``) turns each goal's views so that the
    light falls along +u and turns the prediction back into the robot frame; it needs the
    light pipe's tip in the frame from a calibration (:meth:`set_light_px`). A
    light-conditioned artifact (sidecar ``fovea.light_cond``) also reads where the pipe is
    relative to the tip (:func:`retnav.data.transforms.light_geometry`), from the pipe's
    calibrated position and the encoders' tip (:meth:`set_light_mm`, :meth:`set_tip_source`).

    Args:
        runner: the graph (see :data:`Runner`).
        meta: the artifact's sidecar (dict).
        max_batch: the most goals per forward (bounds memory for early fusion).
    """

    def __init__(self, runner: Runner, meta: dict[str, Any], max_batch: int = 256) -> None:
        if isinstance(max_batch, bool) or not isinstance(max_batch, int) or max_batch < 1:
            raise ConfigError("max_batch", max_batch, "a positive integer")
        self.runner = runner
        self.meta = meta
        self.input_size = int(meta["input_size"])
        self.bins = BinSpec.from_dict(meta["bin_spec"])
        self.fusion = str(meta.get("fusion", "early"))
        self.max_batch = max_batch
        fov = meta.get("fovea") or {}
        self.fovea_factors: tuple[int, ...] = tuple(int(k) for k in fov.get("factors", ()))
        if self.fusion == "fovea" and not self.fovea_factors:
            raise DataError(f"{meta.get('_sidecar_path', 'sidecar')}: a fovea artifact without "
                            "fovea.factors")
        self.frame_hw: tuple[int, ...] = tuple(int(v) for v in fov.get("frame_hw", ()))
        self.align = str(fov.get("align", "none"))
        if self.align not in FOVEA_ALIGNS:
            raise DataError(f"{meta.get('_sidecar_path', 'sidecar')}: fovea.align "
                            f"{self.align!r}; expected 'none' or 'light'")
        self.light_px: np.ndarray | None = None
        self.light_cond = bool(fov.get("light_cond", False))
        self.light_mm: np.ndarray | None = None
        # the calibrated pose, before follow_eye moves it with the tracked eye
        self._light_px0: np.ndarray | None = None
        self._light_mm0: np.ndarray | None = None
        self._tip: Callable[[], np.ndarray] | None = None
        self.tip_factors: tuple[int, ...] = tuple(int(k) for k in fov.get("tip_factors", ()))
        self._tip_px: Callable[[], np.ndarray] | None = None

    @property
    def n_views(self) -> int:
        """Views per goal of a fovea artifact: the goal-centred ones, then the tip's."""
        return len(self.fovea_factors) + len(self.tip_factors)

    @property
    def needs_tip_px(self) -> bool:
        """Whether :meth:`predict` needs the tip's pixel (:meth:`set_tip_px_source`): an
        artifact with tip-centred views (sidecar ``fovea.tip_factors``)."""
        return bool(self.tip_factors)

    def set_tip_px_source(self, tip_px: Callable[[], np.ndarray]) -> None:
        """Where :meth:`predict` reads the tip's pixel (2,) px in the full frame, for the
        tip-centred views: e.g. the encoders' tip projected by the calibrated camera,
        ``Sensors.tip_px``."""
        self._tip_px = tip_px

    def _tip_pixel(self) -> np.ndarray | None:
        if not self.tip_factors:
            return None
        if self._tip_px is None:
            raise DataError("this artifact has tip-centred views (fovea.tip_factors "
                            f"{list(self.tip_factors)}): give the tip's pixel source first "
                            "(NetworkPredictor.set_tip_px_source)")
        px = np.asarray(self._tip_px(), np.float64)
        if px.shape != (2,) or not np.isfinite(px).all():
            raise DataError(f"the tip's pixel source gave {px!r}: expected (2,) finite px "
                            "(u, v) in the full frame")
        return px

    def calibrate(self, light_px: Callable[[], np.ndarray], light_mm: Callable[[], np.ndarray],
                  tip_mm: Callable[[], np.ndarray], tip_px: Callable[[], np.ndarray]) -> None:
        """Take what this artifact reads by calibration, and only that: the light pipe's tip
        (2,) px (:meth:`set_light_px`) and (3,) mm robot frame (:meth:`set_light_mm`), read
        once now; the tip's (3,) mm robot frame (:meth:`set_tip_source`) and (2,) px
        (:meth:`set_tip_px_source`) sources, read at every :meth:`predict`."""
        if self.needs_light:
            self.set_light_px(light_px())
        if self.needs_tip:
            self.set_light_mm(light_mm())
            self.set_tip_source(tip_mm)
        if self.needs_tip_px:
            self.set_tip_px_source(tip_px)

    @property
    def needs_light(self) -> bool:
        """Whether :meth:`predict` needs the light pipe's pose (:meth:`set_light_px`)."""
        return self.align == "light"

    @property
    def needs_tip(self) -> bool:
        """Whether :meth:`predict` also needs the pipe's position and the tip's
        (:meth:`set_light_mm`, :meth:`set_tip_source`)."""
        return self.light_cond

    def set_light_mm(self, light_mm: np.ndarray) -> None:
        """The light pipe's calibrated tip (3,) mm, robot frame (``Sensors.light_mm``)."""
        self.light_mm = check_light_mm(light_mm)
        self._light_mm0 = self.light_mm.copy()

    def set_tip_source(self, tip_mm: Callable[[], np.ndarray]) -> None:
        """Where :meth:`predict` reads the tip (3,) mm, robot frame: e.g. this period's
        encoder reading, ``lambda: sensors.encoders()[0]``."""
        self._tip = tip_mm

    def light_input(self, n: int) -> np.ndarray | None:
        """The light-conditioned graph's ``light`` input (n, 3) float32 for this moment's
        tip, or None for an artifact without it."""
        if not self.light_cond:
            return None
        if self.light_mm is None or self._tip is None:
            raise DataError("this artifact is light-conditioned (fovea.light_cond): give the "
                            "light pipe's calibrated position and the tip's source first "
                            "(NetworkPredictor.set_light_mm, set_tip_source)")
        row = light_geometry(np.asarray(self._tip(), np.float64)[None], self.light_mm)
        return np.repeat(row, n, axis=0)

    def set_light_px(self, light_px: np.ndarray) -> None:
        """The light pipe's tip (2,) px (u right, v down) in the full-resolution frame, as a
        calibration gives it (``Sensors.light_px``); used by light-aligned artifacts."""
        self.light_px = check_light_px(light_px)
        self._light_px0 = self.light_px.copy()

    def follow_eye(self, shift_px: np.ndarray, shift_mm: np.ndarray) -> None:
        """Move the calibrated light pipe with the tracked eye: shift_px (2,) px in the
        frame, shift_mm (3,) mm robot frame, from the calibration's pose. The pipe sits in
        the eye, so it drifts and jumps with it; a pipe left where it was calibrated turns
        the light-aligned fovea by up to shift / the pipe's distance from the goal in the
        image (14 degrees for a 1.5 mm jump, the pipe's tip 265 px away) and shifts the
        shadow's scale."""
        if self._light_px0 is not None:
            self.light_px = self._light_px0 + np.asarray(shift_px, float).reshape(2)
        if self._light_mm0 is not None:
            self.light_mm = self._light_mm0 + np.asarray(shift_mm, float).reshape(3)

    def predict_views(self, views: np.ndarray, goal_px: np.ndarray,
                      angle: np.ndarray | None = None, light: np.ndarray | None = None
                      ) -> tuple[np.ndarray, np.ndarray]:
        """Fovea artifacts: (N, K, S, S, 3) uint8 views (:func:`fovea_views`) and their (N, 2)
        full-frame goal px -> (N, 3) d_mm and (N, 3) std_mm, float64, robot frame. A
        light-aligned artifact needs the views' turn ``angle`` (N,) rad, a light-conditioned
        one ``light`` (N, 3) (:func:`light_geometry`)."""
        s, k = self.input_size, self.n_views
        g = np.ascontiguousarray(goal_px, dtype=np.float32).reshape(-1, 2)
        if views.shape != (len(g), k, s, s, 3) or views.dtype != np.uint8:
            raise DataError(f"fovea views have shape {views.shape}, dtype {views.dtype}; "
                            f"expected ({len(g)}, {k}, {s}, {s}, 3) uint8")
        if self.needs_light and angle is None:
            raise DataError("this artifact's views are light-aligned (fovea.align='light'); "
                            "give each view's turn angle (retnav.data.transforms.light_angle)")
        lt = None
        if self.light_cond:
            if light is None:
                raise DataError("this artifact is light-conditioned (fovea.light_cond): give "
                                "each view's light input (retnav.data.transforms.light_geometry)")
            lt = np.ascontiguousarray(light, dtype=np.float32).reshape(len(g), 3)
        d, sd = self._run_chunks(lambda i, j: (np.ascontiguousarray(views[i:j]), g[i:j],
                                               None if lt is None else lt[i:j]), len(g))
        if self.needs_light:
            a = np.asarray(angle, np.float64).reshape(-1)
            return to_view_frame(d, a, inverse=True), std_to_robot(sd, a)
        return d, sd

    def _run_chunks(self, chunk: Callable[[int, int], tuple[Any, ...]], n: int
                    ) -> tuple[np.ndarray, np.ndarray]:
        d = np.empty((n, 3), dtype=np.float64)
        sd = np.empty((n, 3), dtype=np.float64)
        for i in range(0, n, self.max_batch):
            out = self.runner(*chunk(i, i + self.max_batch))
            d[i:i + self.max_batch] = out[0]
            sd[i:i + self.max_batch] = out[1]
        if not (np.isfinite(d).all() and np.isfinite(sd).all()):
            raise DataError("the network returned a non-finite prediction")
        return d, sd

    def predict_resized(self, small: np.ndarray, goal_small: np.ndarray,
                        angle: np.ndarray | None = None, light: np.ndarray | None = None
                        ) -> tuple[np.ndarray, np.ndarray]:
        """Like :meth:`predict` on the network's input as the training cache stores it: an
        already resized (S, S, 3) uint8 image and (N, 2) resized-px goals, or for a fovea
        artifact the (N, K, S, S, 3) (or one (K, S, S, 3)) views and (N, 2) full-frame goals
        (and, light-aligned, the cache's ``angle`` (N,) rad; light-conditioned, its ``light``
        (N, 3)); returns (N, 3) d_mm and (N, 3) std_mm, float64, robot frame."""
        if self.fusion == "fovea":
            v = small if small.ndim == 5 else small[None]
            return self.predict_views(v, goal_small, angle, light)
        s = self.input_size
        if small.shape != (s, s, 3) or small.dtype != np.uint8:
            raise DataError(f"resized image has shape {small.shape}, dtype {small.dtype}; "
                            f"expected ({s}, {s}, 3) uint8")
        img = np.ascontiguousarray(small[None])
        gs = np.ascontiguousarray(goal_small, dtype=np.float32)
        return self._run_chunks(lambda i, j: (img, gs[i:j], None), gs.shape[0])

    def predict(self, image: np.ndarray, goal_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """See :meth:`Predictor.predict`."""
        image, g = check_predict_args(image, goal_px)
        if g.shape[0] == 0:
            return np.zeros((0, 3)), np.zeros((0, 3))
        if self.fusion == "fovea":
            if self.frame_hw and tuple(image.shape[:2]) != self.frame_hw:
                raise DataError(f"frame is {image.shape[1]}x{image.shape[0]} px; the fovea "
                                f"network was trained on {self.frame_hw[1]}x{self.frame_hw[0]}")
            angle = None
            if self.needs_light:
                if self.light_px is None:
                    raise DataError("this artifact's fovea is light-aligned "
                                    "(fovea.align='light'): give the light pipe's calibrated "
                                    "tip first (NetworkPredictor.set_light_px)")
                angle = light_angle(g, self.light_px)
            pyr = fovea_pyramid(image, self.fovea_factors)
            views = fovea_input(pyr, g, self.input_size, self.fovea_factors, angle,
                                self.tip_factors, self._tip_pixel())
            return self.predict_views(views, g, angle, self.light_input(len(g)))
        small = resize_frame(image, self.input_size)
        gs = scale_goal_px(g, image.shape[:2], self.input_size)
        return self.predict_resized(small, gs)


def group_sigma2(table: dict[str, Any], distance_mm: np.ndarray) -> np.ndarray:
    """Per-axis error variance of each prediction, from an artifact's ``sigma2_table``.

    The paper weights each geometry sample by 1/sigma^2 of its distance group, measured on
    the validation set. The table is ``{"edges_mm": [e0, ..., eG], "sigma2_mm2": (G, 3)}``
    (``"inf"`` allowed as the last edge); group g is ``[e_g, e_{g+1})``.

    Args:
        table: the sidecar's ``sigma2_table``.
        distance_mm: (N,) tip-to-goal distances |d| (mm), e.g. the norms of predictions.

    Returns:
        (N, 3) mm^2. Distances beyond the last edge take the last group, below the first
        the first group.
    """
    try:
        edges = np.asarray([float(e) for e in table["edges_mm"]], dtype=np.float64)
        s2 = np.asarray(table["sigma2_mm2"], dtype=np.float64)
    except (KeyError, TypeError, ValueError) as exc:
        raise DataError(f"sigma2_table {table!r} lacks edges_mm / sigma2_mm2: {exc}") from exc
    if s2.ndim != 2 or s2.shape[1] != 3 or edges.shape != (s2.shape[0] + 1,) or (
        np.diff(edges) <= 0
    ).any() or not np.isfinite(s2).all() or (s2 < 0).any():
        raise DataError(f"sigma2_table: {edges.size} edges and sigma2 of shape {s2.shape}; "
                        "expected G + 1 increasing edges and (G, 3) finite variances >= 0")
    r = np.asarray(distance_mm, dtype=np.float64).reshape(-1)
    if not np.isfinite(r).all():
        raise DataError("group_sigma2: a distance is not finite")
    g = np.clip(np.searchsorted(edges, r, side="right") - 1, 0, s2.shape[0] - 1)
    return s2[g]
