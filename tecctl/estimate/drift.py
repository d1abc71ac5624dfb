"""Drift detection: the fitted model's errors on the running loop's data, tracked against the
baseline they had when the module was fresh, and an alert when they have grown past a stated
threshold for long enough.

The model watched is the module's fitted closed-form surrogate (``arxk``, the default of
``tecctl fit``): it needs no state estimate (its inputs are measured temperatures and currents),
so it runs beside *every* controller, model-based or not, and its errors are a property of the
module, not of the controller. It is never the adapted model (:mod:`tecctl.estimate.adapt`):
adaptation would hide the drift it is meant to reveal.

Every window of ``window_s`` of loop data (rows of :class:`~tecctl.estimate.online.RowStream`)
gives:

* ``held_bias`` (K/s, the alarm figure): the model's one-step residual (target − prediction)
  on the rows where the loop *holds* a temperature (T within ``HELD_K`` of a whole degree and
  within ``HELD_K`` of its value 2Δ before, for at least ``settle_s``), against the fresh
  module's residual at that same degree: per degree the *median* of the window's rows minus the
  baseline's median there, weighted over the degrees by their rows. At a hold the true dT/dt
  is zero, so the residual is the model's error in the current that holds there: what a
  drifted load, contact or Seebeck coefficient moves first, and what a feedforward or an MPC
  built on the model gets wrong. Comparing degree by degree removes the fit's own small,
  temperature-dependent bias, so the figure reads ~0 on the fresh module whatever is held.
* ``one_step_rmse`` (K/s) and ``free_run_rmse_mk`` (the model run free over the window's
  currents in ``horizon_s`` segments, :func:`~tecctl.estimate.online.free_run`): evidence for the
  record, not alarms (both move with what the window contains: a step or a disturbance).

The **baseline** (:class:`DriftBaseline`) is the fresh module's median held residual per
degree, from a first monitored run on the module as fitted (kept in the calibration record and
handed to later runs). The **threshold** (stated: :data:`BIAS_LIMIT`, :data:`PERSIST`): a window
*drifts* when ``|held_bias|`` exceeds ``bias_limit`` (6 mK/s: 4x the spread measured on fresh
paper-preset modules under the paper's PID); the module *needs recalibration* once ``persist``
consecutive windows drift (a disturbance moves one window, not two). A window with fewer than
``MIN_HELD`` held rows at degrees the baseline knows gives no verdict (``held_bias`` NaN). The
alert carries its evidence: the baseline, the windows that raised it, their figures.

Why medians and ``settle_s`` (issue 19: 1 false alert in 4 fresh runs, alerts on windows
before the crossing): the rule was means over every held row. A heat-load disturbance that the
loop rides out inside a hold leaves its rows "held" with the true load changed; in the
baseline run it moved that degree's mean, and so every later fresh window at that degree
(stray-path's false alert; butterfly's fresh windows sat near the limit for the same reason).
The median of a degree's rows ignores a disturbance that is a minority of them. Rows just
after a setpoint change carry a plant's slow modes settling (the current that holds the
degree still moving), which no baseline of another run reproduces: they count once the degree
has been held :data:`SETTLE_S`. :data:`SKIP_S` (rows at the start of a run not counted) was
replayed too and left at 0: ``settle_s`` already covers the start transient. The constants
were chosen with ``benchmarks/drift_tuning.py`` on SN0101 of each family (never on the
SN0001… modules ``benchmarks/adaptation.py`` evaluates); BIAS_LIMIT and PERSIST kept their
values there (benchmarks/reports/drift_tuning.md lists every rule replayed on the same runs).
:func:`crossing_hours` says when a drift is due to be seen, per degree, from the true plant.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from tecctl.estimate.online import RowStream, free_run_rmse_k, predict

WINDOW_S = 120.0
HORIZON_S = 30.0
#: a row is "held" when T is within this of a whole degree and of its value 2Δ before (K)
HELD_K = 0.03
#: held rows a degree needs (baseline) and a window needs (verdict)
MIN_HELD = 20
#: a window drifts when its held bias exceeds this (K/s)
BIAS_LIMIT = 6e-3
#: consecutive drifting windows that raise the alert
PERSIST = 2
#: a held row counts once the degree has been held this long (s): a plant's slow modes settle
#: after a setpoint change (chosen on SN0101 serials: benchmarks/drift_tuning.py)
SETTLE_S = 20.0
#: held rows in the first this many seconds of a run do not count (s); 0: SETTLE_S covers the
#: start transient (replayed at 120 s too, benchmarks/drift_tuning.py)
SKIP_S = 0.0


def held_rows(rows: np.ndarray, settle: int = 0, skip_s: float = 0.0
              ) -> tuple[np.ndarray, np.ndarray]:
    """(mask of held rows (n,), the whole degree each row is nearest (n,)) for rows (n, 7)
    in time order: a row counts once the ``settle`` rows before it held the same degree too,
    and when its time (column 0, s since the run started) is at least ``skip_s``."""
    temp = rows[:, 1]
    degree = np.round(temp)
    held = (np.abs(temp - degree) < HELD_K) & (np.abs(temp - rows[:, 5]) < HELD_K)
    if settle > 0:
        # rows held in a row at the same degree, up to and including each row
        run = np.zeros(len(rows), dtype=int)
        for i in range(len(rows)):
            same = i > 0 and held[i - 1] and degree[i - 1] == degree[i]
            run[i] = (run[i - 1] + 1 if same else 1) if held[i] else 0
        held = run > settle
    if skip_s > 0:
        held = held & (rows[:, 0] >= skip_s)
    return held, degree


@dataclass(frozen=True)
class DriftBaseline:
    """The fresh module's mean held residual (K/s) per whole degree held, and its row counts."""

    bias: dict[float, float]
    rows: dict[float, int]
    source: str = "this run"

    def to_dict(self) -> dict[str, Any]:
        return {"bias": {str(k): v for k, v in self.bias.items()},
                "rows": {str(k): v for k, v in self.rows.items()}, "source": self.source}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DriftBaseline:
        return cls({float(k): float(v) for k, v in d["bias"].items()},
                   {float(k): int(v) for k, v in d["rows"].items()}, str(d.get("source", "record")))

    @classmethod
    def from_residuals(cls, rows: np.ndarray, resid: np.ndarray, source: str = "this run",
                       settle: int = 0, skip_s: float = 0.0, median: bool = True
                       ) -> DriftBaseline:
        """From rows (n, 7) of a run on the fresh module and the model's residuals (n,), held
        rows counted as the monitor counts them (:func:`held_rows`); ``median`` False: the
        mean (the rule before issue 19's fix, for replays)."""
        held, degree = held_rows(rows, settle, skip_s)
        stat = np.median if median else np.mean
        bias, count = {}, {}
        for k in np.unique(degree[held]):
            m = held & (degree == k)
            if m.sum() >= MIN_HELD:  # the median: a disturbance in this run is no baseline
                bias[float(k)], count[float(k)] = float(stat(resid[m])), int(m.sum())
        return cls(bias, count, source)


