"""MPC closed loop on the pure dynamics (no simulator), stop conditions, safe stops, baselines."""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
import pytest
from control_scenarios import make_scenario

from retnav.control.baselines import NoChanceMPC, OpenSkyConfig, OpenSkyController
from retnav.control.constraints import EllipsoidLevelConstraint, lift_to_feasible, rcm_error_mm
from retnav.control.mpc import MPCCommand, MPCConfig, MPCController
from retnav.dynamics import TipDynamics, TipState
from retnav.errors import ConfigError, ControlError

PERIOD = 1.0 / 15.0


def _world_step(x: TipState, u: np.ndarray) -> TipState:
    """The world: the command held for one period, integrated at 1 kHz."""
    fine = TipDynamics(PERIOD / 67)
    for _ in range(67):
        x = fine.step(x, u)
    return x


def _run(ctrl, sc, goal_fn=None, max_steps=600, xy_px=None):
    x = sc.x0
    worst_g, worst_rcm, cmds = -np.inf, 0.0, []
    for _ in range(max_steps):
        goal = sc.goal if goal_fn is None else goal_fn(x)
        cmd = ctrl.step(
            x,
            goal,
            float(np.linalg.norm(sc.goal - x.p)),
            None if xy_px is None else xy_px(x),
            sc.p_s,
        )
        cmds.append(cmd)
        x = _world_step(x, cmd.u)
        worst_g = max(worst_g, float(sc.chance.value(x.p[None])[0]))
        worst_rcm = max(worst_rcm, float(rcm_error_mm(x.p[None], x.R[None], sc.p_s)[0]))
        if cmd.done:
            break
    return x, cmds, worst_g, worst_rcm


def test_mpc_reaches_the_goal_without_touching_the_retina() -> None:
    sc = make_scenario(start_offset=(0.5, -0.3, 3.0))
    ctrl = MPCController(MPCConfig(use_loose_stop=False))
    ctrl.reset(sc.x0, sc.goal, sc.p_s, sc.chance)
    x, cmds, worst_g, worst_rcm = _run(ctrl, sc)
    last = cmds[-1]
    assert last.done and last.status == "reached", last.reason
    assert np.linalg.norm(sc.goal - x.p) < 0.1 + 0.01  # stopped within the stop distance
    assert worst_g < 0.0  # never past the retina (stand-in constraint)
    assert worst_rcm < 2e-3  # the shaft stays through the incision point (2 um)
    assert np.linalg.norm(x.v) < 1e-9  # the stop command brings the tip to rest
    running = [c for c in cmds if not c.done]
    cfg = MPCConfig()
    assert all(np.linalg.norm(c.u[:3]) <= cfg.a_max_mm_s2 + 1e-12 for c in running)
    assert all(np.linalg.norm(c.u[3:]) <= cfg.alpha_max_rad_s2 + 1e-12 for c in running)
    assert all(c.plan.shape == (51, 3) for c in running)
    assert ctrl.elapsed_s < 20.0


def test_loose_stop_condition() -> None:
    sc = make_scenario(start_offset=(0.05, 0.0, 0.35))
    cfg = MPCConfig()
    ctrl = MPCController(cfg)
    ctrl.reset(sc.x0, sc.goal, sc.p_s, sc.chance)
    cmd = ctrl.step(sc.x0, sc.goal, 0.25, 1.5, sc.p_s)  # 0.25 mm < 0.3 and 1.5 px < 2.3
    assert cmd.done and cmd.status == "reached" and "px" in cmd.reason
    ctrl.reset(sc.x0, sc.goal, sc.p_s, sc.chance)
    cmd = ctrl.step(sc.x0, sc.goal, 0.25, 3.0, sc.p_s)  # XY error too large: keep going
    assert not cmd.done
    strict = MPCController(MPCConfig(use_loose_stop=False))
    strict.reset(sc.x0, sc.goal, sc.p_s, sc.chance)
    assert not strict.step(sc.x0, sc.goal, 0.25, 1.5, sc.p_s).done


