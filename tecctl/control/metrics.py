"""Closed-loop metrics, each defined once here (and in the README).

All are computed on the error e(t) = T_c(t) − r(t) of the *true* cold-side temperature when the
simulator provides it (that is the laser's temperature), else of the measured one; the report
says which. Units: mK and s.

- ``ss_error_mk``: mean |e| over the last ``ss_window`` seconds of each setpoint segment after
  the first (i.e. before the next change, or the end), averaged over those windows. The first
  segment is left out: every run starts settled there. Without setpoint changes: the final window.
- ``stability_mk``: peak-to-peak of e over the same windows (largest of them).
- ``settling_s``: after the last setpoint change, the time until |e| enters and then stays within
  ±10 mK (the 100 GHz DWDM budget) to the end; NaN if the record does not end with at least
  2 s inside the band. ``settling_2pct_s``: the
  same with a band of 2 % of that step's size. For multi-step scenarios, ``settling_mean_s`` is
  the mean over every setpoint change, each measured until the next change.
- ``rmse_mk``: RMS of e over the whole run, transients included.
- ``overshoot_mk``: the largest excursion of e past the new setpoint in the step's direction,
  after each setpoint change (max over changes); 0 if none.
- ``peak_dev_mk``: the largest |e| within each disturbance's response window (onset to the next
  event or the end), max over disturbances.
- ``recovery_s``: after each disturbance onset, the time until |e| is back within ±10 mK and stays
  there until the next event (max over disturbances); NaN if it never recovers.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from tecctl.control.scenarios import Scenario

BAND_K = 0.010  # the ±10 mK DWDM budget


MIN_HOLD_S = 2.0  # a record must end with this long inside the band to count as settled


def _settle(t: np.ndarray, e: np.ndarray, band: float) -> float:
    """Time from t[0] until |e| stays within ``band`` to the end of the window; NaN when the
    window does not end with at least MIN_HOLD_S inside the band (a momentary crossing at the end
    of a record is not settling)."""
    outside = np.flatnonzero(np.abs(e) > band)
    if outside.size == 0:
        return 0.0
    last = outside[-1]
    if last == len(e) - 1 or t[-1] - t[last + 1] < MIN_HOLD_S:
        return math.nan
    return float(t[last + 1] - t[0])


def compute_metrics(t: np.ndarray, tc: np.ndarray, scenario: Scenario, ss_window: float = 10.0
                    ) -> dict[str, Any]:
    """Metrics of one closed-loop run. ``t``, ``tc``: shape (n,) arrays (s, °C)."""
    r = scenario.setpoint_array(t)
    e = tc - r
    changes = [(ts, v) for ts, v in scenario.setpoints[1:]]
    ends = [ts for ts, _ in changes[1:]] + [scenario.duration]
    ss_err, stab = [], []
    for end in ends:
        m = (t >= end - ss_window) & (t < end)
        if m.sum() > 1:
            ss_err.append(float(np.mean(np.abs(e[m]))))
            stab.append(float(np.ptp(e[m])))
    out: dict[str, Any] = {
        "rmse_mk": 1e3 * float(np.sqrt(np.mean(e * e))),
        "ss_error_mk": 1e3 * float(np.mean(ss_err)) if ss_err else math.nan,
        "stability_mk": 1e3 * float(np.max(stab)) if stab else math.nan,
    }
    if changes:
        prev = scenario.setpoints[0][1]
        settles, settles2, overs = [], [], []
        bounds = [ts for ts, _ in changes[1:]] + [scenario.duration]
        for (ts, v), nxt in zip(changes, bounds, strict=True):
            m = (t >= ts) & (t < nxt)
            step = v - prev
            settles.append(_settle(t[m], e[m], BAND_K))
            settles2.append(_settle(t[m], e[m], max(0.02 * abs(step), 1e-6)))
            over = np.max(np.sign(step) * e[m]) if m.any() and step != 0 else 0.0
            overs.append(max(0.0, float(over)))
            prev = v
        out["settling_s"] = settles[-1]
        out["settling_2pct_s"] = settles2[-1]
        out["settling_mean_s"] = float(np.mean(settles)) if not any(map(math.isnan, settles)) else math.nan
        out["overshoot_mk"] = 1e3 * max(overs)
    if scenario.disturbances:
        events = [*scenario.events(), scenario.duration]
        peaks, recs = [], []
        for d in scenario.disturbances:
            nxt = min((ev for ev in events if ev > d.start), default=scenario.duration)
            m = (t >= d.start) & (t < nxt)
            if not m.any():
                continue
            peaks.append(float(np.max(np.abs(e[m]))))
            recs.append(_settle(t[m], e[m], BAND_K))
        out["peak_dev_mk"] = 1e3 * max(peaks) if peaks else math.nan
        out["recovery_s"] = max(recs) if recs and not any(map(math.isnan, recs)) else math.nan
    return out


# Column order for tables (Table 4's columns first).
METRIC_COLUMNS = [
    ("ss_error_mk", "SS err (mK)"), ("settling_s", "Settling ±10 mK (s)"),
    ("settling_2pct_s", "Settling 2 % (s)"), ("rmse_mk", "RMSE (mK)"),
    ("stability_mk", "Stability p-p (mK)"), ("overshoot_mk", "Overshoot (mK)"),
    ("peak_dev_mk", "Peak dev (mK)"), ("recovery_s", "Recovery (s)"),
]
