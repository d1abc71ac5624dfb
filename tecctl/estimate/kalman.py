"""Kalman estimators of the hidden nodes over an identified model.

State ``x = [Tc, Tm, Th, q_dist]`` (°C, °C, °C, W) on the three-node model: the three node
temperatures and a slowly varying heat-load disturbance on the cold node (a random walk added to
the model's ``q_laser``), which removes the steady-state offset a wrong heat load or ambient
would leave. Measurement: ``Tc``. Input: the TEC current (A, positive heats the cold side) held
over the last period.

Any other model of the protocol (:class:`tecctl.plant.statemodel.StateModel`: a sensor-lagged
network, the data-driven LTI fallback) is filtered the same way with ``n_states + 1`` states:
its n states (state 0 measured) and the disturbance on its load input (W on a physical model,
an input offset in A on the LTI one). Per-node settings given for three nodes are extended to n
by repeating the last node's (``q_temp_k``) or the hidden nodes' (``p0_std``). The three-node
model keeps its float RK4 step (bit-identical to before); the others step ``rhs`` by RK4 with
enough substeps for their fastest mode.

Both filters share the model (one RK4 step of :func:`tecctl.plant.dynamics.make_rk4` per call,
on Python floats) and the noise model:

* measurement noise ``meas_std_k`` = 2 mK (the simulator's sensor; never zero);
* process noise as continuous white-noise intensities, ``Q = diag(q^2) * dt``:
  ``q_temp_k`` = (1e-3, 1e-3, 1e-3) K/sqrt(s) on the node temperatures (model error) and
  ``q_dist_w`` = 3e-3 W/sqrt(s) on the heat-load random walk;
* initial covariance ``P0 = diag(2 mK, 0.3 K, 0.3 K, 0.02 W)^2``;
* optionally (``q_boost`` > 1) innovation-adaptive process noise: the normalised innovation
  squared ``nis = y^2 / S`` is averaged with a time constant ``nis_tau_s`` (0.1 s) and the whole
  ``Q`` of the next step is scaled by ``clip((nis_avg / nis_gate)^2, 1, q_boost^2)``. A
  well-modelled plant in steady state has ``nis_avg`` ≈ 1, below the gate (4), so the filter
  keeps its small steady-state gain (little sensor noise reaches the loop); a model error that
  shows in a transient (another module's parameters, a heat-load step) drives the innovations
  far beyond their predicted spread, and within a few periods the filter follows the
  measurement and re-estimates the disturbance instead of trusting the wrong model. It is the
  T_c term that does the work (scaling only the disturbance term recovers much less).
  (Covariance matching in the sense of Mehra 1972, gated.)

``UkfEstimator`` is filterpy's :class:`UnscentedKalmanFilter` with :class:`MerweScaledSigmaPoints`
(filterpy pinned at 2.0.0; its UKF re-draws the sigma points after ``predict``). The sigma-point
propagation loops over plain floats and the cross-covariance is vectorised (filterpy loops with
``np.outer``), which is where its time goes. ``EkfEstimator`` is filterpy's
:class:`ExtendedKalmanFilter` with the state propagated by the same RK4 step and ``F`` the
finite-difference Jacobian of that step, re-linearised every step. After every predict and update
``P`` is symmetrised and floored by ``eps * I`` so it stays symmetric positive definite.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter, MerweScaledSigmaPoints, UnscentedKalmanFilter
from filterpy.kalman import unscented_transform as _ut

from tecctl.plant.dynamics import make_rk4
from tecctl.plant.params import PlantParams
from tecctl.plant.statemodel import StateModel, ThreeNodeModel, as_state_model
from tecctl.plant.states import rest_hidden

# the sensor's noise (shared/reference/plant.md), not a free constant; the process noises were
# set a priori with the filters, and benchmarks/tune_estimator.py checks them on tuning modules
# no report evaluates (benchmarks/reports/tune_estimator.md: the hybrids' q_dist within 2 % of
# the grid's best cost)
DEFAULT_MEAS_STD_K = 0.002
DEFAULT_Q_TEMP_K = (1e-3, 1e-3, 1e-3)  # K/sqrt(s)
DEFAULT_Q_DIST_W = 3e-3  # W/sqrt(s)
DEFAULT_P0_STD = (0.002, 0.3, 0.3, 0.02)
P_EPS = 1e-12  # floor added to P's diagonal after each step (K^2 / W^2)

Step4 = Callable[[float, float, float, float, float, float], tuple[float, float, float, float]]


def make_step4(p: PlantParams) -> Step4:
    """``f(tc, tm, th, qd, current, dt) -> (tc, tm, th, qd)``: one RK4 step of the plant
    (:func:`tecctl.plant.dynamics.make_rk4`) with the disturbance ``qd`` added to the heat load;
    the disturbance is a random walk, so it is carried unchanged."""
    rk4 = make_rk4(p)
    q0, ta = float(p.q_laser), float(p.t_amb)

    def f(tc: float, tm: float, th: float, qd: float, i: float, dt: float
          ) -> tuple[float, float, float, float]:
        return (*rk4(tc, tm, th, i, q0 + qd, ta, dt), qd)

    return f


Step = Callable[[np.ndarray, float, float], np.ndarray]


def make_model_step(model: StateModel) -> Step:
    """``f(x, current, dt) -> x``: RK4 over ``model.rhs`` for the state ``x`` of shape
    (n_states + 1,) (the disturbance last, added to the load input and carried unchanged), with
    substeps so that each is within RK4's accuracy on the fastest mode at rest."""
    n = model.n_states
    q0, ta = float(model.q_laser), float(model.t_amb)
    x0 = model.start_state(ta, 0.0)
    eps = 1e-5
    jac = np.empty((n, n))
    for k in range(n):
        d = np.zeros(n)
        d[k] = eps
        jac[:, k] = (model.rhs(x0 + d, 0.0, q0, ta) - model.rhs(x0 - d, 0.0, q0, ta)) / (2 * eps)
    with np.errstate(all="ignore"):
        rate = float(np.max(np.abs(np.linalg.eigvals(jac)), initial=0.0))
    rate = rate if math.isfinite(rate) else 1e3
    rhs = model.rhs

    def f(x: np.ndarray, i: float, dt: float) -> np.ndarray:
        z = np.asarray(x[:n], dtype=float)
        q = q0 + float(x[n])
        m = max(1, math.ceil(dt * rate / 0.5))  # h·|λ| <= 0.5
        h = dt / m
        for _ in range(m):
            k1 = rhs(z, i, q, ta)
            k2 = rhs(z + 0.5 * h * k1, i, q, ta)
            k3 = rhs(z + 0.5 * h * k2, i, q, ta)
            k4 = rhs(z + h * k3, i, q, ta)
            z = z + (h / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)
        return np.array([*z, x[n]])

    return f


