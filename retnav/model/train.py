"""Training: ``retnav-train`` / ``train.py``, a Hydra main over ``configs/train.yaml``.

    retnav-train data.cache_dir=data/cache/open_sky trainer.max_epochs=30 model.input_size=224
    retnav-train +experiment=cpu_small            # the CPU recipe (README)
    retnav-train trainer=gpu trainer.devices=4 trainer.strategy=ddp   # no code change

Writes, under ``output_dir``: ``checkpoints/`` (best by ``monitor``, ``last.ckpt`` at each
epoch end and ``step.ckpt`` every ``checkpoint_every_n_steps``, so a killed run loses little
and ``resume=auto`` picks up from the newest), ``logs/metrics.csv`` (CSV logger), ``tb/``
(TensorBoard), ``artifact/`` (the exported model, :mod:`retnav.model.export`) and
``train_summary.json``. The evaluation (``evaluate=true``) is the next stage, chained by
:func:`retnav.pipelines.train_export_evaluate` (what ``retnav-train`` runs), so this module
does not depend on :mod:`retnav.eval`.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import asdict
from datetime import timedelta
from pathlib import Path
from typing import Any

from retnav.atomic import atomic_write_text
from retnav.errors import DataError
from retnav.model.config import TrainApp
from retnav.runinfo import write_run_files

__all__ = ["TrainApp", "export_run", "run_train", "write_train_summary"]
log = logging.getLogger(__name__)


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
    """Train, checkpoint and (with ``app.export``) export as ``app`` says; no evaluation
    (that is :func:`retnav.pipelines.train_export_evaluate`).

    Returns:
        a JSON-able summary, also written to ``output_dir/train_summary.json``: output
        folder, best checkpoint, artifact, final validation metrics (mm), epochs/steps run,
        wall time (s), training samples/s and the cache's manifest digest. Empty on
        non-zero DDP ranks.
    """
    import lightning as L
    from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger
    from lightning.pytorch.utilities import rank_zero_only

    from retnav.model.module import RetNavModule

    app.validate()
    out = Path(app.output_dir).resolve()
    ckpt_dir = out / "checkpoints"
    out.mkdir(parents=True, exist_ok=True)
    if rank_zero_only.rank == 0:  # DDP ranks > 0 re-run this; one writer per folder
        write_run_files(out, app)
    L.seed_everything(app.seed, workers=True, verbose=False)

    dm = _datamodule(app)
    has_val = len(dm.val_set) > 0
    module = RetNavModule(app.model)
    best_cb, callbacks = _callbacks(app, ckpt_dir, has_val)
    kw = app.trainer.trainer_kwargs()
    if not has_val:
        kw["limit_val_batches"] = 0
    if app.max_time_min is not None:
        kw["max_time"] = timedelta(minutes=float(app.max_time_min))
    log.info("precision %s (trainer.precision=%s)", kw["precision"], app.trainer.precision)
    trainer = L.Trainer(
        **kw,
        default_root_dir=str(out),
        logger=[CSVLogger(str(out), name="logs", version=""),
                TensorBoardLogger(str(out), name="tb", version="")],
        callbacks=callbacks,
    )
    resume = _resume_path(app, ckpt_dir)
    if resume:
        log.info("resuming from %s", resume)
    t0 = time.perf_counter()
    trainer.fit(module, datamodule=dm, ckpt_path=resume)
    wall = time.perf_counter() - t0
    if not trainer.is_global_zero:
        return {}
    summary = _summary(app, trainer, best_cb.best_model_path or best_cb.last_model_path,
                       wall, out, dm.cache.manifest)
    best = summary["best_checkpoint"]
    if app.export:
        summary["artifact"] = str(export_run(app, best, dm.cache.manifest, summary["metrics"]))
    write_train_summary(out, summary)
    return summary


def _datamodule(app: TrainApp) -> Any:
    """The set-up data module, refused before any training when it cannot serve the model."""
    from retnav.data.dataset import RetinaDataModule

    dm = RetinaDataModule(app.data, image_size=app.model.input_size, bins=app.model.bin_spec(),
                          input_spec=app.model.input_spec())
    dm.setup("fit")
    if app.model.light_cond and "light" not in dm.cache.arrays:
        raise DataError(f"{app.data.cache_dir}: model.light_cond=true reads the cache's "
                        "light.npy, which this cache lacks; prepare it again with this version "
                        "(prepare.fovea_align=light), or set model.light_cond=false")
    if len(dm.train_set) == 0:
        raise DataError(f"{app.data.cache_dir}: no in-range training samples after the split")
    log.info("%d training / %d validation samples from %s (%d trajectories)",
             len(dm.train_set), len(dm.val_set), app.data.cache_dir,
             dm.cache.manifest["n_trajectories"])
    return dm


def _callbacks(app: TrainApp, ckpt_dir: Path, has_val: bool) -> tuple[Any, list[Any]]:
    """The best-checkpoint callback and all the run's callbacks (it among them)."""
    from lightning.pytorch.callbacks import LearningRateMonitor, ModelCheckpoint

    best_cb = ModelCheckpoint(
        dirpath=ckpt_dir, filename="best-{epoch:03d}", monitor=app.monitor if has_val else None,
        mode="min", save_top_k=1, save_last=True, auto_insert_metric_name=False,
    )
    callbacks: list[Any] = [best_cb, LearningRateMonitor(logging_interval="step")]
    if app.model.schedule == "time_cosine":
        from retnav.model.schedule import TimeBudgetLR

        callbacks.append(TimeBudgetLR(60.0 * float(app.max_time_min), app.model.warmup_frac,
                                      app.model.min_lr_frac))
    if app.checkpoint_every_n_steps:
        callbacks.append(ModelCheckpoint(dirpath=ckpt_dir, filename="step", save_top_k=1,
                                         every_n_train_steps=app.checkpoint_every_n_steps,
                                         enable_version_counter=False))
    return best_cb, callbacks


def _summary(app: TrainApp, trainer: Any, best: str, wall: float, out: Path,
             manifest: dict[str, Any]) -> dict[str, Any]:
    return {
        "output_dir": str(out),
        "best_checkpoint": best,
        "epochs": int(trainer.current_epoch),
        "global_steps": int(trainer.global_step),
        "wall_s": round(wall, 1),
        "precision": str(trainer.precision),
        "train_samples_per_s": round(trainer.global_step * app.data.batch_size / wall, 1)
        if wall > 0 else None,
        "metrics": _metrics(trainer),
        "cache_manifest_digest": manifest.get("digest"),
    }


def write_train_summary(output_dir: str | Path, summary: dict[str, Any]) -> None:
    """(Re)write ``output_dir/train_summary.json`` (atomically)."""
    atomic_write_text(Path(output_dir) / "train_summary.json", json.dumps(summary, indent=1))


def export_run(app: TrainApp, best: str, manifest: dict[str, Any],
               metrics: dict[str, float]) -> Path:
    """Export checkpoint ``best`` to ``output_dir/artifact``; returns the artifact folder.

    ``manifest`` is the training cache's (its digest goes into the sidecar as
    ``cache_manifest_hash``), ``metrics`` the final validation figures (mm). Also the way to
    redo the export of a finished run without training again.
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
    log.info("exported %s", art)
    return Path(art)


def main() -> Any:
    """The former console entry point, kept for console scripts installed before it moved to
    :func:`retnav.cli.train_main` (a reinstall, ``pip install -e .``, regenerates them)."""
    import importlib

    # Looked up at run time: the CLI sits above this stage (see pyproject's contract).
    return importlib.import_module("retnav.cli").train_main()
