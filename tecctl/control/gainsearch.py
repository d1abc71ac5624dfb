"""``searched-pid``: tecctl's two-degree-of-freedom PID, its gains found by a closed-loop search
on the driver in use (tecctl's own addition, not the paper's and not a commercial rule).

Why: a tuning rule (AMIGO, SIMC) maps a first-order-plus-dead-time fit to gains, and a TEC
module is not first order: the rule's verified gains settle a 2 K step in 1.4–5.6 s on the
foreign families, three to ten times the time-optimal reference, while the paper's fixed PID
either rings or crawls. The step response of *this* module, measured through the driver, is
the only description of it that no model assumes; so the gains are searched on it.

The search (:func:`search_gains`):

- **Parameters** θ = (ln Kp, ln Ti, ln Td, b, ln Tr, b', ln Tr'): the PID of
  :class:`~tecctl.control.pid.PID` (derivative on the measurement, filter Td/N, back-calculation
  Tt = √(Ti·Td)) behind the setpoint prefilter of :class:`~tecctl.control.autotune.AutotunedPid`
  with weight b and its own time constant Tr (a rule's weight uses Tr = Ti, its exact
  equivalent), scheduled on the size of the setpoint change (:class:`SearchedPid`): (b, Tr) for
  changes up to 0.5 K, (b', Tr') from 2 K, interpolated between — a saturating change and a
  linear one want different shaping, and one fixed prefilter trades one for the other.
- **One trial** is a closed-loop run on the driver: from r, the setpoint changes
  r → r + 2 → r − 1 → r → r − 1 → r − 0.5 (K; changes +2, −3, +1, −1, +0.5), ``hold_s``
  each: heating and cooling steps large enough to saturate the current and small ones that
  stay linear (where a stiff loop's overshoot is largest), so neither direction nor regime is
  tuned alone.
- **Scored on what a board gives**: the *measured* cold side, smoothed by a centred
  ``SMOOTH_SAMPLES``-sample mean (2 mK sensor noise would otherwise put ~7 mK of "overshoot"
  into every trial); no simulator truth is read. The objective is the worst settling into
  ±10 mK over the four changes plus penalties (hard in effect) for overshoot past
  ``max_overshoot_k``, a tail wider than the band, a noisy current (the laser sees it) and
  sustained oscillation.
- **Screen, then compass search**: the rule's verified gains, a stiffer start (Kp ×
  ``STIFF_START``) and a seeded Sobol screen around them (``SCREEN_POINTS``), then coordinate
  steps (halved when no direction improves) from the best two; ``max_evals`` trials in all;
  deterministic for a given driver.
- **Verified like every tuning**: the best candidates, in order, get a long check (the same
  changes, ``check_hold_s`` each, scored by :func:`~tecctl.control.verify.score_try` on the
  truth where the driver has it, else the measurement) against the 20 mK overshoot limit with
  margin (``check_overshoot_k``, 10 mK); the first that passes is the result. None passing is
  not an error: the rule's gains stay (``tecctl tune`` says so).

Board time: one trial is ``1 + 5·hold_s`` s (31 s at the default), so the default budget is
about 75 minutes on a board, once per module; ``--search-evals`` bounds it.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import numpy as np

from tecctl.control.autotune import AutotunedPid
from tecctl.control.loop import run_closed_loop
from tecctl.control.metrics import BAND_K, _settle
from tecctl.control.plantcontrols import PlantControls
from tecctl.control.registry import GAINS, ControllerResources, ControllerSpec, register
from tecctl.control.scenarios import Scenario
from tecctl.control.tuning import TuneResult, Verification, VerifyTry
from tecctl.control.verify import (
    OSC_HALF_CYCLES,
    change_segments,
    oscillation_half_cycles,
    score_try,
)
from tecctl.errors import ConfigError, LimitTrip

#: the setpoint changes of one trial, relative to the tuning setpoint (K)
SEARCH_PATTERN_K = (2.0, -1.0, 0.0, -1.0, -0.5)
SMOOTH_SAMPLES = 5
STIFF_START = 4.0
TAIL_S = 2.0
#: the tail's current ripple (A, std) above which a trial is penalised: the laser's drive sees it
MAX_TAIL_CURRENT_STD_A = 0.05
#: b and the log-parameters are kept inside these (a search never wanders into nonsense)
BOUNDS = np.array([[math.log(0.05), math.log(100.0)],   # Kp, A/K
                   [math.log(0.02), math.log(200.0)],   # Ti, s
                   [math.log(1e-3), math.log(2.0)],     # Td, s
                   [0.0, 1.0],                           # b, small changes
                   [math.log(0.01), math.log(200.0)],    # prefilter time (s), small changes
                   [0.0, 1.0],                           # b, large changes
                   [math.log(0.01), math.log(200.0)]])   # prefilter time (s), large changes
INITIAL_STEPS = np.array([math.log(2.0), math.log(2.0), math.log(2.0), 0.25, math.log(2.0),
                          0.25, math.log(2.0)])
#: the setpoint-change sizes (K) of the prefilter schedule: a change at or below SMALL_K stays
#: inside the current limit on these modules (linear), one at or above LARGE_K saturates it
SMALL_K, LARGE_K = 0.5, 2.0
#: the screen: this many Sobol points (at most a quarter of the budget) beside the two starts,
#: spread over these offsets
#: from the rule's θ (log-parameters; the weights span [0, 1]), then compass runs from the best
SCREEN_POINTS = 32
SCREEN_SPAN = np.array([[math.log(0.3), math.log(10.0)], [math.log(0.3), math.log(3.0)],
                        [math.log(0.3), math.log(3.0)], [0.0, 1.0], [math.log(0.3), math.log(3.0)],
                        [0.0, 1.0], [math.log(0.3), math.log(3.0)]])
COMPASS_STARTS = 2
#: trials the driver may stop (window or runaway watch) before the search stops too
MAX_TRIPS = 3
MIN_STEP = 0.04


def pattern_scenario(setpoint: float, hold_s: float, name: str = "gain-search") -> Scenario:
    """r + :data:`SEARCH_PATTERN_K` in turn, ``hold_s`` each after a 1 s hold at r."""
    sps = [(0.0, setpoint)] + [(1.0 + i * hold_s, setpoint + d)
                               for i, d in enumerate(SEARCH_PATTERN_K)]
    return Scenario(name, f"closed-loop gain search around {setpoint:g} °C",
                    1.0 + len(SEARCH_PATTERN_K) * hold_s, setpoint, sps)


def gains_at(base: TuneResult, theta: np.ndarray) -> TuneResult:
    """The tuning for θ = (ln Kp, ln Ti, ln Td, b, ln Tr, b', ln Tr') (the derivative filter is Td/N, at least one
    period as in the rules; the tracking time √(Ti·Td))."""
    kp, ti, td = (math.exp(float(x)) for x in theta[:3])
    b = float(np.clip(theta[3], 0.0, 1.0))
    tau_d = max(td / 10.0, float(base.test.get("period_dt_s", 0.01)))
    schedule = {"small_k": SMALL_K, "large_k": LARGE_K,
                "b_large": float(np.clip(theta[5], 0.0, 1.0)),
                "prefilter_large_s": math.exp(float(theta[6]))}
    return dataclasses.replace(base, method="closed-loop-search", rule="2dof-search", kp=kp,
                               ki=kp / ti, kd=kp * td, setpoint_weight=b, derivative_tau_s=tau_d,
                               tracking_time_s=math.sqrt(ti * td), verification=None,
                               searched=None, prefilter_s=math.exp(float(theta[4])),
                               schedule=schedule)


def theta_of(t: TuneResult) -> np.ndarray:
    ti = t.kp / t.ki if t.ki > 0 else 100.0
    td = max(t.kd / t.kp if t.kp > 0 else 0.0, 1e-3)
    tf = t.prefilter_s if t.prefilter_s is not None else ti
    sch = t.schedule or {}
    bl, tl = sch.get("b_large", t.setpoint_weight), sch.get("prefilter_large_s", tf)
    th = np.array([math.log(t.kp), math.log(ti), math.log(td), t.setpoint_weight, math.log(tf),
                   bl, math.log(tl)])
    return np.clip(th, BOUNDS[:, 0], BOUNDS[:, 1])


def smoothed(y: np.ndarray, n: int = SMOOTH_SAMPLES) -> np.ndarray:
    """Centred moving mean of ``y`` (shape (m,)), the ends with what is there."""
    if n <= 1 or y.size < n:
        return y
    k = np.ones(n)
    return np.convolve(y, k, "same") / np.convolve(np.ones_like(y), k, "same")


@dataclasses.dataclass
class Trial:
    theta: np.ndarray
    cost: float
    metrics: dict[str, float]


def trial_cost(t: np.ndarray, y: np.ndarray, u: np.ndarray, scen: Scenario,
               max_overshoot_k: float) -> tuple[float, dict[str, float]]:
    """The objective of one trial (``t``, ``y`` the scored cold side, ``u`` the current: shape
    (n,)): mean settling over the changes (s) plus penalties; and what went into it."""
    e = y - scen.setpoint_array(t)
    settle, over, pp, osc, ripple = [], [], [], [], []
    for step, m, tail in change_segments(t, scen, TAIL_S):
        settle.append(_settle(t[m], e[m], BAND_K))
        over.append(max(0.0, float(np.max(np.sign(step) * e[m]))))
        pp.append(float(np.ptp(e[tail])))
        osc.append(oscillation_half_cycles(e[tail]))
        ripple.append(float(np.std(u[tail])))
    hold = float(scen.setpoints[2][0] - scen.setpoints[1][0])
    each = [hold * 3.0 if math.isnan(s) else s for s in settle]
    worst = max(each)
    cost = (float(np.mean(each)) + 0.5 * 1e3 * max(0.0, max(over) - max_overshoot_k)
            + 0.5 * 1e3 * max(0.0, max(pp) - BAND_K)
            + 20.0 * max(0.0, max(ripple) - MAX_TAIL_CURRENT_STD_A)
            + (hold * 3.0 if max(osc) >= OSC_HALF_CYCLES else 0.0))
    return cost, {"settling_worst_s": worst, "overshoot_mk": 1e3 * max(over),
                  "tail_pp_mk": 1e3 * max(pp), "tail_current_std_ma": 1e3 * max(ripple),
                  "osc_half_cycles": float(max(osc))}


def search_gains(driver: Any, start: TuneResult, setpoint: float | None = None,
                 max_evals: int = 120, hold_s: float = 6.0, max_overshoot_k: float = 0.006,
                 check_hold_s: float = 20.0, check_overshoot_k: float = 0.010,
                 check_candidates: int = 4, dt: float = 0.01, preroll_s: float = 30.0,
                 progress: Callable[[int, int, float], None] | None = None
                 ) -> TuneResult | None:
    """Search 2-DOF PID gains on the *open* ``driver`` from the verified ``start`` (see the
    module docstring). Returns the verified result (``rule`` ``"2dof-search"``, its
    :class:`Verification` and the search's record in ``test["search"]``), or None when no
    candidate passed its check."""
    r = float(start.test.get("setpoint_c", 25.0) if setpoint is None else setpoint)
    scen = pattern_scenario(r, hold_s)
    board_preroll = 0.0 if isinstance(driver, PlantControls) else preroll_s
    seen: dict[tuple[float, ...], Trial] = {}
    trips: list[str] = []
    preroll = [board_preroll]  # the next trial's pre-roll: the first, and after a trip

    def evaluate(theta: np.ndarray) -> Trial:
        theta = np.clip(theta, BOUNDS[:, 0], BOUNDS[:, 1])
        key = tuple(np.round(theta, 6))
        if key in seen:
            return seen[key]
        try:
            out = run_closed_loop(driver, SearchedPid(gains_at(start, theta)), scen, dt=dt,
                                  preroll_s=preroll[0], leave_output_on=True)
        except LimitTrip as exc:
            # the driver stopped this trial (window or runaway watch) and disabled the output:
            # the gains are infeasible; a few such trials are a search, more are a module
            # that something is wrong with, and the search stops as every loop does
            trips.append(str(exc))
            if len(trips) > MAX_TRIPS:
                raise
            preroll[0] = board_preroll
            trial = Trial(theta, math.inf, {"trip": 1.0})
            seen[key] = trial
            return trial
        preroll[0] = 0.0
        cost, metrics = trial_cost(out.t, smoothed(out.tc_meas), out.current, scen,
                                   max_overshoot_k)
        trial = Trial(theta, cost, metrics)
        seen[key] = trial
        if progress is not None:
            progress(len(seen), max_evals, min(x.cost for x in seen.values()))
        return trial

    # a seeded quasi-random screen around the rule's gains, then compass refinement from the
    # best screened points (the objective has several local optima: one compass run from the
    # rule's gains ends in the nearest)
    rule = theta_of(start)
    stiff = rule.copy()
    stiff[0] += math.log(STIFF_START)
    stiff[3] = stiff[5] = 0.5
    screen = [rule, stiff]
    n_screen = min(SCREEN_POINTS, max_evals // 4)
    if n_screen:
        from scipy.stats import qmc

        # drawn as a whole power-of-two set (Sobol's balance), used as far as the budget goes
        unit = qmc.Sobol(d=len(rule), scramble=True, seed=0).random_base2(
            max(1, math.ceil(math.log2(n_screen))))[:n_screen]
        lo, hi = SCREEN_SPAN[:, 0], SCREEN_SPAN[:, 1]
        for x in unit:
            th = rule + lo + x * (hi - lo)
            th[[3, 5]] = x[[3, 5]]  # the weights over their whole range
            screen.append(th)
    for th in screen:
        evaluate(th)
    starts = [t.theta for t in sorted(seen.values(), key=lambda x: x.cost)[:COMPASS_STARTS]]
    for i, th0 in enumerate(starts):
        budget = len(screen) + (max_evals - len(screen)) * (i + 1) // len(starts)
        best = evaluate(th0)
        steps = INITIAL_STEPS.copy()
        while len(seen) < budget and steps.max() > MIN_STEP:
            improved = False
            for k in range(len(steps)):
                for sign in (1.0, -1.0):
                    if len(seen) >= budget:
                        break
                    theta = best.theta.copy()
                    theta[k] += sign * steps[k]
                    trial = evaluate(theta)
                    if trial.cost < best.cost:
                        best, improved = trial, True
                        break
                if len(seen) >= budget:
                    break
            if not improved:
                steps *= 0.5

    ranked = sorted(seen.values(), key=lambda x: x.cost)
    if not math.isfinite(ranked[0].cost):
        return None
    check = pattern_scenario(r, check_hold_s, "gain-search-check")
    criteria = {"band_k": BAND_K, "max_overshoot_k": check_overshoot_k,
                "max_settling_s": 0.5 * check_hold_s, "osc_window_s": 5.0}
    ver = Verification(getattr(driver, "name", type(driver).__name__), r, SEARCH_PATTERN_K[0],
                       check_hold_s, {**criteria, "pattern_k": float(len(SEARCH_PATTERN_K))})
    record = {"evals": len(seen), "hold_s": hold_s, "max_overshoot_mk": 1e3 * max_overshoot_k,
              "pattern_k": list(SEARCH_PATTERN_K), "screened": len(screen),
              "starts": [list(map(float, s)) for s in starts],
              "best_cost": ranked[0].cost, "best_metrics": ranked[0].metrics}
    record["trips"] = trips
    for trial in [t for t in ranked if math.isfinite(t.cost)][:check_candidates]:
        cand = gains_at(start, trial.theta)
        try:
            out = run_closed_loop(driver, SearchedPid(cand), check, dt=dt,
                                  preroll_s=preroll[0], leave_output_on=True)
        except LimitTrip as exc:  # stopped by the driver: not these gains
            trips.append(str(exc))
            if len(trips) > MAX_TRIPS:
                raise
            preroll[0] = board_preroll
            continue
        preroll[0] = 0.0
        tc = out.tc_true if out.tc_true is not None else out.tc_meas
        metrics, failures = score_try(out.t, tc, check, criteria)
        ver.tries.append(VerifyTry(cand.kp, cand.ki, cand.kd, cand.tracking_time_s, 1.0,
                                   {**metrics, "search_cost": trial.cost}, failures))
        if not failures:
            test = {**start.test, "search": record}
            return dataclasses.replace(cand, verification=ver, test=test)
    return None


class SearchedPid(AutotunedPid):
    """The PID of a closed-loop gain search (:func:`search_gains`) behind its prefilter, whose
    weight b and time constant follow the size of the last setpoint change (the tuning's
    ``schedule``): a change that saturates the current wants a different shaping than one the
    loop follows linearly, and one fixed prefilter trades the one for the other."""

    name = "searched-pid"

    def __init__(self, tuning: TuneResult) -> None:
        super().__init__(tuning)
        self._small = (self.b, self.prefilter_s)
        self._r_last: float | None = None

    def reset(self, measurement: float, current: float) -> None:
        super().reset(measurement, current)
        self._r_last = None
        self.b, self.prefilter_s = self._small

    def update(self, setpoint: float, measurement: float, current: float, dt: float) -> float:
        sch = self.tuning.schedule
        if sch is not None and self._r_last is not None and setpoint != self._r_last:
            w = min(max((abs(setpoint - self._r_last) - sch["small_k"])
                        / (sch["large_k"] - sch["small_k"]), 0.0), 1.0)
            b0, t0 = self._small
            self.b = b0 + w * (sch["b_large"] - b0)
            self.prefilter_s = math.exp(math.log(t0) + w * (math.log(sch["prefilter_large_s"])
                                                   - math.log(t0)))
        self._r_last = setpoint
        return super().update(setpoint, measurement, current, dt)


def _build_searched(res: ControllerResources, _state: object) -> SearchedPid:
    assert res.tuning is not None  # the registry checks GAINS
    if res.tuning.searched is None or not res.tuning.searched.verified:
        raise ConfigError("controller 'searched-pid' needs a gains file with a verified "
                          "closed-loop search; re-run `tecctl tune --out FILE --force` (the "
                          "search is on by default) on the driver in use")
    return SearchedPid(res.tuning.searched)


register(ControllerSpec("searched-pid", frozenset({GAINS}), _build_searched,
                        "tecctl's 2-DOF PID, gains found by a closed-loop search on the driver "
                        "(tecctl tune), verified"))
