"""retnav-train and retnav-evaluate end to end on a tiny cache, and the error statistics."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from retnav.configs import load
from retnav.errors import ConfigError
from retnav.eval.metrics import error_table, sigma2_table


@pytest.fixture(scope="module")
def tiny_cache(tmp_path_factory):
    from retnav.data.cache import prepare_cache
    from retnav.data.collect import collect

    out = tmp_path_factory.mktemp("tiny")
    app = load("collect", ["eye=open_sky", "eye.seed=7", "collect.num_eyes=2",
                           "collect.trajectories_per_eye=3", "collect.workers=1",
                           "collect.progress=false", "collect.speed_mm_s=[3.0,5.0]",
                           "prepare.image_size=32", "prepare.progress=false"])
    collect(app.world_config(), app.collect, str(out), app.eye.seed)
    prepare_cache(str(out / "open_sky"), str(out / "cache"), app.prepare)
    return out / "cache"


def test_train_export_evaluate_chain(tiny_cache, tmp_path) -> None:
    from retnav.model.export import load_predictor, read_sidecar
    from retnav.model.train import run_train

    run = tmp_path / "run"
    app = load("train", [f"data.cache_dir={tiny_cache}", f"output_dir={run}",
                         "model.input_size=32", "trainer.max_epochs=1",
                         "trainer.enable_progress_bar=false", "trainer.enable_model_summary=false",
                         "data.batch_size=8", "eval_max_samples=30", "trainer.log_every_n_steps=1",
                         "data.val_fraction=0.34"])
    s = run_train(app)
    assert (run / "checkpoints" / "last.ckpt").is_file()
    assert (run / "logs" / "metrics.csv").is_file() and any((run / "tb").iterdir())
    meta = read_sidecar(s["artifact"])
    assert meta["training"]["data"]["cache_dir"] == str(tiny_cache)
    # evaluation wrote its report, CSVs, plot, and the geometry weights into the sidecar
    ev = run / "eval"
    report = (ev / "report.md").read_text()
    assert "| paper (validation) | — | 0.058 | 0.044 | 0.087 |" in report
    assert (ev / "error_by_distance.png").stat().st_size > 5000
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
