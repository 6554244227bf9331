"""The sensor boundary: the control loop sees only what a real robot sees."""

from __future__ import annotations

import ast
import functools
import sys
from pathlib import Path

import numpy as np
import pytest

import retnav
from retnav.configs import load
from retnav.dynamics import so3_exp
from retnav.nav import loop as loop_mod
from retnav.nav.loop import plane_px_to_mm, tracker_mask
from retnav.nav.runner import Navigator
from retnav.nav.sensors import Sensors, VelocityEstimator
from retnav.sim.config import RobotConfig
from retnav.sim.robot import Robot
from retnav.sim.world import World

PKG = Path(retnav.__file__).parent
#: Code on the robot's side of the boundary: none of it may read the world's truth.
ROBOT_SIDE = [PKG / "nav" / "loop.py", PKG / "tracking", PKG / "control", PKG / "geometry"]
#: World members that are truth (the true state, the eye's surface, the drift, the shadow).
TRUTH_PROPERTIES = ("state", "offset", "incision")
TRUTH_METHODS = ("shadow_tip", "retina_at_pixels", "true_vectors", "clearance", "goal_points",
                 "surface_z")


def _robot_side(filename: str) -> bool:
    f = Path(filename).resolve()
    return any(f == p or p in f.parents for p in ROBOT_SIDE)


@pytest.fixture
def truth_readers(monkeypatch):
    """Records the file of every direct reader of a World truth member."""
    seen: list[str] = []

    def spy_property(name):
        prop = getattr(World, name)

        def get(self):
            seen.append(sys._getframe(1).f_code.co_filename)
            return prop.fget(self)
        monkeypatch.setattr(World, name, property(get))

    def spy_method(name):
        fn = getattr(World, name)

        @functools.wraps(fn)
        def wrapped(self, *a, **k):
            seen.append(sys._getframe(1).f_code.co_filename)
            return fn(self, *a, **k)
        monkeypatch.setattr(World, name, wrapped)

    for n in TRUTH_PROPERTIES:
        spy_property(n)
    for n in TRUTH_METHODS:
        spy_method(n)
    return seen


def test_the_guard_sees_a_truth_read_from_the_loop(truth_readers):
    """The spy itself works: a read compiled as if in loop.py is attributed to loop.py."""
    w = World(load("navigate", ["protocol=intact_drift_300um"]).world_config())
    exec(compile("w.state\nw.shadow_tip()", str(PKG / "nav" / "loop.py"), "exec"), {"w": w})
    assert sum(_robot_side(f) for f in truth_readers) == 2


@pytest.mark.parametrize("protocol", ["intact_drift_300um", "open_sky_cc"])
def test_the_loop_never_reads_the_world_truth(tmp_path, truth_readers, protocol):
    app = load("navigate", [f"protocol={protocol}", "predictor=oracle", "protocol.n_goals=1",
                            f"output_dir={tmp_path}", "progress=false"])
    nav = Navigator(app)
    res, trace = nav.run_trial(0, np.array([320.0, 240.0]))
    assert res.status == "reached", res.reason
    assert truth_readers, "the scorer reads the truth; the spy must see it"
    bad = sorted({f for f in truth_readers if _robot_side(f)})
    assert not bad, f"truth read from the robot's side: {bad}"


def test_the_loop_module_names_no_world():
    tree = ast.parse(Path(loop_mod.__file__).read_text())
    names = {n.id for n in ast.walk(tree) if isinstance(n, ast.Name)}
    attrs = {n.attr for n in ast.walk(tree) if isinstance(n, ast.Attribute)}
    imports = {a.name for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)
               for a in n.names} | {n.module for n in ast.walk(tree)
                                    if isinstance(n, ast.ImportFrom)}
    assert "world" not in names and "_world" not in attrs and "World" not in imports
    assert "retnav.sim.world" not in imports


def _robot(noise: bool) -> Robot:
    cfg = RobotConfig(encoder_noise_mm=0.001 if noise else 0.0,
                      encoder_noise_rad=0.0002 if noise else 0.0)
    r = Robot(cfg, np.random.default_rng(0))
    from retnav.dynamics import TipState
    r.reset(TipState(np.array([1.0, 2.0, 3.0]), so3_exp(np.array([0.2, -0.1, 0.05])),
                     np.zeros(3), np.zeros(3)))
    return r


def _accels(k: int) -> np.ndarray:
    # smooth, inside the limits (10 mm/s^2, 1 rad/s^2), so the robot does not saturate
    return np.array([2.0 * np.sin(0.3 * k), 1.5 * np.cos(0.2 * k), -np.cos(0.15 * k),
                     0.2 * np.sin(0.25 * k), 0.1 * np.cos(0.1 * k), -0.15 * np.cos(0.4 * k)])


