"""The fit pipeline (tecctl.fitting): it returns its warnings instead of printing them, a batch in a
worker pool shows each module's warnings once in the parent, and the library never imports the
CLI."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

import tecctl.estimate.greybox as gbmod
from tecctl.cli import app
from tecctl.db import artifact_sha256
from tecctl.fitting import FitOptions, FitSummary, fit_module

# One 40 s run per sweep: the grey-box identification has no run to hold out, so it warns
# "not validated" on its own (no patching, so it warns in a spawned worker too).
NOT_VALIDATED = ("grey-box model NOT validated: no held-out run to validate on (stored, marked not "
                 "validated; model-based controllers refuse it)")
OPTS = FitOptions(budget="50", model="arxk", seed=1, greybox=True)


@pytest.fixture(scope="module")
def one_run_sweeps(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    root = tmp_path_factory.mktemp("one_run")
    logs = []
    for sn in ("SN0301", "SN0302"):
        log = root / sn
        res = CliRunner().invoke(app, ["excite", "--module", sn, "--duration", "40", "--out",
                                       str(log), "--db", "none"])
        assert res.exit_code == 0, res.output
        assert len(json.loads((log / "meta.json").read_text())["runs"]) == 1
        logs.append(log)
    return logs


def test_fit_module_returns_warnings_and_prints_nothing(
        one_run_sweeps: list[Path], tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    stages: list[str] = []
    s = fit_module(one_run_sweeps[0], tmp_path / "m", OPTS,
                   progress=lambda stage, f: stages.append(stage))
    assert capfd.readouterr() == ("", "")  # neither stdout nor stderr, at the file descriptors
    assert isinstance(s, FitSummary) and s.warnings == [NOT_VALIDATED]
    # a one-run sweep has no held-out run: the model is stored but never counts as validated
    assert not s.greybox_ok and not np.isfinite(s.greybox["validation_rmse_mk"])  # type: ignore[index]
    assert s.module == "SN0301" and s.model_sha256 == artifact_sha256(tmp_path / "m")
    assert s.verdict is None and set(s.models) == {"arxk"}
    assert s.models["arxk"].budget["n"] == 50 and np.isfinite(s.models["arxk"].metrics["r2"])
    assert stages[0] == "load" and "greybox" in stages and "fit arxk" in stages
    assert stages[-1] == "done"
    json.dumps(s.to_dict())  # JSON-able, as `tecctl fit --json` prints it


def test_greybox_failure_is_a_warning_and_no_model(
        one_run_sweeps: list[Path], tmp_path: Path, capfd: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    def broken(*a: Any, **kw: Any) -> Any:
        raise np.linalg.LinAlgError("SVD did not converge")

    monkeypatch.setattr(gbmod, "identify", broken)
    s = fit_module(one_run_sweeps[0], tmp_path / "m", OPTS)
    assert capfd.readouterr() == ("", "")
    assert s.warnings == ["grey-box identification failed (SVD did not converge); stored none"]
    assert s.greybox == {"ok": False, "error": "SVD did not converge"} and not s.greybox_ok
    assert json.loads((tmp_path / "m" / "meta.json").read_text())["greybox"] is None


def test_pool_batch_shows_each_modules_warnings_once_in_the_parent(
        one_run_sweeps: list[Path], tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    res = CliRunner().invoke(app, ["fit", *map(str, one_run_sweeps), "--workers", "2",
                                   "--budget", "50", "--model", "arxk", "--seed", "1",
                                   "--accept", "none", "--db", "none", "--out",
                                   str(tmp_path / "models"), "--json"])
    assert res.exit_code == 0, res.output
    workers_stderr = capfd.readouterr().err  # what the spawned workers wrote to fd 2
    assert "warning" not in workers_stderr, workers_stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith("warning:")]
    assert sorted(lines) == [f"warning: {sn}: {NOT_VALIDATED}" for sn in ("SN0301", "SN0302")]
    summary = json.loads(res.stdout)
    assert len({r["worker"] for r in summary["results"]}) == 2  # really two processes
    assert all(r["warnings"] == [NOT_VALIDATED] for r in summary["results"])


def test_the_library_imports_no_cli_module() -> None:
    code = ("import sys, tecctl.fitting, tecctl.batch, tecctl.batch_executors, "
            "tecctl.record_policy; print(sorted(m for m in sys.modules if m == 'tecctl.cli' or "
            "m.startswith(('tecctl.commands', 'typer'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert out.strip() == "[]"
