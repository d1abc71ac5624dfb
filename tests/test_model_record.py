"""Issue 18 item 5: the record finds the model. ``control --module SN`` without ``--model`` runs
that module's current accepted model (checked: still there, the hash recorded with it); a
``--model`` fitted on another module is refused unless ``--force-model``; ``tune`` runs are
recorded and shown by ``modules show``."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import pytest
from test_excite_cli import assert_clean_error
from typer.testing import CliRunner

from tecctl.cli import app
from tecctl.db import CalibrationDB, artifact_sha256

SERIAL = "SN0001"
#: a 1 s step: enough for a closed loop to run, cheap enough to run several times
SCENARIO = ('name = "short"\ndescription = "1 s step"\nduration = 1.0\ninitial_tc = 25.0\n'
            'setpoints = [[0.0, 25.0], [0.2, 25.5]]\n')


@pytest.fixture(scope="module")
def fitted(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 300 s sim sweep of SN0001 and its arxk model (nothing recorded: --db none)."""
    root = tmp_path_factory.mktemp("fitted")
    runner = CliRunner()
    r = runner.invoke(app, ["excite", "-m", SERIAL, "-p", "calibration-small", "--duration",
                            "300", "-o", str(root / "log"), "--db", "none"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["fit", str(root / "log"), "-o", str(root / "model"), "--budget",
                            "20%", "--no-greybox", "--accept", "none", "--db", "none"])
    assert r.exit_code == 0, r.output
    (root / "short.toml").write_text(SCENARIO)
    return root


def _record_fit(db_path: Path, model: Path, verdict: str = "pass", serial: str = SERIAL) -> int:
    """A standing fit of ``serial`` in the record, as `tecctl fit` writes it."""
    with CalibrationDB(db_path) as db:
        return db.record("fit", serial=serial, model_path=model,
                         model_sha256=artifact_sha256(model),
                         verdict="pass" if verdict == "pass" else "fail",
                         acceptance={"verdict": verdict, "failed": []},
                         details={"acceptance_verdict": verdict})


def _control(runner: CliRunner, fitted: Path, db: Path, *args: str) -> object:
    return runner.invoke(app, ["control", "-m", SERIAL, "-s", str(fitted / "short.toml"),
                               "--db", str(db), *args])


def test_control_uses_the_modules_accepted_model_from_the_record(fitted: Path,
                                                                 tmp_path: Path) -> None:
    db = tmp_path / "rec.db"
    run = _record_fit(db, fitted / "model")
    r = CliRunner().invoke(app, ["control", "-m", SERIAL, "-c", "arxk+pid", "-s",
                                 str(fitted / "short.toml"), "--db", str(db), "--json"])
    assert r.exit_code == 0, r.output
    assert f"fit run {run}" in r.stderr and "accepted model" in r.stderr
    assert "arxk+pid" in json.loads(r.stdout)["controllers"]
    with CalibrationDB(db) as cdb:
        ctl = cdb.runs(SERIAL, "control")[-1]
    assert ctl["model_path"] == str((fitted / "model").resolve())
    assert ctl["model_sha256"] == artifact_sha256(fitted / "model")


def test_without_any_fit_a_model_controller_is_still_a_usage_error(fitted: Path,
                                                                   tmp_path: Path) -> None:
    r = _control(CliRunner(), fitted, tmp_path / "rec.db", "-c", "arxk+pid")
    assert_clean_error(r, 2, "--model")


def test_a_changed_or_missing_model_is_one_error_line(fitted: Path, tmp_path: Path) -> None:
    model = tmp_path / "model"
    shutil.copytree(fitted / "model", model)
    db = tmp_path / "rec.db"
    _record_fit(db, model)
    meta = model / "meta.json"
    meta.write_text(meta.read_text() + "\n")  # one byte: no longer the model accepted
    runner = CliRunner()
    assert_clean_error(_control(runner, fitted, db, "-c", "arxk+pid"), 2, "does not match")
    # -c auto would use it too: the same refusal, never a silent fallback to a PID
    assert_clean_error(_control(runner, fitted, db), 2, "does not match")
    shutil.rmtree(model)
    assert_clean_error(_control(runner, fitted, db, "-c", "arxk+pid"), 2, "missing")


def test_a_rejected_fit_is_not_run_but_a_pid_does_not_need_it(fitted: Path,
                                                              tmp_path: Path) -> None:
    db = tmp_path / "rec.db"
    _record_fit(db, fitted / "model", verdict="reject")
    runner = CliRunner()
    assert_clean_error(_control(runner, fitted, db, "-c", "arxk+pid"), 2, "was reject")
    r = _control(runner, fitted, db, "-c", "pid", "--json")
    assert r.exit_code == 0, r.output
    with CalibrationDB(db) as cdb:
        assert cdb.runs(SERIAL, "control")[-1]["model_path"] is None


def test_a_model_of_another_module_is_refused_unless_forced(fitted: Path,
                                                            tmp_path: Path) -> None:
    other = tmp_path / "other"
    shutil.copytree(fitted / "model", other)
    meta = json.loads((other / "meta.json").read_text())
    assert meta["module"] == SERIAL  # the fit wrote the module it was fitted on
    meta["module"] = "SN0002"
    (other / "meta.json").write_text(json.dumps(meta))
    runner = CliRunner()
    db = tmp_path / "rec.db"
    r = _control(runner, fitted, db, "-c", "arxk+pid", "--model", str(other))
    assert_clean_error(r, 2, "fitted on module SN0002, not SN0001")
    r = _control(runner, fitted, db, "-c", "arxk+pid", "--model", str(other), "--force-model",
                 "--json")
    assert r.exit_code == 0, r.output
    # its own module's model runs without being forced
    r = _control(runner, fitted, db, "-c", "arxk+pid", "--model", str(fitted / "model"))
    assert r.exit_code == 0, r.output


def test_tune_is_recorded_and_shown(tmp_path: Path) -> None:
    db, gains = tmp_path / "rec.db", tmp_path / "gains.json"
    runner = CliRunner()
    r = runner.invoke(app, ["tune", "-m", SERIAL, "-o", str(gains), "--no-search",
                            "--preroll", "0", "--db", str(db), "--station", "st1"])
    assert r.exit_code == 0, r.output
    shown = runner.invoke(app, ["modules", "show", SERIAL, "--db", str(db), "--json"])
    assert shown.exit_code == 0, shown.output
    (tune,) = json.loads(shown.stdout)["tunes"]
    saved = json.loads(gains.read_text())
    assert tune["gains_path"] == str(gains.resolve()) and tune["station"] == "st1"
    assert tune["gains_sha256"] == hashlib.sha256(gains.read_bytes()).hexdigest()
    assert tune["passed"] and tune["status"] == "ok" and tune["method"] == "relay"
    assert tune["gains"]["kp"] == pytest.approx(saved["kp"])
    assert tune["verification"]["passed"] and tune["verification"]["tries"]
    assert tune["device"]["driver"] == "sim" and tune["device"]["module"] == SERIAL
    text = runner.invoke(app, ["modules", "show", SERIAL, "--db", str(db)])
    assert "tune 1" in text.stdout and "check passed" in text.stdout
