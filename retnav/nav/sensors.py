"""The sensor boundary: what the navigation loop may read and command.

A real robot sees its world through a microscope camera, its joint encoders and a force
sensor, and acts on it through a motion command. :class:`Sensors` is that interface over the
simulated :class:`~retnav.sim.world.World`; the control loop (:mod:`retnav.nav.loop`) holds
only a ``Sensors`` and never the world. Besides the readings it exposes what a real system
knows by calibration: the camera model (intrinsics and the camera-to-robot transform) and the
robot's control period. The world's truth (the true tip state, the retina, the stage offset,
the shadow, contacts and true forces) reaches only the scorer, through ``on_step``, and the
oracle predictor, which is by definition a reader of the truth.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from retnav.dynamics import TipState, so3_log
from retnav.sim.robot import limit_control

if TYPE_CHECKING:
    from retnav.sim.camera import Camera
    from retnav.sim.world import StepInfo, World


class VelocityEstimator:
    """Tip velocities from successive encoder readings and the held command.

    Under an acceleration ``a`` held over the period ``T``, the encoder difference gives the
    *mean* velocity over the period, ``(p_k - p_{k-1}) / T = v_{k-1} + a T / 2``, so the
    velocity at the period's end is that plus ``a T / 2`` (likewise for the rotation vector of
    ``R_k R_{k-1}^T``). The model's own prediction ``v_{k-1} + a T`` is blended in with
    weight ``blend``, which filters the encoder noise (differenced, it is amplified by 1/T);
    both are exact on noiseless, unsaturated motion (the rotation to second order in the
    period, as its sub-steps do not commute; tested), and the differences pull the
    estimate back when the robot saturates a command.

    The command is first limited as the robot limits it (:meth:`Robot.limit_control`, with
    the known kinematic limits), so that the prediction stays right when a command saturates.

    Args:
        period_s: the control period T (s).
        blend: weight in [0, 1) of the model prediction.
        limits: the robot's limits (``RobotConfig``: a_max, alpha_max, v_max, w_max), or None
            for none.
    """

    def __init__(self, period_s: float, blend: float = 0.9, limits: Any = None) -> None:
        self.period = float(period_s)
        self.blend = float(blend)
        self.limits = limits
        self.p: np.ndarray | None = None
        self.R: np.ndarray | None = None
        self.v = np.zeros(3)
        self.w = np.zeros(3)

    def reset(self, p: np.ndarray, R: np.ndarray) -> None:
        """Start at rest at encoder pose p (3,) mm, R (3, 3), robot frame."""
        self.p, self.R = np.asarray(p, float).copy(), np.asarray(R, float).copy()
        self.v, self.w = np.zeros(3), np.zeros(3)

    def update(self, p: np.ndarray, R: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The new encoder pose after a period under held accelerations u (6,) (mm/s², rad/s²)
        -> (v (3,) mm/s, w (3,) rad/s), robot frame, at the period's end."""
        p, R, u = np.asarray(p, float), np.asarray(R, float), np.asarray(u, float)
        if self.p is None or self.R is None:
            self.reset(p, R)
            return self.v, self.w
        T = self.period
        u = self._applied(u)
        v_fd = (p - self.p) / T + 0.5 * T * u[:3]
        w_fd = so3_log(R @ self.R.T) / T + 0.5 * T * u[3:]
        b = self.blend
        self.v = b * (self.v + T * u[:3]) + (1.0 - b) * v_fd
        self.w = b * (self.w + T * u[3:]) + (1.0 - b) * w_fd
        self.p, self.R = p.copy(), R.copy()
        return self.v, self.w

    def _applied(self, u: np.ndarray) -> np.ndarray:
        """u (6,) as the robot applies it from the estimated velocities (the robot's own
        rule, :func:`retnav.sim.robot.limit_control`, with its known limits)."""
        if self.limits is None:
            return u
        return limit_control(u, self.v, self.w, self.limits, self.period)


