"""A time-optimal settling reference under an overshoot limit, on ANY simulated module plant.

:mod:`tecctl.control.bounds` brackets the time-optimal settling on tecctl's own three-node
:class:`~tecctl.plant.params.PlantParams`; the foreign families (:mod:`tecctl.plant.foreign`)
have no such parameters. This module needs nothing but simulation of the true plant through
:class:`~tecctl.plant.protocol.ModulePlant` (``step``, ``truth``, ``settle`` and
``snapshot``/``restore``), noise-free, from the settled state at ``tc0``, and scores the true
temperature of the sensed node (``truth()['tc']``, what the closed-loop metrics score).

What is computed (:func:`step_reference`), for a setpoint change ``tc0 -> r`` with the current
within ±``limit_a`` and changed only every control period (10 ms):

- ``reach_s``: the first time the sensed node can reach the ±10 mK band at all — the plant driven
  at the full current toward ``r``. A **lower bound** on any controller's settling *provided*
  the sensed node's rate of change grows monotonically with the current over the rise (true of
  the Peltier/Joule heat on a junction node and the conduction chains behind it within the drive
  range; assumed, not proved, for every family), so it is reported, not relied on.
- ``settling_s``: the fastest settling (last exit from ±10 mK, staying inside to the end of the
  horizon) with the overshoot past ``r`` held to ``overshoot_k`` (20 mK), over three input
  classes searched at the control period:

  * *bang–hold*: full current toward ``r`` for k1 periods, then the holding current of ``r``;
  * *bang–bang–hold*: full current for k1 periods, full current the other way for k2 ≤ k1
    periods, then the holding current;
  * *greedy dead-beat* (:func:`greedy_tail`): every period the current that, held ``lookahead``
    periods (1, 4, 16), lands the sensed node on ``r`` (lookahead 1 is bounds.py's upper end, on
    any plant; a longer one tames a node the current reaches only through another, where
    one-period dead-beat rings); once in the band for 1 s the 16-period law recomputes only
    every 10 periods (still an admissible input).

  It is an **achievable reference, an upper bound on the true optimum** (the optimum over all
  admissible inputs is no later), not a lower bound: a controller may beat it with a third
  switch or a shaped tail. The true time-optimal settling under the same limit lies in
  [``reach_s``, ``settling_s``] (the lower end under the monotonicity above). On tecctl's own
  presets :func:`tecctl.control.bounds.settling_bracket` certifies a bracket without the overshoot
  limit; tests/test_bounds_sim.py checks the two agree where they must.

Search: the greedy laws first (their best settling prunes the rest); then k1 runs over every
period until the full-current rise itself overshoots the limit (no continuation can then undo
it); for each k1, k2 grows until a candidate undershoots out of the band after its switch (more
reverse current only lowers the trajectory further: the same monotonicity). Each candidate branches from a snapshot of its prefix, and its hold tail stops as
soon as it overshoots or leaves the band later than the best settling so far (it cannot win
then), so only improving candidates are simulated to the horizon.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from tecctl.plant.protocol import ModulePlant

BAND_K = 0.010
OVERSHOOT_K = 0.020
#: the greedy law's lookaheads tried (periods the candidate current is held in its prediction)
GREEDY_LOOKAHEADS = (1, 4, 16)
#: once the greedy law has held the band this long (s), a law of lookahead >= COARSE_PERIODS
#: recomputes its current only every COARSE_PERIODS periods (an admissible input too; the slow
#: drift left needs no faster action)
COARSE_AFTER_S = 1.0
COARSE_PERIODS = 10


@dataclass
class StepReference:
    """The result of :func:`step_reference` (times in s from the setpoint change, °C, A).

    :param method: the input class of the best settling ("bang-hold", "bang-bang-hold" or
        "greedy dead-beat (…)"); "" when none settles.
    :param u_first: the current of the first phase (the full current toward the setpoint).
    :param k1: for the bang classes, periods at ``u_first``; ``k2``: periods at ``-u_first``
        after it (0: bang–hold); then ``u_hold`` to the end.
    """

    tc0: float
    r: float
    period_s: float
    horizon_s: float
    limit_a: float
    band_k: float
    overshoot_limit_k: float
    u_start: float
    u_hold: float
    u_first: float
    reach_s: float
    settling_s: float
    overshoot_k: float
    method: str
    k1: int
    k2: int
    candidates: int
    notes: list[str] = field(default_factory=list)
    #: the best input's current in each control period (A), shape (horizon periods,)
    currents: list[float] = field(default_factory=list)

    @property
    def found(self) -> bool:
        return math.isfinite(self.settling_s)

    def to_dict(self) -> dict[str, Any]:
        """The JSON-able summary (without the current schedule)."""
        d = {k: v for k, v in self.__dict__.items() if k != "currents"}
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                for k, v in d.items()}


class _Sim:
    """The plant stepped one control period at a time, scoring the sensed node's true value."""

    def __init__(self, plant: ModulePlant, period_s: float) -> None:
        self.plant = plant
        self.n = max(1, round(period_s / plant.dt))
        self.duration = self.n * plant.dt
        self.periods = 0

    def step(self, current: float) -> float:
        self.plant.step(current, self.duration)
        self.periods += 1
        return float(self.plant.truth(current)["tc"])


