"""Configuration of the navigation runner: predictor, protocol, controller, geometry, tracking.

Hydra groups ``predictor`` (oracle | network) and ``protocol`` (one per row of the paper's
Table I, plus the scleral-force studies and ``all``) are backed by the dataclasses here;
:class:`NavigateApp` is ``configs/navigate.yaml``. Every value is checked once, early, by
``validate()``, which raises :class:`ConfigError` naming the field, the value and the fix.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

from retnav.control.baselines import CONTROLLER_KINDS, OpenSkyConfig
from retnav.control.costs import CostWeights
from retnav.control.mpc import MPCConfig
from retnav.errors import ConfigError
from retnav.model.config import BACKENDS
from retnav.sim.config import WorldApp
from retnav.tracking.config import FlowConfig
from retnav.validate import boolean, choice, decreasing, integer, interval, number, vector

PREDICTOR_KINDS = ("oracle", "network")
CONTROLLERS = CONTROLLER_KINDS
#: Sources of the loose stop's XY error (``protocol.loose_stop_xy_from``).
LOOSE_STOP_XY_FROM = ("belief", "camera")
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
    "intact_drift_500um", "intact_drift_1mm", "intact_jumps_1500um", "open_sky_cc_looks",
)


@dataclass
class PredictorConfig:
    """Group ``predictor``: where the tip-to-goal vectors come from.

    Attributes:
        kind: ``network`` (an exported artifact at ``path``) or ``oracle`` (the world's truth
            plus a modelled error).
        path: the artifact directory (network).
        backend: ``auto``, ``torchscript``, ``onnx`` or ``onnx_int8`` (network; the int8
            graph of ``retnav-quantize``).
        error_std_at_0_mm, error_std_per_mm: the oracle's per-axis noise std, growing
            linearly with the distance |d| (mm, mm/mm); the defaults sit near the paper's
            validation errors close to the retina.
        error_from: an artifact (its sidecar's ``val_error_table``) whose measured
            per-group bias and std the oracle uses instead (null = the linear model).
        seed: the oracle's noise seed.
        allow_eye_kind_mismatch: run a network on an eye of another kind than the ones its
            training cache held (sidecar ``training.cache_eye_kinds``); refused by default.
        label_hover_mm: beyond the paper: how far above the retina the network's training
            trajectories ended (the mean of ``collect.hover_mm``: 0.06 for its default
            [0.02, 0.1]). The network learnt d to those end points, the loop (and the oracle)
            means d to the retina, so the network's d is lowered by this along the robot's z
            before anything reads it. 0 (the default) takes the network's d as it is.
    """

    kind: str = "oracle"
    path: str | None = None
    backend: str = "auto"
    error_std_at_0_mm: list[float] = field(default_factory=lambda: [0.004, 0.004, 0.008])
    error_std_per_mm: list[float] = field(default_factory=lambda: [0.01, 0.01, 0.02])
    error_from: str | None = None
    seed: int = 0
    allow_eye_kind_mismatch: bool = False
    label_hover_mm: float = 0.0

    def validate(self, prefix: str = "predictor.") -> None:
        if self.kind not in PREDICTOR_KINDS:
            raise ConfigError(f"{prefix}kind", self.kind, "oracle or network")
        if self.kind == "network" and not self.path:
            raise ConfigError(f"{prefix}path", self.path,
                              "the exported model's directory (e.g. data/demo/run/artifact)")
        choice(f"{prefix}backend", self.backend, BACKENDS)
        for name in ("error_std_at_0_mm", "error_std_per_mm"):
            v = getattr(self, name)
            if any(x < 0 for x in vector(f"{prefix}{name}", v, 3, " >= 0 (x, y, z)")):
                raise ConfigError(f"{prefix}{name}", list(v), "three numbers >= 0 (x, y, z)")
        integer(f"{prefix}seed", self.seed, lo=0)
        boolean(f"{prefix}allow_eye_kind_mismatch", self.allow_eye_kind_mismatch)
        number(f"{prefix}label_hover_mm", self.label_hover_mm, 0.0, 0.5, unit=" mm")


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
        refit_distance_mm: beyond the paper: when the predicted distance to the goal first
            falls to this (mm), the tip holds for one period and the geometry step runs again
            from there, replacing the fit made at the click. The network's depth is biased
            where it starts (about 3 mm away, docs/perception.md), and that bias moves the
            whole fitted retina; nearer, it is smaller. null = the paper's one fit. The
            open-sky scheme plans once at ``switch_distance_mm`` (2 mm), so only a re-fit at
            or beyond that distance shapes its plan.
        refit_then_mm: beyond the paper: further looks after the one at
            ``refit_distance_mm``, each when the predicted distance first falls to it (mm,
            decreasing, each under the one before); the depth keeps improving nearer the goal
            (docs/perception.md). Empty: one re-fit.
        shared_error_scale: beyond the paper: the depth error that the goal pixels of one
            frame share (the tip's own depth, misread once for all of them), which the
            bootstrap over the points cannot see, added to the fit's covariance as a shift of
            the retina along the camera axis with standard deviation this times the
            artifact's robust validation Z error at the predicted distance (1.4826 x the
            median |error| of its distance group). 0: the paper's bootstrap alone.
    """

    n_samples: int = 200
    pattern: str = "disc"
    radius_px: float = 30.0
    n_boot: int = 30
    alpha: float = 0.99
    prior_center_eye_mm: list[float] = field(default_factory=lambda: [0.0, 0.0, 11.5])
    prior_radius_mm: float = 11.5
    lam: float | None = None
    refit_distance_mm: float | None = None
    refit_then_mm: list[float] = field(default_factory=list)
    shared_error_scale: float = 0.0

    @property
    def refit_distances_mm(self) -> list[float]:
        """Every look nearer the goal, farthest first (mm; empty: the paper's one fit)."""
        if self.refit_distance_mm is None:
            return []
        return [float(self.refit_distance_mm), *(float(r) for r in self.refit_then_mm)]

    def validate(self, prefix: str = "geometry.") -> None:
        integer(f"{prefix}n_samples", self.n_samples, lo=10)
        choice(f"{prefix}pattern", self.pattern, ("disc", "grid", "rings", "random"))
        number(f"{prefix}radius_px", self.radius_px, 2.0, 400.0, unit=" px")
        integer(f"{prefix}n_boot", self.n_boot, lo=2)
        number(f"{prefix}alpha", self.alpha, 0.5, 0.99999)
        vector(f"{prefix}prior_center_eye_mm", self.prior_center_eye_mm, 3, " (mm, eye frame)")
        number(f"{prefix}prior_radius_mm", self.prior_radius_mm, 1.0, 50.0, unit=" mm")
        number(f"{prefix}shared_error_scale", self.shared_error_scale, 0.0, 5.0,
               unit=" (x the validation's robust Z error; 0: off)")
        if self.refit_distance_mm is not None:
            number(f"{prefix}refit_distance_mm", self.refit_distance_mm, 0.05, 10.0,
                   unit=" mm (or null: the paper's one fit)")
        then = list(self.refit_then_mm)
        if then and self.refit_distance_mm is None:
            raise ConfigError(f"{prefix}refit_then_mm", then,
                              "[] while geometry.refit_distance_mm is null (the looks follow it)")
        for i, r in enumerate(then):
            number(f"{prefix}refit_then_mm[{i}]", r, 0.05, 10.0, unit=" mm")
        if then:
            decreasing(f"{prefix}refit_then_mm", then, float(self.refit_distance_mm),
                       f"{prefix}refit_distance_mm", lo=0.05)


@dataclass
class BeliefConfig:
    """How the loop turns each frame's prediction into its belief of the goal (``belief.*``).

    Attributes:
        process_noise_mm: beyond the paper: a Kalman filter over the frames' goal estimates
            (robot frame, in the eye pose of the click, so that tracked drift moves it), each
            weighted by the artifact's validation variance at its predicted distance; the goal
            may wander this much (mm) per control period, which sets the filter's memory.
            The stop rule (the predicted distance under the stop distance) fires at the first
            frame that reads below it, so a noisy frame-by-frame belief stops the tip early
            (high), by about the noise. null = the paper's frame-by-frame belief; so too for
            a predictor without a variance table (the oracle).
    """

    process_noise_mm: float | None = None

    def validate(self, prefix: str = "belief.") -> None:
        if self.process_noise_mm is not None:
            number(f"{prefix}process_noise_mm", self.process_noise_mm, 1e-4, 10.0,
                   unit=" mm per control period (or null: frame by frame)")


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
        loose_stop_xy_from: where that condition's XY error comes from. ``belief`` (the
            default): the believed goal less the encoder tip, in px at the microscope's
            scale, as the paper's network gives it, with no robot-to-camera calibration.
            ``camera``: the encoder tip projected by the hand-eye calibration, with its
            error (``sensors.tip_px_error_px``), against the tracked goal pixel.
        max_duration_s: a trial that has not stopped by then is a timeout.
        open_sky_replan: beyond the paper, for the open-sky controllers: plan a second time
            when the predicted distance first falls to ``geometry.refit_distance_mm`` (with
            the constraint, under the retina fitted again there), and again at each of
            ``geometry.refit_then_mm``, instead of following the one plan made at 2 mm to its
            end (docs/perception.md).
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
    loose_stop_xy_from: str = "belief"
    max_duration_s: float = 30.0
    open_sky_replan: bool = False
    track_drift: bool = False
    drift_seed_per_trial: bool = True
    record: bool = False
    record_every: int = 1
    rows: list[str] = field(default_factory=list)

    @property
    def stop_height_mm(self) -> float:
        """The highest predicted distance (mm) at which the stop rule may end a trial:
        ``loose_stop_distance_mm`` with the loose stop, else ``stop_distance_mm``."""
        if self.use_loose_stop:
            return max(self.stop_distance_mm, self.loose_stop_distance_mm)
        return self.stop_distance_mm

    def validate(self, prefix: str = "protocol.") -> None:
        if not self.name:
            raise ConfigError(f"{prefix}name", self.name, "a protocol name")
        if self.name == "all":
            bad = [r for r in self.rows if r not in ALL_PROTOCOLS]
            if bad:
                raise ConfigError(f"{prefix}rows", bad, f"names among {list(ALL_PROTOCOLS)}")
            return
        if self.name == "fault_campaign":
            kinds = [k for k in FAULT_KINDS if k != "none"]
            bad = [r for r in self.rows if r not in kinds]
            if bad:
                raise ConfigError(f"{prefix}rows", bad, f"fault kinds among {kinds}")
        choice(f"{prefix}controller", self.controller, CONTROLLERS)
        integer(f"{prefix}n_goals", self.n_goals, 1, 400)
        if any(v < 0 for v in vector(f"{prefix}goal_area_px", self.goal_area_px, 2, " px")):
            raise ConfigError(f"{prefix}goal_area_px", self.goal_area_px,
                              "[width, height] >= 0 px")
        if self.goal_center_px is not None:
            vector(f"{prefix}goal_center_px", self.goal_center_px, 2, " px ([u, v], or null)")
        vector(f"{prefix}start_offset_mm", self.start_offset_mm, 2, " mm ([dx, dy])")
        number(f"{prefix}start_clearance_mm", self.start_clearance_mm, 0.3, 6.0, unit=" mm")
        number(f"{prefix}stop_distance_mm", self.stop_distance_mm, 0.001, 2.0, unit=" mm")
        number(f"{prefix}loose_stop_distance_mm", self.loose_stop_distance_mm, 0.001, 2.0,
               unit=" mm")
        number(f"{prefix}loose_stop_xy_px", self.loose_stop_xy_px, 0.01, 100.0, unit=" px")
        choice(f"{prefix}loose_stop_xy_from", self.loose_stop_xy_from, LOOSE_STOP_XY_FROM)
        number(f"{prefix}max_duration_s", self.max_duration_s, 1.0, 600.0, unit=" s")
        for name in ("same_goal", "use_loose_stop", "track_drift", "drift_seed_per_trial",
                     "record", "open_sky_replan"):
            boolean(f"{prefix}{name}", getattr(self, name))
        if self.open_sky_replan and not self.controller.startswith("open_sky"):
            raise ConfigError(f"{prefix}open_sky_replan", self.open_sky_replan,
                              f"false for controller {self.controller!r} (it re-plans every "
                              "period); only the open_sky controllers take it")
        integer(f"{prefix}record_every", self.record_every, lo=1)