def test_safe_stop_on_nan_goal(caplog: pytest.LogCaptureFixture) -> None:
    sc = make_scenario(v0=(0.3, 0.0, -0.6))
    ctrl = MPCController()
    ctrl.reset(sc.x0, sc.goal, sc.p_s, sc.chance)
    first = ctrl.step(sc.x0, sc.goal, 3.0, None, sc.p_s)
    assert not first.done
    x = _world_step(sc.x0, first.u)
    with caplog.at_level(logging.WARNING, logger="retnav.control.mpc"):
        cmd = ctrl.step(x, np.array([np.nan, 0.0, 0.0]), 2.9, None, sc.p_s)
    assert cmd.done and cmd.safe_stop and "not a finite" in cmd.reason
    assert any("safe stop" in r.message for r in caplog.records)
    # the stop command decelerates within the limits and reaches rest, and stays stopped
    cfg = ctrl.config
    y, u = x, cmd.u
    n_periods = int(np.ceil(np.linalg.norm(x.v) / (cfg.a_max_mm_s2 * PERIOD))) + 1
    for _ in range(n_periods):
        assert np.linalg.norm(u[:3]) <= cfg.a_max_mm_s2 + 1e-12
        assert np.linalg.norm(u[3:]) <= cfg.alpha_max_rad_s2 + 1e-12
        speed = np.linalg.norm(y.v)
        y = TipDynamics(PERIOD).step(y, u)
        assert np.linalg.norm(y.v) < speed or speed == 0.0
        again = ctrl.step(y, sc.goal, 2.9, None, sc.p_s)
        assert again.done and again.safe_stop and again.reason == cmd.reason
        u = again.u
    np.testing.assert_allclose(y.v, 0.0, atol=1e-12)
    np.testing.assert_allclose(y.w, 0.0, atol=1e-12)
    np.testing.assert_allclose(u, 0.0, atol=1e-12)


class _BrokenConstraint:
    """A retina constraint that turns NaN (or raises) for heights in (z_ok, z_bad)."""

    def __init__(self, inner, z_ok: float, z_bad: float, raise_error: bool = False) -> None:
        self.inner, self.z_ok, self.z_bad, self.raise_error = inner, z_ok, z_bad, raise_error

    def _check(self, p: np.ndarray) -> np.ndarray:
        p = np.atleast_2d(p)
        bad = (p[:, 2] < self.z_bad) & (p[:, 2] > self.z_ok)
        if self.raise_error and bad.any():
            raise RuntimeError("geometry exploded")
        return bad

    def value(self, p):
        v = np.array(self.inner.value(p), dtype=float)
        v[self._check(p)] = np.nan
        return v

    def value_and_gradient(self, p):
        v, g = self.inner.value_and_gradient(p)
        bad = self._check(p)
        v, g = np.array(v, dtype=float), np.array(g, dtype=float)
        v[bad], g[bad] = np.nan, np.nan
        return v, g

    def gradient(self, p):
        return self.value_and_gradient(p)[1]

    def hessian(self, p):
        return self.inner.hessian(p)


@pytest.mark.parametrize(
    ("mode", "reason"),
    [
        ("nan_below", "solve failed (line_search_failed)"),  # every step makes it NaN
        ("nan_here", "solve failed (nonfinite)"),  # NaN at the start already
        ("raise", "solve raised RuntimeError: geometry exploded"),
    ],
)
def test_safe_stop_when_the_solve_fails(mode: str, reason: str, caplog) -> None:
    sc = make_scenario(start_offset=(0.2, 0.1, 0.5))
    ctrl = MPCController()
    z_bad = sc.x0.p[2] + (0.01 if mode == "nan_here" else -0.01)
    # fine at the goal, broken on the way down to it
    broken = _BrokenConstraint(sc.chance, sc.goal[2] + 0.2, z_bad, raise_error=mode == "raise")
    ctrl.reset(sc.x0, sc.goal, sc.p_s, sc.chance)
    ctrl.set_chance(broken)
    with caplog.at_level(logging.WARNING, logger="retnav.control.mpc"):
        cmd = ctrl.step(sc.x0, sc.goal, 0.5, None, sc.p_s)
    assert cmd.done and cmd.safe_stop and reason in cmd.reason, cmd.reason
    assert any("safe stop" in r.message for r in caplog.records)
    np.testing.assert_allclose(cmd.u, 0.0, atol=1e-12)  # at rest already: zero command


