"""Issue 18: a module can be retired (hidden from `modules list`, its runs kept) or have its serial
corrected (runs moved, merged, the correction kept), and the record exports for the MES."""

from __future__ import annotations

import csv
import io
import json
import sqlite3
import sys
from pathlib import Path

import pytest
from test_excite_cli import assert_clean_error
from typer.testing import CliRunner

from tecctl.cli import app
from tecctl.db import CalibrationDB


def modules(runner: CliRunner, db: Path, *args: str) -> list[dict[str, object]]:
    r = runner.invoke(app, ["modules", "list", "--db", str(db), "--json", *args])
    assert r.exit_code == 0, r.output
    return json.loads(r.stdout)["modules"]  # type: ignore[no-any-return]


@pytest.fixture
def record(tmp_path: Path) -> Path:
    """SN1 swept and fitted (pass); run7, a log directory's name, swept and fitted later (a
    serial that should have been SN2); SN3 swept."""
    path = tmp_path / "line.db"
    with CalibrationDB(path) as db:
        db.record("excite", serial="SN1", lot="L1", log_path=tmp_path / "a", log_sha256="a" * 64)
        db.record("fit", serial="SN1", lot="L1", log_path=tmp_path / "a", log_sha256="a" * 64,
                  model_path=tmp_path / "ma", verdict="pass",
                  metrics={"pinn": {"r2": 0.99}}, acceptance={"verdict": "pass", "failed": []})
        db.record("excite", serial="SN2", lot="L1")
        db.record("fit", serial="SN2", lot="L1", model_path=tmp_path / "m2", verdict="fail",
                  acceptance={"verdict": "reject", "failed": ["sink"]})
        db.record("excite", serial="run7", log_path=tmp_path / "run7")
        db.record("fit", serial="run7", log_path=tmp_path / "run7", model_path=tmp_path / "m7",
                  verdict="pass", acceptance={"verdict": "pass", "failed": []})
        db.record("excite", serial="SN3", lot="L2")
    return path


def test_retire_hides_and_unretire_brings_back(record: Path) -> None:
    runner = CliRunner()
    r = runner.invoke(app, ["modules", "retire", "SN3", "--reason", "scrapped", "--db",
                            str(record)])
    assert r.exit_code == 0, r.output
    assert [m["module"] for m in modules(runner, record)] == ["SN1", "SN2", "run7"]
    every = {m["module"]: m for m in modules(runner, record, "--all")}
    assert set(every) == {"SN1", "SN2", "SN3", "run7"} and every["SN3"]["retired_at"]
    with CalibrationDB(record) as db:
        assert len(db.runs("SN3")) == 1  # nothing deleted
    show = runner.invoke(app, ["modules", "show", "SN3", "--db", str(record)])
    assert "RETIRED" in show.stdout and "scrapped" in show.stdout
    assert_clean_error(runner.invoke(app, ["modules", "retire", "SN3", "--db", str(record)]), 2,
                       "already retired")
    assert runner.invoke(app, ["modules", "unretire", "SN3", "--db", str(record)]).exit_code == 0
    assert "SN3" in [m["module"] for m in modules(runner, record)]
    assert_clean_error(runner.invoke(app, ["modules", "unretire", "SN3", "--db", str(record)]),
                       2, "is not retired")
    assert_clean_error(runner.invoke(app, ["modules", "retire", "SN9", "--db", str(record)]), 2,
                       "module SN9 is not in")
    assert_clean_error(runner.invoke(app, ["modules", "retire", "../x", "--db", str(record)]), 2)


def test_correct_merges_into_the_real_serial(record: Path) -> None:
    runner = CliRunner()
    r = runner.invoke(app, ["modules", "correct", "run7", "SN2", "--reason", "no module field",
                            "--db", str(record)])
    assert r.exit_code == 0, r.output
    assert "2 runs of run7 are now SN2's" in r.stdout
    rows = {m["module"]: m for m in modules(runner, record, "--all")}
    assert "run7" not in rows
    assert rows["SN2"]["sweeps"] == 2 and rows["SN2"]["fits"] == 2 and rows["SN2"]["lot"] == "L1"
    with CalibrationDB(record) as db:
        fits = db.runs("SN2", "fit")
        assert fits[0]["superseded_by"] == fits[1]["id"]  # the later fit (run7's) stands
        assert db.current_fit("SN2")["id"] == fits[1]["id"]  # type: ignore[index]
        [c] = db.corrections("SN2")
        assert (c["old_serial"], c["new_serial"], c["runs"]) == ("run7", "SN2", 2)
    show = runner.invoke(app, ["modules", "show", "SN2", "--db", str(record)])
    assert "serial corrected run7 -> SN2" in show.stdout