def navigation_controller() -> MPCConfig:
    """The ``controller`` group's navigation tuning (``configs/controller/default.yaml``).

    Beyond :class:`MPCConfig`'s defaults, for the closed loop in the simulated world:
        * ``weights.w_track`` = 10 per mm^2 s: the running pull, so the receding 5 s
          horizon arrives early instead of always planning to arrive at its end;
        * the funnel (slope 30 mm/mm, rim 0.6 mm = the 0.3 mm stop zone plus the braking
          distance v^2 / 2a = 0.45 mm at 3 mm/s and 10 mm/s^2, flat within 0.011 mm = 0.5 px
          at the microscope's 0.022 mm/px): the tip aligns over the goal, then descends;
        * ``max_rcm_violation_mm`` = 0.02: the encoders' orientation noise (0.2 mrad at ~15 mm
          from the incision) alone puts several um on the measured residual; 20 um is 2 mN
          of scleral force at 100 mN/mm;
        * ``max_plan_failures`` = 20 failed plans in a row (1.3 s) before a safe stop: each
          failed plan follows the eye and closes the port's offset from the shaft
          (``follow_eye_on_failure``), which takes about 1 s after a 1.5 mm jump of the eye at
          3 mm/s; the safety supervisor stops a real fault independently of this count.
    """
    return MPCConfig(weights=CostWeights(w_track=10.0), max_rcm_violation_mm=0.02,
                     max_plan_failures=20, funnel_slope=30.0, funnel_height_mm=0.6,
                     funnel_tolerance_mm=0.011)


