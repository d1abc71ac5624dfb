"""The fixed-rate closed loop: read, compute, command, log — on any driver.

Time comes from the driver's clock: on hardware (and ``sim --realtime``) the monotonic clock, and
each cycle starts at ``t0 + k·dt`` (deadlines do not drift); on the simulator without
``--realtime`` a virtual clock that jumps, so a 100 s scenario takes what the CPU needs.
The loop records the cycle-start error (jitter), the compute latency of the controller alone,
and overruns (a cycle that ended after the next one should have started).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tecctl.control.controllers import Controller
from tecctl.control.metrics import compute_metrics
from tecctl.control.plantcontrols import require_plant_controls
from tecctl.control.scenarios import Scenario
from tecctl.driver import Driver
from tecctl.log.writer import LogWriter

CONTROL_COLUMNS = ["setpoint_c", "u_ff_a", "u_fb_a", "alpha_ff", "dist_a"]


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

    def timing(self) -> dict[str, float]:
        j, c = np.abs(self.jitter_s), self.compute_s
        return {"jitter_p50_ms": 1e3 * float(np.percentile(j, 50)),
                "jitter_p99_ms": 1e3 * float(np.percentile(j, 99)),
                "compute_p50_ms": 1e3 * float(np.percentile(c, 50)),
                "compute_p99_ms": 1e3 * float(np.percentile(c, 99)),
                "overruns": float(self.overruns)}


def run_closed_loop(driver: Driver, controller: Controller, scenario: Scenario, dt: float = 0.01,
                    writer: LogWriter | None = None,
                    progress: Callable[[float, float, float], None] | None = None,
                    preroll_s: float = 0.0) -> LoopResult:
    """Run ``scenario`` with ``controller`` on an *open* driver and return what happened.

    The caller owns the driver's context (the output is disabled on every way out) and the
    writer. On the simulator the module starts settled at the scenario's initial setpoint; on a
    board the loop first runs ``preroll_s`` seconds at that setpoint, unlogged. A scenario that
    changes the heat load or the ambient needs a driver with
    :class:`~tecctl.control.plantcontrols.PlantControls` (else a ConfigError, before anything
    runs). Each cycle's setpoint is declared to the driver's runaway watch
    (:meth:`~tecctl.driver.Driver.set_target`).
    """
    controls = require_plant_controls(scenario, driver)
    clock = driver.clock
    n = round(scenario.duration / dt)
    t_arr = np.empty(n)
    meas, cur, sp, uff, ufb = (np.empty(n) for _ in range(5))
    jit, comp = np.empty(n), np.empty(n)
    truth = np.full((n, 3), np.nan)
    est = np.full((n, 2), np.nan)
    has_truth = has_est = False
    overruns = 0

    hold = None if controls is None else float(controls.settle_at(scenario.initial_tc))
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
    if writer is not None:
        writer.begin_run({"scenario": scenario.name, "controller": controller.name})

    kinds = {d.kind for d in scenario.disturbances}
    # the disturbances are offsets from the plant's environment at the start
    base_q = controls.plant.q_laser if controls is not None else 0.0
    base_ta = controls.plant.t_amb if controls is not None else 0.0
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
        r = scenario.setpoint(tk)
        driver.set_target(r)
        s = driver.read()
        c0 = time.perf_counter()
        u = controller.update(r, s.tc, s.current, dt)
        comp[k] = time.perf_counter() - c0
        d = scenario.disturbance("current", tk) if "current" in kinds else 0.0
        driver.set_current(u + d)
        t_arr[k], meas[k], cur[k], sp[k] = tk, s.tc, s.current, r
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
            writer.write(tk, s, u + d, extra={
                "setpoint_c": r, "u_ff_a": uff[k], "u_fb_a": ufb[k],
                "alpha_ff": controller.last.get("alpha_ff", 0.0), "dist_a": d})
        if clock.now() > target + dt:
            overruns += 1
        if progress is not None and k % 100 == 0:
            progress(tk, s.tc, u)
    driver.set_target(None)
    if writer is not None:
        writer.end_run()
    res = LoopResult(t_arr, meas, truth[:, 0] if has_truth else None,
                     truth[:, 1] if has_truth else None, truth[:, 2] if has_truth else None,
                     sp, cur, uff, ufb, jit, comp, overruns,
                     tm_est=est[:, 0] if has_est else None, th_est=est[:, 1] if has_est else None)
    scored = res.tc_true if res.tc_true is not None else meas
    res.metrics = compute_metrics(t_arr, scored, scenario)
    if has_est and res.tm_true is not None and res.th_true is not None:
        # hidden-node estimation error against the simulator's true nodes, whole run (mK)
        res.metrics["tm_est_rmse_mk"] = 1e3 * float(np.sqrt(np.mean((est[:, 0] - res.tm_true) ** 2)))
        res.metrics["th_est_rmse_mk"] = 1e3 * float(np.sqrt(np.mean((est[:, 1] - res.th_true) ** 2)))
    res.metrics["scored_on"] = "true Tc (simulator)" if has_truth else "measured Tc"
    res.supervisor_events = list(getattr(controller, "events", []))
    return res
