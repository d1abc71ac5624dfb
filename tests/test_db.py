"""The calibration record (tecctl.db): migrations, a newer schema refused, concurrent writers, a
refit and a changed sweep refused, verdicts stored, modules list/show and the report."""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import sqlite3
from pathlib import Path

import pytest
from typer.testing import CliRunner

from tecctl.cli import app
from tecctl.db import MIGRATIONS, SCHEMA_VERSION, CalibrationDB, artifact_sha256, sweep_sha256
from tecctl.errors import EXIT_MODEL_UNIDENTIFIED, DatabaseError

FAST_FIT = ["--budget", "60", "--model", "pinn", "--max-epochs", "2", "--threads", "1",
            "--no-greybox"]


@pytest.fixture
def runner() -> CliRunner:
    return CliRunner()


def spec_file(tmp: Path, min_r2: float, name: str = "t") -> Path:
    p = tmp / f"{name}.toml"
    p.write_text(f'name = "{name}"\n[fit]\nmin_validation_r2 = {min_r2}\n'
                 "max_greybox_rmse_mk = 5.0\n")
    return p


def one_error(res: object, code: int = 2) -> str:
    assert res.exit_code == code, res.output  # type: ignore[attr-defined]
    err = res.stderr.strip()  # type: ignore[attr-defined]
    assert err.startswith("error: ") and err.count("error:") == 1 and "Traceback" not in err
    return " ".join(err.split())


def test_fresh_db_is_migrated_and_a_v1_db_is_upgraded(tmp_path: Path) -> None:
    with CalibrationDB(tmp_path / "a.db") as db:
        assert db.schema_version() == SCHEMA_VERSION
        mode = db.conn.execute("PRAGMA journal_mode").fetchone()[0]
        assert mode == "wal"
        rows = db.conn.execute("SELECT version FROM schema_version ORDER BY version").fetchall()
        assert [r[0] for r in rows] == [m[0] for m in MIGRATIONS]
    # a database at schema 1 (an older tecctl) keeps its records and gains step 2
    old = tmp_path / "old.db"
    c = sqlite3.connect(old)
    c.executescript("CREATE TABLE schema_version (version INTEGER PRIMARY KEY, description TEXT "
                    "NOT NULL, applied_at TEXT NOT NULL, tecctl_version TEXT NOT NULL);"
                    + MIGRATIONS[0][2]
                    + "INSERT INTO schema_version VALUES (1, 'x', 'now', '0.1.0');"
                    "INSERT INTO runs (kind, serial, station, status, tecctl_version, started_at,"
                    " finished_at) VALUES ('excite', 'SN1', 'st', 'ok', '0.1.0', 't', 't');")
    c.close()
    with CalibrationDB(old) as db:
        assert db.schema_version() == SCHEMA_VERSION
        (r,) = db.runs("SN1")
        assert r["kind"] == "excite" and r["superseded_by"] is None


def test_newer_schema_is_refused_untouched(tmp_path: Path, runner: CliRunner) -> None:
    p = tmp_path / "new.db"
    with CalibrationDB(p) as db:
        db.conn.execute("INSERT INTO schema_version VALUES (?, 'from the future', 'now', '9.9')",
                        (SCHEMA_VERSION + 1,))
    before = hashlib.sha256(p.read_bytes()).hexdigest()
    with pytest.raises(DatabaseError, match="newer than this tecctl"):
        CalibrationDB(p)
    msg = one_error(runner.invoke(app, ["modules", "list", "--db", str(p)]))
    assert f"schema version {SCHEMA_VERSION + 1}" in msg and "upgrade tecctl" in msg
    # excite refuses before sweeping (nothing written to the db or the log)
    res = runner.invoke(app, ["excite", "--module", "SN1", "--duration", "5", "--out",
                              str(tmp_path / "r"), "--db", str(p)])
    one_error(res)
    assert hashlib.sha256(p.read_bytes()).hexdigest() == before
    not_db = tmp_path / "junk.db"
    not_db.write_text("this is not sqlite" * 100)
    assert "not a tecctl database" in one_error(runner.invoke(app, ["modules", "list", "--db",
                                                                    str(not_db)]))


def _writer(path: str, wid: int, n: int) -> None:
    # a wait long enough for a loaded 2-core machine (0.05 s failed there once): the test is
    # about four writers never corrupting the record, not about how long one waits
    with CalibrationDB(path, timeout_s=5.0, retries=60) as db:
        for k in range(n):
            db.record("control" if k % 2 else "excite", serial=f"SN{wid:02d}{k % 5}",
                      station=f"st{wid}", lot="L1", metrics={"w": wid, "k": k},
                      log_path=f"/logs/{wid}/{k}", log_sha256=f"{wid}-{k}")