#: ``controller.*`` fields that ``retnav-navigate`` takes from another group (the one source
#: of truth), as (field, source): setting them under ``controller`` is refused.
DERIVED_CONTROLLER_FIELDS = (
    ("control_period_s", "robot.control_rate_hz"),
    ("v_max_mm_s", "robot.v_max_mm_s"),
    ("w_max_rad_s", "robot.w_max_rad_s"),
    ("a_max_mm_s2", "robot.a_max_mm_s2"),
    ("alpha_max_rad_s2", "robot.alpha_max_rad_s2"),
    ("stop_distance_mm", "protocol.stop_distance_mm"),
    ("use_loose_stop", "protocol.use_loose_stop"),
    ("loose_stop_distance_mm", "protocol.loose_stop_distance_mm"),
    ("loose_stop_xy_px", "protocol.loose_stop_xy_px"),
    ("max_duration_s", "protocol.max_duration_s"),
    ("use_chance_constraint", "protocol.controller"),
)


@dataclass
class SupervisorConfig:
    """The supervisor's levels (``safety.*``); the force limit is ``sclera.safe_limit_mN``.

    Attributes:
        force_warn_frac: warn when the scleral force reading passes this fraction of the limit.
        min_clearance_mm: the least estimated clearance (mm) a command may lead to while it
            moves the tip down.
        max_image_age_s, max_prediction_age_s: the oldest image and prediction (s) a command
            may rest on.
        max_eye_speed_mm_s: how fast the eye may move (mm/s): head drift and saccade-like
            jumps of the stage are slower than this between two frames.
        jump_margin_mm: the network's frame-to-frame spread allowed on top of it (mm).
        retract_speed_mm_s: the speed of a retraction along the shaft (mm/s).
        max_violations: consecutive held periods before a safe stop ends the trial.
    """

    force_warn_frac: float = 0.7
    min_clearance_mm: float = 0.02
    max_image_age_s: float = 0.2
    max_prediction_age_s: float = 0.2
    max_eye_speed_mm_s: float = 5.0
    jump_margin_mm: float = 0.6
    retract_speed_mm_s: float = 0.5
    max_violations: int = 15

    def validate(self, prefix: str = "safety.") -> None:
        number(f"{prefix}force_warn_frac", self.force_warn_frac, 0.0, 1.0, lo_open=True)
        number(f"{prefix}min_clearance_mm", self.min_clearance_mm, 0.0, 1.0)
        for name in ("max_image_age_s", "max_prediction_age_s", "max_eye_speed_mm_s",
                     "jump_margin_mm", "retract_speed_mm_s"):
            number(f"{prefix}{name}", getattr(self, name), 0.0, lo_open=True)
        integer(f"{prefix}max_violations", self.max_violations, lo=1)


