"""Crash-safe log writer."""

from __future__ import annotations

import json
import os
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, TextIO

from tecctl import __version__
from tecctl.driver import Sample
from tecctl.errors import ConfigError

BASE_COLUMNS = ["run", "t_s", "tc_c", "i_set_a", "i_meas_a"]
TRUTH_COLUMNS = ["sim_tc_c", "sim_tm_c", "sim_th_c", "sim_q_w", "sim_dtc_dt_ks"]
TRUTH_KEYS = ["tc", "tm", "th", "q_load", "dtc_dt"]
UNITS = {"run": "index", "t_s": "s since run start", "tc_c": "°C", "i_set_a": "A", "i_meas_a": "A",
         "sim_tc_c": "°C", "sim_tm_c": "°C", "sim_th_c": "°C", "sim_q_w": "W",
         "sim_dtc_dt_ks": "K/s", "setpoint_c": "°C", "u_ff_a": "A", "u_fb_a": "A",
         "alpha_ff": "1", "dist_a": "A"}
LOG_FORMAT = "tecctl-log/1"


def _atomic_write_json(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_suffix(".json.tmp")
    with tmp.open("w") as f:
        json.dump(data, f, indent=2)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class LogWriter:
    """Writes a log directory as samples arrive.

    Rows are flushed to the OS at least every ``flush_interval`` seconds of wall time (and at every
    run boundary), so a killed process loses at most that much; Ctrl-C and exceptions lose nothing
    because :meth:`close` runs in the caller's ``finally``.
    """

    def __init__(self, path: str | Path, meta: dict[str, Any], with_truth: bool,
                 force: bool = False, flush_interval: float = 0.2,
                 extra_columns: list[str] | None = None) -> None:
        self.path = Path(path)
        if self.path.exists() and any(self.path.iterdir()) and not force:
            raise ConfigError(f"output {self.path} exists and is not empty (use --force to overwrite)")
        try:
            self.path.mkdir(parents=True, exist_ok=True)
            probe = self.path / ".write-test"
            probe.write_text("")
            probe.unlink()
        except OSError as exc:
            raise ConfigError(f"cannot write to {self.path}: {exc.strerror or exc}") from None
        for stale in ("samples.csv", "meta.json"):
            (self.path / stale).unlink(missing_ok=True)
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
        _atomic_write_json(self.path / "meta.json", self.meta)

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
        _atomic_write_json(self.path / "meta.json", self.meta)

    def close(self, complete: bool, reason: str = "completed", extra: dict[str, Any] | None = None
              ) -> None:
        if self._closed:
            return
        self._closed = True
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
        _atomic_write_json(self.path / "meta.json", self.meta)
