"""Training: ``retnav-train`` / ``train.py``, a Hydra main over ``configs/train.yaml``.

    retnav-train data.cache_dir=data/cache/open_sky trainer.max_epochs=30 model.input_size=224
    retnav-train +experiment=cpu_small            # the CPU recipe (README)
    retnav-train trainer=gpu trainer.devices=4 trainer.strategy=ddp   # no code change

Writes, under ``output_dir``: ``checkpoints/`` (best by ``monitor``, ``last.ckpt`` at each
epoch end and ``step.ckpt`` every ``checkpoint_every_n_steps``, so a killed run loses little
and ``resume=auto`` picks up from the newest), ``logs/metrics.csv`` (CSV logger), ``tb/``
(TensorBoard), ``artifact/`` (the exported model, :mod:`retnav.model.export`) and
``train_summary.json``. With ``evaluate=true`` the evaluation report
(:mod:`retnav.eval`) is written to ``output_dir/eval`` and its tables into the artifact.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field
from datetime import timedelta
from pathlib import Path
from typing import Any

from retnav.atomic import atomic_write_text
from retnav.data.config import DataConfig
from retnav.errors import ConfigError, DataError
from retnav.model.config import ModelConfig, TrainerConfig


@dataclass
class TrainApp:
    """Top-level config of ``retnav-train`` (``configs/train.yaml``).

    Attributes:
        model, trainer, data: the config groups of the same names.
        output_dir: the run folder (checkpoints, logs, artifact, evaluation).
        seed: ``lightning.seed_everything`` seed (weights, shuffling, workers).
        resume: ``null`` (start fresh), ``auto`` (the newest checkpoint in
            ``output_dir/checkpoints`` if there is one) or a checkpoint path.
        monitor: validation metric that selects the best checkpoint (lower is better).
        checkpoint_every_n_steps: period of the rolling ``step.ckpt`` (0 = off).
        max_time_min: wall-clock budget of ``fit`` in minutes (null = none); training stops
            cleanly when it is spent, and the best checkpoint so far is exported.
        export: export the best checkpoint to ``output_dir/artifact``.
        export_formats: subset of ``torchscript``, ``onnx``.
        evaluate: evaluate the artifact on the train/val splits and write the report.
        eval_max_samples: most samples per split that the evaluation predicts.
    """

    model: ModelConfig = field(default_factory=ModelConfig)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)
    data: DataConfig = field(default_factory=DataConfig)
    output_dir: str = "data/runs/train"
    seed: int = 0
    resume: str | None = None
    monitor: str = "val/mae_mm"
    checkpoint_every_n_steps: int = 200
    max_time_min: float | None = None
    export: bool = True
    export_formats: list[str] = field(default_factory=lambda: ["torchscript", "onnx"])
    evaluate: bool = True
    eval_max_samples: int = 3000

    def validate(self) -> TrainApp:
        """Check every field once, early; raises :class:`ConfigError`."""
        self.model = ModelConfig.from_any(self.model)
        self.trainer = TrainerConfig.from_any(self.trainer)
        self.data.validate()
        if not self.output_dir:
            raise ConfigError("output_dir", self.output_dir, "a folder path")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError("seed", self.seed, "an integer >= 0")
        if self.resume not in (None, "auto") and not os.path.isfile(str(self.resume)):
            raise ConfigError("resume", self.resume, "null, 'auto' or an existing .ckpt file")
        if not isinstance(self.monitor, str) or not self.monitor.startswith("val/"):
            raise ConfigError("monitor", self.monitor, "a validation metric, e.g. 'val/mae_mm'")
        if not isinstance(self.checkpoint_every_n_steps, int) or self.checkpoint_every_n_steps < 0:
            raise ConfigError("checkpoint_every_n_steps", self.checkpoint_every_n_steps,
                              "an integer >= 0 (0 = off)")
        if self.max_time_min is not None and not (
            isinstance(self.max_time_min, int | float) and self.max_time_min > 0
        ):
            raise ConfigError("max_time_min", self.max_time_min, "null or minutes > 0")
        bad = [f for f in self.export_formats if f not in ("torchscript", "onnx")]
        if bad or not self.export_formats:
            raise ConfigError("export_formats", list(self.export_formats),
                              "a non-empty subset of [torchscript, onnx]")
        if self.evaluate and not self.export:
            raise ConfigError("evaluate", self.evaluate,
                              "false, or export=true (the evaluation reads the artifact)")
        if not isinstance(self.eval_max_samples, int) or self.eval_max_samples < 1:
            raise ConfigError("eval_max_samples", self.eval_max_samples, "a positive integer")
        return self


def _resume_path(app: TrainApp, ckpt_dir: Path) -> str | None:
    if app.resume is None:
        return None
    if app.resume != "auto":
        return str(app.resume)
    found = [p for p in (ckpt_dir / "last.ckpt", ckpt_dir / "step.ckpt") if p.is_file()]
    return str(max(found, key=lambda p: p.stat().st_mtime)) if found else None


def _metrics(trainer: Any) -> dict[str, float]:
    out = {}
    for k, v in trainer.callback_metrics.items():
        try:
            out[k] = float(v)
        except (TypeError, ValueError):
            continue
    return out


def run_train(app: TrainApp) -> dict[str, Any]:
    """Train, checkpoint, export and (optionally) evaluate as ``app`` says.

    Returns:
        a JSON-able summary: output folder, best checkpoint, artifact, final validation
        metrics (mm), epochs/steps run, wall time (s) and training samples/s.
    """
    import lightning as L
    from lightning.pytorch.callbacks import LearningRateMonitor, ModelCheckpoint
    from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger

    from retnav.data.dataset import RetinaDataModule
    from retnav.model.module import RetNavModule

    app.validate()
    out = Path(app.output_dir).resolve()
    ckpt_dir = out / "checkpoints"
    out.mkdir(parents=True, exist_ok=True)
    L.seed_everything(app.seed, workers=True, verbose=False)

    dm = RetinaDataModule(app.data, image_size=app.model.input_size, bins=app.model.bin_spec(),
                          input_spec=app.model.input_spec())
    dm.setup("fit")
    if len(dm.train_set) == 0:
        raise DataError(f"{app.data.cache_dir}: no in-range training samples after the split")
    has_val = len(dm.val_set) > 0
    print(f"[train] {len(dm.train_set)} training / {len(dm.val_set)} validation samples "
          f"from {app.data.cache_dir} ({dm.cache.manifest['n_trajectories']} trajectories)",
          flush=True)

    module = RetNavModule(app.model)
    best_cb = ModelCheckpoint(
        dirpath=ckpt_dir, filename="best-{epoch:03d}", monitor=app.monitor if has_val else None,
        mode="min", save_top_k=1, save_last=True, auto_insert_metric_name=False,
    )
    callbacks: list[Any] = [best_cb, LearningRateMonitor(logging_interval="step")]
    if app.model.schedule == "time_cosine":
        from retnav.model.schedule import TimeBudgetLR

        if app.max_time_min is None:
            raise ConfigError("max_time_min", None, "a time budget in minutes for "
                              "model.schedule='time_cosine'")
        callbacks.append(TimeBudgetLR(60.0 * float(app.max_time_min), app.model.warmup_frac,
                                      app.model.min_lr_frac))
    if app.checkpoint_every_n_steps:
        callbacks.append(ModelCheckpoint(dirpath=ckpt_dir, filename="step", save_top_k=1,
                                         every_n_train_steps=app.checkpoint_every_n_steps,
                                         enable_version_counter=False))
    kw = app.trainer.trainer_kwargs()
    if not has_val:
        kw["limit_val_batches"] = 0
    if app.max_time_min is not None:
        kw["max_time"] = timedelta(minutes=float(app.max_time_min))
    trainer = L.Trainer(
        **kw,
        default_root_dir=str(out),
        logger=[CSVLogger(str(out), name="logs", version=""),
                TensorBoardLogger(str(out), name="tb", version="")],
        callbacks=callbacks,
    )
    resume = _resume_path(app, ckpt_dir)
    if resume:
        print(f"[train] resuming from {resume}", flush=True)
    t0 = time.perf_counter()
    trainer.fit(module, datamodule=dm, ckpt_path=resume)
    wall = time.perf_counter() - t0
    if not trainer.is_global_zero:
        return {}
    best = best_cb.best_model_path or best_cb.last_model_path
    summary: dict[str, Any] = {
        "output_dir": str(out),
        "best_checkpoint": best,
        "epochs": int(trainer.current_epoch),
        "global_steps": int(trainer.global_step),
        "wall_s": round(wall, 1),
        "train_samples_per_s": round(trainer.global_step * app.data.batch_size / wall, 1)
        if wall > 0 else None,
        "metrics": _metrics(trainer),
        "cache_manifest_digest": dm.cache.manifest.get("digest"),
    }
    if app.export:
        summary.update(export_and_evaluate(app, best, dm.cache.manifest, summary["metrics"]))
    atomic_write_text(out / "train_summary.json", json.dumps(summary, indent=1))
    return summary


def export_and_evaluate(app: TrainApp, best: str, manifest: dict[str, Any],
                        metrics: dict[str, float]) -> dict[str, Any]:
    """Export checkpoint ``best`` to ``output_dir/artifact`` and, with ``app.evaluate``,
    evaluate it into ``output_dir/eval``; returns the summary entries (artifact, evaluation).

    Also the way to redo these two steps of a finished run without training again.
    """
    from retnav.model.export import export_checkpoint

    out = Path(app.output_dir).resolve()
    if not best or not os.path.isfile(best):
        raise DataError(f"{out / 'checkpoints'}: no checkpoint was written; nothing to export")
    training = {
        "data": asdict(app.data),
        "seed": app.seed,
        "checkpoint": best,
        "cache_eye_kinds": sorted({s.get("eye_kind", "?") for s in manifest.get("sources", [])}),
        "metrics": metrics,
    }
    art = export_checkpoint(best, out / "artifact", cache_manifest_hash=manifest.get("digest"),
                            formats=tuple(app.export_formats), training=training)
    res: dict[str, Any] = {"artifact": str(art)}
    print(f"[train] exported {art}", flush=True)
    if app.evaluate:
        from retnav.eval.evaluate import EvaluateApp, run_evaluate

        ev = run_evaluate(EvaluateApp(artifact=str(art), output_dir=str(out / "eval"),
                                      max_samples=app.eval_max_samples))
        res["evaluation"] = {k: ev[k] for k in ("report", "mean_abs_mm", "mean_abs_last_mm")
                             if k in ev}
    return res


def main() -> Any:
    """Console entry point ``retnav-train`` (Hydra overrides on the command line)."""
    from retnav.configs import entry_point

    @entry_point("train")
    def _run(app: TrainApp) -> None:
        summary = run_train(app)
        if summary:
            print(json.dumps(summary))

    return _run()
