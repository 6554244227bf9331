"""The navigation runner end to end with the oracle: every protocol, outputs, failures."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from retnav.configs import load
from retnav.nav.config import ALL_PROTOCOLS
from retnav.nav.runner import Navigator, goal_grid, run_protocol

SUMMARY_KEYS = ("protocol", "n_goals", "reached", "hits", "mean_x_error_mm", "mean_y_error_mm",
                "mean_time_s", "mean_scleral_force_mN", "max_scleral_force_mN")


def _app(tmp_path, protocol: str, n: int = 2, *extra: str):
    return load("navigate", [f"protocol={protocol}", "predictor=oracle", f"protocol.n_goals={n}",
                             f"output_dir={tmp_path / protocol}", "progress=false", *extra])


@pytest.mark.parametrize("protocol", ALL_PROTOCOLS)
def test_each_protocol_runs_end_to_end_with_the_oracle(tmp_path, protocol) -> None:
    app = _app(tmp_path, protocol)
    s = run_protocol(app)
    out = tmp_path / protocol
    for k in SUMMARY_KEYS:
        assert k in s, k
    assert s["protocol"] == protocol and s["n_goals"] == 2
    assert json.loads((out / "summary.json").read_text())["protocol"] == protocol
    rows = list(csv.DictReader(open(out / "trials.csv")))
    assert len(rows) == 2 and {r["status"] for r in rows} <= {"reached", "timeout", "safe_stop",
                                                               "failed"}
    assert s["failed"] == 0, s["errors"]
    # physical sanity on the truth: forces never above the safe limit, errors finite
    assert s["max_scleral_force_mN"] < 115.0
    assert np.isfinite(s["mean_x_error_mm"]) and np.isfinite(s["mean_y_error_mm"])
    report = (out / "report.md").read_text()
    assert "| protocol | goals | reached |" in report and protocol in report
    for png in ("landing.png", "forces.png", "side.png"):
        assert (out / png).stat().st_size > 10_000, png


def test_the_oracle_reaches_intact_goals_without_hits(tmp_path) -> None:
    s = run_protocol(_app(tmp_path, "intact_mpc_300um", 3))
    assert s["reached"] == 3, s
    assert s["hits"] == 0
    assert s["mean_x_error_mm"] < 0.05 and s["mean_y_error_mm"] < 0.05


def test_a_goal_off_the_view_fails_alone_with_a_clear_error(tmp_path) -> None:
    app = _app(tmp_path, "intact_mpc_300um", 2).validate()
    nav = Navigator(app)
    bad, _ = nav.run_trial(0, np.array([-20.0, 100.0]))
    assert bad.status == "failed" and "outside" in bad.error and "-20.0" in bad.error
    corner, _ = nav.run_trial(1, np.array([2.0, 2.0]))  # its 200 samples leave the image
    assert corner.status == "failed" and "outside the 640x480 image" in corner.error
    good, _ = nav.run_trial(2, np.array([320.0, 240.0]))
    assert good.status in ("reached", "timeout", "safe_stop") and not good.error


def test_goal_grid_spans_the_area() -> None:
    g = goal_grid(20, (80.0, 60.0), np.array([320.0, 240.0]))
    assert g.shape == (20, 2)
    assert np.allclose(g.min(axis=0), [280.0, 210.0]) and np.allclose(g.max(axis=0), [360, 270])
    assert len({tuple(r) for r in g}) == 20


def test_recording_per_trial_is_a_valid_mcap(tmp_path) -> None:
    from retnav.data.mcap_io import verify_recording

    app = _app(tmp_path, "intact_mpc_300um", 1, "protocol.record=true", "protocol.record_every=5")
    run_protocol(app)
    rec = tmp_path / "intact_mpc_300um" / "recordings" / "trial_000.mcap"
    info = verify_recording(str(rec))
    assert info["n_frames"] > 3


def test_bad_protocol_values_are_refused(tmp_path) -> None:
    from retnav.errors import ConfigError

    with pytest.raises(ConfigError, match="protocol.n_goals"):
        _app(tmp_path, "intact_mpc_300um", 0)
    with pytest.raises(ConfigError, match="predictor.path"):
        load("navigate", ["predictor=network"])


def test_protocol_all_runs_rows_through_the_cli(tmp_path) -> None:
    import subprocess
    import sys
    from pathlib import Path

    exe = Path(sys.executable).parent / "retnav-navigate"
    out = tmp_path / "all"
    r = subprocess.run([str(exe), "protocol=all", "protocol.rows=[intact_mpc_300um,open_sky_cc]",
                        "protocol.n_goals=1", f"output_dir={out}", "progress=false"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    for row in ("intact_mpc_300um", "open_sky_cc"):
        assert json.loads((out / row / "summary.json").read_text())["n_goals"] == 1
    report = (out / "report.md").read_text()
    assert "intact_mpc_300um" in report and "open_sky_cc" in report
    assert "intact_mpc_300um/landing.png" in report