@pytest.mark.parametrize("blend", [0.0, 0.5, 0.9])
def test_velocity_estimate_is_exact_on_noiseless_unsaturated_motion(blend):
    r = _robot(noise=False)
    est = VelocityEstimator(r.period, blend)
    est.reset(*r.encoders())
    for k in range(40):
        u = _accels(k)
        r.advance(u, 0.0)
        v, w = est.update(*r.encoders(), u)
        np.testing.assert_allclose(v, r.state.v, atol=1e-9)
        # rotations do not commute: the sub-steps compose to the estimate to second order
        # (without the half-period term the error would be T a / 2 ~ 7e-3 rad/s)
        assert np.linalg.norm(w - r.state.w) < 1e-4


def test_velocity_filter_beats_plain_encoder_differences_under_noise():
    errs = {}
    for blend in (0.0, 0.9):
        r = _robot(noise=True)
        est = VelocityEstimator(r.period, blend, r.cfg)
        est.reset(*r.encoders())
        e = []
        for k in range(300):
            u = _accels(k)
            r.advance(u, 0.0)
            v, w = est.update(*r.encoders(), u)
            e.append(np.concatenate([v - r.state.v, w - r.state.w]))
        errs[blend] = np.sqrt(np.mean(np.square(e[50:]), axis=0))
    # plain differences: sqrt(2) x 0.2 mrad / (1/15 s) ~ 4 mrad/s per axis
    assert 2e-3 < errs[0.0][3:].mean() < 6e-3
    assert np.all(errs[0.9] < 0.5 * errs[0.0])


def test_velocity_estimate_follows_a_saturated_command():
    r = _robot(noise=True)
    est = VelocityEstimator(r.period, 0.9, r.cfg)
    est.reset(*r.encoders())
    u = np.array([0.0, 0.0, -8.0, 0.0, 0.0, 0.0])  # past v_max = 3 mm/s within 0.4 s
    for _ in range(60):
        r.advance(u, 0.0)
        v, _ = est.update(*r.encoders(), u)
    assert abs(r.state.v[2] + r.cfg.v_max_mm_s) < 1e-9
    assert abs(v[2] - r.state.v[2]) < 0.02


def test_rcm_registration_error_has_its_size_and_is_horizontal():
    app = load("navigate", ["protocol=intact_mpc_300um", "robot.encoder_noise_mm=0.0"])
    w = World(app.world_config())
    s = Sensors(w, rcm_error_mm=0.2, rng=np.random.default_rng(1))
    errs = np.array([s.register_rcm() - w.incision for _ in range(20)])
    np.testing.assert_allclose(np.linalg.norm(errs[:, :2], axis=1), 0.2, atol=1e-12)
    np.testing.assert_allclose(errs[:, 2], 0.0, atol=1e-12)
    assert np.ptp(np.arctan2(errs[:, 1], errs[:, 0])) > 2.0  # directions drawn, not fixed


def test_plane_px_to_mm_inverts_the_camera_on_its_plane():
    w = World(load("navigate", ["protocol=intact_mpc_300um"]).world_config())
    cam = w.camera
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(-4, 4, 30), rng.uniform(-3, 3, 30), np.full(30, -1.7)])
    xy = plane_px_to_mm(cam, -1.7)(cam.project(pts))
    np.testing.assert_allclose(xy, pts[:, :2], atol=1e-6)


def test_tracker_mask_covers_the_shaft_and_a_shadow_disk_that_grows_with_height():
    from retnav.nav.loop import SHADOW_DISK_MAX_PX

    w = World(load("navigate", ["protocol=intact_mpc_300um"]).world_config())
    cam = w.camera
    st = w.state
    masked = []
    for h in (0.0, 0.2, 2.0, 4.0):
        m = tracker_mask(cam, cam.project, st.p, st.R, h)
        tip = cam.project(st.p[None])[0].round().astype(int)
        assert m[tip[1], tip[0]] == 0
        masked.append(int((m == 0).sum()))
    assert masked[0] < masked[1] < masked[2] == masked[3]  # grows, then capped
    disk = np.pi * SHADOW_DISK_MAX_PX**2
    assert masked[3] < 2.0 * disk + masked[0]  # the cap keeps most of the view for tracking


def test_the_tracker_mask_sits_where_the_calibration_puts_the_tool_not_where_it_is():
    """The mask is drawn through the robot-to-camera calibration (its error included), so
    a 40 px calibration error moves it 40 px: the loop never reads the exact projection."""
    w = World(load("navigate", ["protocol=intact_mpc_300um",
                                "robot.encoder_noise_mm=0.0"]).world_config())
    exact = Sensors(w)
    off = Sensors(w, tip_px_error_px=40.0, tip_rng=np.random.default_rng(3))
    for s in (exact, off):
        s.start()
    p, R = exact.encoders()
    err = off.tip_px() - exact.tip_px()
    assert np.hypot(*err) == pytest.approx(40.0, abs=1e-9)
    np.testing.assert_allclose(off.project_px(p[None]) - exact.project_px(p[None]), err[None])
    m0 = tracker_mask(exact.camera, exact.project_px, p, R, 1.0)
    m1 = tracker_mask(off.camera, off.project_px, p, R, 1.0)
    assert (m0 == 0).sum() == pytest.approx((m1 == 0).sum(), rel=0.05)
    # the masked region's centroid moves with the calibration error, to a pixel
    c0 = np.argwhere(m0 == 0).mean(0)[::-1]
    c1 = np.argwhere(m1 == 0).mean(0)[::-1]
    np.testing.assert_allclose(c1 - c0, err, atol=1.0)


