"""The infer/train benchmarks run (small) and the pipeline hook measures what it says."""

from __future__ import annotations

import json
import math
import time

import pytest
import torch

from retnav.bench import infer
from retnav.bench import train as bench_train
from retnav.model.config import ModelConfig

pytestmark = pytest.mark.spread  # function-scoped fixtures only: spread over the workers

torch.set_num_threads(1)


def _positive(x) -> bool:
    return isinstance(x, float | int) and math.isfinite(x) and x > 0


def test_infer_small_reports_both_fusions() -> None:
    (row,) = infer.run(small=True)
    assert json.loads(json.dumps(row)) == row
    assert row["benchmark"] == "infer" and row["input_size"] == 32
    for k in ("batch1_ms", "batch1_late_fusion_ms", "geometry_batch_s",
              "geometry_batch_late_fusion_s"):
        assert _positive(row[k]), k
    assert row["n_geometry_goals"] >= 200
    # small runs the eager torch backend only; the headline figures are its recipe's fovea
    # (goal and tip views) ones
    assert row["backend"] == "torch"
    assert row["batch1_ms"] == row["fovea_tip_torch_batch1_ms"]
    assert row["batch1_early_fusion_ms"] == row["early_torch_batch1_ms"]
    assert row["geometry_batch_early_fusion_s"] == row["early_torch_geometry_batch_s"]
    assert row["batch1_late_fusion_ms"] == row["late_torch_batch1_ms"]
    assert row["geometry_batch_s"] == row["fovea_tip_torch_geometry_batch_s"]
    assert row["batch1_fovea_goal_views_ms"] == row["fovea_torch_batch1_ms"]
    assert _positive(row["geometry_batch_fovea_goal_views_s"])
    # units: 200 per-goal forwards (s) take longer than one (ms)
    assert row["geometry_batch_s"] * 1e3 > row["batch1_ms"]
    assert row["goal_batch1_ms"] == 15.0 and row["goal_geometry_batch_s"] == 1.0


def test_train_small_measures_the_real_pipeline() -> None:
    (row,) = bench_train.run(small=True)
    assert json.loads(json.dumps(row)) == row
    assert row["benchmark"] == "train" and _positive(row["model_samples_per_s"])
    assert (row["input_size"], row["batch_size"], row["fusion"]) == (32, 4, "early")
    # samples/s and the step time (ms) are the same measurement: batch / median step
    assert math.isclose(row["model_samples_per_s"], row["batch_size"] / row["model_step_ms"] * 1e3,
                        rel_tol=0.02)
    assert math.isclose(row["pipeline_ratio"],
                        row["pipeline_samples_per_s"] / row["model_samples_per_s"], rel_tol=0.02)
    # the real RetinaDataModule over a freshly recorded cache; the ratio is a measured figure
    assert _positive(row["pipeline_samples_per_s"]) and _positive(row["pipeline_ratio"])
    assert "RetinaDataModule" in row["pipeline"]


def test_pipeline_hook_is_bounded_by_a_slow_loader() -> None:
    cfg = ModelConfig(input_size=32)
    batch = bench_train._synthetic_batch(cfg, 2, "cpu")

    def slow_loader(n: int, delay_s: float):
        for _ in range(n):
            time.sleep(delay_s)
            yield batch

    # Each batch of 2 takes at least 0.1 s to arrive, so at most 20 samples/s can get through.
    pps = bench_train.pipeline_samples_per_s(slow_loader(4, 0.1), model_cfg=cfg, n_batches=3,
                                             warmup=1)
    assert 0 < pps <= 20.0
    (row,) = bench_train.run(small=True, loader=[batch] * 10)
    assert _positive(row["pipeline_ratio"]) and row["batch_size"] == 2


def test_infer_int8_predictor_runs_the_headline_fovea(tmp_path) -> None:
    """The full benchmark's int8 column: the headline fovea exported, quantized on random
    probes, recorded in its sidecar and loaded as ``onnx_int8``."""
    import numpy as np

    from retnav.model.export import export_model, read_sidecar
    from retnav.model.module import RetNavModule

    h, w = 120, 160
    module = RetNavModule(infer._model_config("fovea_tip", 32, (h, w))).eval()
    art = export_model(module, tmp_path / "a", cache_manifest_hash=None)
    pred = infer._int8_predictor(art, module.cfg)
    assert "onnx_int8" in read_sidecar(art)["files"]
    infer._calibrate(pred, h, w)
    d, sd = pred.predict(np.zeros((h, w, 3), np.uint8), np.array([[80.0, 60.0], [40.0, 30.0]]))
    assert d.shape == sd.shape == (2, 3) and np.isfinite(d).all() and (sd > 0).all()
