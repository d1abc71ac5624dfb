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
from typing import Any

import numpy as np

from tecctl.plant.params import KELVIN, T_REF_K, PlantParams

Rhs = Callable[[Any, Any, Any, Any, Any, Any], tuple[Any, Any, Any]]
Rk4Step = Callable[[Any, Any, Any, Any, Any, Any, float], tuple[Any, Any, Any]]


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


def make_rk4(p: PlantParams) -> Rk4Step:
    """Return ``rk4(tc, tm, th, current, q_laser, t_amb, h) -> (tc, tm, th)``: one classical RK4
    step of ``h`` seconds with the inputs held (zero-order hold). The one integrator of the plant:
    the fixed-period stepper below, the simulator and the Kalman filters' prediction all use it."""
    rhs = make_rhs(p)

    def rk4(tc: Any, tm: Any, th: Any, i: Any, q: Any, ta: Any, h: float
            ) -> tuple[Any, Any, Any]:
        h2 = 0.5 * h
        k1c, k1m, k1h = rhs(tc, tm, th, i, q, ta)
        k2c, k2m, k2h = rhs(tc + h2 * k1c, tm + h2 * k1m, th + h2 * k1h, i, q, ta)
        k3c, k3m, k3h = rhs(tc + h2 * k2c, tm + h2 * k2m, th + h2 * k2h, i, q, ta)
        k4c, k4m, k4h = rhs(tc + h * k3c, tm + h * k3m, th + h * k3h, i, q, ta)
        h6 = h / 6.0
        return (tc + h6 * (k1c + 2.0 * (k2c + k3c) + k4c),
                tm + h6 * (k1m + 2.0 * (k2m + k3m) + k4m),
                th + h6 * (k1h + 2.0 * (k2h + k3h) + k4h))

    return rk4


def make_stepper(p: PlantParams, dt: float, substeps: int = 1
                 ) -> Callable[[Any, Any, Any, Any, Any, Any], tuple[Any, Any, Any]]:
    """Return ``step(tc, tm, th, current, q_laser, t_amb)`` advancing the state by ``dt`` seconds
    with ``substeps`` classical RK4 steps (:func:`make_rk4`, zero-order hold on the inputs).

    One RK4 step per 10 ms period is the default: the fastest time constant of either preset is
    ≈ 0.09 s, so h/τ ≈ 0.1 and the error against ``solve_ivp`` is ~1e-7 K (tested), four orders
    below the 2 mK sensor noise — sub-stepping would only halve the speed."""
    rk4 = make_rk4(p)
    h = dt / substeps

    def step(tc: Any, tm: Any, th: Any, i: Any, q: Any, ta: Any) -> tuple[Any, Any, Any]:
        for _ in range(substeps):
            tc, tm, th = rk4(tc, tm, th, i, q, ta, h)
        return tc, tm, th

    return step


def make_batch_stepper(p: PlantParams, dt: float, substeps: int = 1,
                       batch_shape: tuple[int, ...] | None = None, lag_s: Any = None
                       ) -> Callable[[np.ndarray, Any, Any, Any], np.ndarray]:
    """Return ``step(x, current, q_laser, t_amb) -> x_new`` for a batch whose parameters are arrays
    of shape (n,) (or floats), with the state ``x`` of shape (3, n) in °C (rows T_c, T_m, T_h);
    ``batch_shape``: the state's trailing shape where it is wider than the parameters' (a free
    run's (n_batch, n_runs) for parameters of shape (n_batch, 1)). With ``lag_s`` (a float or an
    array like the parameters) the state has a fourth row, a sensor following T_c with that
    first-order lag (``ds/dt = (T_c - s) / lag_s``, integrated in the same RK4).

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
                                                    arr(p.alpha_ref), arr(p.r_ref))),
                                *(() if batch_shape is None else (batch_shape,)))

    def rows(*vals: np.ndarray) -> np.ndarray:
        return np.stack([np.broadcast_to(v, shape) for v in vals])

    inv_c = rows(icc, icm, ich)
    # conduction, divided by the node capacitances: mat[k, l] multiplies node l in node k's balance
    mat = np.stack([rows(-(g_cm + g_ch + g_ca) * icc, g_cm * icc, g_ch * icc),
                    rows(g_cm * icm, -(g_cm + g_mh) * icm, g_mh * icm),
                    rows(g_ch * ich, g_mh * ich, -(g_mh + g_ch + g_ha) * ich)])
    amb = rows(g_ca * icc, np.zeros(shape), g_ha * ich)  # times the ambient, in x
    # alpha(x)·T_K = alpha_ref·(1 + k1 x + k2 x²)(x + T_REF_K), a cubic in x; R(x) a quadratic
    k1, k2 = np.broadcast_to(arr(p.alpha_k1), shape), np.broadcast_to(arr(p.alpha_k2), shape)
    seebeck = [T_REF_K + 0.0 * k1, 1.0 + T_REF_K * k1, k1 + T_REF_K * k2, k2]
    r0 = np.broadcast_to(arr(p.r_ref), shape)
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
    inv_lag = None if lag_s is None else 1.0 / np.asarray(lag_s, dtype=float)

    def step(x_c: np.ndarray, i: Any, q: Any, ta: Any) -> np.ndarray:
        i2 = i * i
        m = mat.copy()
        m[diag, diag] += pel[1] * i + jou[1] * i2
        b = amb * (ta + off) + pel[0] * i + jou[0] * i2
        b[0] += q * icc
        c2 = pel[2] * i + jou[2] * i2
        c3 = pel[3] * i

        def rhs(x: np.ndarray) -> np.ndarray:
            nodes = x[:3] if inv_lag is not None else x
            r = einsum("kl...,l...->k...", m, nodes)
            r += b
            t = c3 * nodes
            t += c2
            t *= nodes
            t *= nodes
            r += t
            if inv_lag is None:
                return r
            return np.concatenate([r, ((x[0] - x[3]) * inv_lag)[None]])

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
