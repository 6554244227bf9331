"""Console entry points (see pyproject.toml). Each is a thin Hydra main over ``configs/``;
``retnav-navigate``'s is :func:`retnav.nav.runner.main`.

Every command prints its JSON summary as the last line of stdout, logs its progress at INFO
on stderr (``-q`` for warnings only, ``hydra.verbose=true`` for debug) and leaves the
resolved ``config.yaml`` and ``run.json`` in its output folder (:mod:`retnav.runinfo`).
"""

from __future__ import annotations

import json
import logging
import os
from typing import Any

import numpy as np

from retnav.configs import entry_point
from retnav.data.config import CollectApp, PrepareApp
from retnav.eval.config import EvaluateApp
from retnav.model.config import QuantizeApp, TrainApp
from retnav.nav.config import CompareApp, NavigateApp
from retnav.pipelines import report_prepare, run_collect, train_export_evaluate
from retnav.runinfo import write_run_files
from retnav.sim.config import RenderApp

__all__ = ["collect_main", "compare_main", "evaluate_main", "prepare_main", "quantize_main",
           "render_frame", "render_main", "run_collect", "run_prepare", "train_main"]
log = logging.getLogger(__name__)


def render_frame(app: RenderApp) -> dict:
    """Render the frame described by ``app`` to ``app.output``; returns the JSON summary:
    paths, ``tip_px`` and ``shadow_tip_px`` ([u, v] px, or null when the shadow is off the
    retina), ``tip_clearance_mm``, ``tip_mm`` (robot frame) and ``tip_shadow_gap_px``."""
    from retnav.sim.render import compose_side_by_side, side_view, write_png
    from retnav.sim.world import World

    world = World(app.world_config())
    tip = world.default_tip(app.tip.clearance_mm, (app.tip.x_mm, app.tip.y_mm))
    world.reset(world.rcm_state(tip))
    frame = world.render(noise=app.noise)
    out = os.path.abspath(app.output)
    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
    write_png(out, frame)
    shadow, ok = world.shadow_tip()
    summary = {
        "output": out,
        "eye": app.eye.kind,
        "seed": app.eye.seed,
        "tip_px": [float(v) for v in world.project(tip)],
        "shadow_tip_px": [float(v) for v in world.project(shadow)] if ok else None,
        "tip_clearance_mm": float(world.clearance(tip)[0]),
        "tip_mm": [float(v) for v in tip],
    }
    if app.side_view:
        stem = out[:-4]
        side = f"{stem}_side.png"
        side_view(
            world.eye,
            world.renderer,
            tip,
            world.state.axis,
            world.offset,
            summary["tip_clearance_mm"],
            side,
        )
        compose_side_by_side(frame, side, f"{stem}_with_side.png")
        summary["side_view"] = side
        summary["with_side_view"] = f"{stem}_with_side.png"
    if summary["shadow_tip_px"] is not None:
        gap = np.subtract(summary["shadow_tip_px"], summary["tip_px"])
        summary["tip_shadow_gap_px"] = float(np.hypot(*gap))
    return summary


@entry_point("render")
def render_main(app: RenderApp) -> None:
    """``retnav-render eye=intact eye.seed=3 tip.clearance_mm=0.5 output=frame.png``; the
    frame's folder also gets ``config.yaml`` and ``run.json`` (of the last render there)."""
    files = write_run_files(os.path.dirname(os.path.abspath(app.output)), app)
    print(json.dumps({**render_frame(app), **files}))


@entry_point("collect")
def collect_main(app: CollectApp) -> None:
    """``retnav-collect eye=open_sky eye.seed=S collect.num_eyes=E
    collect.trajectories_per_eye=T output_dir=DIR [stage=collect|prepare|all]``."""
    print(json.dumps(run_collect(app)))


def run_prepare(app: PrepareApp) -> dict[str, Any]:
    """Build the cache ``app.output_dir`` from ``app.input_dir``; then ``config.yaml`` and
    ``run.json`` go into the cache folder (the build replaces the folder as a whole).

    Returns:
        the cache path, its sample count and the recordings that could not be read.
    """
    import time

    from retnav.data.cache import prepare_cache

    started = time.time()
    manifest = prepare_cache(app.input_dir, app.output_dir, app.prepare)
    path = os.path.abspath(app.output_dir)
    report_prepare(manifest, path)
    files = write_run_files(path, app, started_unix=started)
    return {"cache": path, "n_samples": manifest["n_samples"],
            "bad_sources": manifest["bad_sources"], **files}


@entry_point("prepare")
def prepare_main(app: PrepareApp) -> None:
    """``retnav-prepare input_dir=DIR output_dir=CACHE [prepare.image_size=128]``."""
    print(json.dumps(run_prepare(app)))


@entry_point("train")
def train_main(app: TrainApp) -> None:
    """``retnav-train [overrides]``: train, export and evaluate (:mod:`retnav.model.train`)."""
    summary = train_export_evaluate(app)
    if summary:
        print(json.dumps(summary))


@entry_point("evaluate")
def evaluate_main(app: EvaluateApp) -> None:
    """``retnav-evaluate artifact=A [cache_dir=C] [output_dir=O] [write_sidecar=...]``."""
    from retnav.eval.evaluate import run_evaluate

    print(json.dumps(run_evaluate(app)))



@entry_point("quantize")
def quantize_main(app: QuantizeApp) -> None:
    """``retnav-quantize artifact=A [cache_dir=C]``: add the int8 graph
    (:mod:`retnav.model.quantize`) and print how far it reads from float32. It writes into
    the artifact, whose sidecar records how the graph was made, so it has no output folder
    of its own."""
    from retnav.model.quantize import quantize_artifact

    entry = quantize_artifact(app.artifact, app.cache_dir, n_calibration=app.n_calibration,
                              n_check=app.n_check, seed=app.seed)
    log.info("int8 vs float32 on %d samples: mean |d| difference %s mm, max %s mm",
             entry["vs_float32"]["n_samples"], entry["vs_float32"]["mean_abs_mm"],
             entry["vs_float32"]["max_abs_mm"])
    print(json.dumps({"artifact": app.artifact, **entry}))


@entry_point("compare")
def compare_main(app: CompareApp) -> None:
    """``retnav-compare 'runs=[A,B]' ['labels=[a,b]'] [output_dir=O]``: navigation runs side
    by side (:mod:`retnav.nav.compare`)."""
    from retnav.nav.compare import json_safe, run_compare

    print(json.dumps(json_safe(run_compare(app))))


@entry_point("navigate")
def probe_main(app: NavigateApp) -> None:
    """``retnav-probe protocol=P protocol.n_goals=N predictor=network predictor.path=A ...``:
    the predictor's depth bias at the goal patch along navigated trials
    (:mod:`retnav.nav.probe`)."""
    from retnav.nav.probe import run_probe

    print(json.dumps(run_probe(app)))
