"""`retnav-bench navigate` and `safety` run at tiny size and print what they promise."""

from __future__ import annotations

import math

from retnav.bench import navigate as bench_navigate
from retnav.bench import safety as bench_safety


def _pos(v) -> bool:
    return isinstance(v, float) and math.isfinite(v) and v > 0


def test_navigate_benchmark_small() -> None:
    (row,) = bench_navigate.run(small=True)
    assert row["benchmark"] == "navigate"
    assert _pos(row["control_period_wall_ms"]) and _pos(row["realtime_factor_oracle"])
    # the oracle loop renders nothing, so it is cheaper per period than the network loop
    assert row["oracle_period_wall_ms"] < row["control_period_wall_ms"]


def test_safety_benchmark_small() -> None:
    rows = bench_safety.run(small=True)
    assert [r["protocol"] for r in rows] == ["force_mpc", "force_drift"]
    for r in rows:
        assert 0.0 <= r["max_scleral_force_mN"] < r["safe_limit_mN"]
