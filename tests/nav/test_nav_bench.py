"""`retnav-bench navigate` and `safety` at tiny size: their JSON fields, units and values."""

from __future__ import annotations

import math

import pytest

from retnav.bench import navigate as bench_navigate
from retnav.bench import safety as bench_safety


def test_navigate_benchmark_small() -> None:
    (row,) = bench_navigate.run(small=True)
    assert set(row) >= {"benchmark", "protocol", "n_goals", "oracle_period_wall_ms",
                        "realtime_factor_oracle", "goal_realtime_factor_oracle",
                        "control_period_wall_ms", "control_loop_ms",
                        "goal_control_period_wall_ms",
                        "control_period_ms", "network", "input_size"}
    assert (row["benchmark"], row["protocol"], row["n_goals"]) == ("navigate",
                                                                   "intact_mpc_300um", 1)
    # the simulated period is the robot's (15 Hz by default), in ms
    assert row["control_period_ms"] == pytest.approx(1000.0 / 15.0, abs=1e-3)
    assert row["goal_control_period_wall_ms"] == 66.7 and row["goal_realtime_factor_oracle"] == 20
    # the real-time factor is simulated time per wall time: period / wall time of a period
    # (both rounded: the factor to 0.1, the wall time to 0.01 ms)
    assert row["realtime_factor_oracle"] == pytest.approx(
        row["control_period_ms"] / row["oracle_period_wall_ms"], rel=0.01, abs=0.051)
    # wall times per period in ms: a period costs at least a solve (> 0.1 ms) and, with the
    # oracle on 2 cores, far less than a second
    assert 0.1 < row["oracle_period_wall_ms"] < 1000.0
    # the oracle loop renders nothing, so it is cheaper per period than the network loop
    assert row["oracle_period_wall_ms"] < row["control_period_wall_ms"]
    assert row["network"].startswith("untrained ResNet-18") and row["input_size"] == 128
    # the loop's share excludes the world's rendering and stepping: positive, and smaller
    assert 0.0 < row["control_loop_ms"] < row["control_period_wall_ms"]


def test_safety_benchmark_small() -> None:
    rows = bench_safety.run(small=True)
    assert [r["protocol"] for r in rows] == ["force_mpc", "force_drift", "fault_campaign"]
    camp = rows.pop()
    assert set(camp) == {"benchmark", "protocol", "trials", "retina_contacts",
                         "max_scleral_force_mN", "unsafe_trials", "per_fault",
                         "corrupt_artifact_refused"}
    assert camp["benchmark"] == "safety" and camp["trials"] == len(bench_safety.SMALL_FAULTS)
    assert list(camp["per_fault"]) == bench_safety.SMALL_FAULTS
    assert camp["retina_contacts"] == 0 and camp["unsafe_trials"] == 0
    assert camp["corrupt_artifact_refused"] is True
    for f in camp["per_fault"].values():
        assert f["trials"] == 1 and f["faulted_trials"] == 1 and f["retina_contacts"] == 0
        # each of these faults is met in the period it hits (a hold or a rejection)
        assert f["max_reaction_s"] == 0.0 and f["reaction_within_period"] is True
        assert 0.0 < f["max_scleral_force_mN"] < 115.0
    for r in rows:
        assert set(r) == {"benchmark", "protocol", "n_goals", "hits", "reached",
                          "mean_scleral_force_mN", "max_scleral_force_mN", "safe_limit_mN",
                          "force_above_safe_limit", "paper"}
        assert r["benchmark"] == "safety" and r["n_goals"] == 1
        assert r["paper"] == bench_safety.PAPER[r["protocol"]]
        # the limit is the sclera config's (mN), and the oracle stays far below it
        assert r["safe_limit_mN"] == 115.0 and r["force_above_safe_limit"] is False
        assert r["hits"] == 0 and 0 <= r["reached"] <= 1
        assert isinstance(r["mean_scleral_force_mN"], float)
        assert math.isfinite(r["mean_scleral_force_mN"])
        assert 0.0 < r["mean_scleral_force_mN"] <= r["max_scleral_force_mN"]
        assert r["max_scleral_force_mN"] < r["paper"]["max_below_mN"]