def test_safe_stop_on_nan_distance_and_state() -> None:
    sc = make_scenario()
    ctrl = MPCController()
    ctrl.reset(sc.x0, sc.goal, sc.p_s, sc.chance)
    assert ctrl.step(sc.x0, sc.goal, float("nan")).safe_stop
    ctrl.reset(sc.x0, sc.goal, sc.p_s, sc.chance)
    bad = TipState(p=np.array([np.nan, 0, 0]), R=np.eye(3), v=np.zeros(3), w=np.zeros(3))
    cmd = ctrl.step(bad, sc.goal, 1.0)
    assert cmd.safe_stop and np.all(cmd.u == 0.0)


def test_safe_stop_when_the_plan_violates_the_retina() -> None:
    # 3 mm/s toward the retina 0.3 mm above it cannot stop in time within a_max
    sc = make_scenario(start_offset=(0.0, 0.0, 0.25), v0=(0.0, 0.0, -2.99))
    ctrl = MPCController()
    ctrl.reset(sc.x0, sc.goal, sc.p_s, sc.chance)
    cmd = ctrl.step(sc.x0, sc.goal, 0.3, None, sc.p_s)
    assert cmd.done and cmd.safe_stop and "violates" in cmd.reason


def test_timeout() -> None:
    sc = make_scenario()
    ctrl = MPCController(MPCConfig(max_duration_s=0.2))
    ctrl.reset(sc.x0, sc.goal, sc.p_s, sc.chance)
    _, cmds, _, _ = _run(ctrl, sc, max_steps=10)
    assert cmds[-1].status == "timeout" and len(cmds) == 4


def test_step_before_reset_and_config_validation() -> None:
    with pytest.raises(ControlError):
        MPCController().step(make_scenario().x0, np.zeros(3), 1.0)
    for kw in (
        {"control_period_s": 0.0},
        {"stop_distance_mm": -0.1},
        {"hover_direction": (0.0, 0.0, 2.0)},
        {"max_iter_warm": 0},
        {"control_period_s": 10.0},
    ):
        with pytest.raises(ConfigError):
            MPCConfig(**kw)
    assert isinstance(MPCCommand(u=np.zeros(6), done=False, reason="x").plan, np.ndarray)


def test_no_chance_baseline_ignores_the_retina() -> None:
    sc = make_scenario(start_offset=(0.2, 0.1, 0.5), v0=(0.0, 0.0, -2.0))
    base = NoChanceMPC()
    base.reset(sc.x0, sc.goal, sc.p_s, sc.chance)
    assert base.problem.chance is None
    first = base.step(sc.x0, sc.goal, 0.5, None, sc.p_s)
    assert np.max(sc.chance.value(first.plan)) > 0.0  # its plan dives through the retina
    safe = MPCController()
    safe.reset(sc.x0, sc.goal, sc.p_s, sc.chance)
    assert np.max(sc.chance.value(safe.step(sc.x0, sc.goal, 0.5, None, sc.p_s).plan)) <= 0.0


def test_open_sky_scheme() -> None:
    sc = make_scenario(start_offset=(0.6, -0.4, 3.5))
    ctrl = OpenSkyController(OpenSkyConfig(approach_speed_mm_s=2.0))
    ctrl.reset(sc.x0, sc.goal, None, sc.chance)  # open sky: no incision point
    goal_calls = []

    def goal_fn(x):
        goal_calls.append(ctrl.phase)
        return sc.goal

    x, cmds, worst_g, _ = _run(ctrl, sc, goal_fn=goal_fn, max_steps=900)
    reasons = [c.reason for c in cmds]
    assert reasons[0] == "approach" and "follow" in reasons
    i_follow = reasons.index("follow")
    # the straight line ended ~2 mm from the goal, and the plan was made only once
    assert 1.9 < np.linalg.norm(sc.goal - cmds[i_follow].plan[0]) < 2.1
    assert all(np.array_equal(c.plan, cmds[i_follow].plan) for c in cmds[i_follow:-1])
    assert cmds[-1].status == "reached" and "completed" in cmds[-1].reason
    assert np.linalg.norm(x.p - (sc.goal + np.array([0, 0, 0.05]))) < 0.02
    assert worst_g < 0.0


