"""The crash-safe log writer and the validating loader."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tecctl import __version__
from tecctl.driver import Sample
from tecctl.errors import ConfigError, LogError
from tecctl.log import LogWriter, load_log
from tecctl.log.writer import BASE_COLUMNS, LOG_FORMAT, TIME_COLUMNS, TRUTH_COLUMNS

PERIOD = 0.1
META = {"kind": "sweep", "module": "SN0001", "driver": "sim", "preset": "butterfly",
        "profile": "test", "sample_period_s": PERIOD}


def _sample(k: int, truth: bool = True) -> Sample:
    tr = ({"tc": 25.0 + k * 1e-3, "tm": 25.5, "th": 26.0, "q_load": 0.15, "dtc_dt": 0.01}
          if truth else None)
    return Sample(t=k * PERIOD, tc=25.0 + k * 1e-3, current=0.1 * (k % 3), truth=tr)


def write_log(path: Path, runs: tuple[int, ...] = (20, 15), truth: bool = True,
              complete: bool = True, reason: str = "completed", **kw: object) -> LogWriter:
    w = LogWriter(path, dict(META), with_truth=truth, **kw)  # type: ignore[arg-type]
    for n in runs:
        w.begin_run({"kind": "step", "duration_s": n * PERIOD})
        for k in range(n):
            s = _sample(k, truth)
            w.write(s.t, s, i_set=0.2 * k / n)
        w.end_run()
    w.close(complete, reason)
    return w


# ------------------------------------------------------------------------------------- roundtrip
def test_roundtrip_with_truth(tmp_path: Path) -> None:
    write_log(tmp_path / "log")
    log = load_log(tmp_path / "log")
    assert log.n_samples == 35
    assert list(log.data) == BASE_COLUMNS + TIME_COLUMNS + TRUTH_COLUMNS
    assert log.has_truth
    assert log.period == PERIOD
    meta = log.meta
    assert meta["format"] == LOG_FORMAT and meta["tecctl_version"] == __version__
    assert meta["complete"] is True and meta["end_reason"] == "completed"
    assert meta["module"] == "SN0001" and meta["n_samples"] == 35
    assert [r["n_samples"] for r in meta["runs"]] == [20, 15]
    assert meta["units"]["tc_c"] == "°C" and meta["units"]["i_set_a"] == "A"
    runs = log.runs()
    assert [len(r["t_s"]) for r in runs] == [20, 15]
    np.testing.assert_allclose(runs[1]["t_s"], np.arange(15) * PERIOD, atol=1e-6)
    np.testing.assert_allclose(runs[0]["tc_c"], 25.0 + np.arange(20) * 1e-3, atol=1e-6)
    np.testing.assert_allclose(runs[0]["i_meas_a"], 0.1 * (np.arange(20) % 3), atol=1e-6)
    np.testing.assert_allclose(runs[0]["i_set_a"], 0.2 * np.arange(20) / 20, atol=1e-6)
    np.testing.assert_allclose(runs[0]["sim_q_w"], 0.15)
    assert set(np.unique(log.data["run"])) == {0.0, 1.0}


def test_roundtrip_without_truth(tmp_path: Path) -> None:
    write_log(tmp_path / "log", truth=False)
    log = load_log(tmp_path / "log")
    assert list(log.data) == BASE_COLUMNS + TIME_COLUMNS and not log.has_truth


def test_samples_reach_disk_before_close(tmp_path: Path) -> None:
    """Crash safety: what was written is on disk while the sweep is still running."""
    w = LogWriter(tmp_path / "log", dict(META), with_truth=False, flush_interval=0.0)
    w.begin_run({"kind": "step"})
    for k in range(7):
        s = _sample(k, truth=False)
        w.write(s.t, s, 0.0)
    on_disk = json.loads((tmp_path / "log" / "meta.json").read_text())
    assert on_disk["complete"] is False and on_disk["end_reason"] == "in progress"
    with pytest.raises(LogError, match="incomplete log"):
        load_log(tmp_path / "log")
    assert load_log(tmp_path / "log", allow_incomplete=True).n_samples == 7
    w.close(False, "killed")
    w.close(True)  # a second close changes nothing
    assert load_log(tmp_path / "log", allow_incomplete=True).meta["end_reason"] == "killed"


# ---------------------------------------------------------------------------------- writer guards
def test_writer_refuses_a_non_empty_directory(tmp_path: Path) -> None:
    out = tmp_path / "log"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    with pytest.raises(ConfigError, match="not empty"):
        LogWriter(out, dict(META), with_truth=False)
    # --force replaces only what tecctl wrote (issue 15): a stranger's file is never deleted
    with pytest.raises(ConfigError, match="tecctl did not write"):
        LogWriter(out, dict(META), with_truth=False, force=True)
    assert (out / "notes.txt").read_text() == "keep me"


def test_writer_force_replaces_an_old_log(tmp_path: Path) -> None:
    write_log(tmp_path / "log", runs=(50,))
    write_log(tmp_path / "log", runs=(5,), force=True)
    assert load_log(tmp_path / "log").n_samples == 5


def test_writer_reports_an_unwritable_directory(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(ConfigError, match="cannot write to"):
        LogWriter(blocker / "log", dict(META), with_truth=False)


# -------------------------------------------------------------------------------- loader rejects
@pytest.fixture
def good(tmp_path: Path) -> Path:
    write_log(tmp_path / "log", truth=False)
    return tmp_path / "log"


def _rows(log: Path) -> list[list[str]]:
    lines = (log / "samples.csv").read_text().splitlines()
    return [line.split(",") for line in lines]


def _write_rows(log: Path, rows: list[list[str]]) -> None:
    (log / "samples.csv").write_text("\n".join(",".join(r) for r in rows) + "\n")


def _edit_meta(log: Path, **changes: object) -> None:
    meta = json.loads((log / "meta.json").read_text())
    meta.update(changes)
    (log / "meta.json").write_text(json.dumps(meta))


@pytest.mark.parametrize("column", BASE_COLUMNS)
def test_rejects_missing_column(good: Path, column: str) -> None:
    rows = _rows(good)
    k = rows[0].index(column)
    _write_rows(good, [r[:k] + r[k + 1:] for r in rows])
    with pytest.raises(LogError, match=f"missing columns {column}"):
        load_log(good)


@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
@pytest.mark.parametrize("column", ["tc_c", "i_meas_a", "t_s"])
def test_rejects_nan(good: Path, column: str, value: str) -> None:
    rows = _rows(good)
    rows[6][rows[0].index(column)] = value  # data row 6 is line 7 of the file
    _write_rows(good, rows)
    with pytest.raises(LogError, match=rf"NaN or infinite {column} at row 7"):
        load_log(good)


def test_rejects_time_going_backwards(good: Path) -> None:
    rows = _rows(good)
    rows[10][1] = rows[8][1]  # line 11 repeats an earlier time
    _write_rows(good, rows)
    with pytest.raises(LogError, match="time goes backwards at row 11"):
        load_log(good)


def test_time_restarts_at_each_run(good: Path) -> None:
    """A new run restarting at t = 0 is not time going backwards."""
    log = load_log(good)
    assert log.data["t_s"][20] == 0.0 and log.data["t_s"][19] > 0


def test_rejects_wrong_sample_period(good: Path) -> None:
    _edit_meta(good, sample_period_s=0.2)
    with pytest.raises(LogError, match=r"sample period 0\.1 s at row 3 does not match the declared"
                                       r" 0\.2 s"):
        load_log(good)


def test_rejects_a_gap_in_the_samples(good: Path) -> None:
    rows = _rows(good)
    del rows[5]  # one sample lost: line 6 now lies 0.2 s after line 5
    _write_rows(good, rows)
    with pytest.raises(LogError, match=r"sample period 0\.2 s at row 6"):
        load_log(good)


@pytest.mark.parametrize("period", [None, "fast", -1, 0, float("nan")])
def test_rejects_missing_or_invalid_period(good: Path, period: object) -> None:
    meta = json.loads((good / "meta.json").read_text())
    if period is None:
        del meta["sample_period_s"]
    else:
        meta["sample_period_s"] = period
    (good / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(LogError, match="sample_period_s"):
        load_log(good)


@pytest.mark.parametrize("text", ["{not json", "", "\xff\xfe"])
def test_rejects_malformed_meta(good: Path, text: str) -> None:
    (good / "meta.json").write_bytes(text.encode("latin-1"))
    with pytest.raises(LogError, match="malformed JSON"):
        load_log(good)


@pytest.mark.parametrize("meta", [[1, 2], {"format": "other/9"}, {"complete": True}])
def test_rejects_unknown_format(good: Path, meta: object) -> None:
    (good / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(LogError, match="unknown log format"):
        load_log(good)


def test_rejects_incomplete_unless_allowed(tmp_path: Path) -> None:
    write_log(tmp_path / "log", complete=False, reason="limit trip: too hot")
    with pytest.raises(LogError, match=r"incomplete log \(limit trip: too hot\)"):
        load_log(tmp_path / "log")
    log = load_log(tmp_path / "log", allow_incomplete=True)
    assert log.n_samples == 35 and log.meta["complete"] is False


def test_rejects_missing_directory_and_files(tmp_path: Path) -> None:
    with pytest.raises(LogError, match="no such log directory"):
        load_log(tmp_path / "absent")
    (tmp_path / "empty").mkdir()
    with pytest.raises(LogError, match="not a tecctl log"):
        load_log(tmp_path / "empty")


def test_rejects_a_log_without_samples(tmp_path: Path) -> None:
    write_log(tmp_path / "log", runs=(), truth=False)
    with pytest.raises(LogError, match="no samples"):
        load_log(tmp_path / "log")


def test_rejects_ragged_and_garbage_rows(good: Path) -> None:
    rows = _rows(good)
    rows[4] = rows[4][:-1]
    _write_rows(good, rows)
    with pytest.raises(LogError, match="malformed row"):
        load_log(good)
    rows[4] = ["0", "0.3", "warm", "0", "0"]
    _write_rows(good, rows)
    with pytest.raises(LogError, match="malformed row"):
        load_log(good)


def test_rejects_decreasing_run_index(good: Path) -> None:
    rows = _rows(good)
    rows[-1][0] = "0"  # the last sample jumps back into run 0
    _write_rows(good, rows)
    with pytest.raises(LogError, match="run index"):
        load_log(good)