#: The injectable faults (``faults.kind``); ``none`` injects nothing.
FAULT_KINDS = (
    "none", "prediction_outlier", "prediction_nan", "frame_drop", "frame_freeze", "blur",
    "brightness", "occlusion", "stage_jump", "encoder_burst", "force_dropout", "solver_nan",
)


@dataclass
class FaultConfig:
    """Group ``faults``: one fault injected into a trial (:mod:`retnav.nav.faults`).

    Per-frame faults (``prediction_outlier``, ``prediction_nan``, ``frame_drop``, ``blur``,
    ``brightness``) hit a ``fraction`` of the periods from the onset on; episode faults
    (``frame_freeze``, ``occlusion``, ``encoder_burst``, ``force_dropout``, ``solver_nan``)
    last ``duration_s`` from the onset; ``stage_jump`` moves the eye by ``jump_mm`` within
    30 ms at the onset. The onset is drawn per trial in ``onset_s`` (s after the start).

    Attributes:
        kind: one of :data:`FAULT_KINDS`.
        fraction: share of the periods hit by a per-frame fault, in [0, 1].
        onset_s: [earliest, latest] onset, s.
        duration_s: an episode's length, s.
        outlier_mm: [min, max] size of a gross prediction error, mm.
        jump_mm: [min, max] size of a stage jump, mm.
        seed: for the onset and the faults' draws (plus the trial index).
    """

    kind: str = "none"
    fraction: float = 0.2
    onset_s: list[float] = field(default_factory=lambda: [1.0, 3.0])
    duration_s: float = 0.6
    outlier_mm: list[float] = field(default_factory=lambda: [0.2, 2.0])
    jump_mm: list[float] = field(default_factory=lambda: [0.5, 2.0])
    seed: int = 0

    def validate(self, prefix: str = "faults.") -> None:
        choice(f"{prefix}kind", self.kind, FAULT_KINDS)
        number(f"{prefix}fraction", self.fraction, 0.0, 1.0)
        interval(f"{prefix}onset_s", self.onset_s, 0.0, unit=" s")
        number(f"{prefix}duration_s", self.duration_s, 0.0, 60.0, lo_open=True)
        interval(f"{prefix}outlier_mm", self.outlier_mm, 0.0, 10.0, positive_low=True,
                 unit=" mm")
        interval(f"{prefix}jump_mm", self.jump_mm, 0.0, 3.0, positive_low=True, unit=" mm")
        integer(f"{prefix}seed", self.seed, lo=0)


