"""Tool-tip kinematics: SO(3) maps and Jacobians against finite differences."""

from __future__ import annotations

import numpy as np
import pytest

from retnav.dynamics import (
    TipDynamics,
    TipState,
    hat,
    left_jacobian,
    left_jacobian_inverse,
    so3_exp,
    so3_log,
    vee,
)
from retnav.errors import ConfigError, SimulationError

RNG = np.random.default_rng(7)


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def _random_state(rng: np.random.Generator) -> TipState:
    return TipState(
        p=rng.normal(size=3) * 5.0,
        R=_random_rotation(rng),
        v=rng.normal(size=3),
        w=rng.normal(size=3) * 0.5,
    )


def test_hat_is_cross_product() -> None:
    a, b = RNG.normal(size=3), RNG.normal(size=3)
    np.testing.assert_allclose(hat(a) @ b, np.cross(a, b), atol=1e-15)
    np.testing.assert_allclose(vee(hat(a)), a, atol=1e-15)


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-5, 1e-3, 0.3, 1.5, 3.0, np.pi - 1e-6])
def test_exp_log_round_trip(angle: float) -> None:
    axis = RNG.normal(size=3)
    axis /= np.linalg.norm(axis)
    phi = angle * axis
    R = so3_exp(phi)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-14)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-14)
    np.testing.assert_allclose(so3_log(R), phi, atol=1e-9 if angle > 3 else 1e-13)
    # the stacked path and the single-vector fast path agree
    np.testing.assert_allclose(so3_exp(phi[None])[0], R, atol=1e-15)


def test_exp_matches_matrix_exponential() -> None:
    from scipy.linalg import expm

    for _ in range(5):
        phi = RNG.normal(size=3)
        np.testing.assert_allclose(so3_exp(phi), expm(hat(phi)), atol=1e-13)


def test_log_of_exact_half_turn() -> None:
    R = np.diag([1.0, -1.0, -1.0])
    phi = so3_log(R)
    assert np.linalg.norm(phi) == pytest.approx(np.pi)
    np.testing.assert_allclose(so3_exp(phi), R, atol=1e-12)


def test_log_batched() -> None:
    phis = RNG.normal(size=(20, 3))
    phis *= (np.linspace(0.0, 3.1, 20) / np.linalg.norm(phis, axis=1))[:, None]
    np.testing.assert_allclose(so3_log(so3_exp(phis)), phis, atol=1e-10)


@pytest.mark.parametrize("scale", [1e-6, 0.05, 1.0, 2.5])
def test_left_jacobian_finite_difference(scale: float) -> None:
    phi = RNG.normal(size=3)
    phi *= scale / np.linalg.norm(phi)
    J = left_jacobian(phi)
    eps = 1e-6
    Jfd = np.zeros((3, 3))
    for i in range(3):
        d = np.zeros(3)
        d[i] = eps
        plus = so3_log(so3_exp(phi + d) @ so3_exp(phi).T)
        minus = so3_log(so3_exp(phi - d) @ so3_exp(phi).T)
        Jfd[:, i] = (plus - minus) / (2 * eps)
    np.testing.assert_allclose(J, Jfd, atol=1e-8)
    np.testing.assert_allclose(J @ left_jacobian_inverse(phi), np.eye(3), atol=1e-12)


def test_step_is_exact_double_integrator_in_translation() -> None:
    dyn = TipDynamics(0.1)
    x = _random_state(RNG)
    u = RNG.normal(size=6)
    # ten steps of 0.01 s with the same constant acceleration equal one step of 0.1 s
    fine = TipDynamics(0.01)
    y = x
    for _ in range(10):
        y = fine.step(y, u)
    z = dyn.step(x, u)
    np.testing.assert_allclose(y.p, z.p, atol=1e-12)
    np.testing.assert_allclose(y.v, z.v, atol=1e-12)
    np.testing.assert_allclose(y.w, z.w, atol=1e-12)


def test_rotation_exact_for_parallel_w_and_aw() -> None:
    # w || a_w: the rotation is about a fixed axis and the angle integrates exactly
    axis = np.array([0.0, 0.6, 0.8])
    x = TipState(p=np.zeros(3), R=np.eye(3), v=np.zeros(3), w=0.2 * axis)
    u = np.concatenate([np.zeros(3), 0.5 * axis])
    z = TipDynamics(0.4).step(x, u)
    angle = 0.2 * 0.4 + 0.5 * 0.5 * 0.4**2
    np.testing.assert_allclose(z.R, so3_exp(angle * axis), atol=1e-14)


def _boxplus(x: TipState, dx: np.ndarray) -> TipState:
    return TipState(p=x.p + dx[0:3], R=so3_exp(dx[3:6]) @ x.R, v=x.v + dx[6:9], w=x.w + dx[9:12])


