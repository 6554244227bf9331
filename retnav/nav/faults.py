"""Fault injection (config group ``faults``, :class:`retnav.nav.config.FaultConfig`).

One fault per trial, injected where it would arise on a real system:

* in the sensors (:class:`FaultySensors`): dropped and frozen frames (the last frame comes
  again, with its old time stamp), blur and brightness spikes, a bubble occluding part of the
  view, encoder noise bursts, a force-sensor dropout (no reading: NaN);
* in the predictor (:class:`FaultyPredictor`): gross outliers of 0.2–2 mm and NaN predictions;
* in the controller (:class:`FaultyController`): a solve that returns NaN commands;
* in the world (:meth:`FaultInjector.apply_to_stage`): a sudden stage jump of 0.5–2 mm.

A corrupt model artifact is a start-up fault: ``load_predictor`` must refuse it before any
motion (tested in the model's tests and by the campaign). The injector records when it first
injected (:attr:`FaultInjector.first_s`), so the campaign can report the time from the fault
to the loop's reaction.
"""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np

from retnav.nav.config import FaultConfig
from retnav.nav.sensors import Sensors

PER_FRAME = ("prediction_outlier", "prediction_nan", "frame_drop", "blur", "brightness")
EPISODES = ("frame_freeze", "occlusion", "encoder_burst", "force_dropout", "solver_nan")
#: Encoder noise during a burst, as a multiple of the nominal noise.
ENCODER_BURST_GAIN = 50.0


class FaultInjector:
    """Decides, period by period, whether the trial's fault is active.

    Args:
        cfg: the fault; trial: the trial index (with ``cfg.seed``, the draws' seed).
    """

    def __init__(self, cfg: FaultConfig, trial: int) -> None:
        self.cfg = cfg
        self.rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, trial, 0xFA17]))
        self.onset = float(self.rng.uniform(*cfg.onset_s))
        self.first_s: float | None = None  # time of the first injection
        self.n_injected = 0

    def active(self, kind: str, t: float) -> bool:
        """Whether fault ``kind`` hits at time t (s); records the first hit."""
        c = self.cfg
        if c.kind != kind or t < self.onset:
            return False
        if kind in PER_FRAME:
            hit = bool(self.rng.random() < c.fraction)
        elif kind in EPISODES:
            hit = t < self.onset + c.duration_s
        else:
            hit = False
        if hit:
            self.n_injected += 1
            if self.first_s is None:
                self.first_s = float(t)
        return hit

    def apply_to_stage(self, stage: Any) -> None:
        """``stage_jump``: add a jump of ``jump_mm`` in a random direction at the onset (the
        truth side: the experimenter moves the stage)."""
        if self.cfg.kind != "stage_jump":
            return
        a = self.rng.uniform(0.0, 2.0 * math.pi)
        size = self.rng.uniform(*self.cfg.jump_mm)
        target = stage.offset(self.onset) + size * np.array([math.cos(a), math.sin(a), 0.0])
        stage.add_move(self.onset, 0.03, target)
        self.first_s = self.onset


class FaultySensors(Sensors):
    """:class:`Sensors` with the injector's camera, encoder and force faults."""

    def __init__(self, *args: Any, injector: FaultInjector, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.injector = injector
        self._last_frame: np.ndarray | None = None
        self._last_frame_t = 0.0
        rng = injector.rng
        self._bubble = (rng.uniform(0.35, 0.65), rng.uniform(0.35, 0.65), rng.uniform(50, 90))

    def frame(self) -> np.ndarray:
        inj, t = self.injector, self.time_s
        stale = self._last_frame is not None and (
            inj.active("frame_drop", t) or inj.active("frame_freeze", t))
        if stale:
            self.frame_time_s = self._last_frame_t  # the old frame, with its old time stamp
            return self._last_frame
        img = super().frame()
        if inj.active("blur", t):
            img = cv2.GaussianBlur(img, (0, 0), 5.0)
        if inj.active("brightness", t):
            img = np.clip(img.astype(np.float32) * 1.9 + 30.0, 0, 255).astype(np.uint8)
        if inj.active("occlusion", t):
            img = img.copy()
            h, w = img.shape[:2]
            u, v, r = self._bubble
            cv2.circle(img, (int(u * w), int(v * h)), int(r), (235, 235, 225), -1)
        self._last_frame, self._last_frame_t = img, self.frame_time_s
        return img

    def _measured(self, p: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.injector.active("encoder_burst", self.time_s):
            from retnav.dynamics import so3_exp

            c, rng = self.robot_cfg, self.injector.rng
            p = p + rng.normal(0.0, ENCODER_BURST_GAIN * c.encoder_noise_mm, 3)
            R = so3_exp(rng.normal(0.0, ENCODER_BURST_GAIN * c.encoder_noise_rad, 3)) @ R
        return p, R

    def force_xy(self) -> np.ndarray:
        if self.injector.active("force_dropout", self.time_s):
            return np.full(2, np.nan)
        return super().force_xy()


class FaultyPredictor:
    """A predictor whose answers the injector corrupts (outliers, NaN)."""

    def __init__(self, inner: Any, injector: FaultInjector, clock: Any) -> None:
        self.inner, self.injector, self.clock = inner, injector, clock
        self.meta = getattr(inner, "meta", {})

    def predict(self, frame: np.ndarray, goal_px: np.ndarray) -> tuple[np.ndarray, Any]:
        d, extra = self.inner.predict(frame, goal_px)
        inj, t = self.injector, self.clock()
        d = np.array(d, float, copy=True)
        if inj.active("prediction_nan", t):
            d[:] = np.nan
        elif inj.active("prediction_outlier", t):
            v = inj.rng.normal(size=d.shape)
            v /= np.linalg.norm(v, axis=-1, keepdims=True)
            d = d + v * inj.rng.uniform(*inj.cfg.outlier_mm, size=d.shape[:-1] + (1,))
        return d, extra

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


class FaultyController:
    """A controller whose solve the injector breaks (NaN commands)."""

    def __init__(self, inner: Any, injector: FaultInjector, clock: Any) -> None:
        self.inner, self.injector, self.clock = inner, injector, clock

    def step(self, *args: Any, **kwargs: Any) -> Any:
        cmd = self.inner.step(*args, **kwargs)
        if not cmd.done and self.injector.active("solver_nan", self.clock()):
            cmd.u = np.full(6, np.nan)
        return cmd

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)