@dataclass
class SensorsConfig:
    """What the loop reads through the sensor boundary (:mod:`retnav.nav.sensors`).

    Attributes:
        rcm_error_mm: [low, high] size (mm) of the RCM registration error, drawn per trial,
            in a random horizontal direction. The paper registers the incision by placing the
            tool tip there, by eye under the microscope: the default, 0.1-0.3 mm, is of the
            order of the tool's diameter and the port's size, and with the nominal sclera
            stiffness it gives a controller that trusts the registration (the paper's) the
            scleral forces the paper measured (docs/safety.md); [0, 0] = exact.
        velocity_blend: weight in [0, 1) of the held command's prediction against the
            encoder differences in the velocity estimate (:class:`VelocityEstimator`): the
            MPC's RCM constraint is sensitive to the angular velocity, and plain differences
            of the encoders' 0.2 mrad noise give 4 mrad/s.
        rcm_force_gain: per period, the fraction of the way the registered RCM point moves
            toward where the force reading puts the port (offset = force / nominal
            stiffness, perpendicular to the shaft). The default, 0.3, estimates the RCM
            point online from the FBG reading (beyond the paper: on the demanding world it
            takes force_mpc from 16 to 1.5 mN mean, docs/safety.md); 0 = the paper's
            controller, which trusts its registration.
        light_error_mm: [low, high] size (mm) of the error of the light pipe's calibrated
            tip, drawn per trial in a random direction; read only by light-aligned networks
            (``Sensors.light_px``). The pipe's tip is located once per eye, e.g. by touching
            it with the tool or by its reflex in the image: of the order of 0.5 mm.
        tip_px_error_px: [low, high] size (px) of the error of the tip's projection into
            the frame (the robot-to-camera calibration), drawn per trial in a random
            direction; read only by networks with tip-centred views (``Sensors.tip_px``).
            1-3 px is 0.025-0.075 mm at the open-sky scale, a good hand-eye calibration.
    """

    rcm_error_mm: list[float] = field(default_factory=lambda: [0.1, 0.3])
    velocity_blend: float = 0.9
    rcm_force_gain: float = 0.3
    light_error_mm: list[float] = field(default_factory=lambda: [0.2, 0.5])
    tip_px_error_px: list[float] = field(default_factory=lambda: [1.0, 3.0])

    def validate(self, prefix: str = "sensors.") -> None:
        interval(f"{prefix}rcm_error_mm", self.rcm_error_mm, 0.0, 2.0, unit=" mm")
        interval(f"{prefix}light_error_mm", self.light_error_mm, 0.0, 5.0, unit=" mm")
        interval(f"{prefix}tip_px_error_px", self.tip_px_error_px, 0.0, 50.0, unit=" px")
        number(f"{prefix}velocity_blend", self.velocity_blend, 0.0, 1.0, hi_open=True)
        number(f"{prefix}rcm_force_gain", self.rcm_force_gain, 0.0, 1.0)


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
    belief: BeliefConfig = field(default_factory=BeliefConfig)
    controller: MPCConfig = field(default_factory=navigation_controller)
    tracking: FlowConfig = field(default_factory=FlowConfig)
    sensors: SensorsConfig = field(default_factory=SensorsConfig)
    safety: SupervisorConfig = field(default_factory=SupervisorConfig)
    faults: FaultConfig = field(default_factory=FaultConfig)
    output_dir: str = "data/navigate"
    noise: bool = True
    progress: bool = True
    report: bool = True

    def validate(self) -> NavigateApp:
        self.world_config()
        self.predictor.validate()
        self.protocol.validate()
        self.geometry.validate()
        self.belief.validate()
        self._check_replan()
        self._check_controller()
        self.tracking.validate()
        self.sensors.validate()
        self.safety.validate()
        self.faults.validate()
        if not self.output_dir:
            raise ConfigError("output_dir", self.output_dir, "a folder path")
        for name in ("noise", "progress", "report"):
            boolean(name, getattr(self, name))
        return self

    def _check_replan(self) -> None:
        """``protocol.open_sky_replan`` plans again at ``geometry.refit_distance_mm``, which
        must then be set, and nearer than the scheme's one plan (its switch distance)."""
        if not self.protocol.open_sky_replan:
            return
        switch = OpenSkyConfig.switch_distance_mm  # the scheme's default; not configurable
        r = self.geometry.refit_distance_mm
        if r is None or not r < switch:
            raise ConfigError("geometry.refit_distance_mm", r,
                              f"a distance under the open-sky switch distance ({switch} mm) "
                              "with protocol.open_sky_replan=true, or set that to false")

    def _check_controller(self) -> None:
        """Refuse a ``controller.*`` value that another group owns (see
        :data:`DERIVED_CONTROLLER_FIELDS`): it would otherwise be silently replaced."""
        default = MPCConfig()
        for name, source in DERIVED_CONTROLLER_FIELDS:
            v = getattr(self.controller, name)
            if v != getattr(default, name):
                raise ConfigError(f"controller.{name}", v,
                                  f"left unset: retnav-navigate takes it from {source}")

    def controller_config(self) -> MPCConfig:
        """The controller's settings: ``controller.*`` with the control period and the
        limits from ``robot.*`` and the stop rule from ``protocol.*`` (the one source of
        truth for each). Units as :class:`MPCConfig` (s, mm/s, rad/s, mm/s^2, rad/s^2, mm).
        """
        r, pr = self.robot, self.protocol
        return replace(
            self.controller,
            control_period_s=1.0 / r.control_rate_hz,
            v_max_mm_s=r.v_max_mm_s, w_max_rad_s=r.w_max_rad_s,
            a_max_mm_s2=r.a_max_mm_s2, alpha_max_rad_s2=r.alpha_max_rad_s2,
            stop_distance_mm=pr.stop_distance_mm, use_loose_stop=pr.use_loose_stop,
            loose_stop_distance_mm=pr.loose_stop_distance_mm,
            loose_stop_xy_px=pr.loose_stop_xy_px, max_duration_s=pr.max_duration_s,
            use_chance_constraint=pr.controller in ("mpc", "open_sky"),
        )