def test_correct_renames_and_refuses(record: Path) -> None:
    runner = CliRunner()
    assert runner.invoke(app, ["modules", "correct", "run7", "SN7", "--db",
                               str(record)]).exit_code == 0
    with CalibrationDB(record) as db:
        assert db.module("run7") is None and db.module("SN7") is not None
        assert len(db.runs("SN7")) == 2
    assert_clean_error(runner.invoke(app, ["modules", "correct", "run7", "SN8", "--db",
                                           str(record)]), 2, "module run7 is not in")
    assert_clean_error(runner.invoke(app, ["modules", "correct", "SN1", "SN1", "--db",
                                           str(record)]), 2, "the same")
    assert_clean_error(runner.invoke(app, ["modules", "correct", "SN1", "a/b", "--db",
                                           str(record)]), 2, "new serial")


def test_a_version_2_record_migrates(tmp_path: Path) -> None:
    from tecctl.db import MIGRATIONS

    path = tmp_path / "old.db"
    conn = sqlite3.connect(path)
    conn.execute("CREATE TABLE schema_version (version INTEGER PRIMARY KEY, description TEXT "
                 "NOT NULL, applied_at TEXT NOT NULL, tecctl_version TEXT NOT NULL)")
    for version, desc, sql in MIGRATIONS[:2]:
        conn.executescript(sql)
        conn.execute("INSERT INTO schema_version VALUES (?, ?, 'x', 'x')", (version, desc))
    conn.execute("INSERT INTO modules VALUES ('SN1', NULL, 'a', 'b')")
    conn.commit()
    conn.close()
    with CalibrationDB(path) as db:
        [m] = db.modules()
        assert m["serial"] == "SN1" and m["retired_at"] is None
        db.retire("SN1")
        assert db.modules() == []


def test_export_csv(record: Path, tmp_path: Path) -> None:
    runner = CliRunner()
    r = runner.invoke(app, ["modules", "export", "--db", str(record)])
    assert r.exit_code == 0, r.output
    rows = list(csv.DictReader(io.StringIO(r.stdout)))
    by = {x["serial"]: x for x in rows}
    assert set(by) == {"SN1", "SN2", "SN3", "run7"}
    assert by["SN1"]["verdict"] == "pass" and by["SN1"]["r2_pinn"] == "0.99"
    assert by["SN1"]["log_sha256"] == "a" * 64 and by["SN1"]["lot"] == "L1"
    assert by["SN2"]["verdict"] == "fail" and by["SN2"]["failed_checks"] == "sink"
    assert by["SN3"]["fit_run"] == "" and by["SN3"]["sweeps"] == "1"
    runner.invoke(app, ["modules", "retire", "SN3", "--db", str(record)])
    out = tmp_path / "mes.csv"
    r = runner.invoke(app, ["modules", "export", "--lot", "L1", "--out", str(out), "--db",
                            str(record)])
    assert r.exit_code == 0 and r.stdout == ""
    assert [x["serial"] for x in csv.DictReader(out.open())] == ["SN1", "SN2"]
    r = runner.invoke(app, ["modules", "export", "--all", "--lot", "L2", "--db", str(record)])
    [sn3] = list(csv.DictReader(io.StringIO(r.stdout)))
    assert sn3["serial"] == "SN3" and sn3["retired_at"]


def test_export_parquet(record: Path, tmp_path: Path) -> None:
    """The MES file for real (pyarrow comes with the dev extra): read back, one row a module,
    the columns of the csv export."""
    import pyarrow.parquet as pq

    runner = CliRunner()
    out = tmp_path / "mes.parquet"
    r = runner.invoke(app, ["modules", "export", "--format", "parquet", "--out", str(out),
                            "--db", str(record)])
    assert r.exit_code == 0, r.output
    table = pq.read_table(out)
    assert {x["serial"] for x in table.to_pylist()} == {"SN1", "SN2", "SN3", "run7"}
    csv_rows = list(csv.DictReader(io.StringIO(runner.invoke(
        app, ["modules", "export", "--db", str(record)]).stdout)))
    assert table.column_names == list(csv_rows[0])


