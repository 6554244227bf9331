"""Configuration of the navigation runner: predictor, protocol, controller, geometry, tracking.

Hydra groups ``predictor`` (oracle | network) and ``protocol`` (one per row of the paper's
Table I, plus the scleral-force studies and ``all``) are backed by the dataclasses here;
:class:`NavigateApp` is ``configs/navigate.yaml``. Every value is checked once, early, by
``validate()``, which raises :class:`ConfigError` naming the field, the value and the fix.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from retnav.configs import WorldApp
from retnav.errors import ConfigError
from retnav.tracking.flow import FlowConfig

#: The scleral force's safe limit (mN), from the paper (Urias et al.'s in vivo figures).
SAFE_FORCE_MN = 115.0
PREDICTOR_KINDS = ("oracle", "network")
CONTROLLERS = ("mpc", "no_cc", "open_sky", "open_sky_no_cc")
#: The paper's Table I (mean X error mm, mean Y error mm, mean time s or None, hits of 20).
PAPER_TABLE_I: dict[str, dict[str, Any]] = {
    "open_sky_no_cc": {"label": "open-sky, without chance constraint (eyes 1 / 2)",
                       "x": (0.0513, 0.0413), "y": (0.0463, 0.0475), "time": None,
                       "hits": (10, 11)},
    "open_sky_cc": {"label": "open-sky, chance constraint (eyes 1 / 2)",
                    "x": (0.0525, 0.0600), "y": (0.0463, 0.0400), "time": None,
                    "hits": (7, 5)},
    "intact_no_cc": {"label": "intact, without chance constraint", "x": 0.0286, "y": 0.0429,
                     "time": 36.194, "hits": 10},
    "intact_mpc_100um": {"label": "intact, MPC, 100 um stop", "x": 0.0253, "y": 0.0374,
                         "time": 10.569, "hits": 0},
    "intact_mpc_300um": {"label": "intact, MPC, 300 um stop", "x": 0.0220, "y": 0.0220,
                         "time": 7.208, "hits": 0},
    "intact_drift_100um": {"label": "intact, head drift, 100 um stop", "x": 0.0352,
                           "y": 0.0385, "time": 15.021, "hits": 0},
    "intact_drift_300um": {"label": "intact, head drift, 300 um stop", "x": 0.0451,
                           "y": 0.0440, "time": 10.809, "hits": 0},
}
#: The rows that ``protocol=all`` runs, in the paper's order, then the force studies and the
#: wider drifts that go beyond the paper.
ALL_PROTOCOLS = (
    "open_sky_no_cc", "open_sky_cc", "intact_no_cc", "intact_mpc_100um", "intact_mpc_300um",
    "intact_drift_100um", "intact_drift_300um", "force_mpc", "force_drift",
    "intact_drift_500um", "intact_drift_1mm",
)


def _num(name: str, v: Any, lo: float, hi: float = math.inf, unit: str = "") -> None:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or not (
        lo <= v <= hi
    ):
        raise ConfigError(name, v, f"a number in [{lo}, {hi}]{unit}")


@dataclass
class PredictorConfig:
    """Group ``predictor``: where the tip-to-goal vectors come from.

    Attributes:
        kind: ``network`` (an exported artifact at ``path``) or ``oracle`` (the world's truth
            plus a modelled error).
        path: the artifact directory (network).
        backend: ``auto``, ``torchscript`` or ``onnx`` (network).
        error_std_at_0_mm, error_std_per_mm: the oracle's per-axis noise std, growing
            linearly with the distance |d| (mm, mm/mm); the defaults sit near the paper's
            validation errors close to the retina.
        error_from: an artifact (its sidecar's ``val_error_table``) whose measured
            per-group bias and std the oracle uses instead (null = the linear model).
        seed: the oracle's noise seed.
    """

    kind: str = "oracle"
    path: str | None = None
    backend: str = "auto"
    error_std_at_0_mm: list[float] = field(default_factory=lambda: [0.004, 0.004, 0.008])
    error_std_per_mm: list[float] = field(default_factory=lambda: [0.01, 0.01, 0.02])
    error_from: str | None = None
    seed: int = 0

    def validate(self, prefix: str = "predictor.") -> None:
        if self.kind not in PREDICTOR_KINDS:
            raise ConfigError(f"{prefix}kind", self.kind, "oracle or network")
        if self.kind == "network" and not self.path:
            raise ConfigError(f"{prefix}path", self.path,
                              "the exported model's directory (e.g. data/demo/run/artifact)")
        if self.backend not in ("auto", "torchscript", "onnx"):
            raise ConfigError(f"{prefix}backend", self.backend, "auto, torchscript or onnx")
        for name in ("error_std_at_0_mm", "error_std_per_mm"):
            v = getattr(self, name)
            if len(v) != 3 or any(not isinstance(x, int | float) or x < 0 for x in v):
                raise ConfigError(f"{prefix}{name}", list(v), "three numbers >= 0 (x, y, z)")


@dataclass
class GeometryStep:
    """The paper's geometry step: sample >= 200 goal pixels, fit, bootstrap.

    Attributes:
        n_samples: goal pixels predicted around the clicked goal.
        pattern: ``disc``, ``grid``, ``rings`` or ``random``.
        radius_px: radius of the pattern (px).
        n_boot: bootstrap resamples of the fit (for the covariance of the chance constraint).
        alpha: confidence level of the chance constraint.
        prior_center_eye_mm: the anatomical prior of the retina's centre in the eye frame
            (mm); the runner moves it with the stage's position at the trial start.
        prior_radius_mm: the anatomical prior radius (mm).
        lam: regularisation strength (null = the documented default).
    """

    n_samples: int = 200
    pattern: str = "disc"
    radius_px: float = 30.0
    n_boot: int = 30
    alpha: float = 0.99
    prior_center_eye_mm: list[float] = field(default_factory=lambda: [0.0, 0.0, 11.5])
    prior_radius_mm: float = 11.5
    lam: float | None = None

    def validate(self, prefix: str = "geometry.") -> None:
        if not isinstance(self.n_samples, int) or self.n_samples < 10:
            raise ConfigError(f"{prefix}n_samples", self.n_samples, "an integer >= 10")
        if self.pattern not in ("disc", "grid", "rings", "random"):
            raise ConfigError(f"{prefix}pattern", self.pattern, "disc, grid, rings or random")
        _num(f"{prefix}radius_px", self.radius_px, 2.0, 400.0, " px")
        if not isinstance(self.n_boot, int) or self.n_boot < 2:
            raise ConfigError(f"{prefix}n_boot", self.n_boot, "an integer >= 2")
        _num(f"{prefix}alpha", self.alpha, 0.5, 0.99999)
        if len(self.prior_center_eye_mm) != 3:
            raise ConfigError(f"{prefix}prior_center_eye_mm", self.prior_center_eye_mm,
                              "three numbers (mm, eye frame)")
        _num(f"{prefix}prior_radius_mm", self.prior_radius_mm, 1.0, 50.0, " mm")


@dataclass
class ProtocolConfig:
    """Group ``protocol``: one experiment of the paper (a row of Table I, or a force study).

    The protocol's YAML also selects the eye kind and the drift (``override /eye``,
    ``override /drift``), so ``protocol=intact_drift_300um`` is the whole row.

    Attributes:
        name: the protocol's name (the row).
        controller: ``mpc`` (chance-constrained MPC), ``no_cc`` (MPC without the chance
            constraint), ``open_sky`` (straight line to 2 mm, then one DDP plan, with the
            chance constraint) or ``open_sky_no_cc``.
        n_goals: goals per run (the paper: 20; the force studies: 10).
        goal_area_px: [width u, height v] of the goal area (px), centred at goal_center_px.
        goal_center_px: centre of the goal area (null = the image centre).
        same_goal: every trial goes to the area's centre (the drift force study).
        start_offset_mm: the tip's start, relative to the goal's retinal point, robot frame
            [dx, dy] mm, at ``start_clearance_mm`` above the retina.
        start_clearance_mm: start height above the retina (mm).
        stop_distance_mm: stop when the predicted distance < this (mm).
        use_loose_stop: also stop on (distance < loose_stop_distance_mm and XY error <
            loose_stop_xy_px), the paper's "300 um" condition.
        loose_stop_distance_mm, loose_stop_xy_px: that condition's thresholds.
        max_duration_s: a trial that has not stopped by then is a timeout.
        track_drift: track the goal and the RCM point with optical flow.
        drift_seed_per_trial: each trial draws its own stage motion (seed = drift.seed + i).
        record: write one MCAP per trial (image, tip pose, goal, plan, force, clearance).
        record_every: record every n-th frame (images dominate the size).
    """

    name: str = "intact_mpc_300um"
    controller: str = "mpc"
    n_goals: int = 20
    goal_area_px: list[float] = field(default_factory=lambda: [80.0, 60.0])
    goal_center_px: list[float] | None = None
    same_goal: bool = False
    start_offset_mm: list[float] = field(default_factory=lambda: [-1.0, 0.8])
    start_clearance_mm: float = 2.5
    stop_distance_mm: float = 0.1
    use_loose_stop: bool = True
    loose_stop_distance_mm: float = 0.3
    loose_stop_xy_px: float = 2.3
    max_duration_s: float = 30.0
    track_drift: bool = False
    drift_seed_per_trial: bool = True
    record: bool = False
    record_every: int = 1
    rows: list[str] = field(default_factory=list)

    def validate(self, prefix: str = "protocol.") -> None:
        if not self.name:
            raise ConfigError(f"{prefix}name", self.name, "a protocol name")
        if self.name == "all":
            bad = [r for r in self.rows if r not in ALL_PROTOCOLS]
            if bad:
                raise ConfigError(f"{prefix}rows", bad, f"names among {list(ALL_PROTOCOLS)}")
            return
        if self.controller not in CONTROLLERS:
            raise ConfigError(f"{prefix}controller", self.controller,
                              f"one of {', '.join(CONTROLLERS)}")
        if isinstance(self.n_goals, bool) or not isinstance(self.n_goals, int) or not (
            1 <= self.n_goals <= 400
        ):
            raise ConfigError(f"{prefix}n_goals", self.n_goals, "an integer in [1, 400]")
        if len(self.goal_area_px) != 2 or any(
            not isinstance(v, int | float) or v < 0 for v in self.goal_area_px
        ):
            raise ConfigError(f"{prefix}goal_area_px", self.goal_area_px,
                              "[width, height] >= 0 px")
        if self.goal_center_px is not None and len(self.goal_center_px) != 2:
            raise ConfigError(f"{prefix}goal_center_px", self.goal_center_px, "null or [u, v]")
        if len(self.start_offset_mm) != 2:
            raise ConfigError(f"{prefix}start_offset_mm", self.start_offset_mm, "[dx, dy] mm")
        _num(f"{prefix}start_clearance_mm", self.start_clearance_mm, 0.3, 6.0, " mm")
        _num(f"{prefix}stop_distance_mm", self.stop_distance_mm, 0.001, 2.0, " mm")
        _num(f"{prefix}loose_stop_distance_mm", self.loose_stop_distance_mm, 0.001, 2.0, " mm")
        _num(f"{prefix}loose_stop_xy_px", self.loose_stop_xy_px, 0.01, 100.0, " px")
        _num(f"{prefix}max_duration_s", self.max_duration_s, 1.0, 600.0, " s")
        if not isinstance(self.record_every, int) or self.record_every < 1:
            raise ConfigError(f"{prefix}record_every", self.record_every, "an integer >= 1")


@dataclass
class ControllerTuning:
    """Group-free MPC knobs exposed on the command line (``controller.*``).

    Attributes:
        horizon_s: MPC horizon (s; the paper: 5).
        n_knots: knots of the horizon.
        v_max_mm_s: tip speed limit (mm/s).
        hover_offset_mm: the plan targets this far above the predicted goal (mm).
        max_rcm_violation_mm: a plan whose RCM residual exceeds this is a safe stop (mm).
            The encoders' orientation noise (0.2 mrad at ~15 mm from the incision) alone puts
            several um on the measured residual, so the bound sits above that: 20 um is
            2 mN of scleral force at 100 mN/mm.
        max_iter_warm: DDP iterations of each warm-started MPC solve.
        funnel_slope: the goal handed to the MPC is raised by this times the predicted XY
            distance (mm/mm), at most by ``funnel_height_mm``: a funnel over the goal, so
            the tip aligns over it before it may stop, instead of stopping on the diagonal
            as soon as the stop condition holds.
            0 = the plain predicted goal.
        funnel_height_mm: the funnel's rim above the goal (mm): above the 0.3 mm stop zone
            plus the braking distance at full speed (v^2 / 2a = 0.45 mm at 3 mm/s, 10 mm/s^2).
        funnel_tolerance_px: XY error (px) inside which the funnel is flat, so the tip
            descends to the goal once aligned to within it.
        w_track: running pull toward the goal (per mm^2 per s): with a receding 5 s horizon
            a terminal cost alone keeps planning to arrive at the horizon's end, so the
            approach slows as it nears; a running pull makes it arrive early.
        max_plan_failures: consecutive failed plans (each holds the tip still for a period
            and re-plans cold) before the trial ends in a safe stop.
    """

    horizon_s: float = 5.0
    n_knots: int = 50
    v_max_mm_s: float = 3.0
    hover_offset_mm: float = 0.05
    max_rcm_violation_mm: float = 0.02
    max_iter_warm: int = 1
    max_plan_failures: int = 8
    funnel_slope: float = 30.0
    funnel_tolerance_px: float = 0.5
    funnel_height_mm: float = 0.6
    w_track: float = 10.0

    def validate(self, prefix: str = "controller.") -> None:
        _num(f"{prefix}horizon_s", self.horizon_s, 0.2, 30.0, " s")
        if not isinstance(self.n_knots, int) or not 5 <= self.n_knots <= 400:
            raise ConfigError(f"{prefix}n_knots", self.n_knots, "an integer in [5, 400]")
        _num(f"{prefix}v_max_mm_s", self.v_max_mm_s, 0.05, 20.0, " mm/s")
        _num(f"{prefix}hover_offset_mm", self.hover_offset_mm, 0.0, 1.0, " mm")
        _num(f"{prefix}max_rcm_violation_mm", self.max_rcm_violation_mm, 1e-4, 1.0, " mm")
        if not isinstance(self.max_iter_warm, int) or not 1 <= self.max_iter_warm <= 50:
            raise ConfigError(f"{prefix}max_iter_warm", self.max_iter_warm,
                              "an integer in [1, 50]")
        _num(f"{prefix}funnel_slope", self.funnel_slope, 0.0, 1000.0)
        _num(f"{prefix}w_track", self.w_track, 0.0, 1e6)
        _num(f"{prefix}funnel_height_mm", self.funnel_height_mm, 0.0, 5.0, " mm")
        _num(f"{prefix}funnel_tolerance_px", self.funnel_tolerance_px, 0.0, 50.0, " px")
        if not isinstance(self.max_plan_failures, int) or self.max_plan_failures < 1:
            raise ConfigError(f"{prefix}max_plan_failures", self.max_plan_failures,
                              "an integer >= 1")


@dataclass
class NavigateApp(WorldApp):
    """``retnav-navigate``: run a protocol closed-loop in the simulated world.

    ``retnav-navigate protocol=NAME predictor=oracle|network [predictor.path=ARTIFACT]
    protocol.n_goals=N eye.seed=S output_dir=DIR`` writes ``DIR/summary.json``,
    ``DIR/trials.csv``, ``DIR/report.md`` with its figures and, with
    ``protocol.record=true``, one MCAP per trial under ``DIR/recordings``.
    """

    predictor: PredictorConfig = field(default_factory=PredictorConfig)
    protocol: ProtocolConfig = field(default_factory=ProtocolConfig)
    geometry: GeometryStep = field(default_factory=GeometryStep)
    controller: ControllerTuning = field(default_factory=ControllerTuning)
    tracking: FlowConfig = field(default_factory=FlowConfig)
    output_dir: str = "data/navigate"
    noise: bool = True
    progress: bool = True
    report: bool = True

    def validate(self) -> NavigateApp:
        self.world_config()
        self.predictor.validate()
        self.protocol.validate()
        self.geometry.validate()
        self.controller.validate()
        self.tracking.validate()
        if not self.output_dir:
            raise ConfigError("output_dir", self.output_dir, "a folder path")
        return self


def register_configs(cs: Any) -> None:
    """Store the navigation schemas in Hydra's ConfigStore."""
    cs.store(group="predictor", name="predictor_schema", node=PredictorConfig)
    cs.store(name="navigate_schema", node=NavigateApp)
