"""Differential dynamic programming (iLQR / Gauss-Newton DDP) with stage equality constraints.

The solver is generic: it sees a problem only through the :class:`DDPProblem` protocol, which
hands it a batched linear-quadratic model of the problem around a trajectory (:class:`LQModel`)
and performs the closed-loop forward rollouts. Shapes: T knots of control, error-state
dimension n (the tangent space of the state manifold), control dimension m.

Constraints:
    * Equality constraints per stage, ``h_k(x_k, u_k) = 0`` (p_k <= m rows, linearised as
      ``C_k dx_k + D_k du_k + e_k = 0`` with D_k of full row rank), are eliminated exactly in
      the backward pass: ``du = u0 + G dx + N z`` with N a basis of null(D_k), so every step
      satisfies the linearised constraint for any state deviation and the residual decreases
      quadratically (a null-space projection, cf. Giftthaler & Buchli 2017).
    * Inequality constraints are the problem's business: the navigation problem folds them in
      as relaxed log barriers (interior-point DDP) and reports their violation through
      :class:`Evaluation`; the line search never accepts a step that makes a feasible
      trajectory infeasible.

Globalisation: Levenberg-Marquardt regularisation of the reduced control Hessian and a
backtracking Armijo line search on the l1 merit ``J + nu * sum_k |h_k|``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np
from scipy.linalg.lapack import dposv as _dposv

from retnav.errors import ConfigError, ControlError

__all__ = [
    "LQModel",
    "Evaluation",
    "DDPProblem",
    "DDPOptions",
    "DDPResult",
    "DDPSolver",
    "LinearQuadraticProblem",
    "shift_controls",
]


@dataclass
class LQModel:
    """Batched second-order model of a problem around a nominal trajectory.

    Attributes:
        A: (T, n, n) d dx_{k+1} / d dx_k.
        B: (T, n, m) d dx_{k+1} / d du_k.
        lx: (T+1, n) cost gradient w.r.t. the state (row T: terminal cost).
        lu: (T, m) cost gradient w.r.t. the control.
        lxx: (T+1, n, n) cost Hessian (PSD; Gauss-Newton is fine).
        lux: (T, m, n) mixed Hessian, or None when it is zero.
        luu: (T, m, m) control Hessian (PD).
        eq_e: (T, p) stage equality residuals, or None for no equality constraints.
        eq_C: (T, p, n) their state Jacobians.
        eq_D: (T, p, m) their control Jacobians (full row rank, p <= m).
    """

    A: np.ndarray
    B: np.ndarray
    lx: np.ndarray
    lu: np.ndarray
    lxx: np.ndarray
    lux: np.ndarray | None
    luu: np.ndarray
    eq_e: np.ndarray | None = None
    eq_C: np.ndarray | None = None
    eq_D: np.ndarray | None = None


@dataclass(frozen=True)
class Evaluation:
    """Cost and constraint status of one trajectory.

    Attributes:
        cost: total cost (including any barrier terms), finite or +inf.
        eq_l1: sum over stages of the l1 norm of the equality residuals (problem units).
        eq_max: largest absolute equality residual.
        ineq_max: largest inequality violation (0 when every inequality holds).
    """

    cost: float
    eq_l1: float = 0.0
    eq_max: float = 0.0
    ineq_max: float = 0.0

    @property
    def finite(self) -> bool:
        """True when every figure is finite."""
        return all(math.isfinite(v) for v in (self.cost, self.eq_l1, self.eq_max, self.ineq_max))


class DDPProblem(Protocol):
    """What :class:`DDPSolver` needs from a problem.

    ``xs`` is the problem's own trajectory object (opaque to the solver); ``us`` is always a
    (T, m) array of controls.
    """

    n_knots: int
    ndx: int
    nu: int
    # optional: ``uses_feedback`` (bool, default True) - False when forward() ignores k, K

    def rollout(self, us: np.ndarray) -> Any:
        """Open-loop trajectory from the problem's initial state under us (T, m)."""
        ...

    def evaluate(self, xs: Any, us: np.ndarray) -> Evaluation:
        """Cost and constraint status of (xs, us)."""
        ...

    def lq_model(self, xs: Any, us: np.ndarray) -> LQModel:
        """Batched derivatives at (xs, us)."""
        ...

    def forward(
        self,
        xs: Any,
        us: np.ndarray,
        k: np.ndarray,
        K: np.ndarray,
        alpha: float,
        du_model: np.ndarray | None = None,
    ) -> tuple[Any, np.ndarray]:
        """Closed-loop rollout: u_k = us_k + alpha k_k + K_k (x_k [-] xs_k).

        k: (T, m), K: (T, m, n); du_model: (T, m) the control change the LQ model predicts
        for alpha = 1 (a problem may apply ``us + alpha du_model`` open loop instead).
        Returns the new (xs, us).
        """
        ...


