"""The control benchmark runs and reports self-consistent figures."""

from __future__ import annotations

import math

from retnav.bench.control import run


def test_bench_control_small() -> None:
    rows = run(small=True)
    assert len(rows) == 1
    row = rows[0]
    assert row["benchmark"] == "control"
    for key in (
        "warm_solve_ms_median",
        "cold_solve_ms_median",
        "unconstrained_ms_median",
        "warm_solve_closed_loop_ms_median",
        "mpc_step_ms_median",
        "cold_solve_closed_loop_ms_median",
    ):
        assert row[key] > 0 and math.isfinite(row[key])
    assert row["cold_status"] == "converged"
    assert row["cold_closed_loop_status"] == "converged"
    assert row["warm_rcm_residual_um_max"] <= 5.0  # the MPC's own safety threshold
    assert abs(row["warm_cost_gap_rel_median"]) < 1e-3
    assert row["cold_closed_loop_status"] == "converged"
    assert row["warm_rcm_residual_um_max"] <= 5.0  # the MPC's own safety threshold
    assert abs(row["warm_cost_gap_rel_median"]) < 1e-3
    assert row["rcm_residual_um_max"] <= 1.0
    assert row["chance_max"] <= 0.0
    assert row["u_over_limit_max"] <= 1.0
    if "crocoddyl_ms_median" in row:
        assert row["crocoddyl_cost_rel_diff"] < 1e-6
        assert math.isclose(
            row["ratio_vs_crocoddyl"], row["unconstrained_ms_median"] / row["crocoddyl_ms_median"]
        )
