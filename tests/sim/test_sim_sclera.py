"""The trocar's friction and the eye turning under the port's load: statics and signs."""

import dataclasses

import numpy as np
import pytest

from retnav.sim.config import EyeConfig, ScleraConfig, WorldConfig
from retnav.sim.sclera import Sclera, ToolMount, rcm_offset
from retnav.sim.world import World


def _world(**sclera) -> World:
    cfg = ScleraConfig(noise_mN=0.0, **sclera)
    return World(WorldConfig(eye=EyeConfig(seed=2), sclera=cfg))


def _held_off_the_port(w: World, miss_mm: float = 0.2) -> np.ndarray:
    """The tool at rest 1 mm above the retina, its shaft missing the port by ``miss_mm``
    across (the registered RCM point is wrong); returns the miss (3,) mm."""
    tip = w.default_tip(1.0, (0.3, -0.2))
    axis = tip - w.incision
    axis /= np.linalg.norm(axis)
    miss = np.cross(axis, [0.0, 0.0, 1.0])
    miss *= miss_mm / np.linalg.norm(miss)
    w.reset(w.rcm_state(tip, w.incision + miss))
    return miss


def _force(w: World) -> np.ndarray:
    """The sclera's static force on the shaft now (3,) mN (no damping at rest)."""
    st = w.state
    e = rcm_offset(st.p[None], st.axis[None], w.incision)[0]
    return w.cfg.sclera.stiffness_mN_per_mm * e


def test_the_eye_turns_until_its_torque_balances_the_load() -> None:
    rigid, soft = _world(eye_rot_stiffness_mN_mm_per_rad=0.0), _world()
    for w in (rigid, soft):
        miss = _held_off_the_port(w)
        for _ in range(45):  # 3 s = 30 time constants, at rest: friction 0
            info = w.step(np.zeros(6))
    k = rigid.cfg.sclera.stiffness_mN_per_mm
    assert info.force_max_mN == pytest.approx(np.linalg.norm(_force(soft)), rel=1e-3)
    f_rigid, f_soft = np.linalg.norm(_force(rigid)), np.linalg.norm(_force(soft))
    assert f_rigid == pytest.approx(k * 0.2, rel=1e-3)
    # Statics: K phi = (p_s - c) x (reaction on the eye); the port gave way, so less force.
    load = soft.eye_load
    K = soft.cfg.sclera.eye_rot_stiffness_mN_mm_per_rad
    assert np.allclose(K * load.phi, np.cross(load.arm_port, -_force(soft)), rtol=1e-3,
                       atol=1e-6)
    # Springs in series: with the port's compliance c across the miss, F = k e0 / (1 + k c).
    u = miss / np.linalg.norm(miss)
    c = (np.linalg.norm(load.arm_port) ** 2 - (load.arm_port @ u) ** 2) / K
    assert f_soft == pytest.approx(k * 0.2 / (1.0 + k * c), rel=0.03)
    assert f_soft < f_rigid
    # ... and the retina under the view moved with the eye, by phi x (pole - c).
    moved = soft.offset - soft.stage.offset(soft.t)
    assert np.allclose(moved, np.cross(load.phi, load.arm_pole))
    assert 0.005 < np.linalg.norm(moved) < 0.1
    assert np.allclose(rigid.offset, rigid.stage.offset(rigid.t))


def test_friction_opposes_the_sliding_and_vanishes_at_rest() -> None:
    cfg = ScleraConfig(noise_mN=0.0)
    sclera = Sclera(cfg, np.random.default_rng(0))
    p_s = np.array([0.0, -9.0, 19.0])
    axis = np.array([0.0, 9.0, -18.0]) / np.linalg.norm([0.0, 9.0, -18.0])
    t = np.arange(1, 11) * 0.001
    lateral = np.zeros((10, 3))
    for speed, sign in ((1.0, 1.0), (-1.0, -1.0), (0.0, 0.0)):
        sclera.reset()
        p = p_s + (15.0 + speed * t)[:, None] * axis  # inserting, withdrawing, at rest
        f = sclera.axial_friction(t, p, np.tile(axis, (10, 1)), np.tile(p_s, (10, 1)), lateral)
        want = sign * cfg.trocar_friction_mN * np.tanh(abs(speed) / cfg.friction_velocity_mm_s)
        assert np.allclose(f[1:], want * axis, atol=1e-9), speed
    # the valve grips harder when the shaft presses on it
    sclera.reset()
    p = p_s + (15.0 + t)[:, None] * axis
    f = sclera.axial_friction(t, p, np.tile(axis, (10, 1)), np.tile(p_s, (10, 1)),
                              np.tile([50.0, 0.0, 0.0], (10, 1)))
    assert np.linalg.norm(f[-1]) == pytest.approx(
        (cfg.trocar_friction_mN + 50.0 * cfg.trocar_friction_coeff) * np.tanh(5.0))


