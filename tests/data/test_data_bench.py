"""`retnav-bench dataset` and `collect` (small): their JSON fields, units and arithmetic."""

import json
import math

from retnav.bench import run_benchmark


def _json_row(row: dict) -> dict:
    assert json.loads(json.dumps(row)) == row  # one JSON object per line, as printed
    return row


def test_dataset_benchmark_runs_small():
    (row,) = run_benchmark("dataset", small=True)
    _json_row(row)
    assert row["benchmark"] == "dataset"
    assert (row["n_samples"], row["batch_size"], row["image_size"], row["processes"]) == (
        2048, 256, 128, 1)
    assert math.isfinite(row["samples_per_s"]) and row["samples_per_s"] > 0
    assert row["goal_samples_per_s"] == 5000.0


def test_collect_benchmark_runs_small():
    (row,) = run_benchmark("collect", small=True)
    _json_row(row)
    assert row["benchmark"] == "collect"
    # small: one trajectory per worker, one eye per worker
    assert row["trajectories"] == row["workers"] >= 1
    assert row["frames"] >= row["trajectories"] * 2
    # the rates are the counts over the wall time, in the units their names say
    wall = row["wall_s"]
    assert math.isclose(row["frames_per_s"], row["frames"] / wall, rel_tol=0.02, abs_tol=0.1)
    assert math.isclose(row["trajectories_per_min"], row["trajectories"] / wall * 60,
                        rel_tol=0.02, abs_tol=0.01)
    assert math.isclose(row["paper_open_sky_minutes"], 1800 / row["trajectories_per_min"],
                        rel_tol=0.02, abs_tol=0.1)
    assert math.isclose(row["mean_frames_per_trajectory"],
                        row["frames"] / row["trajectories"], abs_tol=0.05)
    # a JPEG-95 640x480 frame plus its state messages: tens to hundreds of kB
    assert 0.005 < row["mb_per_frame"] < 1.0
