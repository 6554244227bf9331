"""The safety supervisor: each rule, its actions, and that no config turns it off."""

from __future__ import annotations

import numpy as np
import pytest

from retnav.configs import load
from retnav.dynamics import TipState
from retnav.errors import RetnavError
from retnav.geometry.ellipsoid import Ellipsoid
from retnav.nav.config import SupervisorConfig
from retnav.nav.runner import Navigator
from retnav.nav.safety import LIMIT_TOLERANCE, Supervisor
from retnav.sim.config import RobotConfig

T = 1.0 / 15.0
ROBOT = RobotConfig()
LIMIT = 115.0
K = 100.0  # mN/mm


RIGID = RobotConfig(mount_preload_mN=None)  # the paper's rigid tool mount


def _sup(robot: RobotConfig = ROBOT, **kw) -> Supervisor:
    return Supervisor(SupervisorConfig(**kw), LIMIT, K, robot, T)


def _tilted_state(v=(0.0, 0.0, 0.0)) -> TipState:
    # the shaft comes down at 45 degrees in x-z; tip at the origin, the port 10 mm up the shaft
    a = np.array([1.0, 0.0, -1.0]) / np.sqrt(2.0)
    z = a
    x = np.array([0.0, 1.0, 0.0])
    y = np.cross(z, x)
    R = np.column_stack([x, y, z])
    return TipState(np.zeros(3), R, np.asarray(v, float), np.zeros(3))


def _port(st: TipState) -> np.ndarray:
    return st.p - 10.0 * st.R[:, 2]


def _check(sup, st, u, force=(0.0, 0.0), image_age=0.0, pred_age=0.0, p_s=None):
    return sup.check(1.0, st, np.asarray(u, float), _port(st) if p_s is None else p_s,
                     np.asarray(force, float), np.zeros(2), image_age, pred_age)


def test_a_nominal_command_passes_unchanged():
    st = _tilted_state()
    u = np.array([0.5, -0.3, 0.2, 0.0, 0.0, 0.0])
    v = _check(_sup(), st, u)
    assert v.action == "pass" and not v.reasons
    np.testing.assert_array_equal(v.u, u)


def test_a_non_finite_command_is_held():
    st = _tilted_state(v=(0.6, 0.0, 0.0))
    v = _check(_sup(), st, [np.nan, 0, 0, 0, 0, 0])
    assert v.action == "hold" and "finite" in v.reasons[0]
    assert np.all(np.isfinite(v.u))
    assert v.u[0] < 0  # brakes the x motion


@pytest.mark.parametrize("u, word", [
    ([ROBOT.a_max_mm_s2 * (LIMIT_TOLERANCE + 0.1), 0, 0, 0, 0, 0], "acceleration"),
    ([0, 0, 0, ROBOT.alpha_max_rad_s2 * (LIMIT_TOLERANCE + 0.1), 0, 0], "angular acceleration"),
])
def test_commands_far_over_the_limits_are_held(u, word):
    v = _check(_sup(), _tilted_state(), u)
    assert v.action == "hold" and v.reasons[0].startswith(word)


def test_a_command_a_little_over_a_limit_passes_for_the_robot_to_clip():
    u = [ROBOT.a_max_mm_s2 * 1.1, 0, 0, 0, 0, 0]
    assert _check(_sup(), _tilted_state(), u).action == "pass"


def test_velocity_over_the_limit_is_held():
    st = _tilted_state(v=(0.0, ROBOT.v_max_mm_s * 1.2, 0.0))
    v = _check(_sup(), st, [0.0, ROBOT.a_max_mm_s2, 0, 0, 0, 0])
    assert v.action == "hold" and any(r.startswith("velocity") for r in v.reasons)


def test_a_force_reading_at_the_limit_retracts_along_the_shaft():
    st = _tilted_state()
    sup = _sup()
    v = _check(sup, st, np.zeros(6), force=(LIMIT, 1.0))
    assert v.action == "retract" and v.reasons[0].startswith("force: reading")
    # from rest, the retraction accelerates along -axis (out through the port), no rotation
    a = v.u[:3] / np.linalg.norm(v.u[:3])
    np.testing.assert_allclose(a, -st.R[:, 2], atol=1e-12)
    np.testing.assert_allclose(v.u[3:], 0.0)


