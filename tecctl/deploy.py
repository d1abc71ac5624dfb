"""Deploy a module's verified gains into its board's own temperature loop (``tecctl deploy``).

A calibrated module on a line usually holds its temperature on its own board, not on a host. On an
*open* driver with :class:`~tecctl.driver.OnBoardLoop`, :func:`deploy_to_board`

1. reads what the board holds (to put it back if the deploy fails);
2. writes the gains (Kp A/K, Ti = Kp/Ki s, Td = Kd/Kp s), the target and the limits, and reads
   every value back (a board that stores something else fails here, before it drives anything);
3. selects the board's own controller and verifies it with a closed-loop step read back from the
   board at the host's rate: it holds the target for ``preroll_s``, steps to target + ``step_k``
   and back, ``hold_s`` each (:func:`tecctl.control.verify.check_scenario`'s pattern), scored
   with :func:`tecctl.control.verify.score_try` — the same criteria as ``tecctl tune``'s check;
4. passing: leaves the board's loop running at the target only when asked (``leave_running``),
   else turns its output off; then, only when asked, saves the configuration to flash.
   Failing (or any error on the way): output off and the board's previous gains, target and
   voltage limit written back; nothing is saved to flash.

What the board cannot take from a tuning is dropped and said so (:class:`DeployPlan`): the
setpoint weight b and its prefilter (a board's PID acts on the plain error), a searched tuning's
(b, prefilter) schedule, tecctl's derivative-filter and anti-windup time constants (the board
has its own).

**The ramp that stands in for the prefilter** (:func:`ramp_for`): a board with a setpoint ramp
(MeCom's Coarse Temp Ramp) is given the rate whose ramp lags a step of the verify's size as much,
on average, as the dropped prefilter does: the weighted prefilter
r_w = b r + (1 − b) r_f, r_f = r/(Tr s + 1), lags a step Δ by (1 − b)·Δ·Tr (its area), a ramp at
rate R by Δ²/(2R), so R = |Δ| / (2 (1 − b) Tr). The verify runs with it (it is written with the
gains), so what passes is what the board then does; a target change of another size ramps at the
same rate (a larger one takes longer than the prefilter would, a smaller one less). A board that
has no ramp (its read-back reports none) is verified without, and the plan says so.

A ramp is not the prefilter: it cannot cancel the PI zero. The overshoot after a ramp grows
about in proportion to its rate until the ramp is fast enough to saturate the current, and then
falls back to the plain PID's (``benchmarks/reports/deploy.md`` measures it), so no one rate
can be derived that both passes and settles fastest.

**The board search: gains for the board's own loop.** The gains file's Kp/Ti/Td were tuned (and
checked) for the host's 2-DOF loop; the board runs them as a plain PID, which overshoots more.
So a deploy searches, on the board's own loop and scored by its verify, a small bounded
neighbourhood of them (:class:`_BoardSearch`; ``board_search``, ``board_evals``):

1. **gains**, at the ladder's fastest ramp (:data:`RAMP_LADDER` [0]: one that saturates the
   current on the verify step, so the plain PID's response): a compass search in steps of
   :data:`GAIN_STEP` on Kp, Ti and Td (Td only where the gains have one), at most
   :data:`GAIN_STEPS_MAX` steps each way from the file's; from the file's gains, it tries the
   neighbours (the last move's direction first) and moves to the first one that is better —
   a pass beats a failure, a pass another by settling (worst of the two changes, into
   ±10 mK) at least :data:`SETTLE_MARGIN_S` sooner, a
   failure by how far it misses the criteria (:func:`violation`) — until none is;
2. **the ramp ladder**, only while nothing has passed and the miss was on overshoot: the rule's
   rate times :data:`RAMP_LADDER` [1:] on the best gains found, slower each time, the first
   pass ending it: a slower ramp trades settling for overshoot, it is the fallback (the
   benchmark's fixed-rate sweep: where the fastest rate passes, no slower one settles sooner).
   Any other failure (settling, oscillation) ends it, a slower ramp cannot mend it.

Every trial is one verify step on the board (pre-roll, then the two holds: ``preroll_s + 1 +
2 hold_s`` of board time, 71 s at the defaults), at most ``board_evals`` of them in all; every
one is recorded (:attr:`DeployResult.tries`). The fastest passing trial is kept: written again
(and read back) if it was not the last, and only it is ever left running or flashed. Without
the board search (``--no-board-search``) the file's gains go down the ramp ladder alone, as
before. A rate given with ``--ramp`` is tried alone (the gains search runs at it).

**Every way out** leaves the output off and the board's previous settings written back: a
failing verify, and an error on the way (a safety trip, the link lost: then the port is opened
once more to put the board back; :attr:`DeployResult.error` says what happened and
:attr:`DeployResult.exception` is raised again by the caller once the record holds the row).

:func:`host_step` runs the same step with the same gains as a plain host-side PID, for comparison
(``benchmarks/deploy.py``).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tecctl.control.metrics import BAND_K
from tecctl.control.scenarios import Scenario
from tecctl.control.tuning import TuneResult
from tecctl.control.verify import OSC_HALF_CYCLES, STEP_AT_S, check_scenario, score_try
from tecctl.driver import BoardLoopSettings, Driver, OnBoardLoop
from tecctl.errors import ConfigError, DriverError, LimitTrip

log = logging.getLogger(__name__)

GAIN_SOURCES = ("rule", "searched")
#: the ramp search (:func:`deploy_to_board`): the rates tried, as multiples of the rule's
#: (:func:`ramp_for`), fastest first: from one that saturates the current on a step (the
#: plain PID's response) down to a quarter of the rule's
RAMP_LADDER = (8.0, 4.0, 2.0, 1.0, 2.0 ** -0.5, 0.5, 2.0 ** -1.5, 0.25)
#: the board's loop is stopped when the cold side strays this far beyond the step from the
#: target (K): a loop running away (a wrong Kp unit, a wrong sign) well before the Tc window
RUNAWAY_MARGIN_K = 1.0
#: the board search (:class:`_BoardSearch`): each gain's step (Kp, Ti, Td x1.25 or x0.8, the
#: size of :func:`tecctl.control.verify.detuned`'s Ti step), at most this many steps each way
#: from the gains file's, and the default bound on verify steps on the board (``--board-evals``)
GAIN_STEP = 1.25
GAIN_STEPS_MAX = 2
BOARD_EVALS = 10
#: a pass replaces a passing centre only when it settles this much sooner (s): differences
#: of a few samples are the sensor's noise, and chasing them walks to the criteria's edge
SETTLE_MARGIN_S = 0.05


@dataclass
class DeployPlan:
    """The settings a deploy writes, the gains they come from and what a board cannot take."""

    settings: BoardLoopSettings
    source: str
    kp: float
    ki: float
    kd: float
    dropped: list[str] = field(default_factory=list)
    #: how the ramp was chosen (``settings.ramp_k_per_s``), for the record and the report
    ramp_rule: str = ""
    #: how the written gains relate to the gains file's (the board search may step them)
    gain_rule: str = "as in the gains file"

    def plain_tuning(self, tuning: TuneResult) -> TuneResult:
        """``tuning`` reduced to what the board runs: these gains, unit setpoint weight, no
        prefilter or schedule (the host-side twin of the board's loop, for :func:`host_step`)."""
        return dataclasses.replace(tuning, kp=self.kp, ki=self.ki, kd=self.kd,
                                   setpoint_weight=1.0, prefilter_s=None, schedule=None,
                                   searched=None)


def shaping_for(g: TuneResult, change_k: float) -> tuple[float, float]:
    """The setpoint weight b and prefilter time Tr (s) ``g`` runs a change of ``change_k`` K
    with: its own, or, for a searched tuning's schedule, interpolated on the change's size as
    :class:`~tecctl.control.gainsearch.SearchedPid` does."""
    ti = g.kp / g.ki if g.ki > 0 else math.inf
    b0 = float(g.setpoint_weight)
    t0 = g.prefilter_s if g.prefilter_s is not None else ti
    sch = g.schedule
    if sch is None or not math.isfinite(t0):
        return b0, t0
    w = min(max((abs(change_k) - sch["small_k"]) / (sch["large_k"] - sch["small_k"]), 0.0), 1.0)
    return (b0 + w * (sch["b_large"] - b0),
            math.exp(math.log(t0) + w * (math.log(sch["prefilter_large_s"]) - math.log(t0))))


def ramp_for(g: TuneResult, step_k: float) -> float | None:
    """The board's setpoint ramp (K/s) standing in for ``g``'s prefilter on a ``step_k`` change:
    the same mean lag, R = |Δ| / (2 (1 − b) Tr) (module docstring); None where there is nothing
    to stand in for (b ≥ 1, or no prefilter time)."""
    b, tr = shaping_for(g, step_k)
    if b >= 1.0 or not (math.isfinite(tr) and tr > 0):
        return None
    return abs(step_k) / (2.0 * (1.0 - b) * tr)


def plan_deploy(tuning: TuneResult, source: str, target_c: float,
                voltage_limit_v: float | None = None, step_k: float = 2.0,
                ramp_k_per_s: float | None = None) -> DeployPlan:
    """The board settings for ``tuning``'s ``source`` gains (``rule``: the rule's, as checked by
    ``tecctl tune``; ``searched``: the closed-loop search's, which must have passed its own
    check). The current limit is the one the gains were checked with. The setpoint ramp:
    ``ramp_k_per_s`` where given, else :func:`ramp_for` the verify's ``step_k``."""
    if source not in GAIN_SOURCES:
        raise ConfigError(f"--gains-from {source!r}: choose one of {', '.join(GAIN_SOURCES)}")
    if not tuning.verified:
        raise ConfigError("these gains carry no passing closed-loop check: run `tecctl tune` "
                          "first (deploy writes only verified gains)")
    g = tuning
    if source == "searched":
        if tuning.searched is None or not tuning.searched.verified:
            raise ConfigError("the gains file holds no verified searched gains (tune ran "
                              "--no-search, or the search found none that passed): use "
                              "--gains-from rule")
        g = tuning.searched
    b, tr = shaping_for(g, step_k)
    if ramp_k_per_s is not None:
        ramp: float | None = ramp_k_per_s
        rule = f"{ramp_k_per_s:.4g} K/s as given (--ramp)"
    else:
        ramp = ramp_for(g, step_k)
        rule = ("none: the gains have no prefilter to stand in for (the board's own ramp is "
                "left as it is)" if ramp is None else
                f"{ramp:.4g} K/s = |{step_k:g} K| / (2 (1 - b={b:.3g}) Tr={tr:.3g} s): the "
                "prefilter's mean lag on the verify step")
    try:
        settings = BoardLoopSettings.from_gains(g.kp, g.ki, g.kd, target_c=target_c,
                                                current_limit_a=g.limit_a,
                                                voltage_limit_v=voltage_limit_v,
                                                ramp_k_per_s=ramp)
    except ValueError as exc:
        raise ConfigError(f"cannot deploy these gains: {exc}") from None
    dropped = []
    if g.setpoint_weight != 1.0:
        instead = ("" if ramp is None else
                   f"; the board's setpoint ramp ({ramp:.4g} K/s) stands in for it")
        dropped.append(f"setpoint weight b={g.setpoint_weight:.3g} and its prefilter "
                       f"(Tr={tr:.3g} s): the board's PID acts on the plain error{instead}")
    if g.schedule is not None:
        dropped.append("the searched (b, prefilter) schedule over step sizes")
    dropped.append(f"tecctl's derivative filter (Tf={1e3 * g.derivative_tau_s:.3g} ms) and "
                   f"anti-windup tracking time (Tt={g.tracking_time_s:.3g} s): the board "
                   "uses its own")
    return DeployPlan(settings, source, g.kp, g.ki, g.kd, dropped, rule)


def deploy_criteria(step_k: float, hold_s: float, max_overshoot_mk: float | None = None,
                    max_settling_s: float | None = None) -> dict[str, float]:
    """The verify step's pass criteria: ``tecctl tune``'s (overshoot 5 % of the step, settling
    within half the hold, no sustained oscillation in the last 5 s)."""
    return {"band_k": BAND_K,
            "max_overshoot_k": 0.05 * abs(step_k) if max_overshoot_mk is None
            else 1e-3 * max_overshoot_mk,
            "max_settling_s": 0.5 * hold_s if max_settling_s is None else max_settling_s,
            "osc_window_s": min(5.0, 0.5 * hold_s)}


@dataclass
class DeployResult:
    """What a deploy did: ``before`` (the board's settings as found), ``written`` and
    ``read_back`` (by parameter), the verify step's ``metrics``/``failures``, and the end state."""

    plan: DeployPlan
    before: dict[str, Any]
    written: dict[str, float] = field(default_factory=dict)
    read_back: dict[str, Any] = field(default_factory=dict)
    criteria: dict[str, float] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)
    failures: list[str] = field(default_factory=list)
    step_k: float = 0.0
    hold_s: float = 0.0
    flashed: bool = False
    left_running: bool = False
    restored: bool = False
    #: the link was lost and the port opened again to put the board back
    reconnected: bool = False
    #: each trial on the board (a verify step): its Kp, Ti, Td, ramp, passed, metrics, failures
    tries: list[dict[str, Any]] = field(default_factory=list)
    #: the search's bounds and outcome: board_search, evals_max, board_s_per_trial,
    #: evals_used, chosen (the index of the trial kept in ``tries``)
    search: dict[str, Any] = field(default_factory=dict)
    t: np.ndarray | None = None
    tc: np.ndarray | None = None
    #: an error that ended the deploy (a safety trip, the link lost): its one line, and the
    #: exception for the caller to raise once it has recorded the row
    error: str | None = None
    exception: BaseException | None = None

    @property
    def passed(self) -> bool:
        return bool(self.metrics) and not self.failures and self.error is None

    @property
    def status(self) -> str:
        """``ok``, ``failed`` (the verify or the read-back) or ``error`` (it did not finish)."""
        return "error" if self.error is not None else "ok" if self.passed else "failed"

    def verify_dict(self) -> dict[str, Any]:
        return {"passed": self.passed, "step_k": self.step_k, "hold_s": self.hold_s,
                "criteria": self.criteria, "metrics": self.metrics, "failures": self.failures,
                "gains_from": self.plan.source, "dropped": self.plan.dropped,
                "ramp_k_per_s": self.plan.settings.ramp_k_per_s, "ramp_rule": self.plan.ramp_rule,
                "gain_rule": self.plan.gain_rule, "search": self.search, "trials": self.tries,
                "restored_previous": self.restored, "reconnected": self.reconnected,
                "error": self.error}


