"""Configuration schemas of the data stage (collection, labels, training cache).

Also the top-level configs of ``retnav-collect`` (:class:`CollectApp`) and ``retnav-prepare``
(:class:`PrepareApp`); like every schema module this one imports no stage code, so loading a
config never pulls in the recorder or OpenCV.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from retnav import validate as check
from retnav.errors import ConfigError
from retnav.sim.config import WorldApp

#: How a fovea's views are oriented: as the frame, or turned so that the light falls along +u.
FOVEA_ALIGNS = ("none", "light")

# The paper's data: 12 open-sky eyes and 14 intact eyes, 150 trajectories each.
PAPER_EYES = {"open_sky": 12, "intact": 14}


@dataclass
class CollectConfig:
    """Straight-line trajectories through the RCM, recorded at ``fps`` (the paper's protocol).

    ``num_eyes=None`` takes the paper's count for the eye kind (12 open-sky, 14 intact).
    The tip starts ``start_clearance_mm`` above the retina, within ``max_lateral_mm`` of the
    goal, and moves at ``speed_mm_s`` to a hover point ``hover_mm`` above the retina. With
    probability ``descent_fraction`` the path bends ``descent_mm`` above the goal (within
    ``descent_lateral_mm`` of its vertical) into a near-vertical final descent.
    """

    num_eyes: int | None = None
    trajectories_per_eye: int = 150
    fps: float = 15.0
    speed_mm_s: list[float] = field(default_factory=lambda: [0.6, 2.0])
    start_clearance_mm: list[float] = field(default_factory=lambda: [0.6, 5.0])
    hover_mm: list[float] = field(default_factory=lambda: [0.02, 0.1])
    max_lateral_mm: float = 5.0
    descent_fraction: float = 0.0
    descent_mm: list[float] = field(default_factory=lambda: [0.3, 2.0])
    descent_lateral_mm: float = 0.2
    view_margin_px: float = 48.0
    image_format: str = "jpeg"
    jpeg_quality: int = 95
    lab_minutes_per_trajectory: float = 0.4
    workers: int = 0
    progress: bool = True

    def validate(self, prefix: str = "collect.") -> None:
        if self.num_eyes is not None:
            check.integer(f"{prefix}num_eyes", self.num_eyes, lo=1)
        check.integer(f"{prefix}trajectories_per_eye", self.trajectories_per_eye, lo=1)
        check.number(f"{prefix}fps", self.fps, 1.0, 120.0, unit=" Hz")
        check.interval(f"{prefix}speed_mm_s", self.speed_mm_s, 0.05, 10.0, unit=" mm/s")
        check.interval(f"{prefix}start_clearance_mm", self.start_clearance_mm, 0.05, 6.5,
                       unit=" mm")
        check.interval(f"{prefix}hover_mm", self.hover_mm, 0.0, 0.5, unit=" mm")
        check.number(f"{prefix}max_lateral_mm", self.max_lateral_mm, 0.0, 8.0, unit=" mm")
        check.number(f"{prefix}descent_fraction", self.descent_fraction, 0.0, 1.0)
        check.interval(f"{prefix}descent_mm", self.descent_mm, 0.05, 6.0, unit=" mm")
        check.number(f"{prefix}descent_lateral_mm", self.descent_lateral_mm, 0.0, 2.0,
                     unit=" mm")
        check.number(f"{prefix}view_margin_px", self.view_margin_px, 0.0, 200.0, unit=" px")
        check.choice(f"{prefix}image_format", self.image_format, ("jpeg", "png"))
        check.integer(f"{prefix}jpeg_quality", self.jpeg_quality, 50, 100)
        check.integer(f"{prefix}workers", self.workers, lo=0)  # 0 = all cores
        check.number(f"{prefix}lab_minutes_per_trajectory", self.lab_minutes_per_trajectory,
                     0.0, 10.0, unit=" min")
        check.boolean(f"{prefix}progress", self.progress)

    def eyes_for(self, kind: str) -> int:
        """Number of eyes to record for an eye kind."""
        return self.num_eyes if self.num_eyes is not None else PAPER_EYES[kind]


def input_spec(kind: str, size: int, factors: list[int], align: str = "none",
               tip_factors: list[int] | tuple[int, ...] = ()) -> dict[str, Any]:
    """A cache's input as its manifest records it, and as a model expects it: ``{"kind":
    "frame", "size": S}`` or ``{"kind": "fovea", "size": S, "factors": [...]}``, with
    ``"align": "light"`` for views turned so that the light falls along +u and
    ``"tip_factors": [...]`` for the tip-centred views that follow the goal's."""
    if kind == "fovea":
        spec: dict[str, Any] = {"kind": "fovea", "size": int(size),
                                "factors": [int(k) for k in factors]}
        if align != "none":
            spec["align"] = str(align)
        if len(tip_factors):
            spec["tip_factors"] = [int(k) for k in tip_factors]
        return spec
    return {"kind": "frame", "size": int(size)}