def _boxminus(y: TipState, x: TipState) -> np.ndarray:
    return np.concatenate([y.p - x.p, so3_log(y.R @ x.R.T), y.v - x.v, y.w - x.w])


@pytest.mark.parametrize("dt", [0.1, 1.0 / 15.0, 0.5])
def test_jacobians_match_finite_differences(dt: float) -> None:
    dyn = TipDynamics(dt)
    for _ in range(3):
        x = _random_state(RNG)
        u = RNG.normal(size=6) * np.array([5, 5, 5, 0.8, 0.8, 0.8])
        A, B = dyn.jacobians(x, u)
        y0 = dyn.step(x, u)
        eps = 1e-6
        Afd = np.zeros((12, 12))
        for i in range(12):
            d = np.zeros(12)
            d[i] = eps
            Afd[:, i] = (
                _boxminus(dyn.step(_boxplus(x, d), u), y0)
                - _boxminus(dyn.step(_boxplus(x, -d), u), y0)
            ) / (2 * eps)
        Bfd = np.zeros((12, 6))
        for i in range(6):
            d = np.zeros(6)
            d[i] = eps
            Bfd[:, i] = (_boxminus(dyn.step(x, u + d), y0) - _boxminus(dyn.step(x, u - d), y0)) / (
                2 * eps
            )
        np.testing.assert_allclose(A, Afd, atol=1e-7)
        np.testing.assert_allclose(B, Bfd, atol=1e-7)


def test_batched_jacobians_equal_single() -> None:
    dyn = TipDynamics(0.1)
    ws = RNG.normal(size=(4, 3))
    us = RNG.normal(size=(4, 6))
    A, B = dyn.jacobians_batch(ws, us)
    for k in range(4):
        x = TipState(p=np.zeros(3), R=np.eye(3), v=np.zeros(3), w=ws[k])
        Ak, Bk = dyn.jacobians(x, us[k])
        np.testing.assert_array_equal(A[k], Ak)
        np.testing.assert_array_equal(B[k], Bk)


def test_vector_round_trip_and_axis() -> None:
    x = _random_state(RNG)
    y = TipState.from_vector(x.as_vector())
    np.testing.assert_array_equal(y.R, x.R)
    np.testing.assert_array_equal(x.axis, x.R[:, 2])
    assert x.as_vector().shape == (18,)


def test_validation_errors() -> None:
    with pytest.raises(ConfigError):
        TipDynamics(0.0)
    with pytest.raises(ConfigError):
        TipDynamics(float("nan"))
    with pytest.raises(SimulationError):
        TipState(p=np.zeros(2), R=np.eye(3), v=np.zeros(3), w=np.zeros(3))
    with pytest.raises(SimulationError):
        TipDynamics(0.1).step(_random_state(RNG), np.zeros(5))


def test_exp_and_left_jacobian_match_separate() -> None:
    from retnav.dynamics import exp_and_left_jacobian

    phis = RNG.normal(size=(6, 3))
    phis[0] = 0.0
    phis[1] *= 1e-6
    R, J = exp_and_left_jacobian(phis)
    np.testing.assert_allclose(R, so3_exp(phis), atol=1e-15)
    np.testing.assert_allclose(J, left_jacobian(phis), atol=1e-15)
    R2, J2 = exp_and_left_jacobian(phis[2:])  # the no-small-angle branch
    np.testing.assert_allclose(R2, so3_exp(phis[2:]), atol=1e-15)
    np.testing.assert_allclose(J2, left_jacobian(phis[2:]), atol=1e-15)


@pytest.mark.parametrize("scale", [0.0, 1e-9, 1e-5, 1e-3, 0.1, 2.0])
def test_exp_and_left_jacobian_match_their_series(scale: float) -> None:
    """Branch-free coefficients: accurate at every angle, including near zero."""
    from retnav.dynamics import exp_and_left_jacobian

    phis = RNG.normal(size=(4, 3)) * scale
    R, J = exp_and_left_jacobian(phis)
    for phi, Rk, Jk in zip(phis, R, J, strict=True):
        K = hat(phi).astype(np.longdouble)
        term = np.eye(3, dtype=np.longdouble)
        R_ref, J_ref = term.copy(), term.copy()
        fact_r = fact_j = np.longdouble(1.0)
        for n in range(1, 30):
            term = term @ K
            fact_r *= n
            fact_j *= n + 1
            R_ref += term / fact_r
            J_ref += term / fact_j
        np.testing.assert_allclose(Rk, R_ref.astype(float), atol=2e-15)
        np.testing.assert_allclose(Jk, J_ref.astype(float), atol=2e-15)
