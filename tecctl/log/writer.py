"""Crash-safe log writer."""

from __future__ import annotations

import itertools
import json
import os
import shutil
import time
from collections.abc import Callable, Iterable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, TextIO

from tecctl import __version__
from tecctl.driver import Sample
from tecctl.durable import (
    MARKER,
    atomic_write_json,
    atomic_write_text,
    check_output,
    fsync_dir,
    output_lock,
    staging_path,
    swap_in,
    write_marker,
)
from tecctl.errors import ConfigError, LogError
from tecctl.inputs import read_json
from tecctl.serials import validate_serial

BASE_COLUMNS = ["run", "t_s", "tc_c", "i_set_a", "i_meas_a"]
#: beside the scheduled ``t_s``: when the sample was taken (the driver's reading time, s since the
#: run's start) and whether that was later than :data:`LATE_TOLERANCE_PERIODS` of a period
#: after its schedule (1) or not (0); and when the row's current command had been sent (the
#: driver's time after it returned, s since the run's start: on a board the command lands a
#: transaction or two after the reading, which a fit at 0.1 s rows must know). A log written
#: before these columns existed lacks them.
TIME_COLUMNS = ["t_meas_s", "late", "t_cmd_s"]
#: a sample taken more than this many sample periods after its scheduled instant is *late*: the
#: current before it was held that much longer than the log's fixed period says
LATE_TOLERANCE_PERIODS = 0.2
#: ... and at least this many seconds: a loaded host's scheduling floor (the empty loop's jitter
#: p99 reached ~6 ms, its max ~11 ms, on the team's 2-core machine) is no lost reply
LATE_TOLERANCE_MIN_S = 0.02
TRUTH_COLUMNS = ["sim_tc_c", "sim_tm_c", "sim_th_c", "sim_q_w", "sim_dtc_dt_ks"]
TRUTH_KEYS = ["tc", "tm", "th", "q_load", "dtc_dt"]
UNITS = {"run": "index", "t_s": "s since run start", "tc_c": "°C", "i_set_a": "A", "i_meas_a": "A",
         "t_meas_s": "s since run start (measured)", "late": "1: taken late (late_tolerance_s)",
         "t_cmd_s": "s since run start (measured, after the command was sent)",
         "sim_tc_c": "°C", "sim_tm_c": "°C", "sim_th_c": "°C", "sim_q_w": "W",
         "sim_dtc_dt_ks": "K/s", "setpoint_c": "°C", "u_ff_a": "A", "u_fb_a": "A",
         "alpha_ff": "1", "dist_a": "A", "i_measured": "1: i_meas_a read back, 0: commanded"}
LOG_FORMAT = "tecctl-log/1"


