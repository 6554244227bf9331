"""The stages chained: record → cache, train → export → evaluate, and the demo's whole chain.

Orchestration lives here, above the stages, so that each stage package imports only the
stages below it (``retnav.model`` never imports ``retnav.eval``; see the import-linter
contract in ``pyproject.toml``). The console entry points (:mod:`retnav.cli`) call these.
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path
from typing import Any

from retnav.data.config import CollectApp
from retnav.eval.config import EvaluateApp
from retnav.model.config import TrainApp

log = logging.getLogger(__name__)


def run_collect(app: CollectApp) -> dict[str, Any]:
    """Record and/or prepare as ``app.stage`` says; writes ``config.yaml``/``run.json`` into
    ``app.output_dir``.

    Returns:
        a JSON-able summary: the stage, shard paths (and those skipped as complete), frames
        recorded; with a prepare stage also the cache path, its sample count, label report
        and the recordings that could not be read.
    """
    from retnav.data.cache import prepare_cache
    from retnav.data.collect import collect
    from retnav.runinfo import write_run_files

    out: dict[str, Any] = {"stage": app.stage}
    out.update(write_run_files(app.output_dir, app))
    kind_dir = os.path.join(app.output_dir, app.eye.kind)
    if app.stage in ("collect", "all"):
        shards = collect(app.world_config(), app.collect, app.output_dir, app.eye.seed)
        out["shards"] = [s["path"] for s in shards]
        out["skipped"] = [s["path"] for s in shards if s["skipped"]]
        out["n_frames_recorded"] = int(sum(s["n_frames"] for s in shards))
        log.info("%d shard(s) in %s (%d already complete, skipped)", len(shards), kind_dir,
                 len(out["skipped"]))
    if app.stage in ("prepare", "all"):
        manifest = prepare_cache(kind_dir, app.resolved_cache_dir, app.prepare)
        out["cache"] = os.path.abspath(app.resolved_cache_dir)
        out["n_samples"] = manifest["n_samples"]
        out["labels"] = manifest["labels"]
        out["bad_sources"] = manifest["bad_sources"]
        report_prepare(manifest, out["cache"])
    return out


def report_prepare(manifest: dict[str, Any], path: str) -> None:
    """Log what a cache build did: samples, out-of-range labels, unreadable recordings."""
    lab = manifest["labels"]
    log.info("%d samples from %d trajectories of %d eye(s) -> %s", manifest["n_samples"],
             manifest["n_trajectories"], manifest["n_eyes"], path)
    if lab["out_of_range_any"]:
        log.warning("%d label(s) outside the bins (x %d, y %d, z %d): kept in the cache, "
                    "excluded from training", lab["out_of_range_any"], lab["out_of_range_x"],
                    lab["out_of_range_y"], lab["out_of_range_z"])
    for bad in manifest["bad_sources"]:
        log.warning("skipped bad recording: %s", bad["error"])


def evaluate_run(app: TrainApp, artifact: str | Path) -> dict[str, Any]:
    """Evaluate a training run's artifact on its own cache into ``output_dir/eval`` (the
    sidecar gets the validation tables). Returns the summary entries of the evaluation."""
    from retnav.eval.evaluate import run_evaluate

    out = Path(app.output_dir).resolve()
    ev = run_evaluate(EvaluateApp(artifact=str(artifact), output_dir=str(out / "eval"),
                                  max_samples=app.eval_max_samples, write_sidecar=True))
    return {k: ev[k] for k in ("report", "mean_abs_mm", "mean_abs_last_mm") if k in ev}


def train_export_evaluate(app: TrainApp) -> dict[str, Any]:
    """``retnav-train``: train, export (``app.export``) and evaluate (``app.evaluate``).

    Returns:
        :func:`retnav.model.train.run_train`'s summary plus ``evaluation`` (report path and
        mean errors, mm) when evaluated; ``train_summary.json`` is rewritten with it. Empty
        on non-zero DDP ranks, which neither export nor evaluate.
    """
    from retnav.model.train import run_train, write_train_summary

    summary = run_train(app)
    if summary and app.evaluate and summary.get("artifact"):
        summary["evaluation"] = evaluate_run(app, summary["artifact"])
        write_train_summary(summary["output_dir"], summary)
    return summary


def export_and_evaluate(app: TrainApp, best: str, manifest: dict[str, Any],
                        metrics: dict[str, float]) -> dict[str, Any]:
    """Redo the export (and, with ``app.evaluate``, the evaluation) of a finished run from
    checkpoint ``best`` without training again; returns ``artifact`` (and ``evaluation``)."""
    from retnav.model.train import export_run

    res: dict[str, Any] = {"artifact": str(export_run(app, best, manifest, metrics))}
    if app.evaluate:
        res["evaluation"] = evaluate_run(app, res["artifact"])
    return res


def demo_chain(out_dir: str, train_minutes: float = 3.0, n_goals: int = 3) -> dict[str, Any]:
    """``make demo``'s chain on small settings: record 2 open-sky eyes x 10 trajectories and
    build the cache, train for ``train_minutes``, export, evaluate, then navigate
    ``open_sky_cc`` to ``n_goals`` goals with the network and with the oracle.

    Progress goes to the ``retnav.pipelines`` logger at INFO. Returns the paths written
    (``recordings``, ``cache``, ``artifact``, ``evaluation``, ``navigate_<predictor>``) and
    each navigation's summary under ``summary_<predictor>``.
    """
    from retnav.configs import load
    from retnav.nav.runner import run_protocol

    paths: dict[str, Any] = {}
    t = time.time()
    log.info("collecting 2 open-sky eyes x 10 straight-line trajectories to MCAP, then the "
             "training cache")
    rec = os.path.join(out_dir, "recordings")
    got = run_collect(load("collect", [
        "eye=open_sky", "eye.seed=100", "collect.num_eyes=2", "collect.trajectories_per_eye=10",
        f"output_dir={rec}", "stage=all", "collect.workers=2"]))
    paths["recordings"] = os.path.join(rec, "open_sky")
    paths["cache"] = got["cache"]
    log.info("%d samples in %.0f s", got["n_samples"], time.time() - t)

    t = time.time()
    log.info("training a small ResNet-18 for about %g min, exporting it and evaluating it by "
             "distance group", train_minutes)
    summary = train_export_evaluate(load("train", [
        f"data.cache_dir={got['cache']}", f"output_dir={os.path.join(out_dir, 'run')}",
        "trainer.max_epochs=40", f"max_time_min={train_minutes}", "data.batch_size=32",
        "trainer.log_every_n_steps=10", "checkpoint_every_n_steps=50", "eval_max_samples=400",
        "model.lr=0.002"]))
    paths["artifact"] = summary["artifact"]
    paths["evaluation"] = summary["evaluation"]["report"]
    log.info("trained %d epochs in %.0f s", summary["epochs"], time.time() - t)

    for kind, extra in (("network", [f"predictor.path={summary['artifact']}"]), ("oracle", [])):
        t = time.time()
        log.info("navigating protocol open_sky_cc to %d goals with the %s predictor", n_goals,
                 kind)
        nav_dir = os.path.join(out_dir, f"navigate_{kind}")
        s = run_protocol(load("navigate", [
            "protocol=open_sky_cc", f"predictor={kind}", *extra, f"protocol.n_goals={n_goals}",
            "eye.seed=100", f"output_dir={nav_dir}", "protocol.record=true",
            "protocol.record_every=3"]))
        paths[f"navigate_{kind}"] = os.path.join(nav_dir, "report.md")
        paths[f"summary_{kind}"] = s
        log.info("%s: %d/%d reached, %d hits, mean X/Y error %.3f/%.3f mm (%.0f s)", kind,
                 s["reached"], s["n_goals"], s["hits"], s["mean_x_error_mm"] or float("nan"),
                 s["mean_y_error_mm"] or float("nan"), time.time() - t)
    return paths