@dataclass
class DriftWindow:
    """One window's figures."""

    t_end_s: float
    held_bias: float  # K/s; NaN: too few held rows for a verdict
    one_step_rmse: float
    free_run_rmse_mk: float
    drifting: bool = False
    hours: float | None = None  # the module's operating hours at the window's end, if known


@dataclass
class DriftAlert:
    """The "needs recalibration" alert: when it was raised and why."""

    t_s: float
    hours: float | None
    baseline: DriftBaseline
    evidence: list[DriftWindow] = field(default_factory=list)
    threshold: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"t_s": self.t_s, "operating_hours": self.hours,
                "baseline": self.baseline.to_dict(), "threshold": self.threshold,
                "evidence": [asdict(w) for w in self.evidence],
                "reason": (f"held bias {1e3 * self.evidence[-1].held_bias:+.1f} mK/s against the "
                           f"fresh module's, beyond ±{1e3 * self.threshold['bias_limit']:.1f} "
                           f"mK/s, in {len(self.evidence)} consecutive windows")
                if self.evidence else ""}


class DriftMonitor:
    """Watches ``model`` (an ``arx``/``arxk`` surrogate) on the loop's data.

    :param model: the module's fitted surrogate (not modified).
    :param dt: control period (s).
    :param baseline: the fresh module's figures; None: this run records them (run it on the
        module as fitted), and raises no alert.
    :param hours: a callable giving the module's operating hours now, for the evidence.
    """

    def __init__(self, model: Any, dt: float = 0.01, baseline: DriftBaseline | None = None,
                 window_s: float = WINDOW_S, horizon_s: float = HORIZON_S,
                 bias_limit: float = BIAS_LIMIT, persist: int = PERSIST,
                 settle_s: float = SETTLE_S, skip_s: float = SKIP_S, median: bool = True,
                 hours: Any = None) -> None:
        self.model = model
        self.stream = RowStream(model.lag_s, dt, keep=1 << 16)
        self.window = max(4, round(window_s / self.stream.lag_s))
        self.horizon = max(2, round(horizon_s / self.stream.lag_s))
        self.settle = max(0, round(settle_s / self.stream.lag_s))
        self.skip_s = float(skip_s)
        self.median = median  # False: means, the rule before issue 19's fix (for replays)
        self.baseline = baseline
        self.bias_limit, self.persist = bias_limit, persist
        self.hours = hours
        self.windows: list[DriftWindow] = []
        self.alert: DriftAlert | None = None
        self._t = 0.0
        self._since = 0

    @property
    def threshold(self) -> dict[str, float]:
        return {"bias_limit": self.bias_limit, "persist_windows": float(self.persist),
                "window_s": self.window * self.stream.lag_s,
                "horizon_s": self.horizon * self.stream.lag_s,
                "settle_s": self.settle * self.stream.lag_s, "skip_s": self.skip_s}

    @property
    def clock_s(self) -> float:
        """Run time seen so far (s)."""
        return self._t

    def observe(self, measurement: float, current: float, dt: float) -> None:
        """One control cycle (cheap; a window's figures are computed once every ``window_s``)."""
        if self.stream.push(self._t, measurement, current):
            self._since += 1
            if self._since >= self.window:
                self._since = 0
                self._close_window()
        self._t += dt

    def feed_rows(self, rows: np.ndarray, targets: np.ndarray) -> None:
        """Rows (n, 7) and their targets (n,) as :class:`RowStream` builds them, fed in order
        as if the loop had run (a window closes every ``window`` rows): a recorded run's
        monitor replayed with other constants."""
        for row, y in zip(rows, targets, strict=True):
            self.stream.rows.append(tuple(float(x) for x in row))
            self.stream.targets.append(float(y))
            self.stream.count += 1
            self._t = float(row[0]) + 2 * self.stream.lag_s  # the row completes one Δ after
            self._since += 1
            if self._since >= self.window:
                self._since = 0
                self._close_window()

    def held_bias(self, rows: np.ndarray, resid: np.ndarray, held: np.ndarray | None = None
                  ) -> float:
        """The window's held bias against the baseline (K/s; NaN: no verdict); ``held``: the
        rows that count (default :func:`held_rows` of these rows with the monitor's rule)."""
        if self.baseline is None:
            return float("nan")
        mask, degree = held_rows(rows, self.settle, self.skip_s)
        held = mask if held is None else held
        known = held & np.isin(degree, list(self.baseline.bias))
        if known.sum() < MIN_HELD:
            return float("nan")
        # per degree the median (a disturbance inside a hold moves a few of its rows, not the
        # figure), then the degrees weighted by their rows, as a mean is (a window holding a
        # drifted and an undrifted degree reads between them, not at the larger group)
        total = 0.0
        stat = np.median if self.median else np.mean
        for k in np.unique(degree[known]):
            m = known & (degree == k)
            total += m.sum() * (float(stat(resid[m])) - self.baseline.bias[float(k)])
        return float(total / known.sum())

    def _close_window(self) -> None:
        # the window's rows with the settle rows before them (a hold that began in the
        # previous window has settled for as long as it has been held, not since the window)
        ext, y_ext = self.stream.last(self.window + self.settle)
        held = held_rows(ext, self.settle, self.skip_s)[0][-self.window:]
        rows, y = ext[-self.window:], y_ext[-self.window:]
        resid = y - predict(self.model, rows)
        bias = self.held_bias(rows, resid, held)
        w = DriftWindow(self._t, bias, float(np.sqrt(np.mean(resid * resid))),
                        1e3 * free_run_rmse_k(self.model, rows, self.horizon),
                        hours=None if self.hours is None else float(self.hours()))
        w.drifting = bool(abs(bias) > self.bias_limit)  # NaN: False
        self.windows.append(w)
        if self.alert is None and w.drifting and self.baseline is not None:
            run = []
            for x in reversed(self.windows):
                if not x.drifting:
                    break
                run.append(x)
            if len(run) >= self.persist:
                self.alert = DriftAlert(self._t, w.hours, self.baseline, run[::-1],
                                        self.threshold)

    def finish(self) -> DriftBaseline | None:
        """At the end of a run without a baseline: the baseline this run's data give (None if
        it held no degree long enough); with one, None."""
        if self.baseline is not None or not self.stream.rows:
            return None
        rows, y = self.stream.last(len(self.stream.rows))
        base = DriftBaseline.from_residuals(rows, y - predict(self.model, rows),
                                            settle=self.settle, skip_s=self.skip_s,
                                            median=self.median)
        return base if base.bias else None

    def summary(self) -> dict[str, Any]:
        """What a run's record keeps: the baseline, the alert (None) and every window."""
        return {"baseline": None if self.baseline is None else self.baseline.to_dict(),
                "threshold": self.threshold,
                "alert": None if self.alert is None else self.alert.to_dict(),
                "windows": [asdict(w) for w in self.windows]}



