"""The paper's hybrid controller (section 3.3) and tecctl's variant of it, for every ``tecctl fit``
surrogate variant (``pinn``, the paper's proposal, ``nn``, ``physfeat``, ``arxk``, ``arx``, ``ridge``):

- ``<variant>+pid``, the paper's algorithm: u = a_ff·u_ff + a_fb·u_fb, u_ff from a bounded
  bisection (:class:`BisectionInverter`) of the surrogate (a :class:`RateModel`) for the slope of
  the setpoint trajectory (:class:`ReferenceModel` without pull), u_fb from the PID on the
  setpoint error r − T. The blend: a_fb = 0.8 for |e| > 1.0 K, a_ff = 0.8 for |e| < 0.05 K,
  linear in between, a_ff + a_fb = 1; the PID integrator is separated while the error is large.
- ``<variant>+pid+pull``, tecctl's addition: the same blend and PID, but both on the trajectory
  error r_f − T, and the surrogate asked for the trajectory's slope plus a proportional-integral
  pull of the measurement onto the trajectory, inverted with the one-pass grid search
  (:class:`SurrogateInverter`, one batched network call per cycle instead of the bisection's 14:
  the two bounds, then 13 halvings).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import Any

import numpy as np

from tecctl.control.controllers import Controller, Gains
from tecctl.control.pid import PID
from tecctl.control.registry import (
    SURROGATE_VARIANTS,
    ControllerResources,
    ControllerSpec,
    register,
    surrogate_need,
)


def blend_weights(abs_error: float, hi: float = 1.0, lo: float = 0.05, w: float = 0.8
                  ) -> tuple[float, float]:
    """(a_ff, a_fb) from the paper's schedule; a_ff + a_fb = 1."""
    if abs_error >= hi:
        a_fb = w
    elif abs_error <= lo:
        a_fb = 1.0 - w
    else:
        a_fb = (1.0 - w) + (2.0 * w - 1.0) * (abs_error - lo) / (hi - lo)
    return 1.0 - a_fb, a_fb


class LagHistory:
    """Measured T and actual u at the control rate, for the surrogate's lag inputs
    T(t−Δ), u(t−Δ), T(t−2Δ), u(t−2Δ). Before 2Δ of history exists, the oldest sample stands in
    (the loop starts settled, so that is what the past was)."""

    def __init__(self, lag_s: float, dt: float) -> None:
        self.k = max(1, round(lag_s / dt))
        self.size = 2 * self.k + 1
        self.t = np.zeros(self.size)
        self.u = np.zeros(self.size)
        self.pos = -1
        self.filled = 0
        self._sum1 = self._sum2 = 0.0
        self._pushes = 0

    def reset(self, temp: float, current: float) -> None:
        self.t[:] = temp
        self.u[:] = current
        self.filled = self.size
        self.pos = 0
        self._sum1 = self._sum2 = self.k * float(current)
        self._pushes = 0

    def push(self, temp: float, current: float) -> None:
        k, size = self.k, self.size
        self.pos = (self.pos + 1) % size
        # running sums of the two Δ windows (updated in O(1); recomputed now and then so float
        # rounding cannot drift)
        moving = float(self.u[(self.pos - k) % size])  # leaves window 1, enters window 2
        leaving = float(self.u[(self.pos - 2 * k) % size])  # leaves window 2
        self.t[self.pos] = temp
        self.u[self.pos] = current
        self._sum1 += float(current) - moving
        self._sum2 += moving - leaving
        self._pushes += 1
        if self._pushes % 1000 == 0:
            idx = (self.pos - np.arange(2 * k)) % size
            self._sum1 = float(self.u[idx[:k]].sum())
            self._sum2 = float(self.u[idx[k:]].sum())

    def lagged(self) -> tuple[float, float, float, float]:
        """(T(t−Δ), u(t−Δ), T(t−2Δ), u(t−2Δ)), point samples."""
        i1 = (self.pos - self.k) % self.size
        i2 = (self.pos - 2 * self.k) % self.size
        return float(self.t[i1]), float(self.u[i1]), float(self.t[i2]), float(self.u[i2])

    def lagged_mean_u(self) -> tuple[float, float, float, float]:
        """(T(t−Δ), mean u over [t−Δ, t), T(t−2Δ), mean u over [t−2Δ, t−Δ)) — the u inputs as a
        surrogate trained on period-mean currents sees them. The newest entry is the current
        that was held over the period ending now, so [t−Δ, t) is the last k entries."""
        i1 = (self.pos - self.k) % self.size
        i2 = (self.pos - 2 * self.k) % self.size
        return float(self.t[i1]), self._sum1 / self.k, float(self.t[i2]), self._sum2 / self.k


