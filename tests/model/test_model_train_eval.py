"""retnav-train and retnav-evaluate end to end on a tiny cache, and the error statistics."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

import retnav
from retnav.configs import load
from retnav.errors import ConfigError
from retnav.eval.metrics import error_table, sigma2_table

COLLECT = ["eye=open_sky", "eye.seed=7", "collect.num_eyes=2", "collect.trajectories_per_eye=3",
           "collect.workers=1", "collect.progress=false", "collect.speed_mm_s=[3.0,5.0]",
           "prepare.image_size=32", "prepare.progress=false"]


@pytest.fixture(scope="module")
def tiny_cache(tmp_path_factory):
    from retnav.pipelines import run_collect

    out = tmp_path_factory.mktemp("tiny")
    got = run_collect(load("collect", [*COLLECT, f"output_dir={out}", "stage=all",
                                       f"cache_dir={out / 'cache'}"]))
    assert got["cache"] == str(out / "cache") and got["config_file"] == "config.yaml"
    return out / "cache"


@pytest.fixture(scope="module")
def trained(tiny_cache, tmp_path_factory):
    """One tiny run of the retnav-train pipeline: train, export, evaluate."""
    from retnav.pipelines import train_export_evaluate

    run = tmp_path_factory.mktemp("train") / "run"
    app = load("train", [f"data.cache_dir={tiny_cache}", f"output_dir={run}",
                         "model.input_size=32", "trainer.max_epochs=1",
                         "trainer.enable_progress_bar=false", "trainer.enable_model_summary=false",
                         "data.batch_size=8", "eval_max_samples=30", "trainer.log_every_n_steps=1",
                         "data.val_fraction=0.34"])
    return app, run, train_export_evaluate(app)


def test_collect_leaves_its_resolved_config(tiny_cache) -> None:
    from retnav.data.config import CollectApp
    from retnav.runinfo import load_run_config

    out = tiny_cache.parent
    back = load_run_config(out / "config.yaml", CollectApp)
    assert back == load("collect", [*COLLECT, f"output_dir={out}", "stage=all",
                                    f"cache_dir={out / 'cache'}"])
    run = json.loads((out / "run.json").read_text())
    assert run["version"] == retnav.__version__ and run["started_unix"] > 0


def test_train_export_evaluate_chain(trained, tiny_cache) -> None:
    from retnav.eval.config import EvaluateApp
    from retnav.model.config import TrainApp
    from retnav.model.export import load_predictor, read_sidecar
    from retnav.runinfo import load_run_config

    app, run, s = trained

    assert (run / "checkpoints" / "last.ckpt").is_file()
    assert (run / "logs" / "metrics.csv").is_file() and any((run / "tb").iterdir())
    meta = read_sidecar(s["artifact"])
    assert meta["training"]["data"]["cache_dir"] == str(tiny_cache)
    # evaluation wrote its report, CSVs, plot, and the geometry weights into the sidecar
    ev = run / "eval"
    report = (ev / "report.md").read_text()
    assert "| paper (validation) | — | 0.058 | 0.044 | 0.087 |" in report
    assert (ev / "error_by_distance.png").stat().st_size > 5000
    assert "by approach slant" in report and (ev / "slant.csv").is_file()
    rows = list(csv.DictReader(open(ev / "errors.csv")))
    assert {r["split"] for r in rows} == {"train", "val"}
    s2 = meta["sigma2_table"]
    assert len(s2["edges_mm"]) == len(s2["sigma2_mm2"]) + 1 == 6
    assert all(v > 0 for row in s2["sigma2_mm2"] for v in row)
    # the sidecar's val table agrees with errors.csv recomputed independently
    err = np.array([[float(r[f"err_{a}_mm"]) for a in "xyz"] for r in rows if r["split"] == "val"])
    assert np.allclose(np.abs(err).mean(axis=0), meta["val_error_table"]["mean_abs_mm"],
                       atol=1e-4)
    pred = load_predictor(s["artifact"])  # the updated sidecar still loads (hashes unchanged)
    assert pred.input_size == 32
    summary = json.loads((run / "train_summary.json").read_text())
    assert summary["artifact"] == s["artifact"]
    assert summary["evaluation"]["report"] == str(ev / "report.md")
    # each stage left its resolved config, which loads back into the same schema
    assert load_run_config(run / "config.yaml", TrainApp) == app
    back = load_run_config(ev / "config.yaml", EvaluateApp)
    assert back.artifact == s["artifact"] and back.max_samples == 30 and back.write_sidecar
    assert json.loads((ev / "summary.json").read_text())["foreign_cache"] is False
    # groups.csv (pandas) agrees with the sidecar's validation table (numpy)
    groups = list(csv.DictReader(open(ev / "groups.csv")))
    for g, row in zip(meta["val_error_table"]["groups"],
                      [r for r in groups if r["split"] == "val" and r["axis"] == "z"],
                      strict=True):
        assert g["label"] == row["group_mm"] and g["n"] == int(row["n"])
        if g["n"]:
            assert abs(g["mean_abs_mm"][2] - float(row["mean_abs_mm"])) < 1e-5
            assert abs(g["std_mm"][2] - float(row["std_mm"])) < 1e-5


def test_slant_frame_groups_z_error_by_approach_slant() -> None:
    import pandas as pd

    from retnav.eval.evaluate import ERROR_COLUMNS, error_frame, slant_frame

    # straight down, 45 degrees, sideways; one sample too far from the goal to count and one
    # at the goal (no slant)
    truth = np.array([[0.0, 0.0, -0.5], [0.3, 0.0, -0.3], [0.0, -0.6, 0.0], [0.0, 0.0, -3.0],
                      [0.0, 0.0, -0.2], [0.0, 0.0, 0.0]])
    err = np.array([[0, 0, 0.08], [0, 0, -0.02], [0, 0, -0.1], [0, 0, 5.0], [0, 0, -0.04],
                    [0, 0, 1.0]])
    ids = np.arange(6)
    errors = error_frame("val", truth + err, truth, ids, ids, ids)
    assert list(errors.columns) == ERROR_COLUMNS
    t = slant_frame(pd.concat([errors]), within_mm=1.0).set_index("slant")
    assert list(t.index) == ["0-0.3", "0.3-0.6", "0.6-0.85", "0.85-1"]
    assert list(t["n"]) == [2, 0, 1, 1]
    assert np.isclose(t.loc["0-0.3", "mean_z_mm"], 0.02)
    assert np.isclose(t.loc["0-0.3", "mean_abs_z_mm"], 0.06)
    assert np.isclose(t.loc["0.6-0.85", "mean_z_mm"], -0.02)  # slant 0.707
    assert np.isclose(t.loc["0.85-1", "mean_z_mm"], -0.1)  # slant exactly 1 is in the last
    assert np.isnan(t.loc["0.3-0.6", "mean_z_mm"])


def test_resume_auto_continues_from_the_last_checkpoint(tiny_cache, tmp_path) -> None:
    from retnav.model.train import run_train

    run = tmp_path / "run"
    base = [f"data.cache_dir={tiny_cache}", f"output_dir={run}", "model.input_size=32",
            "trainer.enable_progress_bar=false", "trainer.enable_model_summary=false",
            "data.batch_size=8", "export=false", "evaluate=false", "model.schedule=constant"]
    first = run_train(load("train", [*base, "trainer.max_epochs=1"]))
    second = run_train(load("train", [*base, "trainer.max_epochs=2", "resume=auto"]))
    assert second["global_steps"] == 2 * first["global_steps"]


def test_error_table_matches_hand_computed_groups() -> None:
    dist = np.array([0.1, 0.2, 0.7, 1.5, 3.0, 9.0])
    err = np.array([[0.01, -0.02, 0.03], [-0.03, 0.02, -0.01], [0.1, 0.0, 0.0],
                    [0.0, 0.2, 0.0], [0.0, 0.0, -0.3], [1.0, 1.0, 1.0]])
    t = error_table(err, dist, [0, 0.5, 1, 2, 4, math.inf], last_mm=2.0)
    g0 = t["groups"][0]
    assert g0["n"] == 2 and np.allclose(g0["mean_abs_mm"], [0.02, 0.02, 0.02])
    assert np.allclose(g0["mean_mm"], [-0.01, 0.0, 0.01])
    assert np.allclose(g0["sigma2_mm2"], [(1e-4 + 9e-4) / 2, 4e-4, (9e-4 + 1e-4) / 2])
    assert [g["n"] for g in t["groups"]] == [1 + 1, 1, 1, 1, 1]
    assert t["n_last"] == 4 and np.allclose(t["mean_abs_last_mm"], np.abs(err[:4]).mean(0))
    assert t["groups"][-1]["label"] == "4+"
    # an empty group borrows its nearest neighbour's variance
    t2 = error_table(err[:2], dist[:2], [0, 0.5, 1, math.inf])
    s2 = sigma2_table(t2)
    assert s2["sigma2_mm2"][1] == s2["sigma2_mm2"][0] == s2["sigma2_mm2"][2]


def test_bad_evaluate_and_train_configs_are_refused() -> None:
    with pytest.raises(ConfigError, match="groups_mm"):
        load("evaluate", ["groups_mm=[0.0,2.0,1.0]"])
    with pytest.raises(ConfigError, match="resume"):
        load("train", ["resume=/no/such.ckpt"])
    with pytest.raises(ConfigError, match="evaluate"):
        load("train", ["export=false", "evaluate=true"])


@pytest.fixture(scope="module")
def foreign_cache(tiny_cache, tmp_path_factory):
    """A cache the model was not trained on: one of the training's shards, copied elsewhere
    and prepared again through retnav-prepare's function (its manifest digest differs)."""
    import shutil

    from retnav.cli import run_prepare

    src = tmp_path_factory.mktemp("foreign")
    shard = sorted((tiny_cache.parent / "open_sky").glob("*.mcap"))[0]
    shutil.copy(shard, src / shard.name)
    got = run_prepare(load("prepare", [f"input_dir={src}", f"output_dir={src / 'cache'}",
                                       "prepare.image_size=32", "prepare.progress=false"]))
    assert got["config_file"] == "config.yaml"
    return src / "cache"