@dataclass
class DDPOptions:
    """Solver settings.

    Attributes:
        max_iter: iteration limit (accepted or rejected steps).
        tol_cost: converged when the predicted decrease < tol_cost * (1 + |J|) ...
        tol_eq: ... and the largest equality residual <= tol_eq (problem units, e.g. mm).
        reg_init, reg_min, reg_max, reg_factor: Levenberg-Marquardt schedule on the reduced
            control Hessian (cost units per control unit squared).
        line_search: backtracking step sizes tried in order.
        armijo: sufficient-decrease constant c1.
        merit_nu: initial l1 penalty on the equality residuals (cost per problem unit);
            raised automatically so the step is a descent direction of the merit.
        block_knots: knots per block of the backward recursion (1: the textbook per-knot
            recursion). Every value gives the same solution; blocks trade sequential steps
            for larger batched products, which pays only when the per-knot gains are not
            needed. None (default): 5 when the problem's forward pass ignores the gains
            (``uses_feedback`` False), else 1.
    """

    max_iter: int = 50
    tol_cost: float = 1e-9
    tol_eq: float = 1e-6
    reg_init: float = 1e-9
    reg_min: float = 1e-9
    reg_max: float = 1e6
    reg_factor: float = 10.0
    line_search: tuple[float, ...] = (1.0, 0.5, 0.25, 0.125, 0.0625, 0.03125, 0.01, 1e-3)
    armijo: float = 1e-4
    merit_nu: float = 10.0
    block_knots: int | None = None

    def __post_init__(self) -> None:
        if not (isinstance(self.max_iter, int) and self.max_iter >= 1):
            raise ConfigError("ddp.max_iter", self.max_iter, "an integer >= 1")
        for name in ("tol_cost", "tol_eq", "reg_min", "reg_max", "merit_nu"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"ddp.{name}", v, "a positive finite number")
        if not (0 <= self.reg_init <= self.reg_max):
            raise ConfigError("ddp.reg_init", self.reg_init, f"in [0, reg_max={self.reg_max}]")
        if not self.reg_factor > 1:
            raise ConfigError("ddp.reg_factor", self.reg_factor, "a number > 1")
        if not self.line_search or any(not (0 < a <= 1) for a in self.line_search):
            raise ConfigError("ddp.line_search", self.line_search, "step sizes in (0, 1]")
        if not (0 < self.armijo < 0.5):
            raise ConfigError("ddp.armijo", self.armijo, "a number in (0, 0.5)")
        if self.block_knots is not None and not (
            isinstance(self.block_knots, int)
            and not isinstance(self.block_knots, bool)
            and 1 <= self.block_knots <= 64
        ):
            raise ConfigError("ddp.block_knots", self.block_knots, "None or an integer in [1, 64]")


@dataclass
class DDPResult:
    """Outcome of :meth:`DDPSolver.solve`.

    Attributes:
        xs: the problem's trajectory object at the solution.
        us: (T, m) controls.
        k: (T, m) feed-forward of the last backward pass (zero when none ran).
        K: (T, m, n) feedback gains of the last backward pass, u = us + K (x [-] xs).
        evaluation: cost and constraint status of (xs, us).
        iterations: accepted steps.
        converged: convergence test passed.
        status: "converged", "max_iter", "line_search_failed", "nonfinite" or
            "regularisation_exhausted".
        solve_ms: wall time, ms.
        history: cost after each accepted step.
    """

    xs: Any
    us: np.ndarray
    k: np.ndarray
    K: np.ndarray
    evaluation: Evaluation
    iterations: int
    converged: bool
    status: str
    solve_ms: float
    history: list[float] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """True when the result is usable: finite and not a hard failure."""
        return self.evaluation.finite and self.status in ("converged", "max_iter")


@dataclass
class _Backward:
    kff: np.ndarray  # (T, m)
    Kfb: np.ndarray  # (T, m, n)
    d1: float  # predicted first-order change of the cost for a full step
    dus: np.ndarray  # (T, m) control change of the LQ model for a full step


