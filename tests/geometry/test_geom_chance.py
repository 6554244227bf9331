"""The linearised chance constraint: the paper's form, first-order accuracy, derivatives and
Monte Carlo coverage, for the paper's formula ("linear") and the default design-point form.

Sigma comes from the bootstrap on the paper's hard case, i.e. what the controller will see."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.special import erfinv

from retnav.bench.geometry import paper_case
from retnav.geometry import ChanceConstraint, Ellipsoid, estimate_geometry
from retnav.geometry.ellipsoid import TRIL_I, TRIL_J

ALPHA = 0.99


@pytest.fixture(scope="module")
def case_and_cc():
    case = paper_case(np.random.default_rng(7), sigma=0.03)
    est = estimate_geometry(
        case.points,
        case.weights,
        prior_center=case.prior_center,
        prior_radius=case.prior_radius,
        n_boot=40,
        rng=np.random.default_rng(8),
    )
    return case, ChanceConstraint.from_estimate(est, ALPHA)


def _trajectory(case, T: int = 50) -> np.ndarray:
    """A descent from 2 mm above the patch to 0.2 mm below the retina, with some lateral
    motion: knots inside, near and outside the ellipsoid."""
    s = np.linspace(0.0, 1.0, T)[:, None]
    xy = case.patch_center + (s - 0.5) * np.array([0.6, -0.4])
    z_ret = case.truth.surface_z(xy)
    z = z_ret + 2.0 - 2.2 * s[:, 0]
    return np.column_stack([xy, z])


def _exact_level(y: np.ndarray, p: np.ndarray) -> np.ndarray:
    """(K,) F(p; y) - 1 for parameter samples y (K, 9), independently of the library."""
    L = np.zeros((len(y), 3, 3))
    L[:, TRIL_I, TRIL_J] = y[:, 3:]
    e = p[None, :] - y[:, :3]
    w = np.einsum("kij,ki->kj", L, e)
    return np.sum(w * w, axis=1) - 1.0


def test_paper_form_and_sign(case_and_cc) -> None:
    case, cc_default = case_and_cc
    cc = ChanceConstraint(
        cc_default.center_hat, cc_default.L_hat, cc_default.Sigma, ALPHA, method="linear"
    )
    P = _trajectory(case)
    c, L, Sig = cc.center_hat, cc.L_hat, cc.Sigma
    Q = L @ L.T
    S_hat = L[TRIL_I, TRIL_J]
    y_hat = np.concatenate([c, S_hat])
    vals = cc.value(P)
    a_lib, b_lib = cc.coefficients(P)
    for t, p in enumerate(P):
        e = p - c
        M = -e @ Q  # the paper's M (1 x 3)
        K = (np.outer(e, e) @ L)[TRIL_I, TRIL_J]  # the paper's K (1 x 6)
        a = np.concatenate([2 * M, 2 * K])
        b = -2 * e @ Q @ c + 2 * K @ S_hat - e @ Q @ e
        paper = erfinv(2 * ALPHA - 1) * np.sqrt(2 * a @ Sig @ a) + a @ y_hat - (1 + b)
        assert vals[t] == pytest.approx(paper, rel=1e-10, abs=1e-12)
        np.testing.assert_allclose(a_lib[t], a, rtol=1e-12, atol=1e-15)
        assert b_lib[t] == pytest.approx(b, rel=1e-12, abs=1e-12)
        # The paper's sum of m_ij equals K (S - S_hat) for any lower-triangular L.
        L2 = L + np.tril(np.random.default_rng(t).standard_normal((3, 3))) * 1e-3
        m = (np.outer(e, e) @ L) * (L2 - L)
        assert m.sum() == pytest.approx(K @ (L2[TRIL_I, TRIL_J] - S_hat), rel=1e-12)
    assert erfinv(2 * 0.99 - 1) == pytest.approx(1.64497636, abs=1e-8)  # the paper's number
    assert cc.z == pytest.approx(2.3263479, abs=1e-6)
    # Sign: <= 0 is safe.  The margin is non-negative, so value >= nominal level - 1, and a
    # point well inside (5 mm above the retina) is safe, one below the retina is not.
    nominal = cc.exact_level(P)
    assert np.all(vals >= nominal - 1e-15)
    assert np.all(vals[:5] < 0) and np.all(vals[-3:] > 0)
    np.testing.assert_allclose(nominal, cc.ellipsoid.level(P) - 1.0, rtol=1e-13)
    # Stricter confidence, larger value; no uncertainty, the nominal constraint.
    for method in ("linear", "design_point"):
        hi = ChanceConstraint(c, L, Sig, ALPHA, method).value(P)
        cc_lo = ChanceConstraint(c, L, Sig, 0.9, method)
        assert np.all(cc_lo.value(P) < hi)
        assert np.all(hi[:5] < 0) and np.all(hi[-3:] > 0)
        cc0 = ChanceConstraint(c, L, np.zeros((9, 9)), ALPHA, method)
        np.testing.assert_allclose(cc0.value(P), nominal, rtol=1e-14, atol=1e-15)


def test_design_point_is_the_paper_form_to_first_order(case_and_cc) -> None:
    case, cc = case_and_cc
    P = _trajectory(case, 9)
    c, L, Sig = cc.center_hat, cc.L_hat, cc.Sigma
    lin = ChanceConstraint(c, L, Sig, ALPHA, "linear")
    # y* lies on the linearised alpha-quantile: the linear model there is the paper's g,
    # its Mahalanobis distance is z, and g* is the exact level of the ellipsoid y*.
    Y = cc.design_point(P)
    Sinv = np.linalg.inv(Sig)
    for t, p in enumerate(P):
        d = Y[t] - cc.y_hat
        assert d @ Sinv @ d == pytest.approx(cc.z**2, rel=1e-6)
        assert lin.linearized_level(p, Y[t]) == pytest.approx(lin.value(p), rel=1e-9, abs=1e-12)
        assert cc.value(p) == pytest.approx(
            Ellipsoid.from_theta(Y[t]).level(p) - 1.0, rel=1e-12, abs=1e-14
        )
    # The two forms differ by O(Sigma) while the margin is O(sqrt(Sigma)).
    diffs, margins = [], []
    for kappa in (1.0, 0.25, 0.0625):
        a = ChanceConstraint(c, L, kappa * Sig, ALPHA)
        b = ChanceConstraint(c, L, kappa * Sig, ALPHA, "linear")
        diffs.append(np.abs(a.value(P) - b.value(P)))
        margins.append(b.value(P) - b.exact_level(P))
    np.testing.assert_allclose(diffs[0] / diffs[1], 4.0, rtol=0.05)
    np.testing.assert_allclose(diffs[1] / diffs[2], 4.0, rtol=0.05)
    np.testing.assert_allclose(margins[0] / margins[1], 2.0, rtol=1e-9)
    assert np.all(diffs[0] < 0.3 * margins[0])


def test_linearisation_matches_exact_constraint_to_first_order(case_and_cc) -> None:
    case, cc = case_and_cc
    rng = np.random.default_rng(9)
    sd = np.sqrt(np.diag(cc.Sigma))  # steps of 0.25 to 2 standard deviations
    for p in _trajectory(case, 7):
        for _ in range(5):
            delta = rng.standard_normal(9) * sd * 50.0
            errs = []
            for eps in (0.04, 0.02, 0.01, 0.005):
                y = cc.y_hat + eps * delta
                exact = _exact_level(y[None], p)[0]
                lin = cc.linearized_level(p, y)
                errs.append(abs(exact - lin))
            errs = np.array(errs)
            # The remainder is o(eps): halving the step divides it by ~4 (quadratic), or by
            # ~8 where the quadratic term vanishes along delta; a wrong slope would give 2.
            assert np.all(errs[:-1] / errs[1:] > 3.5), errs
            # The slope itself: central differences of the exact level along delta.
            h = 1e-4
            slope = (
                _exact_level((cc.y_hat + h * delta)[None], p)[0]
                - _exact_level((cc.y_hat - h * delta)[None], p)[0]
            ) / (2 * h)
            lin_slope = cc.linearized_level(p, cc.y_hat + delta) - cc.exact_level(p)
            assert lin_slope == pytest.approx(slope, rel=1e-6, abs=1e-12)
        assert cc.linearized_level(p, cc.y_hat) == pytest.approx(cc.exact_level(p), abs=1e-14)


@pytest.mark.parametrize("method", ["design_point", "linear"])
def test_gradient_matches_finite_differences(case_and_cc, method: str) -> None:
    case, cc0 = case_and_cc
    cc = ChanceConstraint(cc0.center_hat, cc0.L_hat, cc0.Sigma, ALPHA, method)
    P = _trajectory(case)
    g, G = cc.value_and_gradient(P)
    np.testing.assert_array_equal(g, cc.value(P))
    np.testing.assert_array_equal(G, cc.gradient(P))
    h = 1e-5
    fd = np.empty_like(P)
    for k in range(3):
        d = np.zeros(3)
        d[k] = h
        fd[:, k] = (cc.value(P + d) - cc.value(P - d)) / (2 * h)
    scale = np.linalg.norm(G, axis=1, keepdims=True)
    np.testing.assert_allclose(G / scale, fd / scale, atol=1e-7)
    # Vectorised over knots equals knot by knot, and (3,) input gives (3,) output.
    for t in (0, 17, 49):
        gt, Gt = cc.value_and_gradient(P[t])
        assert np.shape(gt) == () and Gt.shape == (3,)
        assert gt == pytest.approx(g[t], rel=1e-13)
        np.testing.assert_allclose(Gt, G[t], rtol=1e-12)
    # At the centre the margin's gradient is a subgradient, never NaN.
    g0, G0 = cc.value_and_gradient(cc.center_hat)
    assert g0 == pytest.approx(-1.0) and np.all(np.isfinite(G0))


@pytest.mark.parametrize("method", ["design_point", "linear"])
def test_hessian_symmetric_psd_and_exact_without_uncertainty(case_and_cc, method: str) -> None:
    case, cc0 = case_and_cc
    cc = ChanceConstraint(cc0.center_hat, cc0.L_hat, cc0.Sigma, ALPHA, method)
    P = _trajectory(case)
    H = cc.hessian(P)
    assert H.shape == (50, 3, 3)
    np.testing.assert_allclose(H, np.swapaxes(H, 1, 2), rtol=1e-12, atol=1e-14)
    ev = np.linalg.eigvalsh(H)
    assert np.all(ev >= -1e-12 * np.abs(ev).max())
    np.testing.assert_allclose(cc.hessian(P[3]), H[3], rtol=1e-12)
    # Without uncertainty the constraint is the quadratic form: Hessian exactly 2 L L^T.
    Q2 = 2 * cc.L_hat @ cc.L_hat.T
    cc_0 = ChanceConstraint(cc.center_hat, cc.L_hat, np.zeros((9, 9)), ALPHA, method)
    np.testing.assert_allclose(cc_0.hessian(P), np.broadcast_to(Q2, (50, 3, 3)), rtol=1e-14)
    # Gauss-Newton is an approximation, but close to the Hessian of g (finite differences
    # of the analytic gradient) along the trajectory.
    h = 1e-5
    fdH = np.stack(
        [(cc.gradient(P + h * d) - cc.gradient(P - h * d)) / (2 * h) for d in np.eye(3)], axis=2
    )
    assert np.abs(H - fdH).max() <= 0.25 * np.abs(fdH).max()


def test_design_point_hessian_is_two_jt_j(case_and_cc) -> None:
    case, cc = case_and_cc
    P = _trajectory(case)
    H = cc.hessian(P)
    D = np.zeros((9, 9))
    D[:3, :3] = -2 * cc.L_hat @ cc.L_hat.T
    D[3:, 3:] = 2 * np.eye(6)

    def w_star(p: np.ndarray) -> np.ndarray:
        """w* = L*^T (p - c*) from the definitions: y* = y_hat + z Sigma a / sqrt(a Sigma a)."""
        e = p - cc.center_hat
        w = cc.L_hat.T @ e
        a = D @ np.concatenate([e, e[TRIL_I] * w[TRIL_J]])
        y = cc.y_hat + cc.z * cc.Sigma @ a / np.sqrt(a @ cc.Sigma @ a)
        Ls = np.zeros((3, 3))
        Ls[TRIL_I, TRIL_J] = y[3:]
        return Ls.T @ (p - y[:3])

    h = 1e-6
    for t in (0, 20, 45):
        J = np.column_stack(
            [(w_star(P[t] + h * d) - w_star(P[t] - h * d)) / (2 * h) for d in np.eye(3)]
        )
        np.testing.assert_allclose(H[t], 2 * J.T @ J, rtol=1e-6, atol=1e-8 * np.abs(H[t]).max())


def test_linear_hessian_is_gauss_newton_of_the_margin(case_and_cc) -> None:
    case, cc0 = case_and_cc
    cc = ChanceConstraint(cc0.center_hat, cc0.L_hat, cc0.Sigma, ALPHA, "linear")
    P = _trajectory(case)
    H = cc.hessian(P)
    Q2 = 2 * cc.L_hat @ cc.L_hat.T
    # With it, the margin's part is the Hessian of the norm sqrt(F~^T G F~) of the features
    # F = (e, e_i w_j) linearised at p0 (Gauss-Newton), built here from definitions.
    L = cc.L_hat
    D = np.zeros((9, 9))
    D[:3, :3] = -Q2
    D[3:, 3:] = 2 * np.eye(6)
    Gm = D @ cc.Sigma @ D.T

    def features(p: np.ndarray) -> np.ndarray:
        e = p - cc.center_hat
        w = L.T @ e
        return np.concatenate([e, e[TRIL_I] * w[TRIL_J]])

    h = 1e-4
    for t in (0, 20, 45):
        p0 = P[t]
        F0 = features(p0)
        JF = np.column_stack(
            [(features(p0 + h * d) - features(p0 - h * d)) / (2 * h) for d in np.eye(3)]
        )

        def surrogate(p: np.ndarray, F0=F0, JF=JF, p0=p0) -> float:
            Ft = F0 + JF @ (p - p0)
            e = p - cc.center_hat
            return cc.z * np.sqrt(Ft @ Gm @ Ft) + e @ (Q2 / 2) @ e - 1.0

        fdH = np.empty((3, 3))
        for i in range(3):
            for j in range(3):
                di, dj = h * np.eye(3)[i], h * np.eye(3)[j]
                fdH[i, j] = (
                    surrogate(p0 + di + dj)
                    - surrogate(p0 + di - dj)
                    - surrogate(p0 - di + dj)
                    + surrogate(p0 - di - dj)
                ) / (4 * h * h)
        np.testing.assert_allclose(H[t], fdH, rtol=2e-4, atol=2e-6 * np.abs(fdH).max())


def _boundary_points(
    cc: ChanceConstraint, xy: np.ndarray, z_in: np.ndarray, z_out: np.ndarray
) -> np.ndarray:
    """Points on the vertical through each xy where value = 0, by bisection."""
    lo, hi = z_out.copy(), z_in.copy()  # value(lo) > 0 >= value(hi)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        v = cc.value(np.column_stack([xy, mid]))
        lo = np.where(v > 0, mid, lo)
        hi = np.where(v > 0, hi, mid)
    return np.column_stack([xy, hi])


@pytest.mark.parametrize("alpha", [0.99, 0.9])
def test_monte_carlo_coverage(case_and_cc, alpha: float) -> None:
    case, cc99 = case_and_cc
    cc = ChanceConstraint(cc99.center_hat, cc99.L_hat, cc99.Sigma, alpha)
    lin = ChanceConstraint(cc99.center_hat, cc99.L_hat, cc99.Sigma, alpha, "linear")
    rng = np.random.default_rng(10)
    xy = case.patch_center + rng.uniform(-1.5, 1.5, (6, 2))  # patch and its neighbourhood
    z_ret = cc.ellipsoid.surface_z(xy)
    P = _boundary_points(cc, xy, z_ret + 1.0, z_ret - 0.5)
    P_lin = _boundary_points(lin, xy, z_ret + 1.0, z_ret - 0.5)
    np.testing.assert_allclose(cc.value(P), 0.0, atol=1e-9)
    np.testing.assert_allclose(lin.value(P_lin), 0.0, atol=1e-9)
    K = 200_000
    lam, V = np.linalg.eigh(cc.Sigma)
    Y = cc.y_hat + (rng.standard_normal((K, 9)) * np.sqrt(np.maximum(lam, 0))) @ V.T
    tol = 4.0 * np.sqrt(alpha * (1 - alpha) / K)
    for p, q in zip(P, P_lin, strict=True):
        # Default form, exact ellipsoids: a point that satisfies the deterministic constraint
        # lies outside the sampled ellipsoid at most 1 - alpha of the time.
        outside = np.mean(_exact_level(Y, p) > 0)
        assert outside <= (1 - alpha) + tol, (p, outside)
        assert outside >= 0.85 * (1 - alpha), (p, outside)  # and is not needlessly loose
        # The paper's form is exact for the linearised level: 1 - alpha on its boundary.
        outside_lin = np.mean(lin.linearized_level(q, Y) > 0)
        assert abs(outside_lin - (1 - alpha)) <= tol, (q, outside_lin)
        # For the exact level it is optimistic (the documented reason for the default).
        assert np.mean(_exact_level(Y, q) > 0) > outside


def test_vectorised_shapes(case_and_cc) -> None:
    case, cc = case_and_cc
    P = _trajectory(case, 5)
    assert cc.value(P).shape == (5,)
    assert cc.gradient(P).shape == (5, 3)
    assert cc.hessian(P).shape == (5, 3, 3)
    assert cc.exact_level(P).shape == (5,)
    assert np.shape(cc.value(P[0])) == () and cc.hessian(P[0]).shape == (3, 3)
    assert cc.linearized_level(P, np.stack([cc.y_hat] * 4)).shape == (4, 5)
    assert isinstance(cc.ellipsoid, Ellipsoid)


def test_a_shifted_constraint_is_the_same_constraint_moved_rigidly():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(9, 9)) * 1e-3
    cc = ChanceConstraint(np.array([0.3, -0.2, 12.0]),
                          np.diag([1 / 12.0, 1 / 12.5, 1 / 11.0]), A @ A.T, 0.99)
    off = np.array([0.8, -0.6, 0.1])
    moved = cc.shifted(off)
    P = rng.normal(size=(20, 3)) + np.array([0.0, 0.0, 0.5])
    np.testing.assert_allclose(moved.value(P + off), cc.value(P), atol=1e-12)
    g0 = cc.value_and_gradient(P)[1]
    np.testing.assert_allclose(moved.value_and_gradient(P + off)[1], g0, atol=1e-12)