def test_prepare_leaves_its_resolved_config_in_the_cache(foreign_cache) -> None:
    from retnav.data.cache import load_cache
    from retnav.data.config import PrepareApp
    from retnav.runinfo import load_run_config

    back = load_run_config(foreign_cache, PrepareApp)
    assert back.output_dir == str(foreign_cache) and back.prepare.image_size == 32
    assert load_cache(str(foreign_cache)).manifest["n_samples"] > 0  # the cache still loads


def _evaluate_foreign(artifact, cache, out, *extra):
    from retnav.eval.evaluate import run_evaluate

    return run_evaluate(load("evaluate", [f"artifact={artifact}", f"cache_dir={cache}",
                                          f"output_dir={out}", "progress=false", *extra]))


def test_a_foreign_cache_is_one_test_split_and_leaves_the_sidecar(trained, foreign_cache,
                                                                  tmp_path) -> None:
    from retnav.data.cache import load_cache
    from retnav.model.export import SIDECAR_NAME

    _, _, s = trained
    sidecar = Path(s["artifact"]) / SIDECAR_NAME
    before = sidecar.read_bytes()
    out = _evaluate_foreign(s["artifact"], foreign_cache, tmp_path / "o")
    assert out["foreign_cache"] is True and out["splits"] == ["test"]
    assert out["sidecar_written"] is False and sidecar.read_bytes() == before
    rows = list(csv.DictReader(open(tmp_path / "o" / "errors.csv")))
    assert {"distance_mm", "err_x_mm", "err_y_mm", "err_z_mm"} <= rows[0].keys()
    assert {r["split"] for r in rows} == {"test"}
    # all of the cache's in-range rows, not a trajectory split of it
    in_range = np.asarray(load_cache(str(foreign_cache)).arrays["in_range"])
    assert sorted(int(r["row"]) for r in rows) == np.flatnonzero(in_range).tolist()
    assert "is not the one the model was trained on" in (tmp_path / "o" / "report.md").read_text()
    # asked explicitly, it writes the test split's tables, saying they are foreign
    out = _evaluate_foreign(s["artifact"], foreign_cache, tmp_path / "o2", "write_sidecar=true")
    meta = json.loads(sidecar.read_text())
    assert out["sidecar_written"] and meta["val_error_table"]["split"] == "test"
    assert meta["evaluation"]["foreign_cache"] is True
    assert meta["evaluation"]["cache_manifest_hash"] != meta["cache_manifest_hash"]