class DDPSolver:
    """Gauss-Newton DDP (iLQR) with exact elimination of stage equality constraints.

    Args:
        options: solver settings (defaults: :class:`DDPOptions`).
    """

    def __init__(self, options: DDPOptions | None = None) -> None:
        self.options = options if options is not None else DDPOptions()

    # ------------------------------------------------------------------ public
    def solve(
        self,
        problem: DDPProblem,
        us_init: np.ndarray | None = None,
        max_iter: int | None = None,
        reg_init: float | None = None,
    ) -> DDPResult:
        """Minimise the problem's cost from the controls us_init.

        Args:
            problem: the problem (it holds its own initial state).
            us_init: (T, m) initial controls (e.g. the previous solution shifted by
                :func:`shift_controls`); zeros when None.
            max_iter: overrides ``options.max_iter`` (e.g. 1-3 for warm-started MPC).
            reg_init: overrides ``options.reg_init``.

        Returns:
            A :class:`DDPResult`. The solver never raises on a numerical failure; it reports
            it in ``status`` (callers decide whether to stop safely). When the problem's
            forward pass ignores feedback (``problem.uses_feedback`` False) the gains are
            not computed and ``k``, ``K`` are zeros; :meth:`feedback_gains` computes them.
        """
        t0 = time.perf_counter()
        opt = self.options
        T, n, m = problem.n_knots, problem.ndx, problem.nu
        us = np.zeros((T, m)) if us_init is None else np.array(us_init, dtype=float)
        if us.shape != (T, m):
            raise ControlError(f"us_init has shape {us.shape}; expected ({T}, {m})")
        iters_max = opt.max_iter if max_iter is None else int(max_iter)
        reg = opt.reg_init if reg_init is None else float(reg_init)
        nu_merit = opt.merit_nu
        gains = bool(getattr(problem, "uses_feedback", True))
        xs = problem.rollout(us)
        ev = problem.evaluate(xs, us)
        kff, Kfb = np.zeros((T, m)), np.zeros((T, m, n))
        history: list[float] = []
        status, converged, accepted = "max_iter", False, 0
        if not ev.finite:
            status = "nonfinite"
            iters_max = 0
        for _ in range(iters_max):
            bwd, reg = self._regularised_backward(problem.lq_model(xs, us), reg, gains)
            if bwd is None:
                status = "regularisation_exhausted"
                break
            kff, Kfb = bwd.kff, bwd.Kfb
            if self._stationary(bwd, ev, 1.0):
                converged, status = True, "converged"
                break
            nu_merit = merit_weight(nu_merit, bwd.d1, ev.eq_l1)
            step = line_search(problem, xs, us, ev, bwd, nu_merit, opt)
            if step is None:
                # a tiny predicted decrease that the line search cannot realise is
                # round-off: the trajectory is stationary
                if self._stationary(bwd, ev, 1e3):
                    converged, status = True, "converged"
                    break
                reg = max(reg * opt.reg_factor, opt.reg_min)
                if reg > opt.reg_max:
                    status = "line_search_failed"
                    break
                continue
            xs, us, ev, alpha = step
            accepted += 1
            history.append(ev.cost)
            reg = max(reg / opt.reg_factor, opt.reg_min) if alpha == 1.0 else reg
        return DDPResult(xs, us, kff, Kfb, ev, accepted, converged, status,
                         (time.perf_counter() - t0) * 1e3, history)

    def _regularised_backward(
        self, lq: LQModel, reg: float, gains: bool
    ) -> tuple[_Backward | None, float]:
        """The backward pass, raising the regularisation until it is PD (or past
        ``reg_max``: then None). Returns (the pass or None, the regularisation used)."""
        opt = self.options
        bwd = None
        while reg <= opt.reg_max:
            bwd = self._backward(lq, reg, gains)
            if bwd is not None:
                break
            reg = max(reg * opt.reg_factor, opt.reg_min)
        return bwd, reg

    def _stationary(self, bwd: _Backward, ev: Evaluation, factor: float) -> bool:
        """Converged: predicted decrease |d1| <= factor tol_cost (1 + |J|) and the largest
        equality residual <= tol_eq."""
        opt = self.options
        return abs(bwd.d1) <= factor * opt.tol_cost * (1.0 + abs(ev.cost)) and (
            ev.eq_max <= opt.tol_eq
        )

    def feedback_gains(
        self, problem: DDPProblem, result: DDPResult, reg: float | None = None
    ) -> DDPResult:
        """The result with the LQ feedback policy at its own trajectory (k, K filled in).

        Args:
            problem: the problem ``result`` solves.
            result: a solve's outcome.
            reg: regularisation of the backward pass (default ``options.reg_min``).

        Returns:
            A copy of ``result`` whose ``k`` (T, m) and ``K`` (T, m, n) are the gains of one
            backward pass at (result.xs, result.us), e.g. to track the plan with feedback.

        Raises:
            ControlError: the backward pass is not positive definite at that trajectory.
        """
        lq = problem.lq_model(result.xs, result.us)
        r = self.options.reg_min if reg is None else float(reg)
        bwd = None
        while bwd is None and r <= self.options.reg_max:
            bwd = self._backward(lq, r, True)
            r *= self.options.reg_factor
        if bwd is None:
            raise ControlError("feedback_gains: the backward pass is not positive definite")
        return replace(result, k=bwd.kff, K=bwd.Kfb)

    # --------------------------------------------------------------- internals
    @staticmethod
    def _eliminate(lq: LQModel) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Null-space elimination of the stage equality constraints, batched over knots.

        Returns (u0 (T, m), G (T, m, n), N (T, m, r) or None without constraints) with
        du = u0 + G dx + N z satisfying C dx + D du + e = 0 for every dx and z, r = m - p.
        (A per-knot KKT solve would avoid the basis but its multipliers scale like 1/dt^2 for
        state constraints of relative degree one, and the recursion loses accuracy.)
        """
        T, n, m = lq.B.shape
        if lq.eq_e is None:
            return np.zeros((T, m)), np.zeros((T, m, n)), None
        D, C, e = lq.eq_D, lq.eq_C, lq.eq_e
        p = D.shape[1]
        Q, Rr = np.linalg.qr(np.swapaxes(D, 1, 2), mode="complete")  # D^T = Q [R1; 0]
        R1 = Rr[:, :p, :]  # upper triangular
        diag = np.abs(R1[:, np.arange(p), np.arange(p)])
        scale = np.max(np.abs(D), axis=(1, 2)) + 1e-300
        bad = np.any(diag < 1e-10 * scale[:, None], axis=1)
        if np.any(bad):
            raise ControlError(
                f"equality constraints are rank deficient at knot(s) {np.flatnonzero(bad)}"
            )
        Q1, N = Q[:, :, :p], Q[:, :, p:]
        # D = R1^T Q1^T, so du_p = -P (e + C dx) with P = Q1 R1^-T solves
        # D du_p = -(e + C dx); P R1^T = Q1 is solved column by column from the last
        P = np.empty((T, m, p))
        for c in range(p - 1, -1, -1):
            acc = Q1[:, :, c].copy()
            for i in range(c + 1, p):
                acc -= P[:, :, i] * R1[:, c, i][:, None]
            P[:, :, c] = acc / R1[:, c, c][:, None]
        P = -P
        return (P @ e[:, :, None])[:, :, 0], P @ C, N

    def _backward(self, lq: LQModel, reg: float, gains: bool = True) -> _Backward | None:
        """Riccati recursion on the constraint-reduced LQ problem; None when not PD.

        After substituting du = u0 + G dx + N z the stage has dynamics
        dx' = (A + B G) dx + B N z + B u0 and an unconstrained quadratic cost in (dx, z)
        (:func:`reduced_stage_model`). The recursion runs over blocks of
        ``options.block_knots`` knots (:func:`condense_blocks`: each block one stage whose
        control stacks the block's z; :func:`riccati_sweep`), then recovers the per-knot
        gains by a batched recursion inside every block from the block-boundary values
        (:func:`knot_gains`): the same exact solution with a fifth of the sequential
        (call-overhead-bound) steps. :func:`lq_step_prediction` gives the model's step.
        """
        T, n, m = lq.B.shape
        u0, G, N = self._eliminate(lq)
        bk = self.options.block_knots
        b = max(1, min((1 if gains else 5) if bk is None else bk, T))
        Lt, Fh = reduced_stage_model(lq, u0, G, N, reg, b)
        S, C, Ss = condense_blocks(Lt, Fh, b, n + 1)
        sweep = riccati_sweep(S, C, lq.lxx[T], lq.lx[T])
        if sweep is None:
            return None
        solb, Vs = sweep
        # the per-knot gains are skipped when the caller only needs the model step (then k
        # and K are returned as zeros)
        solk = None
        if gains:
            solk = solb if b == 1 else knot_gains(Lt, Fh, Vs, b, T)
            if solk is None:
                return None
        if solk is None:
            kff, Kfb = np.zeros((T, m)), np.zeros((T, m, n))
        else:
            kff, Kfb = _control_gains(solk, u0, G, N)
        dxs, dus = lq_step_prediction(S, Ss, solb, u0, G, N, T)
        # the model change of a step alpha is alpha d1 + alpha^2/2 d2; the line search and
        # the convergence test only need the slope d1
        d1 = float(np.vdot(lq.lx, dxs) + np.vdot(lq.lu, dus))
        if not math.isfinite(d1):
            return None
        if N is None and d1 > 0.0:
            return None  # not a descent direction: regularise more
        return _Backward(kff, Kfb, d1, dus)


def merit_weight(nu: float, d1: float, eq_l1: float) -> float:
    """The l1 merit's penalty nu (cost per problem unit), raised so that the step is a
    descent direction of ``J + nu |h|_1``: its slope d1 - nu |h|_1 must be negative.

    Args:
        nu: the current penalty; d1: the step's predicted first-order cost change;
        eq_l1: the current sum of absolute equality residuals.
    """
    if eq_l1 > 0.0 and d1 > -0.5 * nu * eq_l1:
        return max(nu, 2.0 * (d1 + 1e-12) / eq_l1 + 1.0)
    return nu


def line_search(
    problem: DDPProblem,
    xs: Any,
    us: np.ndarray,
    ev: Evaluation,
    bwd: _Backward,
    nu: float,
    opt: DDPOptions,
) -> tuple[Any, np.ndarray, Evaluation, float] | None:
    """Backtracking Armijo line search on the l1 merit ``J + nu |h|_1``.

    Tries ``opt.line_search``'s step sizes in order on the closed-loop forward pass; never
    accepts a non-finite trajectory, nor one that leaves the feasible set once inside it.

    Args:
        problem: the problem; xs, us (T, m): the current trajectory; ev: its evaluation;
        bwd: the backward pass (gains, slope d1, model step); nu: the merit's penalty.

    Returns:
        (xs, us (T, m), evaluation, alpha) of the accepted step, or None.
    """
    merit0 = ev.cost + nu * ev.eq_l1
    slope = bwd.d1 - nu * ev.eq_l1
    for alpha in opt.line_search:
        xs_t, us_t = problem.forward(xs, us, bwd.kff, bwd.Kfb, alpha, du_model=bwd.dus)
        ev_t = problem.evaluate(xs_t, us_t)
        if not ev_t.finite:
            continue
        if ev.ineq_max == 0.0 and ev_t.ineq_max > 0.0:
            continue  # never leave the feasible set once inside it
        merit_t = ev_t.cost + nu * ev_t.eq_l1
        if merit_t <= merit0 + opt.armijo * alpha * min(slope, 0.0) or (
            slope >= 0.0 and merit_t < merit0
        ):
            return xs_t, us_t, ev_t, alpha
    return None


def reduced_stage_model(
    lq: LQModel,
    u0: np.ndarray,
    G: np.ndarray,
    N: np.ndarray | None,
    reg: float,
    b: int,
) -> tuple[np.ndarray, np.ndarray]:
    """The stage model in the reduced, homogeneous variables y = [dx; 1; z], padded.

    With du = u0 + G dx + N z (z free: the constraint-null-space control), the stage cost is
    1/2 y^T Lt y and the dynamics [dx'; 1] = Fh y.

    Args:
        lq: the LQ model (T knots, state dimension n, control m).
        u0: (T, m), G: (T, m, n), N: (T, m, r) or None (r = m): :meth:`DDPSolver._eliminate`.
        reg: Levenberg-Marquardt term added to the z block of the cost Hessian (>= 0).
        b: block length; the model is padded to a multiple Tp of b with stages that keep
            the state (x' = x) and cost 1/2 |z|^2 (so z = 0): the optimum is unchanged.

    Returns:
        (Lt (Tp, d, d), Fh (Tp, n + 1, d)) with d = n + 1 + r.
    """
    A, B = lq.A, lq.B
    T, n, m = B.shape
    r = m if N is None else N.shape[2]
    n1, nm = n + 1, n + m
    d = n1 + r
    # Homogeneous stage variables w = [dx; du; 1] = Th [dx; 1; z] with
    # Th = [[I, 0, 0], [G, u0, N], [0, 1, 0]]; the stage cost 1/2 w^T Lh w with
    # Lh = [[L, l], [l^T, 0]] becomes Th^T Lh Th in (dx, 1, z) and the dynamics
    # [A B 0] Th = [A + B G | B u0 | B N]: three batched products instead of a dozen.
    Th = np.zeros((T, nm + 1, d))
    Th[:, :n, :n] = np.eye(n)
    Th[:, nm, n] = 1.0
    if N is None:
        Th[:, n:nm, n1:] = np.eye(m)
    else:
        Th[:, n:nm, :n] = G
        Th[:, n:nm, n] = u0
        Th[:, n:nm, n1:] = N
    Lh = np.zeros((T, nm + 1, nm + 1))
    Lh[:, :n, :n] = lq.lxx[:T]
    if lq.lux is not None:
        Lh[:, n:nm, :n] = lq.lux
        Lh[:, :n, n:nm] = np.swapaxes(lq.lux, 1, 2)
    Lh[:, n:nm, n:nm] = lq.luu
    Lh[:, :n, nm] = lq.lx[:T]
    Lh[:, n:nm, nm] = lq.lu
    Tp = -(-T // b) * b
    Lt = np.zeros((Tp, d, d))
    np.matmul(np.swapaxes(Th, 1, 2), Lh @ Th, out=Lt[:T])  # order [x | 1 | z]
    zi = np.arange(n1, d)
    if reg > 0.0:
        Lt[:T, zi, zi] += reg
    Lt[T:, zi, zi] = 1.0
    # homogeneous dynamics [dx'; 1] = Fh [dx; 1; z], Fh = [[A + B G, B u0, B N], [0, 1, 0]]
    Fh = np.zeros((Tp, n1, d))
    Fh[:T, :n, :] = np.concatenate([A, B], axis=2) @ Th[:, :nm, :]
    Fh[:T, n, n] = 1.0
    Fh[T:, np.arange(n1), np.arange(n1)] = 1.0
    return Lt, Fh


def condense_blocks(
    Lt: np.ndarray, Fh: np.ndarray, b: int, n1: int
) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """Condensation: ``b`` consecutive stages into one block stage.

    A block's variables are Y = [dx_start; 1; z_0 .. z_{b-1}] (dy = n1 + b r).

    Args:
        Lt: (Tp, d, d) stage costs, Fh: (Tp, n1, d) stage dynamics
            (:func:`reduced_stage_model`), Tp a multiple of b, d = n1 + r.
        b: block length (1: no condensation, the textbook per-knot recursion).
        n1: n + 1 (the homogeneous state's dimension).

    Returns:
        (S (nb, n1, dy): block dynamics [dx_end; 1] = S Y, C (nb, dy, dy): block cost
        1/2 Y^T C Y, Ss: b arrays (nb, n1, dy), Ss[j] mapping Y to [dx_j; 1], empty for
        b = 1 where S, C are Fh, Lt themselves).
    """
    if b == 1:
        return Fh, Lt, []
    Tp, d = Lt.shape[0], Lt.shape[1]
    nb, r = Tp // b, d - n1
    Ltb = Lt.reshape(nb, b, d, d)
    Fhb = Fh.reshape(nb, b, n1, d)
    dy = n1 + b * r
    S = np.zeros((nb, n1, dy))
    S[:, np.arange(n1), np.arange(n1)] = 1.0
    C = np.zeros((nb, dy, dy))
    M = np.zeros((nb, d, dy))
    Ss = []
    ri = np.arange(r)
    for j in range(b):
        Ss.append(S)
        M[:, :n1, :] = S
        if j:
            M[:, n1 + ri, n1 + (j - 1) * r + ri] = 0.0
        M[:, n1 + ri, n1 + j * r + ri] = 1.0
        C += np.swapaxes(M, 1, 2) @ (Ltb[:, j] @ M)
        S = Fhb[:, j] @ M
    return S, C, Ss


def riccati_sweep(
    S: np.ndarray, C: np.ndarray, lxx_T: np.ndarray, lx_T: np.ndarray
) -> tuple[np.ndarray, list[np.ndarray]] | None:
    """The backward Riccati step over block stages; None when a Qzz is not PD.

    The value function is kept homogeneous, Vh = [[Vxx, Vx], [Vx^T, 2 v0]] (n1, n1): one
    matrix carries the Hessian, gradient and constant, so a block costs three products and
    one Cholesky solve.

    Args:
        S: (nb, n1, dy) block dynamics; C: (nb, dy, dy) block costs (:func:`condense_blocks`).
        lxx_T: (n, n) terminal cost Hessian; lx_T: (n,) terminal cost gradient.

    Returns:
        (solb (nb, dy - n1, n1): the block policy Z = -solb [dx; 1], Vs: nb + 1 value
        matrices (n1, n1), Vs[i] at the start of block i, Vs[nb] the terminal one).
    """
    nb, n1 = S.shape[0], S.shape[1]
    n = n1 - 1
    ST = np.ascontiguousarray(np.swapaxes(S, 1, 2))
    Vh = np.zeros((n1, n1))
    Vh[:n, :n] = lxx_T
    Vh[:n, n] = lx_T
    Vh[n, :n] = lx_T
    Vs: list[np.ndarray] = [Vh] * (nb + 1)
    sols: list[np.ndarray] = [Vh] * nb
    posv = _dposv
    # ndarray.dot and plain lists: this loop is pure call overhead
    for i in range(nb - 1, -1, -1):
        Qh = ST[i].dot(Vh.dot(S[i]))
        Qh += C[i]
        # LAPACK Cholesky solve: ~4x less call overhead than np.linalg.solve on these
        # small systems, and info > 0 flags an indefinite Qzz (no descent direction)
        _, sb, info = posv(Qh[n1:, n1:], Qh[n1:, :n1])  # Z = -sb [dx; 1]
        if info != 0:
            return None
        sols[i] = sb
        Vh = Qh[:n1, :n1] - Qh[:n1, n1:].dot(sb)
        Vs[i] = Vh
    solb = np.array(sols)  # (nb, b r, n1)
    if not np.isfinite(solb).all():
        return None
    return solb, Vs


def knot_gains(
    Lt: np.ndarray, Fh: np.ndarray, Vs: list[np.ndarray], b: int, T: int
) -> np.ndarray | None:
    """Per-knot policies z_k = -solk_k [dx_k; 1] from the block-boundary values.

    The same recursion inside all blocks at once, from the values at the block ends
    (Bellman: it reproduces the block policy knot by knot).

    Args:
        Lt: (Tp, d, d), Fh: (Tp, n1, d): :func:`reduced_stage_model`.
        Vs: the block-start values of :func:`riccati_sweep` (nb + 1 arrays (n1, n1)).
        b: block length (> 1; for b = 1 the block policy is the knot policy); T: knots
            (<= Tp).

    Returns:
        solk (T, r, n1), or None when it is not finite.
    """
    n1 = Fh.shape[1]
    Tp, d = Lt.shape[0], Lt.shape[1]
    nb, r = Tp // b, d - n1
    Ltb = Lt.reshape(nb, b, d, d)
    Fhb = Fh.reshape(nb, b, n1, d)
    V = np.array(Vs[1:])
    solk = np.empty((nb, b, r, n1))
    for j in range(b - 1, -1, -1):
        F = Fhb[:, j]
        Qh = np.swapaxes(F, 1, 2) @ (V @ F)
        Qh += Ltb[:, j]
        sk = np.linalg.solve(Qh[:, n1:, n1:], Qh[:, n1:, :n1])
        solk[:, j] = sk
        V = Qh[:, :n1, :n1] - Qh[:, :n1, n1:] @ sk
    solk = solk.reshape(Tp, r, n1)[:T]
    if not np.isfinite(solk).all():
        return None
    return solk


def _control_gains(
    solk: np.ndarray, u0: np.ndarray, G: np.ndarray, N: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray]:
    """The knot policies in the original controls: du = kff + Kfb dx.

    Args:
        solk: (T, r, n1) knot policies z = -solk [dx; 1] (:func:`knot_gains`).
        u0: (T, m), G: (T, m, n), N: (T, m, r) or None: the elimination's terms.

    Returns:
        (kff (T, m), Kfb (T, m, n)).
    """
    n = solk.shape[2] - 1
    Kz = -solk[:, :, :n]
    kz = -solk[:, :, n]
    if N is None:
        return kz, Kz
    return u0 + (N @ kz[:, :, None])[:, :, 0], G + N @ Kz


def lq_step_prediction(
    S: np.ndarray,
    Ss: list[np.ndarray],
    solb: np.ndarray,
    u0: np.ndarray,
    G: np.ndarray,
    N: np.ndarray | None,
    T: int,
) -> tuple[np.ndarray, np.ndarray]:
    """A linear rollout of the LQ model under the new policy from dx_0 = 0 (a full step).

    Block starts run sequentially ([dx'; 1] = (S_x - S_z solb) [dx; 1]), the knots inside
    the blocks in one batch.

    Args:
        S: (nb, n1, dy) block dynamics and Ss (b arrays (nb, n1, dy), empty for b = 1):
            :func:`condense_blocks`; solb: (nb, dy - n1, n1) block policies
            (:func:`riccati_sweep`); u0, G, N: the elimination's terms; T: knots.

    Returns:
        (dxs (T + 1, n) state changes, dus (T, m) control changes).
    """
    nb, n1, dy = S.shape
    n = n1 - 1
    b = max(1, len(Ss))
    r = (dy - n1) // b
    Tp = nb * b
    Mb = S[:, :, :n1] - S[:, :, n1:] @ solb
    dh = np.zeros(n1)
    dh[n] = 1.0
    starts = [dh]
    for i in range(nb):
        dh = Mb[i].dot(dh)
        starts.append(dh)
    Xs = np.array(starts)
    Yv = np.empty((nb, dy))
    Yv[:, :n1] = Xs[:nb]
    Yv[:, n1:] = -(solb @ Xs[:nb, :, None])[:, :, 0]
    if b == 1:
        Xk = Xs[:nb]
    else:
        Xk = (np.stack(Ss, axis=1) @ Yv[:, None, :, None]).reshape(Tp, n1)
    dxs = np.empty((T + 1, n))
    dxs[:T] = Xk[:T, :n]
    dxs[T] = Xk[T, :n] if T < Tp else Xs[nb, :n]
    zs = Yv[:, n1:].reshape(Tp, r)[:T]
    dus = zs if N is None else u0 + (G @ dxs[:T, :, None] + N @ zs[:, :, None])[:, :, 0]
    return dxs, dus


def shift_controls(us: np.ndarray, steps: float = 1.0, fill: str = "last") -> np.ndarray:
    """Warm start: the control sequence advanced by ``steps`` knots.

    A fractional shift (e.g. a control period of 1/15 s on 0.1 s knots: steps = 2/3)
    interpolates the piecewise-constant controls linearly between knot values.

    Args:
        us: (T, m) controls.
        steps: knots to advance, >= 0.
        fill: "last" repeats the final control, "zero" pads with zeros.

    Returns:
        (T, m) shifted controls.
    """
    us = np.asarray(us, dtype=float)
    if not (math.isfinite(steps) and steps >= 0):
        raise ConfigError("steps", steps, "a finite number of knots >= 0")
    if fill not in ("last", "zero"):
        raise ConfigError("fill", fill, "'last' or 'zero'")
    T = us.shape[0]
    pad = us[-1:] if fill == "last" else np.zeros((1, us.shape[1]))
    ext = np.concatenate([us, np.repeat(pad, int(math.ceil(steps)) + 2, axis=0)], axis=0)
    t = np.arange(T) + steps
    i0 = np.floor(t).astype(int)
    frac = (t - i0)[:, None]
    return (1.0 - frac) * ext[i0] + frac * ext[i0 + 1]


class LinearQuadraticProblem:
    """A time-varying linear-quadratic problem with optional stage equality constraints.

    Dynamics x_{k+1} = A_k x_k + B_k u_k + c_k; cost sum_k [1/2 x^T Q_k x + q_k^T x +
    1/2 u^T R_k u + r_k^T u + u^T S_k x] + 1/2 x_T^T Q_T x_T + q_T^T x_T; constraints
    C_k x_k + D_k u_k + e_k = 0. Used to test the solver against an exact solution and as a
    template for other Euclidean problems.

    Args:
        x0: (n,) initial state.
        A: (T, n, n); B: (T, n, m); c: (T, n) or None.
        Q: (T+1, n, n); q: (T+1, n) or None; R: (T, m, m); r: (T, m) or None;
        S: (T, m, n) or None.
        C, D, e: (T, p, n), (T, p, m), (T, p) or all None.
        uses_feedback: True: the forward pass is the DDP closed-loop rollout; False: it
            applies the LQ model's control step open loop (the solver then skips the gains).
    """

    def __init__(
        self,
        x0: np.ndarray,
        A: np.ndarray,
        B: np.ndarray,
        Q: np.ndarray,
        R: np.ndarray,
        c: np.ndarray | None = None,
        q: np.ndarray | None = None,
        r: np.ndarray | None = None,
        S: np.ndarray | None = None,
        C: np.ndarray | None = None,
        D: np.ndarray | None = None,
        e: np.ndarray | None = None,
        uses_feedback: bool = True,
    ) -> None:
        self.uses_feedback = bool(uses_feedback)
        self.A, self.B = np.asarray(A, float), np.asarray(B, float)
        T, n, m = self.B.shape
        self.n_knots, self.ndx, self.nu = T, n, m
        self.x0 = np.asarray(x0, float)
        self.c = np.zeros((T, n)) if c is None else np.asarray(c, float)
        self.Q, self.R = np.asarray(Q, float), np.asarray(R, float)
        self.q = np.zeros((T + 1, n)) if q is None else np.asarray(q, float)
        self.r = np.zeros((T, m)) if r is None else np.asarray(r, float)
        self.S = np.zeros((T, m, n)) if S is None else np.asarray(S, float)
        self.C = None if C is None else np.asarray(C, float)
        self.D = None if D is None else np.asarray(D, float)
        self.e = None if e is None else np.asarray(e, float)

    def rollout(self, us: np.ndarray) -> np.ndarray:
        """States (T+1, n) from x0 under us (T, m)."""
        xs = np.empty((self.n_knots + 1, self.ndx))
        xs[0] = self.x0
        for k in range(self.n_knots):
            xs[k + 1] = self.A[k] @ xs[k] + self.B[k] @ us[k] + self.c[k]
        return xs

    def _eq(self, xs: np.ndarray, us: np.ndarray) -> np.ndarray | None:
        if self.C is None:
            return None
        return (self.C @ xs[:-1, :, None])[:, :, 0] + (self.D @ us[:, :, None])[:, :, 0] + self.e

    def evaluate(self, xs: np.ndarray, us: np.ndarray) -> Evaluation:
        """Total cost and equality residuals of (xs (T+1, n), us (T, m))."""
        J = 0.5 * np.einsum("ti,tij,tj->", xs, self.Q, xs) + np.einsum("ti,ti->", self.q, xs)
        J += 0.5 * np.einsum("ti,tij,tj->", us, self.R, us) + np.einsum("ti,ti->", self.r, us)
        J += np.einsum("ti,tij,tj->", us, self.S, xs[:-1])
        h = self._eq(xs, us)
        if h is None:
            return Evaluation(float(J))
        return Evaluation(float(J), float(np.abs(h).sum()), float(np.abs(h).max()))

    def lq_model(self, xs: np.ndarray, us: np.ndarray) -> LQModel:
        """Exact derivatives (the model is its own quadratic expansion)."""
        lx = (self.Q @ xs[:, :, None])[:, :, 0] + self.q
        lx[:-1] += (np.swapaxes(self.S, 1, 2) @ us[:, :, None])[:, :, 0]
        lu = (self.R @ us[:, :, None])[:, :, 0] + self.r + (self.S @ xs[:-1, :, None])[:, :, 0]
        return LQModel(
            self.A, self.B, lx, lu, self.Q, self.S, self.R, self._eq(xs, us), self.C, self.D
        )

    def forward(
        self,
        xs: np.ndarray,
        us: np.ndarray,
        k: np.ndarray,
        K: np.ndarray,
        alpha: float,
        du_model: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Closed-loop rollout u_k = us_k + alpha k_k + K_k (x_k - xs_k), or with
        ``uses_feedback`` False the open-loop step us + alpha du_model."""
        if not self.uses_feedback and du_model is not None:
            un = us + alpha * du_model
            return self.rollout(un), un
        xn = np.empty_like(xs)
        un = np.empty_like(us)
        xn[0] = self.x0
        for i in range(self.n_knots):
            un[i] = us[i] + alpha * k[i] + K[i] @ (xn[i] - xs[i])
            xn[i + 1] = self.A[i] @ xn[i] + self.B[i] @ un[i] + self.c[i]
        return xn, un
