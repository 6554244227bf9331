"""The generic DDP solver against exact linear-quadratic solutions computed independently."""

from __future__ import annotations

import numpy as np
import pytest

from retnav.control.ddp import (
    DDPOptions,
    DDPSolver,
    LinearQuadraticProblem,
    shift_controls,
)
from retnav.errors import ConfigError


def _random_lq(seed: int, T: int = 12, n: int = 4, m: int = 3, p: int = 0):
    rng = np.random.default_rng(seed)
    A = np.eye(n) + 0.1 * rng.standard_normal((T, n, n))
    B = 0.3 * rng.standard_normal((T, n, m))
    c = 0.05 * rng.standard_normal((T, n))
    Mq = rng.standard_normal((T + 1, n, n))
    Q = Mq @ np.swapaxes(Mq, 1, 2) / n + 0.1 * np.eye(n)
    q = rng.standard_normal((T + 1, n))
    Mr = rng.standard_normal((T, m, m))
    R = Mr @ np.swapaxes(Mr, 1, 2) / m + 0.5 * np.eye(m)
    r = rng.standard_normal((T, m))
    S = 0.05 * rng.standard_normal((T, m, n))
    kw = {}
    if p:
        kw = dict(
            C=rng.standard_normal((T, p, n)),
            D=rng.standard_normal((T, p, m)),
            e=rng.standard_normal((T, p)),
        )
    x0 = rng.standard_normal(n)
    return LinearQuadraticProblem(x0, A, B, Q, R, c=c, q=q, r=r, S=S, **kw)


def _dense_kkt(prob: LinearQuadraticProblem) -> tuple[np.ndarray, np.ndarray]:
    """Independent solution: one dense KKT solve over all states and controls."""
    T, n, m = prob.n_knots, prob.ndx, prob.nu
    nz = (T + 1) * n + T * m

    def xi(k: int) -> slice:
        return slice(k * n, (k + 1) * n)

    def ui(k: int) -> slice:
        return slice((T + 1) * n + k * m, (T + 1) * n + (k + 1) * m)

    H = np.zeros((nz, nz))
    g = np.zeros(nz)
    for k in range(T + 1):
        H[xi(k), xi(k)] += prob.Q[k]
        g[xi(k)] += prob.q[k]
    for k in range(T):
        H[ui(k), ui(k)] += prob.R[k]
        g[ui(k)] += prob.r[k]
        H[ui(k), xi(k)] += prob.S[k]
        H[xi(k), ui(k)] += prob.S[k].T
    rows = []
    rhs = []
    E0 = np.zeros((n, nz))
    E0[:, xi(0)] = np.eye(n)
    rows.append(E0)
    rhs.append(prob.x0)
    for k in range(T):
        E = np.zeros((n, nz))
        E[:, xi(k + 1)] = np.eye(n)
        E[:, xi(k)] = -prob.A[k]
        E[:, ui(k)] = -prob.B[k]
        rows.append(E)
        rhs.append(prob.c[k])
        if prob.C is not None:
            p = prob.C.shape[1]
            F = np.zeros((p, nz))
            F[:, xi(k)] = prob.C[k]
            F[:, ui(k)] = prob.D[k]
            rows.append(F)
            rhs.append(-prob.e[k])
    Aeq = np.vstack(rows)
    beq = np.concatenate(rhs)
    K = np.block([[H, Aeq.T], [Aeq, np.zeros((Aeq.shape[0], Aeq.shape[0]))]])
    sol = np.linalg.solve(K, np.concatenate([-g, beq]))
    z = sol[:nz]
    xs = z[: (T + 1) * n].reshape(T + 1, n)
    us = z[(T + 1) * n :].reshape(T, m)
    return xs, us


def _riccati(prob: LinearQuadraticProblem) -> np.ndarray:
    """Independent textbook Riccati recursion (unconstrained case), affine terms included."""
    T = prob.n_knots
    P = prob.Q[T].copy()
    s = prob.q[T].copy()
    gains = []
    for k in range(T - 1, -1, -1):
        A, B, c = prob.A[k], prob.B[k], prob.c[k]
        Huu = prob.R[k] + B.T @ P @ B
        Hux = prob.S[k] + B.T @ P @ A
        hu = prob.r[k] + B.T @ (P @ c + s)
        K = -np.linalg.solve(Huu, Hux)
        kf = -np.linalg.solve(Huu, hu)
        s = prob.q[k] + A.T @ (P @ c + s) + Hux.T @ kf
        P = prob.Q[k] + A.T @ P @ A + Hux.T @ K
        gains.append((K, kf))
    gains.reverse()
    x = prob.x0.copy()
    us = []
    for k in range(T):
        K, kf = gains[k]
        u = kf + K @ x
        us.append(u)
        x = prob.A[k] @ x + prob.B[k] @ u + prob.c[k]
    return np.array(us)


