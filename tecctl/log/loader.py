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
from tecctl.log.writer import BASE_COLUMNS, LOG_FORMAT, TRUTH_COLUMNS
from tecctl.serials import serial_problem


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

    def runs(self) -> list[dict[str, np.ndarray]]:
        """The log split into its runs, in order; each a dict of column -> array."""
        run = self.data["run"].astype(int)
        cuts = np.flatnonzero(np.diff(run)) + 1
        bounds = [0, *cuts.tolist(), len(run)]
        return [{k: v[a:b] for k, v in self.data.items()} for a, b in itertools.pairwise(bounds)]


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
        raise LogError(f"{p}: incomplete log ({meta.get('end_reason', 'no reason recorded')}); "
                       "re-run the sweep or pass --allow-incomplete")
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
    for c in BASE_COLUMNS:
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
