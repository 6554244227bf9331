"""The closed control loop of one trial, on the robot's side of the sensor boundary.

Everything here reads the world only through :class:`retnav.nav.sensors.Sensors`: camera
frames, encoders (and the velocities estimated from them), the force reading and the
calibrated camera model. The truth that scores the trial is gathered by the runner through
the sensors' ``on_step`` callback; ``tests/nav/test_sensor_boundary.py`` fails if this module
reaches for the world.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from retnav.control.baselines import LOOK_TOLERANCE_MM
from retnav.control.mpc import MPCCommand, zero_velocity_command
from retnav.errors import GeometryError, RetnavError
from retnav.nav.sensors import Sensors

#: The light pipe's horizontal distance over its height, at most, over the documented
#: per-eye range (docs/perception.md: 4.5/9 to 7/6), with a margin: how far (per mm of
#: height) from the tip the tip's shadow can fall, whatever the light's azimuth.
SHADOW_REACH_PER_MM = 1.5
#: ... up to this radius (px): higher up, the shadow is far from the tip and the tracker's
#: change mask finds it; a larger disk would hide the region the tracker needs.
SHADOW_DISK_MAX_PX = 40.0
#: The retina constraint follows the tracked eye in steps of this (mm).
CHANCE_SHIFT_STEP_MM = 0.005
#: Re-fits refused (a failed fit, or one under which the tip would already be unsafe: the
#: batch of a corrupted frame) before the trial keeps its first fit for good.
REFIT_TRIES = 5
#: A re-fit is refused when the variance of its centre (the bootstrap's, trace of Sigma's
#: centre block) exceeds the first fit's by more than this: nearer the goal the network is
#: more precise, not less, and a frame of gross outliers scatters the fit by 10-100x.
REFIT_MAX_VARIANCE_RATIO = 10.0


@dataclass
class LoopState:
    """What one trial's control loop works with, and the series it collects."""

    predictor: Any
    ctrl: Any
    tracker: Any
    p_s0: np.ndarray          # the registered RCM point (3,) mm, robot frame
    record: Callable[..., None] | None = None  # the runner's recorder hook, or None
    record_every: int = 1
    supervisor: Any = None                     # retnav.nav.safety.Supervisor, or None
    chance: Any = None                         # the retina constraint fitted at the click
    chance_shift: np.ndarray = field(default_factory=lambda: np.zeros(2))  # mm, applied
    solve_ms: list[float] = field(default_factory=list)   # ms per solve
    walls: list[float] = field(default_factory=list)      # ms per period, all of it
    # ms per period of the robot's own work: the walls less the simulated world's rendering
    # and stepping and the recorder, which a real camera and robot do not cost the loop
    loop_ms: list[float] = field(default_factory=list)
    belief_goal: np.ndarray | None = None                  # last goal estimate, robot frame
    reactions: list[float] = field(default_factory=list)   # s: a hold, retraction, rejection
    rcm_force_gain: float = 0.0                # sensors.rcm_force_gain (0: off)
    stiffness_mN_per_mm: float = 100.0         # the sclera's nominal stiffness
    rcm_correction: np.ndarray = field(default_factory=lambda: np.zeros(3))  # mm, from force
    frame: np.ndarray | None = None            # the last period's image (H, W, 3) uint8
    goal_px: np.ndarray | None = None          # the last period's goal pixel (2,)
    # the last period's RCM estimate (3,) mm, robot frame: registered, moved with the tracked
    # eye and refined from the force reading (None without an RCM)
    p_s: np.ndarray | None = None
    # the geometry step again, nearer the goal: (frame, tip p (3,) mm, goal px (2,),
    # tracked displacement (2,) mm) -> the constraint in the current eye pose; None: off
    refit: Callable[..., Any] | None = None
    # the looks still to come (mm, farthest first): geometry.refit_distance_mm, refit_then_mm
    refit_at: list[float] = field(default_factory=list)
    refit_s: float | None = None               # wall s of the accepted re-fits, summed
    refits: int = 0                            # re-fits accepted
    refit_tries: int = 0                       # re-fits made at the current look
    goal_filter: GoalFilter | None = None      # belief.process_noise_mm; None: frame by frame
    loose_stop_xy_from: str = "belief"         # protocol.loose_stop_xy_from


