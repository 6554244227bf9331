"""The navigation runner: the paper's workflow closed-loop in the simulated world.

Per trial (one goal): place the tool at the protocol's start, render a frame, predict >= 200
goal pixels around the clicked goal and fit the local retina (``retnav.geometry``), then
navigate with the protocol's controller (``retnav.control``), one control period
(``1 / robot.control_rate_hz``, 1/15 s by default) per camera frame: render, track the goal
under head drift (``retnav.tracking``), predict
the tip-to-goal vector at the tracked goal, re-plan, step the world. The world holds the
truth: the landing error, the final clearance, ``landed``, contacts ("hits") and scleral
forces are measured there, never from what the controller believes.

Entry point ``retnav-navigate`` (see :class:`retnav.nav.config.NavigateApp`).
"""

from __future__ import annotations

import copy
import csv
import json
import logging
import math
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from retnav.atomic import atomic_target, atomic_write_text
from retnav.control.constraints import lift_to_feasible
from retnav.errors import ConfigError, GeometryError, RetnavError
from retnav.nav.config import PAPER_TABLE_I, NavigateApp
from retnav.nav.faults import FaultInjector, FaultyController, FaultyPredictor, FaultySensors
from retnav.nav.loop import (
    GoalFilter,
    LoopState,
    control_periods,
    eye_offset,
    last_command,
    plane_px_to_mm,
)
from retnav.nav.safety import Supervisor
from retnav.nav.sensors import Sensors
from retnav.runinfo import write_run_files
from retnav.sim.stage import Stage
from retnav.sim.world import World

logger = logging.getLogger(__name__)

#: Faults of the camera: the loop must render even with the oracle, to see them.
CAMERA_FAULTS = ("frame_drop", "frame_freeze", "blur", "brightness", "occlusion")

#: ``landed``: within this of the goal in XY (the norm) and of the stop height, mm.
LANDED_TOLERANCE_MM = 0.05

TRIAL_FIELDS = (
    "protocol", "trial", "goal_u_px", "goal_v_px", "status", "reason", "reached", "landed", "hit",
    "x_error_mm", "y_error_mm", "xy_error_mm", "final_clearance_mm", "min_clearance_mm",
    "time_s", "mean_scleral_force_mN", "max_scleral_force_mN", "max_mount_slip_mm",
    "max_drift_mm",
    "geometry_s", "refit_s", "refits", "replans", "n_periods", "mean_solve_ms", "max_solve_ms",
    "median_period_wall_ms", "median_loop_ms",
    "max_penetration_mm", "fit_error_mm", "margin_mm", "above_margin_mm",
    "fault", "fault_first_s", "fault_reaction_s", "error",
)


def _calibrate(predictor: Any, sensors: Sensors) -> None:
    """Hand a network predictor what it reads by calibration (``NetworkPredictor.calibrate``):
    the light pipe's pose, the encoders' tip and the tip's projection into the frame. The
    oracle reads none of them."""
    if hasattr(predictor, "calibrate"):
        predictor.calibrate(sensors.light_px, sensors.light_mm, lambda: sensors.encoders()[0],
                            sensors.tip_px)


@dataclass
class TrialTrace:
    """Time series of one trial (robot frame, mm, mN, s), for plots and recordings."""

    t: list[float] = field(default_factory=list)
    tip_p: list[np.ndarray] = field(default_factory=list)
    force_mN: list[float] = field(default_factory=list)
    clearance_mm: list[float] = field(default_factory=list)
    goal_p: np.ndarray | None = None          # true goal (robot frame) at the end
    start_p: np.ndarray | None = None
    landing_px: np.ndarray | None = None
    goal_px: np.ndarray | None = None


@dataclass
class TrialResult:
    """One row of ``trials.csv`` (see :data:`TRIAL_FIELDS`), from the world's truth.

    ``x/y/xy_error_mm``: |tip - goal| at the stop (mm, robot frame); ``final_clearance_mm``:
    the tip's height above the retina at the stop (mm, negative inside it); ``landed``: see
    :func:`landed`; ``reached``: the controller's own belief (its stop rule).
    """

    protocol: str
    trial: int
    goal_u_px: float
    goal_v_px: float
    status: str = "failed"
    reason: str = ""
    reached: bool = False
    landed: bool = False
    hit: bool = False
    x_error_mm: float = math.nan
    y_error_mm: float = math.nan
    xy_error_mm: float = math.nan
    final_clearance_mm: float = math.nan
    min_clearance_mm: float = math.nan
    time_s: float = math.nan
    mean_scleral_force_mN: float = math.nan
    max_scleral_force_mN: float = math.nan
    max_mount_slip_mm: float = 0.0    # how far the tool gave way in its mount (robot.mount_*)
    max_drift_mm: float = 0.0
    geometry_s: float = 0.0
    refit_s: float = math.nan         # wall s of the re-fits nearer the goal (NaN: none ran)
    refits: int = 0                   # re-fits accepted (geometry.refit_then_mm: several)
    replans: int = 0                  # the open-sky scheme's plans after its first one
    n_periods: int = 0
    mean_solve_ms: float = math.nan
    max_solve_ms: float = math.nan
    median_period_wall_ms: float = math.nan
    median_loop_ms: float = math.nan
    max_penetration_mm: float = 0.0   # deepest below the retina's surface, mm (0: none)
    # the stop's height split (mm; NaN without a retina constraint), see :func:`stop_budget`:
    # final_clearance = fit_error + margin + above_margin
    fit_error_mm: float = math.nan
    margin_mm: float = math.nan
    above_margin_mm: float = math.nan
    fault: str = "none"               # the injected fault (faults.kind)
    fault_first_s: float = math.nan   # when it first hit, s (NaN: it never did)
    fault_reaction_s: float = math.nan  # from then to the loop's first reaction, s
    error: str = ""


