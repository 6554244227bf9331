"""`retnav-bench render`: frames/s of the renderer at 640x480 on one core.

The tip descends along a straight RCM trajectory, as in data collection; each frame is timed
separately and the figure is 1 / median frame time. The eye is static (the background cache
is warm), as in collection; a frame under drift rebuilds the background and is timed too.
"""

from __future__ import annotations

import time

import cv2
import numpy as np


def _bench_kind(kind: str, n_frames: int) -> dict:
    from retnav.configs import load
    from retnav.sim.world import World

    app = load("render", [f"eye={kind}", "eye.seed=1"])
    world = World(app.world_config())
    start = world.default_tip(3.0, (0.8, -0.5))
    goal = world.default_tip(0.05, (-0.3, 0.4))
    world.reset(world.rcm_state(start))
    world.render()  # warm the background cache
    times = []
    for s in np.linspace(0.0, 1.0, n_frames):
        world.reset(world.rcm_state(start + s * (goal - start)))
        t0 = time.perf_counter()
        world.render()
        times.append(time.perf_counter() - t0)
    drift_times = []
    for k in range(max(3, n_frames // 20)):
        t0 = time.perf_counter()
        world.renderer.background(np.array([0.01 * (k + 1), 0.0, 0.0]))
        drift_times.append(time.perf_counter() - t0)
    med = float(np.median(times))
    return {
        "frames_per_s": 1.0 / med,
        "ms_per_frame_median": 1e3 * med,
        "ms_per_frame_p90": 1e3 * float(np.percentile(times, 90)),
        "background_rebuild_ms_median": 1e3 * float(np.median(drift_times)),
    }


def run(small: bool = False) -> list[dict]:
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)  # the figure is per core
    try:
        n = 10 if small else 300
        kinds = {k: _bench_kind(k, n) for k in ("open_sky", "intact")}
    finally:
        cv2.setNumThreads(threads)
    row: dict = {
        "benchmark": "render",
        "width": 640,
        "height": 480,
        "n_frames": n,
        "frames_per_s": float(np.median([k["frames_per_s"] for k in kinds.values()])),
        "goal_frames_per_s": 225.0,
    }
    for kind, figs in kinds.items():
        for key, val in figs.items():
            row[f"{key}_{kind}"] = round(val, 3)
    return [row]