def test_a_command_predicted_to_load_the_sclera_past_the_limit_is_refused():
    st = _tilted_state()
    # moving the tip sideways (y) without rotating moves the shaft off the port: after one
    # period at 10 mm/s^2 (0.022 mm) from 1.14 mm off the port the model predicts 116 mN
    p_s = _port(st) + np.array([0.0, 1.14, 0.0])
    u = np.array([0.0, -ROBOT.a_max_mm_s2, 0.0, 0.0, 0.0, 0.0])
    v = _check(_sup(RIGID), st, u, force=(110.0, 0.0), p_s=p_s)
    assert v.action == "retract" and v.reasons[0].startswith("force: predicted")
    # the same command toward the port lowers the load: allowed (with a rigid mount; with
    # the preloaded one a reading of 110 mN means the tool has given way: see below)
    assert _check(_sup(RIGID), st, -u, force=(110.0, 0.0), p_s=p_s).action == "pass"


def test_a_reading_at_the_mounts_preload_retracts_even_toward_the_port():
    # past the preload the tool has slipped in its mount, so the encoders no longer say where
    # it is: relieve (retract and re-centre over the port), whatever the command
    st = _tilted_state()
    p_s = _port(st) + np.array([0.0, 0.9, 0.0])
    toward = np.array([0.0, ROBOT.a_max_mm_s2, 0.0, 0.0, 0.0, 0.0])
    below = ROBOT.mount_preload_mN - 1.0
    assert _check(_sup(), st, toward, force=(below, 0.0), p_s=p_s).action == "pass"
    v = _check(_sup(), st, toward, force=(ROBOT.mount_preload_mN + 1.0, 0.0), p_s=p_s)
    assert v.action == "retract" and "mount's preload" in v.reasons[0]
    assert _check(_sup(RIGID), st, toward, force=(below + 2.0, 0.0), p_s=p_s).action == "pass"


def test_clearance_rule_stops_a_descent_into_the_fitted_retina_but_not_a_climb():
    st = TipState(np.array([0.0, 0.0, 0.05]), np.eye(3), np.array([0.0, 0.0, -1.0]), np.zeros(3))
    sup = _sup(min_clearance_mm=0.02)
    sup.reset(Ellipsoid.sphere(np.array([0.0, 0.0, 12.0]), 12.0))  # lowest point z = 0
    down = np.array([0.0, 0.0, -2.0, 0, 0, 0])
    v = sup.check(1.0, st, down, st.p + np.array([0, 0, 10.0]), np.zeros(2), np.zeros(2), 0, 0)
    assert v.action == "retract" and v.reasons[0].startswith("clearance")
    rest = TipState(st.p, st.R, np.zeros(3), np.zeros(3))
    up = np.array([0.0, 0.0, 5.0, 0, 0, 0])
    v = sup.check(1.0, rest, up, st.p + np.array([0, 0, 10.0]), np.zeros(2), np.zeros(2), 0, 0)
    assert v.action == "pass"
    # the surface moves with the tracked drift: 1 mm of drift sideways, same answer here
    v = sup.check(1.0, st, down, st.p + np.array([0, 0, 10.0]), np.zeros(2),
                  np.array([0.5, 0.0]), 0, 0)
    assert v.action == "retract"


@pytest.mark.parametrize("image_age, pred_age, word", [(0.5, 0.0, "image"),
                                                       (0.0, 0.5, "prediction")])
def test_stale_image_or_prediction_is_held(image_age, pred_age, word):
    v = _check(_sup(), _tilted_state(), np.zeros(6), image_age=image_age, pred_age=pred_age)
    assert v.action == "hold" and v.reasons[0].startswith(word)


def test_implausible_prediction_jumps_are_rejected_and_a_real_jump_wins_within_frames():
    sup = _sup(max_eye_speed_mm_s=5.0, jump_margin_mm=0.6)
    g = np.array([1.0, 2.0, -3.0])
    assert sup.plausible(g, 0.0)
    reach = 5.0 * T + 0.6
    assert sup.plausible(g + [reach * 0.9, 0, 0], T)
    assert not sup.plausible(g + [reach * 0.9 + 1.5, 0, 0], 2 * T)   # a 1.5 mm outlier
    assert not sup.plausible(np.array([np.nan, 0.0, 0.0]), 2 * T)
    # the eye really jumped 1.5 mm (the "outlier" was its first frame): the next frames
    # there pull the median over, and are believed
    jumped = g + [reach * 0.9 + 1.5, 0, 0]
    assert [sup.plausible(jumped, (3 + k) * T) for k in range(3)] == [True, True, True]