def test_concurrent_writers_never_corrupt(tmp_path: Path) -> None:
    p = tmp_path / "c.db"
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_writer, args=(str(p), w, 40)) for w in range(4)]
    for pr in procs:
        pr.start()
    for pr in procs:
        pr.join(60)
        assert pr.exitcode == 0
    with CalibrationDB(p) as db:
        assert db.conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        runs = db.runs()
        assert len(runs) == 160 and len({r["id"] for r in runs}) == 160
        got = {(r["metrics"]["w"], r["metrics"]["k"]) for r in runs}
        assert got == {(w, k) for w in range(4) for k in range(40)}
        assert len(db.modules()) == 20


def test_fit_records_refit_refused_changed_sweep_refused(tmp_path: Path,
                                                        runner: CliRunner) -> None:
    dbp = str(tmp_path / "line.db")
    log = tmp_path / "runs" / "SN0101"
    res = runner.invoke(app, ["excite", "--module", "SN0101", "--duration", "120", "--out",
                              str(log), "--db", dbp, "--station", "st-A", "--lot", "L42"])
    assert res.exit_code == 0, res.output
    spec = spec_file(tmp_path, 0.0)
    m1 = tmp_path / "m1"
    res = runner.invoke(app, ["fit", str(log), *FAST_FIT, "--out", str(m1), "--db", dbp,
                              "--accept", str(spec), "--json"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["acceptance"]["verdict"] == "pass"
    assert summary["record"]["module"] == "SN0101"
    m1_hash = artifact_sha256(m1)

    # fitted twice without --force: refused, nothing written or overwritten
    m2 = tmp_path / "m2"
    msg = one_error(runner.invoke(app, ["fit", str(log), *FAST_FIT, "--out", str(m2), "--db",
                                        dbp, "--accept", str(spec)]))
    assert "SN0101 was already fitted" in msg and "--force" in msg
    assert not m2.exists() and artifact_sha256(m1) == m1_hash
    with CalibrationDB(dbp) as db:
        assert len(db.runs("SN0101", "fit")) == 1

    # a sweep whose content changed since it was recorded: refused, nothing written
    db2 = tmp_path / "other.db"
    log2 = tmp_path / "runs" / "SN0102"
    res = runner.invoke(app, ["excite", "--module", "SN0102", "--duration", "120", "--out",
                              str(log2), "--db", str(db2)])
    assert res.exit_code == 0, res.output
    meta = json.loads((log2 / "meta.json").read_text())
    meta["operator_note"] = "edited after the sweep"
    (log2 / "meta.json").write_text(json.dumps(meta))
    msg = one_error(runner.invoke(app, ["fit", str(log2), *FAST_FIT, "--out", str(m2), "--db",
                                        str(db2), "--accept", str(spec)]))
    assert "sweep" in msg and "changed since it was recorded" in msg and "re-sweep" in msg
    assert not m2.exists()
    with CalibrationDB(db2) as db:
        assert db.runs("SN0102", "fit") == []

    # --force refits: a new record, the old one kept and marked superseded
    res = runner.invoke(app, ["fit", str(log), *FAST_FIT, "--out", str(m2), "--db", dbp,
                              "--accept", str(spec_file(tmp_path, 1.5, "strict")), "--force",
                              "--json"])
    assert res.exit_code == EXIT_MODEL_UNIDENTIFIED, res.output  # R² below: not identified
    with CalibrationDB(dbp) as db:
        fits = db.runs("SN0101", "fit")
        assert len(fits) == 2 and fits[0]["superseded_by"] == fits[1]["id"]
        assert fits[0]["verdict"] == "pass" and fits[1]["verdict"] == "fail"
        assert fits[1]["acceptance"]["failed"] == ["validation_r2[pinn]"]
        checks = {c["check"]: c["status"] for c in fits[1]["acceptance"]["checks"]}
        assert checks == {"validation_r2[pinn]": "fail", "greybox_rmse_mk": "skipped"}
        assert fits[1]["lot"] == "L42" and fits[1]["log_sha256"] == sweep_sha256(log)
        assert fits[1]["model_sha256"] == artifact_sha256(m2)
        assert db.current_fit("SN0101")["id"] == fits[1]["id"]

    res = runner.invoke(app, ["modules", "list", "--db", dbp, "--json"])
    assert res.exit_code == 0, res.output
    (row,) = json.loads(res.stdout)["modules"]
    assert row["module"] == "SN0101" and row["verdict"] == "fail" and row["lot"] == "L42"
    assert row["failed_checks"] == ["validation_r2[pinn]"] and row["fits"] == 2
    res = runner.invoke(app, ["modules", "show", "SN0101", "--db", dbp])
    assert res.exit_code == 0 and "superseded" in res.stdout
    one_error(runner.invoke(app, ["modules", "show", "SN9999", "--db", dbp]))

    for name in ("r.md", "r.html"):
        res = runner.invoke(app, ["report", "SN0101", "--db", dbp, "--out",
                                  str(tmp_path / name)])
        assert res.exit_code == 0, res.output
        text = (tmp_path / name).read_text()
        assert "SN0101" in text and "FAIL" in text and "validation_r2[pinn]" in text
        assert "matches the record" in text
