"""Tuning that checks itself: a closed-loop setpoint step with the tuned PID on the *same*
driver, scored with :mod:`tecctl.control.metrics`, detuned until it passes.

The check (:func:`verify_gains`) starts at the tuning setpoint r (the simulator settles there, a
board is pre-rolled with the PID under test), steps to r + ``step_k`` and back, ``hold_s`` each,
and passes a try when after *both* changes

- T_c settles into ±10 mK (``settling_s`` of :func:`~tecctl.control.metrics.compute_metrics`:
  enters and stays, at least 2 s to the end of the segment) within ``max_settling_s``;
- the overshoot past the new setpoint is at most ``max_overshoot_k``;
- there is no sustained oscillation: over the last ``osc_window_s`` of each segment, fewer than
  ``OSC_HALF_CYCLES`` half-cycles of e (between sign changes) reach beyond the band.

A failed try is detuned by ``detune_factor`` f < 1 (Kp and Kd × f, Ti ÷ f, so Ki × f²; the
derivative filter is kept and the anti-windup tracking time follows √(Ti·Td)) and checked again,
up to ``max_tries``; the :class:`~tecctl.control.tuning.Verification` records every try.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import numpy as np

from tecctl.control.autotune import AutotunedPid
from tecctl.control.loop import run_closed_loop
from tecctl.control.metrics import BAND_K
from tecctl.control.plantcontrols import PlantControls
from tecctl.control.scenarios import Scenario
from tecctl.control.tuning import TuneResult, Verification, VerifyTry
from tecctl.errors import VerificationFailed

#: this many half-cycles beyond the band inside the window is a sustained oscillation
OSC_HALF_CYCLES = 3
STEP_AT_S = 1.0  # the check holds the start setpoint this long before the first change


def detuned(tuning: TuneResult, factor: float) -> TuneResult:
    """``tuning`` with Kp, Kd × ``factor`` and Ti ÷ ``factor`` (Ki × factor²); the derivative
    filter and setpoint weight are kept, the tracking time is √(Ti·Td) again (Ti for a PI)."""
    kp = tuning.kp * factor
    ki = tuning.ki * factor * factor
    kd = tuning.kd * factor
    ti = kp / ki if ki > 0 else math.inf
    td = kd / kp if kp > 0 else 0.0
    tt = math.sqrt(ti * td) if td > 0 and math.isfinite(ti) else ti
    if not math.isfinite(tt):
        tt = tuning.tracking_time_s
    return dataclasses.replace(tuning, kp=kp, ki=ki, kd=kd, tracking_time_s=tt,
                               verification=None)


def check_scenario(setpoint: float, step_k: float, hold_s: float) -> Scenario:
    """r → r + step → r, ``hold_s`` each after a ``STEP_AT_S`` s hold at r."""
    return Scenario("tune-check", f"closed-loop check: {setpoint:g} -> {setpoint + step_k:g} -> "
                    f"{setpoint:g} °C", STEP_AT_S + 2.0 * hold_s, setpoint,
                    [(0.0, setpoint), (STEP_AT_S, setpoint + step_k),
                     (STEP_AT_S + hold_s, setpoint)])


def oscillation_half_cycles(e: np.ndarray, band: float = BAND_K) -> int:
    """Half-cycles of ``e`` (shape (n,), K; between its sign changes) whose peak |e| exceeds
    ``band``."""
    if e.size == 0:
        return 0
    sign = np.sign(e)
    cuts = np.flatnonzero(np.diff(sign) != 0) + 1
    return sum(int(np.max(np.abs(seg)) > band) for seg in np.split(e, cuts) if seg.size)


def change_segments(t: np.ndarray, scen: Scenario, tail_s: float
                    ) -> list[tuple[float, np.ndarray, np.ndarray]]:
    """Per setpoint change of ``scen``: (its step in K, the mask of ``t`` (shape (n,)) from the
    change to the next one or the end, the mask of that segment's last ``tail_s``)."""
    ends = [ts for ts, _ in scen.setpoints[2:]] + [scen.duration]
    out, prev = [], scen.setpoints[0][1]
    for (ts, v), end in zip(scen.setpoints[1:], ends, strict=True):
        m = (t >= ts) & (t < end)
        out.append((v - prev, m, m & (t >= end - tail_s)))
        prev = v
    return out


def score_try(t: np.ndarray, tc: np.ndarray, scen: Scenario, criteria: dict[str, float]
              ) -> tuple[dict[str, Any], list[str]]:
    """Metrics of one check run (``t``, ``tc``: shape (n,)) and the criteria it fails."""
    from tecctl.control.metrics import _settle, compute_metrics

    metrics = compute_metrics(t, tc, scen)
    e = tc - scen.setpoint_array(t)
    failures: list[str] = []
    settles, overs, osc, pps = [], [], [], []
    for step, m, tail in change_segments(t, scen, criteria["osc_window_s"]):
        settles.append(_settle(t[m], e[m], BAND_K))
        overs.append(max(0.0, float(np.max(np.sign(step) * e[m]))))
        osc.append(oscillation_half_cycles(e[tail]))
        pps.append(float(np.ptp(e[tail])))
    worst = max(settles) if not any(map(math.isnan, settles)) else math.nan
    metrics.update(settling_each_s=settles, overshoot_each_mk=[1e3 * o for o in overs],
                   settling_worst_s=worst, osc_half_cycles=osc,
                   tail_pp_mk=1e3 * max(pps))
    if math.isnan(worst):
        failures.append("did not settle into ±10 mK")
    elif worst > criteria["max_settling_s"]:
        failures.append(f"settling {worst:.2f} s > {criteria['max_settling_s']:g} s")
    if max(overs) > criteria["max_overshoot_k"]:
        failures.append(f"overshoot {1e3 * max(overs):.1f} mK > "
                        f"{1e3 * criteria['max_overshoot_k']:g} mK")
    if max(osc) >= OSC_HALF_CYCLES:
        failures.append(f"sustained oscillation ({max(osc)} half-cycles beyond ±10 mK in the "
                        f"last {criteria['osc_window_s']:g} s)")
    return metrics, failures


def verify_gains(driver: Any, tuning: TuneResult, setpoint: float | None = None,
                 step_k: float = 1.0, hold_s: float = 20.0, max_tries: int = 6,
                 detune_factor: float = 0.7, max_overshoot_k: float | None = None,
                 max_settling_s: float | None = None, osc_window_s: float = 5.0,
                 preroll_s: float = 30.0, dt: float = 0.01,
                 progress: Callable[[str, float], None] | None = None) -> TuneResult:
    """Check ``tuning`` in closed loop on the *open* ``driver`` (see the module docstring) and
    detune until a try passes.

    :param setpoint: where the check starts (default: the tuning's own test setpoint).
    :param max_overshoot_k: default 5 % of ``step_k``.
    :param max_settling_s: default ``hold_s`` / 2.
    :param preroll_s: on a board (no :class:`PlantControls`), seconds the PID under test holds
        the start setpoint before each try (the simulator settles instead).
    :param progress: ``progress(phase, fraction)``: "closed-loop check, try N" and how far.
    :returns: a copy of ``tuning`` with the passing try's gains and its ``verification``.
    :raises VerificationFailed: no try passed (the error holds every try).
    """
    r = float(tuning.test.get("setpoint_c", 25.0) if setpoint is None else setpoint)
    criteria = {"band_k": BAND_K,
                "max_overshoot_k": 0.05 * abs(step_k) if max_overshoot_k is None
                else max_overshoot_k,
                "max_settling_s": 0.5 * hold_s if max_settling_s is None else max_settling_s,
                "osc_window_s": osc_window_s, "detune_factor": detune_factor,
                "max_tries": float(max_tries)}
    scen = check_scenario(r, step_k, hold_s)
    ver = Verification(getattr(driver, "name", type(driver).__name__), r, step_k, hold_s,
                       criteria)
    board_preroll = 0.0 if isinstance(driver, PlantControls) else preroll_s
    factor = 1.0
    for n_try in range(1, max_tries + 1):
        trial = detuned(tuning, factor) if factor != 1.0 else tuning

        def show(t: float, tc: float, u: float, phase: str = f"closed-loop check, try {n_try}"
                 ) -> None:
            if progress is not None:
                progress(phase, t / scen.duration)

        out = run_closed_loop(driver, AutotunedPid(trial), scen, dt=dt, preroll_s=board_preroll,
                              progress=show)
        tc = out.tc_true if out.tc_true is not None else out.tc_meas
        metrics, failures = score_try(out.t, tc, scen, criteria)
        ver.tries.append(VerifyTry(trial.kp, trial.ki, trial.kd, trial.tracking_time_s, factor,
                                   metrics, failures))
        if not failures:
            return dataclasses.replace(trial, verification=ver)
        factor *= detune_factor
    last = ver.tries[-1]
    raise VerificationFailed(
        f"tuned gains failed their closed-loop check on {ver.driver} after {max_tries} tries "
        f"(last, detuned ×{last.detune:.3g}: {'; '.join(last.failures)}); nothing written",
        ver)
