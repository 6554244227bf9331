"""Configuration schemas of the simulated world.

Each dataclass backs one Hydra config group (``configs/eye``, ``configs/camera``, ...) and has a
``validate(prefix)`` that checks every value once, early, raising :class:`ConfigError` with the
dotted field name, the value and what would be valid.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from retnav import validate as check
from retnav.errors import ConfigError
from retnav.validate import spec

EYE_KINDS = ("open_sky", "intact")
DRIFT_KINDS = ("none", "random", "jumps", "custom")


@dataclass
class LightConfig:
    """The light pipe: a small disc source inside the eye, fixed in the eye frame.

    ``position_mm`` is in the eye frame (origin at the posterior pole, z up); the light points at
    ``target_mm``. Its aperture radius sets the penumbra of the needle's shadow.

    Per-eye pose: where ``position_mm`` (or ``target_mm``) is null, it is drawn from the eye's
    seed (:func:`retnav.sim.variation.resolve_eye`): the pipe's tip at an azimuth in
    ``azimuth_deg`` about the eye's z axis (0 = robot +x, the right of the image; 90 = +y),
    ``radius_mm`` from the axis and ``height_mm`` above the posterior pole, aimed at a point
    drawn uniformly within ``aim_radius_mm`` of the pole. The defaults of ``configs/eye/*.yaml``
    span the poses a surgeon uses for a chandelier or hand-held pipe through the pars plana
    (tip 4.5-7 mm off axis, 6-9 mm above the retina, on the side opposite the tool).
    """

    position_mm: list[float] | None = field(default_factory=lambda: [6.0, 0.5, 7.5])
    target_mm: list[float] | None = field(default_factory=lambda: [0.0, 0.0, 0.0])
    aperture_radius_mm: float = 0.2
    intensity: float = 1.0
    cone_half_angle_deg: float = 35.0
    ambient: float = 0.25
    azimuth_deg: list[float] = field(default_factory=lambda: [-35.0, 35.0])
    radius_mm: list[float] = field(default_factory=lambda: [4.5, 7.0])
    height_mm: list[float] = field(default_factory=lambda: [6.0, 9.0])
    aim_radius_mm: float = 1.0

    def validate(self, prefix: str = "eye.light.") -> None:
        if self.position_mm is not None:
            check.vector(f"{prefix}position_mm", self.position_mm, 3,
                         " mm (or null: drawn per seed)")
        if self.target_mm is not None:
            check.vector(f"{prefix}target_mm", self.target_mm, 3, " mm (or null: drawn per seed)")
        check.positive(f"{prefix}aperture_radius_mm", self.aperture_radius_mm, " mm")
        check.nonneg(f"{prefix}intensity", self.intensity)
        check.number(f"{prefix}cone_half_angle_deg", self.cone_half_angle_deg,
                     1.0, 89.0, unit=" deg")
        check.number(f"{prefix}ambient", self.ambient, 0.0, 1.0)
        check.interval(f"{prefix}azimuth_deg", self.azimuth_deg, -360.0, 360.0, unit=" deg")
        check.interval(f"{prefix}radius_mm", self.radius_mm, 0.0, 10.0, unit=" mm")
        check.interval(f"{prefix}height_mm", self.height_mm, 1.0, 20.0, positive_low=True,
                       unit=" mm")
        check.number(f"{prefix}aim_radius_mm", self.aim_radius_mm, 0.0, 5.0, unit=" mm")


@dataclass
class AppearanceVariation:
    """Per-eye appearance drawn from the seed (:func:`retnav.sim.variation.resolve_eye`).

    Each entry is a [low, high] range a factor or offset is drawn from uniformly; [1, 1]
    (offsets [0, 0]) switches it off, which is the dataclass default so that code-built eyes
    stay as configured; ``configs/eye/*.yaml`` turn the variation on.

    brightness: factor on the light pipe's intensity. vessel_contrast: factor on the vessels'
    colour difference from the background. pigment: factor on the choroid's albedo (darker or
    lighter fundus). haze: added to ``optics.haze``. magnification: factor on the microscope's
    magnification (divides ``optics.mm_per_px``).
    """

    brightness: list[float] = field(default_factory=lambda: [1.0, 1.0])
    vessel_contrast: list[float] = field(default_factory=lambda: [1.0, 1.0])
    pigment: list[float] = field(default_factory=lambda: [1.0, 1.0])
    haze: list[float] = field(default_factory=lambda: [0.0, 0.0])
    magnification: list[float] = field(default_factory=lambda: [1.0, 1.0])

    def validate(self, prefix: str = "eye.variation.") -> None:
        check.interval(prefix + "brightness", self.brightness, 0.2, 3.0)
        check.interval(prefix + "vessel_contrast", self.vessel_contrast, 0.0, 3.0)
        check.interval(prefix + "pigment", self.pigment, 0.2, 2.0)
        check.interval(prefix + "haze", self.haze, 0.0, 0.5)
        check.interval(prefix + "magnification", self.magnification, 0.8, 1.25)


@dataclass
class OpticsConfig:
    """What lies between the retina and the camera: open sky (nothing) or cornea + lens.

    Haze and blur grow linearly with the minutes since preparation, as the cornea clouds.
    """

    mm_per_px: float = 0.025
    k1: float = 0.0
    k2: float = 0.0
    haze: float = 0.0
    haze_per_min: float = 0.0
    blur_px: float = 0.0
    blur_px_per_min: float = 0.0
    contrast: float = 1.0
    floaters: int = 0
    vignette_radius: float = 0.0  # fraction of the image diagonal; 0 = none
    minutes_since_preparation: float = 0.0

    def validate(self, prefix: str = "eye.optics.") -> None:
        check.positive(f"{prefix}mm_per_px", self.mm_per_px, " mm/px")
        check.number(f"{prefix}k1", self.k1, -0.5, 0.5)
        check.number(f"{prefix}k2", self.k2, -0.5, 0.5)
        check.number(f"{prefix}haze", self.haze, 0.0, 0.9)
        check.nonneg(f"{prefix}haze_per_min", self.haze_per_min, " per min")
        check.nonneg(f"{prefix}blur_px", self.blur_px, " px")
        check.nonneg(f"{prefix}blur_px_per_min", self.blur_px_per_min, " px per min")
        check.number(f"{prefix}contrast", self.contrast, 0.05, 1.0)
        check.integer(f"{prefix}floaters", self.floaters, lo=0)
        check.number(f"{prefix}vignette_radius", self.vignette_radius, 0.0, 2.0)
        check.nonneg(f"{prefix}minutes_since_preparation", self.minutes_since_preparation, " min")

    def haze_at(self, minutes: float) -> float:
        """Haze fraction in [0, 0.9] after ``minutes`` since preparation."""
        return min(0.9, self.haze + self.haze_per_min * minutes)

    def blur_at(self, minutes: float) -> float:
        """Corneal blur (Gaussian sigma, px) after ``minutes`` since preparation."""
        return self.blur_px + self.blur_px_per_min * minutes


@dataclass
class EyeConfig:
    """A procedural porcine eye, drawn from ``seed``.

    Eye frame: origin at the lowest point of the untilted retinal bowl (the posterior pole),
    z up toward the microscope. Lengths in mm, angles in degrees.
    """

    kind: str = "open_sky"
    seed: int = 0
    axial_length_mm: float = 24.0
    semi_axes_mm: list[float] = field(default_factory=lambda: [10.5, 12.5])
    tilt_max_deg: float = 4.0
    n_bumps: int = 14
    n_folds: int = 3
    bump_height_mm: float = 0.1
    bump_width_mm: list[float] = field(default_factory=lambda: [0.5, 3.0])
    vessel_width_mm: list[float] = field(default_factory=lambda: [0.05, 0.3])
    disc_offset_mm: list[float] = field(default_factory=lambda: [-3.5, 2.5])
    disc_radius_mm: float = 0.9
    limbus_radius_mm: float = 6.5
    incision_behind_limbus_mm: float = 3.5
    incision_azimuth_deg: float = -100.0
    texture_mm_per_px: float = 0.0125
    extent_mm: list[float] = field(default_factory=lambda: [10.5, 8.5])
    light: LightConfig = field(default_factory=LightConfig)
    optics: OpticsConfig = field(default_factory=OpticsConfig)
    variation: AppearanceVariation = field(default_factory=AppearanceVariation)

    def validate(self, prefix: str = "eye.") -> None:
        check.choice(f"{prefix}kind", self.kind, EYE_KINDS)
        check.integer(f"{prefix}seed", self.seed, lo=0)
        check.number(f"{prefix}axial_length_mm", self.axial_length_mm, 15.0, 35.0, unit=" mm")
        check.interval(f"{prefix}semi_axes_mm", self.semi_axes_mm, 5.0, 20.0, unit=" mm")
        check.number(f"{prefix}tilt_max_deg", self.tilt_max_deg, 0.0, 20.0, unit=" deg")
        for name in ("n_bumps", "n_folds"):
            check.integer(f"{prefix}{name}", getattr(self, name), lo=0)
        check.number(f"{prefix}bump_height_mm", self.bump_height_mm, 0.0, 0.5, unit=" mm")
        check.interval(f"{prefix}bump_width_mm", self.bump_width_mm, positive_low=True, unit=" mm")
        check.interval(f"{prefix}vessel_width_mm", self.vessel_width_mm,
                       positive_low=True, unit=" mm")
        check.interval(f"{prefix}disc_offset_mm", self.disc_offset_mm, unit=" mm")
        check.positive(f"{prefix}disc_radius_mm", self.disc_radius_mm, " mm")
        check.number(f"{prefix}limbus_radius_mm", self.limbus_radius_mm, 3.0, 9.0, unit=" mm")
        check.number(f"{prefix}incision_behind_limbus_mm", self.incision_behind_limbus_mm, 1.0, 8.0)
        check.number(f"{prefix}incision_azimuth_deg", self.incision_azimuth_deg, -360.0, 360.0)
        check.number(f"{prefix}texture_mm_per_px", self.texture_mm_per_px,
                     0.002, 0.05, unit=" mm/px")
        ext = check.vector(f"{prefix}extent_mm", self.extent_mm, 2, " mm (half-widths x, y)")
        for i, e in enumerate(ext):
            check.number(f"{prefix}extent_mm[{i}]", e, 2.0, 12.0, unit=" mm")
        self.light.validate(prefix + "light.")
        self.optics.validate(prefix + "optics.")
        self.variation.validate(prefix + "variation.")


@dataclass
class CameraConfig:
    """The fixed top-down microscope camera (robot frame, looking along -z).

    ``height_mm`` is the camera centre's height above the robot origin; magnification comes from
    the eye kind's optics (``eye.optics.mm_per_px`` at z = 0).
    """

    width: int = spec(640, check.integer, 32, 4096)
    height: int = spec(480, check.integer, 32, 4096)
    height_mm: float = spec(150.0, check.number, 30.0, 1000.0, unit=" mm")
    focus_z_mm: float = spec(0.0, check.number, -10.0, 20.0, unit=" mm")
    dof_blur_px_per_mm: float = spec(0.6, check.nonneg, " px/mm")
    noise_std: float = spec(1.5, check.number, 0.0, 30.0, unit=" DN")
    exposure: float = spec(1.3, check.number, 0.1, 4.0)
    noise_bank: int = spec(12, check.integer, 1, 64)
    # A background built for an eye offset is reused, resampled, for offsets within this
    # (mm, each axis) of it, as the eye turns under load or drifts: 0.05 mm matches a rebuild
    # to < 1 DN mean (p99 <= 8 DN, the sensor noise 1.5) and halves a drifting period's
    # rendering; 0 = rebuilt for every new offset (retnav/sim/render.py).
    background_reuse_mm: float = spec(0.05, check.number, 0.0, 0.2,
                                      unit=" mm (0 = rebuild for every offset)")

    def validate(self, prefix: str = "camera.") -> None:
        check.check_fields(self, prefix)


@dataclass
class RobotConfig:
    """SHER-like tool-tip robot: limits, integration rate, encoder noise, the tool's mount.

    ``mount_preload_mN``: the tool sits in a preloaded, spring-centred mount (beyond the
    paper, whose tool is clamped rigidly). Below the preload across the shaft it is rigid;
    above it the tool gives way toward the port against ``mount_stiffness_mN_per_mm``, up to
    ``mount_travel_mm`` (then a hard stop), and springs back when the load falls. A jump of
    the eye faster than any robot can follow then loads the sclera with at most the preload
    plus the spring's share, not k x the jump. Null: a rigid mount.
    """

    # limits (the MPC's and the safety supervisor's, one source)
    v_max_mm_s: float = spec(3.0, check.positive, " mm/s")
    w_max_rad_s: float = spec(0.3, check.positive, " rad/s")
    a_max_mm_s2: float = spec(10.0, check.positive, " mm/s^2")
    alpha_max_rad_s2: float = spec(1.0, check.positive, " rad/s^2")
    # rates: the world's sub-steps and the camera / control period
    sim_rate_hz: float = spec(1000.0, check.number, 1000.0, 100000.0, unit=" Hz (>= 1 kHz)")
    control_rate_hz: float = spec(15.0, check.number, 1.0, unit=" Hz")  # <= sim_rate_hz
    # the encoders, read by the loop through retnav.nav.sensors
    encoder_noise_mm: float = spec(0.001, check.nonneg, " mm")
    encoder_noise_rad: float = spec(0.0002, check.nonneg, " rad")
    # the tool
    needle_radius_mm: float = spec(0.05, check.number, 0.005, 0.5, unit=" mm")
    bevel_length_mm: float = spec(0.25, check.number, 0.0, 2.0, unit=" mm")
    # the tool's mount on the robot (retnav.sim.sclera.ToolMount): rigid below the preload,
    # then a soft spring across the shaft; null = a rigid mount (the paper's)
    mount_preload_mN: float | None = spec(90.0, check.optional, check.positive,
                                          " mN (or null: a rigid mount)")
    mount_stiffness_mN_per_mm: float = spec(5.0, check.nonneg, " mN/mm")
    mount_travel_mm: float = spec(3.0, check.positive, " mm")

    def validate(self, prefix: str = "robot.") -> None:
        check.check_fields(self, prefix)
        check.number(f"{prefix}control_rate_hz", self.control_rate_hz,
                     1.0, self.sim_rate_hz, unit=" Hz (at most robot.sim_rate_hz)")


@dataclass
class DriftConfig:
    """Head drift through the XYZ stage under the eye (moves in x and y, robot frame).

    ``random``: ``n_moves`` moves to targets drawn uniformly in +-``amplitude_mm`` per axis, each a
    minimum-jerk move of ``move_duration_s``, starting at random times in ``window_s``.
    ``jumps``: ``n_moves`` sudden, saccade-like jumps of exactly ``amplitude_mm`` in random
    directions (``move_duration_s`` short, e.g. [0.03, 0.06] s: within a camera frame), at
    least 1 s apart (the k-th start is drawn in ``window_s`` and delayed by k s).
    ``custom``: ``waypoints`` = [[t_start_s, x_mm, y_mm], ...], one move per waypoint.
    """

    kind: str = "none"
    amplitude_mm: float = 0.25
    n_moves: int = 1
    move_duration_s: list[float] = field(default_factory=lambda: [0.6, 1.5])
    window_s: list[float] = field(default_factory=lambda: [1.0, 4.0])
    waypoints: list[list[float]] = field(default_factory=list)
    seed: int = 0

    def validate(self, prefix: str = "drift.") -> None:
        check.choice(f"{prefix}kind", self.kind, DRIFT_KINDS)
        check.number(f"{prefix}amplitude_mm", self.amplitude_mm, 0.0, 3.0, unit=" mm")
        check.integer(f"{prefix}n_moves", self.n_moves, 0, 100)
        check.interval(f"{prefix}move_duration_s", self.move_duration_s,
                       positive_low=True, unit=" s")
        check.interval(f"{prefix}window_s", self.window_s, unit=" s")
        for i, wp in enumerate(self.waypoints):
            check.vector(f"{prefix}waypoints[{i}]", wp, 3, " [t_start_s, x_mm, y_mm]")
        if self.kind == "custom" and not self.waypoints:
            raise ConfigError(f"{prefix}waypoints", self.waypoints, "at least one waypoint")


@dataclass
class ScleraConfig:
    """The sclera at the incision, the trocar, and the eye that turns under their load.

    The port is a spring-damper on the shaft's offset from it (``stiffness_mN_per_mm``,
    ``damping_mN_s_per_mm``): 100 mN/mm puts the paper's figures in range, since the 115 mN
    safe limit is then a 1.15 mm lateral displacement of the port, and a registration error of
    the RCM point of 0.1-0.3 mm (``sensors.rcm_error_mm``, the paper's registration by eye)
    gives a controller that trusts it the paper's 12-22 mN (docs/safety.md).

    The trocar's valve grips the shaft: sliding through it costs ``trocar_friction_mN`` plus
    ``trocar_friction_coeff`` x the lateral force (Coulomb, smoothed over
    ``friction_velocity_mm_s``). The tool's FBG reads only the lateral force, so the friction
    is felt by the eye, not by the sensor.

    The eye turns about its centre under the port's load (lateral force and friction) with
    rotational stiffness ``eye_rot_stiffness_mN_mm_per_rad`` and time constant
    ``eye_time_constant_s`` (0 = a rigid eye): the port gives way (the sclera's load falls)
    and the retina under the tool moves. The default, 1e5 mN mm/rad, is an eye held in a
    holder as in the paper's ex vivo set-up: 20 mN at the port (11 mm from the centre) turns it
    by about 0.13 deg, which moves the retina at the pole by about 0.03 mm. These three are
    stated assumptions, not measured values (no porcine figures were found; docs/safety.md).
    """

    stiffness_mN_per_mm: float = 100.0
    damping_mN_s_per_mm: float = 2.0
    noise_mN: float = 0.5
    safe_limit_mN: float = 115.0
    trocar_friction_mN: float = 10.0
    trocar_friction_coeff: float = 0.2
    friction_velocity_mm_s: float = 0.2
    eye_rot_stiffness_mN_mm_per_rad: float = 1.0e5
    eye_time_constant_s: float = 0.1

    def validate(self, prefix: str = "sclera.") -> None:
        check.positive(f"{prefix}stiffness_mN_per_mm", self.stiffness_mN_per_mm, " mN/mm")
        check.nonneg(f"{prefix}damping_mN_s_per_mm", self.damping_mN_s_per_mm, " mN s/mm")
        check.nonneg(f"{prefix}noise_mN", self.noise_mN, " mN")
        check.positive(f"{prefix}safe_limit_mN", self.safe_limit_mN, " mN")
        check.nonneg(f"{prefix}trocar_friction_mN", self.trocar_friction_mN, " mN")
        check.number(f"{prefix}trocar_friction_coeff", self.trocar_friction_coeff, 0.0, 2.0)
        check.positive(f"{prefix}friction_velocity_mm_s", self.friction_velocity_mm_s, " mm/s")
        check.nonneg(f"{prefix}eye_rot_stiffness_mN_mm_per_rad",
                     self.eye_rot_stiffness_mN_mm_per_rad, " mN mm/rad (0 = a rigid eye)")
        check.nonneg(f"{prefix}eye_time_constant_s", self.eye_time_constant_s, " s")


@dataclass
class WorldConfig:
    """Everything the :class:`retnav.sim.world.World` is built from."""

    eye: EyeConfig = field(default_factory=EyeConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    robot: RobotConfig = field(default_factory=RobotConfig)
    drift: DriftConfig = field(default_factory=DriftConfig)
    sclera: ScleraConfig = field(default_factory=ScleraConfig)

    def validate(self) -> WorldConfig:
        self.eye.validate()
        self.camera.validate()
        self.robot.validate()
        self.drift.validate()
        self.sclera.validate()
        return self


def intact_eye_config(**overrides: Any) -> EyeConfig:
    """The defaults of ``configs/eye/intact.yaml`` as a dataclass (for code and tests)."""
    cfg = EyeConfig(
        kind="intact",
        incision_azimuth_deg=-80.0,
        light=LightConfig(
            position_mm=[-6.0, 0.5, 7.5], intensity=1.6, ambient=0.12, azimuth_deg=[145.0, 215.0]
        ),
        optics=OpticsConfig(
            mm_per_px=0.022,
            k1=-0.12,
            k2=0.02,
            haze=0.10,
            haze_per_min=0.004,
            blur_px=0.7,
            blur_px_per_min=0.02,
            contrast=0.8,
            floaters=7,
            vignette_radius=0.62,
            minutes_since_preparation=20.0,
        ),
    )
    for k, v in overrides.items():
        setattr(cfg, k, v)
    return cfg


@dataclass
class TipPlacement:
    """Where ``retnav-render`` puts the tip: ``clearance_mm`` above the retina at (x, y) mm
    (robot frame)."""

    clearance_mm: float = 0.5
    x_mm: float = 0.0
    y_mm: float = 0.0

    def validate(self, prefix: str = "tip.") -> None:
        check.number(f"{prefix}clearance_mm", self.clearance_mm, -1.0, 10.0, unit=" mm")
        for name in ("x_mm", "y_mm"):
            check.number(f"{prefix}{name}", getattr(self, name), -6.0, 6.0, unit=" mm")


@dataclass
class WorldApp:
    """The world's groups, shared by every entry point's top-level config."""

    eye: EyeConfig = field(default_factory=EyeConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    robot: RobotConfig = field(default_factory=RobotConfig)
    drift: DriftConfig = field(default_factory=DriftConfig)
    sclera: ScleraConfig = field(default_factory=ScleraConfig)

    def world_config(self) -> WorldConfig:
        """The validated :class:`WorldConfig` of these groups."""
        return WorldConfig(self.eye, self.camera, self.robot, self.drift, self.sclera).validate()


@dataclass
class RenderApp(WorldApp):
    """``retnav-render``: one frame (and a side view) written to ``output`` (a .png path)."""

    tip: TipPlacement = field(default_factory=TipPlacement)
    output: str = "frame.png"
    side_view: bool = True
    noise: bool = True

    def validate(self) -> RenderApp:
        self.world_config()
        self.tip.validate()
        if not str(self.output).lower().endswith(".png"):
            raise ConfigError("output", self.output, "a path ending in .png")
        check.boolean("side_view", self.side_view)
        check.boolean("noise", self.noise)
        return self
