"""Console entry points (see pyproject.toml). Each is a thin Hydra main over ``configs/``."""

from __future__ import annotations

import json
import os

import numpy as np

from retnav.configs import CollectApp, PrepareApp, RenderApp, entry_point


def render_frame(app: RenderApp) -> dict:
    """Render the frame described by ``app`` to ``app.output``; returns the JSON summary."""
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
    """``retnav-render eye=intact eye.seed=3 tip.clearance_mm=0.5 output=frame.png``."""
    print(json.dumps(render_frame(app)))


def run_collect(app: CollectApp) -> dict:
    """Record and/or prepare as ``app.stage`` says; returns a JSON-able summary."""
    from retnav.data.cache import prepare_cache
    from retnav.data.collect import collect

    out: dict = {"stage": app.stage}
    kind_dir = os.path.join(app.output_dir, app.eye.kind)
    if app.stage in ("collect", "all"):
        shards = collect(app.world_config(), app.collect, app.output_dir, app.eye.seed)
        out["shards"] = [s["path"] for s in shards]
        out["skipped"] = [s["path"] for s in shards if s["skipped"]]
        out["n_frames_recorded"] = int(sum(s["n_frames"] for s in shards))
        print(
            f"[collect] {len(shards)} shard(s) in {kind_dir} "
            f"({len(out['skipped'])} already complete, skipped)"
        )
    if app.stage in ("prepare", "all"):
        manifest = prepare_cache(kind_dir, app.resolved_cache_dir, app.prepare)
        out["cache"] = os.path.abspath(app.resolved_cache_dir)
        out["n_samples"] = manifest["n_samples"]
        out["labels"] = manifest["labels"]
        out["bad_sources"] = manifest["bad_sources"]
        _report_prepare(manifest, out["cache"])
    return out


def _report_prepare(manifest: dict, path: str) -> None:
    lab = manifest["labels"]
    print(
        f"[prepare] {manifest['n_samples']} samples from {manifest['n_trajectories']} "
        f"trajectories of {manifest['n_eyes']} eye(s) -> {path}"
    )
    if lab["out_of_range_any"]:
        print(
            f"[prepare] {lab['out_of_range_any']} label(s) outside the bins "
            f"(x {lab['out_of_range_x']}, y {lab['out_of_range_y']}, "
            f"z {lab['out_of_range_z']}): kept in the cache, excluded from training"
        )
    for bad in manifest["bad_sources"]:
        print(f"[prepare] skipped bad recording: {bad['error']}")


@entry_point("collect")
def collect_main(app: CollectApp) -> None:
    """``retnav-collect eye=open_sky eye.seed=S collect.num_eyes=E
    collect.trajectories_per_eye=T output_dir=DIR [stage=collect|prepare|all]``."""
    print(json.dumps(run_collect(app)))


@entry_point("prepare")
def prepare_main(app: PrepareApp) -> None:
    """``retnav-prepare input_dir=DIR output_dir=CACHE [prepare.image_size=128]``."""
    from retnav.data.cache import prepare_cache

    manifest = prepare_cache(app.input_dir, app.output_dir, app.prepare)
    _report_prepare(manifest, os.path.abspath(app.output_dir))
    print(
        json.dumps(
            {
                "cache": os.path.abspath(app.output_dir),
                "n_samples": manifest["n_samples"],
                "bad_sources": manifest["bad_sources"],
            }
        )
    )
