"""The control benchmark: its JSON fields, their units and self-consistent figures."""

from __future__ import annotations

import math
import os
import time

import numpy as np

from retnav.bench.control import _mpc_config, benchmark_scenario, run
from retnav.control.ddp import DDPSolver
from retnav.control.problem import NavigationProblem

TIMES_MS = (
    "warm_solve_ms_median",
    "warm_solve_ms_p10",
    "warm_solve_ms_p90",
    "cold_solve_ms_median",
    "unconstrained_ms_median",
    "warm_solve_closed_loop_ms_median",
    "mpc_step_ms_median",
    "cold_solve_closed_loop_ms_median",
    "warm_solve_cpu_ms_median",
    "mpc_step_cpu_ms_median",
)


def test_bench_control_small() -> None:
    t0 = time.perf_counter()
    rows = run(small=True)
    wall_ms = (time.perf_counter() - t0) * 1e3
    assert len(rows) == 1
    row = rows[0]
    assert row["benchmark"] == "control"
    assert (row["n_knots"], row["horizon_s"], row["warm_iterations"]) == (50, 5.0, 1)
    assert row["chance_model"] == "ChanceConstraint"
    for key in TIMES_MS:
        assert isinstance(row[key], float) and math.isfinite(row[key]), key
    # milliseconds: a 50-knot DDP solve takes more than 0.1 ms here, and the two cold
    # repeats of each cold figure fit inside the benchmark's own wall time
    assert row["cold_solve_ms_median"] > 0.1 and row["warm_solve_ms_median"] > 0.1
    assert 2 * (row["cold_solve_ms_median"] + row["cold_solve_closed_loop_ms_median"]) < wall_ms
    assert row["warm_solve_ms_p10"] <= row["warm_solve_ms_median"] <= row["warm_solve_ms_p90"]
    # a whole MPC step includes a warm solve: compared in CPU time, because the two loops'
    # wall times can differ by 3x when another job shares the cores during one of them
    assert row["mpc_step_cpu_ms_median"] > 0.5 * row["warm_solve_cpu_ms_median"]
    # the process's CPU time cannot exceed its wall time times the cores (ms, not s or us; 2 ms
    # of slack for the clocks' granularity)
    assert row["warm_solve_cpu_ms_median"] <= row["warm_solve_ms_median"] * os.cpu_count() + 2
    assert row["cold_status"] == "converged" and row["cold_closed_loop_status"] == "converged"
    assert isinstance(row["cold_iterations"], int) and row["cold_iterations"] >= 2
    assert row["warm_rcm_residual_um_max"] <= 5.0  # the MPC's own safety threshold
    assert abs(row["warm_cost_gap_rel_median"]) < 1e-3
    # the constraint figures, in um and mm/s, are those of the same cold solve recomputed
    sc = benchmark_scenario()
    cfg = _mpc_config(sc)
    prob = NavigationProblem(cfg, sc["x0"], sc["hover"], sc["p_s"], sc["chance"])
    res = DDPSolver(cfg.solver_options()).solve(prob)
    diag = prob.diagnostics(res.xs, res.us)
    assert row["rcm_residual_um_max"] == float(np.max(diag["rcm_error_mm"]) * 1e3) <= 1.0
    assert row["speed_max_mm_s"] == float(np.max(diag["speed_mm_s"])) <= cfg.v_max_mm_s
    assert row["chance_max"] <= 0.0
    assert row["u_over_limit_max"] <= 1.0
    if "crocoddyl_ms_median" in row:
        assert row["crocoddyl_cost_rel_diff"] < 1e-6
        assert math.isclose(
            row["ratio_vs_crocoddyl"], row["unconstrained_ms_median"] / row["crocoddyl_ms_median"]
        )
