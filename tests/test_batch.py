"""Batch fitting (tecctl.batch): --workers and a real Dask LocalCluster give the serial results,
one bad sweep or a worker that dies is reported per module and never stops the batch."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from tecctl.batch import DIED, FitOptions, FitTask, fit_one, run_batch
from tecctl.cli import app
from tecctl.db import CalibrationDB

SERIALS = ("SN0001", "SN0002", "SN0003")
SPEC = {"name": "t", "source": "test", "sha256": "-", "description": "",
        "min_validation_r2": 0.0, "max_greybox_rmse_mk": None, "closed_loop": None}
OPTS = FitOptions(budget="60", model="pinn", seed=3, max_epochs=3, greybox=False, accept=SPEC)


@pytest.fixture(scope="module")
def sweeps(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    root = tmp_path_factory.mktemp("line")
    runner = CliRunner()
    logs = []
    for sn in SERIALS:
        log = root / "runs" / sn
        res = runner.invoke(app, ["excite", "--module", sn, "--duration", "120", "--out",
                                  str(log), "--db", "none"])
        assert res.exit_code == 0, res.output
        logs.append(log)
    return logs


def fingerprint(results: list[Any]) -> dict[str, Any]:
    """What must not depend on how a batch ran: metrics (less wall time), weights, verdicts."""
    out = {}
    for r in results:
        assert r.ok, r.error
        out[r.serial] = {
            v: ({k: x for k, x in m["metrics"].items() if k != "fit_time_s"},
                m["tensors_sha256"], m["epochs"]) for v, m in r.summary["models"].items()}
        out[r.serial]["verdict"] = r.verdict
    return out


@pytest.fixture(scope="module")
def serial(sweeps: list[Path], tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    root = tmp_path_factory.mktemp("serial")
    res = run_batch(sweeps, root / "models", OPTS, db_path=root / "line.db")
    with CalibrationDB(root / "line.db") as db:
        fits = db.runs(kind="fit")
        assert {f["serial"] for f in fits} == set(SERIALS)
        assert all(f["verdict"] == "pass" and f["status"] == "ok" for f in fits)
    return fingerprint(res)


def test_workers_equal_serial(sweeps: list[Path], serial: dict[str, Any], tmp_path: Path) -> None:
    res = run_batch(sweeps, tmp_path / "models", OPTS, workers=2, db_path=tmp_path / "w.db")
    assert fingerprint(res) == serial
    assert len({r.worker for r in res}) == 2  # really two processes


def _dies_on_sn0002(task: FitTask) -> dict[str, Any]:
    if task.serial == "SN0002":
        os._exit(3)  # what the OOM killer or a native crash leaves: no exception, no result
    return fit_one(task)


def test_worker_death_is_reported_per_module(sweeps: list[Path], serial: dict[str, Any],
                                             tmp_path: Path) -> None:
    res = run_batch(sweeps, tmp_path / "models", OPTS, workers=2, db_path=tmp_path / "d.db",
                    worker_fn=_dies_on_sn0002)
    by = {r.serial: r for r in res}
    assert set(by) == set(SERIALS)
    assert not by["SN0002"].ok and by["SN0002"].error == DIED
    good = fingerprint([by["SN0001"], by["SN0003"]])
    assert good == {k: serial[k] for k in ("SN0001", "SN0003")}
    with CalibrationDB(tmp_path / "d.db") as db:
        (bad,) = db.runs("SN0002", "fit")
        assert bad["status"] == "failed" and "died" in bad["error"]
        assert db.current_fit("SN0001") is not None and db.current_fit("SN0002") is None


def test_dask_local_cluster_equals_serial(sweeps: list[Path], serial: dict[str, Any],
                                          tmp_path: Path) -> None:
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=False, protocol="tcp",
                      host="127.0.0.1", dashboard_address=None) as cluster:
        res = run_batch(sweeps, tmp_path / "models", OPTS, cluster=cluster.scheduler_address,
                        db_path=tmp_path / "k.db")
    assert fingerprint(res) == serial
    with CalibrationDB(tmp_path / "k.db") as db:
        assert len(db.runs(kind="fit")) == 3


def test_cli_batch_bad_sweep_refit_and_summary(sweeps: list[Path], tmp_path: Path) -> None:
    bad = tmp_path / "runs" / "SN0666"
    bad.mkdir(parents=True)
    (bad / "meta.json").write_text(json.dumps({"format": "tecctl-log/1", "module": "SN0666",
                                               "complete": True, "sample_period_s": 0.1}))
    (bad / "samples.csv").write_text("run,t_s,tc_c,i_set_a,i_meas_a\n0,0,nan,0,0\n")
    spec = tmp_path / "spec.toml"
    spec.write_text('name = "t"\n[fit]\nmin_validation_r2 = 0.0\n')
    args = ["fit", str(sweeps[0]), str(bad), str(sweeps[2]), "--budget", "60", "--model", "pinn",
            "--max-epochs", "2", "--threads", "1", "--no-greybox", "--out",
            str(tmp_path / "models"), "--db", str(tmp_path / "c.db"), "--accept", str(spec)]
    res = CliRunner().invoke(app, [*args, "--json"])
    assert res.exit_code == 1, res.output
    summary = json.loads(res.stdout)
    assert summary["modules"] == 3 and summary["failed"] == 1 and summary["accepted"] == 2
    by = {r["serial"]: r for r in summary["results"]}
    assert "NaN" in by["SN0666"]["error"] and by["SN0001"]["verdict"] == "pass"
    assert (tmp_path / "models" / "SN0003" / "meta.json").is_file()
    assert "1 of 3 modules failed: SN0666" in " ".join(res.stderr.split())
    # the same batch again: the two fitted modules are current and skipped, the bad sweep
    # fails again, and each error is printed once
    again = CliRunner().invoke(app, args)
    assert again.exit_code == 1, again.output
    text = " ".join(again.stderr.split())
    assert text.count("current: fit run") == 2 and "1 of 3 modules failed: SN0666" in text
    assert " ".join(again.output.split()).count("NaN or infinite") == 1
    assert "2 current (skipped)" in " ".join(again.stdout.split())
    with CalibrationDB(tmp_path / "c.db") as db:  # nothing was fitted again
        assert all(len([r for r in db.runs(sn, "fit") if r["status"] == "ok"]) == 1
                   for sn in ("SN0001", "SN0003"))
    # the good ones alone, as a line script re-runs them: exit 0 (they stay accepted)
    good = [a for a in args if a != str(bad)]
    res = CliRunner().invoke(app, [*good, "--json"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["skipped"] == 2 and summary["fitted"] == 0 and summary["accepted"] == 2
    # other settings are not current: refused as a refit (the record keeps the first fit)
    other = [*good[:good.index("--max-epochs") + 1], "3", *good[good.index("--max-epochs") + 2:]]
    res = CliRunner().invoke(app, other)
    assert res.exit_code == 1 and "was already fitted" in " ".join(res.stderr.split())
    # --refit fits them again and supersedes the earlier fits
    res = CliRunner().invoke(app, [*good, "--refit", "--json"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["fitted"] == 2
    with CalibrationDB(tmp_path / "c.db") as db:
        for sn in ("SN0001", "SN0003"):
            ok = [r for r in db.runs(sn, "fit") if r["status"] == "ok"]
            assert len(ok) == 2 and ok[0]["superseded_by"] == ok[1]["id"]
    res = CliRunner().invoke(app, ["modules", "list", "--db", str(tmp_path / "c.db"), "--json"])
    rows = {r["module"]: r for r in json.loads(res.stdout)["modules"]}
    assert rows["SN0001"]["verdict"] == "pass" and rows["SN0666"]["verdict"] is None
    assert rows["SN0666"]["failed_runs"] == 2 and not math.isnan(rows["SN0003"]["r2"]["pinn"])