RawModel = Callable[[np.ndarray], np.ndarray]


class RateModel(ABC):
    """What the feedforward inverts: the predicted *future* dT_c/dt (K/s) for candidate currents
    ``u`` (shape (n,)) held from now on, given the present measurement and the loop's history."""

    lag_s: float = 0.5

    @abstractmethod
    def rates(self, u: np.ndarray, t: float, temp: float, history: LagHistory) -> np.ndarray: ...


class RowModel(RateModel):
    """A function of raw rows [t, T, u, T−Δ, u−Δ, T−2Δ, u−2Δ] (n, 7) -> (n,) whose output *is*
    the instantaneous dT/dt (point lags). Used for oracle and one-node feedforwards."""

    def __init__(self, fn: RawModel, lag_s: float = 0.5) -> None:
        self.fn = fn
        self.lag_s = lag_s
        self._rows = np.zeros((0, 7))

    def rates(self, u: np.ndarray, t: float, temp: float, history: LagHistory) -> np.ndarray:
        if self._rows.shape[0] != len(u):
            self._rows = np.zeros((len(u), 7))
        rows = self._rows
        rows[:, 0], rows[:, 1], rows[:, 2] = t, temp, u
        rows[:, 3], rows[:, 4], rows[:, 5], rows[:, 6] = history.lagged()
        return np.asarray(self.fn(rows))


class SurrogateRateModel(RateModel):
    """A ``tecctl fit`` artifact (its numpy predictor) as a feedforward model.

    The surrogate was trained on the *central* difference (T(t+Δ) − T(t−Δ)) / 2Δ, the mean slope
    over [t−Δ, t+Δ], half of which is already past. The future slope the controller can still
    change is therefore 2·ŷ − (T(t) − T(t−Δ))/Δ, and that is what is inverted. Its u inputs are
    period means when the artifact says ``u_mode = mean`` (the lags then come from
    :meth:`LagHistory.lagged_mean_u`), point values otherwise.
    """

    def __init__(self, predictor: Any) -> None:
        self.p = predictor
        self.lag_s = float(getattr(predictor, "lag_s", 0.5))
        self.central = str(predictor.meta.get("target_stencil", "central")) == "central"
        self.mean_u = getattr(predictor, "u_mode", "point") == "mean"
        self.variant = predictor.variant

    def rates(self, u: np.ndarray, t: float, temp: float, history: LagHistory) -> np.ndarray:
        t1, u1, t2, u2 = history.lagged_mean_u() if self.mean_u else history.lagged()
        grid = getattr(self.p, "dtdt_grid", None)
        if grid is not None:
            y = grid(u, t, temp, t1, u1, t2, u2)
        else:
            y = self.p.dtdt(t=t, T=temp, u=u, T_lag1=t1, u_lag1=u1, T_lag2=t2, u_lag2=u2)
        if self.central:
            return 2.0 * y - (temp - t1) / self.lag_s
        return np.asarray(y)


