"""The three-node TEC plant (paper section 3.1.2) with physically consistent signs.

With I > 0 heating the cold side (see :mod:`tecctl.plant.params`), junction node j ("c" or "m"):

    C_c dT_c/dt = Q_laser + G_cm (T_m - T_c) + G_ch (T_h - T_c) + G_ca (T_a - T_c)   [+ P_j if j = c]
    C_m dT_m/dt = G_cm (T_c - T_m) + G_mh (T_h - T_m)                                 [+ P_j if j = m]
    C_h dT_h/dt = G_mh (T_m - T_h) + G_ch (T_c - T_h) + G_ha (T_a - T_h)
                  - alpha(T_h) I T_h + 1/2 I^2 R(T_h)
    P_j = alpha(T_j) I T_j + 1/2 I^2 R(T_j)            (T in kelvin in the Peltier terms)

Peltier pumps alpha I T from the hot junction to the cold one (reversed for I < 0), Joule heat is
split between the two faces, and with alpha, R constant the stored + rejected power equals the
electrical power V·I exactly (tested). The right-hand side is plain arithmetic, so one code path
serves Python floats (one module, fastest) and numpy arrays (many modules at once).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from tecctl.plant.params import KELVIN, T_REF_K, PlantParams

Rhs = Callable[[Any, Any, Any, Any, Any, Any], tuple[Any, Any, Any]]


def make_rhs(p: PlantParams) -> Rhs:
    """Return ``rhs(tc, tm, th, current, q_laser, t_amb) -> (dtc, dtm, dth)`` in K/s.

    Works elementwise on floats or equally shaped arrays. Parameters are bound as locals because
    this runs ~10^6 times per calibration sweep.
    """
    icc, icm, ich = 1.0 / p.c_c, 1.0 / p.c_m, 1.0 / p.c_h
    g_cm, g_mh, g_ch, g_ha, g_ca = p.g_cm, p.g_mh, p.g_ch, p.g_ha, p.g_ca
    a0, ak1, ak2 = p.alpha_ref, p.alpha_k1, p.alpha_k2
    r0, rk1, rk2 = p.r_ref, p.r_k1, p.r_k2
    off = KELVIN - T_REF_K
    cold_on_c = p.junction == "c"

    def rhs(tc: Any, tm: Any, th: Any, i: Any, q: Any, ta: Any) -> tuple[Any, Any, Any]:
        tj = tc if cold_on_c else tm
        xj = tj + off
        xh = th + off
        i2h = 0.5 * i * i
        p_cold = a0 * (1.0 + ak1 * xj + ak2 * xj * xj) * i * (tj + KELVIN) + i2h * r0 * (
            1.0 + rk1 * xj + rk2 * xj * xj)
        p_hot = -a0 * (1.0 + ak1 * xh + ak2 * xh * xh) * i * (th + KELVIN) + i2h * r0 * (
            1.0 + rk1 * xh + rk2 * xh * xh)
        f_cm = g_cm * (tm - tc)
        f_mh = g_mh * (th - tm)
        f_ch = g_ch * (th - tc)
        qc = q + f_cm + f_ch + g_ca * (ta - tc)
        qm = f_mh - f_cm
        if cold_on_c:
            qc = qc + p_cold
        else:
            qm = qm + p_cold
        qh = p_hot - f_mh - f_ch + g_ha * (ta - th)
        return qc * icc, qm * icm, qh * ich

    return rhs


def make_stepper(p: PlantParams, dt: float, substeps: int = 1
                 ) -> Callable[[Any, Any, Any, Any, Any, Any], tuple[Any, Any, Any]]:
    """Return ``step(tc, tm, th, current, q_laser, t_amb)`` advancing the state by ``dt`` seconds
    with ``substeps`` classical RK4 steps (zero-order hold on the inputs).

    One RK4 step per 10 ms period is the default: the fastest time constant of either preset is
    ≈ 0.09 s, so h/τ ≈ 0.1 and the error against ``solve_ivp`` is ~1e-7 K (tested), four orders
    below the 2 mK sensor noise — sub-stepping would only halve the speed."""
    rhs = make_rhs(p)
    h = dt / substeps
    h2 = 0.5 * h
    h6 = h / 6.0

    def step(tc: Any, tm: Any, th: Any, i: Any, q: Any, ta: Any) -> tuple[Any, Any, Any]:
        for _ in range(substeps):
            k1c, k1m, k1h = rhs(tc, tm, th, i, q, ta)
            k2c, k2m, k2h = rhs(tc + h2 * k1c, tm + h2 * k1m, th + h2 * k1h, i, q, ta)
            k3c, k3m, k3h = rhs(tc + h2 * k2c, tm + h2 * k2m, th + h2 * k2h, i, q, ta)
            k4c, k4m, k4h = rhs(tc + h * k3c, tm + h * k3m, th + h * k3h, i, q, ta)
            tc = tc + h6 * (k1c + 2.0 * (k2c + k3c) + k4c)
            tm = tm + h6 * (k1m + 2.0 * (k2m + k3m) + k4m)
            th = th + h6 * (k1h + 2.0 * (k2h + k3h) + k4h)
        return tc, tm, th

    return step


def _newton(f: Callable[[np.ndarray], np.ndarray], x0: np.ndarray, tol: float = 1e-11,
            max_iter: int = 60) -> np.ndarray:
    """Damped Newton with a finite-difference Jacobian (the balances are smooth and mildly
    nonlinear, so a handful of iterations suffice)."""
    x = np.asarray(x0, dtype=float).copy()
    for _ in range(max_iter):
        fx = f(x)
        if np.max(np.abs(fx)) < tol:
            return x
        jac = np.empty((len(x), len(x)))
        for k in range(len(x)):
            d = np.zeros(len(x))
            d[k] = 1e-6
            jac[:, k] = (f(x + d) - fx) / 1e-6
        dx = np.linalg.solve(jac, -fx)
        x = x + np.clip(dx, -50.0, 50.0)
    raise RuntimeError("steady state did not converge (the current may be beyond the module's range)")


def steady_state(p: PlantParams, current: float, q_laser: float | None = None,
                 t_amb: float | None = None) -> tuple[float, float, float]:
    """Equilibrium (T_c, T_m, T_h) in °C for a constant current, by a Newton solve."""
    rhs = make_rhs(p)
    q = p.q_laser if q_laser is None else q_laser
    ta = p.t_amb if t_amb is None else t_amb

    def f(x: np.ndarray) -> np.ndarray:
        d = rhs(float(x[0]), float(x[1]), float(x[2]), current, q, ta)
        return np.array([d[0] * p.c_c, d[1] * p.c_m, d[2] * p.c_h])

    sol = _newton(f, np.array([ta, ta, ta]))
    return float(sol[0]), float(sol[1]), float(sol[2])


def holding_current(p: PlantParams, t_cold: float, q_laser: float | None = None,
                    t_amb: float | None = None) -> float:
    """The constant current that holds the cold node at ``t_cold`` °C in steady state."""
    from scipy.optimize import brentq

    return float(brentq(lambda i: steady_state(p, i, q_laser, t_amb)[0] - t_cold, -1.5, 0.5,
                        xtol=1e-9))


def time_constants(p: PlantParams, current: float = 0.0) -> np.ndarray:
    """Time constants (s) of the plant linearised at the steady state of ``current``, ascending."""
    rhs = make_rhs(p)
    x0 = np.array(steady_state(p, current))
    eps = 1e-5
    jac = np.zeros((3, 3))
    for k in range(3):
        d = np.zeros(3)
        d[k] = eps
        xp, xm = x0 + d, x0 - d
        fp = np.array(rhs(xp[0], xp[1], xp[2], current, p.q_laser, p.t_amb))
        fm = np.array(rhs(xm[0], xm[1], xm[2], current, p.q_laser, p.t_amb))
        jac[:, k] = (fp - fm) / (2 * eps)
    ev = np.linalg.eigvals(jac)
    return np.sort(-1.0 / ev.real)


@dataclass
class PlantState:
    """True node temperatures (°C) of one simulated module."""

    tc: float
    tm: float
    th: float


class ThreeNodePlant:
    """One module stepped at a fixed period, the physics behind the ``sim`` driver and emulators.

    ``dt`` is the integration period (10 ms by default, the control period); ``step(current, dt)``
    may be called with any multiple of it.
    """

    def __init__(self, params: PlantParams, dt: float = 0.01, substeps: int = 1,
                 state: PlantState | None = None) -> None:
        self.params = params
        self.dt = dt
        self._step = make_stepper(params, dt, substeps)
        self._rhs = make_rhs(params)
        self.q_laser = params.q_laser
        self.t_amb = params.t_amb
        if state is None:
            tc, tm, th = steady_state(params, 0.0)
            state = PlantState(tc, tm, th)
        self.state = state
        self.time = 0.0

    def reset(self, tc: float, current: float = 0.0) -> None:
        """Put the module at rest with its cold side at ``tc`` °C: the hidden nodes take the values
        they would have in a steady state with that cold side (heated or cooled by ``current``
        through a fictitious load so that it is consistent)."""
        # Equilibrium of the hidden nodes given Tc pinned: solve the m and h balances only.
        def f(x: np.ndarray) -> np.ndarray:
            d = self._rhs(tc, float(x[0]), float(x[1]), current, self.q_laser, self.t_amb)
            return np.array([d[1] * self.params.c_m, d[2] * self.params.c_h])

        tm, th = _newton(f, np.array([tc, self.t_amb]))
        self.state = PlantState(tc, float(tm), float(th))
        self.time = 0.0

    def derivative(self, current: float) -> float:
        """True dT_c/dt (K/s) at the present state."""
        s = self.state
        return float(self._rhs(s.tc, s.tm, s.th, current, self.q_laser, self.t_amb)[0])

    def step(self, current: float, duration: float | None = None) -> PlantState:
        n = 1 if duration is None else max(1, round(duration / self.dt))
        s = self.state
        tc, tm, th = s.tc, s.tm, s.th
        step, q, ta = self._step, self.q_laser, self.t_amb
        for _ in range(n):
            tc, tm, th = step(tc, tm, th, current, q, ta)
        self.state = PlantState(tc, tm, th)
        self.time += n * self.dt
        return self.state


def make_batch_stepper(p: PlantParams, dt: float, substeps: int = 1
                       ) -> Callable[[np.ndarray, Any, Any, Any], np.ndarray]:
    """Return ``step(x, current, q_laser, t_amb) -> x_new`` for a batch whose parameters are arrays
    of shape (n,) (or floats), with the state ``x`` of shape (3, n) in °C (rows T_c, T_m, T_h).

    The same RK4 as :func:`make_stepper`, rewritten for few, large numpy operations (a batch of a
    hundred modules is dominated by per-call overhead, not arithmetic): with the current held over
    the step, every node's right-hand side is ``M·x + b + c2·x² + c3·x³`` in ``x = T_K − T_REF_K``,
    where ``M`` (the conductances, plus the Peltier/Joule terms linear in x) and ``b, c2, c3`` are
    computed once per step. Agrees with :func:`make_stepper` to rounding.
    """

    def arr(v: Any) -> np.ndarray:
        return np.asarray(v, dtype=float)

    icc, icm, ich = 1.0 / arr(p.c_c), 1.0 / arr(p.c_m), 1.0 / arr(p.c_h)
    g_cm, g_mh, g_ch, g_ha, g_ca = (arr(v) for v in (p.g_cm, p.g_mh, p.g_ch, p.g_ha, p.g_ca))
    shape = np.broadcast_shapes(*(a.shape for a in (icc, icm, ich, g_cm, g_mh, g_ch, g_ha, g_ca,
                                                    arr(p.alpha_ref), arr(p.r_ref))))

    def rows(*vals: np.ndarray) -> np.ndarray:
        return np.stack([np.broadcast_to(v, shape) for v in vals])

    inv_c = rows(icc, icm, ich)
    # conduction, divided by the node capacitances: mat[k, l] multiplies node l in node k's balance
    mat = np.stack([rows(-(g_cm + g_ch + g_ca) * icc, g_cm * icc, g_ch * icc),
                    rows(g_cm * icm, -(g_cm + g_mh) * icm, g_mh * icm),
                    rows(g_ch * ich, g_mh * ich, -(g_mh + g_ch + g_ha) * ich)])
    amb = rows(g_ca * icc, np.zeros(shape), g_ha * ich)  # times the ambient, in x
    # alpha(x)·T_K = alpha_ref·(1 + k1 x + k2 x²)(x + T_REF_K), a cubic in x; R(x) a quadratic
    k1, k2 = arr(p.alpha_k1), arr(p.alpha_k2)
    seebeck = [T_REF_K + 0.0 * k1, 1.0 + T_REF_K * k1, k1 + T_REF_K * k2, k2]
    r0 = arr(p.r_ref)
    ohm = [r0, r0 * arr(p.r_k1), r0 * arr(p.r_k2)]
    j = 0 if p.junction == "c" else 1
    sign = np.zeros((3, *shape))  # Peltier heat: + on the cold junction, - on the hot one
    sign[j], sign[2] = 1.0, -1.0
    faces = np.zeros((3, *shape))  # Joule heat: half on each face
    faces[j], faces[2] = 0.5, 0.5
    a0 = arr(p.alpha_ref)
    pel = [sign * a0 * c * inv_c for c in seebeck]  # times I
    jou = [faces * c * inv_c for c in ohm]  # times I²
    off = KELVIN - T_REF_K
    diag = np.arange(3)
    h = dt / substeps
    h2 = 0.5 * h
    h6 = h / 6.0
    einsum = np.einsum

    def step(x_c: np.ndarray, i: Any, q: Any, ta: Any) -> np.ndarray:
        i2 = i * i
        m = mat.copy()
        m[diag, diag] += pel[1] * i + jou[1] * i2
        b = amb * (ta + off) + pel[0] * i + jou[0] * i2
        b[0] += q * icc
        c2 = pel[2] * i + jou[2] * i2
        c3 = pel[3] * i

        def rhs(x: np.ndarray) -> np.ndarray:
            r = einsum("kln,ln->kn", m, x)
            r += b
            t = c3 * x
            t += c2
            t *= x
            t *= x
            r += t
            return r

        x = x_c + off
        for _ in range(substeps):
            k1 = rhs(x)
            k2 = rhs(x + h2 * k1)
            k3 = rhs(x + h2 * k2)
            k4 = rhs(x + h * k3)
            k2 += k3
            k2 *= 2.0
            k2 += k1
            k2 += k4
            k2 *= h6
            x = x + k2
        return x - off

    return step


class PlantBatch:
    """Many modules at once: every state and parameter is an array of shape (n_modules,).

    The state lives in one array of shape (3, n_modules) (rows T_c, T_m, T_h, °C); ``tc``, ``tm``
    and ``th`` are views of it, replaced (never written in place) by every step.
    """

    def __init__(self, params: list[PlantParams], dt: float = 0.01, substeps: int = 1) -> None:
        if not params:
            raise ValueError("PlantBatch needs at least one module")
        junctions = {p.junction for p in params}
        if len(junctions) != 1:
            raise ValueError("all modules of a batch must share the junction topology")
        stacked = {k: np.array([getattr(p, k) for p in params], dtype=float)
                   for k in params[0].to_dict() if k != "junction"}
        self.params = PlantParams(**stacked, junction=params[0].junction)  # type: ignore[arg-type]
        self.n = len(params)
        self.dt = dt
        self._step = make_batch_stepper(self.params, dt, substeps)
        self.q_laser = np.asarray(self.params.q_laser, dtype=float)
        self.t_amb = np.asarray(self.params.t_amb, dtype=float)
        self.x = np.array([steady_state(p, 0.0) for p in params], dtype=float).T.copy()

    def _set_row(self, k: int, value: Any) -> None:
        x = self.x.copy()
        x[k] = value
        self.x = x

    @property
    def tc(self) -> np.ndarray:
        return self.x[0]

    @tc.setter
    def tc(self, value: Any) -> None:
        self._set_row(0, value)

    @property
    def tm(self) -> np.ndarray:
        return self.x[1]

    @tm.setter
    def tm(self, value: Any) -> None:
        self._set_row(1, value)

    @property
    def th(self) -> np.ndarray:
        return self.x[2]

    @th.setter
    def th(self, value: Any) -> None:
        self._set_row(2, value)

    def step(self, current: np.ndarray | float, n: int = 1) -> np.ndarray:
        """Advance ``n`` periods under ``current`` (A, shape (n_modules,) or scalar); returns T_c."""
        x, step, q, ta = self.x, self._step, self.q_laser, self.t_amb
        for _ in range(n):
            x = step(x, current, q, ta)
        self.x = x
        return x[0]
