"""Model-independent measurements of a module from its sweep: what acceptance compares with the
product's spec windows, whatever model the fit did or did not identify.

Each measurement is a least-squares fit of a physical law or a low-order response to the logged
samples (no plant model, no identified parameters)::

    tec_resistance_ohm     V = R I + α (T_sink − T_obj) + v0 over every sample with a voltage
    seebeck_v_per_k        readback (the TEC's terminal law: ohmic drop plus Seebeck EMF): R, α,
    sensor_offset_k        and −v0/α, the object sensor's offset against the sink sensor
    sink_joule_gain_k_per_a2  T_sink's first-order response to I and I²: its Joule DC gain
    sink_time_constant_s      (K/A², the hot side's path to the ambient) and time constant
    dc_gain_k_per_a        T_obj's second-order ARX response to I and I² (shared across runs):
    joule_gain_k_per_a2    the DC gains at zero current (K/A and K/A², Joule heating) and the
    time_constant_s        dominant time constant (s)
    rest_tc_c              the object temperature the module rests at under zero current (°C)

A measurement whose columns the log lacks (a board that reports no voltage or sink) is None: the
check that needs it is skipped, never passed.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

#: samples skipped at the start of each run (the first reading precedes the first command)
_SKIP = 1


def _finite(*cols: np.ndarray) -> np.ndarray:
    ok = np.ones(len(cols[0]), dtype=bool)
    for c in cols:
        ok &= np.isfinite(c)
    return ok


def _lstsq(a: np.ndarray, y: np.ndarray) -> np.ndarray | None:
    if a.shape[0] < 4 * a.shape[1]:
        return None
    coef, *_ = np.linalg.lstsq(a, y, rcond=None)
    return coef if np.all(np.isfinite(coef)) else None


def terminal_law(runs: list[dict[str, np.ndarray]]) -> dict[str, float | None]:
    """R (Ω), α (V/K) and the object sensor's offset (K) from V = R I + α (T_sink − T_obj) + v0.

    :param runs: the sweep's runs, each ``column -> array`` of shape (n,), with ``i_meas_a``,
        ``tc_c``, ``t_sink_c`` and ``v_meas_v``.
    """
    none: dict[str, float | None] = {"tec_resistance_ohm": None, "seebeck_v_per_k": None,
                                     "sensor_offset_k": None}
    rows, ys = [], []
    for r in runs:
        if "v_meas_v" not in r or "t_sink_c" not in r:
            return none
        i, tc, ts, v = (r[k][_SKIP:] for k in ("i_meas_a", "tc_c", "t_sink_c", "v_meas_v"))
        ok = _finite(i, tc, ts, v)
        rows.append(np.column_stack([i[ok], (ts - tc)[ok], np.ones(int(ok.sum()))]))
        ys.append(v[ok])
    if not rows:
        return none
    coef = _lstsq(np.vstack(rows), np.concatenate(ys))
    if coef is None or coef[1] == 0.0:
        return none
    r_ohm, alpha, v0 = (float(c) for c in coef)
    # a reading δ too warm makes T_sink − T_obj read δ too low: v0 = α δ, whichever sign the
    # module's wiring gives α
    return {"tec_resistance_ohm": r_ohm, "seebeck_v_per_k": abs(alpha),
            "sensor_offset_k": v0 / alpha}


def sink_response(runs: list[dict[str, np.ndarray]], period: float) -> dict[str, float | None]:
    """The sink sensor's first-order response to the Joule heat: T_s[k+1] = a T_s[k] + b1 I[k] +
    b2 I[k]² + c; the Joule DC gain b2/(1−a) (K/A², the hot side's path to the ambient times R)
    and the time constant −period/ln a (s)."""
    none: dict[str, float | None] = {"sink_joule_gain_k_per_a2": None,
                                     "sink_time_constant_s": None}
    rows, ys = [], []
    for r in runs:
        if "t_sink_c" not in r:
            return none
        ts, i = r["t_sink_c"][_SKIP:], r["i_meas_a"][_SKIP:]
        ok = _finite(ts[:-1], ts[1:])
        rows.append(np.column_stack([ts[:-1], i[:-1], i[:-1] ** 2, np.ones(len(i) - 1)])[ok])
        ys.append(ts[1:][ok])
    if not rows:
        return none
    coef = _lstsq(np.vstack(rows), np.concatenate(ys))
    if coef is None or not 0.0 < coef[0] < 1.0:
        return none
    a, _, b2, _ = (float(c) for c in coef)
    return {"sink_joule_gain_k_per_a2": b2 / (1.0 - a),
            "sink_time_constant_s": -period / math.log(a)}


def object_response(runs: list[dict[str, np.ndarray]], period: float) -> dict[str, float | None]:
    """T_obj's ARX(2) response to I and I² (one model over every run):
    T[k+1] = a1 T[k] + a2 T[k−1] + b1 I[k] + b2 I[k]² + c; DC gains b/(1−a1−a2), the rest
    temperature c/(1−a1−a2) and the dominant time constant from the slower AR root."""
    rows, ys = [], []
    for r in runs:
        t, i = r["tc_c"][_SKIP:], r["i_meas_a"][_SKIP:]
        if len(t) < 4:
            continue
        rows.append(np.column_stack([t[1:-1], t[:-2], i[1:-1], i[1:-1] ** 2,
                                     np.ones(len(t) - 2)]))
        ys.append(t[2:])
    coef = _lstsq(np.vstack(rows), np.concatenate(ys)) if rows else None
    none: dict[str, float | None] = {"dc_gain_k_per_a": None, "joule_gain_k_per_a2": None,
                                     "time_constant_s": None, "rest_tc_c": None}
    if coef is None:
        return none
    a1, a2, b1, b2, c = (float(v) for v in coef)
    denom = 1.0 - a1 - a2
    roots = np.roots([1.0, -a1, -a2])
    mag = float(np.max(np.abs(roots)))
    if not denom > 0 or not 0.0 < mag < 1.0:
        return none  # not a stable response: nothing to compare
    return {"dc_gain_k_per_a": b1 / denom, "joule_gain_k_per_a2": b2 / denom,
            "time_constant_s": -period / math.log(mag), "rest_tc_c": c / denom}


def measure(sweep: Any) -> dict[str, float | None]:
    """Every measurement above from a loaded sweep (:class:`tecctl.log.SweepLog`)."""
    runs, period = sweep.runs(), sweep.period
    return {**terminal_law(runs), **sink_response(runs, period), **object_response(runs, period)}


MEASUREMENTS: dict[str, str] = {
    "tec_resistance_ohm": "TEC resistance from the voltage readback (Ω)",
    "seebeck_v_per_k": "module Seebeck coefficient from the voltage readback (V/K)",
    "sensor_offset_k": "object sensor against the sink sensor, through the Seebeck EMF (K)",
    "sink_joule_gain_k_per_a2": "sink: Joule (I²) DC gain (K/A²)",
    "sink_time_constant_s": "sink: first-order time constant (s)",
    "dc_gain_k_per_a": "object: DC gain at zero current (K/A)",
    "joule_gain_k_per_a2": "object: Joule (I²) DC gain (K/A²)",
    "time_constant_s": "object: dominant time constant (s)",
    "rest_tc_c": "object: rest temperature at zero current (°C)",
}