def _per_state(values: tuple[float, ...], n: int, keep_last: bool) -> tuple[float, ...]:
    """Settings given for the three-node layout, sized to ``n`` nodes: the node values (the
    last one repeated or cut), then the disturbance's when ``keep_last``."""
    nodes, tail = (values[:-1], values[-1:]) if keep_last else (values, ())
    if len(nodes) >= n:
        return (*nodes[:n], *tail)
    return (*nodes, *([nodes[-1]] * (n - len(nodes))), *tail)


def _sym_pd(p: np.ndarray) -> np.ndarray:
    p = 0.5 * (p + p.T)
    p[np.diag_indices_from(p)] += P_EPS
    return p


class _Estimator:
    """Shared configuration and bookkeeping of the two filters."""

    kind = "base"

    def __init__(self, params: PlantParams | StateModel, meas_std_k: float = DEFAULT_MEAS_STD_K,
                 q_temp_k: tuple[float, ...] = DEFAULT_Q_TEMP_K,
                 q_dist_w: float = DEFAULT_Q_DIST_W,
                 p0_std: tuple[float, ...] = DEFAULT_P0_STD,
                 q_boost: float = 1.0, nis_gate: float = 4.0,
                 nis_tau_s: float = 0.1) -> None:
        if meas_std_k <= 0:
            raise ValueError("meas_std_k must be > 0 (R = 0 makes the filter singular)")
        if q_boost < 1.0 or nis_gate <= 0 or nis_tau_s <= 0:
            raise ValueError("q_boost must be >= 1, nis_gate and nis_tau_s > 0")
        self.q_boost = float(q_boost)
        self.nis_gate = float(nis_gate)
        self.nis_tau_s = float(nis_tau_s)
        self.nis_avg = 1.0
        self.q_scale = 1.0
        self.params = params
        self.model = as_state_model(params)
        #: the three-node layout on floats (the path before the protocol, bit-identical)
        self.three_node = isinstance(self.model, ThreeNodeModel)
        n = self.model.n_states
        self.dim = n + 1
        self.meas_std_k = float(meas_std_k)
        self.q_psd = np.array([*_per_state(tuple(q_temp_k), n, False), q_dist_w],
                              dtype=float) ** 2
        self.p0 = np.diag(np.asarray(_per_state(tuple(p0_std), n, True), dtype=float) ** 2)
        if self.three_node:
            assert isinstance(self.model, ThreeNodeModel)
            step4 = make_step4(self.model.params)
            self._f = step4

            def fx3(x: np.ndarray, i: float, dt: float) -> np.ndarray:
                tc, tm, th, qd = x.tolist()
                return np.array(step4(tc, tm, th, qd, i, dt))

            self._fx_model: Step = fx3
        else:
            self._fx_model = make_model_step(self.model)
        self._R = np.array([[self.meas_std_k**2]])

    def config(self) -> dict[str, Any]:
        """The estimator's settings (JSON-serialisable)."""
        q = np.sqrt(self.q_psd)
        return {"kind": self.kind, "meas_std_k": self.meas_std_k,
                "model": self.model.structure,
                "q_temp_k_per_sqrt_s": [float(v) for v in q[:-1]],
                "q_dist_w_per_sqrt_s": float(q[-1]),
                "q_boost": self.q_boost, "nis_gate": self.nis_gate,
                "nis_tau_s": self.nis_tau_s,
                "p0_std": [float(v) for v in np.sqrt(np.diag(self.p0))]}

    def _q(self, dt: float) -> np.ndarray:
        """Process-noise covariance of the next step (scaled by the adaptation)."""
        q = self.q_psd * dt
        if self.q_scale != 1.0:
            q *= self.q_scale
        return np.diag(q)

    def _adapt(self, innovation: float, innovation_var: float, dt: float) -> None:
        """Update the averaged NIS and the process-noise scale used by the next step."""
        if self.q_boost == 1.0:  # a fixed Q
            return
        self.nis_avg += (dt / (self.nis_tau_s + dt)) * (
            innovation * innovation / innovation_var - self.nis_avg)
        ratio = self.nis_avg / self.nis_gate
        self.q_scale = min(max(ratio * ratio, 1.0), self.q_boost**2)

    def _restart_adaptation(self) -> None:
        self.nis_avg, self.q_scale = 1.0, 1.0

    def _x0(self, tc: float, tm: float | None, th: float | None, q_dist: float,
            current: float = 0.0) -> np.ndarray:
        """The start state: on the three-node model (Tc, Tm, Th, q_dist) with the hidden nodes
        at rest unless given; on another model its :meth:`~StateModel.start_state` at ``tc``
        held by ``current``."""
        if not self.three_node:
            return np.array([*self.model.start_state(tc, current), q_dist])
        assert isinstance(self.model, ThreeNodeModel)
        rm, rh = rest_hidden(self.model.params, tc)
        return np.array([tc, rm if tm is None else tm, rh if th is None else th, q_dist])

    # interface implemented by the subclasses
    @property
    def x(self) -> np.ndarray:
        """Posterior state (dim,): [Tc, Tm, Th, q_dist] on the three-node model, the model's
        n states then q_dist on another."""
        raise NotImplementedError

    @property
    def P(self) -> np.ndarray:
        """Posterior covariance (dim x dim)."""
        raise NotImplementedError

    def reset(self, tc: float, tm: float | None = None, th: float | None = None,
              q_dist: float = 0.0, current: float = 0.0) -> None:
        raise NotImplementedError

    def step(self, tc_meas: float, current: float, dt: float) -> np.ndarray:
        raise NotImplementedError

    @property
    def tc(self) -> float:
        """Filtered cold-side temperature (°C)."""
        return float(self.x[0])

    @property
    def tm(self) -> float:
        return float(self.x[1])

    @property
    def th(self) -> float:
        return float(self.x[2])

    @property
    def q_dist(self) -> float:
        """Estimated heat-load disturbance (W) on top of the model's ``q_laser``."""
        return float(self.x[-1])


