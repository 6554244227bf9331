"""The navigation runner end to end with the oracle: every protocol, outputs, failures."""

from __future__ import annotations

import csv
import json
from types import SimpleNamespace

import numpy as np
import pytest

from retnav.configs import load
from retnav.errors import ConfigError
from retnav.nav.config import ALL_PROTOCOLS
from retnav.nav.runner import Navigator, goal_grid, protocol_goals, run_protocol

pytestmark = pytest.mark.spread  # function-scoped fixtures only: spread over the workers
SUMMARY_KEYS = ("protocol", "n_goals", "reached", "landed", "hits", "mean_x_error_mm",
                "mean_y_error_mm", "final_clearance_mean_mm", "final_clearance_min_mm",
                "mean_time_s", "mean_scleral_force_mN", "max_scleral_force_mN", "safe_limit_mN")
#: What the oracle does on the first two goals of each protocol (eye seed 0), measured: the
#: 1 mm drift's second goal loses the RCM under the drift's worst jerk and stops safely.
EXPECTED_STATUS = {p: ["reached", "reached"] for p in ALL_PROTOCOLS}
#: Rows without the chance constraint may touch the retina; the others never do.
NO_CC = ("open_sky_no_cc", "intact_no_cc")


def _app(tmp_path, protocol: str, n: int = 2, *extra: str):
    return load("navigate", [f"protocol={protocol}", "predictor=oracle", f"protocol.n_goals={n}",
                             f"output_dir={tmp_path / protocol}", "progress=false", *extra])


@pytest.mark.parametrize("protocol", ALL_PROTOCOLS)
def test_each_protocol_runs_end_to_end_with_the_oracle(tmp_path, protocol) -> None:
    app = _app(tmp_path, protocol)
    s = run_protocol(app)
    out = tmp_path / protocol
    for k in SUMMARY_KEYS:
        assert k in s, k
    assert s["protocol"] == protocol and s["n_goals"] == 2
    assert json.loads((out / "summary.json").read_text())["protocol"] == protocol
    rows = list(csv.DictReader(open(out / "trials.csv")))
    assert [r["status"] for r in rows] == EXPECTED_STATUS[protocol], [r["reason"] for r in rows]
    assert s["failed"] == 0, s["errors"]
    assert s["reached"] == EXPECTED_STATUS[protocol].count("reached")
    if protocol not in NO_CC:
        assert s["hits"] == 0
    # the oracle lands every goal it reaches: within 0.05 mm in XY, just above the retina
    assert s["landed"] == s["reached"]
    for r in rows:
        if r["status"] == "reached":
            assert r["landed"] == "True"
            assert float(r["xy_error_mm"]) <= 0.05
            assert 0.0 < float(r["final_clearance_mm"]) <= app.protocol.stop_height_mm + 0.05
    clear = [float(r["final_clearance_mm"]) for r in rows]
    # the stop's budget adds up to the clearance, trial by trial; the oracle's fit is good
    # to tens of um (its noise, one fit from the click), and the margin is positive
    for r in rows:
        parts = [float(r[k]) for k in ("fit_error_mm", "margin_mm", "above_margin_mm")]
        if protocol in NO_CC:
            assert all(np.isnan(parts)), parts
        else:
            assert sum(parts) == pytest.approx(float(r["final_clearance_mm"]), abs=3e-6)  # csv
            assert abs(parts[0]) < 0.05 and parts[1] > 0.0, parts
    if protocol not in NO_CC:
        assert "The stop's budget" in (out / "report.md").read_text()
    assert s["final_clearance_min_mm"] == pytest.approx(min(clear), abs=1e-6)
    assert s["final_clearance_mean_mm"] == pytest.approx(np.mean(clear), abs=1e-6)
    # physical sanity on the truth: forces never above the sclera's safe limit
    assert s["safe_limit_mN"] == app.sclera.safe_limit_mN == 115.0
    if app.drift.kind == "jumps":
        # A jump of the eye within one frame loads the sclera before any robot can follow;
        # the tool's mount gives way past its preload, so the load is at most the preload
        # plus its spring's share of the jump (rigid, it would be k x 1.5 mm + c x the
        # minimum-jerk peak speed, up to 337 mN); the loop must then relieve it.
        r = app.robot
        assert r.mount_preload_mN is not None
        bound = r.mount_preload_mN + r.mount_stiffness_mN_per_mm * app.drift.amplitude_mm
        assert s["max_scleral_force_mN"] <= bound + 1e-6 < s["safe_limit_mN"]
    else:
        assert s["max_scleral_force_mN"] < s["safe_limit_mN"]
        assert not s["force_above_safe_limit"]
    assert np.isfinite(s["mean_x_error_mm"]) and np.isfinite(s["mean_y_error_mm"])
    report = (out / "report.md").read_text()
    assert "| protocol | predictor | goals | reached | landed |" in report
    assert f"| {protocol} | oracle | 2 | {s['reached']} | {s['landed']} |" in report
    for png in ("landing.png", "forces.png", "side.png"):
        assert (out / png).stat().st_size > 10_000, png