@dataclass
class GoalFilter:
    """A Kalman filter over the frames' goal estimates, per axis, with the goal as a random
    walk: the network's frame errors are partly independent (its frame-to-frame spread near
    the goal is about 0.09 mm in Z), which a single frame's belief, and the stop rule that
    fires on the first frame under the stop distance, pass on whole.

    Attributes:
        variance: predicted distance (mm) -> the prediction's per-axis error variance (3,)
            mm^2 (the artifact's validation table): far frames, noisier, weigh less.
        q_mm: the goal's random walk per control period (mm), the filter's forgetting.
        g: the filtered goal (3,) mm, robot frame, in the eye pose of the click; None before
            the first frame. P: its per-axis variance (3,) mm^2.
    """

    variance: Callable[[float], np.ndarray]
    q_mm: float
    g: np.ndarray | None = None
    P: np.ndarray | None = None

    def update(self, goal: np.ndarray, distance_mm: float) -> np.ndarray:
        """Fuse one frame's goal (3,) mm (same frame and pose as ``g``), predicted at
        ``distance_mm`` from the tip; returns the filtered goal (3,) mm."""
        r = np.asarray(self.variance(distance_mm), float)
        if self.g is None or self.P is None:
            self.g, self.P = np.asarray(goal, float).copy(), r.copy()
            return self.g.copy()
        P = self.P + self.q_mm ** 2
        K = P / (P + r)
        self.g = self.g + K * (np.asarray(goal, float) - self.g)
        self.P = (1.0 - K) * P
        return self.g.copy()


def eye_offset(disp: np.ndarray) -> np.ndarray:
    """The tracked eye displacement disp (2,) mm as a robot-frame offset (3,) mm: the eye
    drifts in the image plane, so its depth is unchanged."""
    return np.array([disp[0], disp[1], 0.0])


def tracker_mask(camera: Any, project_px: Callable[[np.ndarray], np.ndarray], tip_p: np.ndarray,
                 R: np.ndarray, height_mm: float) -> np.ndarray:
    """Mask (H, W) uint8, 0 where the needle and its shadow may be (they move; the eye does
    not), from kinematics alone.

    The shaft is drawn from the encoder pose (tip p (3,) mm, R (3, 3), robot frame; the axis is
    ``R[:, 2]``), put into the image by ``project_px`` ((N, 3) mm -> (N, 2) px: the
    robot-to-camera calibration with its error, :meth:`Sensors.project_px`; never the exact
    projection); ``camera`` gives the frame's size and scale. The shadow's pose depends on
    the light pipe's, which the loop does not know: the tracker finds it in the image, as
    what moves unlike the eye (``tracking.change_threshold``). Here a disk around the tip's
    nadir of radius ``SHADOW_REACH_PER_MM`` x the estimated height (mm), capped at
    ``SHADOW_DISK_MAX_PX``, covers the tip's shadow close to the retina, where it meets the
    tip.
    """
    import cv2

    mask = np.full((camera.height, camera.width), 255, np.uint8)
    axis = np.asarray(R, float)[:, 2]
    pts = np.stack([tip_p - axis * s for s in (0.0, 2.0, 4.0, 8.0)])
    uv = np.round(project_px(pts)).astype(np.int32)
    cv2.polylines(mask, [uv.reshape(-1, 1, 2)], False, 0, thickness=26)
    h = max(float(height_mm), 0.0)
    below = np.array([tip_p[0], tip_p[1], tip_p[2] - h])
    c = project_px(below[None])[0]
    r_px = min(20.0 + SHADOW_REACH_PER_MM * h / float(camera.mm_per_px_at(below[2])),
               SHADOW_DISK_MAX_PX)
    cv2.circle(mask, (int(round(c[0])), int(round(c[1]))), int(math.ceil(r_px)), 0, -1)
    return mask