@pytest.mark.parametrize("replan", [None, 1.0])
def test_open_sky_second_look_corrects_a_goal_biased_where_the_one_plan_is_made(replan) -> None:
    """The goal reads 0.4 mm too high while the tip is farther than 1.5 mm (the network's
    bias at the switch distance): the paper's one plan ends 0.4 mm over the goal's hover
    point; the second look at 1 mm plans once more, from the tip, to the goal read there,
    and ends on the hover point, the constraint met throughout."""
    sc = make_scenario(start_offset=(0.6, -0.4, 3.5))
    ctrl = OpenSkyController(OpenSkyConfig(approach_speed_mm_s=2.0, replan_distance_mm=replan))
    ctrl.reset(sc.x0, sc.goal, None, sc.chance)
    up = np.array([0.0, 0.0, 0.4])

    def goal_fn(x):
        return sc.goal + (up if np.linalg.norm(sc.goal - x.p) > 1.5 else 0.0)

    x, cmds, worst_g, _ = _run(ctrl, sc, goal_fn=goal_fn, max_steps=1200)
    assert cmds[-1].status == "reached" and "completed" in cmds[-1].reason
    assert worst_g < 0.0
    plans = {c.plan.tobytes() for c in cmds if c.plan is not None and c.plan.size}
    miss = float(np.linalg.norm(x.p - sc.hover))
    if replan is None:
        assert ctrl.replans == 0 and len(plans) == 1 and 0.35 < miss < 0.45
    else:
        assert ctrl.replans == 1 and len(plans) == 2 and miss < 0.02


def test_open_sky_replans_under_a_new_constraint_only_when_asked() -> None:
    """A re-fitted constraint during the follow phase is planned under at the next step
    with ``replan_distance_mm``; without it, the plan made at 2 mm goes on unchanged."""
    sc = make_scenario(start_offset=(0.6, -0.4, 3.5))
    for replan, expect in ((None, 0), (0.5, 1)):
        ctrl = OpenSkyController(OpenSkyConfig(approach_speed_mm_s=2.0,
                                               replan_distance_mm=replan))
        ctrl.reset(sc.x0, sc.goal, None, sc.chance)
        x = sc.x0
        while ctrl.phase != "follow":
            x = _world_step(x, ctrl.step(x, sc.goal, float(np.linalg.norm(sc.goal - x.p))).u)
        ctrl.set_chance(sc.chance)  # far from the goal: only the new constraint replans
        ctrl.step(x, sc.goal, float(np.linalg.norm(sc.goal - x.p)))
        assert ctrl.replans == expect


def test_open_sky_looks_again_at_each_nearer_distance() -> None:
    """The goal reads 0.4 mm high beyond 1.5 mm and 0.15 mm high beyond 0.6 mm: one look at
    1 mm still ends 0.15 mm over the hover point; a further look at 0.45 mm
    (``replan_then_mm``) plans from there to the goal read right and ends on it."""
    sc = make_scenario(start_offset=(0.6, -0.4, 3.5))

    def goal_fn(x):
        r = float(np.linalg.norm(sc.goal - x.p))
        return sc.goal + np.array([0.0, 0.0, 0.4 if r > 1.5 else 0.15 if r > 0.6 else 0.0])

    for then, replans in (((), 1), ((0.45,), 2)):
        ctrl = OpenSkyController(OpenSkyConfig(approach_speed_mm_s=2.0, replan_distance_mm=1.0,
                                               replan_then_mm=then))
        ctrl.reset(sc.x0, sc.goal, None, sc.chance)
        x, cmds, worst_g, _ = _run(ctrl, sc, goal_fn=goal_fn, max_steps=1500)
        assert cmds[-1].status == "reached" and worst_g < 0.0
        miss = float(np.linalg.norm(x.p - sc.hover))
        assert ctrl.replans == replans
        assert (0.1 < miss < 0.2) if not then else miss < 0.02, (then, miss)


