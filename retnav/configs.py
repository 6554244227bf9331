"""Hydra wiring: the dataclass schemas behind ``configs/`` and how entry points load them.

Each config group in ``configs/`` (eye, camera, robot, drift, sclera, ...) starts from a
schema stored here in Hydra's ConfigStore (``<group>_schema``), so a typo or a wrong type is
caught by Hydra, and every value is then checked once by the dataclasses' ``validate()``.
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf

from retnav.data.config import CollectConfig, PrepareConfig
from retnav.errors import ConfigError, RetnavError
from retnav.sim.config import (
    CameraConfig,
    DriftConfig,
    EyeConfig,
    RobotConfig,
    ScleraConfig,
    WorldConfig,
)

CONFIG_DIR = str(Path(__file__).resolve().parent.parent / "configs")


@dataclass
class TipPlacement:
    """Where ``retnav-render`` puts the tip: ``clearance_mm`` above the retina at (x, y) mm."""

    clearance_mm: float = 0.5
    x_mm: float = 0.0
    y_mm: float = 0.0

    def validate(self, prefix: str = "tip.") -> None:
        c = self.clearance_mm
        if not isinstance(c, int | float) or not -1.0 <= c <= 10.0:
            raise ConfigError(f"{prefix}clearance_mm", c, "a number of mm in [-1, 10]")
        for name in ("x_mm", "y_mm"):
            v = getattr(self, name)
            if not isinstance(v, int | float) or abs(v) > 6.0:
                raise ConfigError(f"{prefix}{name}", v, "a number of mm in [-6, 6]")


@dataclass
class WorldApp:
    """The world's groups, shared by every entry point's top-level config."""

    eye: EyeConfig = field(default_factory=EyeConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    robot: RobotConfig = field(default_factory=RobotConfig)
    drift: DriftConfig = field(default_factory=DriftConfig)
    sclera: ScleraConfig = field(default_factory=ScleraConfig)

    def world_config(self) -> WorldConfig:
        return WorldConfig(self.eye, self.camera, self.robot, self.drift, self.sclera).validate()


@dataclass
class RenderApp(WorldApp):
    """``retnav-render``: one frame (and a side view) written to ``output``."""

    tip: TipPlacement = field(default_factory=TipPlacement)
    output: str = "frame.png"
    side_view: bool = True
    noise: bool = True

    def validate(self) -> RenderApp:
        self.world_config()
        self.tip.validate()
        if not str(self.output).lower().endswith(".png"):
            raise ConfigError("output", self.output, "a path ending in .png")
        return self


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
        if self.stage not in ("collect", "prepare", "all"):
            raise ConfigError("stage", self.stage, "one of collect, prepare, all")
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
        return self


def register() -> ConfigStore:
    """Store every schema in Hydra's ConfigStore (idempotent)."""
    cs = ConfigStore.instance()
    cs.store(group="eye", name="eye_schema", node=EyeConfig)
    cs.store(group="camera", name="camera_schema", node=CameraConfig)
    cs.store(group="robot", name="robot_schema", node=RobotConfig)
    cs.store(group="drift", name="drift_schema", node=DriftConfig)
    cs.store(group="sclera", name="sclera_schema", node=ScleraConfig)
    cs.store(name="render_schema", node=RenderApp)
    cs.store(name="collect_schema", node=CollectApp)
    cs.store(name="prepare_schema", node=PrepareApp)
    from retnav.data.config import DataConfig
    from retnav.eval.evaluate import EvaluateApp
    from retnav.model.config import register_configs
    from retnav.model.train import TrainApp

    register_configs(cs)
    cs.store(group="data", name="data_schema", node=DataConfig)
    cs.store(name="train_schema", node=TrainApp)
    cs.store(name="evaluate_schema", node=EvaluateApp)
    try:  # the navigation stage registers its own groups
        from retnav.nav.config import register_configs as register_nav

        register_nav(cs)
    except ImportError:
        pass
    return cs


def to_object(cfg: DictConfig) -> Any:
    """The validated dataclass instance behind a composed config."""
    obj = OmegaConf.to_object(cfg)
    if hasattr(obj, "validate"):
        obj.validate()
    return obj


def load(config_name: str, overrides: list[str] | None = None) -> Any:
    """Compose ``configs/<config_name>.yaml`` with overrides (no Hydra run) and validate.

    For tests and notebooks: the same composition as the entry point gets.
    """
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    register()
    if GlobalHydra.instance().is_initialized():  # inside a Hydra main: same search path
        cfg = compose(config_name=config_name, overrides=overrides or [])
    else:
        with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
            cfg = compose(config_name=config_name, overrides=overrides or [])
    return to_object(cfg)


def entry_point(config_name: str) -> Callable[[Callable[[Any], Any]], Callable[[], Any]]:
    """Decorate ``fn(validated_config)`` as a Hydra main over ``configs/<config_name>.yaml``.

    Errors raised on purpose (:class:`RetnavError`) are printed as one line and exit with
    status 2, instead of a traceback.
    """
    import hydra

    def wrap(fn: Callable[[Any], Any]) -> Callable[[], Any]:
        register()

        @hydra.main(version_base="1.3", config_path=CONFIG_DIR, config_name=config_name)
        def _main(cfg: DictConfig) -> Any:
            try:
                return fn(to_object(cfg))
            except RetnavError as exc:
                print(f"error: {exc}", file=sys.stderr)
                sys.exit(2)

        @functools.wraps(fn)
        def main() -> Any:
            return _main()

        return main

    return wrap