def plane_px_to_mm(camera: Any, z_mm: float) -> Callable[[np.ndarray], np.ndarray]:
    """Pixels (N, 2) -> robot-frame (x, y) (N, 2) mm on the horizontal plane z = ``z_mm``
    (the estimated goal's height): the calibrated camera's rays, no retina needed."""

    def to_mm(uv: np.ndarray) -> np.ndarray:
        rays = camera.pixel_rays(np.asarray(uv, float))
        s = (z_mm - camera.center[2]) / rays[:, 2]
        return camera.center[None, :2] + s[:, None] * rays[:, :2]

    return to_mm


def stop_xy_px(source: str, sensors: Sensors, d: np.ndarray, g_now: np.ndarray,
               goal_z_mm: float) -> float:
    """The loose stop's XY tip error (px), from ``source`` (``protocol.loose_stop_xy_from``).

    ``belief``: |d_xy| (d (3,) mm, the believed goal less the encoder tip, robot frame) at
    the microscope's scale at the believed goal's height ``goal_z_mm``: what the network
    says, with no hand-eye calibration. ``camera``: the encoder tip projected by the
    hand-eye calibration, with its error (:meth:`Sensors.tip_px`), against the goal pixel
    ``g_now`` (2,) px. Never the tip's exact projection: that is the world's truth.
    """
    if source == "camera":
        return float(np.hypot(*(sensors.tip_px() - np.asarray(g_now, float))))
    return float(np.hypot(d[0], d[1]) / float(sensors.camera.mm_per_px_at(goal_z_mm)))


def last_command(periods: Iterator[Any]) -> Any:
    """Run ``periods`` (:func:`control_periods`) to the end; its last command, or None."""
    tail = deque(periods, maxlen=1)
    return tail[0] if tail else None


def control_periods(sensors: Sensors, loop: LoopState, frame: np.ndarray, g_now: np.ndarray,
                    max_duration_s: float, need_frame: bool) -> Iterator[Any]:
    """The control periods until the controller is done or the time is up, one at a time.

    Args:
        sensors: the only handle on the world.
        loop: the trial's predictor, controller, tracker and registered RCM point.
        frame: the first frame (H, W, 3) uint8; g_now: the goal pixel (2,) at the click.
        max_duration_s: the protocol's time limit (s).
        need_frame: render each period (the network, the tracker or a recorder looks).
    Yields:
        Each period's command, after it went to the robot (the last one, ``done``, does not
        move it); :func:`last_command` runs them all. A caller that stops iterating (the
        console's stop) commands the robot itself meanwhile; iterated again, the loop goes on
        from the state it then finds. ``loop.frame`` and ``loop.goal_px`` are the period's
        image (H, W, 3) uint8 and goal pixel (2,) (tracked under drift).
    """
    cam = sensors.camera
    max_period = int(math.ceil(max_duration_s / sensors.period_s)) + 2
    height = 0.0
    sup = loop.supervisor
    t_pred = sensors.time_s
    for k in range(max_period):
        tw = time.perf_counter()
        sim_s = 0.0  # the world's and the recorder's share of this period
        if k > 0 and need_frame:
            frame = sensors.frame()
            sim_s += time.perf_counter() - tw
        # the image's own time stamp; the oracle rests on no image, which is never stale
        t_frame = sensors.frame_time_s if need_frame else sensors.time_s
        st = sensors.tip_state()
        p_s = loop.p_s0
        disp = np.zeros(2)
        if loop.tracker is not None:
            loop.tracker.update(frame, tracker_mask(cam, sensors.project_px, st.p, st.R, height))
            g_now = loop.tracker.goal_px
            disp = loop.tracker.displacement_mm()
            p_s = loop.p_s0 + eye_offset(disp)
            _move_retina(loop, disp)
            if hasattr(loop.predictor, "follow_eye"):
                loop.predictor.follow_eye(g_now - loop.tracker.goal0, eye_offset(disp))
        p_s = _rcm_from_force(loop, sensors, st, p_s)
        loop.p_s = None if p_s is None else np.asarray(p_s, float)
        if not (0 <= g_now[0] < cam.width and 0 <= g_now[1] < cam.height):
            raise GeometryError(f"the tracked goal {g_now.round(1).tolist()} left the view")
        goal = _predict_goal(loop, frame, g_now, st.p, sensors.time_s, disp)
        if goal is not None:
            t_pred = sensors.time_s
        else:
            loop.reactions.append(sensors.time_s)
        if loop.belief_goal is None:
            raise GeometryError("no plausible prediction of the goal at the start")
        d = loop.belief_goal - st.p
        height = max(-float(d[2]), 0.0)
        xy_px = stop_xy_px(loop.loose_stop_xy_from, sensors, d, g_now, loop.belief_goal[2])
        cmd = _command(loop, sensors, st, frame, g_now, d, xy_px, p_s, disp)
        if cmd.solve_ms:
            loop.solve_ms.append(cmd.solve_ms)
        if sup is not None and not cmd.done:
            cmd = _supervise(sup, sensors, st, cmd, p_s, disp, t_frame, t_pred, loop.tracker)
        if cmd.status in ("holding", "safe_stop") or cmd.reason.startswith("supervisor"):
            loop.reactions.append(sensors.time_s)
        if loop.record is not None and k % loop.record_every == 0:
            tr = time.perf_counter()
            loop.record(frame, k, g_now, loop.belief_goal, cmd)
            sim_s += time.perf_counter() - tr
        loop.frame, loop.goal_px = frame, g_now
        if cmd.done:
            _close_period(loop, tw, sim_s)
            yield cmd
            return
        tc = time.perf_counter()
        sensors.command(cmd.u)
        sim_s += time.perf_counter() - tc
        _close_period(loop, tw, sim_s)
        yield cmd


