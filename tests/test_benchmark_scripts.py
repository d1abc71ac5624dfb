"""benchmarks/robustness.py in --fast mode: the pipeline runs end to end through the library,
caches every stage, resumes from the cache, and writes a report of the promised structure."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "robustness.py"


def _script() -> ModuleType:
    spec = importlib.util.spec_from_file_location("robustness_bench", SCRIPT)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(ROOT), str(ROOT / ".typecheck"), os.environ.get("PYTHONPATH", "")])}
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True,
                          cwd=ROOT, env=env, check=False, timeout=900)


def test_settled_needs_the_band_held_before_the_end() -> None:
    rob = _script()
    ok = {"settling_s": 0.4, "held_s": 19.0}
    assert rob.settled(ok, "step")
    assert not rob.settled({**ok, "held_s": 3.0}, "step")  # not settled within record
    assert not rob.settled({**ok, "settling_s": None}, "step")
    assert not rob.settled({"failure": "exception", "error": "x"}, "step")
    assert rob.settled({"recovery_s": 1.2, "held_s": 12.0}, "disturbance")
    assert not rob.settled({"settling_s": 0.4, "settling_mean_s": None, "held_s": 20.0},
                           "tracking")


def test_the_default_controller_is_the_cli_s() -> None:
    from tecctl.commands.control import control
    from tecctl.commands.fit import fit

    rob = _script()
    import inspect

    assert rob.default_controller() == inspect.signature(control).parameters["controller"].default
    assert rob.controllers()[0] == rob.default_controller()
    assert rob.fit_options().model == inspect.signature(fit).parameters["model"].default
    assert rob.fit_options().budget == "3%"
    assert rob.module_names("3") == ["SN0001", "SN0002", "SN0003"]


def test_unknown_family_is_one_error_line(tmp_path: Path) -> None:
    p = _run("--fast", "--families", "paper,nope", "--out", str(tmp_path))
    assert p.returncode != 0
    assert len(p.stderr.strip().splitlines()) == 1
    assert p.stderr.startswith("error: unknown families nope")


@pytest.mark.slow
def test_fast_run_writes_the_report_and_resumes(tmp_path: Path) -> None:
    out, report = tmp_path / "cache", tmp_path / "reports" / "robustness.md"
    p = _run("--fast", "--modules", "1", "--workers", "1", "--out", str(out),
             "--report", str(report))
    assert p.returncode == 0, p.stderr[-2000:]
    rob = _script()
    runs = out / "runs"
    families = rob.FAST_FAMILIES
    names = rob.controllers()
    for fam in families:
        for stage in ("ident", "tune", "bound", "cost"):
            assert (runs / f"{fam}__SN0001__{stage}.json").is_file()
        for sc in rob.SCENARIOS:
            for c in names:
                row = json.loads((runs / f"{fam}__SN0001__{sc}__{c.replace('+', '_')}.json")
                                 .read_text())
                assert row["controller"] == c and row["scenario"] == sc
                assert "failure" in row or "rmse_mk" in row
    text = report.read_text()
    for heading in ("## Goals", "## Closed loop, per family and controller",
                    "## Identification, tuning and the reference, per family",
                    "## Cost per module"):
        assert heading in text
    assert "Fast mode" in text and f"**`{names[0]}`**" in text
    table = [ln for ln in text.splitlines() if ln.startswith("| ") and "`" in ln]
    for fam in families:
        for c in names:
            assert any(ln.startswith(f"| {fam} | `{c}` |") for ln in table), (fam, c)
    goals = text.split("## Goals")[1].split("##")[0]
    # the seven goals, the tune check, and the gain search's own
    assert goals.count("| yes |") + goals.count("| NO |") == 9
    assert "`searched-pid` runs settle" in goals
    assert (report.parent / "robustness_reference.png").stat().st_size > 1000
    # the reference the report quotes is the one cached for the module
    bound = json.loads((runs / "paper__SN0001__bound.json").read_text())
    assert bound["settling_s"] > 0 and bound["overshoot_k"] <= 0.020
    # a second run finds everything cached and rebuilds the same tables
    before = text.split("## Goals")[1].split("## Cost")[0]
    p = _run("--fast", "--modules", "1", "--workers", "1", "--out", str(out),
             "--report", str(report))
    assert p.returncode == 0 and p.stdout.count("cached") == len(families)
    assert report.read_text().split("## Goals")[1].split("## Cost")[0] == before
    # an interrupted run resumes: a lost result is the only thing recomputed
    (runs / "paper__SN0001__step__pid.json").unlink()
    p = _run("--fast", "--modules", "1", "--workers", "1", "--families", "paper", "--out",
             str(out), "--report", str(report))
    assert p.returncode == 0 and "loops_s" in p.stdout and "sweep_s" not in p.stdout
    assert (runs / "paper__SN0001__step__pid.json").is_file()