@dataclass
class PrepareConfig:
    """The training cache: the network's input per frame and binned labels.

    ``input``: ``"frame"`` stores the whole frame resized to ``image_size`` px (the paper's
    input); ``"fovea"`` stores, per frame, goal-centred views of ``image_size`` px at the
    shrink factors ``fovea_factors`` (:func:`retnav.data.transforms.fovea_views`), with the
    goal in full-frame pixels. ``fovea_align``: ``"none"`` keeps the frame's orientation;
    ``"light"`` turns each sample's views (and its label's XY) so that the direction from the
    light pipe's tip to the goal, where the shadow falls, points along +u
    (:func:`retnav.data.transforms.light_angle`; the pipe's pose comes from the recording's
    metadata, as a calibration gives it in navigation). ``far_stride``: keep every frame
    within ``far_mm`` of the goal and only every ``far_stride``-th one beyond (1 = all), so
    the last millimetres, which navigation needs, weigh more. ``fovea_tip_factors``: views
    also centred on the tip's pixel at these factors (a subset of ``fovea_factors``), after
    the goal's; the recorded tip projection is moved by a Gaussian ``tip_jitter_px`` (px, per
    sample and axis), the order of a hand-eye calibration's error, since navigation projects
    the encoders' tip with the calibrated camera. ``bins``: lower edges (mm) per axis, bin
    width (mm) and counts, the paper's defaults.
    """

    image_size: int = 128
    bin_lo_mm: list[float] = field(default_factory=lambda: [-8.54, -8.87, -7.0])
    bin_width_mm: float = 0.02
    n_bins: list[int] = field(default_factory=lambda: [854, 887, 360])
    progress: bool = True
    input: str = "frame"
    fovea_factors: list[int] = field(default_factory=lambda: [1, 2, 4])
    fovea_align: str = "none"
    far_mm: float = 3.0
    far_stride: int = 1
    cross_goals: int = 0
    cross_radius_mm: float = 2.5
    fovea_tip_factors: list[int] = field(default_factory=list)
    tip_jitter_px: float = 2.0

    def validate(self, prefix: str = "prepare.") -> None:
        check.integer(f"{prefix}image_size", self.image_size, 16, 1024)
        check.vector(f"{prefix}bin_lo_mm", self.bin_lo_mm, 3, " mm (lower edges x, y, z)")
        if len(self.n_bins) != 3:
            raise ConfigError(f"{prefix}n_bins", self.n_bins, "three positive integers")
        for i, n in enumerate(self.n_bins):
            check.integer(f"{prefix}n_bins[{i}]", n, lo=1)
        check.number(f"{prefix}bin_width_mm", self.bin_width_mm, 0.0, 1.0, lo_open=True,
                     unit=" mm")
        check.boolean(f"{prefix}progress", self.progress)
        check.choice(f"{prefix}input", self.input, ("frame", "fovea"))
        check.factors(f"{prefix}fovea_factors", self.fovea_factors)
        check.choice(f"{prefix}fovea_align", self.fovea_align, FOVEA_ALIGNS)
        if self.fovea_align != "none" and self.input != "fovea":
            raise ConfigError(f"{prefix}fovea_align", self.fovea_align,
                              "'none' unless prepare.input='fovea'")
        check.number(f"{prefix}far_mm", self.far_mm, 0.0, 20.0, lo_open=True, unit=" mm")
        check.integer(f"{prefix}far_stride", self.far_stride, lo=1)
        check.integer(f"{prefix}cross_goals", self.cross_goals, 0, 16)
        check.positive(f"{prefix}cross_radius_mm", self.cross_radius_mm, " mm")
        check.tip_factors(f"{prefix}fovea_tip_factors", self.fovea_tip_factors,
                          self.fovea_factors)
        if len(self.fovea_tip_factors) and self.input != "fovea":
            raise ConfigError(f"{prefix}fovea_tip_factors", self.fovea_tip_factors,
                              "[] unless prepare.input='fovea'")
        check.number(f"{prefix}tip_jitter_px", self.tip_jitter_px, 0.0, 50.0, unit=" px")

    def input_spec(self) -> dict[str, Any]:
        """What the cache's ``images`` hold, as recorded in its manifest."""
        return input_spec(self.input, self.image_size, self.fovea_factors, self.fovea_align,
                          self.fovea_tip_factors)

    def bin_spec(self) -> Any:
        from retnav.data.bins import BinSpec

        return BinSpec(
            tuple(float(v) for v in self.bin_lo_mm),
            float(self.bin_width_mm),
            tuple(int(n) for n in self.n_bins),
        )


