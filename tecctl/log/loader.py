"""Validating loader for sweep logs."""

from __future__ import annotations

import itertools
import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tecctl.errors import LogError
from tecctl.inputs import read_json
from tecctl.log.writer import (
    BASE_COLUMNS,
    LATE_TOLERANCE_MIN_S,
    LATE_TOLERANCE_PERIODS,
    LOG_FORMAT,
    TRUTH_COLUMNS,
)
from tecctl.serials import serial_problem

#: a temperature that reads the same value, to the last logged digit, for this long (s; and at
#: least :data:`FROZEN_MIN_SAMPLES` rows) while the commanded current moves by at least
#: :data:`FROZEN_MIN_CURRENT_A` is a sensor that no longer sees the module (frozen, or off it):
#: on every preset and foreign family a 0.05 A step moves the cold side by more than 0.1 K within
#: 1 s, and a ±0.025 A square wave of 0.1 s half-period by more than 1 mK peak to peak (the
#: coarsest wire's resolution; tests/test_timing.py checks both), and a real sensor's noise alone
#: changes its reading's last digits
FROZEN_MIN_S = 3.0
FROZEN_MIN_SAMPLES = 30
FROZEN_MIN_CURRENT_A = 0.05


def _seconds(v: Any) -> float | None:
    """``v`` as a number of seconds >= 0, or None where it is not one."""
    ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v >= 0
    return float(v) if ok else None

@dataclass(frozen=True)
class RunTiming:
    """How a run began and ended (:meth:`SweepLog.run_starts`): ``at_rest``, the module settled
    at its first reading (the simulator); ``gap_s``, the seconds at 0 A since the run before's
    output went off (None: the run before did not run right before it, e.g. a resumed sweep's
    first new run); ``off_s``, when this run's output went off (s since its start; None: at its
    last command, as on the simulator)."""

    at_rest: bool
    gap_s: float | None = 0.0
    off_s: float | None = None