def step_reference(plant: ModulePlant, tc0: float, r: float, *, period_s: float = 0.01,
                   limit_a: float = 1.5, band_k: float = BAND_K,
                   overshoot_k: float = OVERSHOOT_K, horizon_s: float = 60.0) -> StepReference:
    """The settling reference of the change ``tc0 -> r`` on ``plant`` (see the module doc).

    The plant is left in an unspecified state (settle or reset it before using it again).

    :param plant: the true module (any :class:`ModulePlant`); it is settled at ``tc0`` here.
    :param horizon_s: how long after the change "stays in the band" is checked: use the scored
        record's length after the change (the step scenario's 60 s), so the reference is judged
        as a controller is.
    :raises ValueError: no current within the plant's range holds ``tc0`` or ``r``.
    """
    if r == tc0:
        raise ValueError("the setpoint change must be non-zero")
    sim = _Sim(plant, period_s)
    dt = sim.duration
    n_horizon = round(horizon_s / dt)
    u_hold = float(plant.settle(r))  # only its current: the plant is settled at tc0 next
    u_start = float(plant.settle(tc0))
    start = plant.snapshot()
    sign = 1.0 if r > tc0 else -1.0
    u_first = sign * limit_a
    notes: list[str] = []

    # the full-current rise: every prefix state, until it overshoots the limit (or the horizon)
    prefix = [start]
    errors = [sign * (tc0 - r)]  # signed toward r: > 0 past the setpoint
    reach = math.nan
    while len(prefix) <= n_horizon:
        e = sign * (sim.step(u_first) - r)
        if math.isnan(reach) and e >= -band_k:
            reach = len(prefix) * dt
        if e > overshoot_k:
            break
        prefix.append(plant.snapshot())
        errors.append(e)
    if math.isnan(reach):
        notes.append("the full current never reaches the band within the horizon")

    # the greedy dead-beat laws first: where they settle, their time prunes the bang search
    best_k = n_horizon  # the settling (periods) to beat; a candidate must settle before it
    best: tuple[int, int, float] | None = None
    method, greedy_peak, greedy_currents = "", math.nan, []
    for lookahead in GREEDY_LOOKAHEADS:
        st, peak_g, cur = greedy_tail(plant, tc0, r, lookahead=lookahead, period_s=period_s,
                                    limit_a=limit_a, band_k=band_k, overshoot_k=overshoot_k,
                                    horizon_s=horizon_s, beat_s=best_k * dt)
        if math.isfinite(st) and round(st / dt) < best_k:
            best_k, greedy_peak, greedy_currents = round(st / dt), peak_g, cur
            method = f"greedy dead-beat (lookahead {lookahead} periods)"
    candidates = 0

    def tail(k0: int, errs: list[float]) -> tuple[str, int, float]:
        """Hold ``u_hold`` from period ``k0`` (the plant at the end of the prefix whose errors
        are ``errs``) to the horizon: ('ok', last period out of the band, overshoot) or a
        rejection ('over', 'under' or 'late': out of the band at or after the best)."""
        last_out = max((k for k, e in enumerate(errs) if abs(e) > band_k), default=-1)
        peak = max(0.0, *errs)
        if peak > overshoot_k:
            return "over", last_out, peak
        for k in range(k0 + 1, n_horizon + 1):
            e = sign * (sim.step(u_hold) - r)
            if e > overshoot_k:
                return "over", last_out, peak
            if abs(e) > band_k:
                if k >= best_k:
                    return "under" if e < 0 else "late", last_out, peak
                last_out = k
            peak = max(peak, e)
        return "ok", last_out, peak

    for k1 in range(len(prefix)):
        k2 = 0
        errs = errors[:k1 + 1]
        plant.restore(prefix[k1])
        while k2 <= k1:
            if k2 > 0:  # the reverse phase one period longer
                errs.append(sign * (sim.step(-u_first) - r))
            if errs[-1] > overshoot_k:
                break  # the prefix itself overshoots; a longer one as well
            if max((k for k, e in enumerate(errs) if abs(e) > band_k), default=-1) >= best_k:
                break  # the prefix itself is out of the band too late; a longer one as well
            branch = plant.snapshot()
            candidates += 1
            verdict, last_out, peak = tail(k1 + k2, errs)
            if verdict == "ok" and last_out + 1 < best_k:
                best_k, best = last_out + 1, (k1, k2, peak)
                method = "bang-bang-hold" if k2 else "bang-hold"
            # below the band too late: more reverse current only lowers the trajectory; and
            # without a forward pulse a reverse one only moves away from r
            if verdict == "under" or k1 == 0:
                break
            plant.restore(branch)
            k2 += 1
    settling = best_k * dt if method else math.nan
    k1, k2, peak = best if best is not None else (0, 0, greedy_peak)
    if best is not None:
        currents = [u_first if k < k1 else -u_first if k < k1 + k2 else u_hold
                    for k in range(n_horizon)]
    else:
        currents = greedy_currents
    if not method:
        notes.append("no searched input settles within the horizon under the overshoot limit")
    return StepReference(tc0=tc0, r=r, period_s=dt, horizon_s=n_horizon * dt, limit_a=limit_a,
                         band_k=band_k, overshoot_limit_k=overshoot_k, u_start=u_start,
                         u_hold=u_hold, u_first=u_first, reach_s=reach, settling_s=settling,
                         overshoot_k=peak, method=method, k1=k1, k2=k2,
                         candidates=candidates, notes=notes, currents=currents)


