"""Every command's resolved config.yaml and run.json, and its logging (-q, INFO default)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

import retnav
from retnav.configs import load
from retnav.runinfo import load_run_config, write_run_files


@pytest.mark.parametrize("name", ["render", "collect", "prepare", "train", "evaluate",
                                  "navigate"])
def test_each_schema_round_trips_through_config_yaml(name, tmp_path) -> None:
    app = load(name, ["eye.seed=4"] if name in ("render", "collect", "navigate") else [])
    files = write_run_files(tmp_path, app)
    assert files == {"config_file": "config.yaml", "run_file": "run.json"}
    assert "${" not in (tmp_path / "config.yaml").read_text()  # resolved, no interpolation
    assert load_run_config(tmp_path, type(app)) == app
    run = json.loads((tmp_path / "run.json").read_text())
    assert run["version"] == retnav.__version__
    assert {"git_commit", "command", "command_line", "started", "started_unix"} <= run.keys()


def test_a_changed_config_yaml_is_still_checked(tmp_path) -> None:
    from retnav.errors import ConfigError
    from retnav.sim.config import RenderApp

    write_run_files(tmp_path, load("render"))
    text = (tmp_path / "config.yaml").read_text().replace("kind: open_sky", "kind: closed")
    (tmp_path / "config.yaml").write_text(text)
    with pytest.raises(ConfigError, match="eye.kind='closed'"):
        load_run_config(tmp_path, RenderApp)


def _collect(tmp_path, *flags: str) -> subprocess.CompletedProcess:
    args = ["eye=open_sky", "eye.seed=5", "collect.num_eyes=1", "collect.trajectories_per_eye=1",
            "collect.workers=1", "collect.progress=false", "collect.speed_mm_s=[4.0,6.0]",
            f"output_dir={tmp_path / 'rec'}", *flags]
    return subprocess.run([sys.executable, "-c", "from retnav.cli import collect_main; "
                           "collect_main()", *args], capture_output=True, text=True,
                          cwd=tmp_path, timeout=300, check=True)


def test_collect_logs_at_info_quiet_with_q_and_keeps_its_config(tmp_path) -> None:
    from retnav.data.config import CollectApp

    first = _collect(tmp_path)
    assert "[retnav.pipelines] 1 shard(s)" in first.stderr
    out = json.loads(first.stdout.strip().splitlines()[-1])
    assert out["config_file"] == "config.yaml" and len(out["shards"]) == 1
    back = load_run_config(tmp_path / "rec", CollectApp)
    assert (back.eye.seed, back.collect.trajectories_per_eye) == (5, 1)
    quiet = _collect(tmp_path, "-q")  # the shard is complete: skipped, and nothing logged
    assert "[retnav.pipelines]" not in quiet.stderr
    assert json.loads(quiet.stdout.strip().splitlines()[-1])["skipped"] == out["shards"]
