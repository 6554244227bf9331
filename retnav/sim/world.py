"""The simulated world: eye on a drifting stage, camera, needle robot, sclera, contact.

One :class:`World` holds the ground truth. ``step(u)`` advances one control period (1/15 s by
default) at >= 1 kHz: robot, stage offset, scleral force and contact are evaluated at every
sub-step. ``render()`` draws the current microscope frame. Everything is deterministic given
the configs' seeds.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from retnav.dynamics import TipState
from retnav.errors import SimulationError
from retnav.sim.camera import Camera
from retnav.sim.config import WorldConfig
from retnav.sim.eye import Eye
from retnav.sim.render import Renderer
from retnav.sim.robot import Robot
from retnav.sim.sclera import EyeLoad, Sclera, ToolMount, rcm_offset
from retnav.sim.stage import Stage


@dataclass
class StepInfo:
    """What one control period produced (robot frame, mm, mN, s)."""

    t: float
    encoder_p: np.ndarray
    encoder_R: np.ndarray
    force_xy: np.ndarray  # (2,) mN, tool x/y, noisy reading at the end of the period
    force_max_mN: float  # max true |F| over the sub-steps
    clearance_mm: float  # min true clearance over the sub-steps
    contact: bool  # any sub-step with clearance <= 0
    rcm_offset_mm: float  # |e| at the end of the period
    mount_slip_mm: float = 0.0  # max |slip| of the tool in its mount over the sub-steps


@dataclass
class ContactLog:
    """Running contact statistics since the last reset."""

    contact_steps: int = 0
    min_clearance_mm: float = float("inf")
    max_force_mN: float = 0.0
    max_mount_slip_mm: float = 0.0  # how far the tool gave way in its mount, at most
    history: list[StepInfo] = field(default_factory=list)

    @property
    def hit(self) -> bool:
        """A 'hit' as in the paper's Table I: any step with clearance <= 0."""
        return self.contact_steps > 0

    @property
    def max_penetration_mm(self) -> float:
        return max(0.0, -self.min_clearance_mm)


def rcm_orientation(
    p: np.ndarray, p_s: np.ndarray, roll_ref: np.ndarray | None = None
) -> np.ndarray:
    """R (3, 3) whose axis R[:, 2] points from the incision p_s through the tip p (robot frame).

    The roll about the axis is chosen to keep R[:, 0] close to ``roll_ref`` (default robot x).
    """
    a = np.asarray(p, float) - np.asarray(p_s, float)
    n = np.linalg.norm(a)
    if n < 1e-6:
        raise SimulationError(f"tip {p} coincides with the incision point {p_s}")
    a = a / n
    ref = np.array([1.0, 0.0, 0.0]) if roll_ref is None else np.asarray(roll_ref, float)
    x = ref - (ref @ a) * a
    if np.linalg.norm(x) < 1e-6:
        x = np.array([0.0, 1.0, 0.0]) - a[1] * a
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(a, x), a], axis=1)