def test_open_sky_looks_where_its_plan_ends_if_it_ends_short_of_the_next_look() -> None:
    """The goal reads 0.6 mm high from 1.5 to 0.8 mm: the look at 1 mm plans to a point
    0.6 mm over the hover point, where the goal reads right but 0.6 mm away, never as near
    as the next look's 0.45 mm. Without a further look the scheme ends there; with one it
    looks from where the plan left the tip at rest (``wants_look``) and ends on the hover
    point."""
    sc = make_scenario(start_offset=(0.6, -0.4, 3.5))

    def goal_fn(x):
        r = float(np.linalg.norm(sc.goal - x.p))
        return sc.goal + np.array([0.0, 0.0, 0.4 if r > 1.5 else 0.6 if r > 0.8 else 0.0])

    for then in ((), (0.45,)):
        ctrl = OpenSkyController(OpenSkyConfig(approach_speed_mm_s=2.0, replan_distance_mm=1.0,
                                               replan_then_mm=then))
        ctrl.reset(sc.x0, sc.goal, None, sc.chance)
        x, cmds, worst_g, _ = _run(ctrl, sc, goal_fn=goal_fn, max_steps=2000)
        assert cmds[-1].status == "reached" and worst_g < 0.0 and not ctrl.wants_look
        miss = float(np.linalg.norm(x.p - sc.hover))
        assert ctrl.replans == 1 + len(then)
        assert (0.55 < miss < 0.65) if not then else miss < 0.02, (then, miss)


@pytest.mark.parametrize("replan, then", [(1.0, (1.2,)), (1.0, (0.5, 0.5)), (None, (0.5,)),
                                          (1.0, (0.5, -0.1)), (1.0, ("a",)), (1.0, "0.5"),
                                          (1.0, (float("nan"),)), (1.0, 0.5), (1.0, {0.5}),
                                          (1.0, (True,)), (1.0, (x for x in (0.5,)))])
def test_open_sky_further_looks_must_come_nearer(replan, then) -> None:
    with pytest.raises(ConfigError, match="replan_then_mm"):
        OpenSkyConfig(replan_distance_mm=replan, replan_then_mm=then)


def test_open_sky_further_looks_are_kept_as_floats_in_order() -> None:
    cfg = OpenSkyConfig(replan_distance_mm=1.2, replan_then_mm=[0.5, 0.25])
    assert cfg.replan_then_mm == (0.5, 0.25) and cfg.replan_distances_mm == (1.2, 0.5, 0.25)
    with pytest.raises(ConfigError, match="replan_distance_mm") as err:
        OpenSkyConfig(replan_distance_mm=1.2, replan_then_mm=[0.5, 0.6])
    assert "[0.5, 0.6]" in str(err.value) and "1.2" in str(err.value)


def test_open_sky_replan_distance_must_be_nearer_than_the_switch() -> None:
    with pytest.raises(ConfigError, match="replan_distance_mm") as err:
        OpenSkyConfig(replan_distance_mm=2.5)
    assert "2.5" in str(err.value) and "switch_distance_mm" in str(err.value)


def test_lift_to_feasible_finds_the_lowest_allowed_point_above() -> None:
    """A sphere of radius 10 mm about (0, 0, 10) shrunk to 9.7 mm (a constraint 0.3 mm
    above the retina): a point on the retina is lifted to 0.3 mm, plus the margin."""
    g = EllipsoidLevelConstraint(np.array([0.0, 0.0, 10.0]), np.eye(3) / 9.7)
    p, h = lift_to_feasible(g, np.array([0.0, 0.0, 0.0]), margin_mm=0.01)
    assert h == pytest.approx(0.31, abs=2e-3) and p[2] == pytest.approx(h)
    assert g.value(p[None])[0] <= 0.0
    inside = np.array([0.0, 0.0, 2.0])  # already allowed: unchanged
    assert np.array_equal(lift_to_feasible(g, inside)[0], inside)
    assert lift_to_feasible(g, np.array([0.0, 0.0, -50.0]), max_lift_mm=3.0)[1] == 3.0


