"""Crash-safe log writer."""

from __future__ import annotations

import os
import shutil
import time
from collections.abc import Iterable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, TextIO

from tecctl import __version__
from tecctl.driver import Sample
from tecctl.durable import (
    atomic_write_json,
    check_output,
    fsync_dir,
    output_lock,
    staging_path,
    swap_in,
    write_marker,
)
from tecctl.errors import ConfigError
from tecctl.serials import validate_serial

BASE_COLUMNS = ["run", "t_s", "tc_c", "i_set_a", "i_meas_a"]
TRUTH_COLUMNS = ["sim_tc_c", "sim_tm_c", "sim_th_c", "sim_q_w", "sim_dtc_dt_ks"]
TRUTH_KEYS = ["tc", "tm", "th", "q_load", "dtc_dt"]
UNITS = {"run": "index", "t_s": "s since run start", "tc_c": "°C", "i_set_a": "A", "i_meas_a": "A",
         "sim_tc_c": "°C", "sim_tm_c": "°C", "sim_th_c": "°C", "sim_q_w": "W",
         "sim_dtc_dt_ks": "K/s", "setpoint_c": "°C", "u_ff_a": "A", "u_fb_a": "A",
         "alpha_ff": "1", "dist_a": "A"}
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

    def __init__(self, path: str | Path, meta: dict[str, Any], with_truth: bool,
                 force: bool = False, flush_interval: float = 0.2,
                 extra_columns: list[str] | None = None,
                 inputs: Iterable[str | Path] = ()) -> None:
        self.target = Path(path)
        if meta.get("module") is not None:
            validate_serial(meta["module"], "module")
        check_output(self.target, force=force, inputs=inputs)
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
        self.columns = BASE_COLUMNS + (TRUTH_COLUMNS if with_truth else []) + self.extra_columns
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
            **meta,
        }
        self._csv: TextIO = (self.path / "samples.csv").open("w", buffering=1 << 16)
        self._csv.write(",".join(self.columns) + "\n")
        self._csv.flush()
        self._last_flush = time.monotonic()
        self.flush_interval = flush_interval
        self.n_samples = 0
        self._run_index = -1
        self._closed = False
        atomic_write_json(self.path / "meta.json", self.meta)

    def begin_run(self, info: dict[str, Any]) -> int:
        self._run_index += 1
        self.meta["runs"].append({"run": self._run_index, "n_samples": 0, **info})
        self._sync_meta()
        return self._run_index

    def write(self, t_run: float, sample: Sample, i_set: float,
              extra: dict[str, float] | None = None) -> None:
        row = f"{self._run_index},{t_run:.6f},{sample.tc:.6f},{i_set:.6f},{sample.current:.6f}"
        if self.with_truth:
            tr = sample.truth or {}
            row += "," + ",".join(f"{tr.get(k, float('nan')):.9g}" for k in TRUTH_KEYS)
        if self.extra_columns:
            ex = extra or {}
            row += "," + ",".join(f"{ex.get(k, float('nan')):.9g}" for k in self.extra_columns)
        self._csv.write(row + "\n")
        self.n_samples += 1
        self.meta["runs"][-1]["n_samples"] += 1
        now = time.monotonic()
        if now - self._last_flush >= self.flush_interval:
            self._csv.flush()
            self._last_flush = now

    def end_run(self) -> None:
        self._sync_meta()

    def _sync_meta(self) -> None:
        self._csv.flush()
        self._last_flush = time.monotonic()
        self.meta["n_samples"] = self.n_samples
        atomic_write_json(self.path / "meta.json", self.meta)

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
