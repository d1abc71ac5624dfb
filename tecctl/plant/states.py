"""Equilibria of the three-node plant: every rest, steady and settled state tecctl uses.

* :func:`steady_state` — the equilibrium (T_c, T_m, T_h) under a given constant current;
  :func:`holding_current` — the current whose steady state has the cold node at a given T_c.
* :func:`rest_hidden` — the hidden nodes (T_m, T_h) in equilibrium around a *pinned* cold node
  (I = 0 by default: a module at rest; closed form, arrays broadcast).
* :func:`settled_state` — the steady state that holds a given T_c, with its holding current,
  vectorised over any number of cold-side temperatures and parameter sets (Newton on
  (I, T_m, T_h) with T_c pinned); :func:`start_hidden` — where a run starts: settled where a
  current within ``HOLD_BRACKET_A`` holds T_c, else at rest (what the simulator's ``start_run``
  does and what the grey-box fit assumes).
* :func:`time_constants` — of the plant linearised around a steady state.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from tecctl.plant.dynamics import make_rhs
from tecctl.plant.params import PlantParams

#: the current range searched for a holding current (A); beyond it a run starts at rest
HOLD_BRACKET_A = (-1.5, 0.5)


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
    """The constant current that holds the cold node at ``t_cold`` °C in steady state (a
    bracketed root in ``HOLD_BRACKET_A``; ``ValueError`` where none is in it)."""
    from scipy.optimize import brentq

    return float(brentq(lambda i: steady_state(p, i, q_laser, t_amb)[0] - t_cold,
                        *HOLD_BRACKET_A, xtol=1e-9))


def rest_hidden(p: PlantParams, tc: Any, current: float = 0.0, q_laser: float | None = None,
                t_amb: float | None = None, fallback_to_rest: bool = False) -> tuple[Any, Any]:
    """(T_m, T_h) in equilibrium with the cold node pinned at ``tc`` °C under ``current`` (A).

    At I = 0 (a module at rest) the m and h balances are linear: closed form, ``tc`` and the
    parameters may be arrays (they broadcast). Under a current the Peltier terms make them
    nonlinear: a Newton solve on floats, ``RuntimeError`` where it does not converge unless
    ``fallback_to_rest`` (then the I = 0 state)."""
    ta = p.t_amb if t_amb is None else t_amb
    if current == 0.0:
        g_s = p.g_cm * p.g_mh / (p.g_cm + p.g_mh)  # c -> m -> h in series
        th = ((g_s + p.g_ch) * tc + p.g_ha * ta) / (g_s + p.g_ch + p.g_ha)
        tm = (p.g_cm * tc + p.g_mh * th) / (p.g_cm + p.g_mh)
        return tm, th
    rhs = make_rhs(p)
    q = p.q_laser if q_laser is None else q_laser

    def f(x: np.ndarray) -> np.ndarray:
        d = rhs(tc, float(x[0]), float(x[1]), current, q, ta)
        return np.array([d[1] * p.c_m, d[2] * p.c_h])

    try:
        tm, th = _newton(f, np.array([tc, ta]))
    except RuntimeError:
        if not fallback_to_rest:
            raise
        return rest_hidden(p, tc, 0.0, q_laser, t_amb)
    return float(tm), float(th)


@dataclass
class SettledState:
    """The steady state holding the cold node at a given T_c; arrays of one broadcast shape.

    ``ok`` is False where no holding current within the bracket exists (or the solve failed);
    there ``current``, ``tm``, ``th`` are whatever the solve reached — use :func:`start_hidden`
    for the start state with its fallback.
    """

    current: np.ndarray  # A
    tm: np.ndarray  # °C
    th: np.ndarray  # °C
    ok: np.ndarray  # bool


def settled_state(p: PlantParams, tc: Any, q_laser: Any = None, t_amb: Any = None,
                  bracket: tuple[float, float] = HOLD_BRACKET_A, iters: int = 12
                  ) -> SettledState:
    """The steady state that holds the cold node at ``tc`` °C: Newton on (I, T_m, T_h) with
    T_c pinned, all elements at once (``tc`` and the parameters of ``p`` broadcast: e.g. ``tc``
    of shape (n_runs,) and parameters of shape (n_batch, 1)). Started from the rest state at
    I = 0; ``iters`` fixed iterations (quadratic convergence: a dozen reach rounding)."""
    rhs = make_rhs(p)
    q = p.q_laser if q_laser is None else q_laser
    ta = p.t_amb if t_amb is None else t_amb
    tm_r, th_r = rest_hidden(p, tc, t_amb=ta)
    tc = np.asarray(tc, dtype=float)
    shape = np.broadcast_shapes(tc.shape, np.shape(tm_r))
    tc = np.broadcast_to(tc, shape)
    z = np.stack([np.zeros(shape), np.broadcast_to(tm_r, shape), np.broadcast_to(th_r, shape)],
                 axis=-1)
    scale = [p.c_c, p.c_m, p.c_h]

    def f(z: np.ndarray) -> np.ndarray:
        d = rhs(tc, z[..., 1], z[..., 2], z[..., 0], q, ta)
        return np.stack([np.broadcast_to(d[k] * scale[k], shape) for k in range(3)], axis=-1)

    eye = 1e-6 * np.eye(3)
    with np.errstate(all="ignore"):
        for _ in range(iters):
            fz = f(z)
            jac = np.stack([(f(z + eye[k]) - fz) / 1e-6 for k in range(3)], axis=-1)
            try:
                dz = np.linalg.solve(jac, -fz[..., None])[..., 0]
            except np.linalg.LinAlgError:
                break
            z = z + np.clip(dz, -50.0, 50.0)
        ok = (np.isfinite(z).all(axis=-1) & (np.abs(f(z)).max(axis=-1) < 1e-9)
              & (z[..., 0] >= bracket[0]) & (z[..., 0] <= bracket[1]))
    return SettledState(current=z[..., 0], tm=z[..., 1], th=z[..., 2], ok=ok)


def start_hidden(p: PlantParams, tc: Any, q_laser: Any = None, t_amb: Any = None,
                 bracket: tuple[float, float] = HOLD_BRACKET_A) -> tuple[np.ndarray, np.ndarray]:
    """(T_m, T_h) where a run starting at ``tc`` starts: the settled state where a current
    within ``bracket`` holds it, else the hidden nodes at rest (I = 0) around the pinned T_c."""
    s = settled_state(p, tc, q_laser, t_amb, bracket)
    tm_r, th_r = rest_hidden(p, tc, t_amb=t_amb)
    shape = s.ok.shape
    return (np.where(s.ok, s.tm, np.broadcast_to(tm_r, shape)),
            np.where(s.ok, s.th, np.broadcast_to(th_r, shape)))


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