def test_open_sky_plans_to_the_lifted_goal_when_the_hover_point_is_forbidden() -> None:
    """The chance constraint forbids the goal itself (a retina 0.3 mm higher than the goal
    says): the scheme still completes its plan, at the constraint's edge, not a safe stop."""
    sc = make_scenario(start_offset=(0.6, -0.4, 3.5))
    c = sc.chance  # the retina as a level set; shrunk about its centre by 0.3 mm at the goal
    r = float(np.linalg.norm(sc.goal - c.center))
    strict = EllipsoidLevelConstraint(c.center, c.L * (r / (r - 0.3)))
    ctrl = OpenSkyController(OpenSkyConfig(approach_speed_mm_s=2.0))
    ctrl.reset(sc.x0, sc.goal, None, strict)
    x, cmds, _, _ = _run(ctrl, sc, max_steps=900)
    assert cmds[-1].status == "reached", cmds[-1].reason
    assert np.max(strict.value(x.p[None])) <= 0.0
    above = x.p[2] - sc.goal[2]
    assert 0.2 < above < 0.6 and np.linalg.norm(x.p[:2] - sc.goal[:2]) < 0.02


def test_mpc_settles_on_the_constraint_edge_when_the_hover_point_is_forbidden() -> None:
    """A fit that puts the retina 0.3 mm higher than the goal prediction: with the lift the
    MPC comes to rest on the constraint's edge, 0.3 mm over the goal, never past it; without
    it every plan to the forbidden hover point fails, and the trial ends in a safe stop."""
    sc = make_scenario(start_offset=(0.5, -0.3, 3.0))
    c = sc.chance
    r = float(np.linalg.norm(sc.goal - c.center))
    strict = EllipsoidLevelConstraint(c.center, c.L * (r / (r - 0.3)))
    ctrl = MPCController(MPCConfig(use_loose_stop=False, max_duration_s=12.0))
    ctrl.reset(sc.x0, sc.goal, sc.p_s, strict)
    x, cmds, _, _ = _run(ctrl, sc, max_steps=400)
    assert cmds[-1].status == "timeout", cmds[-1].reason  # 0.3 mm up: the stop rule never holds
    assert not any(c.status in ("holding", "safe_stop") for c in cmds)
    assert np.max(strict.value(x.p[None])) <= 0.0
    above = x.p[2] - sc.goal[2]
    assert 0.29 < above < 0.36 and np.linalg.norm(x.p[:2] - sc.goal[:2]) < 0.02
    assert np.linalg.norm(x.v) < 0.05  # at rest on the edge, not still descending

    off = MPCController(MPCConfig(use_loose_stop=False, max_duration_s=12.0,
                                  lift_to_feasible=False, max_plan_failures=20))
    off.reset(sc.x0, sc.goal, sc.p_s, strict)
    _, cmds, _, _ = _run(off, sc, max_steps=400)
    assert cmds[-1].status == "safe_stop" and "solve failed" in cmds[-1].reason, cmds[-1].reason