class UkfEstimator(_Estimator):
    """Unscented Kalman filter (filterpy, Merwe scaled sigma points) over the three-node model.

    ``alpha, beta, kappa`` are the Merwe parameters (defaults 0.5, 2, 0: the model is only
    mildly nonlinear, so spread matters little; a moderate ``alpha`` keeps the weights tame).
    """

    kind = "ukf"

    def __init__(self, params: PlantParams | StateModel, meas_std_k: float = DEFAULT_MEAS_STD_K,
                 q_temp_k: tuple[float, ...] = DEFAULT_Q_TEMP_K,
                 q_dist_w: float = DEFAULT_Q_DIST_W,
                 p0_std: tuple[float, ...] = DEFAULT_P0_STD,
                 alpha: float = 0.5, beta: float = 2.0, kappa: float = 0.0,
                 **adaptive: float) -> None:
        super().__init__(params, meas_std_k, q_temp_k, q_dist_w, p0_std, **adaptive)
        pts = MerweScaledSigmaPoints(self.dim, alpha=alpha, beta=beta, kappa=kappa)
        self.ukf = _FastUKF(dim_x=self.dim, dim_z=1, dt=0.01, hx=_hx, fx=self._fx, points=pts)
        self.ukf.R = self._R
        self.reset(float(self.model.t_amb))

    def _fx(self, s: np.ndarray, dt: float, current: float = 0.0) -> np.ndarray:
        return self._fx_model(s, current, dt)

    @property
    def x(self) -> np.ndarray:
        return self.ukf.x

    @property
    def P(self) -> np.ndarray:
        return self.ukf.P

    def reset(self, tc: float, tm: float | None = None, th: float | None = None,
              q_dist: float = 0.0, current: float = 0.0) -> None:
        """Start at ``tc`` with the hidden nodes at rest given it unless given."""
        self.ukf.x = self._x0(tc, tm, th, q_dist, current)
        self.ukf.P = self.p0.copy()
        self._restart_adaptation()

    def step(self, tc_meas: float, current: float, dt: float) -> np.ndarray:
        u = self.ukf
        u.Q = self._q(dt)
        u.predict(dt=dt, UT=_ut_sym, current=current)
        u.update(np.array([tc_meas]), UT=_ut_sym)
        u.P = _sym_pd(u.P)
        self._adapt(float(u.y[0]), float(u.S[0, 0]), dt)
        return u.x.copy()