class SurrogateInverter:
    """Finds the current within ±limit whose predicted future dT/dt equals a target.

    The bounded search is vectorised: each round evaluates ``points`` candidates across the
    current bracket in one batched call (one numpy pass of the network instead of one per
    bisection step) and keeps the cell where the prediction crosses the target; the root is then
    taken from the quadratic through the crossing cell and its neighbour. The default, one round
    of 33 points, brackets the root to 3 A / 32 ≈ 0.094 A — five bisection levels in a single
    network pass — and the quadratic refinement is exact for the one-node physics (quadratic in
    u) and within 2 mA of a deep bisection on a curved, non-polynomial model
    (tests/test_control.py); in closed loop on the paper-preset PINN the two inversions give the
    same step and disturbance figures to the reported digit (control.md's ablation, last two
    rows). ``rounds = 2`` refines further for rougher models. Where the prediction is not
    monotonic, the crossing nearest the
    previous solution is taken; with no crossing the bound closest to the target is.
    """

    def __init__(self, limit_a: float = 1.5, points: int = 33, rounds: int = 1) -> None:
        if points < 3 or rounds < 1:
            raise ValueError("the search needs at least 3 points and 1 round")
        self.limit_a = limit_a
        self.points = points
        self.rounds = rounds
        self.last_u = 0.0
        self._full_grid = np.linspace(-limit_a, limit_a, points)

    def solve(self, target: float, f: Callable[[np.ndarray], np.ndarray]) -> float:
        lo, hi = -self.limit_a, self.limit_a
        for rnd in range(self.rounds):
            grid = self._full_grid if rnd == 0 else np.linspace(lo, hi, self.points)
            r = f(grid) - target
            s = np.signbit(r)
            cross = np.flatnonzero(s[1:] != s[:-1])
            if cross.size == 0:
                u = float(grid[int(np.argmin(np.abs(r)))])
                self.last_u = u
                return u
            j = int(cross[np.argmin(np.abs(grid[cross] - self.last_u))])
            lo, hi = float(grid[j]), float(grid[j + 1])
        u = self._refine(grid, r, j)
        self.last_u = u
        return u

    @staticmethod
    def _refine(grid: np.ndarray, r: np.ndarray, j: int) -> float:
        """Root inside [grid[j], grid[j+1]] from the quadratic through three grid points (the
        cell and its neighbour), falling back to the secant when that is ill-posed. Closed form
        in Python floats: this runs every control cycle."""
        lo, hi, r_lo, r_hi = float(grid[j]), float(grid[j + 1]), float(r[j]), float(r[j + 1])
        secant = lo + (hi - lo) * r_lo / (r_lo - r_hi) if r_lo != r_hi else 0.5 * (lo + hi)
        k = j - 1 if j > 0 else j + 2
        if k >= len(grid):
            return secant
        xk, rk = float(grid[k]), float(r[k])
        # Newton form through (lo, r_lo), (hi, r_hi), (xk, rk): r(x) = r_lo + d1 (x-lo) +
        # d2 (x-lo)(x-hi); as c2 x² + c1 x + c0
        d1 = (r_hi - r_lo) / (hi - lo)
        d2 = ((rk - r_hi) / (xk - hi) - d1) / (xk - lo)
        c2 = d2
        c1 = d1 - d2 * (lo + hi)
        c0 = r_lo - d1 * lo + d2 * lo * hi
        if abs(c2) < 1e-12:
            return secant
        disc = c1 * c1 - 4.0 * c2 * c0
        if disc < 0:
            return secant
        sq = math.sqrt(disc)
        best = secant
        for x in ((-c1 + sq) / (2.0 * c2), (-c1 - sq) / (2.0 * c2)):
            if lo - 1e-9 <= x <= hi + 1e-9 and (best is secant or abs(x - secant) < abs(best - secant)):
                best = x
        return float(best)


class BisectionInverter:
    """The paper's inversion (section 3.3): a bounded bisection over ±limit for the current whose
    predicted future dT/dt equals the target, stopped when the bracket is narrower than
    ``tol_a``. The default 0.5 mA takes 13 halvings of the 3 A range (the paper: "typically
    10-15 iterations"), each one network evaluation. When the prediction does not change sign
    over the range (an unreachable target), the bound whose prediction is closest is returned.
    ``iterations`` holds the count of the last solve."""

    def __init__(self, limit_a: float = 1.5, tol_a: float = 5e-4) -> None:
        if tol_a <= 0:
            raise ValueError("the bisection tolerance must be positive")
        self.limit_a = limit_a
        self.tol_a = tol_a
        self.last_u = 0.0  # interface of SurrogateInverter (the loop seeds it at reset)
        self.iterations = 0
        self._bounds = np.array([-limit_a, limit_a])
        self._one = np.zeros(1)

    def solve(self, target: float, f: Callable[[np.ndarray], np.ndarray]) -> float:
        r_lo, r_hi = (float(v) - target for v in f(self._bounds))
        lo, hi = -self.limit_a, self.limit_a
        self.iterations = 0
        if (r_lo < 0) == (r_hi < 0):
            u = lo if abs(r_lo) <= abs(r_hi) else hi
        else:
            while hi - lo > self.tol_a:
                mid = 0.5 * (lo + hi)
                self._one[0] = mid
                r_mid = float(f(self._one)[0]) - target
                self.iterations += 1
                if (r_mid < 0) == (r_lo < 0):
                    lo, r_lo = mid, r_mid
                else:
                    hi = mid
            u = 0.5 * (lo + hi)
        self.last_u = u
        return u


Inverter = SurrogateInverter | BisectionInverter


