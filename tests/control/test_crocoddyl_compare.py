"""Cross-check against crocoddyl's FDDP on the same unconstrained problem (optional extra)."""

from __future__ import annotations

import numpy as np
import pytest

crocoddyl = pytest.importorskip(
    "crocoddyl", reason="crocoddyl not installed (optional extra: pip install retnav[compare])"
)

from retnav.bench.control import build_crocoddyl_problem, unconstrained_problem  # noqa: E402
from retnav.control.ddp import DDPOptions, DDPSolver  # noqa: E402
from retnav.control.problem import NavigationConfig  # noqa: E402


@pytest.mark.parametrize("n_knots", [50, 20])
def test_same_optimal_cost_as_crocoddyl_fddp(n_knots: int) -> None:
    prob = unconstrained_problem(NavigationConfig(n_knots=n_knots, horizon_s=0.1 * n_knots))
    ours = DDPSolver(DDPOptions(tol_cost=1e-13)).solve(prob)
    assert ours.converged
    # the barriers must matter, or this would only compare two LQR solvers
    slack = prob.slacks(ours.xs, ours.us)
    assert np.min(slack[:, 1]) < prob.config.barrier_range_limits
    solver = crocoddyl.SolverFDDP(build_crocoddyl_problem(prob))
    solver.th_stop = 1e-14
    assert solver.solve([], [], 200)
    rel = abs(solver.cost - ours.evaluation.cost) / abs(solver.cost)
    assert rel < 1e-6, (solver.cost, ours.evaluation.cost)
    np.testing.assert_allclose(np.array(solver.us), ours.us, atol=1e-5)
    np.testing.assert_allclose(np.array(solver.xs)[:, 0:3], ours.xs.P, atol=1e-6)


def test_builder_rejects_constrained_problems() -> None:
    from control_scenarios import make_scenario

    from retnav.control.problem import NavigationProblem

    sc = make_scenario()
    with pytest.raises(ValueError):
        build_crocoddyl_problem(NavigationProblem(NavigationConfig(), sc.x0, sc.hover, sc.p_s))
