"""Lightning DDP over 2 CPU processes with the gloo backend (a few steps, synthetic data)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).with_name("ddp_smoke.py")


def _rows_within(last_mm: float) -> int:
    """How many of ddp_smoke's 8 validation rows have |d| < last_mm, counted here."""
    import importlib.util

    import torch

    from retnav.model.config import ModelConfig

    spec = importlib.util.spec_from_file_location("ddp_smoke", SCRIPT)
    smoke = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(smoke)
    d = smoke.Synthetic(8, 2, ModelConfig(input_size=smoke.SIZE).bin_spec()).d
    return int((torch.linalg.vector_norm(d, dim=1) < last_mm).sum())


def test_two_process_gloo_ddp_keeps_replicas_identical(tmp_path: Path) -> None:
    out = tmp_path / "out.json"
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONWARNINGS="ignore")
    for k in ("LOCAL_RANK", "RANK", "WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT", "NODE_RANK"):
        env.pop(k, None)
    proc = subprocess.run([sys.executable, str(SCRIPT), str(out), str(tmp_path)],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(out.read_text())
    assert res["world_size"] == 2 and res["backend"] == "gloo" and res["global_step"] == 3
    # Each rank saw different batches; synchronised gradients keep the weights identical.
    a, b = res["checksums"]
    assert a == b
    m = res["metrics"]
    # The validation set (8 rows, 4 per rank) is split over the ranks; the metrics count all
    # 8, i.e. they were reduced over both processes, and both ranks report the same value.
    assert m["val/n_samples"] == 8.0
    assert m["val/n_last2mm"] == _rows_within(2.0) == 8
    assert res["val_mae_per_rank"][0] == res["val_mae_per_rank"][1]
    for k in ("val/mae_x_mm", "val/mae_y_mm", "val/mae_z_mm", "val/mae_last2mm_x_mm",
              "train/ce_x"):
        assert k in m and m[k] == m[k] and m[k] > 0