class ReferenceModel:
    """The setpoint trajectory whose rate the hybrid controller asks the surrogate to realise.

    The setpoint r is shaped into a trajectory r_f by a first-order filter with time constant
    ``tau_s``, its rate limited to ``max_rate_ks``. The paper's hybrids (``tau_track_s=None``)
    hand the inversion the trajectory's own slope and nothing else::

        dr_f/dt = clip((r − r_f) / tau_s, −max_rate, +max_rate)
        dT*/dt  = dr_f/dt

    tecctl's ``<variant>+pid+pull`` adds a pull of the measurement onto the trajectory
    (e_f = r_f − T), proportional and, with ``tau_int_s``, integral (clamped to ±int_limit K/s)::

        dT*/dt  = dr_f/dt + e_f / tau_track_s + ∫ e_f dt / (tau_track_s · tau_int_s)

    The integral pull removes the offset that the paper's blend otherwise leaves: at small error
    u = 0.8·u_ff + 0.2·u_fb, so any bias of the surrogate's holding current is only 20 % corrected
    by the PID. At rest the desired rate is 0 K/s plus the pull. The defaults are
    :data:`PAPER_TRAJECTORY` and :data:`PULL_DEFAULTS`; :data:`CONSTANTS_CHOSEN_ON` says where
    they were chosen (``benchmarks/tune_hybrid.py``, on tuning modules from SN1001-SN1004, none
    of which a report evaluates).
    """

    def __init__(self, tau_s: float | None = None, max_rate_ks: float | None = None,
                 tau_track_s: float | None = None, tau_int_s: float | None = None,
                 int_limit_ks: float = 0.5) -> None:
        self.tau_s = PAPER_TRAJECTORY["tau_s"] if tau_s is None else tau_s
        self.max_rate_ks = PAPER_TRAJECTORY["max_rate_ks"] if max_rate_ks is None else max_rate_ks
        self.tau_track_s = tau_track_s
        self.tau_int_s = tau_int_s
        self.int_limit_ks = int_limit_ks
        self.r_f = 0.0
        self.integral = 0.0

    @classmethod
    def with_pull(cls, tau_s: float | None = None, max_rate_ks: float | None = None,
                  tau_track_s: float | None = None, tau_int_s: float | None = None
                  ) -> ReferenceModel:
        """The trajectory of ``<variant>+pid+pull``; unset arguments from :data:`PULL_DEFAULTS`."""
        d = PULL_DEFAULTS
        return cls(d["tau_s"] if tau_s is None else tau_s,
                   d["max_rate_ks"] if max_rate_ks is None else max_rate_ks,
                   d["tau_track_s"] if tau_track_s is None else tau_track_s,
                   d["tau_int_s"] if tau_int_s is None else tau_int_s)

    def reset(self, temp: float) -> None:
        self.r_f = temp
        self.integral = 0.0

    def update(self, setpoint: float, temp: float, dt: float) -> tuple[float, float]:
        """Advance the trajectory by ``dt``; returns (r_f, desired dT/dt)."""
        rate = min(max((setpoint - self.r_f) / self.tau_s, -self.max_rate_ks), self.max_rate_ks)
        self.r_f += rate * dt
        if self.tau_track_s is None:
            return self.r_f, rate
        e = self.r_f - temp
        pull = e / self.tau_track_s
        if self.tau_int_s is not None:
            self.integral += e * dt / (self.tau_track_s * self.tau_int_s)
            self.integral = min(max(self.integral, -self.int_limit_ks), self.int_limit_ks)
            pull += self.integral
        return self.r_f, rate + pull


#: the setpoint trajectory of the paper's hybrids (the paper gives none)
PAPER_TRAJECTORY: dict[str, float] = {"tau_s": 0.25, "max_rate_ks": 4.0}
#: the trajectory and pull of ``<variant>+pid+pull`` (and the estimator-fed hybrids)
PULL_DEFAULTS: dict[str, float] = {"tau_s": 0.25, "max_rate_ks": 4.0, "tau_track_s": 0.07,
                                   "tau_int_s": 2.0}
#: where the two sets above were chosen; the reports print it. Both are the winners of
#: ``benchmarks/tune_hybrid.py`` (benchmarks/reports/tune_hybrid.md) on modules no report
#: evaluates; a reduced run (two of its four tuning modules, 10 % PINNs), and both winners lie on
#: the grid's edge. They equal the original design's values (chosen on SN0001).
CONSTANTS_CHOSEN_ON = ("SN1001-SN1002 (preset paper), by `benchmarks/tune_hybrid.py --modules "
                       "SN1001,SN1002 --budget 10%`: a PINN per module on a 10 % budget, "
                       "3-point trajectory grid, 6-point pull grid, cost against the fixed PID")


