import dataclasses

import numpy as np
import pytest
from simhelpers import make_world, place

from retnav.dynamics import TipDynamics, TipState, so3_exp
from retnav.sim.config import DriftConfig, RobotConfig, ScleraConfig
from retnav.sim.robot import Robot
from retnav.sim.sclera import Sclera
from retnav.sim.stage import Stage
from retnav.sim.world import World, rcm_orientation


def test_robot_substeps_equal_the_planner_model():
    robot = Robot(RobotConfig(), np.random.default_rng(0))
    x0 = TipState(np.array([0.1, 0.2, 3.0]), so3_exp(np.array([0.1, -0.2, 0.3])),
                  np.array([0.5, -0.3, -1.0]), np.array([0.02, 0.01, -0.03]))
    robot.reset(x0)
    u = np.array([1.0, -2.0, 0.5, 0.2, -0.1, 0.05])
    trace = robot.advance(u, 0.0)
    model = TipDynamics(robot.dt_sub)
    x = x0
    for _ in range(robot.n_sub):
        x = model.step(x, u)
    s = robot.state
    assert robot.n_sub >= 66 and 1.0 / robot.dt_sub >= 1000.0
    assert np.allclose(s.p, x.p, atol=1e-12) and np.allclose(s.v, x.v, atol=1e-12)
    assert np.allclose(s.R, x.R, atol=1e-12) and np.allclose(s.w, x.w, atol=1e-12)
    assert np.allclose(trace.p[-1], x.p) and trace.t[-1] == pytest.approx(1 / 15)


def test_robot_respects_limits():
    cfg = RobotConfig()
    robot = Robot(cfg, np.random.default_rng(0))
    robot.reset(TipState(np.zeros(3), np.eye(3), np.zeros(3), np.zeros(3)))
    for _ in range(30):
        robot.advance(np.array([100.0, 0, 0, 0, 50.0, 0]), 0.0)
        assert np.linalg.norm(robot.state.v) <= cfg.v_max_mm_s + 1e-9
        assert np.linalg.norm(robot.state.w) <= cfg.w_max_rad_s + 1e-9


def test_scleral_force_zero_on_rcm_and_linear_in_offset():
    sclera = Sclera(ScleraConfig(noise_mN=0.0, damping_mN_s_per_mm=0.0), np.random.default_rng(0))
    p_s = np.array([0.0, -9.0, 19.0])
    tip = np.array([0.2, 0.1, 1.0])
    axis = (tip - p_s) / np.linalg.norm(tip - p_s)
    t = np.array([0.0, 0.001])
    f0 = sclera.forces(t, np.stack([tip, tip]), np.stack([axis, axis]), np.stack([p_s, p_s]))
    assert np.abs(f0).max() < 1e-9
    perp = np.cross(axis, [0, 0, 1.0])
    perp /= np.linalg.norm(perp)
    mags = []
    for d in (0.05, 0.1, 0.2, 0.4):
        sclera.reset()
        p = tip + d * perp  # axis kept: the shaft line misses the port by d
        f = sclera.forces(t, np.stack([p, p]), np.stack([axis, axis]), np.stack([p_s, p_s]))
        mags.append(np.linalg.norm(f[-1]))
    k = ScleraConfig().stiffness_mN_per_mm
    assert np.allclose(mags, k * np.array([0.05, 0.1, 0.2, 0.4]), rtol=1e-9)


def test_force_reading_is_in_the_tool_frame():
    sclera = Sclera(ScleraConfig(noise_mN=0.0), np.random.default_rng(0))
    R = rcm_orientation(np.array([0, 0, 1.0]), np.array([0, -9, 19.0]))
    f = 10.0 * R[:, 0]
    assert np.allclose(sclera.reading(f, R), [10.0, 0.0])


def test_world_reports_force_contact_and_clearance():
    w = make_world("open_sky", seed=2)
    place(w, 0.3)
    info = w.step(np.zeros(6))
    assert info.force_max_mN < 1e-6 + 0.0 and not info.contact
    assert info.clearance_mm == pytest.approx(0.3, abs=0.01)
    # Drive straight down at 1 mm/s for a second: contact must be logged.
    for _ in range(15):
        info = w.step(np.array([0, 0, -10.0, 0, 0, 0]))
    assert w.log.hit and w.log.min_clearance_mm < 0
    assert w.log.max_penetration_mm > 0


