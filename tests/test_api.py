"""Issue 18 item 7: ``tecctl.api`` — the README's notebook-style example runs as written (a
simulated module swept, fitted at 3 %, tuned, stepped, the record read back), the calls record
as the CLI does (``record=None``: nothing), and importing it stays light."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from tecctl import api
from tecctl.cli import app
from tecctl.db import CalibrationDB
from tecctl.errors import ConfigError

README = Path(__file__).resolve().parents[1] / "README.md"
HEAVY = ("torch", "numpy", "scipy", "serial", "can", "filterpy", "matplotlib", "dask")


def readme_example() -> str:
    """The README's one ```python block."""
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(encoding="utf-8"), re.S)
    assert len(blocks) == 1, "the README has one python example; this test runs it"
    return blocks[0]


def test_readme_example_runs_and_records(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.chdir(tmp_path)
    ns: dict[str, object] = {"__name__": "readme_example"}
    exec(compile(readme_example(), str(README), "exec"), ns)
    fit, run, tuned = ns["fit"], ns["run"], ns["tuned"]
    assert fit.verdict == "pass"  # type: ignore[attr-defined]
    # the control run found the accepted model through the record, not by path
    assert run.model.record_run == fit.record["run"]  # type: ignore[attr-defined]
    assert run.model.path.resolve() == (tmp_path / "models/SN0001").resolve()  # type: ignore[attr-defined]
    assert run.rows["arxk+pid"]["status"] == "ok"  # type: ignore[attr-defined]
    with CalibrationDB(tmp_path / "demo.db") as db:
        kinds = [r["kind"] for r in db.runs("SN0001")]
        ctl = db.runs("SN0001", "control")[-1]
    assert kinds == ["excite", "fit", "control"]
    assert ctl["model_path"] == str((tmp_path / "models/SN0001").resolve())
    assert tuned.record_run == 1  # type: ignore[attr-defined]
    printed = capsys.readouterr().out.splitlines()
    assert printed[-1] == "['excite', 'fit', 'control'] 1"


def test_record_none_records_nothing_and_to_dict_is_the_cli_json(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    sim = api.driver("sim", module="SN0005")
    res = api.sweep(sim, "calibration-small", "log", duration=20, record=None)
    assert not (tmp_path / "tecctl.db").exists()
    assert res.samples == 200 and res.record_run is None
    cli = CliRunner().invoke(app, ["excite", "-m", "SN0005", "-p", "calibration-small",
                                   "--duration", "20", "-o", str(tmp_path / "log2"), "--json",
                                   "--db", "none"])
    assert cli.exit_code == 0, cli.output
    want = json.loads(cli.stdout)
    assert want.pop("schema") == "tecctl/1" and want.pop("command") == "excite"
    assert res.to_dict() == {**want, "log": "log"}
    # the default records where the CLI does (TECCTL_DB; the suite's is "none", so a path here)
    db = tmp_path / "r.db"
    monkeypatch.setenv("TECCTL_DB", str(db))
    again = api.sweep(sim, "calibration-small", "log3", duration=20)
    with api.record(db) as rec:
        assert [r["id"] for r in rec.runs("SN0005", "excite")] == [again.record_run]


def test_api_errors_are_the_clis_one_line_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="give --out DIR"):
        api.sweep("sim", "calibration-small", None, record=None)
    with pytest.raises(ConfigError, match="invalid safety limits"):
        api.driver("sim", current_limit=-1)
    with api.record(tmp_path / "r.db") as rec, pytest.raises(ConfigError, match="not in"):
        rec.module("SN0404")


def test_import_tecctl_api_and_help_stay_light() -> None:
    code = ("import sys, tecctl, tecctl.api; "
            f"print([m for m in {HEAVY!r} if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert out.strip() == "[]"
    timing = subprocess.run([sys.executable, "-X", "importtime", "-m", "tecctl", "--help"],
                            capture_output=True, text=True, check=True).stderr
    loaded = {line.split("|")[-1].strip() for line in timing.splitlines() if "|" in line}
    assert not loaded & set(HEAVY), sorted(loaded & set(HEAVY))


def test_fit_batch_is_what_the_cli_batch_runs(tmp_path: Path,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    """``api.fit_batch``: every module fitted and recorded, a bad sweep reported once in its
    result without stopping the others; again, the fitted ones are current and skipped; the
    CLI's batch is that call (its --json is the summary's to_dict) and ``refit`` fits again."""
    from tecctl.jsonable import json_default
    from tecctl.outputs import rounded

    logs = [api.sweep(api.driver("sim", module=sn), "calibration-small", tmp_path / "runs" / sn,
                      duration=120, record=None).path for sn in ("SN0011", "SN0012")]
    bad = tmp_path / "runs" / "SN0666"
    bad.mkdir()
    (bad / "meta.json").write_text(json.dumps({"format": "tecctl-log/1", "module": "SN0666",
                                               "complete": True, "sample_period_s": 0.1}))
    (bad / "samples.csv").write_text("run,t_s,tc_c,i_set_a,i_meas_a\n0,0,nan,0,0\n")
    spec = tmp_path / "spec.toml"
    spec.write_text('name = "t"\n[fit]\nmin_validation_r2 = 0.0\n')
    db, models = tmp_path / "line.db", tmp_path / "models"
    with pytest.raises(ConfigError, match="exclude each other"):
        api.fit_batch(logs, models, workers=2, cluster="tcp://127.0.0.1:1", record=db)
    with pytest.raises(ConfigError, match="--model 'bogus'"):
        api.fit_batch(logs, models, model="bogus", record=db)
    assert not db.exists()  # refused before anything ran
    started: list[int] = []
    done: list[str] = []
    first = api.fit_batch([*logs, bad], models, model="arx", greybox=False, accept=spec,
                          record=db, on_start=started.append,
                          on_done=lambda r: done.append(r.serial))
    assert started == [3] and sorted(done) == ["SN0011", "SN0012", "SN0666"]
    (failed,) = first.failed
    assert failed.serial == "SN0666" and "NaN" in (failed.error or "")
    assert sorted(r.serial for r in first.fitted) == ["SN0011", "SN0012"] == sorted(
        r.serial for r in first.accepted)
    assert all((models / sn / "meta.json").is_file() for sn in ("SN0011", "SN0012"))
    with CalibrationDB(db) as cdb:
        assert {f["serial"] for f in cdb.runs(kind="fit") if f["status"] == "ok"} == {
            "SN0011", "SN0012"}

    calls: list[api.BatchSummary] = []
    real = api.fit_batch

    def spy(*args: object, **kw: object) -> api.BatchSummary:
        calls.append(real(*args, **kw))  # type: ignore[arg-type]
        return calls[-1]

    monkeypatch.setattr(api, "fit_batch", spy)
    cli = CliRunner().invoke(app, ["fit", *map(str, [*logs, bad]), "--model", "arx",
                                   "--no-greybox", "--accept", str(spec), "--db", str(db),
                                   "--out", str(models), "--json"])
    assert cli.exit_code == 1, cli.output  # a module failed
    (again,) = calls
    assert sorted(r.serial for r in again.skipped) == ["SN0011", "SN0012"] and not again.fitted
    printed = json.loads(cli.stdout)
    assert printed.pop("schema") == "tecctl/1" and printed.pop("command") == "fit-batch"
    assert printed == rounded(json.loads(json.dumps(again.to_dict(), default=json_default)))
    assert " ".join(cli.stderr.split()).count("NaN or infinite") == 1  # its error once
    refit = real(logs, models, model="arx", greybox=False, accept=spec, record=db, refit=True)
    assert len(refit.fitted) == 2 and not refit.skipped and not refit.failed
    with CalibrationDB(db) as cdb:
        ok = [r for r in cdb.runs("SN0011", "fit") if r["status"] == "ok"]
        assert len(ok) == 2 and ok[0]["superseded_by"] == ok[1]["id"]
