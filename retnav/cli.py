"""Console entry points (see pyproject.toml). Each is a thin Hydra main over ``configs/``."""

from __future__ import annotations

import json
import os

import numpy as np

from retnav.configs import RenderApp, entry_point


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
        side_view(world.eye, world.renderer, tip, world.state.axis, world.offset,
                  summary["tip_clearance_mm"], side)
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