class LogWriter:
    """Writes a log directory as samples arrive.

    Rows are flushed to the OS at least every ``flush_interval`` seconds of wall time (and at every
    run boundary), so a killed process loses at most that much (the loader recovers the sample
    count from the rows, see :func:`tecctl.log.loader.load_log`); Ctrl-C, SIGTERM and exceptions
    lose nothing because :meth:`close` runs in the caller's ``finally``.

    The output goes through :func:`tecctl.durable.check_output` (never the working directory, an
    input, or a directory holding files tecctl did not write) and is locked for the writer's
    life (a second writer of it is refused at once). A new or empty directory is written in
    place. With ``force`` over an existing log the new one is written to a hidden sibling and
    swapped in only when it completes; an incomplete replacement is kept beside the old log, as
    ``<name>.incomplete-<UTC time>``, and the old log stays as it was. :attr:`path` is where the
    samples are (or ended up).

    :param inputs: paths the run reads (e.g. a model); the output may not be or hold one.
    """

    #: where a run boundary's ``meta.json`` goes: None, written durably here and now; else
    #: ``meta_writer(path, text)`` (a station hands it to a thread of its own, so one module's
    #: disk write never holds up the other modules' turns on a bus)
    meta_writer: Callable[[Path, str], None] | None = None

    def __init__(self, path: str | Path, meta: dict[str, Any], with_truth: bool,
                 force: bool = False, flush_interval: float = 0.2,
                 extra_columns: list[str] | None = None,
                 inputs: Iterable[str | Path] = ()) -> None:
        self.target = Path(path)
        if meta.get("module") is not None:
            validate_serial(meta["module"], "module")
        check_output(self.target, force=force, inputs=inputs)
        # what discard() removes: the outermost directory this writer is about to create
        self._made: Path | None = next((d for d in reversed([self.target, *self.target.parents])
                                        if not d.exists()), None)
        replacing = self.target.is_dir() and any(self.target.iterdir())
        self.path = staging_path(self.target) if replacing else self.target
        self._staged = replacing
        try:
            self.target.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"cannot write to {self.target}: {exc.strerror or exc}") from None
        self._lock = output_lock(self.target)
        self._lock.__enter__()
        try:
            if self._staged and self.path.exists():
                shutil.rmtree(self.path)  # a stale staging dir of a dead process with our pid
            self.path.mkdir(parents=True, exist_ok=True)
            write_marker(self.path, "log")
        except OSError as exc:
            self._lock.__exit__(None, None, None)
            raise ConfigError(f"cannot write to {self.target}: {exc.strerror or exc}") from None
        except BaseException:
            self._lock.__exit__(None, None, None)
            raise
        self.extra_columns = list(extra_columns or [])
        self.columns = (BASE_COLUMNS + TIME_COLUMNS + (TRUTH_COLUMNS if with_truth else [])
                        + self.extra_columns)
        self.with_truth = with_truth
        self.meta: dict[str, Any] = {
            "format": LOG_FORMAT,
            "tecctl_version": __version__,
            "created": datetime.now(UTC).isoformat(timespec="seconds"),
            "complete": False,
            "end_reason": "in progress",
            "columns": self.columns,
            "units": {c: UNITS.get(c, "") for c in self.columns},
            "runs": [],
            "n_samples": 0,
            "late_samples": 0,
            **meta,
        }
        period = self.meta.get("sample_period_s")
        #: how late a sample may be taken before it is marked (s; None: no period declared)
        self.late_tolerance_s = (max(LATE_TOLERANCE_PERIODS * float(period), LATE_TOLERANCE_MIN_S)
                                 if isinstance(period, (int, float)) and period > 0 else None)
        self.meta["late_tolerance_s"] = self.late_tolerance_s
        self.late_samples = 0
        self._csv: TextIO = (self.path / "samples.csv").open("w", buffering=1 << 16)
        self._csv.write(",".join(self.columns) + "\n")
        self._csv.flush()
        self._last_flush = time.monotonic()
        self.flush_interval = flush_interval
        self.n_samples = 0
        self._run_index = -1
        self._closed = False
        atomic_write_json(self.path / "meta.json", self.meta)

    @classmethod
    def resume(cls, path: str | Path, keep_runs: int, updates: dict[str, Any],
               flush_interval: float = 0.2) -> LogWriter:
        """Reopen the incomplete log at ``path`` to append: its first ``keep_runs`` runs (the
        caller checked they are whole) stay, every row after them is dropped (a run cut short
        restarts from its start), and new runs continue the run index. ``updates`` go into the
        meta (the device, the check of this session); ``resumed`` lists each resumption.

        The truncated samples.csv is written atomically (a temporary file renamed over it), so
        a crash while resuming leaves the old rows or the kept ones, never a torn file."""
        self = cls.__new__(cls)
        self.target = self.path = Path(path)
        self._staged = False
        self._made = None
        self._lock = output_lock(self.target)
        self._lock.__enter__()
        try:
            meta = read_json(self.path / "meta.json", "log metadata", error=LogError)
            csv_path = self.path / "samples.csv"
            try:
                lines = csv_path.read_text().split("\n")
            except (OSError, UnicodeDecodeError) as exc:
                raise LogError(f"{csv_path}: unreadable ({exc})") from None
            header, rows = lines[0], lines[1:-1]  # the last piece: "" or a torn row
            # the loader checked the run index never decreases: the kept runs are a prefix
            kept = list(itertools.takewhile(lambda r: int(r.split(",", 1)[0]) < keep_runs, rows))
            atomic_write_text(csv_path, "\n".join([header, *kept]) + "\n")
            previous = {"at": datetime.now(UTC).isoformat(timespec="seconds"),
                        "after_runs": keep_runs, "dropped_samples": len(rows) - len(kept),
                        "previous_end_reason": meta.get("end_reason")}
            meta.update(updates)
            meta.pop("finished", None)
            meta.update(complete=False, end_reason="in progress", runs=meta["runs"][:keep_runs],
                        n_samples=len(kept), resumed=[*meta.get("resumed", []), previous])
            self.meta = meta
            self.columns = header.strip().split(",")
            self.with_truth = all(c in self.columns for c in TRUTH_COLUMNS)
            self.extra_columns = [c for c in self.columns if c not in BASE_COLUMNS
                                  and c not in TIME_COLUMNS and c not in TRUTH_COLUMNS]
            # the late marks of the kept runs stay counted; the tolerance is the log's own
            tol = meta.get("late_tolerance_s")
            self.late_tolerance_s = float(tol) if isinstance(tol, (int, float)) else None
            self.late_samples = sum(int(r.get("late_samples", 0)) for r in meta["runs"])
            meta["late_samples"] = self.late_samples
            self._csv = csv_path.open("a", buffering=1 << 16)
        except OSError as exc:
            self._lock.__exit__(None, None, None)
            raise ConfigError(f"cannot resume {self.target}: {exc.strerror or exc}") from None
        except BaseException:
            self._lock.__exit__(None, None, None)
            raise
        self._last_flush = time.monotonic()
        self.flush_interval = flush_interval
        self.n_samples = len(kept)
        self._run_index = keep_runs - 1
        self._closed = False
        atomic_write_json(self.path / "meta.json", self.meta)
        return self

    def discard(self) -> None:
        """Close a log that never held a sample and leave nothing behind: the directories this
        writer made are removed (a parent only while empty: another log may be in it), one that
        was there (empty) is emptied again, a replacement's staging directory is removed (the old
        log stays). The retry of a run that never started then writes the same ``--out``."""
        if self._closed:
            return
        self._closed = True
        made = [] if self._made is None else [self.target, *(
            d for d in self.target.parents if d == self._made or self._made in d.parents)]
        try:
            self._csv.close()
            if self._staged or made:
                shutil.rmtree(self.path, ignore_errors=True)
            else:
                for name in ("samples.csv", "meta.json", MARKER):
                    (self.path / name).unlink(missing_ok=True)
            self.path = self.target
        finally:
            self._lock.__exit__(None, None, None)  # its file is beside the target
        for d in made[1:]:
            try:
                d.rmdir()
            except OSError:  # not empty: something else lives there
                break

    def begin_run(self, info: dict[str, Any]) -> int:
        self._run_index += 1
        self.meta["runs"].append({"run": self._run_index, "n_samples": 0, **info})
        self._sync_meta()
        return self._run_index

    def is_late(self, t_run: float, t_meas: float) -> bool:
        """Whether a sample scheduled at ``t_run`` and taken at ``t_meas`` is marked late: taken
        more than the tolerance after its schedule, or before it (a stale reading: a status the
        board sent earlier, reused while no fresh one came)."""
        return self.late_tolerance_s is not None and abs(t_meas - t_run) > self.late_tolerance_s

    def write(self, t_run: float, sample: Sample, i_set: float,
              extra: dict[str, float] | None = None, t_meas: float | None = None,
              command_late: bool = False, t_cmd: float | None = None) -> bool:
        """Append one row: ``t_run`` the scheduled instant, ``t_meas`` when the sample was
        taken, ``t_cmd`` when its command had been sent (all s since the run's start; None:
        on schedule, as a virtual clock keeps it; ``t_cmd`` None: when the sample was taken);
        ``command_late``: the row's command was applied late (a retried write), which marks it
        late whenever it was taken. Returns whether the row is marked late."""
        t_taken = t_run if t_meas is None else float(t_meas)
        late = command_late or self.is_late(t_run, t_taken)
        row = (f"{self._run_index},{t_run:.6f},{sample.tc:.6f},{i_set:.6f},{sample.current:.6f},"
               f"{t_taken:.6f},{int(late)}")
        if "t_cmd_s" in self.columns:  # (a resumed log from before the column: without it)
            row += f",{t_taken if t_cmd is None else float(t_cmd):.6f}"
        if self.with_truth:
            tr = sample.truth or {}
            row += "," + ",".join(f"{tr.get(k, float('nan')):.9g}" for k in TRUTH_KEYS)
        if self.extra_columns:
            ex = extra or {}
            row += "," + ",".join(f"{ex.get(k, float('nan')):.9g}" for k in self.extra_columns)
        self._csv.write(row + "\n")
        self.n_samples += 1
        self.meta["runs"][-1]["n_samples"] += 1
        if late:
            self.late_samples += 1
            self.meta["runs"][-1]["late_samples"] = (
                self.meta["runs"][-1].get("late_samples", 0) + 1)
        now = time.monotonic()
        if now - self._last_flush >= self.flush_interval:
            self._csv.flush()
            self._last_flush = now
        return late

    def end_run(self) -> None:
        self._sync_meta()

    def _sync_meta(self) -> None:
        self._csv.flush()
        self._last_flush = time.monotonic()
        self.meta["n_samples"] = self.n_samples
        self.meta["late_samples"] = self.late_samples
        if self.meta_writer is None:
            atomic_write_json(self.path / "meta.json", self.meta)
        else:  # the text now (the meta as it is), the durable write where the caller says
            self.meta_writer(self.path / "meta.json", json.dumps(self.meta, indent=2) + "\n")

    def close(self, complete: bool, reason: str = "completed", extra: dict[str, Any] | None = None
              ) -> None:
        """Finish the log: rows fsynced, ``meta.json`` written with ``complete`` and ``reason``,
        a replacement swapped in (complete) or kept beside the old log (not), the lock released.
        A second call does nothing."""
        if self._closed:
            return
        self._closed = True
        try:
            self.meta["complete"] = complete
            self.meta["end_reason"] = reason
            self.meta["finished"] = datetime.now(UTC).isoformat(timespec="seconds")
            if extra:
                self.meta.update(extra)
            try:
                self._csv.flush()
                os.fsync(self._csv.fileno())
            finally:
                self._csv.close()
            self.meta["n_samples"] = self.n_samples
            self.meta["late_samples"] = self.late_samples
            atomic_write_json(self.path / "meta.json", self.meta)
            if self._staged:
                if complete:
                    swap_in(self.path, self.target)
                    self.path = self.target
                else:
                    kept = self.target.with_name(
                        f"{self.target.name}.incomplete-{datetime.now(UTC):%Y%m%dT%H%M%S}")
                    os.rename(self.path, kept)
                    fsync_dir(kept.parent)
                    self.path = kept
        finally:
            self._lock.__exit__(None, None, None)
