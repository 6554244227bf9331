"""`retnav-bench dataset`: samples/s served from a training cache by one process.

A synthetic cache in the real format (128 px images, memory-mapped), read through the real
Dataset (`__getitems__`) and DataLoader with shuffled batches of 256.
"""

from __future__ import annotations

import json
import os
import tempfile
import time

import numpy as np


def write_synthetic_cache(path: str, n: int, size: int = 128, seed: int = 0) -> None:
    """A cache folder of ``n`` random samples in the format of :mod:`retnav.data.cache`."""
    from retnav.data.bins import BinSpec
    from retnav.data.cache import CACHE_SCHEMA_VERSION

    rng = np.random.default_rng(seed)
    os.makedirs(path, exist_ok=True)
    img = np.lib.format.open_memmap(os.path.join(path, "images.npy"), "w+", np.uint8,
                                    (n, size, size, 3))
    for i in range(0, n, 1024):
        img[i:i + 1024] = rng.integers(0, 255, (min(1024, n - i), size, size, 3), np.uint8)
    img.flush()
    spec = BinSpec()
    d = rng.uniform([-3, -3, -5], [3, 3, 0], (n, 3)).astype(np.float32)
    y, ok = spec.to_index(d)
    arrays = {"goal_px": rng.uniform(0, size, (n, 2)).astype(np.float32), "d": d, "y": y,
              "in_range": ok, "traj_id": np.arange(n) // 60, "eye_id": np.arange(n) // 9000,
              "clearance": -d[:, 2]}
    for k, v in arrays.items():
        np.save(os.path.join(path, f"{k}.npy"), v)
    with open(os.path.join(path, "manifest.json"), "w") as fh:
        json.dump({"schema_version": CACHE_SCHEMA_VERSION, "image_size": size,
                   "bins": spec.to_dict(), "n_samples": n, "sources": [], "digest": "synthetic"},
                  fh)


def run(small: bool = False) -> list[dict]:
    from retnav.data.cache import load_cache
    from retnav.data.dataset import CacheDataset, make_loader

    n = 2048 if small else 16384
    with tempfile.TemporaryDirectory(prefix="retnav-bench-dataset-") as tmp:
        write_synthetic_cache(tmp, n)
        cache = load_cache(tmp)
        ds = CacheDataset(cache, np.arange(n))
        loader = make_loader(ds, 256, shuffle=True)
        rates = []
        for _ in range(2 if small else 5):
            t0 = time.perf_counter()
            seen = sum(len(b["y"]) for b in loader)
            rates.append(seen / (time.perf_counter() - t0))
    return [{"benchmark": "dataset", "samples_per_s": round(float(np.median(rates)), 1),
             "batch_size": 256, "image_size": 128, "n_samples": n, "processes": 1,
             "goal_samples_per_s": 5000.0}]