def test_export_parquet_without_the_extra_is_one_line(record: Path, tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """Where the `mes` extra is not installed: one error line naming it, no file."""
    monkeypatch.setitem(sys.modules, "pyarrow", None)  # `import pyarrow` raises ImportError
    out = tmp_path / "mes.parquet"
    r = CliRunner().invoke(app, ["modules", "export", "--format", "parquet", "--out", str(out),
                                 "--db", str(record)])
    assert_clean_error(r, 2, "install tecctl's `mes` extra")
    assert not out.exists()


def test_export_refusals(record: Path) -> None:
    runner = CliRunner()
    assert_clean_error(runner.invoke(app, ["modules", "export", "--format", "xlsx", "--db",
                                           str(record)]), 2, "choose one of csv, parquet")
    assert_clean_error(runner.invoke(app, ["modules", "export", "--format", "parquet", "--db",
                                           str(record)]), 2, "give --out")


def test_show_fits_80_columns(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """`modules show` at 80 columns: no line runs past them (the module's header, long paths,
    a long station name, a tune's gains all wrap under their entry), and nothing is cut."""
    from tecctl.commands import common
    from tecctl.db import record_tune

    monkeypatch.setattr(common.out_console, "width", 80)
    deep = tmp_path / "line-7" / "calibration" / "2026-12-22" / "station-east"
    path, station = tmp_path / "c.db", "calibration-station-east-07.example.internal"
    with CalibrationDB(path) as db:
        db.record("excite", serial="SN0042", lot="LOT-2026-12-A", station=station,
                  log_path=deep / "runs" / "SN0042", log_sha256="b" * 64)
        first = db.record("fit", serial="SN0042", station=station, log_path=deep / "runs" /
                          "SN0042", log_sha256="b" * 64, model_path=deep / "models" / "SN0042",
                          model_sha256="c" * 64, budget="3%", verdict="fail",
                          metrics={"arxk": {"r2": 0.91}, "greybox": {"validation_rmse_mk": 9.5},
                                   "closed_loop": {"settling_s": 4.2}},
                          acceptance={"verdict": "model-unidentified", "failed": []})
        db.record("fit", serial="SN0042", station=station, log_path=deep / "runs" / "SN0042",
                  log_sha256="b" * 64, model_path=deep / "models" / "SN0042",
                  model_sha256="d" * 64, budget="100%", verdict="pass", supersede=True,
                  metrics={"arxk": {"r2": 0.999}}, acceptance={"verdict": "pass", "failed": []})
        ctl = db.record("control", serial="SN0042", station=station,
                        metrics={"arxk+pid": {"settling_s": 1.24}, "pid": {"settling_s": 2.5}})
        record_tune(db, serial="SN0042", station=station, method="relay", rule="amigo",
                    gains_path=deep / "gains" / "SN0042.json", gains_sha256="e" * 64,
                    gains={"kp": 2.956, "ki": 19.54, "kd": 0.01474}, verification={},
                    device={"driver": "sim"}, passed=True)
        db.raise_alert("SN0042", {"reason": "the free-run error doubled over the last 3 runs "
                                            "of the drift monitor", "operating_hours": 812.0},
                       ctl)
        db.add_model_version("SN0042", "d" * 64, 1, "update", [0.1, 0.2],
                             {"validation": {"before": {"free_run_mk": 12.5},
                                             "after": {"free_run_mk": 4.1}}}, ctl)
        db.retire("SN0042", "scrapped after the drift alert, replaced by SN0043 on the line")
    r = CliRunner().invoke(app, ["modules", "show", "SN0042", "--db", str(path)])
    assert r.exit_code == 0, r.output
    lines = r.stdout.splitlines()
    assert max(len(line) for line in lines) <= 80, "\n".join(ln for ln in lines if len(ln) > 80)
    assert "…" not in r.stdout
    flat = "".join(r.stdout.split())  # wrapped at spaces or inside a path: nothing lost
    for shown in (str(deep / "runs" / "SN0042"), str(deep / "gains" / "SN0042.json"), station,
                  "RETIRED", "replacedbySN0043", "NEEDSRECALIBRATION", "at812operatinghours",
                  "modelversion1", "12.5->4.1mK", f"supersededbyrun{first + 1}",
                  "verdictfail(model-unidentified)", "Kp2.956A/K", "arxk+pidsettling1.24s"):
        assert "".join(shown.split()) in flat, shown
    # an entry's continuation lines are indented under it: a run's under its kind
    run_line = next(i for i, ln in enumerate(lines) if ln.startswith(f"run {first} "))
    assert lines[run_line + 1].startswith(" " * 11)


def test_alert_in_the_same_millisecond_as_the_fit_stands(tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    """The record's order decides whether an alert came after the standing fit, not the clock's
    millisecond: on a fast machine the fit, the run that raises the alert and a refit can share
    one timestamp (an alert compared by time alone then vanished)."""
    import tecctl.db as dbmod

    monkeypatch.setattr(dbmod, "now_iso", lambda: "2026-12-22T11:31:00.000+00:00")
    with CalibrationDB(tmp_path / "c.db") as db:
        db.record("fit", serial="SN0042", model_sha256="a" * 64, verdict="pass",
                  acceptance={"verdict": "pass", "failed": []})
        ctl = db.record("control", serial="SN0042", metrics={"pid": {"settling_s": 1.0}})
        db.raise_alert("SN0042", {"reason": "drift"}, ctl)
        alert = db.active_alert("SN0042")
        assert alert is not None and alert["run_id"] == ctl
        db.raise_alert("SN0042", {"reason": "no run"}, None)  # same stamp as the fit: stands
        assert db.active_alert("SN0042")["evidence"]["reason"] == "no run"
        db.record("fit", serial="SN0042", model_sha256="b" * 64, verdict="pass",
                  supersede=True, acceptance={"verdict": "pass", "failed": []})
        db.raise_alert("SN0042", {"reason": "raised by the old run"}, ctl)
        assert db.active_alert("SN0042") is None  # a refit after the raising run clears it