def test_a_minority_of_outliers_is_rejected_and_the_rest_accepted():
    sup = _sup(max_eye_speed_mm_s=5.0, jump_margin_mm=0.6)
    rng = np.random.default_rng(0)
    g = np.array([0.5, -0.2, -2.0])
    verdicts = []
    for k in range(60):
        outlier = k % 5 in (1, 3)  # 40 % of the frames
        v = rng.normal(size=3)
        p = g + (rng.uniform(1.0, 2.0) * v / np.linalg.norm(v) if outlier
                 else rng.normal(0, 0.02, 3))
        verdicts.append((outlier, sup.plausible(p, k * T)))
    assert all(not ok for out, ok in verdicts if out)
    assert all(ok for out, ok in verdicts if not out)


def test_holding_brakes_to_rest_within_the_deceleration_time():
    sup = _sup()
    st = _tilted_state(v=(2.0, -1.0, 0.5))
    n_expected = int(np.ceil(np.linalg.norm(st.v) / (ROBOT.a_max_mm_s2 * T)))
    for _ in range(n_expected):
        u = sup.hold_u(st)
        assert np.linalg.norm(u[:3]) <= ROBOT.a_max_mm_s2 + 1e-9
        st = TipState(st.p, st.R, st.v + T * u[:3], st.w + T * u[3:])
    np.testing.assert_allclose(st.v, 0.0, atol=1e-12)


def test_a_run_of_violations_ends_in_a_safe_stop_and_a_pass_resets_it():
    sup = _sup(max_violations=3)
    st = _tilted_state()
    bad = [np.inf, 0, 0, 0, 0, 0]
    assert not _check(sup, st, bad).safe_stop
    assert _check(sup, st, np.zeros(6)).action == "pass"
    assert [_check(sup, st, bad).safe_stop for _ in range(3)] == [False, False, True]
    assert [a for _, a, _ in sup.log] == ["hold"] * 4


def test_only_code_can_turn_it_off():
    sup = _sup()
    sup.enabled = False
    assert _check(sup, _tilted_state(), [np.nan] * 6).action == "pass"
    for override in ("safety.enabled=false", "+safety.enabled=false"):
        with pytest.raises(Exception, match="enabled"):
            load("navigate", [override])
    with pytest.raises(RetnavError, match="safety.max_violations"):
        load("navigate", ["safety.max_violations=0"])


def test_a_controller_gone_bad_mid_trial_ends_safely(tmp_path, monkeypatch):
    """Integration: from the 10th period the controller returns NaN; the supervisor holds,
    the tip never touches the retina, and the trial ends in a safe stop."""
    app = load("navigate", ["protocol=intact_mpc_300um", "predictor=oracle",
                            f"output_dir={tmp_path}", "progress=false",
                            "safety.max_violations=5"])
    nav = Navigator(app)
    make = nav.controller

    def broken():
        ctrl = make()
        step, n = ctrl.step, [0]

        def bad_step(*a, **k):
            cmd = step(*a, **k)
            n[0] += 1
            if n[0] >= 10 and not cmd.done:
                cmd.u = np.full(6, np.nan)
            return cmd
        ctrl.step = bad_step
        return ctrl
    monkeypatch.setattr(nav, "controller", broken)
    res, trace = nav.run_trial(0, np.array([320.0, 240.0]))
    assert res.status == "safe_stop" and "supervisor hold" in res.reason
    assert not res.hit and res.min_clearance_mm > 0
    assert res.n_periods == 9 + 4  # 9 good periods, then 4 held ones; the 5th stops


def test_a_force_retraction_also_brings_the_shaft_back_through_a_moved_port():
    sup = _sup()
    st = _tilted_state()
    j = np.array([0.0, 1.2, 0.0])  # the eye jumped sideways: the port is off the shaft
    v = _check(sup, st, np.zeros(6), force=(LIMIT + 5.0, 0.0), p_s=_port(st) + j)
    assert v.action == "retract"
    a = v.u[:3]
    assert a @ j > 0.9 * np.linalg.norm(a) * np.linalg.norm(j) * 0.5  # mostly toward the port
    assert a @ st.R[:, 2] < 0  # and out along the shaft, not in


def test_a_lost_tracking_lock_holds():
    sup = _sup()
    st = _tilted_state(v=(0.3, 0.0, 0.0))
    v = sup.check(1.0, st, np.zeros(6), _port(st), np.zeros(2), np.zeros(2), 0.0, 0.0,
                  tracking_ok=False)
    assert v.action == "hold" and v.reasons == ("tracking: the goal's lock is lost",)
