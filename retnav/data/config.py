"""Configuration schemas of the data stage (collection, labels, training cache)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from retnav.errors import ConfigError

# The paper's data: 12 open-sky eyes and 14 intact eyes, 150 trajectories each.
PAPER_EYES = {"open_sky": 12, "intact": 14}


def _pair(prefix: str, name: str, v: Any, lo: float, hi: float, unit: str) -> None:
    ok = (
        isinstance(v, list | tuple)
        and len(v) == 2
        and all(isinstance(x, int | float) and math.isfinite(x) for x in v)
        and lo <= v[0] <= v[1] <= hi
    )
    if not ok:
        raise ConfigError(
            f"{prefix}{name}", v, f"[low, high] with {lo} <= low <= high <= {hi} {unit}"
        )


@dataclass
class CollectConfig:
    """Straight-line trajectories through the RCM, recorded at ``fps`` (the paper's protocol).

    ``num_eyes=None`` takes the paper's count for the eye kind (12 open-sky, 14 intact).
    The tip starts ``start_clearance_mm`` above the retina, within ``max_lateral_mm`` of the
    goal, and moves at ``speed_mm_s`` to a hover point ``hover_mm`` above the retina.
    """

    num_eyes: int | None = None
    trajectories_per_eye: int = 150
    fps: float = 15.0
    speed_mm_s: list[float] = field(default_factory=lambda: [0.6, 2.0])
    start_clearance_mm: list[float] = field(default_factory=lambda: [0.6, 5.0])
    hover_mm: list[float] = field(default_factory=lambda: [0.02, 0.1])
    max_lateral_mm: float = 5.0
    view_margin_px: float = 48.0
    image_format: str = "jpeg"
    jpeg_quality: int = 95
    lab_minutes_per_trajectory: float = 0.4
    workers: int = 0
    progress: bool = True

    def validate(self, prefix: str = "collect.") -> None:
        if self.num_eyes is not None and (not isinstance(self.num_eyes, int) or self.num_eyes < 1):
            raise ConfigError(f"{prefix}num_eyes", self.num_eyes, "a positive integer or null")
        t = self.trajectories_per_eye
        if not isinstance(t, int) or t < 1:
            raise ConfigError(f"{prefix}trajectories_per_eye", t, "a positive integer")
        if not isinstance(self.fps, int | float) or not 1.0 <= self.fps <= 120.0:
            raise ConfigError(f"{prefix}fps", self.fps, "a frame rate in [1, 120] Hz")
        _pair(prefix, "speed_mm_s", self.speed_mm_s, 0.05, 10.0, "mm/s")
        _pair(prefix, "start_clearance_mm", self.start_clearance_mm, 0.05, 6.5, "mm")
        _pair(prefix, "hover_mm", self.hover_mm, 0.0, 0.5, "mm")
        if (
            not isinstance(self.max_lateral_mm, int | float)
            or not 0.0 <= self.max_lateral_mm <= 8.0
        ):
            raise ConfigError(
                f"{prefix}max_lateral_mm", self.max_lateral_mm, "a number in [0, 8] mm"
            )
        if not isinstance(self.view_margin_px, int | float) or not 0 <= self.view_margin_px <= 200:
            raise ConfigError(f"{prefix}view_margin_px", self.view_margin_px, "[0, 200] px")
        if self.image_format not in ("jpeg", "png"):
            raise ConfigError(f"{prefix}image_format", self.image_format, "'jpeg' or 'png'")
        if not isinstance(self.jpeg_quality, int) or not 50 <= self.jpeg_quality <= 100:
            raise ConfigError(f"{prefix}jpeg_quality", self.jpeg_quality, "an integer in [50, 100]")
        if not isinstance(self.workers, int) or self.workers < 0:
            raise ConfigError(
                f"{prefix}workers", self.workers, "0 (all cores) or a positive integer"
            )
        m = self.lab_minutes_per_trajectory
        if not isinstance(m, int | float) or not 0.0 <= m <= 10.0:
            raise ConfigError(f"{prefix}lab_minutes_per_trajectory", m, "a number in [0, 10] min")

    def eyes_for(self, kind: str) -> int:
        """Number of eyes to record for an eye kind."""
        return self.num_eyes if self.num_eyes is not None else PAPER_EYES[kind]


@dataclass
class PrepareConfig:
    """The training cache: the network's input per frame and binned labels.

    ``input``: ``"frame"`` stores the whole frame resized to ``image_size`` px (the paper's
    input); ``"fovea"`` stores, per frame, goal-centred views of ``image_size`` px at the
    shrink factors ``fovea_factors`` (:func:`retnav.data.transforms.fovea_views`), with the
    goal in full-frame pixels. ``far_stride``: keep every frame within ``far_mm`` of the goal
    and only every ``far_stride``-th one beyond (1 = all), so the last millimetres, which
    navigation needs, weigh more. ``bins``: lower edges (mm) per axis, bin width (mm) and
    counts, the paper's defaults.
    """

    image_size: int = 128
    bin_lo_mm: list[float] = field(default_factory=lambda: [-8.54, -8.87, -7.0])
    bin_width_mm: float = 0.02
    n_bins: list[int] = field(default_factory=lambda: [854, 887, 360])
    progress: bool = True
    input: str = "frame"
    fovea_factors: list[int] = field(default_factory=lambda: [1, 2, 4])
    far_mm: float = 3.0
    far_stride: int = 1

    def validate(self, prefix: str = "prepare.") -> None:
        if not isinstance(self.image_size, int) or not 16 <= self.image_size <= 1024:
            raise ConfigError(f"{prefix}image_size", self.image_size, "an integer in [16, 1024] px")
        if len(self.bin_lo_mm) != 3:
            raise ConfigError(
                f"{prefix}bin_lo_mm", self.bin_lo_mm, "three lower edges [x, y, z] mm"
            )
        if len(self.n_bins) != 3 or not all(isinstance(n, int) and n > 0 for n in self.n_bins):
            raise ConfigError(f"{prefix}n_bins", self.n_bins, "three positive integers")
        if not isinstance(self.bin_width_mm, int | float) or not 0 < self.bin_width_mm <= 1.0:
            raise ConfigError(f"{prefix}bin_width_mm", self.bin_width_mm, "a width in (0, 1] mm")
        if self.input not in ("frame", "fovea"):
            raise ConfigError(f"{prefix}input", self.input, "'frame' or 'fovea'")
        f = list(self.fovea_factors)
        if not f or not all(isinstance(k, int) and not isinstance(k, bool) and 1 <= k <= 16
                            for k in f) or f != sorted(set(f)):
            raise ConfigError(f"{prefix}fovea_factors", self.fovea_factors,
                              "increasing distinct integers in [1, 16], e.g. [1, 2, 4]")
        if not isinstance(self.far_mm, int | float) or not 0 < self.far_mm <= 20:
            raise ConfigError(f"{prefix}far_mm", self.far_mm, "a distance in (0, 20] mm")
        if isinstance(self.far_stride, bool) or not isinstance(self.far_stride, int) or (
            self.far_stride < 1
        ):
            raise ConfigError(f"{prefix}far_stride", self.far_stride, "an integer >= 1")

    def input_spec(self) -> dict[str, Any]:
        """What the cache's ``images`` hold, as recorded in its manifest."""
        if self.input == "fovea":
            return {"kind": "fovea", "size": self.image_size,
                    "factors": [int(k) for k in self.fovea_factors]}
        return {"kind": "frame", "size": self.image_size}

    def bin_spec(self) -> Any:
        from retnav.data.bins import BinSpec

        return BinSpec(
            tuple(float(v) for v in self.bin_lo_mm),
            float(self.bin_width_mm),
            tuple(int(n) for n in self.n_bins),
        )


@dataclass
class Augment:
    """Photometric augmentation (off by default), drawn per sample and applied alike to all
    of a sample's views: brightness offset (fraction of 255), contrast gain, per-channel colour
    gain (white balance), gamma (log-uniform in [1 / (1 + gamma), 1 + gamma]) and pixel noise
    (std, grey levels). Nothing geometric: a shift or flip would break the image-to-robot
    mapping that the label d lives in.
    """

    brightness: float = 0.0
    contrast: float = 0.0
    noise_std: float = 0.0
    color: float = 0.0
    gamma: float = 0.0

    @property
    def active(self) -> bool:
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
        if not isinstance(self.batch_size, int) or self.batch_size < 1:
            raise ConfigError(f"{prefix}batch_size", self.batch_size, "a positive integer")
        if not isinstance(self.num_workers, int) or self.num_workers < 0:
            raise ConfigError(f"{prefix}num_workers", self.num_workers, "an integer >= 0")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ConfigError(f"{prefix}val_fraction", self.val_fraction, "a fraction in [0, 1)")