def _command(loop: LoopState, sensors: Sensors, st: Any, frame: np.ndarray, g_now: np.ndarray,
             d: np.ndarray, xy_px: float, p_s: np.ndarray | None, disp: np.ndarray) -> Any:
    """The controller's command for the period, before the supervisor: a hold while the
    tracker has lost its lock, a braked period for the re-fit, or the controller's step
    (d (3,) mm, the believed goal less the tip; xy_px, the tip's image distance to g_now)."""
    dist = float(np.linalg.norm(d))
    if loop.tracker is not None and not loop.tracker.locked:
        # The goal pixel is where the eye was: what it shows now is not the goal, and a
        # stop rule met there (the tip over the wrong spot) must not end the trial.
        return _lock_lost_hold(sensors, st)
    # a look comes at its distance, or where the plan before it has left the tip at rest
    ended = bool(getattr(loop.ctrl, "wants_look", False))
    if loop.refit is not None and loop.refit_at and loop.refit_tries >= REFIT_TRIES:
        loop.refit_at.pop(0)  # this look is given up; the next one may still come
        loop.refit_tries = 0
        if ended:  # the controller spends the same look, under the fit it has
            return loop.ctrl.step(st, loop.belief_goal, dist, xy_px, p_s)
    if (loop.refit is None or not loop.refit_at
            or (dist > loop.refit_at[0] + LOOK_TOLERANCE_MM and not ended)):
        return loop.ctrl.step(st, loop.belief_goal, dist, xy_px, p_s)
    accepted = loop.refits
    note = _refit(loop, frame, g_now, st.p, disp, dist)
    if ended and loop.refits == accepted:
        # refused where the plan ended: hold, so that the controller keeps its look and the
        # next period tries again (it would otherwise plan again under the old fit)
        return MPCCommand(u=_brake(sensors, st), done=False, status="running", reason=note)
    # the controller's period runs (its clock, its plan under the new constraint), but the
    # robot brakes: the fit took longer than a period, which a real robot must not coast
    # through (as with the supervisor's holds, the command is replaced, not skipped)
    cmd = loop.ctrl.step(st, loop.belief_goal, dist, xy_px, p_s)
    return cmd if cmd.done else replace(cmd, u=_brake(sensors, st), reason=note)