def crossing_hours(model: Any, family: str, module: str | None, aging: str, degrees: list[float],
                   bias_limit: float = BIAS_LIMIT, step_h: float = 100.0,
                   horizon_h: float = 20_000.0) -> tuple[float, dict[float, float]]:
    """When the drift of ``aging`` crosses the monitor's threshold, from the *true* plant
    (module ``module`` of ``family``, noise-free), not from any run: (for the mean over
    ``degrees``, per degree), the first operating hour (grid ``step_h``) at which
    ``model``'s held bias at the plant's steady holding current there departs from the fresh
    plant's by more than ``bias_limit``; inf: not within ``horizon_h``. What a monitor watching
    that model is due to alarm on while it holds that degree."""
    import math

    from tecctl.plant.aging import age_network, age_params, get_aging
    from tecctl.plant.factory import make_plant

    prof = get_aging(aging)
    plant: Any = make_plant(family, module)

    def hold_current(hours: float, tc: float) -> float:
        if hasattr(plant, "params"):
            from tecctl.plant.states import holding_current

            return holding_current(age_params(plant.params, prof, hours), tc)
        from tecctl.plant.foreign.network import holding_state

        return holding_state(age_network(plant.network, prof, hours), tc)[0]

    def bias(hours: float) -> np.ndarray:  # at a hold the true dT/dt is 0: the residual is -ŷ
        rows = np.array([[0.0, t, (u := hold_current(hours, t)), t, u, t, u] for t in degrees])
        b = -predict(model, rows)
        return np.append(b, b.mean())

    fresh = bias(0.0)
    first = [math.inf] * (len(degrees) + 1)  # per degree, then the mean
    for h in np.arange(step_h, horizon_h + step_h / 2, step_h):
        over = np.abs(bias(float(h)) - fresh) > bias_limit
        first = [float(h) if o and math.isinf(f) else f for f, o in zip(first, over, strict=True)]
        if all(math.isfinite(f) for f in first):
            break
    return first[-1], {float(d): f for d, f in zip(degrees, first[:-1], strict=True)}
