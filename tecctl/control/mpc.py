"""``mpc``: model-predictive control of the TEC current over the identified three-node model.

Every cycle (10 ms):

1. **State.** An extended Kalman filter (:mod:`tecctl.estimate.kalman`; ``estimator="ukf"``
   for the UKF) over the same model filters the measured T_c with the board's actual current of
   the last period, giving x̂ = (T_c, T_m, T_h) and the heat-load disturbance q̂_d. The
   prediction adds q̂_d to the model's heat load: that is the offset-free tracking (a wrong
   heat load, ambient or gain shows up as q̂_d and is cancelled at steady state). The filter's
   process noise is innovation-adaptive (``q_boost``, see :mod:`tecctl.estimate.kalman`): small
   in steady state (heat-load walk 3e-4 W/√s, a tenth of the estimators' default, so little
   sensor noise reaches the current), opened up automatically when the innovations outgrow
   their spread — in a transient on a module whose parameters differ from the model's. On
   the paper preset this took the step on a ±10 % module (SN0002, model of SN0001) from 0.71 s
   to 0.17 s and the steady-state p-p from 3.1 to 1.7 mK (benchmarks/reports/baselines.md).
2. **Model.** The right-hand side is linearised about x̂: a state Jacobian J (at the last
   applied current) and the input term g(u) = f(x̂, u) − f(x̂, 0), which at fixed temperatures is
   *exactly* quadratic in u (Peltier ∝ u, Joule ∝ u²), so g(u) = g1·u + g2·u² from three
   evaluations. Within block k, g is linearised about the previous solution's current ū_k
   (a real-time iteration: the Joule term, 1.2 W at 1.5 A against 3.2 W of Peltier, is where a
   single linearisation about the operating point goes wrong). J has real negative eigenvalues
   (an RC network), so e^{Jh} and ∫e^{Js}ds come from one 3×3 eigendecomposition for all block
   lengths.
3. **Move blocking.** The horizon (default ≈ 3 s, about half the slowest time constant of the
   paper preset and well beyond the fast ones) is cut into 15 blocks of 1, 1, 2, 2, 3, 4, 6, 8,
   12, 16, 24, 32, 48, 64, 80 periods with the current constant in each: fine where the
   transient is decided, coarse in the tail. T_c is predicted at each block end.
4. **Cost.** Σ_k h_k·(T_c,k − r)² + ρ·Σ_k (u_k − u_{k−1})² + q_T·(T_c,ss(u_N) − r)², where the last
   term asks the final block's current to *hold* the setpoint in the model's steady state (what
   the slow hot node needs beyond the horizon).
5. **Constraint and solver.** ±limit on every block is a hard box constraint. The condensed QP
   has 15 variables and only box constraints, so it is solved by a projected Newton method
   (Bertsekas 1982: Newton step on the free variables, Armijo search along the projection arc),
   warm-started from the previous solution; it converges in 1–4 iterations. Why this and not a
   library: a general QP stack (cvxpy, do-mpc/CasADi) costs milliseconds of set-up per call;
   OSQP would fit, but a box-only 15-variable QP is a few 15×15 solves in numpy (tens of µs),
   with no dependency and an exact answer (no ADMM tolerance).
6. **Overshoot constraint** (``overshoot_mk``, ``--overshoot-mk``; off by default for now).
   Predicted T_c may not pass the setpoint by more than ``overshoot_mk − model_margin_mk``:
   for a step up T_c,k ≤ r + d, for a step down T_c,k ≥ r − d (direction from the sign of
   r − T̂_c; inside the ±10 mK band both sides), at every block end and at up to 4 equally
   spaced points inside each block (every period in the short ones), so the fast node cannot
   pass between them. The constraint is soft with an exact L1 penalty (feasible under model
   error). When the box-only optimum already meets it, that optimum is the answer (the
   default path, unchanged); otherwise :func:`solve_soft_qp` solves it by the method of
   multipliers (the hinge's Moreau envelope, C¹ piecewise quadratic, minimised over the box by
   the same projected Newton). Why not the dual: it is box-constrained in the multipliers, but
   with ~100 rows on 15 variables and cond(H) ≈ 1e10 its Newton systems are singular and it did
   not converge in a real-time budget; the augmented Lagrangian keeps H's own conditioning.
   Limitation: one linearisation per cycle (Jacobian at the last current) mispredicts the
   butterfly mount's pre-heating at ±1.5 A, so even on the true model the step still overshoots
   (~80 mK instead of ~350 mK): per-block Jacobians are the next step.

``mpc`` uses the grey-box model that ``tecctl fit`` identified (requirement ``greybox``);
``mpc-oracle`` (simulator only, for the bounds study) uses the module's true parameters
(``oracle``) and is labelled as such everywhere. The estimator of step 1 is *given* to the MPC
(built beside it by :func:`tecctl.control.registry.build_controller`, or by
:func:`mpc_estimator`): ``--estimator ukf`` makes it a UKF instead of the EKF, never a second filter.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from tecctl.control.controllers import Controller
from tecctl.control.estimated import StateEstimate
from tecctl.control.registry import (
    ESTIMATORS,
    GREYBOX,
    ORACLE,
    ControllerResources,
    ControllerSpec,
    NoiseOptions,
    StateEstimator,
    register,
)
from tecctl.plant.params import PlantParams
from tecctl.plant.threenode import make_rhs

MPC_Q_DIST_W = 3e-4  # W/sqrt(s), steady state (the estimators' default is 3e-3)
MPC_Q_BOOST = 100.0  # cap of the adaptive amplitude scale
# a small steady-state disturbance noise (low loop noise) that opens up when the innovations
# outgrow their spread (model error in a transient): see kalman.py
MPC_NOISE = NoiseOptions(q_dist_w=MPC_Q_DIST_W, q_boost=MPC_Q_BOOST)
DEFAULT_BLOCKS = (1, 1, 2, 2, 3, 4, 6, 8, 12, 16, 24, 32, 48, 64, 80)
#: the default controller's overshoot limit of a setpoint step (mK, issue 14)
OVERSHOOT_LIMIT_MK = 20.0
#: of which the MPC keeps this much in reserve for model error: its prediction may pass the
#: setpoint by OVERSHOOT_LIMIT_MK − MODEL_MARGIN_MK at most
MODEL_MARGIN_MK = 5.0
#: constraint points per block (the block end and equally spaced ones before it; one per period
#: in the short blocks)
CONSTRAINT_POINTS = 4
#: exact L1 penalty of a predicted overshoot (cost per K of violation): far above any
#: multiplier the feasible QP needs, so the soft constraint binds exactly when it can be met
OVERSHOOT_PENALTY = 1e4
#: extra linearisations of a constrained plan that moved far from its linearisation currents
RELINEARISE = 2
BAND_K = 0.010  # inside ±10 mK of the setpoint the constraint holds on both sides


def solve_box_qp(h_mat: np.ndarray, g: np.ndarray, lo: float | np.ndarray, hi: float | np.ndarray,
                 x0: np.ndarray, max_iter: int = 20, tol: float = 1e-9, ridge: float = 0.0
                 ) -> tuple[np.ndarray, int]:
    """min ½ xᵀHx + gᵀx s.t. lo ≤ x ≤ hi by projected Newton (H symmetric positive
    semi-definite; ``lo``/``hi`` scalars or (n,) arrays, ±inf allowed); returns (x, iterations).

    ``ridge`` (relative to each diagonal entry) regularises the Newton systems of a
    singular H (the dual of :func:`solve_soft_qp`, whose rows may be dependent)."""
    x = np.clip(x0, lo, hi)

    def f(v: np.ndarray) -> float:
        return float(0.5 * v @ h_mat @ v + g @ v)

    fx = f(x)
    iters = 0
    for _ in range(max_iter):
        iters += 1
        grad = h_mat @ x + g
        eps = 1e-9
        active = ((x <= lo + eps) & (grad > 0)) | ((x >= hi - eps) & (grad < 0))
        free = ~active
        d = np.zeros_like(x)
        if free.any():
            hf = h_mat[np.ix_(free, free)]
            if ridge > 0.0:  # relative to each variable's own scale (Levenberg-Marquardt)
                hf = hf + np.diag(ridge * np.diag(hf) + 1e-300)
            d[free] = -np.linalg.solve(hf, grad[free])
        step = 1.0
        accepted = False
        for _ in range(20):
            xn = np.clip(x + step * d, lo, hi)
            fn = f(xn)
            if fn <= fx + 1e-4 * float(grad @ (xn - x)):
                accepted = True
                break
            step *= 0.5
        if not accepted:
            break
        dx = float(np.max(np.abs(xn - x)))
        x, fx = xn, fn
        if dx < tol:
            break
    return x, iters


def solve_soft_qp(h_mat: np.ndarray, g: np.ndarray, a_mat: np.ndarray, b: np.ndarray,
                  penalty: float, lo: float, hi: float, u0: np.ndarray,
                  lam0: np.ndarray | None = None, outer: int = 30, tol: float = 1e-7,
                  max_newton: int = 25) -> tuple[np.ndarray, np.ndarray, int]:
    """min ½ uᵀHu + gᵀu + penalty·Σ max(0, (A u − b)_i) s.t. lo ≤ u ≤ hi (H: (n, n) positive
    definite, A: (p, n), b: (p,)), by the method of multipliers with the box kept explicit.

    The soft constraint is A u − b ≤ s, s ≥ 0 at cost penalty·Σ s; its multipliers lie in
    [0, penalty] (what makes the L1 penalty exact). Each outer step minimises, over the box,
    the augmented Lagrangian with s eliminated: ½ uᵀHu + gᵀu + Σ ψ(λ_i + c·(A u − b)_i) with ψ
    the Moreau envelope of the hinge (zero, then quadratic, then linear with slope ``penalty``):
    a convex, C¹, piecewise-quadratic function, minimised by projected Newton on the
    generalised Hessian H + c·A_Sᵀ A_S (S: the rows in the quadratic piece); then
    λ ← clip(λ + c·(A u − b), 0, penalty). ``max_newton`` caps the Newton steps of all outer
    steps together (a real-time budget: the last iterate is box-feasible and within one
    multiplier update of the answer). Returns (u (n,), λ (p,), Newton steps)."""
    p = len(b)
    lam = np.zeros(p) if lam0 is None or len(lam0) != p else lam0.copy()
    # c: the constraint rows weigh ~1e3 x the cost's curvature (fast multiplier convergence,
    # still well conditioned next to H's own spread)
    c = 1e3 * float(np.max(np.diag(h_mat))) / max(float(np.max(np.sum(a_mat * a_mat, 1))), 1e-30)
    u = np.clip(u0, lo, hi)
    iters = 0

    def phi(v: np.ndarray, lam: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        t = lam + c * (a_mat @ v - b)
        quad = (t > 0.0) & (t < penalty)
        lin = t >= penalty
        psi = np.where(quad, 0.5 * t * t, 0.0) + np.where(lin, penalty * t - 0.5 * penalty ** 2, 0.0)
        dpsi = np.where(quad, t, 0.0) + np.where(lin, penalty, 0.0)  # dψ/dt · c / c
        val = float(0.5 * v @ h_mat @ v + g @ v) + float(np.sum(psi)) / c
        return val, h_mat @ v + g + a_mat.T @ dpsi, quad

    for _ in range(outer):
        fx, grad, quad = phi(u, lam)
        while iters < max_newton:
            iters += 1
            active = ((u <= lo + 1e-9) & (grad > 0)) | ((u >= hi - 1e-9) & (grad < 0))
            free = ~active
            d = np.zeros_like(u)
            if free.any():
                hq = h_mat + c * (a_mat[quad].T @ a_mat[quad])
                d[free] = -np.linalg.solve(hq[np.ix_(free, free)], grad[free])
            step, accepted = 1.0, False
            for _ in range(20):
                un = np.clip(u + step * d, lo, hi)
                fn, gn, qn = phi(un, lam)
                if fn <= fx + 1e-4 * float(grad @ (un - u)):
                    accepted = True
                    break
                step *= 0.5
            if not accepted:
                break
            dx = float(np.max(np.abs(un - u)))
            u, fx, grad, quad = un, fn, gn, qn
            if dx < 1e-10:
                break
        lam_new = np.clip(lam + c * (a_mat @ u - b), 0.0, penalty)
        moved = float(np.max(np.abs(lam_new - lam), initial=0.0)) / c
        lam = lam_new
        if moved < tol or iters >= max_newton:
            break
    return u, lam, iters


class MpcController(Controller):
    """Linearised, move-blocked MPC with a Kalman state estimate (see the module docstring).

    :param params: the model (identified, or the true one for ``mpc-oracle``).
    :param estimator: the state estimate the MPC plans from (reset and stepped by the MPC, which
        is its only user); :func:`mpc_estimator` builds the default one.
    :param rho: weight of the current moves (A⁻²·K²·s); the trade between speed and the sensor
        noise passed to the current.
    :param terminal: weight of the steady-state term (K⁻²·K²).
    :param plan_offset: plan with the board's current offset (readback of the last period minus
        its command) as a known input disturbance. It assumes the readback is the current of
        the period just gone, as on the simulator and the emulated boards; a board whose
        readback lags its command by more than a period would turn that lag into a false offset,
        so turn it off there (the heat-load state then absorbs a current offset, more slowly).
    :param overshoot_mk: the overshoot limit of a setpoint step (mK, e.g.
        :data:`OVERSHOOT_LIMIT_MK`); None (the default, for now): unconstrained, the MPC before
        issue 14. Not yet the default: on butterfly the single linearisation (state Jacobian at
        the last current) mispredicts the mount's pre-heating at ±1.5 A, so even on the true
        model the constrained plan still overshoots (~150 mK instead of ~350 mK).
    :param model_margin_mk: how much of the limit is kept for model error: the prediction may
        pass the setpoint by ``overshoot_mk − model_margin_mk``.
    :param points_per_block: constraint points per block (at most one per period).
    """

    def __init__(self, params: PlantParams, estimator: StateEstimator, name: str = "mpc",
                 dt: float = 0.01, limit_a: float = 1.5, blocks: tuple[int, ...] = DEFAULT_BLOCKS,
                 rho: float = 2e-5, terminal: float = 3.0, plan_offset: bool = True,
                 overshoot_mk: float | None = None,
                 model_margin_mk: float = MODEL_MARGIN_MK,
                 points_per_block: int = CONSTRAINT_POINTS) -> None:
        super().__init__()
        self.name = name
        self.params = params
        self.limit = float(limit_a)
        self.blocks = np.asarray(blocks, dtype=int)
        self.n = len(blocks)
        self.h = self.blocks * dt
        self.rho = rho
        self.terminal = terminal
        self.plan_offset = plan_offset
        self.state = estimator
        self._rhs = make_rhs(params)
        self.q0, self.ta = float(params.q_laser), float(params.t_amb)
        # difference operator of the moves: (D u)_k = u_k - u_{k-1}, u_{-1} the last command
        d = np.eye(self.n) - np.eye(self.n, k=-1)
        self._dtd = rho * (d.T @ d)
        if overshoot_mk is not None and not overshoot_mk > model_margin_mk >= 0.0:
            raise ValueError("overshoot_mk must exceed model_margin_mk >= 0")
        self.overshoot_k = None if overshoot_mk is None else 1e-3 * overshoot_mk
        self.allowed_k = None if overshoot_mk is None else 1e-3 * (overshoot_mk - model_margin_mk)
        # sub-block times (s from the block's start) of the intermediate constraint points, so
        # the fast node cannot pass the limit between two block ends
        self._sub = [dt * np.arange(1, m) * (b / m) for b in self.blocks
                     for m in [min(int(b), points_per_block)]]
        times = np.concatenate([self.h, *self._sub])
        self._uniq, inv = np.unique(times, return_inverse=True)
        self._inv = inv[:self.n]
        cuts = np.cumsum([len(x) for x in self._sub])
        self._sub_inv = np.split(inv[self.n:], cuts[:-1])
        self._lam: np.ndarray | None = None  # the dual's warm start
        self.constraint_active = False
        self.u_plan = np.zeros(self.n)  # planned *applied* currents of the blocks
        self.u_prev = 0.0  # applied current of the last period (as planned)
        self.u_cmd = 0.0  # the last command sent
        self.offset = 0.0  # board current minus command: an input disturbance, seen directly
        self.qp_iters = 0

    def reset(self, measurement: float, current: float) -> None:
        self.state.reset(measurement, current)
        self.u_plan[:] = current
        self.u_prev = current
        self.u_cmd = current
        self.offset = 0.0

    def _model(self, x: np.ndarray, u_lin: float
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(J, f0, g1, g2) at state x (tc, tm, th, qd): the state Jacobian at ``u_lin``, the drift
        f(x, 0) and the input term g(u) = g1·u + g2·u² (3-vectors)."""
        tc, tm, th, qd = (float(v) for v in x)
        e = 1e-4
        lim = self.limit
        tcs = np.array([tc, tc + e, tc, tc, tc, tc, tc])
        tms = np.array([tm, tm, tm + e, tm, tm, tm, tm])
        ths = np.array([th, th, th, th + e, th, th, th])
        us = np.array([u_lin, u_lin, u_lin, u_lin, -lim, 0.0, lim])
        r = np.array(self._rhs(tcs, tms, ths, us, self.q0 + qd, self.ta))  # (3, 7)
        jac = (r[:, 1:4] - r[:, :1]) / e
        f0 = r[:, 5]
        g1 = (r[:, 6] - r[:, 4]) / (2.0 * lim)
        g2 = (r[:, 6] + r[:, 4] - 2.0 * f0) / (2.0 * lim * lim)
        return jac, f0, g1, g2

    def plan(self, setpoint: float) -> np.ndarray:
        """Solve the QP from the present estimate; returns the planned block currents (applied
        at the board: the command plus the input offset, bounded so the command is within
        ±limit)."""
        x = self.state.x
        jac, f0, g1, g2 = self._model(x, self.u_prev)
        lam, vec = np.linalg.eig(jac)
        lam, vec = lam.real, vec.real
        vinv = np.linalg.inv(vec)
        hh = self._uniq[:, None]
        ex = np.exp(lam[None, :] * hh)
        phi = (ex - 1.0) / lam[None, :]
        a_u = np.einsum("ij,kj,jl->kil", vec, ex, vinv)  # (n_unique, 3, 3)
        p_u = np.einsum("ij,kj,jl->kil", vec, phi, vinv)
        ub = self.u_plan
        gk = g1[None, :] + 2.0 * g2[None, :] * ub[:, None]  # g'(ū_k), (n, 3)
        off = f0[None, :] + g1[None, :] * ub[:, None] + g2[None, :] * (ub * ub)[:, None] - gk * ub[:, None]
        n = self.n
        z = np.zeros(3)
        sens = np.zeros((3, n))
        y_free = np.empty(n)
        gam = np.empty((n, n))
        rows: list[np.ndarray] = []  # T_c sensitivities to u at the constraint points
        frees: list[float] = []  # and the free responses there (K from tc)
        constrained = self.allowed_k is not None
        for k in range(n):
            a, p = a_u[self._inv[k]], p_u[self._inv[k]]
            if constrained:
                pg, po = p_u @ gk[k], p_u @ off[k]  # (n_unique, 3)
                for j in self._sub_inv[k]:
                    row = a_u[j][0] @ sens
                    row[k] += pg[j, 0]
                    rows.append(row)
                    frees.append(float(a_u[j][0] @ z + po[j, 0]))
            z = a @ z + p @ off[k]
            sens = a @ sens
            sens[:, k] += p @ gk[k]
            y_free[k] = z[0]
            gam[k] = sens[0]
        tc = float(x[0])
        w = self.h
        err = y_free + tc - setpoint
        hmat = (gam.T * w) @ gam + self._dtd
        grad = gam.T @ (w * err)
        grad[0] -= self.rho * self.u_prev
        # terminal: model steady state with the last block's current holds the setpoint
        jinv = np.linalg.inv(jac)
        s0 = -(jinv @ off[-1])[0]
        s1 = -(jinv @ gk[-1])[0]
        hmat[-1, -1] += self.terminal * s1 * s1
        grad[-1] += self.terminal * s1 * (tc + s0 - setpoint)
        lo, hi = -self.limit + self.offset, self.limit + self.offset
        u, self.qp_iters = solve_box_qp(hmat, grad, lo, hi, self.u_plan)  # clips the warm start
        self.constraint_active = False
        if not constrained:
            return u
        assert self.allowed_k is not None
        a_mat = np.vstack([*rows, gam])
        y0 = np.concatenate([frees, y_free]) + tc - setpoint  # predicted e at u = 0
        a_mat, b = self._overshoot_rows(a_mat, y0, setpoint - tc)
        if np.all(a_mat @ u <= b + 1e-9):
            self._lam = None
            return u  # the box-only optimum meets the constraint: it is the solution
        u, self._lam, iters = solve_soft_qp(hmat, grad, a_mat, b, OVERSHOOT_PENALTY, lo, hi,
                                            u, self._lam)
        self.qp_iters += iters
        self.constraint_active = True
        return u

    def _overshoot_rows(self, a_mat: np.ndarray, y0: np.ndarray, to_go: float
                        ) -> tuple[np.ndarray, np.ndarray]:
        """The overshoot constraint as A u ≤ b, from the predicted error e = y0 + a_mat·u at the
        constraint points ((p,) and (p, n)) and ``to_go`` = r − T̂_c: a step up may not pass
        r + d, a step down r − d, both inside the band. Both sides are always returned (2p
        rows, so the dual's warm start keeps its meaning); a side that does not apply gets an
        unreachable bound."""
        assert self.allowed_k is not None
        d = self.allowed_k
        big = 1e6
        upper = d - y0 if to_go > -BAND_K else np.full_like(y0, big)  # e ≤ d
        lower = d + y0 if to_go < BAND_K else np.full_like(y0, big)  # −e ≤ d
        return np.vstack((a_mat, -a_mat)), np.concatenate((upper, lower))

    def update(self, setpoint: float, measurement: float, current: float, dt: float) -> float:
        self.state.step(measurement, current, dt)
        # The board's current of the last period against what was commanded: a current added
        # after the controller (a pulse, a board offset) is planned around at once instead of
        # being left to the slow heat-load state (which would hold T_c off for the pulse).
        self.offset = float(current) - self.u_cmd if self.plan_offset else 0.0
        u = self.plan(setpoint)
        for _ in range(RELINEARISE):
            # a plan far from the currents it was linearised about (a step): once more about
            # the plan itself, so the constraint holds on the Joule term actually planned
            if not self.constraint_active or float(np.max(np.abs(u - self.u_plan))) < 0.05:
                break
            self.u_plan = u
            u = self.plan(setpoint)
        # warm start of the next cycle: the plan, re-anchored at the next period
        self.u_plan = u
        self.u_prev = float(u[0])
        self.u_cmd = min(self.limit, max(-self.limit, self.u_prev - self.offset))
        self.last = {"u_ff": 0.0, "u_fb": self.u_cmd, "alpha_ff": 0.0,
                     "qp_iters": float(self.qp_iters), "current_offset_a": self.offset,
                     "overshoot_constraint": float(self.constraint_active),
                     **self.state.diagnostics()}
        return self.u_cmd


