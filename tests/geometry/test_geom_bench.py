"""`retnav-bench geometry --small` runs and reports its figures."""

from __future__ import annotations

import math

from retnav.bench.geometry import run


def test_bench_small_reports_positive_timings() -> None:
    rows = run(small=True)
    assert len(rows) == 1
    row = rows[0]
    assert row["benchmark"] == "geometry"
    assert row["n_points"] == 200 and row["n_knots"] == 50 and row["n_boot"] == 30
    for key in ("fit_ms", "fit_algebraic_ms", "constraint_ms", "hessian_ms", "estimate_ms"):
        assert math.isfinite(row[key]) and row[key] > 0, key
    # The estimate contains a full fit plus 30 refits; it cannot be cheaper than one fit.
    assert row["estimate_ms"] > row["fit_ms"]
