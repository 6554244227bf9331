"""Hydra wiring: the dataclass schemas behind ``configs/`` and how entry points load them.

Each config group in ``configs/`` (eye, camera, robot, drift, sclera, ...) starts from a
schema stored in Hydra's ConfigStore (``<group>_schema``), so a typo or a wrong type is
caught by Hydra, and every value is then checked once by the dataclasses' ``validate()``.

The schemas live in leaf modules beside the stage they configure (``sim/config.py``,
``data/config.py``, ``model/config.py``, ``eval/config.py``, ``tracking/config.py``,
``nav/config.py``); none imports stage code, and this module imports all of them at module
level and registers them unconditionally, so a broken schema fails at import, by name.
"""

from __future__ import annotations

import functools
import logging
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf

from retnav import runinfo
from retnav.data.config import CollectApp, DataConfig, PrepareApp
from retnav.errors import ConfigError, RetnavError
from retnav.eval.config import EvaluateApp
from retnav.model.config import QuantizeApp, TrainApp
from retnav.model.config import register_configs as register_model
from retnav.nav import config as nav_config
from retnav.sim.config import (
    CameraConfig,
    DriftConfig,
    EyeConfig,
    RenderApp,
    RobotConfig,
    ScleraConfig,
    TipPlacement,
    WorldApp,
)
from retnav.tracking.config import FlowConfig

CONFIG_DIR = str(Path(__file__).resolve().parent.parent / "configs")

__all__ = [
    "CONFIG_DIR", "CollectApp", "EvaluateApp", "FlowConfig", "PrepareApp", "RenderApp",
    "QuantizeApp", "TipPlacement", "TrainApp", "WorldApp", "entry_point", "load", "register",
    "to_object",
]

QUIET_FLAGS = ("-q", "--quiet")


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
    register_model(cs)
    cs.store(group="data", name="data_schema", node=DataConfig)
    cs.store(name="train_schema", node=TrainApp)
    cs.store(name="evaluate_schema", node=EvaluateApp)
    cs.store(name="quantize_schema", node=QuantizeApp)
    nav_config.register_configs(cs)
    return cs


def _refuse_unknown_keys(node: Any, prefix: str = "") -> None:
    """A ``+key=value`` override force-adds a key that the schema does not have, and
    ``OmegaConf.to_object`` would drop it without a word: refuse it, naming the key."""
    import dataclasses

    if not isinstance(node, DictConfig):
        return
    typ = OmegaConf.get_type(node)
    if typ is not None and dataclasses.is_dataclass(typ):
        known = {f.name for f in dataclasses.fields(typ)}
        for key in node.keys():
            if key not in known:
                raise ConfigError(f"{prefix}{key}", node[key] if not OmegaConf.is_missing(
                    node, key) else None, f"a setting {prefix.rstrip('.') or 'the config'} has "
                    f"({', '.join(sorted(known))})")
    for key in node.keys():
        if not OmegaConf.is_missing(node, key):
            _refuse_unknown_keys(node._get_node(key), f"{prefix}{key}.")


def to_object(cfg: DictConfig) -> Any:
    """The validated dataclass instance behind a composed config (unknown keys refused)."""
    _refuse_unknown_keys(cfg)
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


def _pop_quiet(argv: list[str]) -> bool:
    """Remove ``-q``/``--quiet`` from ``argv`` (Hydra would refuse them); True if present."""
    quiet = any(a in QUIET_FLAGS for a in argv[1:])
    argv[1:] = [a for a in argv[1:] if a not in QUIET_FLAGS]
    return quiet


def entry_point(config_name: str) -> Callable[[Callable[[Any], Any]], Callable[[], Any]]:
    """Decorate ``fn(validated_config)`` as a Hydra main over ``configs/<config_name>.yaml``.

    Logging follows Hydra's conventions: INFO and above on stderr by default
    (``hydra/job_logging=retnav``), ``hydra.verbose=true`` (or ``=[retnav.model]``) for
    DEBUG, and ``-q``/``--quiet`` for warnings and errors only. Errors raised on purpose
    (:class:`RetnavError`) are printed as one line and exit with status 2, not a traceback.
    """
    import hydra

    def wrap(fn: Callable[[Any], Any]) -> Callable[[], Any]:
        register()
        quiet = {"on": False}

        @hydra.main(version_base="1.3", config_path=CONFIG_DIR, config_name=config_name)
        def _main(cfg: DictConfig) -> Any:
            if quiet["on"]:  # after Hydra configured logging, so this wins
                logging.getLogger().setLevel(logging.WARNING)
            try:
                return fn(to_object(cfg))
            except RetnavError as exc:
                print(f"error: {exc}", file=sys.stderr)
                sys.exit(2)

        @functools.wraps(fn)
        def main() -> Any:
            runinfo.mark_start()
            quiet["on"] = _pop_quiet(sys.argv)
            return _main()

        return main

    return wrap