@dataclass
class SweepLog:
    """A validated log. ``data[col]`` are float arrays of shape (n_samples,)."""

    path: Path
    meta: dict[str, Any]
    data: dict[str, np.ndarray]

    @property
    def n_samples(self) -> int:
        return len(self.data["t_s"])

    @property
    def has_truth(self) -> bool:
        return all(c in self.data for c in TRUTH_COLUMNS)

    @property
    def period(self) -> float:
        return float(self.meta["sample_period_s"])

    @property
    def has_measured_times(self) -> bool:
        """Whether the log records when each sample was taken (``t_meas_s``; logs written
        before that column existed hold only the schedule)."""
        return "t_meas_s" in self.data

    def late_mask(self) -> np.ndarray:
        """Rows taken more than the log's tolerance off their schedule (after it, or before it:
        a stale reading), shape (n_samples,): the writer's ``late`` flag, or the measured time
        past the tolerance (a flag and a time that disagree count as late). All False for a log
        without measured times."""
        late = np.zeros(self.n_samples, dtype=bool)
        if "late" in self.data:
            late |= self.data["late"] != 0
        if self.has_measured_times:
            late |= np.abs(self.data["t_meas_s"] - self.data["t_s"]) > self.late_tolerance_s
        return late

    @property
    def late_tolerance_s(self) -> float:
        tol = self.meta.get("late_tolerance_s")
        return (float(tol) if isinstance(tol, (int, float))
                else max(LATE_TOLERANCE_PERIODS * self.period, LATE_TOLERANCE_MIN_S))

    def timing_problem(self) -> str | None:
        """One line saying how many samples were taken late (None: none was)."""
        late = self.late_mask()
        if not late.any():
            return None
        lag = (self.data["t_meas_s"] - self.data["t_s"] if self.has_measured_times
               else np.full(self.n_samples, np.nan))
        tol = self.late_tolerance_s
        if self.has_measured_times and float(np.min(lag)) < -tol:  # a stale reading among them
            return (f"{int(late.sum())} of {self.n_samples} samples were taken more than {tol:g} s "
                    f"off their scheduled time (worst {float(np.max(lag)):.3g} s late, "
                    f"{-float(np.min(lag)):.3g} s early: a stale reading the board sent before "
                    "its schedule): the log's time axis is not the module's")
        return (f"{int(late.sum())} of {self.n_samples} samples were taken more than "
                f"{tol:g} s after their scheduled time (worst "
                f"{float(np.max(lag)):.3g} s late): the current before each was held longer than "
                "logged")

    def sensor_problem(self) -> str | None:
        """One line naming the longest stretch over which the temperature reads one value while
        the current moves (:data:`FROZEN_MIN_S`), or None: a fit would learn a module that does
        not respond."""
        worst: tuple[float, int, float, float, int] | None = None  # span, rows, value, dI, run
        for k, r in enumerate(self.runs()):
            tc, amps, t = r["tc_c"], r["i_set_a"], r["t_s"]
            cuts = np.flatnonzero(np.diff(tc) != 0) + 1
            for a, b in itertools.pairwise([0, *cuts.tolist(), len(tc)]):
                span = float(t[b - 1] - t[a])
                # the currents commanded while it read this value (the row's own is held after)
                moved = float(np.ptp(amps[a:b - 1])) if b - a > 1 else 0.0
                if (b - a >= FROZEN_MIN_SAMPLES and span >= FROZEN_MIN_S
                        and moved >= FROZEN_MIN_CURRENT_A and (worst is None or span > worst[0])):
                    worst = (span, b - a, float(tc[a]), moved, k)
        if worst is None:
            return None
        span, n, value, moved, run = worst
        return (f"the temperature reads {value:.6f} °C unchanged for {n} samples ({span:.1f} s, "
                f"run {run}) while the current moved by {moved:.3f} A: a sensor that no longer "
                f"sees the module (frozen, or off it)")

    def runs(self) -> list[dict[str, np.ndarray]]:
        """The log split into its runs, in order; each a dict of column -> array."""
        run = self.data["run"].astype(int)
        cuts = np.flatnonzero(np.diff(run)) + 1
        bounds = [0, *cuts.tolist(), len(run)]
        return [{k: v[a:b] for k, v in self.data.items()} for a, b in itertools.pairwise(bounds)]

    def run_starts(self) -> list[RunTiming]:
        """Per run (as :meth:`runs`): whether it started with the module at rest at its first
        reading (the simulator puts it there) rather than where the run before left it (a
        board), and the time at 0 A since the run before. From each run's ``at_rest`` and
        ``gap_s`` in the meta; older logs: the simulator's runs with an initial temperature were
        at rest, nothing else, and every run followed the one before at once; a run the meta
        says nothing about (a log built by hand) is taken at rest, as the fit always did."""
        n = len(self.runs())
        info = [r for r in self.meta.get("runs", []) if isinstance(r, dict)]
        simulator = self.meta.get("driver") == "sim"
        out = []
        for k in range(n):
            if k >= len(info):
                out.append(RunTiming(True))
                continue
            r = info[k]
            flag, gap, off = r.get("at_rest"), r.get("gap_s", 0.0), r.get("off_s")
            at_rest = (bool(flag) if isinstance(flag, bool)
                       else simulator and r.get("initial_tc_c") is not None)
            out.append(RunTiming(at_rest, _seconds(gap), _seconds(off)))
        return out