def greedy_tail(plant: ModulePlant, tc0: float, r: float, *, lookahead: int = 1,
                period_s: float = 0.01, limit_a: float = 1.5, band_k: float = BAND_K,
                overshoot_k: float = OVERSHOOT_K, horizon_s: float = 60.0,
                beat_s: float = math.inf) -> tuple[float, float, list[float]]:
    """The greedy dead-beat law on the true plant, generalised to any :class:`ModulePlant`: every
    period, the current within ±``limit_a`` that, held for ``lookahead`` periods, puts the sensed
    node's true temperature on ``r`` (bisection on the simulated map, which rises with the
    current), applied for one period. ``lookahead`` 1 is :func:`tecctl.control.bounds.
    settling_bracket`'s upper end; more periods tame a sensed node the current reaches only
    through another node (where one-period dead-beat rings). Returns (settling s, overshoot K,
    currents A shape (n,)); settling NaN where it overshoots the limit or is out of the band
    at or after ``beat_s`` (it cannot beat that, so it is not simulated further)."""
    sim = _Sim(plant, period_s)
    dt = sim.duration
    n = round(horizon_s / dt)
    plant.settle(tc0)
    sign = 1.0 if r > tc0 else -1.0
    last_out, peak = 0, 0.0
    currents: list[float] = []
    u_prev: float | None = None
    # only a law that plans its current for that long may hold it that long
    coarse_from = round(COARSE_AFTER_S / dt) if lookahead >= COARSE_PERIODS else n + 1

    def lands(u: float, at: Any) -> float:
        plant.restore(at)
        for _ in range(lookahead):
            plant.step(u, dt)
        return float(plant.truth(u)["tc"]) - r

    for k in range(1, n + 1):
        if u_prev is not None and k - last_out > coarse_from and k % COARSE_PERIODS:
            u = u_prev  # coarse phase: hold the last current between recomputations
            e = sign * (sim.step(u) - r)
            currents.append(u)
            if e > overshoot_k:
                return math.nan, e, currents
            peak = max(peak, e)
            if abs(e) > band_k:
                last_out = k
                if k * dt >= beat_s:
                    return math.nan, peak, currents
            continue
        here = plant.snapshot()
        # bracket: around the last current once it is off the limits (it moves little then)
        lo, hi = -limit_a, limit_a
        if u_prev is not None and abs(u_prev) < limit_a:
            lo, hi = max(-limit_a, u_prev - 0.05), min(limit_a, u_prev + 0.05)
            if lands(lo, here) > 0:
                lo = -limit_a
            if lands(hi, here) < 0:
                hi = limit_a
        if lands(lo, here) >= 0:
            u = lo
        elif lands(hi, here) <= 0:
            u = hi
        else:
            for _ in range(24 if hi - lo > 0.2 else 12):
                mid = 0.5 * (lo + hi)
                if lands(mid, here) > 0:
                    hi = mid
                else:
                    lo = mid
            u = 0.5 * (lo + hi)
        plant.restore(here)
        e = sign * (sim.step(u) - r)
        currents.append(u)
        u_prev = u
        if e > overshoot_k:
            return math.nan, e, currents
        peak = max(peak, e)
        if abs(e) > band_k:
            last_out = k
            if k * dt >= beat_s:
                return math.nan, peak, currents
    return (last_out + 1) * dt if last_out else 0.0, peak, currents


def replay(plant: ModulePlant, ref: StepReference) -> tuple[list[float], list[float]]:
    """Re-simulate ``ref``'s currents on a plant settled at ``ref.tc0`` without snapshots: the
    sensed node's true error (K, signed toward the setpoint, shape (n + 1,), from the change on)
    and the currents (A, shape (n,)). An independent check of what :func:`step_reference`
    reports."""
    sim = _Sim(plant, ref.period_s)
    plant.settle(ref.tc0)
    sign = 1.0 if ref.r > ref.tc0 else -1.0
    currents = ref.currents
    errs = [sign * (ref.tc0 - ref.r)] + [sign * (sim.step(u) - ref.r) for u in currents]
    return errs, currents


def settle_and_overshoot(errs: list[float], period_s: float, band_k: float = BAND_K
                         ) -> tuple[float, float]:
    """(settling s, overshoot K) of a signed error record from the change on (shape (n + 1,))."""
    out = [k for k, e in enumerate(errs) if abs(e) > band_k]
    return ((out[-1] + 1) * period_s if out else 0.0), max(0.0, *errs)
