"""The navigation problem: tip trajectory to the goal hover point under RCM and retina constraints.

State x_k = (p, R, v, w) (``retnav.dynamics.TipState``) at knots k = 0..T, dt apart, with
:class:`retnav.dynamics.TipDynamics`; controls u_k = (a_v, a_w). The problem (paper eqs.
"problem cost" to "collision chance constraint"):

    min  sum_k l(x_k, u_k) dt + l_T(x_T)            (see ``retnav.control.costs``)
    s.t. x_{k+1} = f(x_k, u_k)
         (I - a_k a_k^T)(p_s - p_k) = r_k,  a_k = R_k[:, 2]       (RCM, k = 1..T)
         g(p_k) <= 0                                          (chance constraint, k = 1..T)
         |v_k| <= v_max, |w_k| <= w_max                       (k = 1..T)
         |a_v,k| <= a_max, |a_w,k| <= alpha_max               (k = 0..T-1)

All limits are on Euclidean norms, as ``retnav.sim.robot.Robot`` enforces them, so the robot
never has to clip a planned command.

r_k ramps the RCM residual of the current state linearly to zero over ``rcm_ramp_knots``
knots (r_k = 0 from then on, and always when the current state satisfies the RCM): when the
incision-point estimate jumps (head drift), the shaft is brought back through it smoothly
instead of with one violent correction, which is how the paper's scleral constraint "closes
the gap between the current and desired orientation".

The RCM is eliminated exactly inside the DDP backward pass; the inequalities are relaxed log
barriers scaled to comparable units (chance slack in mm, limits as fractions of the limit).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from retnav.control.constraints import (
    ChanceConstraintLike,
    rcm_error_mm,
    rcm_jacobian,
    rcm_residual,
)
from retnav.control.costs import CostWeights, relaxed_log_barrier, relaxed_log_barrier_value
from retnav.control.ddp import Evaluation, LQModel
from retnav.dynamics import (
    TipDynamics,
    TipState,
    _so3_exp_single,
    _so3_log_single,
    exp_and_left_jacobian,
    so3_log,
)
from retnav.errors import ConfigError, ControlError
from retnav.validate import integer, number, positive

__all__ = [
    "NavigationConfig",
    "NavTrajectory",
    "NavigationProblem",
    "SLACK_COLUMNS",
    "project_control",
]

_ROLLOUTS = ("closed_loop", "model")

#: Columns of the (T, 5) slack matrix of :meth:`NavigationProblem.slacks`.
SLACK_COLUMNS = ("retina_mm", "speed", "rate", "linear_accel", "angular_accel")


@dataclass
class NavigationConfig:
    """Settings of the navigation problem (units in the names).

    Attributes:
        horizon_s: planning horizon, s (paper: 5 s).
        n_knots: number of control knots T; knot length dt = horizon_s / n_knots.
        v_max_mm_s: tip speed limit |v|, mm/s.
        w_max_rad_s: rotation-rate limit |w|, rad/s.
        a_max_mm_s2: linear acceleration limit |a_v|, mm/s^2.
        alpha_max_rad_s2: angular acceleration limit |a_w|, rad/s^2.
        weights: cost weights.
        barrier_mu_chance: weight of the retina barrier (cost per s).
        barrier_delta_chance_mm: relaxation threshold of the retina slack, mm.
        barrier_mu_limits: weight of the velocity/acceleration barriers (cost per s).
        barrier_delta_limits: relaxation threshold of the limit slacks 1 - |z|^2 / z_max^2.
        barrier_range_chance_mm: the retina barrier acts only within this slack, mm; it is
            lowered to half the goal's own slack (not below 2 barrier_delta_chance_mm) so the
            barrier never acts at the goal.
        barrier_range_limits: the limit barriers act only within this slack, i.e. for
            |z| > sqrt(1 - range) z_max (0.5: above 71 % of the limit).
        rcm_ramp_knots: knots over which an initial RCM residual is ramped to zero (>= 1).
        rollout: "closed_loop" (DDP: feedback on the actual nonlinear state) or "model"
            (apply the LQ model's control update open loop: Gauss-Newton single shooting).
    """

    horizon_s: float = 5.0
    n_knots: int = 50
    v_max_mm_s: float = 3.0
    w_max_rad_s: float = 0.3
    a_max_mm_s2: float = 10.0
    alpha_max_rad_s2: float = 1.0
    weights: CostWeights = field(default_factory=CostWeights)
    barrier_mu_chance: float = 1.0
    barrier_delta_chance_mm: float = 0.01
    barrier_mu_limits: float = 0.01
    barrier_delta_limits: float = 0.02
    barrier_range_chance_mm: float = 0.5
    barrier_range_limits: float = 0.5
    rcm_ramp_knots: int = 5
    rollout: str = "closed_loop"

    def __post_init__(self) -> None:
        for name in (
            "horizon_s",
            "v_max_mm_s",
            "w_max_rad_s",
            "a_max_mm_s2",
            "alpha_max_rad_s2",
            "barrier_mu_chance",
            "barrier_delta_chance_mm",
            "barrier_mu_limits",
        ):
            positive(name, getattr(self, name))
        integer("n_knots", self.n_knots, 2, 10000)
        number("barrier_delta_limits", self.barrier_delta_limits, 0.0, 1.0, lo_open=True,
               hi_open=True, unit=" (a fraction)")
        number("barrier_range_chance_mm", self.barrier_range_chance_mm,
               self.barrier_delta_chance_mm, lo_open=True,
               unit=f" mm (> barrier_delta_chance_mm = {self.barrier_delta_chance_mm})")
        number("barrier_range_limits", self.barrier_range_limits, self.barrier_delta_limits, 1.0,
               lo_open=True, unit=f" (> barrier_delta_limits = {self.barrier_delta_limits})")
        integer("rcm_ramp_knots", self.rcm_ramp_knots, lo=1)
        if self.rollout not in _ROLLOUTS:
            raise ConfigError("rollout", self.rollout, f"one of {_ROLLOUTS}")
        if isinstance(self.weights, dict):
            self.weights = CostWeights(**self.weights)
        if not isinstance(self.weights, CostWeights):
            raise ConfigError("weights", self.weights, "a CostWeights")

    @property
    def dt(self) -> float:
        """Knot length, s."""
        return self.horizon_s / self.n_knots


def project_control(u: np.ndarray, a_max_mm_s2: float, alpha_max_rad_s2: float) -> np.ndarray:
    """Radial projection of a control onto the acceleration limits (the robot's own rule).

    Args:
        u: (6,) [a_v mm/s^2, a_w rad/s^2], robot frame.
        a_max_mm_s2: limit on |a_v|; alpha_max_rad_s2: limit on |a_w|.

    Returns:
        (6,) u with a_v and a_w each scaled down to their limit when above it.
    """
    out = np.array(u, dtype=float).reshape(6)
    for sl, lim in ((slice(0, 3), a_max_mm_s2), (slice(3, 6), alpha_max_rad_s2)):
        n = float(np.linalg.norm(out[sl]))
        if n > lim:
            out[sl] *= lim / n
    return out


@dataclass
class NavTrajectory:
    """Tip trajectory at knots 0..T (robot frame).

    Attributes:
        P: (T+1, 3) mm. R: (T+1, 3, 3). V: (T+1, 3) mm/s. W: (T+1, 3) rad/s.
        step_terms: optional (exp(phi_k), J_l(phi_k)), each (T, 3, 3), of the knot rotations
            phi_k = dt w_k + dt^2/2 a_w,k, kept by the rollout so the Jacobians reuse them.
    """

    P: np.ndarray
    R: np.ndarray
    V: np.ndarray
    W: np.ndarray
    step_terms: tuple[np.ndarray, np.ndarray] | None = field(
        default=None, repr=False, compare=False
    )

    def state(self, k: int) -> TipState:
        """The TipState at knot k."""
        return TipState(
            p=self.P[k].copy(), R=self.R[k].copy(), v=self.V[k].copy(), w=self.W[k].copy()
        )


def _compose_left(E: np.ndarray, R0: np.ndarray) -> np.ndarray:
    """R_0 = R0, R_{k+1} = E_k R_k for E (T, 3, 3): (T+1, 3, 3).

    A Hillis-Steele prefix product (ceil(log2 T) batched products instead of T small ones).
    """
    T = E.shape[0]
    C = E.copy()
    d = 1
    while d < T:
        C[d:] = C[d:] @ C[:-d]
        d *= 2
    R = np.empty((T + 1, 3, 3))
    R[0] = R0
    np.matmul(C, R0, out=R[1:])
    return R


class NavigationProblem:
    """Batched model of the navigation problem for :class:`retnav.control.ddp.DDPSolver`.

    Args:
        config: problem settings.
        x0: current tip state.
        goal_p: (3,) goal hover point, mm, robot frame.
        p_s: (3,) incision-point estimate, mm, robot frame, or None for no RCM (open sky).
        chance: retina constraint (value <= 0 safe, e.g.
            ``retnav.geometry.ChanceConstraint``) or None for none.
    """

    ndx = 12
    nu = 6

    def __init__(
        self,
        config: NavigationConfig,
        x0: TipState,
        goal_p: np.ndarray,
        p_s: np.ndarray | None = None,
        chance: ChanceConstraintLike | None = None,
    ) -> None:
        self.config = config
        self.n_knots = T = config.n_knots
        self.dt = dt = config.dt
        self.dynamics = TipDynamics(dt)
        self.accel_limits = (float(config.a_max_mm_s2), float(config.alpha_max_rad_s2))
        j = np.arange(T + 1, dtype=float)
        self._ramp = np.maximum(0.0, 1.0 - j / config.rcm_ramp_knots)
        h = 0.5 * dt * dt
        # ZU rows are [p, 0, v, w, u]: the Euclidean part of the next state is PG @ row
        PG = np.zeros((15, 18))
        PG[0:3, 0:3] = np.eye(3)
        PG[0:3, 6:9] = dt * np.eye(3)
        PG[0:3, 12:15] = h * np.eye(3)
        PG[6:9, 6:9] = np.eye(3)
        PG[6:9, 12:15] = dt * np.eye(3)
        PG[9:12, 9:12] = np.eye(3)
        PG[9:12, 15:18] = dt * np.eye(3)
        PG[12:15, 9:12] = dt * np.eye(3)
        PG[12:15, 15:18] = h * np.eye(3)
        self._PG = PG
        # constant parts of the cost model (all costs are quadratic; barriers come on top)
        w = config.weights
        self._w_run = dt * np.array([w.w_track, w.w_velocity, w.w_angular_velocity])
        self._w_u = dt * np.repeat([w.w_accel, w.w_angular_accel], 3)
        self._w_u6 = np.broadcast_to(self._w_u, (T, 6)).copy()
        lxx0 = np.zeros((T + 1, 12, 12))
        for blk, (wr, wt) in enumerate(
            (
                (self._w_run[0], w.w_goal),
                (0.0, 0.0),
                (self._w_run[1], w.w_terminal_velocity),
                (self._w_run[2], w.w_terminal_angular_velocity),
            )
        ):
            i = np.arange(3 * blk, 3 * blk + 3)
            lxx0[:T, i, i] = wr
            lxx0[T, i, i] = wt
        self._lxx0 = lxx0
        luu0 = np.zeros((T, 6, 6))
        luu0[:, np.arange(6), np.arange(6)] = self._w_u
        self._luu0 = luu0
        lim = np.array(
            [config.v_max_mm_s, config.w_max_rad_s, config.a_max_mm_s2, config.alpha_max_rad_s2]
        )
        self._inv_lim2 = 1.0 / (lim * lim)
        self._cache: tuple[Any, ...] | None = None
        self._bar: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._chance: ChanceConstraintLike | None = None
        self._chance_scale = 1.0
        self._chance_range = config.barrier_range_chance_mm
        self.p_s: np.ndarray | None = None
        self.set_initial_state(x0)
        self.set_goal(goal_p)
        self.set_rcm_point(p_s)
        self.set_chance(chance)

    @property
    def uses_feedback(self) -> bool:
        """Whether :meth:`forward` uses the DDP gains (False for ``rollout="model"``)."""
        return self.config.rollout == "closed_loop"

    # ---------------------------------------------------------------- setters
    def set_initial_state(self, x0: TipState) -> None:
        """Replace the current (initial) state; raises ControlError when not finite."""
        if not x0.is_finite():
            raise ControlError(f"initial state is not finite: p={x0.p}, v={x0.v}, w={x0.w}")
        self.x0 = x0
        self._cache = None
        self._update_rcm_target()

    def set_goal(self, goal_p: np.ndarray) -> None:
        """Replace the goal hover point (3,) mm, robot frame; ControlError when not finite."""
        g = np.asarray(goal_p, dtype=float).reshape(3)
        if not np.isfinite(g).all():
            raise ControlError(f"goal is not finite: {g.tolist()}")
        self.goal = g
        self._cache = None
        self._update_chance_scale()

    def set_rcm_point(self, p_s: np.ndarray | None) -> None:
        """Replace the incision-point estimate (3,) mm, robot frame, or None to drop the RCM."""
        if p_s is None:
            self.p_s = None
        else:
            ps = np.asarray(p_s, dtype=float).reshape(3)
            if not np.isfinite(ps).all():
                raise ControlError(f"incision point is not finite: {ps.tolist()}")
            self.p_s = ps
        self._cache = None
        self._update_rcm_target()

    def set_chance(self, chance: ChanceConstraintLike | None) -> None:
        """Replace the retina constraint (or None)."""
        self._chance = chance
        self._cache = None
        self._update_chance_scale()

    @property
    def chance(self) -> ChanceConstraintLike | None:
        """The retina constraint in use, or None."""
        return self._chance

    def _update_rcm_target(self) -> None:
        if getattr(self, "p_s", None) is None or not hasattr(self, "x0"):
            self._rcm_target = None
            return
        h0 = rcm_residual(self.x0.p[None], self.x0.R[None], self.p_s)[0]
        self._rcm_target = self._ramp[:, None] * h0[None, :]

    def _update_chance_scale(self) -> None:
        # slack in ~mm: divide the constraint by its gradient norm at the goal, so that the
        # barrier threshold and weight mean the same for any constraint parametrisation
        cfg = self.config
        self._bar = None
        self._chance_range = cfg.barrier_range_chance_mm
        if self._chance is None or not hasattr(self, "goal"):
            self._chance_scale = 1.0
            return
        g, dg = self._chance.value_and_gradient(self.goal[None])
        gnorm = float(np.linalg.norm(dg[0]))
        self._chance_scale = 1.0 / gnorm if math.isfinite(gnorm) and gnorm > 1e-12 else 1.0
        # the barrier must not act at the goal itself: a barrier cost accumulating over the
        # knots spent hovering makes the receding-horizon plan put off its arrival forever
        s_goal = -self._chance_scale * float(g[0])
        if math.isfinite(s_goal) and s_goal > 0.0:
            lo = 2.0 * cfg.barrier_delta_chance_mm
            self._chance_range = float(np.clip(0.5 * s_goal, lo, cfg.barrier_range_chance_mm))

    # --------------------------------------------------------------- rollouts
    def rollout(self, us: np.ndarray) -> NavTrajectory:
        """Open-loop trajectory from x0 under us (T, 6), vectorised over knots."""
        T, dt = self.n_knots, self.dt
        h = 0.5 * dt * dt
        x0 = self.x0
        VW = np.empty((T + 1, 6))
        VW[0, :3], VW[0, 3:] = x0.v, x0.w
        np.cumsum(us, axis=0, out=VW[1:])
        VW[1:] *= dt
        VW[1:] += VW[0]
        V, W = VW[:, :3], VW[:, 3:]
        P = np.empty((T + 1, 3))
        P[0] = x0.p
        np.cumsum(dt * V[:-1] + h * us[:, :3], axis=0, out=P[1:])
        P[1:] += x0.p
        E, J = exp_and_left_jacobian(dt * W[:-1] + h * us[:, 3:])
        return NavTrajectory(P, _compose_left(E, x0.R), V, W, (E, J))

    def forward(
        self,
        xs: NavTrajectory,
        us: np.ndarray,
        k: np.ndarray,
        K: np.ndarray,
        alpha: float,
        du_model: np.ndarray | None = None,
    ) -> tuple[NavTrajectory, np.ndarray]:
        """Closed-loop rollout u_k = us_k + alpha k_k + K_k (x_k [-] xs_k).

        With ``config.rollout == "model"`` and du_model (T, 6) given, applies
        us + alpha du_model open loop instead (the LQ model's predicted control update).
        """
        if self.config.rollout == "model" and du_model is not None:
            un = us + alpha * du_model
            return self.rollout(un), un
        T = self.n_knots
        ub = us + alpha * k
        ZU = np.zeros((T + 1, 18))
        Zb = np.zeros((T + 1, 12))
        Zb[:, 0:3], Zb[:, 6:9], Zb[:, 9:12] = xs.P, xs.V, xs.W
        RbT = np.swapaxes(xs.R, 1, 2)
        Rn = np.empty_like(xs.R)
        x0 = self.x0
        ZU[0, 0:3], ZU[0, 6:9], ZU[0, 9:12] = x0.p, x0.v, x0.w
        Rn[0] = x0.R
        PG = self._PG  # rows: next [p, 0, v, w] and the rotation vector dt w + dt^2/2 a_w
        log1, exp1 = _so3_log_single, _so3_exp_single
        for i in range(T):
            row = ZU[i]
            dx = row[:12] - Zb[i]
            Ri = Rn[i]
            M = Ri @ RbT[i]
            th = log1(M)
            dx[3:6] = th if th is not None else so3_log(M)
            row[12:] = ub[i] + K[i] @ dx
            out = PG @ row
            ZU[i + 1, :12] = out[:12]
            Rn[i + 1] = exp1(out[12:]) @ Ri
        return (
            NavTrajectory(ZU[:, 0:3].copy(), Rn, ZU[:, 6:9].copy(), ZU[:, 9:12].copy()),
            ZU[:T, 12:].copy(),
        )

    # ------------------------------------------------------------- evaluation
    def _barrier_params(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per-column barrier weights (cost), relaxation thresholds and ranges, each (5,)."""
        if self._bar is None:
            cfg = self.config
            mu = np.full(5, self.dt * cfg.barrier_mu_limits)
            mu[0] = self.dt * cfg.barrier_mu_chance if self._chance is not None else 0.0
            delta = np.full(5, cfg.barrier_delta_limits)
            delta[0] = cfg.barrier_delta_chance_mm
            s0 = np.full(5, cfg.barrier_range_limits)
            s0[0] = self._chance_range
            self._bar = (mu, delta, s0)
        return self._bar

    def _slacks(self, xs: NavTrajectory, us: np.ndarray) -> tuple[np.ndarray, ...]:
        """(S (T, 5), Z (T, 4, 3), RCM residual (T, 2) or None), cached for (xs, us).

        Row k of S and Z holds state knot k+1 and control knot k; Z stacks v_{k+1}, w_{k+1},
        a_v,k, a_w,k (the vectors whose norms are limited).
        """
        c = self._cache
        if c is not None and c[0] is xs and c[1] is us:
            return c[2], c[3], c[4]
        T = self.n_knots
        S = np.empty((T, 5))
        Pn = xs.P[1:]
        if self._chance is not None:
            S[:, 0] = np.asarray(self._chance.value(Pn), dtype=float)
            S[:, 0] *= -self._chance_scale
        else:
            S[:, 0] = 1.0
        Z = np.empty((T, 4, 3))
        Z[:, 0], Z[:, 1] = xs.V[1:], xs.W[1:]
        Z[:, 2:] = us.reshape(T, 2, 3)
        np.subtract(1.0, (Z * Z).sum(axis=2) * self._inv_lim2, out=S[:, 1:])
        h = None
        if self.p_s is not None:
            h = rcm_residual(Pn, xs.R[1:], self.p_s) - self._rcm_target[1:]
        self._cache = (xs, us, S, Z, h)
        return S, Z, h

    def slacks(self, xs: NavTrajectory, us: np.ndarray) -> np.ndarray:
        """(T, 5) inequality slacks (>= 0 feasible), columns :data:`SLACK_COLUMNS`.

        Column 0 is the retina slack -g(p_{k+1}) / |grad g(goal)| (~mm; 1 without a
        constraint), columns 1-4 are 1 - |z|^2 / z_max^2 for v_{k+1}, w_{k+1}, a_v,k, a_w,k.
        """
        return self._slacks(xs, us)[0].copy()

    def _running_terminal(self, xs: NavTrajectory, us: np.ndarray) -> float:
        T = self.n_knots
        w = self.config.weights
        e = xs.P - self.goal
        eT, vT, wT = e[T], xs.V[T], xs.W[T]
        wr = self._w_run
        run = (
            wr[0] * np.vdot(e[:T], e[:T])
            + wr[1] * np.vdot(xs.V[:T], xs.V[:T])
            + wr[2] * np.vdot(xs.W[:T], xs.W[:T])
            + np.vdot(us * us, self._w_u6)
        )
        term = (
            w.w_goal * (eT @ eT)
            + w.w_terminal_velocity * (vT @ vT)
            + w.w_terminal_angular_velocity * (wT @ wT)
        )
        return 0.5 * float(run + term)

    def evaluate(self, xs: NavTrajectory, us: np.ndarray) -> Evaluation:
        """Total cost (with barriers), RCM residuals (mm) and worst inequality violation.

        ``ineq_max`` is in slack units: mm for the retina (scaled constraint value), a fraction
        of the limit for velocities and accelerations; 0 when everything holds. A trajectory
        with non-finite entries evaluates to an infinite cost.
        """
        if not (np.isfinite(xs.P).all() and np.isfinite(xs.R).all() and np.isfinite(us).all()):
            return Evaluation(math.inf, math.inf, math.inf, math.inf)
        S, _, h = self._slacks(xs, us)
        mu, delta, s0 = self._barrier_params()
        bb = relaxed_log_barrier_value(S, delta, s0)
        cost = self._running_terminal(xs, us) + float(bb.sum(axis=0) @ mu)
        worst = max(float(-S.min()), 0.0)
        if h is None:
            return Evaluation(cost, 0.0, 0.0, worst)
        hh = h * h
        return Evaluation(
            cost,
            float(np.abs(h).sum()),
            float(math.sqrt(np.max(hh[:, 0] + hh[:, 1]))),
            worst,
        )

    def lq_model(self, xs: NavTrajectory, us: np.ndarray) -> LQModel:
        """Batched derivatives at (xs, us) (Gauss-Newton Hessians), RCM as stage equalities."""
        T = self.n_knots
        w = self.config.weights
        A, B = self.dynamics.jacobians_batch(xs.W[:T], us, xs.step_terms)
        S, Z, h = self._slacks(xs, us)
        # quadratic costs: gradients here, constant Hessians from the templates
        lx = np.empty((T + 1, 12))
        lx[:, 3:6] = 0.0
        wr = self._w_run
        e = xs.P - self.goal
        np.multiply(wr[0], e[:T], out=lx[:T, 0:3])
        np.multiply(wr[1], xs.V[:T], out=lx[:T, 6:9])
        np.multiply(wr[2], xs.W[:T], out=lx[:T, 9:12])
        lx[T, 0:3] = w.w_goal * e[T]
        lx[T, 6:9] = w.w_terminal_velocity * xs.V[T]
        lx[T, 9:12] = w.w_terminal_angular_velocity * xs.W[T]
        lu = us * self._w_u
        lxx = self._lxx0.copy()
        luu = self._luu0.copy()
        # barriers: B(s(z)) with s = 1 - |z|^2 / z_max^2 -> gradient B' s_z, Hessian
        # B'' s_z s_z^T + B' s_zz (exact: s is quadratic in z)
        mu, delta, s0 = self._barrier_params()
        _, db, ddb = relaxed_log_barrier(S, delta, s0)
        db *= mu
        ddb *= mu
        # columns with no knot inside their activation range contribute nothing
        cols = np.flatnonzero((S[:, 1:] < s0[1:]).any(axis=0))
        if cols.size:
            c2 = -2.0 * self._inv_lim2[cols]
            Zc = Z[:, cols]
            g1 = db[:, 1 + cols] * c2  # (T, nc): dB/dz = g1 z
            Gz = g1[:, :, None] * Zc
            Hz = (ddb[:, 1 + cols] * c2 * c2)[:, :, None, None] * (
                Zc[:, :, :, None] * Zc[:, :, None, :]
            )
            i3 = np.arange(3)
            Hz[:, :, i3, i3] += g1[:, :, None]
            for q, col in enumerate(cols.tolist()):
                if col < 2:  # v_{k+1} (state columns 6:9) or w_{k+1} (9:12)
                    sl = slice(6 + 3 * col, 9 + 3 * col)
                    lx[1:, sl] += Gz[:, q]
                    lxx[1:, sl, sl] += Hz[:, q]
                else:  # a_v,k or a_w,k
                    sl = slice(3 * (col - 2), 3 * (col - 1))
                    lu[:, sl] += Gz[:, q]
                    luu[:, sl, sl] += Hz[:, q]
        if self._chance is not None:
            # derivatives only where the barrier acts (usually the last few knots)
            act = np.flatnonzero(S[:, 0] < s0[0])
            if act.size:
                Pa = xs.P[1:][act]
                _, dg = self._chance.value_and_gradient(Pa)
                Hg = np.asarray(self._chance.hessian(Pa), dtype=float)
                sc = self._chance_scale
                ds = -sc * np.asarray(dg, dtype=float)
                b1, b2 = db[act, 0], ddb[act, 0]
                lx[act + 1, 0:3] += b1[:, None] * ds
                lxx[act + 1, 0:3, 0:3] += (
                    b2[:, None, None] * ds[:, :, None] * ds[:, None, :]
                    - (b1 * sc)[:, None, None] * Hg
                )
        if h is None:
            return LQModel(A, B, lx, lu, lxx, None, luu)
        H = rcm_jacobian(xs.P[1:], xs.R[1:], self.p_s)
        return LQModel(A, B, lx, lu, lxx, None, luu, h, H @ A, H @ B)

    # ------------------------------------------------------------ diagnostics
    def diagnostics(self, xs: NavTrajectory, us: np.ndarray) -> dict[str, np.ndarray]:
        """Per-knot constraint figures of a trajectory.

        Returns:
            dict with ``rcm_error_mm`` (T+1,) (NaN without p_s), ``chance_value`` (T+1,)
            (NaN without a constraint), ``speed_mm_s`` (T+1,), ``rate_rad_s`` (T+1,),
            ``u_over_limit`` (T,) = max(|a_v| / a_max, |a_w| / alpha_max).
        """
        T = self.n_knots
        rcm = rcm_error_mm(xs.P, xs.R, self.p_s) if self.p_s is not None else np.full(T + 1, np.nan)
        ch = (
            np.asarray(self._chance.value(xs.P), dtype=float)
            if self._chance is not None
            else np.full(T + 1, np.nan)
        )
        a_max, alpha_max = self.accel_limits
        return {
            "rcm_error_mm": rcm,
            "chance_value": ch,
            "speed_mm_s": np.linalg.norm(xs.V, axis=1),
            "rate_rad_s": np.linalg.norm(xs.W, axis=1),
            "u_over_limit": np.maximum(
                np.linalg.norm(us[:, :3], axis=1) / a_max,
                np.linalg.norm(us[:, 3:], axis=1) / alpha_max,
            ),
        }