def _settings_dict(s: BoardLoopSettings) -> dict[str, Any]:
    return dataclasses.asdict(s)


def board_step(driver: Any, scen: Scenario, preroll_s: float, dt: float = 0.01,
               on_fraction: Callable[[float], None] | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
    """Run ``scen``'s setpoints on the board's own loop (its target written at each change),
    reading the object temperature every ``dt`` on the driver's clock after ``preroll_s`` at the
    first setpoint. Returns ``t`` (s from the scenario's start) and the measured ``tc`` (°C),
    shape (n,) each. A cold side beyond the step by :data:`RUNAWAY_MARGIN_K` stops the board's
    output (:class:`LimitTrip`), as the Tc window does (:meth:`Driver.read`).
    ``on_fraction(f)``: the share of the step's board time done, every second of it."""
    board: OnBoardLoop = driver
    total_s = preroll_s + scen.duration
    every = max(1, round(1.0 / dt))
    clock = driver.clock
    r = scen.setpoint(0.0)
    board.set_board_target(r)
    board.start_board_loop()
    span = max(abs(v - scen.initial_tc) for _, v in scen.setpoints) + RUNAWAY_MARGIN_K
    t_pre = clock.now()
    k = 0
    while clock.now() - t_pre < preroll_s:  # the board settles at the target on its own loop
        clock.sleep_until(t_pre + k * dt)
        driver.read()
        if on_fraction is not None and k % every == 0:
            on_fraction(min(1.0, k * dt / total_s))
        k += 1
    n = round(scen.duration / dt)
    t_arr, tc = np.empty(n), np.empty(n)
    t0 = clock.now()
    for k in range(n):
        clock.sleep_until(t0 + k * dt)
        want = scen.setpoint(k * dt)
        if want != r:
            board.set_board_target(want)
            r = want
        s = driver.read()
        t_arr[k], tc[k] = k * dt, s.tc
        if on_fraction is not None and k % every == 0:
            on_fraction(min(1.0, (preroll_s + k * dt) / total_s))
        if abs(s.tc - scen.initial_tc) > span:
            board.stop_board_loop()
            raise LimitTrip(f"the board's own loop drove the cold side to {s.tc:.3f} °C, "
                            f"{abs(s.tc - r):.2f} K from its target {r:g} °C: stopped (check "
                            "the gains' units on this firmware)")
    return t_arr, tc


def host_step(driver: Driver, tuning: TuneResult, scen: Scenario, preroll_s: float,
              dt: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """The same step with ``tuning`` (a :meth:`DeployPlan.plain_tuning`) as tecctl's host-side
    PID on an *open* driver in its host-driven mode: ``t``, measured ``tc`` (shape (n,))."""
    from tecctl.control.autotune import AutotunedPid
    from tecctl.control.loop import run_closed_loop

    out = run_closed_loop(driver, AutotunedPid(tuning), scen, dt=dt, preroll_s=preroll_s)
    return out.t, out.tc_meas


def deploy_to_board(driver: Any, plan: DeployPlan, *, step_k: float = 2.0, hold_s: float = 20.0,
                    preroll_s: float = 30.0, criteria: dict[str, float] | None = None,
                    flash: bool = False, leave_running: bool = False, dt: float = 0.01,
                    search_ramp: bool = True, board_search: bool = True,
                    board_evals: int = BOARD_EVALS,
                    progress: Callable[[str, float], None] | None = None) -> DeployResult:
    """Write, read back, verify and (on request) keep running and flash; see the module
    docstring. ``driver``: an *open* driver with :class:`OnBoardLoop`; ``search_ramp``: go down
    the ramp ladder while nothing passes (False: ``plan``'s ramp alone); ``board_search``: first
    search the gains on the board's own loop (:func:`_search_gains`); ``board_evals``: at most
    this many verify steps on the board in all (each ``preroll_s + 1 + 2 hold_s`` of board time);
    ``progress(step, fraction)``: through the verify steps, as a share of ``board_evals``' time
    (the search may end sooner).
    The result holds the fastest passing trial (the one left written) and every trial; a failed
    deploy has turned the output off and put the previous settings back. A driver error or
    safety trip on the way does the same (reopening a lost link once) and comes back as
    :attr:`DeployResult.error` / ``exception`` rather than raised, so the caller can record it;
    anything else (an interrupt) is raised after the same clean-up."""
    if board_evals < 1:
        raise ConfigError(f"--board-evals {board_evals}: at least 1 verify step is needed")
    board: OnBoardLoop = driver
    before = board.read_board_loop()
    if before.ramp_k_per_s is None and plan.settings.ramp_k_per_s is not None:
        plan = dataclasses.replace(
            plan, settings=dataclasses.replace(plan.settings, ramp_k_per_s=None),
            ramp_rule="none: this board has no setpoint ramp (verified without)",
            dropped=[*plan.dropped, "the setpoint ramp: this board has none (its firmware "
                     "answers no Coarse Temp Ramp), so it is verified without"])
    res = DeployResult(plan, _settings_dict(before), step_k=step_k, hold_s=hold_s,
                       criteria=criteria or deploy_criteria(step_k, hold_s))
    res.search = {"board_search": board_search, "evals_max": board_evals,
                  "board_s_per_trial": preroll_s + STEP_AT_S + 2.0 * hold_s}
    search = _BoardSearch(driver, plan, res, step_k, hold_s, preroll_s, dt, board_evals,
                          ladder=search_ramp and plan.settings.ramp_k_per_s is not None,
                          progress=progress)
    try:
        search.run(board_search)
        search.keep_best()
    except (DriverError, LimitTrip) as exc:
        res.error, res.exception = " ".join(str(exc).split()), exc
        _restore(driver, before, res)
        return res
    except BaseException:
        _restore(driver, before, res)
        raise
    if not res.passed:
        _restore(driver, before, res)
        return res
    if leave_running:
        res.left_running = True  # at the target: the step pattern ends there
    else:
        board.stop_board_loop()
    if flash:
        board.save_board_to_flash()
        res.flashed = True
    return res


_Steps = tuple[int, int, int]


class _BoardSearch:
    """The bounded search on the board's own loop (module docstring): a pattern search over
    (Kp, Ti, Td) in steps of :data:`GAIN_STEP` at the ladder's fastest ramp, then, while nothing
    passed, the ramp ladder down on the best gains found; every trial is one verify step."""

    def __init__(self, driver: Any, plan: DeployPlan, res: DeployResult, step_k: float,
                 hold_s: float, preroll_s: float, dt: float, evals: int, ladder: bool,
                 progress: Callable[[str, float], None] | None = None) -> None:
        self.driver, self.base, self.res = driver, plan, res
        self.progress = progress
        self.args = (step_k, hold_s, preroll_s, dt)
        self.evals, self.ladder = evals, ladder
        self.rule_ramp, self.rule_text = plan.settings.ramp_k_per_s, plan.ramp_rule
        #: per trial: (its steps, its plan, t, tc)
        self.runs: list[tuple[_Steps, DeployPlan, np.ndarray | None, np.ndarray | None]] = []
        self.seen: dict[tuple[_Steps, float | None], int] = {}
        self.centre_trial = 0  # the trial kept: the search's last centre (or ladder rung)

    def _plan(self, steps: _Steps, factor: float | None) -> DeployPlan:
        s = self.base.settings
        kp, ti, td = (v * GAIN_STEP ** k for v, k in zip((s.kp_a_per_k, s.ti_s, s.td_s), steps,
                                                          strict=True))
        settings = dataclasses.replace(s, kp_a_per_k=kp, ti_s=ti, td_s=td)
        gain_rule = ("as in the gains file" if steps == (0, 0, 0) else
                     ", ".join(f"{n} x{GAIN_STEP ** k:.4g}" for n, k in
                               zip(("Kp", "Ti", "Td"), steps, strict=True) if k)
                     + " of the gains file's (the board search)")
        plan = dataclasses.replace(self.base, settings=settings, gain_rule=gain_rule)
        if factor is None:
            return plan
        assert self.rule_ramp is not None
        ramp = self.rule_ramp * factor
        return dataclasses.replace(
            plan, settings=dataclasses.replace(settings, ramp_k_per_s=ramp),
            ramp_rule=f"{ramp:.4g} K/s = {factor:.3g} x the rule's {self.rule_text} (rung "
                      f"{RAMP_LADDER.index(factor) + 1} of the ladder, fastest first)")

    def trial(self, steps: _Steps, factor: float | None) -> int | None:
        """Verify ``steps`` at the ladder's ``factor`` (None: the plan's ramp) once: its index
        in ``res.tries``, or None once the budget is spent."""
        key = (steps, factor)
        if key in self.seen:
            return self.seen[key]
        if len(self.runs) >= self.evals:
            return None
        plan, res = self._plan(steps, factor), self.res
        on_fraction = None
        if self.progress is not None:
            done, say = len(self.runs), self.progress
            name = f"verify steps on the board's loop (at most {self.evals})"

            def on_fraction(f: float) -> None:
                say(name, (done + f) / self.evals)
        _verify_once(self.driver, plan, res, *self.args, on_fraction=on_fraction)
        s = plan.settings
        res.tries.append({"kp_a_per_k": s.kp_a_per_k, "ti_s": s.ti_s, "td_s": s.td_s,
                          "ramp_k_per_s": s.ramp_k_per_s, "gains": plan.gain_rule,
                          "passed": not res.failures, "metrics": res.metrics,
                          "failures": res.failures})
        self.runs.append((steps, plan, res.t, res.tc))
        self.seen[key] = len(self.runs) - 1
        return self.seen[key]

    def merit(self, k: int) -> tuple[float, float, float]:
        """Lower is better: a pass by its worst settling, then its overshoot; after every pass,
        a failure by how far it misses the criteria (:func:`violation`)."""
        t = self.res.tries[k]
        m = t["metrics"]
        if t["passed"]:
            return 0.0, m["settling_worst_s"], max(m["overshoot_each_mk"])
        return 1.0, violation(m, self.res.criteria), 0.0

    def _better(self, k: int, than: int) -> bool:
        a, b = self.merit(k), self.merit(than)
        if a[0] == b[0] == 0.0:
            return a[1] < b[1] - SETTLE_MARGIN_S
        return a < b

    def run(self, board_search: bool) -> None:
        first = RAMP_LADDER[0] if self.ladder else None
        centre = (0, 0, 0)
        k = self.trial(centre, first)
        if k is None or not self.res.tries[k]["metrics"].get("read_back_ok"):
            return  # the board stores something else: no gains mend that
        if board_search:
            centre = self._pattern(centre, first)
        self.centre_trial = self.seen[(centre, first)]
        start = self.res.tries[self.seen[(centre, first)]]["failures"]
        if (self.ladder and not any(t["passed"] for t in self.res.tries)
                and any(f.startswith("overshoot") for f in start)):
            for factor in RAMP_LADDER[1:]:  # slower ramps: less overshoot, later settling
                k = self.trial(centre, factor)
                if k is None:
                    break
                self.centre_trial = k
                failures = self.res.tries[k]["failures"]
                if not failures or not any(f.startswith("overshoot") for f in failures):
                    break  # a pass, or a failure a slower ramp cannot mend

    def _pattern(self, centre: _Steps, factor: float | None) -> _Steps:
        """Compass search from ``centre``: try its neighbours (the last move's direction first)
        and move to the first that is better, until none is or the budget is spent."""
        use_td = self.base.settings.td_s > 0
        moves = [(1, 0, 0), (0, 1, 0), (-1, 0, 0), (0, -1, 0)]
        if use_td:
            moves += [(0, 0, 1), (0, 0, -1)]
        best = self.seen[(centre, factor)]
        while True:
            for move in moves:
                nxt = (centre[0] + move[0], centre[1] + move[1], centre[2] + move[2])
                if max(map(abs, nxt)) > GAIN_STEPS_MAX:
                    continue
                k = self.trial(nxt, factor)
                if k is None:
                    return centre
                if self._better(k, best):
                    centre, best = nxt, k
                    moves.remove(move)
                    moves.insert(0, move)
                    break
            else:
                return centre

    def keep_best(self) -> None:
        """Leave the kept trial in ``res`` (the search's centre: its fastest pass, up to
        :data:`SETTLE_MARGIN_S`, else its nearest miss); a pass
        that is not the last one run is written again and read back."""
        res = self.res
        if not self.runs:
            return
        best = self.centre_trial
        _, plan, t, tc = self.runs[best]
        tried = res.tries[best]
        res.plan, res.metrics, res.failures = plan, tried["metrics"], tried["failures"]
        res.t, res.tc = t, tc
        res.search.update(evals_used=len(self.runs), chosen=best)
        if tried["passed"] and best != len(self.runs) - 1:
            board: OnBoardLoop = self.driver
            res.written = board.write_board_loop(plan.settings)
            back = board.read_board_loop()
            res.read_back = _settings_dict(back)
            wrong = _mismatches(plan.settings, back, res.written)
            if wrong:
                res.failures = [f"the board stores {w}" for w in wrong]


def violation(metrics: dict[str, Any], criteria: dict[str, float]) -> float:
    """How far a failing verify misses ``criteria``: the relative excess of its overshoot and
    its settling (1 for not settling), plus 1 for a sustained oscillation."""
    if not metrics.get("read_back_ok"):
        return math.inf
    over = 1e-3 * max(metrics["overshoot_each_mk"]) / criteria["max_overshoot_k"] - 1.0
    worst = metrics["settling_worst_s"]
    settle = 1.0 if math.isnan(worst) else worst / criteria["max_settling_s"] - 1.0
    osc = 1.0 if max(metrics["osc_half_cycles"]) >= OSC_HALF_CYCLES else 0.0
    return max(0.0, over) + max(0.0, settle) + osc


def _verify_once(driver: Any, plan: DeployPlan, res: DeployResult, step_k: float,
                 hold_s: float, preroll_s: float, dt: float,
                 on_fraction: Callable[[float], None] | None = None) -> None:
    """Write ``plan``'s settings, read them back and, where they are what was sent, run and
    score the verify step on the board's loop (into ``res``)."""
    board: OnBoardLoop = driver
    res.written = board.write_board_loop(plan.settings)
    back = board.read_board_loop()
    res.read_back = _settings_dict(back)
    wrong = _mismatches(plan.settings, back, res.written)
    if wrong:
        res.failures = [f"the board stores {w}" for w in wrong]
        res.metrics = {"read_back_ok": False}
        return
    scen = check_scenario(plan.settings.target_c, step_k, hold_s)
    res.t, res.tc = board_step(driver, scen, preroll_s, dt, on_fraction)
    res.metrics, res.failures = score_try(res.t, res.tc, scen, res.criteria)
    res.metrics["read_back_ok"] = True


def _mismatches(sent: BoardLoopSettings, back: BoardLoopSettings, written: dict[str, float]
                ) -> list[str]:
    """Read-back values that are not what the board was sent (FLOAT32-rounded, as stored)."""
    out = []
    for name in ("target_c", "kp_a_per_k", "ti_s", "td_s", "current_limit_a", "voltage_limit_v",
                 "ramp_k_per_s"):
        want, got = getattr(sent, name), getattr(back, name)
        if want is None:
            continue
        tol = 1e-6 * max(1.0, abs(want))  # FLOAT32 keeps ~7 digits
        if got is None or not math.isfinite(got) or abs(got - want) > tol:
            out.append(f"{name}={got!r} for {want:.7g} sent")
    return out


def _restore(driver: Any, before: BoardLoopSettings, res: DeployResult) -> None:
    """Output off, then the settings the board had. Over a link that is gone the port is
    opened once more (a fresh connection: the driver's open turns the output off) and the
    settings written there; where that fails too it is logged and ``res.restored`` stays
    False (the board's own loop may then still run: say so)."""
    board: OnBoardLoop = driver
    try:
        board.stop_board_loop()
        board.write_board_loop(before)
        res.restored = True
        return
    except (DriverError, ConfigError) as exc:
        log.warning("could not put the board's previous settings back: %s; reconnecting", exc)
    try:
        driver.close()
        driver.open()
        board.stop_board_loop()
        board.write_board_loop(before)
        res.restored = res.reconnected = True
    except (DriverError, ConfigError) as exc:
        log.warning("could not put the board's previous settings back after reconnecting: %s",
                    exc)