def test_the_force_reading_corrects_a_wrong_rcm_registration(tmp_path):
    """A 0.2 mm registration error loads the sclera with about k x 0.2 mm = 20 mN if the
    loop trusts it; refining the RCM point from the force reading relieves it."""
    means = {}
    for gain in (0.0, 0.3):
        app = load("navigate", ["protocol=intact_mpc_300um", "predictor=oracle",
                                f"output_dir={tmp_path}", "progress=false",
                                "sensors.rcm_error_mm=[0.2,0.2]",
                                f"sensors.rcm_force_gain={gain}"])
        res, _ = Navigator(app).run_trial(0, np.array([320.0, 240.0]))
        assert res.reached and res.landed and not res.hit
        means[gain] = res.mean_scleral_force_mN
    assert 12.0 < means[0.0] < 25.0
    assert means[0.3] < 0.25 * means[0.0]


def test_no_stop_rule_is_met_while_the_goal_tracker_has_lost_its_lock():
    """After a jump the tracker may lose the goal: its pixel then shows the retina under the
    tip, so a stop rule met there would end the trial over the wrong spot. The loop holds
    instead, without asking the controller, and asks again once the lock is back."""
    from retnav.control.mpc import MPCCommand
    from retnav.nav.loop import LoopState, control_periods
    from retnav.sim.config import WorldConfig

    w = World(WorldConfig())
    sensors = Sensors(w)
    sensors.start()

    class Lost:  # a tracker that has lost its lock, then finds it again
        locked = False
        goal_px = np.array([320.0, 240.0])

        def update(self, frame, mask):
            pass

        def displacement_mm(self):
            return np.zeros(2)

    class Reached:  # a controller whose stop rule always holds
        calls = 0

        def step(self, *args):
            Reached.calls += 1
            return MPCCommand(u=np.zeros(6), done=True, reason="reached", status="reached")

    class Near:
        def predict(self, frame, goal_px):
            return np.array([[0.0, 0.0, -0.05]]), np.full((1, 3), 0.01)

    tracker = Lost()
    loop = LoopState(Near(), Reached(), tracker, w.incision.copy())
    periods = control_periods(sensors, loop, sensors.frame(), tracker.goal_px.copy(), 5.0, True)
    cmds = [next(periods) for _ in range(3)]
    assert Reached.calls == 0
    assert all(not c.done and c.status == "holding" and "lock" in c.reason for c in cmds)
    tracker.locked = True
    assert next(periods).status == "reached" and Reached.calls == 1


def test_the_loose_stop_reads_the_belief_or_the_calibrated_camera_never_the_exact_tip():
    """The paper's 2.3 px rule without the tip's exact projection (the world's truth): from
    the belief at the microscope's scale, which for a goal at the tip's height is the
    projected distance (a camera looking straight down maps a horizontal plane linearly);
    or from the hand-eye calibration, which carries its error."""
    from retnav.errors import ConfigError
    from retnav.nav.loop import stop_xy_px

    app = load("navigate", ["protocol=intact_mpc_300um", "robot.encoder_noise_mm=0.0"])
    w = World(app.world_config())
    s = Sensors(w, tip_px_error_px=2.0)
    s.start()
    cam = s.camera
    p = s.encoders()[0]
    for off in ([0.03, -0.02], [0.0, 0.05], [-0.2, 0.1]):
        goal = p + np.array([off[0], off[1], 0.0])
        exact = float(np.hypot(*(cam.project(goal[None])[0] - cam.project(p[None])[0])))
        got = stop_xy_px("belief", s, goal - p, np.zeros(2), goal[2])
        assert got == pytest.approx(exact, rel=0.01)
        assert got == pytest.approx(np.hypot(*off) / cam.mm_per_px_at(goal[2]), rel=1e-12)
    # the tip exactly over the goal pixel: the calibrated camera still sees its 2 px error
    g = cam.project(p[None])[0]
    assert stop_xy_px("camera", s, np.zeros(3), g, p[2]) == pytest.approx(2.0, abs=1e-9)
    with pytest.raises(ConfigError, match="loose_stop_xy_from"):
        load("navigate", ["protocol=intact_mpc_300um", "protocol.loose_stop_xy_from=tip"])