@dataclass
class TrialRun:
    """A trial between :meth:`Navigator.begin` and :meth:`Navigator.finish`: its result and
    trace (filled at the finish), the loop's sensors and state, and ``periods``, the
    iterator of its control periods (:func:`retnav.nav.loop.control_periods`)."""

    res: TrialResult
    trace: TrialTrace
    sensors: Any
    loop: LoopState
    ctrl: Any
    periods: Iterator[Any]
    forces: list[float]
    goal_eye: np.ndarray
    injector: Any = None


def goal_grid(n: int, area_px: tuple[float, float], center_px: np.ndarray) -> np.ndarray:
    """``n`` goal pixels (n, 2) on a near-square lattice over an area [w, h] px around the
    centre (the paper's 20 goals in a 60 x 80 px area), row by row."""
    w, h = float(area_px[0]), float(area_px[1])
    cols = min(n, max(1, int(round(math.sqrt(n * w / h))))) if h > 0 else n
    rows = int(math.ceil(n / cols))
    us = np.linspace(-w / 2, w / 2, cols) if cols > 1 else np.zeros(1)
    vs = np.linspace(-h / 2, h / 2, rows) if rows > 1 else np.zeros(1)
    g = np.array([(u, v) for v in vs for u in us])[:n]
    return g + np.asarray(center_px, float)


def protocol_goals(pr: Any, camera: Any) -> np.ndarray:
    """The protocol's goal pixels (n_goals, 2) px: its grid over ``goal_area_px`` around
    ``goal_center_px`` (null: the ``camera``'s image centre), or that centre n times when
    ``same_goal``."""
    center = np.asarray(pr.goal_center_px, float) if pr.goal_center_px is not None else \
        np.array([camera.width / 2.0, camera.height / 2.0])
    if pr.same_goal:
        return np.repeat(center[None], pr.n_goals, 0)
    return goal_grid(pr.n_goals, tuple(pr.goal_area_px), center)


def landed(xy_error_mm: float, final_clearance_mm: float, stop_height_mm: float,
           tol_mm: float = LANDED_TOLERANCE_MM) -> bool:
    """True when a trial ended on its goal, by the world's truth.

    That is: the XY distance to the goal (the Euclidean norm of the X and Y errors, mm) is at
    most ``tol_mm``; the tip is above the retina (final clearance > 0 mm); and it is no
    higher than the protocol's stop distance plus ``tol_mm`` (mm), where the stop distance is
    :attr:`ProtocolConfig.stop_height_mm` (0.3 mm for the "300 um" rows, whose loose stop
    ends a trial up to 0.3 mm above the goal). NaN inputs give False.
    """
    if not (math.isfinite(xy_error_mm) and math.isfinite(final_clearance_mm)):
        return False
    return bool(xy_error_mm <= tol_mm and 0.0 < final_clearance_mm <= stop_height_mm + tol_mm)


def stop_budget(chance: Any, p: np.ndarray, clearance_mm: float) -> tuple[float, float, float]:
    """Split a stop's true height above the retina into what set it, at the tip's XY.

    ``chance``: the loop's last retina constraint (robot frame, the eye pose followed);
    ``p``: (3,) mm, the tip, robot frame; ``clearance_mm``: its true height above the retina.
    Returns (``fit_error``, ``margin``, ``above_margin``), mm, summing to ``clearance_mm``:
    the fitted retina's height above the true one (+: the fit reads the retina high, and the
    tip stops high with it); the constraint's margin, the height of its boundary over the
    fitted retina; and the tip's height over that boundary (what the plan left above it).
    NaN where the tip's XY is outside the fit's footprint or an input is missing.
    """
    nan = (math.nan, math.nan, math.nan)
    if chance is None or not math.isfinite(clearance_mm):
        return nan
    p = np.asarray(p, float).reshape(3)
    try:
        z_fit = float(np.asarray(chance.ellipsoid.surface_z(p[None, :2])).reshape(-1)[0])
    except GeometryError:
        return nan
    _, margin = lift_to_feasible(chance, np.array([p[0], p[1], z_fit]), margin_mm=0.0,
                                 tol_mm=1e-4)
    est = float(p[2]) - z_fit
    return clearance_mm - est, float(margin), est - float(margin)


def trained_eye_kinds(meta: dict[str, Any]) -> list[str]:
    """The eye kinds of an artifact's training cache (sidecar ``training.cache_eye_kinds``);
    empty when the sidecar does not say."""
    return list((meta.get("training") or {}).get("cache_eye_kinds") or [])


def check_eye_kind(meta: dict[str, Any], app: NavigateApp) -> None:
    """Refuse a network trained on other eye kinds than ``app.eye.kind``.

    ``meta``: the artifact's sidecar; its ``training.cache_eye_kinds`` (a list) names the
    eye kinds of the training cache. Absent: a warning, and the run goes on.

    Raises:
        ConfigError: naming ``predictor.path``, the artifact's kinds and the eye's kind,
            unless ``predictor.allow_eye_kind_mismatch`` is true.
    """
    path = app.predictor.path
    kinds = trained_eye_kinds(meta)
    if not kinds:
        logger.warning("predictor.path=%s: the sidecar names no training eye kinds "
                       "(training.cache_eye_kinds); cannot check it against eye.kind=%s",
                       path, app.eye.kind)
        return
    if app.eye.kind in kinds:
        return
    if app.predictor.allow_eye_kind_mismatch:
        logger.warning("predictor.path=%s was trained on eye kinds %s, not eye.kind=%s; "
                       "running it anyway (predictor.allow_eye_kind_mismatch=true)",
                       path, list(kinds), app.eye.kind)
        return
    raise ConfigError("predictor.path", path,
                      f"a network trained on eye.kind={app.eye.kind!r} (this artifact's "
                      f"training cache holds eye kinds {list(kinds)}); or set "
                      "predictor.allow_eye_kind_mismatch=true")


