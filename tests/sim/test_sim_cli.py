import json
import subprocess
import sys

import numpy as np

from retnav.bench import run_benchmark
from retnav.cli import render_frame
from retnav.configs import load


def test_render_frame_writes_png_and_summary(tmp_path):
    app = load("render", ["eye=intact", "eye.seed=3", "tip.clearance_mm=0.5",
                          f"output={tmp_path / 'frame.png'}"])
    out = render_frame(app)
    assert (tmp_path / "frame.png").stat().st_size > 10_000
    assert (tmp_path / "frame_side.png").exists() and (tmp_path / "frame_with_side.png").exists()
    assert abs(out["tip_clearance_mm"] - 0.5) < 1e-3
    assert len(out["tip_px"]) == 2 and len(out["shadow_tip_px"]) == 2
    assert 5.0 < np.hypot(*np.subtract(out["shadow_tip_px"], out["tip_px"])) < 60.0


def test_retnav_render_console_script_last_line_is_json(tmp_path):
    exe = [sys.executable, "-c", "from retnav.cli import render_main; render_main()"]
    res = subprocess.run(exe + ["eye=open_sky", "eye.seed=1", "tip.clearance_mm=0.05",
                                f"output={tmp_path / 'f.png'}", "side_view=false"],
                         capture_output=True, text=True, cwd=tmp_path, check=True)
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert {"tip_px", "shadow_tip_px", "tip_clearance_mm"} <= out.keys()
    assert out["tip_shadow_gap_px"] < 3.0
    # the resolved config beside the frame loads back into the same schema
    from retnav.runinfo import load_run_config
    from retnav.sim.config import RenderApp

    assert out["config_file"] == "config.yaml"
    assert load_run_config(tmp_path / "config.yaml", RenderApp) == load(
        "render", ["eye=open_sky", "eye.seed=1", "tip.clearance_mm=0.05",
                   f"output={tmp_path / 'f.png'}", "side_view=false"])
    run = json.loads((tmp_path / "run.json").read_text())
    assert run["command"][1:] == ["eye=open_sky", "eye.seed=1", "tip.clearance_mm=0.05",
                                  f"output={tmp_path / 'f.png'}", "side_view=false"]


def test_bad_override_exits_with_a_clear_message(tmp_path):
    exe = [sys.executable, "-c", "from retnav.cli import render_main; render_main()"]
    res = subprocess.run(exe + ["eye.semi_axes_mm=[-1.0,12.0]"], capture_output=True,
                         text=True, cwd=tmp_path)
    assert res.returncode == 2
    assert "eye.semi_axes_mm=[-1.0, 12.0] is invalid" in res.stderr


def test_render_benchmark_runs_small():
    (row,) = run_benchmark("render", small=True)
    assert json.loads(json.dumps(row)) == row
    assert row["benchmark"] == "render" and row["frames_per_s"] > 0
    assert (row["width"], row["height"], row["n_frames"]) == (640, 480, 10)
    per_kind = []
    for kind in ("open_sky", "intact"):
        med, p90 = row[f"ms_per_frame_median_{kind}"], row[f"ms_per_frame_p90_{kind}"]
        assert 0 < med <= p90 + 1e-3 and row[f"background_rebuild_ms_median_{kind}"] > 0
        # frames/s is 1 / the median frame time in ms (both rounded to 3 decimals)
        assert abs(row[f"frames_per_s_{kind}"] - 1e3 / med) <= 1e-3 * 1e3 / med + 2e-3
        per_kind.append(row[f"frames_per_s_{kind}"])
    assert abs(row["frames_per_s"] - sum(per_kind) / 2) < 0.01  # the median of two kinds
