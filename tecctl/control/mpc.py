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
   Those two constants were set while looking at SN0002, which baselines.md evaluates;
   benchmarks/tune_estimator.py scores them on tuning modules SN1001-SN1002 (each module's model
   on both): there the shipped point ranks 4 of 8 (cost 2 % above the best, the gap 0.02 mK of
   steady-state error), benchmarks/reports/tune_estimator.md.
2. **Model.** The right-hand side is linearised *along the predicted trajectory* (LTV, a
   real-time iteration): each block is cut into the segments of its constraint points (step 6)
   and, per segment j, linearised at the midpoint x̄_j of the last plan's predicted trajectory
   (shifted by the period just gone and moved by what the estimate has seen since) and that
   block's planned current ū_k: ẋ ≈ f(x̄_j, ū_k) + J_j·(x − x̄_j) + b_j·(u − ū_k), J_j and the
   input slope b_j from one vectorised evaluation of f (at fixed temperatures f is *exactly*
   quadratic in u, Peltier ∝ u, Joule ∝ u², so b_j = g1 + 2·g2·ū_k from three currents). Each
   segment is integrated exactly (J_j has real negative eigenvalues, an RC network: one batched
   nx×nx eigendecomposition for all segments). When the new plan's currents or trajectory moved
   away from what they were linearised about (a setpoint step), the cycle linearises again along
   the new plan (at most twice more); in steady state the shifted trajectory is still accurate
   and a cycle linearises once. Why: the MPC before linearised once per cycle, at x̂ with the
   Jacobian at the last current, which on butterfly (the mount node moves ~1.5 K a period at
   full current) mispredicted a full-current step by tens of mK within 0.1 s; along the plan the
   prediction of a heat-brake-hold plan matches the nonlinear model to < 0.01 mK (tested).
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
   Limitation (why it is still opt-in): on butterfly the constrained step is razor-edged. A
   period of full current moves the mount node ~1.5 K, so where the plan switches from heating
   to braking decides the overshoot to hundreds of mK per period; the move-blocked plan is not
   shift-invariant (last cycle's plan is not in this cycle's block structure), so a plan that
   met the constraint can leave the next cycle with none that does, and the tangent of the
   Joule term at the last plan mispredicts a reversal (g2·Δu², watts). On the true SN0001 model
   the constrained step's overshoot then ranges from ~25 to ~145 mK with the run's details (the
   unconstrained one: ~100 mK; 352 mK before the LTV prediction). Tried and not enough: the
   chord of the Joule term over the currents tried, an SQP exact in u with a merit line search,
   twelve one-period blocks; what it needs is a shift-invariant (or time-varying) blocking so
   the constraint stays recursively feasible.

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
from tecctl.plant.statemodel import StateModel, as_state_model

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
#: extra linearisations in a cycle whose plan moved away from what it was linearised about (a
#: step): at most this many, while the plan's currents moved by RELIN_TOL_A or its trajectory
#: by RELIN_TOL_K
RELINEARISE = 2
RELIN_TOL_A = 0.02
RELIN_TOL_K = 0.2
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
        :data:`OVERSHOOT_LIMIT_MK`); None (the default, for now): unconstrained. Not yet the
        default: on butterfly the constrained step is not recursively feasible under the move
        blocking (see the module docstring, step 6), so on the plant it overshoots ~25–145 mK.
    :param model_margin_mk: how much of the limit is kept for model error: the prediction may
        pass the setpoint by ``overshoot_mk − model_margin_mk``.
    :param points_per_block: constraint points per block (at most one per period).
    """

    def __init__(self, params: PlantParams | StateModel, estimator: StateEstimator,
                 name: str = "mpc",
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
        # any n-state model of the protocol (state 0 measured); a PlantParams is the three-node one
        model = as_state_model(params)
        self._rhs = model.rhs
        self.nx = model.n_states
        self.q0, self.ta = float(model.q_laser), float(model.t_amb)
        # difference operator of the moves: (D u)_k = u_k - u_{k-1}, u_{-1} the last command
        d = np.eye(self.n) - np.eye(self.n, k=-1)
        self._dtd = rho * (d.T @ d)
        if overshoot_mk is not None and not overshoot_mk > model_margin_mk >= 0.0:
            raise ValueError("overshoot_mk must exceed model_margin_mk >= 0")
        self.overshoot_k = None if overshoot_mk is None else 1e-3 * overshoot_mk
        self.allowed_k = None if overshoot_mk is None else 1e-3 * (overshoot_mk - model_margin_mk)
        # prediction segments: each block cut into min(b, points_per_block) equal segments; the
        # model is linearised per segment (LTV) and T_c is constrained at every segment end, so
        # the fast node cannot pass the limit between two constraint points
        per = [min(int(b), points_per_block) for b in self.blocks]
        self._seg_h = np.concatenate([np.full(m, dt * b / m) for b, m in zip(self.blocks, per,
                                                                            strict=True)])
        self._seg_block = np.repeat(np.arange(self.n), per)
        self._block_end = np.cumsum(per)  # index (into the segment boundaries) of each block end
        self._t_bound = np.concatenate([[0.0], np.cumsum(self._seg_h)])  # (n_seg + 1,)
        self._t_mid = 0.5 * (self._t_bound[:-1] + self._t_bound[1:])
        self.dt = dt
        #: the last plan's predicted (T_c, T_m, T_h) at the segment boundaries, (n_seg + 1, nx):
        #: the next cycle linearises along it, shifted by a period (real-time iteration)
        self._traj: np.ndarray | None = None
        self.linearisations = 0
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
        self._traj = None
        self._lam = None

    def _model(self, x_lin: np.ndarray, u_lin: np.ndarray, qd: float
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The right-hand side linearised at m points ``x_lin`` (m, nx) (the model's states, the
        measured one first) with currents ``u_lin`` (m,) and the heat load q_laser + ``qd``:
        (J, f, b), the state Jacobians (m, nx, nx), f(x̄, ū) (m, nx) and ∂f/∂u at (x̄, ū)
        (m, nx). One vectorised evaluation: at fixed temperatures f is exactly quadratic in u
        (Peltier ∝ u, Joule ∝ u²), so f(x̄, ·) = f0 + g1·u + g2·u² follows from the currents
        −limit, 0, +limit."""
        e = 1e-4
        lim = self.limit
        nx = self.nx
        m = len(u_lin)
        # columns: base, +e on each state (at ū), then −limit, 0, +limit (at x̄)
        xs = np.repeat(np.asarray(x_lin, dtype=float).T[:, :, None], nx + 4, axis=2)
        for i in range(nx):
            xs[i, :, 1 + i] += e
        us = np.empty((m, nx + 4))
        us[:, :nx + 1] = u_lin[:, None]
        us[:, nx + 1:] = (-lim, 0.0, lim)
        r = np.asarray(self._rhs(xs, us, self.q0 + qd, self.ta)).transpose(1, 0, 2)
        jac = (r[:, :, 1:nx + 1] - r[:, :, :1]) / e  # (m, nx, nx)
        g1 = (r[:, :, nx + 3] - r[:, :, nx + 1]) / (2.0 * lim)
        g2 = (r[:, :, nx + 3] + r[:, :, nx + 1] - 2.0 * r[:, :, nx + 2]) / (2.0 * lim * lim)
        return jac, r[:, :, 0], g1 + 2.0 * g2 * u_lin[:, None]

    def _predict(self, x0: np.ndarray, x_lin: np.ndarray, qd: float
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float]:
        """The LTV prediction from x0 (T_c, T_m, T_h) along the linearisation points ``x_lin``
        (n_seg, 3, one per segment) with the block currents of ``self.u_plan``: in segment j,
        ẋ = f(x̄_j, ū_j) + J_j·(x − x̄_j) + b_j·(u − ū_j), integrated exactly over the segment.

        Returns (Z, S, jac_last, ss0, s1): the state at the segment boundaries x = Z + S·u,
        Z (n_seg + 1, nx) and S (n_seg + 1, nx, n); and the last segment's model steady state
        T_c,ss = ss0 + s1·u_N (the terminal term)."""
        u_lin = self.u_plan[self._seg_block]
        jac, f_lin, b = self._model(x_lin, u_lin, qd)
        drift = f_lin - b * u_lin[:, None]  # the affine model's input-free term at x̄
        lam, vec = np.linalg.eig(jac)  # an RC network: real, negative (complex-safe anyway)
        vinv = np.linalg.inv(vec)
        hl = lam * self._seg_h[:, None]
        ex = np.exp(hl)
        small = np.abs(hl) < 1e-8
        phi = np.where(small, self._seg_h[:, None], (ex - 1.0) / np.where(small, 1.0, lam))
        a_seg = np.einsum("sij,sj,sjl->sil", vec, ex, vinv).real  # e^{J h}, (n_seg, nx, nx)
        p_seg = np.einsum("sij,sj,sjl->sil", vec, phi, vinv).real  # ∫₀ʰ e^{Js} ds
        # x⁺ = a·x + w + pb·u_k with w = x̄ − a·x̄ + P·drift (the affine part)
        w = x_lin - np.einsum("sij,sj->si", a_seg, x_lin) + np.einsum("sij,sj->si", p_seg, drift)
        pb = np.einsum("sij,sj->si", p_seg, b)
        n_seg = len(self._seg_h)
        z_all = np.empty((n_seg + 1, self.nx))
        s_all = np.empty((n_seg + 1, self.nx, self.n))
        z = np.asarray(x0, dtype=float)
        s = np.zeros((self.nx, self.n))
        z_all[0], s_all[0] = z, s
        for j in range(n_seg):
            a = a_seg[j]
            z = a @ z + w[j]
            s = a @ s
            s[:, self._seg_block[j]] += pb[j]
            z_all[j + 1], s_all[j + 1] = z, s
        jl = jac[-1]
        ss0 = float(x_lin[-1, 0] - np.linalg.solve(jl, drift[-1])[0])
        s1 = float(-np.linalg.solve(jl, b[-1])[0])
        return z_all, s_all, jl, ss0, s1

    def _lin_points(self, traj: np.ndarray, shift: float) -> np.ndarray:
        """Linearisation points: ``traj`` (n_seg + 1, 3, at the segment boundaries) at the
        segment midpoints ``shift`` seconds later, (n_seg, nx)."""
        t = self._t_mid + shift
        return np.stack([np.interp(t, self._t_bound, traj[:, i]) for i in range(self.nx)],
                        axis=1)

    def plan(self, setpoint: float) -> np.ndarray:
        """Solve the QP from the present estimate; returns the planned block currents (applied
        at the board: the command plus the input offset, bounded so the command is within
        ±limit). Linearised along the last plan's predicted trajectory (shifted by a period,
        moved to the present estimate), then, while the new plan's trajectory or currents moved
        away from that linearisation, again along the new one (at most :data:`RELINEARISE`
        more times)."""
        x = self.state.x
        x0, qd = np.asarray(x[:self.nx], dtype=float), float(x[self.nx])
        if self._traj is None:
            x_lin = np.repeat(x0[None, :], len(self._seg_h), axis=0)
        else:
            # the last plan's trajectory a period on, moved by what the estimate has seen since
            now = np.array([np.interp(self.dt, self._t_bound, self._traj[:, i])
                            for i in range(self.nx)])
            x_lin = self._lin_points(self._traj, self.dt) + (x0 - now)
        self.qp_iters = 0
        self.linearisations = 0
        u = self.u_plan
        for it in range(RELINEARISE + 1):
            u, z_all, s_all = self._solve(setpoint, x0, x_lin, qd)
            traj = z_all + s_all @ u
            moved_u = float(np.max(np.abs(u - self.u_plan)))
            self.u_plan = u
            if it == RELINEARISE:
                break
            new_lin = self._lin_points(traj, 0.0)
            moved_x = float(np.max(np.abs(new_lin - x_lin)))
            if moved_u < RELIN_TOL_A and moved_x < RELIN_TOL_K:
                break
            x_lin = new_lin
        self._traj = traj
        return u

    def _solve(self, setpoint: float, x0: np.ndarray, x_lin: np.ndarray, qd: float
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One QP on the LTV prediction along ``x_lin``; returns (u, Z, S) (see
        :meth:`_predict`)."""
        self.linearisations += 1
        z_all, s_all, _, ss0, s1 = self._predict(x0, x_lin, qd)
        ends = self._block_end
        gam = s_all[ends, 0, :]  # T_c at the block ends: y = y_free + gam·u
        y_free = z_all[ends, 0]
        w = self.h
        err = y_free - setpoint
        hmat = (gam.T * w) @ gam + self._dtd
        grad = gam.T @ (w * err)
        grad[0] -= self.rho * self.u_prev
        # terminal: model steady state with the last block's current holds the setpoint
        hmat[-1, -1] += self.terminal * s1 * s1
        grad[-1] += self.terminal * s1 * (ss0 - setpoint)
        lo, hi = -self.limit + self.offset, self.limit + self.offset
        u, iters = solve_box_qp(hmat, grad, lo, hi, self.u_plan)  # clips the warm start
        self.qp_iters += iters
        self.constraint_active = False
        if self.allowed_k is None:
            return u, z_all, s_all
        # predicted e at u = 0 and its sensitivity at every segment end
        a_mat, b = self._overshoot_rows(s_all[1:, 0, :], z_all[1:, 0] - setpoint,
                                        setpoint - float(x0[0]))
        if np.all(a_mat @ u <= b + 1e-9):
            self._lam = None
            return u, z_all, s_all  # the box-only optimum meets the constraint: the solution
        u, self._lam, iters = solve_soft_qp(hmat, grad, a_mat, b, OVERSHOOT_PENALTY, lo, hi,
                                            u, self._lam)
        self.qp_iters += iters
        self.constraint_active = True
        return u, z_all, s_all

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
        # warm start of the next cycle: the plan, re-anchored at the next period
        self.u_plan = u
        self.u_prev = float(u[0])
        self.u_cmd = min(self.limit, max(-self.limit, self.u_prev - self.offset))
        self.last = {"u_ff": 0.0, "u_fb": self.u_cmd, "alpha_ff": 0.0,
                     "qp_iters": float(self.qp_iters), "current_offset_a": self.offset,
                     "overshoot_constraint": float(self.constraint_active),
                     **self.state.diagnostics()}
        return self.u_cmd


def mpc_estimator(params: PlantParams | StateModel, kind: str = "ekf",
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
