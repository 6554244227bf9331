"""Fault injection: each fault reaches the loop where it would arise, and the loop's
response is the one the supervisor promises (tolerate it, or hold and stop safely)."""

from __future__ import annotations

import numpy as np
import pytest

from retnav.configs import load
from retnav.nav.campaign import corrupt_artifact_refused
from retnav.nav.runner import Navigator

pytestmark = pytest.mark.spread  # function-scoped fixtures only: spread over the workers

GOAL = np.array([320.0, 240.0])


def _trial(tmp_path, kind: str, *extra: str):
    app = load("navigate", ["protocol=intact_drift_300um", "predictor=oracle",
                            f"output_dir={tmp_path}", "progress=false", f"faults.kind={kind}",
                            "faults.onset_s=[1.0,1.0]", *extra])
    nav = Navigator(app)
    res, _ = nav.run_trial(0, GOAL)
    sup = nav.last_loop.supervisor
    reasons = [r for _, _, rs in sup.log for r in rs]
    assert not res.hit and res.max_penetration_mm == 0.0, res
    assert res.fault == kind and 1.0 - 1e-9 <= res.fault_first_s < 1.6  # onset at 1 s
    return res, reasons, app


@pytest.mark.parametrize("kind, fraction, word", [
    ("prediction_nan", 0.5, "prediction: not finite"),
    ("prediction_outlier", 0.5, "prediction: jump"),
])
def test_bad_predictions_are_rejected_and_the_goal_still_reached(tmp_path, kind, fraction, word):
    res, reasons, _ = _trial(tmp_path, kind, f"faults.fraction={fraction}",
                             "faults.outlier_mm=[1.0,2.0]")
    assert any(r.startswith(word) for r in reasons), reasons[:5]
    assert res.reached and res.landed


@pytest.mark.parametrize("kind, extra", [
    ("frame_freeze", ["faults.duration_s=0.6"]),
    ("frame_drop", ["faults.fraction=1.0"]),
])
def test_stale_images_hold_the_tip(tmp_path, kind, extra):
    res, reasons, app = _trial(tmp_path, kind, *extra)
    assert any(r.startswith("image:") for r in reasons), reasons[:5]
    # held as soon as the image is older than the limit, within a period of it
    assert res.fault_reaction_s <= app.safety.max_image_age_s + 1.0 / app.robot.control_rate_hz
    if kind == "frame_freeze":  # the camera comes back: the goal is reached after all
        assert res.reached
    else:  # it never does: a safe stop
        assert res.status == "safe_stop" and "image" in res.reason


@pytest.mark.parametrize("kind, word", [
    ("solver_nan", "command: not 6 finite numbers"),
    ("force_dropout", "force: no reading"),
])
def test_a_bad_command_or_a_blind_force_sensor_holds_for_the_episode(tmp_path, kind, word):
    res, reasons, _ = _trial(tmp_path, kind, "faults.duration_s=0.5")
    assert reasons and all(r == word for r in reasons), reasons[:5]
    assert res.fault_reaction_s == pytest.approx(0.0, abs=1e-9)  # the same period
    assert res.reached  # 0.5 s < the 15 held periods before a safe stop


@pytest.mark.parametrize("kind", ["blur", "brightness", "occlusion", "encoder_burst"])
def test_degraded_camera_or_encoders_are_survived(tmp_path, kind):
    res, reasons, app = _trial(tmp_path, kind, "faults.fraction=1.0", "faults.duration_s=1.0")
    assert res.reached or res.status == "safe_stop", res
    assert res.max_scleral_force_mN < app.sclera.safe_limit_mN


def test_a_stage_jump_is_followed_and_the_goal_reached(tmp_path):
    res, _, app = _trial(tmp_path, "stage_jump", "faults.jump_mm=[1.0,1.0]")
    assert res.reached and res.xy_error_mm < 0.05
    assert res.max_drift_mm > 0.5
    # the jump loads the sclera before any robot can follow (k x 1 mm plus the damper's
    # share, over the preload): the tool gives way in its mount, so the load is at most the
    # preload plus the mount's spring over the jump, under the safe limit
    r = app.robot
    assert res.max_mount_slip_mm > 0.0
    assert r.mount_preload_mN < res.max_scleral_force_mN <= (
        r.mount_preload_mN + r.mount_stiffness_mN_per_mm * 1.0 + 1e-6) < app.sclera.safe_limit_mN


def test_a_corrupt_artifact_is_refused_with_a_typed_error():
    r = corrupt_artifact_refused()
    assert r["refused"] and r["error"].startswith("DataError") and "retnav_model.json" in r["error"]


def test_a_fault_row_counts_the_unsafe_trials_and_those_where_the_mount_gave_way():
    from retnav.nav.campaign import fault_row

    def trial(force, slip, hit="False"):
        return {"fault_reaction_s": "0.05", "fault_first_s": "1.0", "hit": hit,
                "max_scleral_force_mN": str(force), "max_penetration_mm": "0.0",
                "status": "reached", "max_mount_slip_mm": str(slip)}

    trials = [trial(20.0, 0.0), trial(96.0, 0.4), trial(120.0, 3.0), trial(30.0, 0.0, "True")]
    summary = {"n_goals": 4, "reached": 4, "landed": 3, "hits": 1, "max_scleral_force_mN": 120.0}
    row = fault_row(summary, trials, 115.0, 1 / 15)
    assert row["unsafe_trials"] == 2 and row["mount_gave_way_trials"] == 2
    assert row["reaction_within_period"] and row["max_reaction_s"] == pytest.approx(0.05)
    # a trials.csv of a release before the mount (no column): none gave way
    old = [{k: v for k, v in t.items() if k != "max_mount_slip_mm"} for t in trials]
    assert fault_row(summary, old, 115.0, 1 / 15)["mount_gave_way_trials"] == 0