def mpc_estimator(params: PlantParams, kind: str = "ekf",
                  noise: NoiseOptions = NoiseOptions()) -> StateEstimate:
    """The MPC's default estimator: ``kind`` over ``params`` with :data:`MPC_NOISE` under
    ``noise``."""
    return StateEstimate(kind, params, **noise.merged_over(MPC_NOISE).kwargs())


def _mpc_builder(name: str) -> Any:
    def build(res: ControllerResources, state: StateEstimator | None) -> Controller:
        assert state is not None  # the registry builds it (spec.estimators is not empty)
        return MpcController(state.params, state, name, dt=res.dt, overshoot_mk=res.overshoot_mk)
    return build


register(ControllerSpec("mpc", frozenset({GREYBOX}), _mpc_builder("mpc"),
                        "model-predictive control over the identified three-node model",
                        estimators=("ekf", *(k for k in ESTIMATORS if k != "ekf")),
                        noise=MPC_NOISE))
register(ControllerSpec("mpc-oracle", frozenset({ORACLE}), _mpc_builder("mpc-oracle"),
                        "the MPC on the simulated module's true parameters (bounds study)",
                        estimators=("ekf", *(k for k in ESTIMATORS if k != "ekf")),
                        estimator_model=ORACLE, noise=MPC_NOISE))
