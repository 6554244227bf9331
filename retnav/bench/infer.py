"""`retnav-bench infer`: prediction latency of the goal-conditioned network on this machine.

Measures the full :class:`retnav.model.predictor.NetworkPredictor` path (resize of a
full-resolution frame or the fovea's crops, goal scaling, one batched forward, decoding) for an
untrained network, for the fovea with the light's planes and views at x1, x2 centred on the
tip (``fovea_tip_*``, the open-sky CPU recipe's network: 64 px views at x1, x2, x4, x8 around
the goal, turned to the light, ``model.light_cond``, ``model.fovea_tip_factors``; the
headline), the goal views alone (``fovea_*``, the recipe before the tip's views), the
paper's early fusion and the late fusion (128 px), and for each backend:

* ``torch`` - the eager PyTorch graph (no export);
* ``torchscript`` and ``onnx`` - the exported artifact loaded with ``load_predictor``
  (``onnx`` = ONNX Runtime, the CPU default of ``load_predictor``).

Headline figures (the issue's goals: ``batch1_ms`` <= 15 ms, ``geometry_batch_s`` <= 1 s for
the >= 200 goal samples of the geometry fit) use the backend ``load_predictor`` picks on CPU.
Medians over repeats, measured with ``time.perf_counter``; nothing is asserted.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from retnav.model.config import ModelConfig
from retnav.model.export import NavigationGraph, export_model, load_predictor
from retnav.model.module import RetNavModule
from retnav.model.predictor import NetworkPredictor

N_GEOMETRY_GOALS = 200
GOAL_BATCH1_MS = 15.0
GOAL_GEOMETRY_BATCH_S = 1.0
FOVEA_SIZE = 64
FOVEA_FACTORS = [1, 2, 4, 8]
TIP_FACTORS = [1, 2]
VARIANTS = ("fovea", "fovea_tip", "early", "late")


def _median_s(fn: Callable[[], Any], repeats: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _eager_predictor(module: RetNavModule) -> NetworkPredictor:
    graph = NavigationGraph(module.net).eval()

    def run(image: np.ndarray, goal_px: np.ndarray, light: np.ndarray | None = None
            ) -> tuple[np.ndarray, ...]:
        with torch.inference_mode():
            out = graph(torch.from_numpy(image), torch.from_numpy(goal_px),
                        None if light is None else torch.from_numpy(light))
        return tuple(o.numpy() for o in out)

    cfg = module.cfg
    meta = {"input_size": cfg.input_size, "bin_spec": cfg.bin_spec().to_dict(),
            "fusion": cfg.fusion, "fovea": {"factors": list(cfg.fovea_factors),
                                            "frame_hw": list(cfg.frame_hw),
                                            "align": cfg.fovea_align,
                                            "light_cond": cfg.light_cond,
                                            "tip_factors": list(cfg.fovea_tip_factors)}}
    return NetworkPredictor(run, meta, max_batch=256)


def _model_config(variant: str, size: int, src_hw: tuple[int, int]) -> ModelConfig:
    if variant.startswith("fovea"):
        # The CPU recipe's fovea (configs/experiment/cpu_small.yaml), with or without the
        # light's planes and the tip's views.
        tip = variant == "fovea_tip"
        return ModelConfig(fusion="fovea", input_size=FOVEA_SIZE if size > 32 else size,
                           fovea_factors=list(FOVEA_FACTORS), fovea_align="light",
                           light_cond=tip, fovea_tip_factors=TIP_FACTORS if tip else [],
                           frame_hw=list(src_hw))
    return ModelConfig(fusion=variant, input_size=size)


def _int8_predictor(folder: Path, cfg: ModelConfig) -> NetworkPredictor:
    """The int8 graph of the artifact directory ``folder`` (``export_model``'s return),
    calibrated on random probes: its timing does not depend on the weights or the ranges (an
    untrained network's accuracy means nothing anyway)."""
    from retnav.model.export import FILE_NAMES, input_names, probe_inputs
    from retnav.model.quantize import INT8_FILE, quantize_onnx, record_int8

    names = input_names(cfg)
    feeds = [dict(zip(names, (t.numpy() for t in probe_inputs(cfg, 8, seed)), strict=True))
             for seed in range(4)]
    quantize_onnx(folder / FILE_NAMES["onnx"], folder / INT8_FILE, feeds)
    record_int8(folder, {"calibration": "random probes (timing only)"})
    return load_predictor(folder, backend="onnx_int8")


def _calibrate(pred: NetworkPredictor, h: int, w: int) -> None:
    """What navigation hands over by calibration, at plausible places (the light pipe off
    the frame's right edge)."""
    pred.calibrate(lambda: np.array([1.2 * w, 0.4 * h]), lambda: np.array([6.0, 2.0, 7.0]),
                   lambda: np.array([0.5, -0.3, 2.0]), lambda: np.array([0.45 * w, 0.55 * h]))


def run(small: bool = False) -> list[dict]:
    """One JSON row of latency figures (see the module docstring).

    ``small=True``: 32 px input, a 120x160 frame, the eager backend only, few repeats.
    """
    size = 32 if small else ModelConfig().input_size
    src_hw = (120, 160) if small else (480, 640)
    backends = ("torch",) if small else ("torch", "torchscript", "onnx")
    headline = "torch" if small else "onnx"
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, (*src_hw, 3), dtype=np.uint8)
    h, w = src_hw
    one = np.array([[0.5 * w, 0.5 * h]])
    # The geometry step samples goals around the user's goal: a patch in the frame centre.
    many = rng.uniform([0.3 * w, 0.3 * h], [0.7 * w, 0.7 * h], (N_GEOMETRY_GOALS, 2))
    row: dict[str, Any] = {
        "benchmark": "infer",
        "input_size": size,
        "source_hw": list(src_hw),
        "n_geometry_goals": N_GEOMETRY_GOALS,
        "torch_threads": torch.get_num_threads(),
        "backend": headline,
        "untrained": True,
    }
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        for fusion in VARIANTS:
            module = RetNavModule(_model_config(fusion, size, src_hw)).eval()
            preds: dict[str, NetworkPredictor] = {"torch": _eager_predictor(module)}
            if "torchscript" in backends or "onnx" in backends:
                art = export_model(module, f"{tmp}/{fusion}", cache_manifest_hash=None)
                for b in backends:
                    if b != "torch":
                        preds[b] = load_predictor(art, backend=b)
                if fusion == "fovea_tip":  # the int8 graph (retnav-quantize) of the headline
                    preds["onnx_int8"] = _int8_predictor(art, module.cfg)
            for b, pred in preds.items():
                _calibrate(pred, h, w)
                b1 = _median_s(lambda p=pred: p.predict(frame, one), 3 if small else 30)
                per_goal = fusion != "late"  # one backbone pass per goal
                reps = 1 if small else (3 if per_goal else 10)
                geo = _median_s(lambda p=pred: p.predict(frame, many), reps,
                                warmup=1 if small or per_goal else 2)
                row[f"{fusion}_{b}_batch1_ms"] = round(b1 * 1e3, 3)
                row[f"{fusion}_{b}_geometry_batch_s"] = round(geo, 4)
    # The headline is the CPU recipe's network, the fovea with the tip's views; the goal
    # views alone, the paper's early fusion and the late fusion are kept beside it.
    row["batch1_ms"] = row[f"fovea_tip_{headline}_batch1_ms"]
    row["geometry_batch_s"] = row[f"fovea_tip_{headline}_geometry_batch_s"]
    row["fovea_input_size"] = FOVEA_SIZE if size > 32 else size
    row["batch1_fovea_goal_views_ms"] = row[f"fovea_{headline}_batch1_ms"]
    row["geometry_batch_fovea_goal_views_s"] = row[f"fovea_{headline}_geometry_batch_s"]
    row["batch1_early_fusion_ms"] = row[f"early_{headline}_batch1_ms"]
    row["geometry_batch_early_fusion_s"] = row[f"early_{headline}_geometry_batch_s"]
    row["batch1_late_fusion_ms"] = row[f"late_{headline}_batch1_ms"]
    row["geometry_batch_late_fusion_s"] = row[f"late_{headline}_geometry_batch_s"]
    if "fovea_tip_onnx_int8_geometry_batch_s" in row:
        row["batch1_int8_ms"] = row["fovea_tip_onnx_int8_batch1_ms"]
        row["geometry_batch_int8_s"] = row["fovea_tip_onnx_int8_geometry_batch_s"]
    row["goal_batch1_ms"] = GOAL_BATCH1_MS
    row["goal_geometry_batch_s"] = GOAL_GEOMETRY_BATCH_S
    return [row]
