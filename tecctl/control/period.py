"""The control period a link can carry (``tecctl control --period``).

A cycle of the loop costs the link :meth:`tecctl.driver.Driver.cycle_cost_s` (the MeCom board at
57600 baud: three transactions, ~24 ms) before the host has computed anything. A period is
*sustainable* when that cost fits in :data:`LINK_BUDGET_FRACTION` of it: the rest is the host's
(the controller's compute, the scheduler's wake-up, a retried reply's slack).

A link whose current readback is a transaction of its own (MeCom: 1020 beside 1000) may skip it
on most cycles (:meth:`tecctl.driver.Driver.set_current_readback_every`): a period the full cycle
does not fit is then sustainable when the cycle without the readback fits the budget, the cycle
with it fits the period, and it comes at most once every :data:`READBACK_MIN_EVERY` cycles (such
a cycle may overrun its period by its host time: that keeps them to
:data:`READBACK_OVERRUN_SHARE` of the cycles, half the loop's 1 % overrun allowance) and at
least once every :data:`READBACK_MAX_GAP_S` (the bound on how stale the over-limit current check
may be; the runaway watch itself runs on every Tc reading and the commanded current).

On a board the host's own lateness counts too: before choosing, :func:`host_lateness_s` sleeps
on the driver's clock for :data:`HOST_PROBE_S` and takes the p99 of how late it woke; the link's
budget of a period shrinks by :data:`HOST_MARGIN` times that (a loaded line PC that wakes 7 ms late
cannot run a 25 ms loop whose link takes 16 ms, an idle one can). On a virtual clock it is 0.

``auto`` picks the shortest period on :data:`PERIOD_LADDER` that is sustainable. The ladder holds
the divisors of the sweep's 0.1 s period from the 10 ms the controllers were designed at, and
multiples of 0.1 s beyond: a surrogate hybrid's lags (0.5 s) and its training decimation stay a
whole number of periods, so every controller is built at exactly the period it runs at.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from tecctl.errors import ConfigError

#: the share of a period the link may take (the rest is the host's)
LINK_BUDGET_FRACTION = 0.8
#: the periods ``auto`` chooses from (s), fastest first: 10 ms is the design rate
PERIOD_LADDER = (0.01, 0.02, 0.025, 0.05, 0.1, 0.2, 0.25, 0.5, 1.0)
DESIGN_PERIOD_S = PERIOD_LADDER[0]
#: the most share of a run's cycles that may carry a current readback that overruns the budget
READBACK_OVERRUN_SHARE = 0.005
READBACK_MIN_EVERY = round(1 / READBACK_OVERRUN_SHARE)
#: a sparse readback still measures the current at least this often (s)
READBACK_MAX_GAP_S = 5.0
#: the host probe: this long, waking every HOST_PROBE_STEP_S; the budget loses HOST_MARGIN x p99
HOST_PROBE_S = 0.2
HOST_PROBE_STEP_S = 0.005
HOST_MARGIN = 2.0


@dataclass(frozen=True)
class PeriodChoice:
    """The period a run uses (s) and one line saying why."""

    period_s: float
    cycle_cost_s: float
    reason: str
    #: read the actual current on every this-many-th cycle (1: every cycle)
    readback_every: int = 1

    def to_dict(self) -> dict[str, float | str]:
        return {"period_s": self.period_s, "link_cycle_cost_ms": 1e3 * self.cycle_cost_s,
                "period_reason": self.reason, "current_readback_every": self.readback_every}

    def apply(self, driver: Any) -> Any:
        """``driver`` set to this choice's current readback; returns it."""
        driver.set_current_readback_every(self.readback_every)
        return driver


def min_period_s(cycle_cost_s: float) -> float:
    """The shortest period (s) a link whose cycle costs ``cycle_cost_s`` sustains."""
    return cycle_cost_s / LINK_BUDGET_FRACTION