def load_log(path: str | Path, allow_incomplete: bool = False) -> SweepLog:
    """Load and validate a log directory; raises :class:`LogError` with one clear line if bad."""
    p = Path(path)
    if not p.is_dir():
        raise LogError(f"{p}: no such log directory")
    meta_path, csv_path = p / "meta.json", p / "samples.csv"
    if not meta_path.is_file() or not csv_path.is_file():
        raise LogError(f"{p}: not a tecctl log (needs meta.json and samples.csv)")
    meta = read_json(meta_path, "log metadata", error=LogError)
    if not isinstance(meta, dict) or meta.get("format") != LOG_FORMAT:
        raise LogError(f"{meta_path}: unknown log format {meta.get('format') if isinstance(meta, dict) else meta!r}")
    if not meta.get("complete", False) and not allow_incomplete:
        fix = (f"continue it with `tecctl excite --resume {p}` (its whole runs are kept)"
               if meta.get("kind", "sweep") == "sweep" else "record the run again")
        raise LogError(f"{p}: incomplete log ({meta.get('end_reason', 'no reason recorded')}); "
                       f"{fix}")
    try:
        period = float(meta["sample_period_s"])
    except (KeyError, TypeError, ValueError):
        raise LogError(f"{meta_path}: missing or invalid sample_period_s") from None
    if not (math.isfinite(period) and period > 0):
        raise LogError(f"{meta_path}: sample_period_s must be a positive number of seconds, "
                       f"got {period}")
    module = meta.get("module")
    if module is not None and (why := serial_problem(module)) is not None:
        raise LogError(f"{meta_path}: module {why}")
    from tecctl.inputs.documents import LogMetaDoc
    from tecctl.inputs.schema import validate

    validate(LogMetaDoc, meta, str(meta_path), error=LogError)  # the keys read from here on
    try:
        text = csv_path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise LogError(f"{csv_path}: unreadable ({exc})") from None
    lines = text.split("\n")
    header = lines[0].strip().split(",")
    missing = [c for c in BASE_COLUMNS if c not in header]
    if missing:
        raise LogError(f"{csv_path}: missing columns {', '.join(missing)}")
    rows = lines[1:]
    if rows and rows[-1] == "":
        rows.pop()  # the newline after the last row
    elif rows and not meta.get("complete", False):
        rows.pop()  # a writer killed mid-row left it torn: the row was never whole
    try:
        with warnings.catch_warnings():  # an empty file is reported below, not as a numpy warning
            warnings.simplefilter("ignore", UserWarning)
            raw = np.loadtxt(rows, delimiter=",", ndmin=2)
    except ValueError as exc:
        raise LogError(f"{csv_path}: malformed row ({exc})") from None
    if raw.size == 0:
        raise LogError(f"{csv_path}: no samples")
    if raw.shape[1] != len(header):
        raise LogError(f"{csv_path}: rows have {raw.shape[1]} fields, header has {len(header)}")
    data = {c: raw[:, k] for k, c in enumerate(header)}
    for c in [*BASE_COLUMNS, *(k for k in ("t_meas_s", "late", "t_cmd_s") if k in data)]:
        bad = np.flatnonzero(~np.isfinite(data[c]))
        if bad.size:
            raise LogError(f"{csv_path}: NaN or infinite {c} at row {int(bad[0]) + 2}")
    run = data["run"]
    if np.any(np.diff(run) < 0) or np.any(run != np.round(run)):
        raise LogError(f"{csv_path}: run index must be a non-decreasing integer")
    t = data["t_s"]
    same_run = np.diff(run) == 0
    dts = np.diff(t)[same_run]
    if np.any(dts <= 0):
        row = int(np.flatnonzero(same_run & (np.diff(t) <= 0))[0]) + 3
        raise LogError(f"{csv_path}: time goes backwards at row {row}")
    if dts.size and np.max(np.abs(dts - period)) > 0.25 * period:
        row = int(np.flatnonzero(same_run & (np.abs(np.diff(t) - period) > 0.25 * period))[0]) + 3
        raise LogError(f"{csv_path}: sample period {float(np.diff(t)[row - 3]):.4g} s at row {row} "
                       f"does not match the declared {period:g} s")
    if not meta.get("complete", False):
        _recover_counts(meta, data, p)
    return SweepLog(path=p, meta=meta, data=data)


def _recover_counts(meta: dict[str, Any], data: dict[str, np.ndarray], p: Path) -> None:
    """An incomplete log's ``meta.json`` counts only what was synced at a run boundary: after
    SIGKILL it may say 0 samples over rows that are on disk. The rows are the truth: the counts
    (total and per run) are taken from them, and a log never closed says so in ``end_reason``
    (its ``n_samples_in_meta`` keeps what meta.json said)."""
    n = len(data["t_s"])
    run = data["run"].astype(int)
    if meta.get("n_samples") != n:
        meta["n_samples_in_meta"] = meta.get("n_samples")
        meta["n_samples"] = n
    for entry in meta.get("runs") or []:
        if isinstance(entry, dict) and isinstance(entry.get("run"), int):
            entry["n_samples"] = int(np.count_nonzero(run == entry["run"]))
    if meta.get("end_reason", "in progress") == "in progress" and "finished" not in meta:
        meta["end_reason"] = (f"not closed: the writing process was killed or crashed (or is "
                              f"still running); {n} samples recovered from {p / 'samples.csv'}")
        meta["not_closed"] = True