@dataclass
class Augment:
    """Augmentation (off by default), drawn per sample and applied alike to all of a
    sample's views. Photometric: brightness offset (fraction of 255), contrast gain,
    per-channel colour gain (white balance), gamma (log-uniform in [1 / (1 + gamma),
    1 + gamma]) and pixel noise (std, grey levels).

    One geometric step, whose label moves with it: ``mirror``, the probability of reflecting a
    light-aligned sample across its light axis (the view's u). The reflected sample is a
    picture of another possible eye, the world reflected in the vertical plane through the
    light pipe's tip and the goal: the shadow still falls along +u and the pipe keeps its
    distance and height, the needle comes from the reflected side, view-frame Y changes
    sign and the goal's pixel is reflected about that plane's image line. Any other shift or
    flip would break the image-to-robot mapping that the label d lives in.
    """

    brightness: float = 0.0
    contrast: float = 0.0
    noise_std: float = 0.0
    color: float = 0.0
    gamma: float = 0.0
    mirror: float = 0.0

    @property
    def active(self) -> bool:
        """Whether any photometric step is on (the mirror is apart: it moves the labels)."""
        return (self.brightness > 0 or self.contrast > 0 or self.noise_std > 0
                or self.color > 0 or self.gamma > 0)


@dataclass
class DataConfig:
    """The training data: which cache, how it is split and batched."""

    cache_dir: str = "data/cache/open_sky"
    batch_size: int = 64
    num_workers: int = 0
    val_fraction: float = 0.25
    split_seed: int = 0
    holdout_eyes: list[int] = field(default_factory=list)
    augment: Augment = field(default_factory=Augment)

    def validate(self, prefix: str = "data.") -> None:
        check.integer(f"{prefix}batch_size", self.batch_size, lo=1)
        check.integer(f"{prefix}num_workers", self.num_workers, lo=0)
        check.number(f"{prefix}val_fraction", self.val_fraction, 0.0, 1.0, hi_open=True)
        check.integer(f"{prefix}split_seed", self.split_seed, lo=0)
        for i, e in enumerate(self.holdout_eyes):
            check.integer(f"{prefix}holdout_eyes[{i}]", e, lo=0)
        for name in ("brightness", "contrast", "noise_std", "color", "gamma"):
            check.nonneg(f"{prefix}augment.{name}", getattr(self.augment, name))
        check.number(f"{prefix}augment.mirror", self.augment.mirror, 0.0, 1.0)


@dataclass
class CollectApp(WorldApp):
    """``retnav-collect``: record shards (``stage=collect``), build the cache (``prepare``), or
    both (``all``). Shards go to ``output_dir/<eye kind>/eye_<seed>.mcap``; the cache to
    ``cache_dir`` (default ``output_dir/cache/<eye kind>``)."""

    collect: CollectConfig = field(default_factory=CollectConfig)
    prepare: PrepareConfig = field(default_factory=PrepareConfig)
    output_dir: str = "data/recordings"
    cache_dir: str | None = None
    stage: str = "collect"

    def validate(self) -> CollectApp:
        self.world_config()
        self.collect.validate()
        self.prepare.validate()
        check.choice("stage", self.stage, ("collect", "prepare", "all"))
        if not self.output_dir:
            raise ConfigError("output_dir", self.output_dir, "a folder path")
        return self

    @property
    def resolved_cache_dir(self) -> str:
        return self.cache_dir or str(Path(self.output_dir) / "cache" / self.eye.kind)


@dataclass
class PrepareApp:
    """``retnav-prepare input_dir=DIR output_dir=CACHE``: the training cache alone."""

    input_dir: str = "data/recordings/open_sky"
    output_dir: str = "data/cache/open_sky"
    prepare: PrepareConfig = field(default_factory=PrepareConfig)

    def validate(self) -> PrepareApp:
        self.prepare.validate()
        if not self.input_dir:
            raise ConfigError("input_dir", self.input_dir, "the folder of recordings")
        if not self.output_dir:
            raise ConfigError("output_dir", self.output_dir, "a folder path for the cache")
        return self