def host_lateness_s(clock: Any, probe_s: float = HOST_PROBE_S,
                    step_s: float = HOST_PROBE_STEP_S) -> float:
    """The p99 of how late (s) the host wakes from ``clock.sleep_until`` over ``probe_s``, one
    wake-up every ``step_s`` (0 on a virtual clock, which never wakes late)."""
    t0 = clock.now()
    late = []
    for k in range(1, round(probe_s / step_s) + 1):
        target = t0 + k * step_s
        clock.sleep_until(target)
        late.append(max(0.0, clock.now() - target))
    if not late:
        return 0.0
    late.sort()
    return float(late[min(len(late) - 1, math.ceil(0.99 * len(late)) - 1)])


def readback_every(period_s: float, cycle_cost_s: float, readback_cost_s: float = 0.0,
                   host_s: float = 0.0) -> int | None:
    """On every how many cycles a loop at ``period_s`` may read the current (1: every cycle)
    when a full cycle costs ``cycle_cost_s`` and its current readback ``readback_cost_s`` of
    that, the host keeping ``host_s`` of every period for itself (see the module docstring);
    None when the period is not sustainable."""
    budget = LINK_BUDGET_FRACTION * period_s - host_s
    if cycle_cost_s <= budget + 1e-12:
        return 1
    sparse = cycle_cost_s - readback_cost_s
    if readback_cost_s <= 0 or cycle_cost_s > period_s - host_s or sparse >= budget:
        return None
    # the mean cost of a cycle fits the budget, and readback cycles are rare enough
    every = max(READBACK_MIN_EVERY, math.ceil(readback_cost_s / (budget - sparse)))
    return every if every * period_s <= READBACK_MAX_GAP_S + 1e-9 else None


def choose_period(cycle_cost_s: float, requested: float | None, link: str,
                  readback_cost_s: float = 0.0, host_s: float = 0.0) -> PeriodChoice:
    """``requested`` (s) if the link sustains it, else a :class:`ConfigError`; None (``auto``):
    the fastest sustainable period of :data:`PERIOD_LADDER`. ``link`` names the link in the
    lines (``"mecom at 57600 baud"``); ``readback_cost_s`` is what of a cycle the current
    readback costs, where the driver can skip it (:func:`readback_every`); ``host_s`` what of
    every period the host keeps (:data:`HOST_MARGIN` x :func:`host_lateness_s` on a board)."""
    if not (math.isfinite(cycle_cost_s) and cycle_cost_s >= 0):
        raise ValueError(f"cycle cost must be a finite number >= 0 s, got {cycle_cost_s}")
    floor = min_period_s(cycle_cost_s)
    cost = (f"the link ({link}) needs {1e3 * cycle_cost_s:.1f} ms a cycle and may take "
            f"{100 * LINK_BUDGET_FRACTION:.0f} % of a period"
            + (f" less {1e3 * host_s:.1f} ms for this host (its wake-up lateness)"
               if host_s > 0 else ""))

    def sparse_note(p: float, every: int) -> str:
        if every == 1:
            return ""
        return (f", reading the actual current every {every}th cycle (every {every * p:g} s; "
                f"{1e3 * (cycle_cost_s - readback_cost_s):.1f} ms a cycle without it)")

    if requested is not None:
        every = readback_every(requested, cycle_cost_s, readback_cost_s, host_s)
        if every is None:
            fits = next((p for p in PERIOD_LADDER
                         if readback_every(p, cycle_cost_s, readback_cost_s, host_s) is not None), None)
            hint = f"use --period {fits:g} or longer" if fits is not None else "no period fits"
            raise ConfigError(f"--period {requested:g} s is too short: {cost} "
                              f"(>= {1e3 * floor:.1f} ms reading the current every cycle); "
                              f"{hint}, or --period auto")
        return PeriodChoice(requested, cycle_cost_s, f"--period {requested:g} s as requested"
                            + (f"; {cost}" if cycle_cost_s > 0 else "")
                            + sparse_note(requested, every), every)
    for p in PERIOD_LADDER:
        every = readback_every(p, cycle_cost_s, readback_cost_s, host_s)
        if every is not None:
            why = (f"{cost}: {1e3 * p:g} ms is the fastest period it sustains"
                   + sparse_note(p, every) if cycle_cost_s > 0
                   else f"{1e3 * p:g} ms, the design period (the link costs nothing)")
            return PeriodChoice(p, cycle_cost_s, why, every)
    raise ConfigError(f"no control period up to {PERIOD_LADDER[-1]:g} s fits: {cost}")