def test_the_funnel_raises_the_goal_with_the_xy_error() -> None:
    """Raise = min(height, slope * max(0, |d_xy| - tolerance)) along hover_direction."""
    sc = make_scenario(start_offset=(0.5, -0.3, 3.0))
    cfg = MPCConfig(funnel_slope=30.0, funnel_height_mm=0.6, funnel_tolerance_mm=0.011)
    ctrl = MPCController(cfg)
    p = sc.x0.p
    below = p + np.array([0.0, 0.0, -1.0])
    for dxy, want in (((0.3, 0.4), 0.6), ((0.02, 0.0), 30.0 * 0.009), ((0.006, 0.008), 0.0)):
        goal = below + np.array([dxy[0], dxy[1], 0.0])
        np.testing.assert_allclose(ctrl.shaped_goal(sc.x0, goal), goal + [0.0, 0.0, want],
                                   atol=1e-12)
    off = MPCController(MPCConfig())  # default: no funnel
    goal = below + np.array([0.3, 0.4, 0.0])
    np.testing.assert_array_equal(off.shaped_goal(sc.x0, goal), goal)
    # step() plans to the shaped goal's hover point; the stop rule sees the true distance
    ctrl.reset(sc.x0, sc.goal, sc.p_s, sc.chance)
    cmd = ctrl.step(sc.x0, sc.goal, float(np.linalg.norm(sc.goal - p)), None, sc.p_s)
    assert cmd.status == "running"
    np.testing.assert_allclose(ctrl.problem.goal,
                               ctrl.hover_point(ctrl.shaped_goal(sc.x0, sc.goal)), atol=1e-12)
    assert ctrl.problem.goal[2] == pytest.approx(sc.goal[2] + 0.6 + cfg.hover_offset_mm)


def test_funnel_options_are_validated() -> None:
    for kw in ({"funnel_slope": -1.0}, {"funnel_height_mm": float("nan")},
               {"funnel_tolerance_mm": True}):
        with pytest.raises(ConfigError, match=next(iter(kw))):
            MPCConfig(**kw)


@pytest.mark.parametrize("follow", [True, False])
def test_a_failed_plan_moves_with_the_eye_or_holds_still(follow: bool) -> None:
    """While a plan fails, the tip follows the incision's velocity (estimated from the p_s
    it is given, period by period) as a pure translation, or brakes to rest."""
    sc = make_scenario(start_offset=(0.2, 0.1, 0.5))
    cfg = MPCConfig(max_plan_failures=10, follow_eye_on_failure=follow)
    T = cfg.control_period_s
    ctrl = MPCController(cfg)
    ctrl.reset(sc.x0, sc.goal, sc.p_s, sc.chance)
    broken = _BrokenConstraint(sc.chance, sc.goal[2] + 0.2, sc.x0.p[2] + 0.01)
    eye_v = np.array([0.6, -0.3, 0.0])  # mm/s
    for k in range(1, 6):
        ctrl.set_chance(broken)  # every plan fails (NaN at the start)
        cmd = ctrl.step(sc.x0, sc.goal, 0.5, None, sc.p_s + k * T * eye_v)
        assert not cmd.done and cmd.status == "holding"
    if follow:
        from retnav.control.mpc import RECENTRE_GAIN_PER_S, recentring_translation

        np.testing.assert_allclose(ctrl.eye_velocity, eye_v, rtol=0.05)
        # from rest: toward the eye's velocity plus closing the port's offset from the shaft
        t = recentring_translation(sc.x0.p, sc.x0.R[:, 2], sc.p_s + 5 * T * eye_v)
        np.testing.assert_allclose(t, 5 * T * eye_v, atol=1e-9)
        want = ctrl.eye_velocity + RECENTRE_GAIN_PER_S * t
        dv = cmd.u[:3] * T  # toward it, within the acceleration limit
        step = min(np.linalg.norm(want), cfg.a_max_mm_s2 * T)
        np.testing.assert_allclose(dv, want / np.linalg.norm(want) * step, atol=1e-12)
    else:
        np.testing.assert_allclose(cmd.u, 0.0, atol=1e-12)
    np.testing.assert_allclose(cmd.u[3:], 0.0, atol=1e-12)  # no rotation either way


def test_recentring_translation_follows_a_horizontal_jump_of_the_eye_exactly() -> None:
    from retnav.control.mpc import recentring_translation
    from retnav.sim.sclera import rcm_offset

    a = np.array([0.5, -0.3, -0.8])
    a /= np.linalg.norm(a)
    p = np.array([0.4, 0.2, 1.0])
    port = p - 12.0 * a  # on the shaft
    j = np.array([1.1, -0.9, 0.0])  # the eye jumps; the tool does not
    t = recentring_translation(p, a, port + j)
    np.testing.assert_allclose(t, j, atol=1e-12)
    np.testing.assert_allclose(rcm_offset((p + t)[None], a[None], port + j), 0.0, atol=1e-12)
    np.testing.assert_allclose(recentring_translation(p, a, port), 0.0, atol=1e-12)