def test_the_oracle_reaches_intact_goals_without_hits(tmp_path) -> None:
    s = run_protocol(_app(tmp_path, "intact_mpc_300um", 3))
    assert s["reached"] == 3, s
    assert s["hits"] == 0
    assert s["mean_x_error_mm"] < 0.05 and s["mean_y_error_mm"] < 0.05


def test_a_goal_off_the_view_fails_alone_with_a_clear_error(tmp_path) -> None:
    app = _app(tmp_path, "intact_mpc_300um", 2).validate()
    nav = Navigator(app)
    bad, _ = nav.run_trial(0, np.array([-20.0, 100.0]))
    assert bad.status == "failed" and "outside" in bad.error and "-20.0" in bad.error
    corner, _ = nav.run_trial(1, np.array([2.0, 2.0]))  # its 200 samples leave the image
    assert corner.status == "failed" and "outside the 640x480 image" in corner.error
    good, _ = nav.run_trial(2, np.array([320.0, 240.0]))
    assert good.status == "reached" and good.reached and not good.error, good.reason
    assert good.landed and good.xy_error_mm <= 0.05


def test_goal_grid_spans_the_area() -> None:
    g = goal_grid(20, (80.0, 60.0), np.array([320.0, 240.0]))
    assert g.shape == (20, 2)
    assert np.allclose(g.min(axis=0), [280.0, 210.0]) and np.allclose(g.max(axis=0), [360, 270])
    assert len({tuple(r) for r in g}) == 20


def test_recording_per_trial_is_a_valid_mcap(tmp_path) -> None:
    from retnav.data.mcap_io import verify_recording

    app = _app(tmp_path, "intact_mpc_300um", 1, "protocol.record=true", "protocol.record_every=5")
    run_protocol(app)
    rec = tmp_path / "intact_mpc_300um" / "recordings" / "trial_000.mcap"
    info = verify_recording(str(rec))
    assert info["n_frames"] > 3


def test_bad_protocol_values_are_refused(tmp_path) -> None:
    from retnav.errors import ConfigError

    with pytest.raises(ConfigError, match="protocol.n_goals"):
        _app(tmp_path, "intact_mpc_300um", 0)
    with pytest.raises(ConfigError, match="predictor.path"):
        load("navigate", ["predictor=network"])