def test_the_trocar_friction_turns_the_eye_while_inserting_and_lets_go_at_rest() -> None:
    w = _world()
    tip = w.default_tip(3.0, (0.3, -0.2))
    w.reset(w.rcm_state(tip))
    axis = w.state.axis
    for _ in range(15):  # 1 s inserting at 1 mm/s along the shaft, on the (moving) port
        tip = tip + axis / 15.0
        w.set_tip(tip)
    load = w.eye_load
    f = w.cfg.sclera.trocar_friction_mN * np.tanh(1.0 / w.cfg.sclera.friction_velocity_mm_s)
    want = np.linalg.norm(np.cross(load.arm_pole, np.cross(load.arm_port, f * axis))) / (
        w.cfg.sclera.eye_rot_stiffness_mN_mm_per_rad)
    got = np.linalg.norm(load.retina_shift)
    assert got == pytest.approx(want, rel=0.25)  # 10 time constants in: near equilibrium
    for _ in range(30):  # held still: no sliding, no friction, the eye returns
        w.set_tip(tip)
    assert np.linalg.norm(load.retina_shift) < 0.01 * got


def test_a_rigid_eye_is_the_old_world() -> None:
    cfg = dataclasses.replace(ScleraConfig(), eye_rot_stiffness_mN_mm_per_rad=0.0)
    w = World(WorldConfig(eye=EyeConfig(seed=2), sclera=cfg))
    tip = w.default_tip(2.0)
    w.reset(w.rcm_state(tip))
    for _ in range(10):
        w.step(np.array([0.0, 0.0, -3.0, 0.0, 0.0, 0.0]))
    assert np.allclose(w.eye_load.phi, 0.0) and np.allclose(w.offset, 0.0)


def _held_offset(sclera, mount, e0_mm, n=400):
    """The shaft held e0 off a fixed port for n ms; returns (forces, slips, axis, perp)."""
    p_s = np.array([0.0, -9.0, 19.0])
    tip = np.array([0.2, 0.1, 1.0])
    axis = (tip - p_s) / np.linalg.norm(tip - p_s)
    perp = np.cross(axis, [0, 0, 1.0])
    perp /= np.linalg.norm(perp)
    t = np.arange(1, n + 1) * 1e-3
    p = np.repeat((tip + e0_mm * perp)[None], n, 0)
    f, s = sclera.forces_mounted(t, p, np.repeat(axis[None], n, 0), np.repeat(p_s[None], n, 0),
                                 mount)
    return f, s, axis, perp


def test_the_mount_is_rigid_below_its_preload_and_a_series_spring_above():
    cfg = ScleraConfig(noise_mN=0.0)
    k, fb, km = cfg.stiffness_mN_per_mm, 90.0, 5.0
    # below the preload: the rigid law, to the last bit, and no slip
    rigid = Sclera(cfg, np.random.default_rng(0))
    f_r, _, _, _ = _held_offset(rigid, ToolMount(1e9, km, 3.0), 0.6)
    f_m, s_m, _, _ = _held_offset(Sclera(cfg, np.random.default_rng(0)), ToolMount(fb, km, 3.0),
                                  0.6)
    assert np.array_equal(f_m, f_r) and not s_m.any()
    # above it, once the damper has settled: springs in series past the preload, the tool
    # slipping toward the port, across the shaft
    for e0 in (1.2, 1.5, 2.0, 2.5):
        f, s, axis, perp = _held_offset(Sclera(cfg, np.random.default_rng(0)),
                                        ToolMount(fb, km, 3.0), e0)
        expect = fb + k * km / (k + km) * (e0 - fb / k)
        assert np.linalg.norm(f[-1]) == pytest.approx(expect, rel=1e-6)
        assert np.linalg.norm(f, axis=1).max() <= expect + 1e-9  # no overshoot at the onset
        sigma = (expect - fb) / km
        assert np.allclose(s[-1], -sigma * perp, atol=1e-9)  # toward the port (at -perp)
        assert abs(s[-1] @ axis) < 1e-12
    # past the travel, the hard stop: the rigid spring again, from the stop
    f, s, _, _ = _held_offset(Sclera(cfg, np.random.default_rng(0)), ToolMount(fb, km, 0.2), 2.5)
    assert np.linalg.norm(s[-1]) == pytest.approx(0.2)
    assert np.linalg.norm(f[-1]) == pytest.approx(k * (2.5 - 0.2), rel=1e-6)