def _hx(s: np.ndarray) -> np.ndarray:
    return s[:1]


def _ut_sym(sigmas: np.ndarray, wm: np.ndarray, wc: np.ndarray, noise_cov: Any = None,
            mean_fn: Any = None, residual_fn: Any = None) -> tuple[np.ndarray, np.ndarray]:
    """filterpy's unscented transform, with the covariance symmetrised and floored."""
    x, p = _ut(sigmas, wm, wc, noise_cov, mean_fn, residual_fn)
    return x, _sym_pd(np.atleast_2d(p))


class _FastUKF(UnscentedKalmanFilter):
    """filterpy's UKF with a faster sigma-point loop and a vectorised cross-covariance."""

    def compute_process_sigmas(self, dt: float, fx: Any = None, **fx_args: Any) -> None:
        fx = self.fx if fx is None else fx
        sigmas = self.points_fn.sigma_points(self.x, self.P)
        self.sigmas_f = np.array([fx(s, dt, **fx_args) for s in sigmas])

    def cross_variance(self, x: np.ndarray, z: np.ndarray, sigmas_f: np.ndarray,
                       sigmas_h: np.ndarray) -> np.ndarray:
        dx = sigmas_f - x
        dz = sigmas_h - z
        return np.asarray((dx * self.Wc[:, None]).T @ dz)


