"""Physical limits every controller is measured against, computed on the simulator's TRUE model.

**Time-optimal settling** (:func:`min_settling_time`). Noise-free, the module's true parameters,
the current piecewise constant and within ±limit: the least time T after a setpoint change such
that some admissible current keeps |T_c − r| ≤ 10 mK for all t ≥ T. Solved as a direct
optimal-control problem: the current is a vector of segment values (one per 10 ms control period
over the first ``fine_s`` seconds — a 100 Hz controller cannot switch faster — then coarser
segments to the end of a long tail, 30 s, so "stays" includes the slow hot node's drift). The
terminal tail is three time constants of the hot node. The plant is linearised about a
reference current trajectory by finite differences (every segment perturbed at once, one
:class:`~tecctl.plant.threenode.PlantBatch` simulation), and for a trial T the feasibility of
the band constraints at every 10 ms sample in [T, end] is a linear programme (HiGHS); T is
bisected to 10 ms. The solution is re-simulated on the *nonlinear* plant and the linearisation
redone about it (sequential LP, ``iters``). STATUS: the sequential LP does not yet converge
(the Joule term makes the linearisation about the hold current optimistic for bang-bang
currents, and the trust-region iteration stalls), so the default is ``iters=1``: the bound of
the plant *linearised about the final hold current*, with its nonlinear re-simulation and
largest violation reported beside it — an approximate bound, not a certified one. For a change that starts settled, this is the settling bound.

**Disturbance bound** (:func:`disturbance_bound`): the same machinery for an additive current
pulse, with the controller unable to react during the first control period of the pulse (the
board's current readback shows it one period late): the least peak |e| and the least recovery
time into ±10 mK. It is optimistic (it knows the pulse's end in advance).

**Noise floor** (:func:`noise_floor`): the steady-state error that 2 mK white sensor noise alone
imposes on the *true* T_c through a loop of closed-loop bandwidth f_b: the error is the noise
filtered by the complementary sensitivity, taken here as the ideal first order ω_b/(s + ω_b).
Reported as the metrics' stability (peak-to-peak over 10 s windows, median over windows) and
mean |e|; at f_b = 1 Hz (plant.md: ~1 Hz holds 0.5–1 mK RMS) and at other bandwidths. Without
disturbances a perfect open-loop hold would have no error at all, so a floor only exists for a
given disturbance-rejection bandwidth; see the report.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from tecctl.plant.params import PlantParams
from tecctl.plant.threenode import PlantBatch, holding_current, steady_state

BAND_K = 0.010


@dataclass
class Grid:
    """Segment boundaries (in control periods) of the piecewise-constant current."""

    edges: np.ndarray  # (n_seg + 1,) integer period indices, edges[0] = 0
    n_steps: int

    @classmethod
    def make(cls, dt: float, fine_s: float, mid_s: float, tail_s: float) -> Grid:
        nf, nm, nt = round(fine_s / dt), round(mid_s / dt), round(tail_s / dt)
        edges = list(range(0, nf + 1))
        edges += list(range(nf + 10, nf + nm + 1, 10))
        edges += list(range(edges[-1] + 100, nf + nm + nt + 1, 100))
        return cls(np.array(edges), edges[-1])

    @property
    def n_seg(self) -> int:
        return len(self.edges) - 1

    def expand(self, seg: np.ndarray) -> np.ndarray:
        """Per-period values from per-segment values (seg: (..., n_seg))."""
        reps = np.diff(self.edges)
        return np.repeat(seg, reps, axis=-1)


def _simulate(p: PlantParams, x0: tuple[float, float, float], u_steps: np.ndarray,
              dt: float) -> np.ndarray:
    """Tc after each period for a batch of current sequences u_steps (batch, n_steps)."""
    batch = u_steps.shape[0]
    plant = PlantBatch([p] * batch, dt=dt)
    plant.x = np.repeat(np.array(x0, dtype=float)[:, None], batch, axis=1)
    out = np.empty((batch, u_steps.shape[1]))
    for k in range(u_steps.shape[1]):
        out[:, k] = plant.step(u_steps[:, k])
    return out


def _linearise(p: PlantParams, x0: tuple[float, float, float], grid: Grid, u_seg: np.ndarray,
               dist: np.ndarray, dt: float, eps: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """(y_ref (n_steps,), S (n_steps, n_seg)): Tc along u_seg and its sensitivity."""
    n = grid.n_seg
    segs = np.repeat(u_seg[None, :], n + 1, axis=0)
    segs[1:] += eps * np.eye(n)
    y = _simulate(p, x0, grid.expand(segs) + dist[None, :], dt)
    return y[0], (y[1:] - y[0]).T / eps


def _rows(k0: int, n: int) -> np.ndarray:
    """Constraint samples from k0: every period for 1 s, then every 5th, every 50th after 5 s."""
    return np.unique(np.concatenate([np.arange(k0, min(n, k0 + 100)),
                                     np.arange(min(n, k0 + 100), min(n, k0 + 500), 5),
                                     np.arange(min(n, k0 + 500), n, 50), [n - 1]]))


def _feasible(y_ref: np.ndarray, sens: np.ndarray, u_ref: np.ndarray, r: float, k0: int,
              lim: float, fixed: np.ndarray, band: float, trust: float = 3.0
              ) -> np.ndarray | None:
    """Segment currents meeting |Tc - r| <= band at samples >= k0 (linear model, currents within
    ``trust`` A of ``u_ref``), or None."""
    from scipy.optimize import linprog

    rows = _rows(k0, len(y_ref))
    a = sens[rows]
    b = y_ref[rows] - sens[rows] @ u_ref - r
    a_ub = np.vstack([a, -a])
    b_ub = np.concatenate([band - b, band + b])
    bounds = [(float(u_ref[i]), float(u_ref[i])) if fixed[i] else
              (max(-lim, float(u_ref[i]) - trust), min(lim, float(u_ref[i]) + trust))
              for i in range(len(u_ref))]
    res = linprog(np.zeros(len(u_ref)), A_ub=a_ub, b_ub=b_ub, bounds=bounds, method="highs")
    return np.asarray(res.x) if res.status == 0 else None


def _minimax(y_ref: np.ndarray, sens: np.ndarray, u_ref: np.ndarray, r: float, k0: int, k1: int,
             lim: float, fixed: np.ndarray) -> tuple[float, np.ndarray]:
    """min over currents of max |Tc - r| on samples [k0, k1) (linear model)."""
    from scipy.optimize import linprog

    n = len(u_ref)
    rows = _rows(k0, k1)
    a = sens[rows]
    b = y_ref[rows] - sens[rows] @ u_ref - r
    ones = np.ones((a.shape[0], 1))
    a_ub = np.vstack([np.hstack([a, -ones]), np.hstack([-a, -ones])])
    b_ub = np.concatenate([-b, b])
    c = np.zeros(n + 1)
    c[-1] = 1.0
    bounds = [(float(u_ref[i]), float(u_ref[i])) if fixed[i] else (-lim, lim) for i in range(n)]
    res = linprog(c, A_ub=a_ub, b_ub=b_ub, bounds=[*bounds, (0, None)], method="highs")
    return float(res.x[-1]), np.asarray(res.x[:n])


def _settle_time(t: np.ndarray, e: np.ndarray, band: float) -> float:
    out = np.flatnonzero(np.abs(e) > band)
    return 0.0 if out.size == 0 else float(t[out[-1]] + (t[1] - t[0]))


def min_settling_time(p: PlantParams, tc0: float, r: float, dt: float = 0.01,
                      limit_a: float = 1.5, band: float = BAND_K, fine_s: float = 2.0,
                      tail_s: float = 30.0, iters: int = 1) -> dict[str, Any]:
    """The time-optimal settling bound of a change tc0 -> r from rest (see the module doc)."""
    x0 = steady_state(p, holding_current(p, tc0))
    u_hold = holding_current(p, r)
    grid = Grid.make(dt, fine_s, 4.0, tail_s)
    u = np.full(grid.n_seg, u_hold)
    dist = np.zeros(grid.n_steps)
    fixed = np.zeros(grid.n_seg, dtype=bool)
    t = (np.arange(grid.n_steps) + 1) * dt
    best_t, best_u = math.nan, u
    trust = 2.0 * limit_a
    for _ in range(iters):
        y_ref, sens = _linearise(p, x0, grid, u, dist, dt)
        lo, hi = 0, round(fine_s / dt)
        sol_hi = _feasible(y_ref, sens, u, r, hi, limit_a, fixed, band, trust)
        if sol_hi is None:
            hi = grid.n_steps // 2
            sol_hi = _feasible(y_ref, sens, u, r, hi, limit_a, fixed, band, trust)
            if sol_hi is None:
                break
        while hi - lo > 1:
            mid = (lo + hi) // 2
            sol = _feasible(y_ref, sens, u, r, mid, limit_a, fixed, band * 0.999, trust)
            if sol is None:
                lo = mid
            else:
                hi, sol_hi = mid, sol
        u = sol_hi
        best_u = u
        best_t = t[hi] - dt
        trust *= 0.3  # sequential LP: the next linearisation is about this solution
    y = _simulate(p, x0, grid.expand(best_u[None, :]), dt)[0]
    e = y - r
    return {"settling_s": float(best_t), "settling_nonlinear_s": _settle_time(t, e, band),
            "max_violation_mk": 1e3 * float(max(0.0, np.max(np.abs(e[round(best_t / dt):])) - band)),
            "u_seg": best_u, "t": t, "tc": y}


def disturbance_bound(p: PlantParams, tc: float, amplitude_a: float, duration_s: float,
                      window_s: float = 10.0, dt: float = 0.01, limit_a: float = 1.5,
                      band: float = BAND_K, delay_periods: int = 1) -> dict[str, Any]:
    """Least peak |e| and least recovery time after an additive current pulse at t = 0 (the
    controller reacts from ``delay_periods`` periods on)."""
    x0 = steady_state(p, holding_current(p, tc))
    u_hold = holding_current(p, tc)
    grid = Grid.make(dt, min(window_s, 3.0), 2.0, max(window_s - 5.0, 1.0))
    n = grid.n_steps
    # the variable is the actual current (command + pulse), within ±limit as the driver clamps
    # it; during the first delay periods it is the hold plus the pulse
    t_seg = grid.edges[:-1] * dt
    u = np.where(t_seg < duration_s, u_hold + amplitude_a, u_hold)
    dist = np.zeros(n)
    fixed = np.zeros(grid.n_seg, dtype=bool)
    fixed[:delay_periods] = True
    peak = math.nan
    for _ in range(1):
        y_ref, sens = _linearise(p, x0, grid, u, dist, dt)
        peak, u_new = _minimax(y_ref, sens, u, tc, 0, n, limit_a, fixed)
        u = np.where(fixed, u, u_new)
    y_ref, sens = _linearise(p, x0, grid, u, dist, dt)
    lo, hi = 0, n // 2
    sol_hi = _feasible(y_ref, sens, u, tc, hi, limit_a, fixed, band)
    rec = math.nan
    if sol_hi is not None:
        while hi - lo > 1:
            mid = (lo + hi) // 2
            sol = _feasible(y_ref, sens, u, tc, mid, limit_a, fixed, band * 0.999)
            if sol is None:
                lo = mid
            else:
                hi, sol_hi = mid, sol
        rec = hi * dt
    y = _simulate(p, x0, grid.expand(u[None, :]), dt)[0]
    return {"peak_dev_mk": 1e3 * peak, "peak_nonlinear_mk": 1e3 * float(np.max(np.abs(y - tc))),
            "recovery_s": rec}


def noise_floor(bandwidth_hz: float = 1.0, noise_k: float = 0.002, dt: float = 0.01,
                duration_s: float = 600.0, window_s: float = 10.0, seed: int = 0
                ) -> dict[str, float]:
    """Steady-state error of the true Tc from white sensor noise through an ideal first-order
    loop of bandwidth ``bandwidth_hz`` (complementary sensitivity ω_b/(s + ω_b), exact ZOH)."""
    rng = np.random.default_rng(seed)
    n = round(duration_s / dt)
    v = noise_k * rng.standard_normal(n)
    a = math.exp(-2.0 * math.pi * bandwidth_hz * dt)
    from scipy.signal import lfilter

    e = lfilter([1.0 - a], [1.0, -a], v)[round(5.0 / dt):]
    w = round(window_s / dt)
    wins = e[: len(e) // w * w].reshape(-1, w)
    return {"bandwidth_hz": bandwidth_hz, "rms_mk": 1e3 * float(np.sqrt(np.mean(e * e))),
            "mean_abs_mk": 1e3 * float(np.mean(np.abs(e))),
            "stability_pp_mk": 1e3 * float(np.median(np.ptp(wins, axis=1))),
            "analytic_rms_mk": 1e3 * noise_k * math.sqrt((1 - a) / (1 + a))}


def settling_bracket(p: PlantParams, tc0: float, r: float, dt: float = 0.01,
                     limit_a: float = 1.5, band: float = BAND_K, tail_s: float = 30.0
                     ) -> dict[str, float]:
    """A certified bracket [lower, upper] on the time-optimal settling of tc0 -> r, computed on
    the TRUE nonlinear plant (noise-free, from the settled state), no linearisation.

    - ``lower_s``: the first time T_c can enter the band at all — the plant driven at the full
      current toward r. Any admissible current reaches the band no earlier, because the cold
      node's heating (or cooling) rate grows monotonically with the current in its direction
      over the first fraction of a second (Peltier + Joule on the cold node; the hidden nodes
      respond seconds later), so this is a lower bound on the settling of any controller.
    - ``upper_s``: the settling of an admissible policy that exists — a greedy dead-beat law on the
      true model: every 10 ms, the current within ±limit that puts T_c on r at the end of the
      period (found by bisection on the one-period map, which is monotone in the current). It
      saturates until r is reachable in one period, then holds T_c on r as the hidden nodes
      drift; its settling is achievable, so the optimum is no later.

    When the two coincide (they do on both presets to within a period or two) the bound is tight.

    The same two trajectories bracket the *tracking error energy* of the change: while the
    full-current trajectory is still outside the band, no admissible current can have T_c nearer
    r (the monotonicity above), so ``sq_err_lower`` = Σ e²·dt over the samples from the change
    (its own sample, e = tc0 − r, which no controller can touch) to the band is a lower bound on
    ∫e² over the change for any controller; ``sq_err_upper`` is the dead-beat law's Σ e²·dt
    (K²·s), achievable. RMSE bound of a run = sqrt(Σ over its changes / duration).
    """
    from tecctl.plant.threenode import make_stepper

    step = make_stepper(p, dt, 1)
    q, ta = p.q_laser, p.t_amb
    x0 = steady_state(p, holding_current(p, tc0))
    sign = 1.0 if r >= tc0 else -1.0
    n = round(tail_s / dt)

    tc, tm, th = x0
    lower = math.nan
    sq_lower = (tc0 - r) ** 2 * dt
    for k in range(n):
        tc, tm, th = step(tc, tm, th, sign * limit_a, q, ta)
        if sign * (tc - r) >= -band:  # reached (or, between samples, crossed) the band's edge
            lower = (k + 1) * dt
            break
        sq_lower += (tc - r) ** 2 * dt

    tc, tm, th = x0
    e = np.empty(n)
    u_max_used = 0.0
    for k in range(n):
        lo, hi = -limit_a, limit_a
        f_lo = step(tc, tm, th, lo, q, ta)[0] - r
        f_hi = step(tc, tm, th, hi, q, ta)[0] - r
        if f_lo >= 0:
            u = lo
        elif f_hi <= 0:
            u = hi
        else:
            for _ in range(40):
                mid = 0.5 * (lo + hi)
                if step(tc, tm, th, mid, q, ta)[0] - r > 0:
                    hi = mid
                else:
                    lo = mid
            u = 0.5 * (lo + hi)
        u_max_used = max(u_max_used, abs(u))
        tc, tm, th = step(tc, tm, th, u, q, ta)
        e[k] = tc - r
    t = (np.arange(n) + 1) * dt
    upper = _settle_time(t, e, band)
    sq_upper = (tc0 - r) ** 2 * dt + float(np.sum(e * e)) * dt
    return {"lower_s": float(lower), "upper_s": float(upper),
            "sq_err_lower": float(sq_lower), "sq_err_upper": sq_upper,
            "held_error_mk": 1e3 * float(np.max(np.abs(e[round(upper / dt):]))) if upper < t[-1]
            else math.nan}
