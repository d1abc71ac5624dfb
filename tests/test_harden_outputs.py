"""Issue 15: nothing lost, nothing overwritten. Serials are identifiers, never paths; ``--force``
replaces only tecctl's own outputs, atomically; a record that cannot be written fails the run;
two fits of one module never race. Every refusal is one ``error:`` line, exit 2, and nothing is
written outside the named output."""

from __future__ import annotations

import hashlib
import json
import sqlite3
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from tecctl.cli import app
from tecctl.db import sweep_sha256
from tecctl.durable import (
    MARKER,
    atomic_write_json,
    check_output,
    file_lock,
    staged_dir,
    swap_in,
)
from tecctl.errors import ConfigError, LogError
from tecctl.fitting import FitOptions, fit_module
from tecctl.log import LogWriter, load_log
from tecctl.serials import inside, serial_problem, validate_serial

FIT = ["--model", "arx", "--no-greybox", "--budget", "100%", "--accept", "none"]


def run(*args: str) -> Any:
    return CliRunner().invoke(app, list(args))


def one_error(res: Any, code: int = 2) -> str:
    """The refusal: exit ``code``, exactly one ``error:`` line, no traceback; its text."""
    assert res.exit_code == code, res.output
    errors = [ln for ln in res.stderr.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1, res.stderr
    assert "Traceback" not in res.output
    assert res.exception is None or isinstance(res.exception, SystemExit)
    return " ".join(res.stderr.split())


def tree(root: Path) -> dict[str, str]:
    """Every file under ``root`` (relative name -> sha256): what a refusal must leave alone."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def sweep(tmp_path_factory: pytest.TempPathFactory) -> Path:
    log = tmp_path_factory.mktemp("harden") / "SN0101"
    res = run("excite", "--module", "SN0101", "--duration", "120", "--out", str(log),
              "--db", "none")
    assert res.exit_code == 0, res.output
    return log


def copy_log(src: Path, dest: Path, module: Any = "keep") -> Path:
    dest.mkdir(parents=True)
    meta = json.loads((src / "meta.json").read_text())
    if module != "keep":
        meta["module"] = module
    (dest / "meta.json").write_text(json.dumps(meta))
    (dest / "samples.csv").write_bytes((src / "samples.csv").read_bytes())
    return dest


# ------------------------------------------------------------------------------------- serials
@pytest.mark.parametrize("bad", ["../../x", "/some/dir", "..", ".", "a/b", "", "-lead", "a..b",
                                 "x" * 65, "sp ace", "nul\x00", "a\\b"])
def test_a_serial_is_never_a_path(bad: str) -> None:
    assert serial_problem(bad) is not None
    with pytest.raises(ConfigError, match="module serial"):
        validate_serial(bad)


@pytest.mark.parametrize("good", ["SN0001", "a", "LOT-7_unit.3", "9" * 64])
def test_valid_serials(good: str) -> None:
    assert validate_serial(good) == good


def test_inside_refuses_a_symlink_out_of_the_output(tmp_path: Path) -> None:
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "SN1").symlink_to(tmp_path)
    with pytest.raises(ConfigError, match="outside the output"):
        inside(tmp_path / "out", "SN1")
    assert inside(tmp_path / "out", "SN2") == tmp_path / "out" / "SN2"


@pytest.mark.parametrize("serial", ["../../x", "/abs/dir"])
def test_excite_refuses_a_path_as_module(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                         serial: str) -> None:
    work = tmp_path / "a" / "b"
    work.mkdir(parents=True)
    monkeypatch.chdir(work)
    text = one_error(run("excite", "--module", serial, "--profile", "quick", "--out", "log",
                         "--db", "none"))
    assert "--module" in text and "not a serial" in text
    assert tree(tmp_path) == {}  # nothing written anywhere


def test_loader_and_record_refuse_a_path_in_meta(sweep: Path, tmp_path: Path) -> None:
    log = copy_log(sweep, tmp_path / "log", module="../../x")
    with pytest.raises(LogError, match="not a serial"):
        load_log(log)
    from tecctl.db import CalibrationDB

    with CalibrationDB(tmp_path / "c.db") as db, pytest.raises(ConfigError, match="not a serial"):
        db.record("excite", serial="/some/dir")


def test_batch_never_writes_where_a_meta_serial_points(sweep: Path, tmp_path: Path) -> None:
    """The finding: meta.json ``"module": "/some/dir"`` made a batch ``--force`` delete that
    directory. Now that module is refused; the directory and the other module are untouched."""
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "precious.txt").write_text("keep")
    evil = copy_log(sweep, tmp_path / "runs" / "evil", module=str(victim))
    good = copy_log(sweep, tmp_path / "runs" / "good", module="SN0102")
    res = run("fit", str(evil), str(good), "--out", str(tmp_path / "models"), "--force",
              "--db", "none", *FIT)
    assert res.exit_code == 1, res.output  # a batch with a failed module
    assert "not a serial" in " ".join(res.output.split())
    assert (victim / "precious.txt").read_text() == "keep" and tree(victim) == {
        "precious.txt": hashlib.sha256(b"keep").hexdigest()}
    assert (tmp_path / "models" / "SN0102" / "meta.json").is_file()
    assert sorted(p.name for p in (tmp_path / "models").iterdir()) == ["SN0102"]


def test_report_refuses_a_path_as_serial(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    work = tmp_path / "a" / "b"
    work.mkdir(parents=True)
    monkeypatch.chdir(work)
    text = one_error(run("report", "../../x", "--db", str(work / "c.db")))
    assert "not a serial" in text and tree(tmp_path) == {}
    one_error(run("modules", "show", "../x", "--db", str(work / "c.db")))
    assert tree(tmp_path) == {}  # refused before the record was opened (or created)


# ---------------------------------------------------------------------------------- fit --force
def test_fit_force_refuses_the_working_directory(sweep: Path, tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    work = tmp_path / "work"
    log = copy_log(sweep, work / "log")
    (work / "tecctl.db").write_bytes(b"not mine to delete")
    before = tree(work)
    monkeypatch.chdir(work)
    for out in (".", str(work), str(tmp_path)):  # the cwd and an ancestor of it
        text = one_error(run("fit", str(log), "--out", out, "--force", "--db", "none", *FIT))
        assert "working directory" in text
    assert tree(work) == before


def test_fit_force_refuses_its_own_log(sweep: Path, tmp_path: Path) -> None:
    log = copy_log(sweep, tmp_path / "runs" / "log")
    before = tree(tmp_path)
    for out in (log, tmp_path / "runs"):  # the log itself, and a directory holding it
        text = one_error(run("fit", str(log), "--out", str(out), "--force", "--db", "none", *FIT))
        assert "the input" in text
    assert tree(tmp_path) == before


def test_fit_force_refuses_files_tecctl_did_not_write(sweep: Path, tmp_path: Path) -> None:
    out = tmp_path / "models"
    out.mkdir()
    (out / "thesis.tex").write_text("years of work")
    before = tree(tmp_path)
    text = one_error(run("fit", str(sweep), "--out", str(out), "--force", "--db", "none", *FIT))
    assert "tecctl did not write" in text
    assert tree(tmp_path) == before


def test_fit_force_replaces_its_own_model_atomically(sweep: Path, tmp_path: Path) -> None:
    out = tmp_path / "m"
    first = run("fit", str(sweep), "--out", str(out), "--db", "none", *FIT, "--seed", "1")
    assert first.exit_code == 0, first.output
    assert (out / MARKER).is_file()
    again = run("fit", str(sweep), "--out", str(out), "--force", "--db", "none", *FIT,
                "--json")
    assert again.exit_code == 0, again.output
    summary = json.loads(again.stdout)
    assert summary["out"] == str(out) and summary["models"]["arx"]["path"] == str(out)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m"]  # no staging or old dir left


def test_a_failed_refit_leaves_the_old_model_intact(sweep: Path, tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    import tecctl.fitting as fitting

    out = tmp_path / "m"
    opts = FitOptions(budget="100%", model="arx", greybox=False)
    fit_module(sweep, out, opts)
    before = tree(out)

    def dies(*a: Any, **kw: Any) -> Any:
        raise RuntimeError("power cut mid-fit")

    monkeypatch.setattr(fitting, "_fit_variant", dies)
    with pytest.raises(RuntimeError, match="power cut"):
        fit_module(sweep, out, opts)
    assert tree(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m"]


def test_swap_without_renameat2_keeps_the_old_until_the_new_is_in(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import tecctl.durable as durable

    monkeypatch.setattr(durable, "_exchange", lambda a, b: False)
    dest = tmp_path / "out"
    with staged_dir(dest, "model") as new:
        atomic_write_json(new / "meta.json", {"v": 1})
    with staged_dir(dest, "model") as new:
        atomic_write_json(new / "meta.json", {"v": 2})
    assert json.loads((dest / "meta.json").read_text()) == {"v": 2}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    new = tmp_path / "new"
    new.mkdir()
    swap_in(new, dest)  # an empty new dir replaces the old: nothing of the old is left
    assert list(dest.iterdir()) == []


def test_check_output_accepts_older_unmarked_outputs(sweep: Path, tmp_path: Path) -> None:
    old = copy_log(sweep, tmp_path / "old")  # a log written before the marker existed
    (old / MARKER).unlink(missing_ok=True)
    check_output(old, force=True)
    (old / "notes.txt").write_text("mine")
    with pytest.raises(ConfigError, match="did not write"):
        check_output(old, force=True)


# --------------------------------------------------------------------------- excite --force, log
def test_excite_force_failure_keeps_the_old_log(sweep: Path, tmp_path: Path) -> None:
    log = copy_log(sweep, tmp_path / "log")
    before = tree(log)
    w = LogWriter(log, {"module": "SN0101", "sample_period_s": 0.1}, with_truth=False,
                  force=True)
    w.begin_run({"kind": "step"})
    old = load_log(log)
    for k in range(3):
        w.write(0.1 * k, old_sample(old, k), 0.0)
    w.close(False, "limit trip: test")
    assert tree(log) == before  # the old log, untouched
    assert w.path.name.startswith("log.incomplete-") and w.path.parent == tmp_path
    kept = load_log(w.path, allow_incomplete=True)
    assert kept.meta["end_reason"] == "limit trip: test" and kept.n_samples == 3


def old_sample(log: Any, k: int) -> Any:
    from tecctl.driver import Sample

    return Sample(t=float(log.data["t_s"][k]), tc=float(log.data["tc_c"][k]),
                  current=float(log.data["i_meas_a"][k]))


def test_two_writers_of_one_output_do_not_race(tmp_path: Path) -> None:
    meta = {"sample_period_s": 0.1}
    w = LogWriter(tmp_path / "log", meta, with_truth=False)
    try:
        with pytest.raises(ConfigError, match="being written by another"):
            LogWriter(tmp_path / "log", meta, with_truth=False, force=True)
    finally:
        w.close(False, "test")


# ------------------------------------------------------------------------------ record and locks
def test_a_sweep_the_record_cannot_take_fails_the_run(tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    db = tmp_path / "c.db"
    assert run("modules", "list", "--db", str(db)).exit_code == 0  # creates the schema
    holder = sqlite3.connect(db, isolation_level=None)
    holder.execute("BEGIN IMMEDIATE")  # another station holds the write lock
    try:
        monkeypatch.setenv("TECCTL_DB_TIMEOUT", "0.3")
        res = run("excite", "--module", "SN0103", "--profile", "quick", "--duration", "2",
                  "--out", str(tmp_path / "log"), "--db", str(db))
        text = one_error(res)
    finally:
        holder.execute("ROLLBACK")
        holder.close()
    assert "not recorded" in text and "locked" in text and "0.3 s" in text
    assert load_log(tmp_path / "log").n_samples > 0  # the sweep itself is kept


def test_a_second_fit_of_one_module_is_refused_at_once(sweep: Path, tmp_path: Path) -> None:
    from tecctl.db import CalibrationDB
    from tecctl.record_policy import module_lock

    db = tmp_path / "c.db"
    with CalibrationDB(db) as cdb, module_lock(cdb, "SN0101"):  # another fit is running
        text = one_error(run("fit", str(sweep), "--out", str(tmp_path / "m"), "--db", str(db),
                             *FIT))
    assert "being fitted by another" in text and not (tmp_path / "m").exists()
    ok = run("fit", str(sweep), "--out", str(tmp_path / "m"), "--db", str(db), *FIT)
    assert ok.exit_code == 0, ok.output  # released: the next fit runs
    with CalibrationDB(db) as cdb:
        fits = cdb.runs("SN0101", "fit")
    assert len(fits) == 1 and fits[0]["log_sha256"] == sweep_sha256(sweep)


def test_file_lock_is_exclusive_and_released(tmp_path: Path) -> None:
    lock = tmp_path / "x.lock"
    with file_lock(lock, "busy"), pytest.raises(ConfigError, match="busy"), \
            file_lock(lock, "busy"):
        pass
    with file_lock(lock, "busy"):
        pass
    assert not lock.exists()
