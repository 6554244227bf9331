"""`retnav-bench collect`: trajectories/min and frames/s of data collection on all cores.

A small real run (2 eyes in parallel, one process each), wall time including each worker's
world construction; ``paper_open_sky_minutes`` extrapolates to the paper's 1,800 trajectories.
"""

from __future__ import annotations

import os
import tempfile
import time

import numpy as np


def run(small: bool = False) -> list[dict]:
    from retnav.configs import load
    from retnav.data.collect import collect
    from retnav.data.config import CollectConfig

    n_traj = 1 if small else 12
    workers = min(2, os.cpu_count() or 1)
    wc = load("render", ["eye=open_sky", "eye.seed=100"]).world_config()
    cfg = CollectConfig(num_eyes=workers, trajectories_per_eye=n_traj, workers=workers,
                        progress=False)
    with tempfile.TemporaryDirectory(prefix="retnav-bench-collect-") as tmp:
        t0 = time.perf_counter()
        res = collect(wc, cfg, tmp, 100)
        wall = time.perf_counter() - t0
        size = sum(os.path.getsize(r["path"]) for r in res)
    frames = int(sum(r["n_frames"] for r in res))
    trajs = int(sum(r["n_trajectories"] for r in res))
    per_min = trajs / wall * 60.0
    return [{
        "benchmark": "collect",
        "workers": workers,
        "trajectories": trajs,
        "frames": frames,
        "wall_s": round(wall, 2),
        "trajectories_per_min": round(per_min, 2),
        "frames_per_s": round(frames / wall, 1),
        "mb_per_frame": round(size / max(frames, 1) / 1e6, 4),
        "paper_open_sky_minutes": round(1800 / per_min, 1),
        "paper_open_sky_gb": round(size / max(frames, 1) * frames / trajs * 1800 / 1e9, 2),
        "goal_paper_open_sky_minutes": 20.0,
        "mean_frames_per_trajectory": round(float(np.mean(frames / max(trajs, 1))), 1),
    }]