def test_protocol_all_runs_rows_through_the_cli(tmp_path) -> None:
    import subprocess
    import sys
    from pathlib import Path

    exe = Path(sys.executable).parent / "retnav-navigate"
    out = tmp_path / "all"
    r = subprocess.run([str(exe), "protocol=all", "protocol.rows=[intact_mpc_300um,open_sky_cc]",
                        "protocol.n_goals=1", f"output_dir={out}", "progress=false"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    for row in ("intact_mpc_300um", "open_sky_cc"):
        assert json.loads((out / row / "summary.json").read_text())["n_goals"] == 1
    report = (out / "report.md").read_text()
    assert "intact_mpc_300um" in report and "open_sky_cc" in report
    assert "intact_mpc_300um/landing.png" in report


def test_landed_is_near_the_goal_in_xy_above_the_retina_and_not_too_high() -> None:
    from retnav.nav.runner import landed

    assert landed(0.05, 0.10, 0.1)               # on both edges: 0.05 mm XY, 0.1 + 0 mm high
    assert landed(0.0, 0.15, 0.1)                # stop distance + 0.05 mm
    assert not landed(0.0501, 0.05, 0.1)         # too far in XY (the norm)
    assert not landed(0.01, 0.1501, 0.1)         # stopped too high
    assert not landed(0.01, 0.0, 0.1)            # on the retina
    assert not landed(0.01, -0.02, 0.1)          # inside it
    assert landed(0.01, 0.33, 0.3) and not landed(0.01, 0.36, 0.3)
    assert not landed(float("nan"), 0.1, 0.1)


def test_a_low_sclera_safe_limit_is_the_one_the_summary_uses(tmp_path) -> None:
    s = run_protocol(_app(tmp_path, "intact_mpc_300um", 1, "sclera.safe_limit_mN=0.1",
                          "report=false"))
    assert s["safe_limit_mN"] == 0.1
    assert s["max_scleral_force_mN"] > 0.1 and s["force_above_safe_limit"]


def test_the_control_rate_comes_from_the_robot_config(tmp_path) -> None:
    """robot.control_rate_hz=10: the world, the controller and the runner step 0.1 s."""
    for protocol in ("intact_mpc_300um", "open_sky_cc"):
        app = _app(tmp_path, protocol, 1, "robot.control_rate_hz=10", "report=false").validate()
        nav = Navigator(app)
        assert nav.world.robot.period == pytest.approx(0.1)
        assert nav.period_s == pytest.approx(0.1)
        ctrl = nav.controller()
        assert ctrl.config.control_period_s == pytest.approx(0.1)
        assert ctrl.config.a_max_mm_s2 == app.robot.a_max_mm_s2
        assert ctrl.config.v_max_mm_s == app.robot.v_max_mm_s
        res, trace = nav.run_trial(0, np.array([320.0, 240.0]))
        assert res.status == "reached", res.reason
        # world time, controller time and the runner's count of periods agree
        assert np.allclose(np.diff(trace.t), 0.1)
        assert trace.t[-1] == pytest.approx(res.n_periods * 0.1)
        assert res.time_s == pytest.approx(res.n_periods * 0.1)
        s = run_protocol(app)
        assert s["simulated_s"] == pytest.approx(s["n_goals"] * res.n_periods * 0.1, abs=0.01)


def test_controller_fields_owned_by_the_robot_or_protocol_are_refused(tmp_path) -> None:
    from retnav.errors import ConfigError

    with pytest.raises(ConfigError, match=r"controller.control_period_s.*robot.control_rate_hz"):
        _app(tmp_path, "intact_mpc_300um", 1, "controller.control_period_s=0.1")
    with pytest.raises(ConfigError, match=r"controller.a_max_mm_s2.*robot.a_max_mm_s2"):
        _app(tmp_path, "intact_mpc_300um", 1, "controller.a_max_mm_s2=5.0")
    with pytest.raises(ConfigError, match=r"controller.stop_distance_mm.*protocol"):
        _app(tmp_path, "intact_mpc_300um", 1, "controller.stop_distance_mm=0.2")
    # the controller's own options pass through to the controller
    app = _app(tmp_path, "intact_mpc_300um", 1, "controller.funnel_slope=5.0",
               "controller.weights.w_track=2.0", "protocol.stop_distance_mm=0.2")
    cfg = Navigator(app).controller().config
    assert (cfg.funnel_slope, cfg.weights.w_track, cfg.stop_distance_mm) == (5.0, 2.0, 0.2)


class _StubNetwork:
    """Just the sidecar: the eye-kind check runs before any prediction."""

    def __init__(self, training: dict | None) -> None:
        self.meta = {"training": training} if training is not None else {}


def _network_app(tmp_path, *extra: str):
    return load("navigate", ["protocol=intact_mpc_300um", "predictor=network",
                             "predictor.path=/models/open_sky_artifact", "protocol.n_goals=1",
                             f"output_dir={tmp_path}", "progress=false", *extra])


def test_a_network_of_another_eye_kind_is_refused(tmp_path) -> None:
    from retnav.errors import ConfigError

    app = _network_app(tmp_path)
    with pytest.raises(ConfigError) as err:
        Navigator(app, _StubNetwork({"cache_eye_kinds": ["open_sky"]}))
    msg = str(err.value)
    assert err.value.field == "predictor.path" and "/models/open_sky_artifact" in msg
    assert "['open_sky']" in msg and "'intact'" in msg
    assert "predictor.allow_eye_kind_mismatch=true" in msg
    # the right kind passes
    Navigator(app, _StubNetwork({"cache_eye_kinds": ["intact", "open_sky"]}))


def test_the_eye_kind_override_and_a_sidecar_without_kinds_warn(tmp_path, caplog) -> None:
    import logging

    app = _network_app(tmp_path, "predictor.allow_eye_kind_mismatch=true")
    with caplog.at_level(logging.WARNING, logger="retnav.nav.runner"):
        Navigator(app, _StubNetwork({"cache_eye_kinds": ["open_sky"]}))
    assert "allow_eye_kind_mismatch=true" in caplog.text and "open_sky" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="retnav.nav.runner"):
        Navigator(_network_app(tmp_path), _StubNetwork(None))
    assert "names no training eye kinds" in caplog.text


def test_the_report_names_the_predictor_of_each_row(tmp_path) -> None:
    from retnav.nav.report import predictor_label, write_report

    base = {"n_goals": 1, "reached": 1, "landed": 1, "hits": 0, "mean_x_error_mm": 0.01,
            "mean_y_error_mm": 0.01, "final_clearance_mean_mm": 0.08,
            "final_clearance_min_mm": 0.07, "mean_time_s": 4.0, "mean_scleral_force_mN": 1.0,
            "max_scleral_force_mN": 2.0, "failed": 0, "timeouts": 0, "safe_stops": 0,
            "errors": [], "eye_seed": 0, "force_above_safe_limit": False,
            "safe_limit_mN": 115.0}
    rows = [dict(base, protocol="open_sky_cc", predictor="network",
                 predictor_path="data/runs/x/artifact"),
            dict(base, protocol="intact_mpc_300um", predictor="oracle", predictor_path=None)]
    assert predictor_label(rows[0]) == "network (`data/runs/x/artifact`)"
    text = write_report(tmp_path, rows, tmp_path).read_text()
    assert "| open_sky_cc | network (`data/runs/x/artifact`) | 1 | 1 | 1 |" in text
    assert "| intact_mpc_300um | oracle | 1 | 1 | 1 |" in text
    assert "0.080 / 0.070" in text


@pytest.mark.parametrize("protocol", ["intact_drift_1mm", "intact_jumps_1500um"])
def test_each_trial_draws_its_own_head_motion(tmp_path, protocol) -> None:
    nav = Navigator(_app(tmp_path, protocol, 1))
    ends = []
    for trial in (0, 1):
        nav._reset_stage(trial)
        ends.append(np.concatenate([m.end for m in nav.world.stage.moves]))
    assert ends[0].shape == ends[1].shape and not np.allclose(ends[0], ends[1])



@pytest.mark.parametrize("protocol", ["intact_mpc_300um", "open_sky_cc"])
def test_a_refit_near_the_goal_undoes_a_depth_bias_at_the_start(tmp_path, protocol,
                                                                 far_biased) -> None:
    """The fit at the click, 3 mm away, puts the retina 0.6 mm too high and the constraint
    holds the tip up there; fitted again at 1 mm (MPC) or at the open-sky switch (2 mm),
    where the depth is right, the tip lands."""
    from retnav.nav.loop import last_command
    from retnav.nav.runner import TrialResult, TrialTrace

    out = {}
    for refit in ("null", "2.0" if protocol == "open_sky_cc" else "1.0"):
        nav = Navigator(_app(tmp_path, protocol, 1, f"geometry.refit_distance_mm={refit}"))
        g = protocol_goals(nav.app.protocol, nav.world.camera)[0]
        res, tr = TrialResult(protocol, 0, *g), TrialTrace(goal_px=g)
        run = nav.begin(0, g, res, tr, predictor=far_biased(nav.predictor_for_trial(0)))
        nav.finish(run, last_command(run.periods))
        out[refit] = res
    before, after = out["null"], out[[k for k in out if k != "null"][0]]
    assert np.isnan(before.refit_s) and np.isfinite(after.refit_s)
    assert not before.landed and before.final_clearance_mm > 0.4, before
    assert after.landed and not after.hit, (after.final_clearance_mm, after.xy_error_mm)
    assert after.final_clearance_mm < before.final_clearance_mm - 0.3


def test_the_open_sky_second_look_undoes_a_bias_where_its_one_plan_is_made(tmp_path,
                                                                           far_biased) -> None:
    """Depth biased +0.5 mm out to 1.5 mm: wrong at the click and at the open-sky switch
    (2 mm), so the one fit and the one plan both hold the tip ~0.5 mm up. With
    ``protocol.open_sky_replan`` the retina is fitted again at 0.8 mm, the plan made again
    from there, and the tip lands."""
    from retnav.nav.loop import last_command
    from retnav.nav.runner import TrialResult, TrialTrace

    out = {}
    for replan in ("false", "true"):
        nav = Navigator(_app(tmp_path, "open_sky_cc", 1, "geometry.refit_distance_mm=0.8",
                             f"protocol.open_sky_replan={replan}"))
        g = protocol_goals(nav.app.protocol, nav.world.camera)[0]
        res, tr = TrialResult("open_sky_cc", 0, *g), TrialTrace(goal_px=g)
        pred = far_biased(nav.predictor_for_trial(0), bias=0.5, far_mm=1.5)
        run = nav.begin(0, g, res, tr, predictor=pred)
        nav.finish(run, last_command(run.periods))
        out[replan] = res
    one, two = out["false"], out["true"]
    assert one.replans == 0 and np.isnan(one.refit_s) and one.final_clearance_mm > 0.4, one
    assert two.replans >= 1 and np.isfinite(two.refit_s)
    assert two.landed and not two.hit, (two.final_clearance_mm, two.xy_error_mm)


def test_a_shared_depth_error_modelled_in_the_constraint_keeps_the_tip_off_the_retina(
        tmp_path, far_biased) -> None:
    """Every goal pixel of every frame read 0.08 mm too deep: the error the frame's points
    share, which the bootstrap over them cannot see. The open-sky plan hovers 0.05 mm over a
    retina fitted 0.08 mm low, and the tip goes in. With that error in the constraint
    (``geometry.shared_error_scale`` 2 over a table of sigma = 0.025 mm: sigma 0.05 mm) the
    margin becomes z_0.99 x 0.05 = 0.116 mm, and the tip stops above the retina, on the goal
    (a scale applied once, not squared, would give 0.058 mm: not enough)."""
    from retnav.geometry import Sigma2Table
    from retnav.nav.loop import last_command
    from retnav.nav.runner import TrialResult, TrialTrace

    out = {}
    for scale in (0.0, 2.0):
        nav = Navigator(_app(tmp_path, "open_sky_cc", 1))
        nav.app.geometry.shared_error_scale = scale
        nav.shared_error = Sigma2Table.constant(np.array([1e-4, 1e-4, 0.025 ** 2])) \
            if scale else None
        g = protocol_goals(nav.app.protocol, nav.world.camera)[0]
        res, tr = TrialResult("open_sky_cc", 0, *g), TrialTrace(goal_px=g)
        pred = far_biased(nav.predictor_for_trial(0), bias=-0.08, far_mm=0.0)
        run = nav.begin(0, g, res, tr, predictor=pred)
        nav.finish(run, last_command(run.periods))
        out[scale] = res
    bare, shared = out[0.0], out[2.0]
    assert bare.hit and bare.max_penetration_mm > 0.02, bare  # the supervisor pulls it out
    assert shared.landed and not shared.hit, (shared.final_clearance_mm, shared.xy_error_mm)
    # the margin it bought is the modelled error's, less the bias it covers: 0.116 - 0.08
    assert 0.0 < shared.min_clearance_mm and shared.final_clearance_mm < 0.08, shared
    # the stop's budget names the cause: a retina fitted 0.08 mm low, and the margin over it
    for r in (bare, shared):
        assert r.fit_error_mm + r.margin_mm + r.above_margin_mm == \
            pytest.approx(r.final_clearance_mm, abs=1e-9)
        assert r.fit_error_mm == pytest.approx(-0.08, abs=0.02), r
    assert shared.margin_mm > 2.326 * 0.05 - 0.005 > bare.margin_mm + 0.05, (shared, bare)


def test_the_stop_budget_splits_the_height_into_fit_error_margin_and_rest() -> None:
    """A sphere of radius 12 mm whose lower sheet is the plane z = 0 at the pole, its centre
    uncertain by sigma = 0.03 mm along z only: the 99 % boundary lies z_0.99 sigma = 0.0698 mm
    over the fitted retina. A tip 0.2 mm over the fit, truly 0.25 mm over the retina: the fit
    reads 0.05 mm low, and the tip is 0.2 - 0.0698 mm over the boundary."""
    from retnav.geometry.chance import ChanceConstraint
    from retnav.nav.runner import stop_budget

    Sigma = np.zeros((9, 9))
    Sigma[2, 2] = 0.03 ** 2
    ch = ChanceConstraint(np.array([0.0, 0.0, 12.0]), np.eye(3) / 12.0, Sigma)
    fit_err, margin, rest = stop_budget(ch, np.array([0.0, 0.0, 0.2]), 0.25)
    assert margin == pytest.approx(2.3263 * 0.03, abs=2e-4)
    assert fit_err == pytest.approx(0.05, abs=1e-9)
    assert rest == pytest.approx(0.2 - margin, abs=1e-9)
    # no constraint, or a tip outside the fit's footprint: nothing to split
    assert all(np.isnan(stop_budget(None, np.zeros(3), 0.1)))
    assert all(np.isnan(stop_budget(ch, np.array([20.0, 0.0, 0.2]), 0.1)))


def test_a_shared_depth_error_is_read_from_the_artifact_and_none_for_the_oracle(
        tmp_path) -> None:
    with pytest.raises(ConfigError, match="geometry.shared_error_scale") as err:
        _app(tmp_path, "open_sky_cc", 1, "geometry.shared_error_scale=6").validate()
    assert "[0, 5]" in str(err.value)
    # the oracle's noise is drawn per pixel: nothing shared, nothing added
    nav = Navigator(_app(tmp_path, "open_sky_cc", 1, "geometry.shared_error_scale=1.0"))
    assert nav.shared_error is None
    # a network: its sidecar's robust validation error, (1.4826 x median |e|)^2 per group
    med = [[0.01, 0.01, 0.03], [0.02, 0.02, 0.05]]
    nav.network = SimpleNamespace(meta={"val_error_table": {"groups": [
        {"lo_mm": 0.0, "hi_mm": 0.5, "median_abs_mm": med[0]},
        {"lo_mm": 0.5, "hi_mm": "inf", "median_abs_mm": med[1]}]}})
    t = nav._shared_error()
    np.testing.assert_allclose(t.variances_for(np.array([0.2, 3.0])),
                               (1.4826 * np.array(med)) ** 2)
    # one whose sidecar has no error table (never evaluated) is refused, by name
    nav.network = SimpleNamespace(meta={})
    nav.app.predictor.path = "runs/x/artifact"
    with pytest.raises(ConfigError, match="geometry.shared_error_scale") as err:
        nav._shared_error()
    assert "val_error_table" in str(err.value) and "runs/x/artifact" in str(err.value)


def test_a_third_look_undoes_the_bias_that_the_second_one_still_reads(tmp_path,
                                                                     far_biased) -> None:
    """Depth +0.5 mm beyond 1.5 mm and -0.15 mm (too deep, the network's dip at 1-1.5 mm:
    docs/perception.md) beyond 0.5 mm: the second look at 0.8 mm fits the retina too deep
    and the tip goes into it; a third look at 0.45 mm (``geometry.refit_then_mm``), where
    the depth is right, fits and plans again before the contact, and the tip lands. Every
    look is counted."""
    from retnav.nav.loop import last_command
    from retnav.nav.runner import TrialResult, TrialTrace

    out = {}
    for then in ("[]", "[0.45]"):
        nav = Navigator(_app(tmp_path, "open_sky_cc", 1, "geometry.refit_distance_mm=0.8",
                             f"geometry.refit_then_mm={then}", "protocol.open_sky_replan=true"))
        g = protocol_goals(nav.app.protocol, nav.world.camera)[0]
        res, tr = TrialResult("open_sky_cc", 0, *g), TrialTrace(goal_px=g)
        near = far_biased(nav.predictor_for_trial(0), bias=-0.15, far_mm=0.5)
        run = nav.begin(0, g, res, tr, predictor=far_biased(near, bias=0.65, far_mm=1.5))
        nav.finish(run, last_command(run.periods))
        out[then] = res
    two, three = out["[]"], out["[0.45]"]
    assert two.refits == 1 and two.replans == 1, two
    assert two.hit and two.final_clearance_mm < -0.05, two
    assert three.refits == 2 and three.replans == 2, three
    assert three.landed and not three.hit, (three.final_clearance_mm, three.xy_error_mm)


@pytest.mark.parametrize("then, why", [
    ("[1.5]", "each under the one before"),
    ("[0.5,0.6]", "each under the one before"),
    ("[0.01]", "refit_then_mm[0]"),
])
def test_further_looks_must_come_nearer_each_time(tmp_path, then, why) -> None:
    with pytest.raises(ConfigError, match="geometry.refit_then_mm") as err:
        _app(tmp_path, "open_sky_cc", 1, "geometry.refit_distance_mm=1.2",
             f"geometry.refit_then_mm={then}")
    assert why in str(err.value)


@pytest.mark.parametrize("extra, field", [
    (("protocol.open_sky_replan=true",), "protocol.open_sky_replan"),
    (("geometry.refit_distance_mm=null",), "geometry.refit_distance_mm"),
    (("geometry.refit_distance_mm=2.5",), "geometry.refit_distance_mm"),
])
def test_a_second_look_without_a_nearer_distance_or_on_the_mpc_is_refused(tmp_path, extra,
                                                                          field) -> None:
    from retnav.errors import ConfigError

    protocol = "intact_mpc_300um" if extra[0].startswith("protocol.") else "open_sky_cc"
    more = () if protocol == "intact_mpc_300um" else ("protocol.open_sky_replan=true",)
    with pytest.raises(ConfigError) as err:
        _app(tmp_path, protocol, 1, *extra, *more)
    assert err.value.field == field


class _EyeFollowingSpy:
    """The oracle, recording what the loop tells a network about the tracked eye."""

    def __init__(self, inner) -> None:
        self.inner, self.shifts = inner, []

    def predict(self, image, goal_px):
        return self.inner.predict(image, goal_px)

    def follow_eye(self, shift_px, shift_mm) -> None:
        self.shifts.append((np.array(shift_px, float), np.array(shift_mm, float)))


def test_the_loop_moves_the_light_pipe_with_the_tracked_eye(tmp_path) -> None:
    """Under drift the loop hands the predictor the tracked eye's shift every period: in px
    the goal pixel's motion since the click, in mm its robot-frame offset (no depth)."""
    from retnav.nav.loop import eye_offset, last_command
    from retnav.nav.runner import TrialResult, TrialTrace

    nav = Navigator(_app(tmp_path, "intact_drift_300um", 1))
    g = protocol_goals(nav.app.protocol, nav.world.camera)[0]
    res, tr = TrialResult("intact_drift_300um", 0, *g), TrialTrace(goal_px=g)
    spy = _EyeFollowingSpy(nav.predictor_for_trial(0))
    run = nav.begin(0, g, res, tr, predictor=spy)
    nav.finish(run, last_command(run.periods))
    tracker = run.loop.tracker
    assert len(spy.shifts) >= res.n_periods > 10  # every period
    px, mm = spy.shifts[-1]
    np.testing.assert_allclose(px, tracker.goal_px - tracker.goal0)
    np.testing.assert_allclose(mm, eye_offset(tracker.displacement_mm()))
    assert max(float(np.abs(p).max()) for p, _ in spy.shifts) > 1.0  # the eye moved > 1 px


def test_a_refit_distance_out_of_range_is_refused(tmp_path) -> None:
    from retnav.errors import ConfigError

    with pytest.raises(ConfigError, match="geometry.refit_distance_mm"):
        _app(tmp_path, "intact_mpc_300um", 1, "geometry.refit_distance_mm=-1")


class _CorruptRefits:
    """Honest for the goal and the first ``honest`` geometry batches; the next ``bad`` batches
    (default: every later one, a re-fit's) come back scattered by 1-2 mm, as from a frame of
    gross outliers; honest again after them."""

    def __init__(self, inner, honest: int = 1, bad: float = np.inf) -> None:
        self.inner, self.batches, self.honest, self.bad = inner, 0, honest, bad
        self.rng = np.random.default_rng(0)

    def predict(self, image, goal_px):
        d, s = self.inner.predict(image, goal_px)
        if len(goal_px) > 1:
            self.batches += 1
            if self.honest < self.batches <= self.honest + self.bad:
                v = self.rng.normal(size=d.shape)
                v /= np.linalg.norm(v, axis=1, keepdims=True)
                d = d + v * self.rng.uniform(1.0, 2.0, (len(d), 1))
        return d, s


def test_a_refit_from_a_corrupted_batch_is_refused_and_the_first_fit_kept(tmp_path) -> None:
    from retnav.nav.loop import REFIT_TRIES
    from retnav.nav.runner import TrialResult, TrialTrace

    nav = Navigator(_app(tmp_path, "intact_mpc_300um", 1, "geometry.refit_distance_mm=1.2"))
    g = np.array([nav.world.camera.width / 2.0, nav.world.camera.height / 2.0])
    res, tr = TrialResult("intact_mpc_300um", 0, *g), TrialTrace(goal_px=g)
    pred = _CorruptRefits(nav.predictor_for_trial(0))
    run = nav.begin(0, g, res, tr, predictor=pred)
    first = run.loop.chance
    cmds = list(run.periods)
    reasons = [c.reason for c in cmds]
    nav.finish(run, cmds[-1])
    assert not run.loop.refit_at and pred.batches == 1 + REFIT_TRIES  # the look given up
    assert sum(r.startswith("refit refused") for r in reasons) == REFIT_TRIES
    assert run.loop.refit_s is None and np.isnan(res.refit_s) and run.loop.chance is first
    assert res.reached and not res.hit  # on the first fit, which was right


@pytest.mark.parametrize("then, bad", [("[]", 0), ("[0.45]", 0), ("[0.45]", 2)])
def test_a_look_where_the_plan_ends_short_lands_even_after_refusals(tmp_path, far_biased,
                                                                    then, bad) -> None:
    """Depth +0.6 mm beyond 1.2 mm: the look at 1.5 mm plans to 0.6 mm over the hover
    point, where the tip rests 0.6-0.7 mm from the goal, never as near as the next look's
    0.45 mm. Without it the trial ends up there; with it the retina is fitted again where
    the plan ended and the tip lands, also when the first ``bad`` fits there are refused
    (the tip held, the controller's look kept for the next period's try)."""
    from retnav.nav.loop import last_command
    from retnav.nav.runner import TrialResult, TrialTrace

    nav = Navigator(_app(tmp_path, "open_sky_cc", 1, "geometry.refit_distance_mm=1.5",
                         f"geometry.refit_then_mm={then}", "protocol.open_sky_replan=true"))
    g = protocol_goals(nav.app.protocol, nav.world.camera)[0]
    res, tr = TrialResult("open_sky_cc", 0, *g), TrialTrace(goal_px=g)
    pred = _CorruptRefits(far_biased(nav.predictor_for_trial(0), bias=0.6, far_mm=1.2),
                          honest=2, bad=bad)
    run = nav.begin(0, g, res, tr, predictor=pred)
    cmds = list(run.periods)
    nav.finish(run, last_command(cmds))
    assert sum(c.reason.startswith("refit refused") for c in cmds) == bad
    if then == "[]":
        assert res.refits == res.replans == 1 and res.final_clearance_mm > 0.5, res
        return
    assert res.refits == res.replans == 2 and pred.batches == 3 + bad, res
    assert res.landed and not res.hit, (res.final_clearance_mm, res.xy_error_mm)


def test_the_loose_stop_reads_the_protocols_xy_source(tmp_path) -> None:
    """With a hand-eye calibration 30 px off, the camera-read loose stop (XY < 2.3 px) never
    holds, so the tip goes on to the 0.1 mm stop; the belief-read one stops at 0.3 mm."""
    out = {}
    for src in ("belief", "camera"):
        app = _app(tmp_path / src, "intact_mpc_300um", 1, f"protocol.loose_stop_xy_from={src}",
                   "sensors.tip_px_error_px=[30.0,30.0]")
        res, _ = Navigator(app).run_trial(0, np.array([320.0, 240.0]))
        assert res.reached and not res.hit
        out[src] = res
    assert "XY error" in out["belief"].reason and 0.2 < out["belief"].final_clearance_mm < 0.35
    assert "XY error" not in out["camera"].reason
    assert out["camera"].final_clearance_mm < 0.15


class _HoverEndingNetwork:
    """A perfect network trained on trajectories that ended ``hover`` mm above the retina:
    the world's truth to that end point (the world is handed in once the Navigator has one)."""

    def __init__(self, hover: float) -> None:
        self.meta = {"training": {"cache_eye_kinds": ["open_sky"]}}
        self.hover, self.world = hover, None

    def predict(self, image, goal_px):
        d = self.world.true_vectors(np.asarray(goal_px, float), self.hover)
        return d, np.full_like(d, 0.005)


def test_the_label_hover_brings_a_network_that_learnt_end_points_down_to_the_retina(
        tmp_path) -> None:
    """Trained to end points 0.08 mm up, the network's goal is 0.08 mm high and open_sky_cc
    stops that much higher (0.13 mm); with predictor.label_hover_mm=0.08 the prediction it
    hands on reaches the retina and the tip stops where the truth would put it (0.05)."""
    from retnav.nav.loop import last_command
    from retnav.nav.runner import HoverCorrected, TrialResult, TrialTrace

    stops = {}
    for hover in ("0.0", "0.08"):
        app = load("navigate", ["protocol=open_sky_cc", "predictor=network",
                                "predictor.path=/models/hover", "protocol.n_goals=1",
                                f"predictor.label_hover_mm={hover}", f"output_dir={tmp_path}",
                                "progress=false"])
        net = _HoverEndingNetwork(0.08)
        nav = Navigator(app, net)
        net.world = nav.world
        assert isinstance(nav.network, HoverCorrected) == (hover != "0.0")
        assert nav.network.meta is net.meta  # everything but predict is the network's own
        g = protocol_goals(app.protocol, nav.world.camera)[0]
        if hover != "0.0":
            d, _ = nav.network.predict(None, np.asarray(g, float)[None])
            truth = nav.world.true_vectors(np.asarray(g, float)[None])
            np.testing.assert_allclose(d[:, 2], truth[:, 2], atol=0.002)
            # the end point lies on the pixel's ray, a little off z
            np.testing.assert_allclose(d[:, :2], truth[:, :2], atol=0.01)
        res, tr = TrialResult("open_sky_cc", 0, *g), TrialTrace(goal_px=g)
        run = nav.begin(0, g, res, tr)
        nav.finish(run, last_command(run.periods))
        assert res.reached and not res.hit, res
        stops[hover] = res.final_clearance_mm
    assert stops["0.0"] - stops["0.08"] == pytest.approx(0.08, abs=0.01), stops
    assert 0.0 < stops["0.08"] < 0.1


@pytest.mark.parametrize("bad", [-0.01, 0.6, float("nan")])
def test_a_label_hover_out_of_range_is_refused(tmp_path, bad) -> None:
    from retnav.errors import ConfigError

    with pytest.raises(ConfigError, match="predictor.label_hover_mm"):
        load("navigate", ["predictor=oracle", f"predictor.label_hover_mm={bad}",
                          f"output_dir={tmp_path}"]).validate()