def _failing_open_sky(monkeypatch: pytest.MonkeyPatch, fails: int, **cfg: Any
                      ) -> tuple[OpenSkyController, Any, dict[str, int], list[TipState]]:
    """An open-sky controller whose first ``fails`` solves fail, recording the states."""
    sc = make_scenario(start_offset=(0.6, -0.4, 3.5))
    ctrl = OpenSkyController(OpenSkyConfig(approach_speed_mm_s=2.0, **cfg))
    ctrl.reset(sc.x0, sc.goal, sc.p_s, sc.chance)
    solve, n, states = ctrl._solve, {"calls": 0}, []

    def failing(x: TipState, goal: np.ndarray) -> Any:
        n["calls"] += 1
        return "line_search_failed, rcm 0.4 mm, ineq 0" if n["calls"] <= fails else \
            solve(x, goal)

    step = ctrl.step

    def recording(x: TipState, *args: Any) -> MPCCommand:
        states.append(x)
        return step(x, *args)

    monkeypatch.setattr(ctrl, "_solve", failing)
    monkeypatch.setattr(ctrl, "step", recording)
    return ctrl, sc, n, states


@pytest.mark.parametrize(("fails", "max_failures"), [(2, 20), (1, 1), (3, 3)])
def test_open_sky_brakes_and_plans_again_after_a_failed_plan(
        fails: int, max_failures: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """A failed first plan brakes the tip and plans again next period, up to
    max_plan_failures (as the MPC holds); then, and only then, a safe stop."""
    ctrl, sc, n, states = _failing_open_sky(monkeypatch, fails, max_plan_failures=max_failures)
    x, cmds, worst_g, worst_rcm = _run(ctrl, sc, max_steps=900)
    held = [i for i, c in enumerate(cmds) if c.status == "holding"]
    if fails >= max_failures:  # the last failure stops: no hold beyond the allowed ones
        assert len(held) == max_failures - 1 and cmds[-1].safe_stop
        assert "open-sky plan failed (line_search_failed" in cmds[-1].reason
        return
    assert len(held) == fails and n["calls"] == fails + 1
    assert all(not cmds[i].done and "hold: open-sky plan failed" in cmds[i].reason
               for i in held)
    # the holds brake: the tip slows period by period, within its braking distance
    speeds = [float(np.linalg.norm(states[i].v)) for i in held] + \
        [float(np.linalg.norm(states[held[-1] + 1].v))]
    assert all(b < a for a, b in zip(speeds, speeds[1:], strict=False))
    c = ctrl.config
    brake_mm = c.approach_speed_mm_s ** 2 / (2.0 * c.a_max_mm_s2)
    assert np.linalg.norm(states[held[-1] + 1].p - states[held[0]].p) < brake_mm + 0.02
    assert cmds[-1].status == "reached"
    assert np.linalg.norm(x.p - (sc.goal + np.array([0, 0, 0.05]))) < 0.02
    assert worst_g < 0.0 and worst_rcm < 0.01  # the retina kept, the shaft through the port


def test_open_sky_times_out_while_its_plans_keep_failing(monkeypatch: pytest.MonkeyPatch
                                                         ) -> None:
    """Holding counts toward max_duration_s: failing plans end in a time-out, not a loop."""
    ctrl, sc, n, _ = _failing_open_sky(monkeypatch, 10_000, max_plan_failures=10_000,
                                       max_duration_s=4.0)
    x, cmds, worst_g, _ = _run(ctrl, sc, max_steps=900)
    assert cmds[-1].status == "timeout" and n["calls"] > 1
    assert len(cmds) <= round(4.0 / PERIOD) + 2 and worst_g < 0.0
