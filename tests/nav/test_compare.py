"""retnav-compare: navigation runs side by side, counted from each run's trials.csv."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from retnav.configs import load
from retnav.errors import ConfigError, DataError
from retnav.nav.compare import find_runs, json_safe, run_compare
from retnav.nav.runner import TrialResult, run_protocol, write_trials_csv


def _result(i: int, stop: float, lowest: float, xy: tuple[float, float], status: str = "reached",
            landed: bool = False) -> TrialResult:
    return TrialResult("p", i, 300.0, 200.0, status=status, reached=status == "reached",
                       landed=landed, hit=lowest < 0.0, x_error_mm=xy[0], y_error_mm=xy[1],
                       xy_error_mm=math.hypot(*xy), final_clearance_mm=stop,
                       min_clearance_mm=lowest, time_s=5.0 + i)


def _run(path: Path, results: list[TrialResult], **summary: Any) -> None:
    path.mkdir(parents=True)
    write_trials_csv(path / "trials.csv", results)
    s = {"protocol": "open_sky_cc", "predictor": "network", "predictor_path": "A",
         "eye_kind": "open_sky", "eye_seed": 100, "stop_height_mm": 0.1}
    s.update(summary)
    (path / "summary.json").write_text(json.dumps(s))
    (path / "run.json").write_text(json.dumps({"command": [
        "retnav-navigate", "protocol=open_sky_cc", "geometry.shared_error_scale=0.5",
        f"output_dir={path}", "progress=false"]}))


def _two_runs(tmp_path: Path) -> tuple[list[TrialResult], list[TrialResult]]:
    a = [_result(0, 0.05, 0.05, (0.01, 0.02), landed=True),
         _result(1, 0.30, -0.04, (0.03, 0.00)),
         _result(2, math.nan, math.nan, (math.nan, math.nan), status="safe_stop"),
         # a trial that raised: counted apart, as the runner's summary does
         _result(3, 0.0, -1.0, (0.5, 0.5), status="failed")]
    b = [_result(0, 0.12, 0.10, (0.02, 0.02), landed=True)]
    _run(tmp_path / "a", a)
    _run(tmp_path / "b", b, eye_seed=102)
    return a, b


def test_the_table_counts_the_trials_truth(tmp_path: Path) -> None:
    a, _ = _two_runs(tmp_path)
    app = load("compare", [f"runs=[{tmp_path / 'a'},{tmp_path / 'b'}]", "labels=[one,two]",
                           f"output_dir={tmp_path / 'out'}"])
    s = run_compare(app)
    one, two = s["runs"]
    assert (one["label"], two["label"], two["eye_seed"]) == ("one", "two", 102)
    assert (one["trials"], one["reached"], one["landed"], one["hits"], one["safe_stops"],
            one["timeouts"], one["failed"]) == (4, 2, 1, 1, 1, 0, 1)
    # a trial without a stop (NaN) takes no part in the means and minima
    assert one["mean_x_error_mm"] == pytest.approx(0.02)
    assert one["final_clearance_mean_mm"] == pytest.approx(0.175)
    assert one["final_clearance_min_mm"] == pytest.approx(0.05)
    assert one["lowest_mm"] == pytest.approx(-0.04)
    assert one["mean_time_s"] == pytest.approx(np.mean([r.time_s for r in a[:3]]))
    out = tmp_path / "out"
    for f in s["files"]:
        assert (out / f).stat().st_size > 0
    md = (out / "compare.md").read_text()
    assert "| one (open_sky_cc) |" in md and "| 2/4 | 1 | 1 | 1, 0, 1 |" in md
    assert (out / "config.yaml").is_file() and (out / "run.json").is_file()
    import pandas as pd

    t = pd.read_csv(out / "compare.csv")
    assert list(t["label"]) == ["one", "two"] and list(t["landed"]) == [1, 1]
    # the run's settings travel with its row, without the output folder
    assert t["overrides"][0] == "protocol=open_sky_cc geometry.shared_error_scale=0.5"


def test_the_stop_budget_is_averaged_and_drawn_where_the_runs_have_it(tmp_path: Path) -> None:
    """A run whose trials carry the stop's budget gets its means in the table and a strip in
    budget.png; a run without one (NaN: no retina constraint, or an older trials.csv) gets
    NaN means and no strip, and with no run having one there is no figure."""
    a = [_result(i, 0.1 + 0.01 * i, 0.05, (0.01, 0.01), landed=True) for i in range(3)]
    for i, r in enumerate(a):
        r.fit_error_mm, r.margin_mm = 0.02 * i, 0.053
        r.above_margin_mm = r.final_clearance_mm - r.fit_error_mm - r.margin_mm
    _run(tmp_path / "a", a)
    _run(tmp_path / "b", [_result(0, 0.12, 0.10, (0.02, 0.02), landed=True)])
    s = run_compare(load("compare", [f"runs=[{tmp_path / 'a'},{tmp_path / 'b'}]",
                                     f"output_dir={tmp_path / 'out'}"]))
    one, two = s["runs"]
    assert one["fit_error_mean_mm"] == pytest.approx(0.02)
    assert one["margin_mean_mm"] == pytest.approx(0.053)
    assert (one["fit_error_mean_mm"] + one["margin_mean_mm"] + one["above_margin_mean_mm"]
            == pytest.approx(one["final_clearance_mean_mm"]))
    assert math.isnan(two["fit_error_mean_mm"])
    assert "budget.png" in s["files"]
    assert (tmp_path / "out" / "budget.png").stat().st_size > 10_000
    s = run_compare(load("compare", [f"runs=[{tmp_path / 'b'}]",
                                     f"output_dir={tmp_path / 'out2'}"]))
    assert "budget.png" not in s["files"] and not (tmp_path / "out2" / "budget.png").exists()


def test_the_figure_is_drawn(tmp_path: Path) -> None:
    _two_runs(tmp_path)
    # labels that would break a Markdown table or turn on matplotlib's math mode
    run_compare(load("compare", [f"runs=[{tmp_path / 'a'},{tmp_path / 'b'}]",
                                 "labels=['a|b','$5 net']", f"output_dir={tmp_path / 'out'}"]))
    assert "| a\\|b (open_sky_cc) |" in (tmp_path / "out" / "compare.md").read_text()
    import matplotlib.image as mpimg

    img = mpimg.imread(tmp_path / "out" / "compare.png")
    assert img.shape[0] > 300 and img.shape[1] > 500
    # the landed band is drawn in green: some pixels are green-dominant
    rgb = img[..., :3]
    assert ((rgb[..., 1] > rgb[..., 0] + 0.03) & (rgb[..., 1] > rgb[..., 2] + 0.03)).any()
    # run a's hit is drawn as a red x
    assert ((rgb[..., 0] > 0.6) & (rgb[..., 1] < 0.3) & (rgb[..., 2] < 0.3)).any()


def test_a_folder_of_protocol_runs_gives_a_column_each(tmp_path: Path) -> None:
    _run(tmp_path / "all" / "open_sky_cc", [_result(0, 0.1, 0.1, (0.0, 0.0), landed=True)])
    _run(tmp_path / "all" / "open_sky_no_cc", [_result(0, -0.01, -0.02, (0.0, 0.0))],
         protocol="open_sky_no_cc")
    found = find_runs([str(tmp_path / "all")], ["net"])
    assert [lab for lab, _ in found] == ["net/open_sky_cc", "net/open_sky_no_cc"]


def test_the_printed_summary_is_strict_json(tmp_path: Path) -> None:
    _two_runs(tmp_path)
    s = run_compare(load("compare", [f"runs=[{tmp_path / 'a'}]",
                                     f"output_dir={tmp_path / 'out'}"]))
    text = json.dumps(json_safe(s), allow_nan=False)
    assert json.loads(text)["runs"][0]["label"] == "a"


@pytest.mark.parametrize("overrides, field", [
    (["runs=[]"], "runs"),
    (["runs=[x,y]", "labels=[one]"], "labels"),
    (["runs=[x]", "ceiling_mm=0"], "ceiling_mm"),
])
def test_bad_configs_are_refused_by_name(overrides: list[str], field: str) -> None:
    with pytest.raises(ConfigError, match=field):
        run_compare(load("compare", overrides))


def test_a_folder_without_a_run_is_refused(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    with pytest.raises(ConfigError, match=r"runs\[0\].*summary.json"):
        run_compare(load("compare", [f"runs=[{tmp_path / 'empty'}]"]))


def test_an_old_trials_table_is_refused_naming_the_file(tmp_path: Path) -> None:
    _two_runs(tmp_path)
    (tmp_path / "a" / "trials.csv").write_text("trial,status\n0,reached\n")
    with pytest.raises(DataError, match=r"a/trials.csv.*landed"):
        run_compare(load("compare", [f"runs=[{tmp_path / 'a'}]"]))


def test_a_real_run_compares(tmp_path: Path) -> None:
    """The runner's own outputs are what compare reads (a schema drift fails here)."""
    nav_out = tmp_path / "nav"
    run_protocol(load("navigate", ["protocol=open_sky_cc", "predictor=oracle",
                                   "protocol.n_goals=1", "progress=false",
                                   f"output_dir={nav_out}"]))
    s = run_compare(load("compare", [f"runs=[{nav_out}]", f"output_dir={tmp_path / 'out'}"]))
    (row,) = s["runs"]
    summary = json.loads((nav_out / "summary.json").read_text())
    assert (row["protocol"], row["predictor"], row["trials"]) == ("open_sky_cc", "oracle", 1)
    assert (row["reached"], row["landed"], row["hits"]) == \
        (summary["reached"], summary["landed"], summary["hits"])
    assert row["final_clearance_mean_mm"] == pytest.approx(summary["final_clearance_mean_mm"],
                                                           abs=1e-6)


def _cli(*args: str) -> Any:
    import subprocess
    import sys

    code = ("import sys; from retnav.cli import compare_main; "
            f"sys.argv = ['retnav-compare', *{list(args)!r}]; compare_main()")
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)


def test_the_command_prints_strict_json_last_and_refuses_bad_input(tmp_path: Path) -> None:
    _two_runs(tmp_path)
    ok = _cli(f"runs=[{tmp_path / 'a'},{tmp_path / 'b'}]", f"output_dir={tmp_path / 'out'}")
    assert ok.returncode == 0, ok.stderr
    last = ok.stdout.strip().splitlines()[-1]
    assert [r["label"] for r in json.loads(last)["runs"]] == ["a", "b"]
    assert "NaN" not in last
    bad = _cli(f"runs=[{tmp_path / 'nowhere'}]")
    assert bad.returncode == 2 and "error:" in bad.stderr and "runs[0]" in bad.stderr