def _brake(sensors: Sensors, st: Any) -> np.ndarray:
    """The command u (6,) that brakes the tip's state ``st`` to rest at the robot's limits."""
    r = sensors.robot_cfg
    return zero_velocity_command(st, sensors.period_s, r.a_max_mm_s2, r.alpha_max_rad_s2)


def _lock_lost_hold(sensors: Sensors, st: Any) -> Any:
    """The period's command while the goal tracker has lost its lock: brake to rest at the
    robot's limits, not done (the supervisor also holds, and safe-stops if it lasts)."""
    return MPCCommand(u=_brake(sensors, st), done=False, status="holding",
                      reason="holding: the goal tracker lost its lock")


def _refit(loop: LoopState, frame: np.ndarray, g_now: np.ndarray, tip_p: np.ndarray,
           disp: np.ndarray, dist: float) -> str:
    """Run the geometry step again from the tip at tip_p (3,) mm (the frame (H, W, 3), the
    goal pixel g_now (2,), the tracked displacement disp (2,) mm, the believed distance to
    the goal dist mm: the looks it has passed are done with this one) and hand the new
    constraint to the controller and the supervisor, unless it is refused: the fit failed,
    the tip, where it safely is now, would violate it, or it is far less certain than the
    first (:data:`REFIT_MAX_VARIANCE_RATIO`; the batch came from a corrupted frame); then the
    fit before stays and the next period tries again, :data:`REFIT_TRIES` times a look.
    Returns the period's reason. The fit takes 0.5-1.5 s here (docs/perception.md)."""
    t0 = time.perf_counter()
    loop.refit_tries += 1
    try:
        new = loop.refit(frame, tip_p, g_now, disp)
        ratio = _centre_variance(new) / max(_centre_variance(loop.chance), 1e-12)
        why = ("the tip would already violate it" if float(new.value(tip_p)) > 0.0 else
               f"its centre's variance is {ratio:.0f}x the first fit's" if not
               ratio <= REFIT_MAX_VARIANCE_RATIO else "")
    except RetnavError as exc:
        new, why = None, f"{type(exc).__name__}: {exc}"
    wall = time.perf_counter() - t0
    if new is None or why:
        return f"refit refused ({why}); try {loop.refit_tries} of {REFIT_TRIES}"
    loop.refit_s = wall + (loop.refit_s or 0.0)
    loop.refits += 1
    loop.refit_tries = 0
    if dist > loop.refit_at[0] + LOOK_TOLERANCE_MM:
        loop.refit_at.pop(0)  # the look the plan's end called for (OpenSkyController.wants_look)
    while loop.refit_at and dist <= loop.refit_at[0] + LOOK_TOLERANCE_MM:
        loop.refit_at.pop(0)
    off = eye_offset(disp)
    # kept in the click's eye pose, as the first fit, so that the tracked eye moves it alike
    loop.chance, loop.chance_shift = new.shifted(-off), np.asarray(disp, float).copy()
    if hasattr(loop.ctrl, "set_chance"):
        loop.ctrl.set_chance(new)
    if loop.supervisor is not None:
        loop.supervisor.surface = loop.chance.ellipsoid
    return (f"refit: the retina fitted again ({wall * 1e3:.0f} ms, centre variance "
            f"{ratio:.2f}x the first fit's)")


def _centre_variance(chance: Any) -> float:
    """The trace (mm^2) of a chance constraint's covariance over its centre."""
    return float(np.trace(np.asarray(chance.Sigma)[:3, :3]))


