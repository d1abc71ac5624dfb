"""The fixed-rate closed loop: read, compute, command, log — on any driver.

Time comes from the driver's clock: on hardware (and ``sim --realtime``) the monotonic clock, and
each cycle starts at ``t0 + k·dt`` (deadlines do not drift); on the simulator without
``--realtime`` a virtual clock that jumps, so a 100 s scenario takes what the CPU needs.
The loop records the cycle-start error (jitter), the compute latency of the controller alone,
overruns (a cycle that ended after the next one should have started) and, for every sample, when
it was taken (the driver's timestamp of the reading, logged as ``t_meas_s`` beside the scheduled
``t_s``). Overruns above :data:`OVERRUN_WARN_FRACTION` of the cycles and a p99 jitter above
:data:`JITTER_WARN_PERIODS` of the period are warnings (:meth:`LoopResult.timing_warnings`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tecctl.control.controllers import Controller
from tecctl.control.metrics import compute_metrics
from tecctl.control.plantcontrols import AGING_UPDATE_S, require_aging, require_plant_controls
from tecctl.control.scenarios import Scenario
from tecctl.driver import Driver
from tecctl.log.writer import LogWriter

#: ``i_measured``: 1 where ``i_meas_a`` is the board's readback, 0 where the cycle skipped it and
#: the column holds the commanded current (a sparse readback, :class:`PeriodChoice`)
CONTROL_COLUMNS = ["setpoint_c", "u_ff_a", "u_fb_a", "alpha_ff", "dist_a", "i_measured"]
#: a run with more overruns than this fraction of its cycles is warned about (the issue's 1 %)
OVERRUN_WARN_FRACTION = 0.01
#: a p99 cycle-start jitter above this many periods is warned about
JITTER_WARN_PERIODS = 0.5


@dataclass
class LoopResult:
    """Arrays of shape (n_cycles,) plus timing statistics."""

    t: np.ndarray
    tc_meas: np.ndarray
    tc_true: np.ndarray | None
    tm_true: np.ndarray | None
    th_true: np.ndarray | None
    setpoint: np.ndarray
    current: np.ndarray
    u_ff: np.ndarray
    u_fb: np.ndarray
    jitter_s: np.ndarray
    compute_s: np.ndarray
    overruns: int
    metrics: dict[str, Any] = field(default_factory=dict)
    #: a controller's estimates of the hidden nodes (``.last["tm_est"]``, ``["th_est"]``), if any
    tm_est: np.ndarray | None = None
    th_est: np.ndarray | None = None
    #: a supervised run's switches to the safe PID (t_s, reason, from, to); see supervisor.py
    supervisor_events: list[dict[str, Any]] = field(default_factory=list)
    #: when each sample was taken (the driver's reading time, s since the run's start), (n,)
    t_meas: np.ndarray | None = None
    #: the period the loop ran at (s)
    period_s: float = 0.01
    #: whether each sample's current was measured (False: the commanded one), (n,)
    current_measured: np.ndarray | None = None

    def timing(self) -> dict[str, float]:
        j, c = np.abs(self.jitter_s), self.compute_s
        return {"jitter_p50_ms": 1e3 * float(np.percentile(j, 50)),
                "jitter_p99_ms": 1e3 * float(np.percentile(j, 99)),
                "compute_p50_ms": 1e3 * float(np.percentile(c, 50)),
                "compute_p99_ms": 1e3 * float(np.percentile(c, 99)),
                "overruns": float(self.overruns),
                "overrun_pct": 100.0 * self.overruns / max(len(self.t), 1),
                "period_ms": 1e3 * self.period_s}

    def timing_warnings(self) -> list[str]:
        """One line per timing goal the run missed (overruns, jitter); [] when it kept time."""
        out = []
        tm = self.timing()
        if self.overruns > OVERRUN_WARN_FRACTION * len(self.t):
            out.append(f"{self.overruns} overruns in {len(self.t)} cycles "
                       f"({tm['overrun_pct']:.1f} % > {100 * OVERRUN_WARN_FRACTION:g} %) at a "
                       f"{tm['period_ms']:g} ms period: the host or the link cannot keep it")
        if tm["jitter_p99_ms"] > JITTER_WARN_PERIODS * tm["period_ms"]:
            out.append(f"cycle-start jitter p99 {tm['jitter_p99_ms']:.2f} ms exceeds "
                       f"{JITTER_WARN_PERIODS:g} of the {tm['period_ms']:g} ms period")
        return out


def run_closed_loop(driver: Driver, controller: Controller, scenario: Scenario, dt: float = 0.01,
                    writer: LogWriter | None = None,
                    progress: Callable[[float, float, float], None] | None = None,
                    preroll_s: float = 0.0, leave_output_on: bool = False) -> LoopResult:
    """Run ``scenario`` with ``controller`` on an *open* driver and return what happened.

    The caller owns the driver's context (the output is disabled on every way out) and the
    writer. On the simulator the module starts settled at the scenario's initial setpoint; on a
    board the loop first runs ``preroll_s`` seconds at that setpoint, unlogged. A scenario that
    changes the heat load or the ambient needs a driver with
    :class:`~tecctl.control.plantcontrols.PlantControls` (else a ConfigError, before anything
    runs). Each cycle's setpoint is declared to the driver's runaway watch
    (:meth:`~tecctl.driver.Driver.set_target`).

    The output is enabled only while the loop controls it: the log's bookkeeping (a durable
    ``meta.json`` write, fsynced, which a busy disk can stretch past a board's watchdog) happens
    before it is enabled and after the last cycle has disabled it, as in a sweep. A caller that
    runs the next loop at once and wants it to start bumplessly from this one's held current
    (a gain search's trials) passes ``leave_output_on`` and keeps the gap short.
    """
    controls = require_plant_controls(scenario, driver)
    ager = require_aging(scenario, driver)  # a long hold across the module's aging
    clock = driver.clock
    n = round(scenario.duration / dt)
    t_arr = np.empty(n)
    meas, cur, sp, uff, ufb = (np.empty(n) for _ in range(5))
    jit, comp, t_meas = np.empty(n), np.empty(n), np.empty(n)
    measured = np.ones(n, dtype=bool)
    truth = np.full((n, 3), np.nan)
    est = np.full((n, 2), np.nan)
    has_truth = has_est = False
    overruns = 0

    hold = None if controls is None else float(controls.settle_at(scenario.initial_tc))
    if writer is not None:
        writer.begin_run({"scenario": scenario.name, "controller": controller.name})
    driver.enable_output()
    if hold is not None:
        driver.set_current(hold)
        first = driver.read()
        controller.reset(first.tc, hold)
    else:
        first = driver.read()
        controller.reset(first.tc, first.current)
        driver.set_target(scenario.initial_tc)  # the runaway watch knows what the loop holds
        t_pre = clock.now()
        k = 0
        while clock.now() - t_pre < preroll_s:
            clock.sleep_until(t_pre + k * dt)
            s = driver.read()
            driver.set_current(controller.update(scenario.initial_tc, s.tc, s.current, dt))
            k += 1

    kinds = {d.kind for d in scenario.disturbances}
    # the disturbances are offsets from the plant's environment at the start
    base_q = controls.plant.q_laser if controls is not None else 0.0
    base_ta = controls.plant.t_amb if controls is not None else 0.0
    hours0 = ager.operating_hours if ager is not None else 0.0
    aging_every = max(1, round(AGING_UPDATE_S / dt))
    t0 = clock.now()
    for k in range(n):
        target = t0 + k * dt
        clock.sleep_until(target)
        start = clock.now()
        tk = k * dt
        if controls is not None:  # (a scenario that needs it has it: checked above)
            if "heat_load" in kinds:
                controls.set_heat_load(base_q + scenario.disturbance("heat_load", tk))
            if "ambient" in kinds:
                controls.set_ambient(base_ta + scenario.disturbance("ambient", tk))
        if ager is not None and k % aging_every == 0:
            ager.set_operating_hours(hours0 + scenario.aging_hours_per_s * tk)
        r = scenario.setpoint(tk)
        driver.set_target(r)
        s = driver.read()
        c0 = time.perf_counter()
        u = controller.update(r, s.tc, s.current, dt)
        comp[k] = time.perf_counter() - c0
        d = scenario.disturbance("current", tk) if "current" in kinds else 0.0
        driver.set_current(u + d)
        t_arr[k], meas[k], cur[k], sp[k] = tk, s.tc, s.current, r
        t_meas[k] = s.t - t0
        measured[k] = s.current_measured
        uff[k] = controller.last.get("u_ff", 0.0)
        ufb[k] = controller.last.get("u_fb", u)
        jit[k] = start - target
        if "tm_est" in controller.last:
            has_est = True
            est[k] = (controller.last["tm_est"], controller.last["th_est"])
        if s.truth is not None:
            has_truth = True
            truth[k] = (s.truth["tc"], s.truth["tm"], s.truth["th"])
        if writer is not None:
            # a retried current write held the previous command longer: the row is late too
            writer.write(tk, s, u + d, t_meas=t_meas[k], t_cmd=driver.command_landed_at - t0,
                         command_late=driver.command_retried,
                         extra={"setpoint_c": r, "u_ff_a": uff[k], "u_fb_a": ufb[k],
                                "alpha_ff": controller.last.get("alpha_ff", 0.0), "dist_a": d,
                                "i_measured": float(s.current_measured)})
        if clock.now() > target + dt:
            overruns += 1
        if progress is not None and k % 100 == 0:
            progress(tk, s.tc, u)
    driver.set_target(None)
    if not leave_output_on:
        driver.disable_output()
    if writer is not None:
        writer.end_run()
    res = LoopResult(t_arr, meas, truth[:, 0] if has_truth else None,
                     truth[:, 1] if has_truth else None, truth[:, 2] if has_truth else None,
                     sp, cur, uff, ufb, jit, comp, overruns,
                     tm_est=est[:, 0] if has_est else None, th_est=est[:, 1] if has_est else None,
                     t_meas=t_meas, period_s=dt, current_measured=measured)
    scored = res.tc_true if res.tc_true is not None else meas
    res.metrics = compute_metrics(t_arr, scored, scenario)
    if has_est and res.tm_true is not None and res.th_true is not None:
        # hidden-node estimation error against the simulator's true nodes, whole run (mK)
        res.metrics["tm_est_rmse_mk"] = 1e3 * float(np.sqrt(np.mean((est[:, 0] - res.tm_true) ** 2)))
        res.metrics["th_est_rmse_mk"] = 1e3 * float(np.sqrt(np.mean((est[:, 1] - res.th_true) ** 2)))
    res.metrics["scored_on"] = "true Tc (simulator)" if has_truth else "measured Tc"
    res.supervisor_events = list(getattr(controller, "events", []))
    return res