def test_drift_moves_incision_and_creates_force():
    drift = DriftConfig(kind="custom", waypoints=[[0.1, 0.3, 0.0]], move_duration_s=[0.5, 0.5])
    w = make_world("open_sky", seed=2)
    # a rigid eye: the port moves with the stage alone (the eye's turn: test_sim_sclera.py)
    w.eye_load.k = 0.0
    w.stage = Stage(drift)
    place(w, 1.0)
    p_s0 = w.incision.copy()
    forces = [w.step(np.zeros(6)).force_max_mN for _ in range(15)]
    assert np.allclose(w.incision - p_s0, [0.3, 0.0, 0.0], atol=1e-9)
    k = w.cfg.sclera.stiffness_mN_per_mm
    # The port moved 0.3 mm; the shaft did not: force ~ k * perpendicular part of 0.3 mm.
    a = w.state.axis
    e = np.array([0.3, 0, 0]) - (np.array([0.3, 0, 0]) @ a) * a
    assert forces[-1] == pytest.approx(k * np.linalg.norm(e), rel=0.02)
    assert forces[0] < forces[-1]


def test_stage_is_smooth_and_bounded():
    st = Stage(DriftConfig(kind="random", amplitude_mm=0.25, n_moves=3, seed=4))
    t = np.linspace(0, 10, 2001)
    o = st.offsets(t)
    assert np.all(np.abs(o[:, :2]) <= 0.25 + 1e-12) and np.all(o[:, 2] == 0)
    v = np.diff(o, axis=0) / np.diff(t)[:, None]
    assert np.max(np.abs(np.diff(v, axis=0))) < 0.05  # no jumps in velocity
    assert np.allclose(st.offset(5.5), st.offsets(np.array([5.5]))[0])


def test_rcm_orientation_passes_through_the_port():
    p, p_s = np.array([0.5, 0.2, 1.0]), np.array([-1.0, -9.0, 19.8])
    R = rcm_orientation(p, p_s)
    assert np.allclose(R.T @ R, np.eye(3)) and np.linalg.det(R) == pytest.approx(1)
    e = (p_s - p) - ((p_s - p) @ R[:, 2]) * R[:, 2]
    assert np.linalg.norm(e) < 1e-12
    assert (p - p_s) @ R[:, 2] > 0  # axis points from the handle toward the tip


def test_true_vectors_point_from_tip_to_hover_goal():
    w = make_world("open_sky", seed=2)
    place(w, 2.0)
    uv = np.array([[320.0, 240.0], [300.0, 260.0]])
    d = w.true_vectors(uv, hover_mm=0.05)
    goals = w.state.p + d
    assert np.allclose(w.project(goals), uv, atol=2.5)  # hover along the normal: ~1-2 px
    assert np.allclose(w.clearance(goals), 0.05, atol=1e-3)


def test_jumps_are_sudden_and_exactly_their_amplitude():
    cfg = DriftConfig(kind="jumps", amplitude_mm=1.5, n_moves=3, move_duration_s=[0.03, 0.06],
                      window_s=[1.0, 5.0], seed=4)
    st = Stage(cfg)
    assert len(st.moves) == 3
    prev = np.zeros(3)
    assert np.all(np.diff([m.t0 for m in st.moves]) >= 1.0)  # saccades, not one big jump
    for m in st.moves:
        assert 0.03 <= m.duration <= 0.06 and 1.0 <= m.t0 <= 5.0 + 2.0
        np.testing.assert_allclose(m.start, prev, atol=1e-12)
        assert np.linalg.norm(m.end - m.start) == pytest.approx(1.5, abs=1e-12)
        assert m.end[2] == 0.0
        # over within the move: the offset reaches the target at t0 + duration
        np.testing.assert_allclose(st.offset(m.t0 + m.duration + 1e-9), m.end, atol=1e-9)
        prev = m.end
    assert len({tuple(np.round(m.end - m.start, 6)) for m in st.moves}) == 3  # directions vary


def test_a_2mm_jump_of_the_eye_loads_the_sclera_to_the_preload_not_to_k_times_the_jump():
    peaks, slips = {}, {}
    for preload in (None, 90.0):
        w = make_world("intact", seed=2)
        robot = dataclasses.replace(w.cfg.robot, mount_preload_mN=preload)
        w = World(dataclasses.replace(w.cfg, robot=robot))
        place(w, 0.5)
        w.stage.add_move(0.2, 0.03, np.array([2.0, 0.0, 0.0]))  # the robot does not follow
        w.stage.add_move(1.0, 0.5, np.zeros(3))  # and the eye comes back
        info = [w.step(np.zeros(6)) for _ in range(25)]
        peaks[preload] = max(i.force_max_mN for i in info)
        slips[preload] = max(i.mount_slip_mm for i in info)
        if preload is not None:  # the eye back, the spring has centred the tool again
            assert info[-1].mount_slip_mm == 0.0 and not w.mount.slipped
            assert np.array_equal(w.state.p, w.robot.state.p)
    k = ScleraConfig().stiffness_mN_per_mm
    assert peaks[None] > k * 2.0 * 0.85 and slips[None] == 0.0  # the eye's turn takes some
    assert peaks[90.0] <= 90.0 + RobotConfig().mount_stiffness_mN_per_mm * 2.0
    assert slips[90.0] > 0.5