class World:
    """The ground truth of one simulated experiment (see the module docstring)."""

    def __init__(self, cfg: WorldConfig) -> None:
        cfg.validate()
        self.eye = Eye(cfg.eye)
        # The eye as drawn for its seed (light pose, appearance, magnification): the camera
        # and every reader of ``world.cfg`` see the same concrete values.
        cfg = dataclasses.replace(cfg, eye=self.eye.cfg)
        self.cfg = cfg
        self.camera = Camera(cfg.camera, cfg.eye.optics)
        self.renderer = Renderer(
            self.eye, self.camera, cfg.robot.needle_radius_mm, cfg.robot.bevel_length_mm,
            reuse_mm=cfg.camera.background_reuse_mm,
        )
        seeds = np.random.SeedSequence([cfg.eye.seed, cfg.drift.seed, 0x30B07])
        r_robot, r_sclera, r_camera = (np.random.default_rng(s) for s in seeds.spawn(3))
        self.robot = Robot(cfg.robot, r_robot)
        self.sclera = Sclera(cfg.sclera, r_sclera)
        r = cfg.robot
        self.mount = None if r.mount_preload_mN is None else ToolMount(
            r.mount_preload_mN, r.mount_stiffness_mN_per_mm, r.mount_travel_mm)
        pole = np.array([0.0, 0.0, float(self.eye.surface_z(np.zeros(1), np.zeros(1))[0])])
        self.eye_load = EyeLoad(cfg.sclera, self.eye.center, pole, self.eye.incision)
        self.camera_rng = r_camera
        self.stage = Stage(cfg.drift)
        self.t = 0.0
        self.log = ContactLog()
        self.reset()

    # --- frames and geometry ----------------------------------------------------------------

    @property
    def offset(self) -> np.ndarray:
        """Where the eye's retina is now (3,) mm, robot frame: the stage's offset plus the
        eye's turn under the port's load at the view (:class:`EyeLoad`)."""
        return self.stage.offset(self.t) + self.eye_load.retina_shift

    @property
    def incision(self) -> np.ndarray:
        """True incision point p_s (3,) mm, robot frame, now."""
        return self.eye.incision + self.stage.offset(self.t) + self.eye_load.port_shift

    @property
    def state(self) -> TipState:
        """True tool-tip state (robot frame): where the robot holds it, plus the tool's slip
        in its mount (zero unless the sclera's load passed the mount's preload)."""
        s = self.robot.state
        if self.mount is None or not self.mount.slipped:
            return s
        return TipState(s.p + self.mount.slip, s.R, s.v, s.w)

    @property
    def minutes(self) -> float:
        """Minutes since the eye's preparation (the cornea clouds with time)."""
        return self.cfg.eye.optics.minutes_since_preparation + self.t / 60.0

    def surface_z(self, xy: np.ndarray) -> np.ndarray:
        """z (mm, robot frame) of the retina under robot-frame (x, y) points (N, 2), now."""
        xy = np.atleast_2d(xy)
        o = self.offset
        return self.eye.surface_z(xy[:, 0] - o[0], xy[:, 1] - o[1]) + o[2]

    def clearance(self, points: np.ndarray) -> np.ndarray:
        """Signed clearance (N,) mm of robot-frame points (N, 3) above the retina, now."""
        return self.eye.clearance(np.atleast_2d(points) - self.offset)

    def project(self, points: np.ndarray) -> np.ndarray:
        """Robot-frame points (..., 3) mm -> pixels (..., 2)."""
        return self.camera.project(points)

    def retina_at_pixels(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The retinal points (N, 3) mm robot frame seen at pixels uv (N, 2), and valid (N,)."""
        uv = np.atleast_2d(np.asarray(uv, float))
        rays = self.camera.pixel_rays(uv)
        o = self.offset
        origin = np.broadcast_to(self.camera.center - o, rays.shape)
        pts, ok = self.eye.intersect(origin, rays)
        return pts + o, ok & self.camera.in_view(uv)

    def goal_points(self, uv: np.ndarray, hover_mm: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Goal hover points (N, 3) mm robot frame: ``hover_mm`` above the retina at pixels uv.

        The hover point lies on the retina's normal, as the paper's stop position 'immediately
        above the goal, without contact'. Returns (points, valid).
        """
        pts, ok = self.retina_at_pixels(uv)
        o = self.offset
        n = self.eye.surface_normal(pts[:, 0] - o[0], pts[:, 1] - o[1])
        return pts + hover_mm * n, ok

    def true_vectors(self, uv: np.ndarray, hover_mm: float = 0.0) -> np.ndarray:
        """Ground-truth labels d = goal - tip (N, 3) mm robot frame for goal pixels uv (N, 2)."""
        goals, ok = self.goal_points(uv, hover_mm)
        d = goals - self.state.p
        d[~ok] = np.nan
        return d

    def shadow_tip(self) -> tuple[np.ndarray, bool]:
        """Where the light pipe casts the tip on the retina: (3,) mm robot frame, valid."""
        (pt,), (ok,) = self.renderer.shadow_points(self.state.p[None], self.offset)
        return pt, bool(ok)

    # --- state ------------------------------------------------------------------------------

    def rcm_state(self, p: np.ndarray, p_s: np.ndarray | None = None) -> TipState:
        """A resting tip state at p (3,) mm whose shaft passes through p_s (default: true)."""
        p = np.asarray(p, float)
        return TipState(
            p, rcm_orientation(p, self.incision if p_s is None else p_s), np.zeros(3), np.zeros(3)
        )

    def default_tip(
        self, clearance_mm: float = 3.0, xy: tuple[float, float] = (0.0, 0.0)
    ) -> np.ndarray:
        """A tip position (3,) mm ``clearance_mm`` above the retina at robot-frame (x, y)."""
        z = float(self.surface_z(np.array([xy]))[0])
        return np.array([xy[0], xy[1], z + clearance_mm])

    def reset(self, state: TipState | None = None, t: float = 0.0) -> None:
        """Place the tool (default: 3 mm above the view centre, on the RCM) and clear logs."""
        self.t = t
        self._t_load: float | None = None
        self.eye_load.reset()
        self.robot.reset(state if state is not None else self.rcm_state(self.default_tip()))
        self.sclera.reset()
        if self.mount is not None:
            self.mount.reset()
        self.log = ContactLog()

    def clear_log(self) -> None:
        """Start a new contact and force log, the world left as it is (the console's next
        trial starts where the last one stopped)."""
        self.log = ContactLog()

    def set_tip(self, p: np.ndarray, dt: float | None = None) -> StepInfo:
        """Kinematic move to tip p (3,) mm along the RCM over ``dt`` s (default one period).

        Used by scripted motions (data collection): the shaft stays through the true
        incision point, velocity is the finite difference, contact and force are evaluated.
        """
        dt = self.robot.period if dt is None else dt
        prev = self.robot.state
        new = self.rcm_state(p)
        self.t += dt
        new = TipState(new.p, new.R, (new.p - prev.p) / dt, np.zeros(3))
        self.robot.reset(new)
        ts = np.array([self.t])
        return self._account(ts, new.p[None], new.axis[None])

    def step(self, u: np.ndarray) -> StepInfo:
        """Advance one control period under held accelerations u (6,) (robot frame)."""
        trace = self.robot.advance(u, self.t)
        self.t = float(trace.t[-1])
        return self._account(trace.t, trace.p, trace.axis)

    def _account(self, ts: np.ndarray, p: np.ndarray, axis: np.ndarray) -> StepInfo:
        stage = self.stage.offsets(ts)
        # The eye's turn is held over the period and updated from the period's mean load.
        load = self.eye_load
        offs = stage + load.retina_shift
        p_s = self.eye.incision + stage + load.port_shift
        if self.mount is None:
            forces = self.sclera.forces(ts, p, axis, p_s)
            slip = 0.0
        else:  # the tool's tip is where the robot holds it plus its slip in the mount
            forces, slips = self.sclera.forces_mounted(ts, p, axis, p_s, self.mount)
            p = p + slips
            slip = float(np.max(np.linalg.norm(slips, axis=1)))
        friction = self.sclera.axial_friction(ts, p, axis, p_s, forces)
        t0 = self._t_load if self._t_load is not None else float(ts[0])
        load.update(float(ts[-1]) - t0, np.mean(friction - forces, axis=0))
        self._t_load = float(ts[-1])
        clear = self.eye.clearance(p - offs)
        enc_p, enc_R = self.robot.encoders()
        info = StepInfo(
            t=self.t,
            encoder_p=enc_p,
            encoder_R=enc_R,
            force_xy=self.sclera.reading(forces[-1], self.robot.state.R),
            force_max_mN=float(np.max(np.linalg.norm(forces, axis=1))),
            clearance_mm=float(np.min(clear)),
            contact=bool(np.any(clear <= 0.0)),
            rcm_offset_mm=float(np.linalg.norm(rcm_offset(p[-1:], axis[-1:], p_s[-1:]))),
            mount_slip_mm=slip,
        )
        log = self.log
        log.contact_steps += int(info.contact)
        log.min_clearance_mm = min(log.min_clearance_mm, info.clearance_mm)
        log.max_force_mN = max(log.max_force_mN, info.force_max_mN)
        log.max_mount_slip_mm = max(log.max_mount_slip_mm, info.mount_slip_mm)
        log.history.append(info)
        return info

    def render(self, noise: bool = True, minutes: float | None = None) -> np.ndarray:
        """The current microscope frame, RGB uint8 (H, W, 3).

        ``minutes`` overrides the minutes since preparation (haze, corneal blur).
        """
        s = self.state  # the tool as it is, slipped in its mount or not
        return self.renderer.render(
            s.p,
            s.axis,
            self.offset,
            self.minutes if minutes is None else minutes,
            self.camera_rng if noise else None,
        )
