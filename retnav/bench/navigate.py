"""`retnav-bench navigate`: the closed loop's wall time per control period.

* ``control_period_wall_ms``: median wall time of one control period (``robot.control_rate_hz``,
  1/15 s by default) with the network
  on this CPU (render, predict at the tracked goal, re-plan, step the world); the goal is
  <= 66 ms, one camera frame, so the loop could drive a real robot. The network is an
  exported ResNet-18 at the default input size; its weights do not change its cost, so an
  untrained one is exported for the measurement when no artifact is given.
* ``control_loop_ms``: the same period less the simulated world's share (rendering the frame,
  stepping the world at 1 kHz): the robot's own work per period, what a real camera and
  robot would leave to the loop (prediction, tracking, planning, supervision).
* ``realtime_factor_oracle``: simulated seconds per wall second of the same loop with the
  oracle (which needs no image, so nothing is rendered); goal >= 20.
The network loop runs ``intact_no_cc`` (the untrained network's constant predictions would
make the geometry fit degenerate; the chance constraint adds ~0.25 ms to a solve); the
geometry step's network batch is ``retnav-bench infer``'s ``geometry_batch_s``.
Medians over periods; nothing is asserted.

Row fields: ``benchmark`` ("navigate"), ``protocol``, ``n_goals``, ``oracle_period_wall_ms``
and ``control_period_wall_ms`` (ms per period), ``control_loop_ms`` (ms per period, the
robot's share), ``control_period_ms`` (the simulated period,
ms), ``realtime_factor_oracle`` (simulated s per wall s) with its goal, ``network`` (what ran),
``input_size`` (px).
"""

from __future__ import annotations

import os
import tempfile
from typing import Any

import numpy as np


def _periods(app: Any, network: Any, n_goals: int) -> tuple[list[float], list[float]]:
    """Per trial: (median period wall ms, median loop ms: the wall less the simulated
    world's rendering and stepping)."""
    from retnav.nav.runner import Navigator, goal_grid

    nav = Navigator(app, network)
    w = nav.world
    goals = goal_grid(n_goals, (80.0, 60.0), np.array([w.camera.width / 2, w.camera.height / 2]))
    walls, loops = [], []
    for i, g in enumerate(goals):
        r, _ = nav.run_trial(i, g)
        if r.status == "failed":
            raise RuntimeError(f"benchmark trial failed: {r.error}")
        walls.append(r.median_period_wall_ms)
        loops.append(r.median_loop_ms)
    return walls, loops


def run(small: bool = False, artifact: str | None = None) -> list[dict]:
    """One JSON row (see the module docstring). ``small``: 1 goal and 2 s trials."""
    from retnav.configs import load

    n_goals = 1 if small else 3
    dur = "2.0" if small else "8.0"
    base = ["protocol=intact_mpc_300um", "progress=false", "report=false",
            f"protocol.max_duration_s={dur}", "output_dir=" + tempfile.gettempdir()]
    oracle = load("navigate", [*base, "predictor=oracle"])
    o_walls, _ = _periods(oracle, None, n_goals)
    row: dict[str, Any] = {"benchmark": "navigate", "protocol": "intact_mpc_300um",
                           "n_goals": n_goals}
    period_ms = 1000.0 / float(oracle.robot.control_rate_hz)
    row["control_period_ms"] = round(period_ms, 3)
    row["oracle_period_wall_ms"] = round(float(np.median(o_walls)), 2)
    row["realtime_factor_oracle"] = round(period_ms / float(np.median(o_walls)), 1)
    row["goal_realtime_factor_oracle"] = 20.0

    from retnav.model.export import export_model, load_predictor
    from retnav.model.module import RetNavModule

    with tempfile.TemporaryDirectory(prefix="retnav-bench-nav-") as tmp:
        path = artifact
        if path is None:
            import torch

            torch.manual_seed(0)
            path = os.path.join(tmp, "artifact")
            export_model(RetNavModule(), path, cache_manifest_hash=None,
                         formats=("torchscript", "onnx"))
            row["network"] = "untrained ResNet-18 (same cost as a trained one), default size"
        else:
            row["network"] = path
        net = load_predictor(path)
        nbase = [b for b in base if not b.startswith("protocol=")] + ["protocol=intact_no_cc"]
        app = load("navigate", [*nbase, "predictor=network", f"predictor.path={path}"])
        n_walls, n_loops = _periods(app, net, n_goals)
    row["control_period_wall_ms"] = round(float(np.median(n_walls)), 2)
    row["control_loop_ms"] = round(float(np.median(n_loops)), 2)
    row["goal_control_period_wall_ms"] = round(period_ms, 1)
    row["input_size"] = int(net.input_size)
    return [row]
