"""`retnav-bench geometry --small` runs and reports its figures, in ms, consistently."""

from __future__ import annotations

import json
import math

from retnav.bench.geometry import run


def test_bench_small_reports_its_figures() -> None:
    rows = run(small=True)
    assert len(rows) == 1
    row = rows[0]
    assert json.loads(json.dumps(row)) == row
    assert row["benchmark"] == "geometry"
    assert row["n_points"] == 200 and row["n_knots"] == 50 and row["n_boot"] == 30
    for key in ("fit_ms", "fit_algebraic_ms", "constraint_ms", "hessian_ms", "estimate_ms"):
        assert math.isfinite(row[key]) and row[key] > 0, key
    # The estimate contains a full fit plus 30 refits; it cannot be cheaper than one fit.
    assert row["estimate_ms"] > row["fit_ms"]
    for key in ("fit", "constraint", "estimate"):
        assert row[f"{key}_min_ms"] <= row[f"{key}_ms"], key  # fastest repeat <= median
    # ms, not s: one 200-point fit takes well under a second and over a microsecond here
    assert 1e-3 < row["fit_ms"] < 1e3