@pytest.mark.parametrize(("seed", "block"), [(0, None), (1, 1), (2, 5)])
def test_lq_one_iteration_matches_riccati(seed: int, block: int | None) -> None:
    prob = _random_lq(seed)
    res = DDPSolver(DDPOptions(reg_init=0.0, reg_min=1e-12, block_knots=block)).solve(prob)
    us_ref = _riccati(prob)
    _, us_kkt = _dense_kkt(prob)
    np.testing.assert_allclose(us_ref, us_kkt, atol=1e-10)  # the two references agree
    assert res.converged
    assert res.iterations == 1
    np.testing.assert_allclose(res.us, us_ref, atol=1e-8)


@pytest.mark.parametrize("seed", [3, 4])
def test_lq_with_equality_constraints_one_iteration(seed: int) -> None:
    prob = _random_lq(seed, p=2)
    res = DDPSolver(DDPOptions(reg_init=0.0, reg_min=1e-12)).solve(prob)
    xs_ref, us_ref = _dense_kkt(prob)
    assert res.converged
    assert res.iterations == 1
    np.testing.assert_allclose(res.us, us_ref, atol=1e-8)
    np.testing.assert_allclose(res.xs, xs_ref, atol=1e-8)
    assert res.evaluation.eq_max < 1e-10


@pytest.mark.parametrize("p", [0, 2])
def test_block_sizes_give_the_same_step_and_gains(p: int) -> None:
    prob = _random_lq(6, T=13, p=p)  # 13 knots: blocks of 2, 4, 5 need padding
    us = np.random.default_rng(1).standard_normal((13, 3))
    lq = prob.lq_model(prob.rollout(us), us)
    ref = DDPSolver(DDPOptions(block_knots=1))._backward(lq, 0.0, True)
    for b in (2, 4, 5, 13, 20):
        solver = DDPSolver(DDPOptions(block_knots=b))
        out = solver._backward(lq, 0.0, True)
        np.testing.assert_allclose(out.dus, ref.dus, atol=1e-10)
        np.testing.assert_allclose(out.kff, ref.kff, atol=1e-10)
        np.testing.assert_allclose(out.Kfb, ref.Kfb, atol=1e-9)
        assert out.d1 == pytest.approx(ref.d1, rel=1e-10, abs=1e-12)
        step_only = solver._backward(lq, 0.0, False)  # the model step without the gains
        np.testing.assert_allclose(step_only.dus, ref.dus, atol=1e-10)
        assert not step_only.Kfb.any()


def test_feedback_gains_fill_in_the_policy() -> None:
    base = _random_lq(7)
    prob = LinearQuadraticProblem(
        base.x0,
        base.A,
        base.B,
        base.Q,
        base.R,
        c=base.c,
        q=base.q,
        r=base.r,
        S=base.S,
        uses_feedback=False,
    )
    solver = DDPSolver(DDPOptions(reg_init=0.0, reg_min=1e-12))
    res = solver.solve(prob)
    assert res.converged and not res.K.any()
    full = solver.feedback_gains(prob, res)
    ref = DDPSolver(DDPOptions(reg_init=0.0, reg_min=1e-12)).solve(base)
    np.testing.assert_allclose(full.K, ref.K, atol=1e-9)
    np.testing.assert_allclose(full.us, ref.us, atol=1e-8)


def test_optimal_cost_is_a_minimum() -> None:
    prob = _random_lq(5)
    res = DDPSolver().solve(prob)
    rng = np.random.default_rng(0)
    for _ in range(5):
        us = res.us + 1e-3 * rng.standard_normal(res.us.shape)
        assert prob.evaluate(prob.rollout(us), us).cost > res.evaluation.cost


def test_shift_controls() -> None:
    us = np.arange(10, dtype=float)[:, None] * np.ones((1, 2))
    np.testing.assert_array_equal(shift_controls(us, 1)[:9], us[1:])
    np.testing.assert_array_equal(shift_controls(us, 1)[9], us[9])
    np.testing.assert_allclose(shift_controls(us, 0.5)[:9, 0], np.arange(9) + 0.5)
    np.testing.assert_array_equal(shift_controls(us, 2, fill="zero")[8:], 0.0)
    with pytest.raises(ConfigError):
        shift_controls(us, -1)


def test_options_validation() -> None:
    with pytest.raises(ConfigError):
        DDPOptions(max_iter=0)
    with pytest.raises(ConfigError):
        DDPOptions(line_search=(1.5,))
    with pytest.raises(ConfigError):
        DDPOptions(tol_eq=float("nan"))
    with pytest.raises(ConfigError):
        DDPOptions(block_knots=0)