class EkfEstimator(_Estimator):
    """Extended Kalman filter (filterpy) re-linearised every step: the state is propagated by the
    RK4 step and ``F`` is its forward-difference Jacobian at the prior state."""

    kind = "ekf"

    def __init__(self, params: PlantParams | StateModel, meas_std_k: float = DEFAULT_MEAS_STD_K,
                 q_temp_k: tuple[float, ...] = DEFAULT_Q_TEMP_K,
                 q_dist_w: float = DEFAULT_Q_DIST_W,
                 p0_std: tuple[float, ...] = DEFAULT_P0_STD,
                 fd_step: float = 1e-3, **adaptive: float) -> None:
        super().__init__(params, meas_std_k, q_temp_k, q_dist_w, p0_std, **adaptive)
        self.ekf = ExtendedKalmanFilter(dim_x=self.dim, dim_z=1)
        self.ekf.R = self._R
        self._H = np.eye(1, self.dim)
        self.fd_step = fd_step
        self.reset(float(self.model.t_amb))

    @property
    def x(self) -> np.ndarray:
        return np.asarray(self.ekf.x)

    @property
    def P(self) -> np.ndarray:
        return np.asarray(self.ekf.P)

    def reset(self, tc: float, tm: float | None = None, th: float | None = None,
              q_dist: float = 0.0, current: float = 0.0) -> None:
        self.ekf.x = self._x0(tc, tm, th, q_dist, current)
        self.ekf.P = self.p0.copy()
        self._restart_adaptation()

    def _linearise(self, x: list[float], current: float, dt: float
                   ) -> tuple[Any, np.ndarray]:
        if not self.three_node:
            return self._linearise_model(np.array(x), current, dt)
        f, e = self._f, self.fd_step
        x1 = f(x[0], x[1], x[2], x[3], current, dt)
        jac = np.empty((4, 4))
        for k in range(4):
            xp = list(x)
            xp[k] += e
            fk = f(xp[0], xp[1], xp[2], xp[3], current, dt)
            jac[:, k] = [(fk[j] - x1[j]) / e for j in range(4)]
        return x1, jac

    def _linearise_model(self, x: np.ndarray, current: float, dt: float
                         ) -> tuple[np.ndarray, np.ndarray]:
        f, e = self._fx_model, self.fd_step
        x1 = f(x, current, dt)
        jac = np.empty((self.dim, self.dim))
        for k in range(self.dim):
            xp = x.copy()
            xp[k] += e
            jac[:, k] = (f(xp, current, dt) - x1) / e
        return x1, jac

    def step(self, tc_meas: float, current: float, dt: float) -> np.ndarray:
        k = self.ekf
        x1, jac = self._linearise(k.x.tolist(), current, dt)
        k.F = jac
        k.Q = self._q(dt)
        k.x = np.array(x1)
        k.P = _sym_pd(jac @ k.P @ jac.T + k.Q)
        k.x_prior, k.P_prior = k.x.copy(), k.P.copy()
        h = self._H
        k.update(np.array([tc_meas]), lambda _x: h, _hx)
        k.P = _sym_pd(k.P)
        self._adapt(float(k.y[0]), float(k.S[0, 0]), dt)
        return np.asarray(k.x).copy()