class HoverCorrected:
    """A network predictor whose d reaches the retina, not its training trajectories' end
    points (``predictor.label_hover_mm`` above it): d_z lowered by ``hover_mm`` (robot z),
    the std untouched; every other attribute is the wrapped predictor's."""

    def __init__(self, network: Any, hover_mm: float) -> None:
        self._network, self.hover_mm = network, float(hover_mm)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._network, name)

    def predict(self, image: np.ndarray, goal_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """As the wrapped ``predict``: (N, 3) d mm and (N, 3) std mm, robot frame."""
        d, sd = self._network.predict(image, goal_px)
        d = np.array(d, dtype=np.float64, copy=True)
        d[:, 2] -= self.hover_mm
        return d, sd


class Navigator:
    """Runs trials of one protocol on one world (build once, reuse across goals).

    Args:
        app: the validated :class:`NavigateApp`.
        network: an already loaded network predictor to share across protocols (optional).
    """

    def __init__(self, app: NavigateApp, network: Any = None) -> None:
        self.app = app
        self.world = World(app.world_config())
        self.base_drift = copy.deepcopy(app.drift)
        self.network = network
        self.sigma2 = None
        if app.predictor.kind == "network":
            from retnav.geometry import Sigma2Table
            from retnav.model.export import load_predictor

            if self.network is None:
                self.network = load_predictor(app.predictor.path, backend=app.predictor.backend)
            check_eye_kind(self.network.meta, app)
            table = self.network.meta.get("sigma2_table")
            self.sigma2 = Sigma2Table.from_artifact(table) if table else None
            if app.predictor.label_hover_mm > 0:
                self.network = HoverCorrected(self.network, app.predictor.label_hover_mm)
        self.oracle_error = self._oracle_error()
        self.shared_error = self._shared_error()
        self.last_loop: LoopState | None = None

    # ------------------------------------------------------------------ predictors
    def _oracle_error(self) -> Any:
        from retnav.model.oracle import ErrorModel

        p = self.app.predictor
        if p.error_from:
            from retnav.model.export import read_sidecar

            t = read_sidecar(p.error_from).get("val_error_table")
            if not t or "groups" not in t:
                raise ConfigError("predictor.error_from", p.error_from,
                                  "an artifact whose sidecar has a val_error_table "
                                  "(run retnav-evaluate on it)")
            groups = [g for g in t["groups"] if g["n"]]
            edges = [groups[0]["lo_mm"]] + [g["hi_mm"] for g in groups]
            return ErrorModel.from_table([float(e) for e in edges],
                                         [g["mean_mm"] for g in groups],
                                         [g["std_mm"] for g in groups])
        return ErrorModel.linear(p.error_std_at_0_mm, p.error_std_per_mm)

    def _shared_error(self) -> Any:
        """The network's robust validation error by distance group (``Sigma2Table``, from
        its sidecar's ``val_error_table``) that ``geometry.shared_error_scale`` scales; None
        when the scale is 0, or for an oracle, whose noise (``predictor.error_std_*`` or
        ``predictor.error_from``) is drawn per pixel, so its frames share none."""
        from retnav.geometry import Sigma2Table

        app = self.app
        if app.geometry.shared_error_scale == 0.0:
            return None
        if self.network is None:
            logger.warning("geometry.shared_error_scale=%s does nothing with the oracle: its "
                           "noise is drawn per pixel, and its frames share none",
                           app.geometry.shared_error_scale)
            return None
        table = self.network.meta.get("val_error_table")
        if not table or "groups" not in table:
            raise ConfigError("geometry.shared_error_scale", app.geometry.shared_error_scale,
                              f"0, or an artifact whose sidecar has a val_error_table "
                              f"({app.predictor.path} has none: run retnav-evaluate on it)")
        try:
            return Sigma2Table.robust_from_error_table(table)
        except ConfigError as exc:
            raise ConfigError("geometry.shared_error_scale", app.geometry.shared_error_scale,
                              f"0, or an artifact with a readable val_error_table "
                              f"({app.predictor.path}: {exc})") from exc

    def predictor_for_trial(self, trial: int) -> Any:
        """The trial's predictor: the network, or an oracle reading this world's truth."""
        if self.network is not None:
            return self.network
        from retnav.model.oracle import OraclePredictor

        w = self.world
        return OraclePredictor(lambda uv: w.true_vectors(uv, 0.0), self.oracle_error,
                               seed=self.app.predictor.seed * 1000 + trial, min_std_mm=1e-3)

    # ------------------------------------------------------------------ controllers
    @property
    def period_s(self) -> float:
        """The control period (s): the world's, from ``robot.control_rate_hz``."""
        return float(self.world.robot.period)

    def controller(self) -> Any:
        """A fresh controller of the protocol's kind (``MPCController`` interface), with
        :meth:`NavigateApp.controller_config`'s settings."""
        from retnav.control import make_controller

        app = self.app
        looks = app.geometry.refit_distances_mm if app.protocol.open_sky_replan else []
        return make_controller(app.protocol.controller, app.controller_config(),
                               replan_distance_mm=looks[0] if looks else None,
                               replan_then_mm=tuple(looks[1:]))

    def _uses_chance(self) -> bool:
        return self.app.protocol.controller in ("mpc", "open_sky")

    def _refit_looks(self, ctrl: Any) -> list[float]:
        """The distances (mm, farthest first) at which the trial fits the retina again
        (``geometry.refit_distance_mm``, ``refit_then_mm``); empty: none. Only with the
        constraint, and for the open-sky scheme only at or beyond its switch distance, unless
        it plans again there (``protocol.open_sky_replan``), since a re-fit after its one plan
        would change nothing but hold the tip."""
        if not self._uses_chance():
            return []
        switch = getattr(ctrl.config, "switch_distance_mm", None)
        replans = getattr(ctrl.config, "replan_distance_mm", None) is not None
        return [r for r in self.app.geometry.refit_distances_mm
                if switch is None or replans or r >= switch - 1e-9]

    # ------------------------------------------------------------------ one trial
    def _reset_stage(self, trial: int) -> None:
        d = self.base_drift
        if self.app.protocol.drift_seed_per_trial and d.kind in ("random", "jumps"):
            d = replace(d, seed=d.seed + trial)
        self.world.stage = Stage(d)

    def _variance_at(self, distance_mm: float) -> np.ndarray:
        """The artifact's per-axis validation variance (3,) mm^2 at a predicted distance (mm)."""
        return np.broadcast_to(self.sigma2.variances_for(np.array([distance_mm]))[0], (3,))

    def _geometry(self, predictor: Any, frame: np.ndarray, tip_p: np.ndarray,
                  goal_px: np.ndarray, trial: int, disp: np.ndarray | None = None) -> Any:
        """The geometry step: the chance constraint (robot frame, mm) fitted from ``frame``
        (H, W, 3) with the tip at tip_p (3,) mm around goal_px (2,); ``disp`` (2,) mm, the
        tracked eye displacement since the click, moves the prior with the eye. With
        ``geometry.shared_error_scale`` the frame's shared depth error is added to the fit's
        covariance (:meth:`GeometryEstimate.with_shared_shift`)."""
        from retnav.geometry import estimate_from_predictor

        g = self.app.geometry
        prior = np.asarray(g.prior_center_eye_mm, float)
        if disp is not None:
            prior = prior + eye_offset(disp)
        est = estimate_from_predictor(
            predictor, frame, tip_p, goal_px,
            # the eye frame as registered at set-up, moved by what the loop tracked since
            prior_center=prior,
            prior_radius=g.prior_radius_mm, sigma2_table=self.sigma2, n=g.n_samples,
            pattern=g.pattern, radius_px=g.radius_px, n_boot=g.n_boot, lam=g.lam,
            rng=np.random.default_rng(trial),
        )
        if self.shared_error is not None:
            # the tip's depth, misread once for every goal pixel of the frame; the group is
            # the goal pixel's predicted distance's (a step at each edge, e.g. 0.5 mm)
            d, _ = predictor.predict(frame, np.asarray(goal_px, float)[None])
            dist = float(np.linalg.norm(d[0]))
            if not math.isfinite(dist):
                raise GeometryError("the prediction at the goal pixel is not finite: no "
                                    "distance to read the shared depth error at")
            var = self.shared_error.variances_for(np.array([dist]))[0, 2]
            est = est.with_shared_shift(g.shared_error_scale ** 2 * float(var))
        return est.chance_constraint(g.alpha)

    def run_trial(self, trial: int, goal_px: np.ndarray, recorder: Any = None
                  ) -> tuple[TrialResult, TrialTrace]:
        """Navigate to one goal pixel (2,) px. Never raises for a trial-level failure: the
        result's ``status`` is ``failed`` and ``error`` says why."""
        pr = self.app.protocol
        res = TrialResult(pr.name, trial, float(goal_px[0]), float(goal_px[1]))
        trace = TrialTrace(goal_px=np.asarray(goal_px, float))
        try:
            self._run(trial, np.asarray(goal_px, float), res, trace, recorder)
        except RetnavError as exc:
            res.status, res.error = "failed", f"{type(exc).__name__}: {exc}"
            res.reason = "failed"
        return res, trace

    def _check_goal(self, goal_px: np.ndarray) -> np.ndarray:
        w = self.world
        cam = w.camera
        if not (np.isfinite(goal_px).all() and 0 <= goal_px[0] < cam.width
                and 0 <= goal_px[1] < cam.height):
            raise GeometryError(f"goal pixel {goal_px.tolist()} is outside the "
                                f"{cam.width}x{cam.height} view")
        pts, ok = w.retina_at_pixels(goal_px[None])
        if not ok[0]:
            raise GeometryError(f"goal pixel {goal_px.tolist()} does not see the retina "
                                "(off the retina or outside the lens's view)")
        return pts[0]

    def _start(self, trial: int, goal_px: np.ndarray, trace: TrialTrace,
               place: bool = True) -> np.ndarray:
        """Reset the stage and the world, place the tip at the protocol's start for the goal
        pixel (2,) px. Returns the goal's retinal point (3,) mm in the eye frame.

        ``place=False`` (the console) leaves the world, the stage and the tip where they are
        and clears only the world's contact and force log, so the trial starts from there."""
        pr, w = self.app.protocol, self.world
        if not place:
            goal_r = self._check_goal(goal_px)
            w.clear_log()
            trace.start_p = w.state.p.copy()
            return goal_r - w.offset
        self._reset_stage(trial)
        w.reset(t=0.0)
        goal_r = self._check_goal(goal_px)
        off = pr.start_offset_mm
        start = w.default_tip(pr.start_clearance_mm, (goal_r[0] + off[0], goal_r[1] + off[1]))
        if not np.isfinite(start).all():
            raise GeometryError(f"no retina under the start position of goal {goal_px.tolist()}")
        w.reset(w.rcm_state(start), t=0.0)
        trace.start_p = start.copy()
        return goal_r - w.offset

    def _run(self, trial: int, goal_px: np.ndarray, res: TrialResult, trace: TrialTrace,
             recorder: Any) -> None:
        """One trial: the setup (truth side), then the geometry step and the control loop
        through the sensor boundary, then the truth into ``res``."""
        run = self.begin(trial, goal_px, res, trace, recorder)
        self.finish(run, last_command(run.periods))

    def begin(self, trial: int, goal_px: np.ndarray, res: TrialResult, trace: TrialTrace,
              recorder: Any = None, place: bool = True, render: bool = False,
              predictor: Any = None) -> TrialRun:
        """Set a trial up to its first control period: the start (``place``, see
        :meth:`_start`), the sensors, the geometry step and the controller.

        ``render=True`` renders every period even for the oracle (a viewer looks);
        ``predictor`` replaces the trial's predictor (a wrapper of it, e.g. the console's).
        Iterate the returned run's ``periods``, then call :meth:`finish`."""
        from retnav.tracking.flow import GoalTracker

        app, pr, w = self.app, self.app.protocol, self.world
        goal_eye = self._start(trial, goal_px, trace, place)
        forces: list[float] = []

        def score(info: Any) -> None:  # the truth, for the scorer only
            forces.append(info.force_max_mN)
            trace.t.append(info.t)
            trace.tip_p.append(w.state.p.copy())
            trace.force_mN.append(info.force_max_mN)
            trace.clearance_mm.append(info.clearance_mm)

        inj = FaultInjector(app.faults, trial) if app.faults.kind != "none" else None
        sensors = self._sensors(trial, score, inj)
        sensors.start()
        predictor = predictor if predictor is not None else self.predictor_for_trial(trial)
        _calibrate(predictor, sensors)
        if inj is not None:
            inj.apply_to_stage(w.stage)
            predictor = FaultyPredictor(predictor, inj, lambda: sensors.time_s)
        frame = sensors.frame()
        st = sensors.tip_state()
        t0 = time.perf_counter()
        chance = self._geometry(predictor, frame, st.p, goal_px, trial) if self._uses_chance() \
            else None
        res.geometry_s = time.perf_counter() - t0
        d, _ = predictor.predict(frame, goal_px[None])
        ctrl = self.controller()
        if inj is not None:
            ctrl = FaultyController(ctrl, inj, lambda: sensors.time_s)
        p_s0 = sensors.register_rcm()  # the paper's RCM point, registered at the start
        ctrl.reset(st, st.p + d[0], p_s0, chance)
        tracker = None
        if pr.track_drift:
            goal_z = float(st.p[2] + d[0][2])
            tracker = GoalTracker(app.tracking, px_to_mm=plane_px_to_mm(sensors.camera, goal_z))
            tracker.reset(frame, goal_px)
        record = None
        if recorder is not None:
            def record(frame: np.ndarray, k: int, g_now: np.ndarray, belief: np.ndarray,
                       cmd: Any) -> None:
                recorder.frame(w, frame, k, g_now, belief, cmd, goal_eye + w.offset)
        sup = Supervisor(app.safety, sensors.force_limit_mN, sensors.sclera_stiffness_mN_per_mm,
                         sensors.robot_cfg, sensors.period_s)
        sup.reset(chance.ellipsoid if chance is not None else None)
        loop = LoopState(predictor, ctrl, tracker, p_s0, record, pr.record_every, sup, chance)
        self.last_loop = loop  # for inspection (tests, notebooks): the supervisor's log
        loop.rcm_force_gain = app.sensors.rcm_force_gain if p_s0 is not None else 0.0
        loop.stiffness_mN_per_mm = sensors.sclera_stiffness_mN_per_mm
        loop.belief_goal = st.p + d[0]
        loop.loose_stop_xy_from = pr.loose_stop_xy_from
        q = app.belief.process_noise_mm
        if q is not None and self.sigma2 is not None:
            loop.goal_filter = GoalFilter(self._variance_at, float(q))
        looks = self._refit_looks(ctrl)
        if looks:
            loop.refit = lambda fr, p, g_px, disp: self._geometry(predictor, fr, p, g_px,
                                                                  trial, disp)
            loop.refit_at = looks
        # The oracle does not look at the image: render only when something does.
        need_frame = self.network is not None or tracker is not None or recorder is not None
        need_frame = need_frame or render or (inj is not None and app.faults.kind in CAMERA_FAULTS)
        periods = control_periods(sensors, loop, frame, goal_px.copy(), pr.max_duration_s,
                                  need_frame)
        return TrialRun(res, trace, sensors, loop, ctrl, periods, forces, goal_eye, inj)

    def _sensors(self, trial: int, score: Callable[[Any], None],
                 inj: FaultInjector | None) -> Sensors:
        """The trial's sensor boundary, with its calibration errors drawn per trial."""
        app = self.app
        rng = np.random.default_rng(10_000 + trial)
        # the calibrations' own streams: adding one leaves the other draws as they were
        lrng = np.random.default_rng([20_000, trial])
        trng = np.random.default_rng([30_000, trial])
        kw: dict[str, Any] = dict(
            noise=app.noise, on_step=score,
            rcm_error_mm=float(rng.uniform(*app.sensors.rcm_error_mm)), rng=rng,
            velocity_blend=app.sensors.velocity_blend,
            light_error_mm=float(lrng.uniform(*app.sensors.light_error_mm)), light_rng=lrng,
            tip_px_error_px=float(trng.uniform(*app.sensors.tip_px_error_px)), tip_rng=trng)
        return Sensors(self.world, **kw) if inj is None else \
            FaultySensors(self.world, injector=inj, **kw)

    def finish(self, run: TrialRun, cmd: Any) -> None:
        """Score a trial that :meth:`begin` set up, from the world's truth, after its last
        period's command ``cmd`` (None when no period ran)."""
        res, trace, loop, inj, app = run.res, run.trace, run.loop, run.injector, self.app
        self._measure(res, trace, loop, run.forces, cmd, run.goal_eye, run.ctrl.elapsed_s)
        if inj is not None:
            res.fault = app.faults.kind
            if inj.first_s is not None:
                res.fault_first_s = inj.first_s
                after = [t for t in loop.reactions if t >= inj.first_s - 1e-9]
                if after:
                    res.fault_reaction_s = after[0] - inj.first_s

    def _measure(self, res: TrialResult, trace: TrialTrace, loop: LoopState,
                 forces: list[float], cmd: Any, goal_eye: np.ndarray, elapsed_s: float) -> None:
        """Fill ``res`` from the world's truth at the stop (errors mm, forces mN, time s)."""
        w = self.world
        res.n_periods = len(forces)
        if loop.refit_s is not None:
            res.refit_s = float(loop.refit_s)
        res.refits = loop.refits
        res.replans = int(getattr(loop.ctrl, "replans", 0))
        status = cmd.status if cmd is not None and cmd.done else "timeout"
        res.status, res.reason = status, (cmd.reason if cmd is not None else "")
        res.reached = status == "reached"
        p = w.state.p
        goal_now = goal_eye + w.offset
        trace.goal_p = goal_now
        trace.landing_px = w.project(p[None])[0]
        res.x_error_mm = abs(float(p[0] - goal_now[0]))
        res.y_error_mm = abs(float(p[1] - goal_now[1]))
        res.xy_error_mm = float(np.hypot(res.x_error_mm, res.y_error_mm))
        res.final_clearance_mm = float(w.clearance(p[None])[0])
        res.min_clearance_mm = float(w.log.min_clearance_mm) if w.log.history else math.nan
        res.hit = bool(w.log.hit)
        res.max_penetration_mm = float(w.log.max_penetration_mm)
        chance = None if loop.chance is None else \
            loop.chance.shifted(eye_offset(loop.chance_shift))  # the pose the loop followed
        res.fit_error_mm, res.margin_mm, res.above_margin_mm = stop_budget(
            chance, p, res.final_clearance_mm)
        res.landed = landed(res.xy_error_mm, res.final_clearance_mm,
                            self.app.protocol.stop_height_mm)
        res.time_s = float(elapsed_s)
        res.mean_scleral_force_mN = float(np.mean(forces)) if forces else 0.0
        res.max_scleral_force_mN = float(w.log.max_force_mN)
        res.max_mount_slip_mm = float(w.log.max_mount_slip_mm)
        offs = w.stage.offsets(np.asarray(trace.t)) if trace.t else np.zeros((1, 3))
        res.max_drift_mm = float(np.max(np.abs(offs[:, :2])))
        if loop.solve_ms:
            res.mean_solve_ms = float(np.mean(loop.solve_ms))
            res.max_solve_ms = float(np.max(loop.solve_ms))
        res.median_period_wall_ms = float(np.median(loop.walls)) if loop.walls else math.nan
        res.median_loop_ms = float(np.median(loop.loop_ms)) if loop.loop_ms else math.nan


class TrialRecorder:
    """One MCAP per trial (image, tip pose, goal, predicted goal, plan, force, clearance)."""

    def __init__(self, path: str, app: NavigateApp, trial: int, goal_px: np.ndarray) -> None:
        import retnav
        from retnav.data.mcap_io import RecordingWriter

        meta = {"retnav": {"package_version": retnav.__version__, "protocol": app.protocol.name,
                           "trial": trial, "eye_kind": app.eye.kind, "eye_seed": app.eye.seed,
                           "predictor": app.predictor.kind,
                           "goal_px": json.dumps(np.asarray(goal_px).tolist())}}
        self.writer = RecordingWriter(path, meta)
        self.trial = trial
        self.n = 0
        self._t_ns = 0

    def frame(self, w: World, frame: np.ndarray, k: int, goal_px: np.ndarray,
              pred_goal: np.ndarray, cmd: Any, true_goal: np.ndarray) -> None:
        import cv2

        from retnav.data.mcap_io import frame_state

        t_ns = int(round(w.t * 1e9))
        if self.n == 0:
            cam = w.camera
            K, dist = cam.opencv_model()
            self.writer.write_calibration(t_ns, K, dist, cam.width, cam.height)
            self.writer.write_event(t_ns, {"traj": self.trial, "event": "start",
                                           "goal_p": true_goal, "goal_px": goal_px})
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(frame, cv2.COLOR_RGB2BGR),
                               [cv2.IMWRITE_JPEG_QUALITY, 90])
        enc_p, enc_R = w.robot.encoders()
        hist = w.log.history[-1] if w.log.history else None
        state = frame_state(
            traj=self.trial, frame=k, t=w.t, tip_p=w.state.p, tip_R=w.state.R,
            encoder_p=enc_p, offset=w.offset, tip_px=w.project(w.state.p[None])[0],
            force_xy_mN=hist.force_xy if hist else np.zeros(2),
            force_mN=hist.force_max_mN if hist else 0.0,
            clearance_mm=float(w.clearance(w.state.p[None])[0]),
            contact=bool(hist.contact) if hist else False,
            goal_px=goal_px, predicted_goal_p=pred_goal, true_goal_p=true_goal,
            plan=cmd.plan[:: max(1, len(cmd.plan) // 12)] if len(cmd.plan) else [],
            status=cmd.status,
        )
        self.writer.write_frame(t_ns, buf.tobytes(), "jpeg", state, w.state.R, enc_R)
        self._t_ns = t_ns
        self.n += 1

    def close(self, result: TrialResult) -> None:
        self.writer.write_event(self._t_ns, {"traj": self.trial, "event": "end",
                                             "n_frames": self.n, "status": result.status})
        self.writer.close({"n_frames": self.n, "n_trajectories": 1, "status": result.status})


def _mean(vals: list[float]) -> float | None:
    v = [x for x in vals if x is not None and math.isfinite(x)]
    return float(np.mean(v)) if v else None


def summarise(app: NavigateApp, results: list[TrialResult], wall_s: float,
              sim_s: float) -> dict[str, Any]:
    """The ``summary.json`` of one protocol run (see docs/navigation.md for the fields).

    Errors and clearances in mm, forces in mN, times in s, all from the world's truth;
    ``reached`` is the controller's belief, ``landed`` the truth's (:func:`landed`).
    """
    done = [r for r in results if r.status != "failed"]
    reached = [r for r in done if r.reached]
    periods = [r.median_period_wall_ms for r in done]
    loops = [r.median_loop_ms for r in done if math.isfinite(r.median_loop_ms)]
    paper = PAPER_TABLE_I.get(app.protocol.name)
    clear = [r.final_clearance_mm for r in done if math.isfinite(r.final_clearance_mm)]
    limit = float(app.sclera.safe_limit_mN)
    return {
        "protocol": app.protocol.name,
        "controller": app.protocol.controller,
        "predictor": app.predictor.kind,
        "predictor_path": app.predictor.path,
        "eye_kind": app.eye.kind,
        "eye_seed": app.eye.seed,
        "drift": {"kind": app.drift.kind, "amplitude_mm": app.drift.amplitude_mm},
        "n_goals": len(results),
        "reached": len(reached),
        "landed": sum(r.landed for r in done),
        "landed_tolerance_mm": LANDED_TOLERANCE_MM,
        "stop_height_mm": app.protocol.stop_height_mm,
        "failed": len(results) - len(done),
        "timeouts": sum(r.status == "timeout" for r in done),
        "safe_stops": sum(r.status == "safe_stop" for r in done),
        "hits": sum(r.hit for r in done),
        "mean_x_error_mm": _mean([r.x_error_mm for r in done]),
        "mean_y_error_mm": _mean([r.y_error_mm for r in done]),
        "mean_xy_error_mm": _mean([r.xy_error_mm for r in done]),
        "final_clearance_mean_mm": _mean(clear),
        "final_clearance_min_mm": min(clear) if clear else None,
        # the stop's budget (stop_budget): final clearance = fit error + margin + above margin
        "fit_error_mean_mm": _mean([r.fit_error_mm for r in done]),
        "margin_mean_mm": _mean([r.margin_mm for r in done]),
        "above_margin_mean_mm": _mean([r.above_margin_mm for r in done]),
        "mean_time_s": _mean([r.time_s for r in done]),
        "mean_scleral_force_mN": _mean([r.mean_scleral_force_mN for r in done]),
        "max_scleral_force_mN": max((r.max_scleral_force_mN for r in done), default=None),
        "safe_limit_mN": limit,
        "force_above_safe_limit": any(r.max_scleral_force_mN > limit for r in done),
        "mean_geometry_s": _mean([r.geometry_s for r in done]),
        "refits": sum(r.refits for r in done),
        "mean_solve_ms": _mean([r.mean_solve_ms for r in done]),
        "median_period_wall_ms": float(np.median(periods)) if periods else None,
        "median_loop_ms": float(np.median(loops)) if loops else None,
        "wall_s": round(wall_s, 2),
        "simulated_s": round(sim_s, 2),
        "realtime_factor": round(sim_s / wall_s, 2) if wall_s > 0 else None,
        "paper": paper,
        "errors": [f"trial {r.trial}: {r.error}" for r in results if r.status == "failed"],
    }


def write_trials_csv(path: Path, results: list[TrialResult]) -> None:
    """``trials.csv``: one row per goal (:data:`TRIAL_FIELDS`)."""
    with atomic_target(path) as tmp, open(tmp, "w", newline="") as fh:
        wr = csv.DictWriter(fh, fieldnames=list(TRIAL_FIELDS))
        wr.writeheader()
        for r in results:
            row = asdict(r)
            wr.writerow({k: (round(v, 6) if isinstance(v, float) else v) for k, v in row.items()})


def run_protocol(app: NavigateApp, network: Any = None) -> dict[str, Any]:
    """Run one protocol (``app.protocol``) and write its outputs under ``app.output_dir``.

    Returns:
        the summary dict (also written as ``summary.json``).
    """
    from retnav.nav import report

    app.validate()
    pr = app.protocol
    out = Path(app.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    run_files = write_run_files(out, app)
    nav = Navigator(app, network)
    w = nav.world
    goals = protocol_goals(pr, w.camera)
    results: list[TrialResult] = []
    traces: list[TrialTrace] = []
    bar = None
    if app.progress:
        from tqdm import tqdm

        bar = tqdm(total=len(goals), desc=f"navigate {pr.name}", unit="goal")
    logger.info("navigate %s: %d goals, predictor %s, eye %s seed %d -> %s", pr.name,
                len(goals), app.predictor.kind, app.eye.kind, app.eye.seed, out)
    t0 = time.perf_counter()
    sim_s = 0.0
    for i in range(len(goals)):
        rec = None
        if pr.record:
            rec = TrialRecorder(str(out / "recordings" / f"trial_{i:03d}.mcap"), app, i, goals[i])
        r, tr = nav.run_trial(i, goals[i], rec)
        if rec is not None:
            if r.status == "failed" and rec.n == 0:
                rec.writer.abort()
            else:
                rec.close(r)
        results.append(r)
        traces.append(tr)
        logger.debug("trial %d: %s (%s), XY error %.4f mm, clearance %.4f mm", i, r.status,
                     r.reason, r.xy_error_mm, r.final_clearance_mm)
        sim_s += r.n_periods * nav.period_s
        if bar is not None:
            bar.update(1)
            bar.set_postfix(reached=sum(x.reached for x in results),
                            hits=sum(x.hit for x in results))
        # nothing lost when killed: the rows so far are on disk after every trial
        write_trials_csv(out / "trials.csv", results)
    if bar is not None:
        bar.close()
    summary = summarise(app, results, time.perf_counter() - t0, sim_s)
    summary.update(run_files)
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=1, allow_nan=False,
                                                   default=_nan_none))
    if app.report:
        report.protocol_figures(out, app, nav.world, goals, results, traces)
        report.write_report(out, [summary], out)
    return summary


def _nan_none(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON-serialisable: {type(o).__name__}")


def run_all(overrides: list[str], rows: list[str], output_dir: str) -> list[dict[str, Any]]:
    """``protocol=all``: compose and run each row (each selects its own eye and drift)."""
    from retnav.configs import load
    from retnav.nav import report

    keep = [o for o in overrides if not o.startswith(("protocol=", "output_dir="))]
    summaries, network = [], None
    for name in rows:
        app = load("navigate", [*keep, f"protocol={name}",
                                f"output_dir={os.path.join(output_dir, name)}"])
        app.report = True
        if app.predictor.kind == "network" and network is None:
            from retnav.model.export import load_predictor

            network = load_predictor(app.predictor.path, backend=app.predictor.backend)
        if network is not None and not app.predictor.allow_eye_kind_mismatch:
            kinds = trained_eye_kinds(network.meta)
            if kinds and app.eye.kind not in kinds:
                # A network runs the rows of the eye kinds it was trained on.
                logger.warning("skipping %s: a %s eye, and the network was trained on %s",
                               name, app.eye.kind, kinds)
                continue
        s = run_protocol(app, network)
        summaries.append(s)
        logger.info("%s", json.dumps({k: s[k] for k in (
            "protocol", "n_goals", "reached", "landed", "hits", "mean_x_error_mm",
            "mean_y_error_mm", "final_clearance_mean_mm")}))
    report.write_report(Path(output_dir), summaries, Path(output_dir))
    return summaries


def run_campaign(overrides: list[str], kinds: list[str], output_dir: str) -> dict[str, Any]:
    """``protocol=fault_campaign`` (:mod:`retnav.nav.campaign`): each fault kind (all but
    ``none`` when ``kinds`` is empty) injected into :data:`campaign.BASE_PROTOCOL`'s trials;
    writes ``output_dir/<kind>/`` and the campaign's summary and report; returns the
    summary."""
    from retnav.configs import load
    from retnav.nav import campaign
    from retnav.nav.config import FAULT_KINDS

    kinds = kinds or [k for k in FAULT_KINDS if k != "none"]
    keep = [o for o in overrides if not o.startswith(("protocol=", "output_dir=",
                                                      "faults.kind=", "protocol.rows="))]
    per_fault: dict[str, Any] = {}
    limit = period = math.nan
    for kind in kinds:
        out = os.path.join(output_dir, kind)
        app = load("navigate", [f"protocol={campaign.BASE_PROTOCOL}", *keep,
                                f"faults.kind={kind}", f"output_dir={out}"])
        limit, period = float(app.sclera.safe_limit_mN), 1.0 / app.robot.control_rate_hz
        s = run_protocol(app)
        with open(os.path.join(out, "trials.csv"), newline="") as fh:
            per_fault[kind] = campaign.fault_row(s, list(csv.DictReader(fh)), limit, period)
        logger.info("fault %s: %s", kind, json.dumps(per_fault[kind]))
    summary = campaign.campaign_summary(per_fault, limit, period)
    campaign.write_campaign(output_dir, summary)
    return summary


def main() -> Any:
    """Console entry point ``retnav-navigate`` (Hydra overrides)."""
    import sys

    from retnav.configs import entry_point

    @entry_point("navigate")
    def _run(app: NavigateApp) -> None:
        if app.protocol.name == "fault_campaign":
            overrides = [a for a in sys.argv[1:] if "=" in a and not a.startswith("-")]
            if not any(o.startswith("protocol.n_goals=") for o in overrides):
                overrides.append(f"protocol.n_goals={app.protocol.n_goals}")
            s = run_campaign(overrides, list(app.protocol.rows), app.output_dir)
            print(f"report: {os.path.join(app.output_dir, 'report.md')}", file=sys.stderr)
            print(json.dumps({k: s[k] for k in ("trials", "retina_contacts",
                                                "max_scleral_force_mN", "unsafe_trials")}))
            return
        if app.protocol.name == "all":
            from retnav.nav.config import ALL_PROTOCOLS

            rows = list(app.protocol.rows) or list(ALL_PROTOCOLS)
            overrides = [a for a in sys.argv[1:] if "=" in a and not a.startswith("-")]
            run_all(overrides, rows, app.output_dir)
            print(f"report: {os.path.join(app.output_dir, 'report.md')}")
            return
        s = run_protocol(app)
        print(f"report: {os.path.join(app.output_dir, 'report.md')}", file=sys.stderr)
        print(json.dumps(s, default=_nan_none))

    return _run()