def link_name(driver_name: str, driver: Any) -> str:
    """How the period lines name a driver's link (``"mecom at 57600 baud"``)."""
    speed = getattr(driver, "baud", None)
    return driver_name + (f" at {speed} baud" if speed else "")


def choose_driver_period(driver: Any, requested: float | None, driver_name: str
                         ) -> PeriodChoice:
    """:func:`choose_period` for ``driver`` (not yet open: its link's cost is computed, not
    measured; the host's lateness is, on the driver's clock, where the link costs anything),
    as ``control`` and ``tune`` pick their period."""
    cost = driver.cycle_cost_s()
    host = HOST_MARGIN * host_lateness_s(driver.clock) if cost > 0 else 0.0
    return choose_period(cost, requested, link_name(driver_name, driver),
                         driver.current_readback_cost_s(), host)


def require_sweep_period(driver: Any, period_s: float, driver_name: str) -> None:
    """A ConfigError unless ``driver``'s link carries a sweep at ``period_s``: a sweep cycle is
    one reading (the current measured every time: a fit and the acceptance checks read it) and
    one command, :meth:`~tecctl.driver.Driver.cycle_cost_s`, within the budget."""
    cost = driver.cycle_cost_s()
    if period_s < min_period_s(cost):
        fits = next((p for p in PERIOD_LADDER if p >= min_period_s(cost)), None)
        raise ConfigError(
            f"the profile's sample period {1e3 * period_s:g} ms is too short for the link "
            f"({link_name(driver_name, driver)}): a sweep cycle (read + set) needs "
            f"{1e3 * cost:.1f} ms and may take {100 * LINK_BUDGET_FRACTION:.0f} % of a period"
            + (f"; use a profile sampled at {fits:g} s or longer, or a faster link"
               if fits is not None else ""))


def parse_period(text: str) -> float | None:
    """``--period``: ``auto`` (None) or seconds in (0, 1]; a ConfigError otherwise."""
    if text.strip().lower() == "auto":
        return None
    try:
        value = float(text)
    except ValueError:
        raise ConfigError(f"--period must be 'auto' or seconds, got {text!r}") from None
    if not (math.isfinite(value) and 0 < value <= PERIOD_LADDER[-1]):
        raise ConfigError(f"--period must be in (0, {PERIOD_LADDER[-1]:g}] s, got {text}")
    return value


def same_period(a_s: float, b_s: float) -> bool:
    """Whether two periods (s) are the same one (to a microsecond: files hold decimals)."""
    return abs(a_s - b_s) < 1e-6


def require_gains_period(gains_period_s: float, run_period_s: float, controller: str,
                         source: str) -> None:
    """A ConfigError unless gains verified at ``gains_period_s`` (from ``source``, a gains file)
    run at ``run_period_s``: the rule's gains and the search's were chosen and checked in closed
    loop at their period, and a PID's discrete behaviour at another is not what was checked."""
    if same_period(gains_period_s, run_period_s):
        return
    raise ConfigError(
        f"{controller}: the gains in {source} were verified at a {1e3 * gains_period_s:g} ms "
        f"period, this run is at {1e3 * run_period_s:g} ms: re-tune at this period (`tecctl "
        f"tune --period {run_period_s:g}`), or pass --period {gains_period_s:g} if the link "
        f"carries it")


def no_verified_controller(run_period_s: float, why: str) -> ConfigError:
    """``auto``'s refusal when nothing at hand is verified at ``run_period_s`` (``why``: what
    it passed over)."""
    return ConfigError(
        f"auto: no controller is verified at the run's {1e3 * run_period_s:g} ms period "
        f"({why}; the paper's pid holds at 10 ms): tune at this period (`tecctl tune "
        f"--period {run_period_s:g}`) and pass --gains, or run -c pid knowingly")


def pid_covers(run_period_s: float) -> bool:
    """Whether the paper's fixed ``pid`` (gains for 100 Hz) is verified at ``run_period_s``:
    at the design period or faster."""
    return run_period_s <= DESIGN_PERIOD_S + 1e-9