class HybridController(Controller):
    """u = a_ff·u_ff + a_fb·u_fb (paper section 3.3).

    Two readings, chosen by the constructor (use :func:`paper_hybrid` / :func:`pull_hybrid`):

    - the paper's (``feedback_on_trajectory=False``): the PID and the blend act on the setpoint
      error r − T, the feedforward inverts the trajectory's slope by bisection;
    - tecctl's ``+pull`` (the default, also under the estimator-fed hybrids): the PID and the
      blend act on the trajectory error r_f − T (a two-degree-of-freedom design), the
      feedforward inverts slope + pull (:class:`ReferenceModel`) with the one-pass grid search.
    """

    def __init__(self, model: RateModel | RawModel, name: str, gains: Gains | None = None,
                 dt: float = 0.01, reference: ReferenceModel | None = None,
                 feedback_on_trajectory: bool = True, inverter: Inverter | None = None) -> None:
        super().__init__()
        g = gains or Gains()
        self.name = name
        self.limit_a = g.limit_a
        self.model = model if isinstance(model, RateModel) else RowModel(model)
        self.pid = PID(g.kp, g.ki, g.kd, limit_a=g.limit_a, separation_band_k=g.separation_band_k)
        self.inverter: Inverter = inverter or SurrogateInverter(g.limit_a)
        self.history = LagHistory(self.model.lag_s, dt)
        self.reference = reference or ReferenceModel.with_pull()
        self.feedback_on_trajectory = feedback_on_trajectory
        self.t = 0.0

    def reset(self, measurement: float, current: float) -> None:
        self.pid.reset(current)
        self.history.reset(measurement, current)
        self.reference.reset(measurement)
        self.inverter.last_u = current
        self.t = 0.0

    def update(self, setpoint: float, measurement: float, current: float, dt: float) -> float:
        # The history holds the actual current of each past period; the newest entry is the
        # current that produced this measurement's trend.
        self.history.push(measurement, current)
        self.t += dt
        r_f, target = self.reference.update(setpoint, measurement, dt)
        t, hist, model = self.t, self.history, self.model
        u_ff = self.inverter.solve(target, lambda u: model.rates(u, t, measurement, hist))
        r_fb = r_f if self.feedback_on_trajectory else setpoint
        u_fb = float(self.pid.update(r_fb, measurement, dt))
        a_ff, a_fb = blend_weights(abs(r_fb - measurement))
        u = float(np.clip(a_ff * u_ff + a_fb * u_fb, -self.limit_a, self.limit_a))
        self.last = {"u_ff": u_ff, "u_fb": u_fb, "alpha_ff": a_ff, "r_f": r_f}
        return u


def paper_hybrid(model: RateModel | RawModel, name: str, gains: Gains | None = None,
                 dt: float = 0.01) -> HybridController:
    """The paper's hybrid: slope of the setpoint trajectory only, PID and blend on r − T, the
    PID's integral separation, bisection inversion."""
    limit = (gains or Gains()).limit_a
    return HybridController(model, name, gains, dt, reference=ReferenceModel(),
                            feedback_on_trajectory=False, inverter=BisectionInverter(limit))


def pull_hybrid(model: RateModel | RawModel, name: str, gains: Gains | None = None,
                dt: float = 0.01) -> HybridController:
    """tecctl's ``+pull`` hybrid: trajectory pull and feedback on the trajectory error, grid
    inversion (see :class:`ReferenceModel` and :class:`HybridController`)."""
    return HybridController(model, name, gains, dt, reference=ReferenceModel.with_pull())


def _surrogate_builder(variant: str, pull: bool) -> Any:
    make = pull_hybrid if pull else paper_hybrid
    name = f"{variant}+pid+pull" if pull else f"{variant}+pid"

    def build(res: ControllerResources, _state: object) -> Controller:
        return make(SurrogateRateModel(res.surrogates[variant]), name, res.gains, dt=res.dt)
    return build


for _variant in SURROGATE_VARIANTS:
    register(ControllerSpec(
        f"{_variant}+pid", frozenset({surrogate_need(_variant)}), _surrogate_builder(_variant, False),
        f"the paper's hybrid: feedforward from inverting the {_variant.upper()} surrogate by "
        "bisection for the setpoint trajectory's rate, blended with the PID"))
    register(ControllerSpec(
        f"{_variant}+pid+pull", frozenset({surrogate_need(_variant)}),
        _surrogate_builder(_variant, True),
        f"tecctl's hybrid: the {_variant.upper()} feedforward asked for the trajectory's rate plus "
        "a proportional-integral pull onto it, PID on the trajectory error"))