@dataclass
class CompareApp:
    """Top-level config of ``retnav-compare`` (``configs/compare.yaml``).

    Attributes:
        runs: ``retnav-navigate`` output folders (see the module's docstring), at least one.
        labels: one label per entry of ``runs``; null = each folder's name.
        output_dir: where compare.png, compare.csv and compare.md go.
        ceiling_mm: stops higher than this (mm above the retina) are drawn at it, marked.
        title: the figure's title; null = a line naming the predictors and eye seeds.
    """

    runs: list[str] = field(default_factory=list)
    labels: list[str] | None = None
    output_dir: str = "data/compare"
    ceiling_mm: float = 0.6
    title: str | None = None

    def validate(self) -> CompareApp:
        """Check every field; raises :class:`ConfigError`."""
        if not isinstance(self.runs, list) or not self.runs:
            raise ConfigError("runs", self.runs,
                              "a list of retnav-navigate output folders, e.g. "
                              "'runs=[data/navigate/a,data/navigate/b]'")
        if self.labels is not None and len(self.labels) != len(self.runs):
            raise ConfigError("labels", self.labels,
                              f"one label per run ({len(self.runs)}), or null for the "
                              "folders' names")
        number("ceiling_mm", self.ceiling_mm, 0.0, 100.0, lo_open=True, unit=" mm")
        if not self.output_dir:
            raise ConfigError("output_dir", self.output_dir, "a folder for the comparison")
        return self


def register_configs(cs: Any) -> None:
    """Store the navigation schemas in Hydra's ConfigStore."""
    cs.store(group="predictor", name="predictor_schema", node=PredictorConfig)
    cs.store(group="controller", name="controller_schema", node=navigation_controller())
    cs.store(group="faults", name="faults_schema", node=FaultConfig)
    cs.store(name="navigate_schema", node=NavigateApp)
    cs.store(name="compare_schema", node=CompareApp)