def _close_period(loop: LoopState, t_start: float, sim_s: float) -> None:
    """Log a period's wall time (ms) from ``t_start`` (perf_counter s), and its loop share:
    less ``sim_s``, the seconds spent rendering, stepping the world and recording."""
    wall = time.perf_counter() - t_start
    loop.walls.append(wall * 1e3)
    loop.loop_ms.append((wall - sim_s) * 1e3)


def _rcm_from_force(loop: LoopState, sensors: Sensors, st: Any, p_s: np.ndarray) -> np.ndarray:
    """The RCM point (3,) mm refined by the force reading: the sclera pushes the shaft toward
    the port with about stiffness x offset, so the reading (tool frame, perpendicular to the
    shaft) says where the port is; the estimate moves ``rcm_force_gain`` of the way there per
    period (only the offset across the shaft is observable, and only it matters)."""
    if loop.rcm_force_gain <= 0.0:
        return p_s
    f = sensors.force_xy()
    if not np.all(np.isfinite(f)):
        return p_s + loop.rcm_correction
    a = st.R[:, 2]
    e_meas = st.R[:, :2] @ f / loop.stiffness_mN_per_mm
    d = p_s + loop.rcm_correction - st.p
    e_hat = d - (d @ a) * a
    loop.rcm_correction = loop.rcm_correction + loop.rcm_force_gain * (e_meas - e_hat)
    return p_s + loop.rcm_correction


def _move_retina(loop: LoopState, disp: np.ndarray) -> None:
    """Move the retina constraint with the tracked eye displacement disp (2,) mm (a stale
    constraint, fitted where the eye was at the click, can leave the moved goal infeasible)."""
    if loop.chance is None or not hasattr(loop.ctrl, "set_chance"):
        return
    if float(np.max(np.abs(disp - loop.chance_shift))) < CHANCE_SHIFT_STEP_MM:
        return
    loop.chance_shift = np.asarray(disp, float).copy()
    loop.ctrl.set_chance(loop.chance.shifted(eye_offset(disp)))


def _predict_goal(loop: LoopState, frame: np.ndarray, g_now: np.ndarray,
                  tip_p: np.ndarray, t: float, disp: np.ndarray) -> np.ndarray | None:
    """The goal (3,) mm, robot frame, predicted at pixel g_now (2,) from the tip p (3,) mm at
    time t (s) with the eye tracked disp (2,) mm from the click; None (and the belief kept)
    when the supervisor finds it implausible. The belief is the frame's goal, or with a
    :class:`GoalFilter` the filtered one (fused in the click's eye pose)."""
    d = np.asarray(loop.predictor.predict(frame, g_now[None])[0][0], float)
    goal = tip_p + d
    if loop.supervisor is not None and not loop.supervisor.plausible(goal, t):
        return None
    if not np.all(np.isfinite(goal)):
        return None
    f = loop.goal_filter
    if f is not None:
        off = eye_offset(disp)
        if loop.tracker is None or loop.tracker.locked or f.g is None:
            goal = f.update(goal - off, float(np.linalg.norm(d))) + off
        else:
            # lock lost: the goal pixel shows where the eye was, not the goal, and the
            # filter would remember that reading for ~1 s after the lock is regained
            goal = f.g + off
    loop.belief_goal = goal
    return goal


def _supervise(sup: Any, sensors: Sensors, st: Any, cmd: Any, p_s: np.ndarray,
               disp: np.ndarray, t_frame: float, t_pred: float, tracker: Any) -> Any:
    """The controller's command through the supervisor: passed, or replaced by a hold or a
    retraction; a safe stop after too many held periods in a row."""
    t = sensors.time_s
    locked = tracker is None or tracker.locked
    v = sup.check(t, st, cmd.u, p_s, sensors.force_xy(), disp, t - t_frame, t - t_pred, locked)
    if v.action == "pass":
        return cmd
    reason = f"supervisor {v.action}: " + "; ".join(v.reasons)
    if v.safe_stop:
        return replace(cmd, u=v.u, done=True, status="safe_stop", reason=reason)
    return replace(cmd, u=v.u, reason=reason)
