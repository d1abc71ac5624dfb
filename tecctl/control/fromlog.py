"""A SOPDT around the operating point identified from a sweep log, without driving the module:
the model behind ``tecctl tune --from-log RUNS_DIR`` (then SIMC, then the closed-loop check on
the driver).

Model, per run j of the sweep that starts within ``window_k`` of the setpoint (a sweep run starts
at rest, :meth:`~tecctl.driver.Driver.start_run`)::

    y_j(t) = y0_j + K · G(s)[u_j − uh_j](t),   G(s) = e^{−Ls} / ((1 + T1 s)(1 + T2 s))

linear in the current around the run's own holding current uh_j, with the log's zero-order-hold
input (``i_set_a`` applies from its sample to the next). Given (T1, T2, L) the model is linear in
K, y0_j and K·uh_j, which are solved exactly (variable projection); (T1, T2, L) by least squares
from a few starts. The delay is resolved by linear interpolation of the delayed input between
samples.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tecctl.control.tuning import Fopdt
from tecctl.errors import ConfigError


@dataclass
class LogRun:
    """One sweep run: ``tc`` (°C) and ``current`` (A, applied from each sample to the next),
    shape (n,), at the log's period."""

    tc: np.ndarray
    current: np.ndarray
    source: str


def load_runs(runs_dir: str | Path) -> tuple[list[LogRun], float]:
    """The runs of a sweep log directory, or of every log directory directly inside it, and
    their (common) sample period (s)."""
    from tecctl.log.loader import load_log

    p = Path(runs_dir)
    dirs = [p] if (p / "meta.json").is_file() else sorted(
        d for d in p.iterdir() if (d / "meta.json").is_file()) if p.is_dir() else []
    if not dirs:
        raise ConfigError(f"--from-log {runs_dir}: no sweep log there (a directory with "
                          f"meta.json and samples.csv from `tecctl excite`, or one holding such "
                          f"directories)")
    runs: list[LogRun] = []
    periods = set()
    for d in dirs:
        log = load_log(d)
        periods.add(round(log.period, 9))
        runs += [LogRun(r["tc_c"], r["i_set_a"], f"{d.name}#{int(r['run'][0])}")
                 for r in log.runs() if len(r["t_s"]) >= 10]
    if len(periods) != 1:
        raise ConfigError(f"--from-log {runs_dir}: logs with different sample periods "
                          f"({', '.join(f'{v:g}' for v in sorted(periods))} s)")
    return runs, periods.pop()