def make_estimator(kind: str, params: PlantParams | StateModel, **kw: Any
                   ) -> UkfEstimator | EkfEstimator:
    """``kind`` "ukf" or "ekf"."""
    if kind == "ukf":
        return UkfEstimator(params, **kw)
    if kind == "ekf":
        return EkfEstimator(params, **kw)
    raise ValueError(f"unknown estimator {kind!r}; choose ukf or ekf")


@dataclass
class EstimationRun:
    """Estimates over one trajectory; RMSEs (mK) against truth where it was given."""

    x: np.ndarray  # (n, dim) posterior states; row 0 the initial state
    rmse_mk: dict[str, float]
    min_eig_p: float  # smallest eigenvalue of P seen (stays > 0)
    max_asym_p: float  # largest |P - P^T| seen


def run_estimator(est: UkfEstimator | EkfEstimator, tc_meas: np.ndarray, current: np.ndarray,
                  dt: float, truth: dict[str, np.ndarray] | None = None, reset: bool = True,
                  skip_s: float = 0.0) -> EstimationRun:
    """Run ``est`` over a trajectory sampled every ``dt``: ``current[k]`` is held from sample k to
    k+1 (the log convention). ``truth`` may hold ``tc``, ``tm``, ``th`` arrays (°C) and ``q``
    (W, compared with the model's q_laser + q_dist); RMSEs skip the first ``skip_s`` seconds."""
    n = len(tc_meas)
    if reset:
        est.reset(float(tc_meas[0]))
    xs = np.empty((n, est.dim))
    xs[0] = est.x
    min_eig, max_asym = math.inf, 0.0
    for k in range(1, n):
        xs[k] = est.step(float(tc_meas[k]), float(current[k - 1]), dt)
        p = est.P
        max_asym = max(max_asym, float(np.max(np.abs(p - p.T))))
        if k % 10 == 0 or k == n - 1:
            min_eig = min(min_eig, float(np.linalg.eigvalsh(p)[0]))
    rmse: dict[str, float] = {}
    if truth:
        k0 = min(n - 1, round(skip_s / dt))
        cols = {"tc": 0, "tm": 1, "th": 2}
        for name, col in cols.items():
            if name in truth:
                err = xs[k0:, col] - np.asarray(truth[name])[k0:]
                rmse[name] = float(1e3 * np.sqrt(np.mean(err**2)))
        if "q" in truth:
            err = xs[k0:, -1] + est.model.q_laser - np.asarray(truth["q"])[k0:]
            rmse["q_mw"] = float(1e3 * np.sqrt(np.mean(err**2)))
    return EstimationRun(x=xs, rmse_mk=rmse, min_eig_p=min_eig, max_asym_p=max_asym)


def evaluate_on_log(log: Any, params: PlantParams, kind: str = "ukf", runs: list[int] | None = None,
                    skip_s: float = 0.0, **kw: Any) -> dict[str, Any]:
    """Run an estimator over each run of a sweep log (reset at each run start) and report the
    RMSE (mK) of Tc, Tm, Th against the simulator's truth, pooled over the runs."""
    all_runs = log.runs()
    idx = list(range(len(all_runs))) if runs is None else runs
    est = make_estimator(kind, params, **kw)
    sq: dict[str, float] = {}
    n_tot = 0
    per_run = []
    for k in idx:
        r = all_runs[k]
        truth = ({"tc": r["sim_tc_c"], "tm": r["sim_tm_c"], "th": r["sim_th_c"]}
                 if "sim_tm_c" in r else None)
        res = run_estimator(est, r["tc_c"], r["i_set_a"], log.period, truth, skip_s=skip_s)
        n = len(r["tc_c"]) - min(len(r["tc_c"]) - 1, round(skip_s / log.period))
        for key, v in res.rmse_mk.items():
            sq[key] = sq.get(key, 0.0) + v * v * n
        n_tot += n
        per_run.append({"run": k, **res.rmse_mk})
    pooled = {key: math.sqrt(v / n_tot) for key, v in sq.items()} if n_tot else {}
    return {"kind": kind, "rmse_mk": pooled, "runs": per_run, "config": est.config()}