class Sensors:
    """The navigation loop's only handle on the world.

    Args:
        world: the simulated world (kept private).
        noise: render camera noise.
        on_step: the scorer's callback, given each period's :class:`StepInfo` (the truth).
        rcm_error_mm: size (mm) of the error of the RCM registration, drawn once per
            :meth:`register_rcm` in a uniformly random direction in the horizontal plane.
        rng: for the registration error.
        velocity_blend: see :class:`VelocityEstimator`.
        light_error_mm: size (mm) of the error of the light pipe's calibrated tip, in a
            random direction drawn once per :class:`Sensors` (one trial) from ``light_rng``
            (its own stream, so that it does not change the other draws).
        tip_px_error_px: size (px) of the error of the tip's projection (the robot-to-camera
            calibration), in a random image direction drawn once per :class:`Sensors` from
            ``tip_rng`` (its own stream).
    """

    def __init__(self, world: World, noise: bool = True,
                 on_step: Callable[[StepInfo], None] | None = None,
                 rcm_error_mm: float = 0.0, rng: np.random.Generator | None = None,
                 velocity_blend: float = 0.9, light_error_mm: float = 0.0,
                 light_rng: np.random.Generator | None = None, tip_px_error_px: float = 0.0,
                 tip_rng: np.random.Generator | None = None) -> None:
        self._world = world
        self._noise = bool(noise)
        self._on_step = on_step
        self._rcm_error = float(rcm_error_mm)
        v = (light_rng or np.random.default_rng(1)).normal(size=3)
        self._light_err = float(light_error_mm) * v / np.linalg.norm(v)
        a = (tip_rng or np.random.default_rng(2)).uniform(0.0, 2.0 * np.pi)
        self._tip_px_err = float(tip_px_error_px) * np.array([np.cos(a), np.sin(a)])
        self._rng = rng or np.random.default_rng(0)
        self._vel = VelocityEstimator(world.robot.period, velocity_blend, world.robot.cfg)
        self._reading: tuple[np.ndarray, np.ndarray] | None = None
        self._force_xy = np.zeros(2)
        self.frame_time_s = 0.0

    # --- what a real system knows by calibration ------------------------------------------
    @property
    def camera(self) -> Camera:
        """The calibrated camera model (projection robot frame -> pixels and back)."""
        return self._world.camera

    @property
    def period_s(self) -> float:
        """The control period (s), ``1 / robot.control_rate_hz``."""
        return float(self._world.robot.period)

    @property
    def force_limit_mN(self) -> float:
        """The scleral force limit (mN), ``sclera.safe_limit_mN``."""
        return float(self._world.cfg.sclera.safe_limit_mN)

    @property
    def sclera_stiffness_mN_per_mm(self) -> float:
        """The sclera's nominal stiffness (mN/mm), as a literature value is known."""
        return float(self._world.cfg.sclera.stiffness_mN_per_mm)

    def light_px(self) -> np.ndarray:
        """The light pipe's tip (2,) px in the frame, as calibrated at the trial's start: its
        pose in the eye (the eye as placed now) plus the calibration error, projected by the
        calibrated camera. The pipe moves with the eye; this is not updated for drift."""
        w = self._world
        return w.camera.project(self.light_mm()[None])[0]

    def light_mm(self) -> np.ndarray:
        """The light pipe's tip (3,) mm, robot frame, as calibrated at the trial's start (see
        :meth:`light_px`, which projects this point)."""
        w = self._world
        return np.asarray(w.eye.light_pos + w.offset + self._light_err, float).copy()

    def project_px(self, points_mm: np.ndarray) -> np.ndarray:
        """Robot-frame points (N, 3) mm -> pixels (N, 2) in the frame, as the robot-to-camera
        calibration puts them: the calibrated camera's projection plus the calibration's
        error (constant over a trial). The loop's only way from kinematics to pixels."""
        return self.camera.project(np.asarray(points_mm, float).reshape(-1, 3)) + self._tip_px_err

    def tip_px(self) -> np.ndarray:
        """The tip (2,) px in the frame: this period's encoder tip through
        :meth:`project_px`."""
        return self.project_px(self.encoders()[0][None])[0]

    @property
    def time_s(self) -> float:
        """The robot's clock (s)."""
        return float(self._world.t)

    @property
    def robot_cfg(self) -> Any:
        """The robot's kinematic limits (``RobotConfig``)."""
        return self._world.robot.cfg

    # --- readings ---------------------------------------------------------------------------
    def frame(self) -> np.ndarray:
        """The current microscope frame (H, W, 3) RGB uint8 (its time: :attr:`frame_time_s`)."""
        self.frame_time_s = self.time_s
        return self._world.render(noise=self._noise)

    def encoders(self) -> tuple[np.ndarray, np.ndarray]:
        """This period's encoder pose: p (3,) mm, R (3, 3), robot frame (read once per
        period; a second call returns the same reading)."""
        if self._reading is None:
            self._reading = self._measured(*self._world.robot.encoders())
        return self._reading

    def _measured(self, p: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A fresh encoder reading as the loop receives it (a fault may corrupt it)."""
        return p, R

    def tip_state(self) -> TipState:
        """This period's tip state from the encoders, with estimated velocities."""
        p, R = self.encoders()
        return TipState(p, R, self._vel.v.copy(), self._vel.w.copy())

    def force_xy(self) -> np.ndarray:
        """The FBG-like scleral force reading (2,) mN, tool frame, after the last period."""
        return self._force_xy.copy()

    def register_rcm(self) -> np.ndarray:
        """The RCM point (3,) mm, robot frame, as registered by placing the tool tip at the
        incision and reading the encoders: the incision plus encoder noise plus a
        registration error of ``rcm_error_mm`` in a random horizontal direction."""
        a = self._rng.uniform(0.0, 2.0 * np.pi)
        err = self._rcm_error * np.array([np.cos(a), np.sin(a), 0.0])
        noise = self._rng.normal(0.0, self._world.robot.cfg.encoder_noise_mm, 3)
        return self._world.incision + err + noise

    def set_on_step(self, on_step: Callable[[StepInfo], None] | None) -> None:
        """Replace the scorer's callback (None: none), e.g. when a trial is over but the
        robot goes on holding through these sensors (the console)."""
        self._on_step = on_step

    # --- the one command ----------------------------------------------------------------------
    def start(self) -> None:
        """At the trial's start (the robot at rest): take the first encoder reading."""
        self._reading = None
        p, R = self.encoders()
        self._vel.reset(p, R)
        self._force_xy = np.zeros(2)

    def command(self, u: np.ndarray) -> None:
        """Hold accelerations u (6,) (mm/s², rad/s², robot frame) for one control period."""
        info = self._world.step(u)
        self._reading = self._measured(info.encoder_p, info.encoder_R)
        self._vel.update(*self._reading, u)
        self._force_xy = np.asarray(info.force_xy, float).copy()
        if self._on_step is not None:
            self._on_step(info)