def _sopdt_filter(t1: float, t2: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """The ZOH discretisation (b, a) of 1/((1 + T1 s)(1 + T2 s)) at period ``dt``: two exact
    first-order lags in series, the second one's input taken as the first's sample mean."""
    from scipy.signal import cont2discrete

    num, den, _ = cont2discrete(([1.0], [t1 * t2, t1 + t2, 1.0]), dt, method="zoh")
    return np.asarray(num).ravel(), np.asarray(den).ravel()


def _delayed(u: np.ndarray, lag: float, dt: float) -> np.ndarray:
    """``u`` (shape (n,), zero before the start) delayed by ``lag`` s, interpolated linearly
    between samples."""
    d = lag / dt
    k = math.floor(d)
    a = d - k
    out = np.zeros_like(u)
    if k < u.size:
        out[k:] += (1.0 - a) * u[:u.size - k]
    if k + 1 < u.size:
        out[k + 1:] += a * u[:u.size - k - 1]
    return out


def _design(runs: list[LogRun], t1: float, t2: float, lag: float, dt: float
            ) -> tuple[np.ndarray, np.ndarray]:
    """(A, y): A of shape (n_total, 1 + 2·n_runs) with columns [G·u | per-run 1 | per-run G·1],
    y the stacked temperatures, shape (n_total,)."""
    from scipy.signal import lfilter

    b, a = _sopdt_filter(t1, t2, dt)
    n_runs = len(runs)
    rows = sum(r.tc.size for r in runs)
    design = np.zeros((rows, 1 + 2 * n_runs))
    y = np.empty(rows)
    i = 0
    for j, r in enumerate(runs):
        n = r.tc.size
        design[i:i + n, 0] = lfilter(b, a, _delayed(r.current, lag, dt))
        design[i:i + n, 1 + j] = 1.0
        design[i:i + n, 1 + n_runs + j] = -lfilter(b, a, _delayed(np.ones(n), lag, dt))
        y[i:i + n] = r.tc
        i += n
    return design, y


def fit_sopdt(runs: list[LogRun], dt: float) -> tuple[Fopdt, dict[str, Any]]:
    """Least-squares output-error SOPDT (see the module docstring) of ``runs``; returns the
    model (``tau_s`` ≥ ``tau2_s``) and the fit's statistics."""
    from scipy.optimize import least_squares

    def residual(p: np.ndarray) -> np.ndarray:
        design, y = _design(runs, math.exp(p[0]), math.exp(p[1]), p[2], dt)
        coef, *_ = np.linalg.lstsq(design, y, rcond=None)
        return np.asarray(design @ coef - y)

    best = None
    for t1, t2 in ((2.0, 0.2), (10.0, 0.5), (30.0, 1.0), (5.0, 2.0)):
        sol = least_squares(residual, [math.log(t1), math.log(t2), 0.5 * dt],
                            bounds=([math.log(1e-3), math.log(1e-3), 0.0],
                                    [math.log(1e4), math.log(1e4), 2.0]), x_scale=[1.0, 1.0, dt])
        if best is None or sol.cost < best.cost:
            best = sol
    assert best is not None
    t1, t2, lag = math.exp(best.x[0]), math.exp(best.x[1]), float(best.x[2])
    design, y = _design(runs, t1, t2, lag, dt)
    coef, *_ = np.linalg.lstsq(design, y, rcond=None)
    k = float(coef[0])
    rmse = float(np.sqrt(np.mean((design @ coef - y) ** 2)))
    t1, t2 = max(t1, t2), min(t1, t2)
    return Fopdt(k, t1, lag, t2), {"rmse_mk": 1e3 * rmse, "n_samples": int(y.size)}


def identify_from_log(runs_dir: str | Path, setpoint: float, window_k: float = 3.0
                      ) -> tuple[Fopdt, dict[str, Any]]:
    """The SOPDT of the runs of ``runs_dir`` that start within ``window_k`` of ``setpoint``
    (each kept until it first leaves 2·``window_k``: the linear model is local)."""
    runs, dt = load_runs(runs_dir)
    near = []
    for r in runs:
        if abs(r.tc[0] - setpoint) > window_k:
            continue
        out = np.flatnonzero(np.abs(r.tc - setpoint) > 2.0 * window_k)
        end = int(out[0]) if out.size else r.tc.size
        if end >= 10:
            near.append(LogRun(r.tc[:end], r.current[:end], r.source))
    if not near:
        starts = ", ".join(f"{r.tc[0]:.1f}" for r in runs[:8])
        raise ConfigError(f"--from-log {runs_dir}: no run starts within ±{window_k:g} K of "
                          f"{setpoint:g} °C (runs start at {starts}{' …' if len(runs) > 8 else ''}"
                          f" °C); tune at a setpoint the sweep covers")
    model, stats = fit_sopdt(near, dt)
    if not (model.gain_k_per_a > 0 and math.isfinite(model.gain_k_per_a)):
        raise ConfigError(f"--from-log {runs_dir}: the identified static gain "
                          f"{model.gain_k_per_a:g} K/A is not positive; the sweep near "
                          f"{setpoint:g} °C does not excite the module enough")
    stats.update(runs=[r.source for r in near], log_period_s=dt, window_k=window_k,
                 setpoint_c=setpoint, runs_dir=str(runs_dir))
    return model, stats
