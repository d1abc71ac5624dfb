"""Tuning that verifies itself: the closed-loop check on the same driver, detuning, the gains
file's verification, `--from-log` SIMC, and `-c autotuned-pid` refusing unchecked gains."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner, Result

from tecctl.cli import app
from tecctl.commands.control_setup import tune_on_driver
from tecctl.control.autotune import autotune
from tecctl.control.fromlog import identify_from_log
from tecctl.control.tuning import Fopdt, TuneResult
from tecctl.control.verify import detuned, oscillation_half_cycles, verify_gains
from tecctl.log.writer import LogWriter
from tecctl.plant.params import module_params
from tecctl.plant.threenode import holding_current
from tecctl.profiles import load_profile
from tecctl.sweep import run_sweep
from tecctl_drivers.sim import SimDriver

SERIAL = "SN1001"  # tuning is developed on SN1xxx; benchmarks evaluate SN0001-SN0012
SWEEP = {"paper": "calibration", "butterfly": "calibration-small"}


def _one_error(result: Result, code: int, match: str) -> str:
    assert result.exit_code == code, result.output
    assert "Traceback" not in result.output
    lines = [ln for ln in result.output.splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith("error:")]
    assert len(errors) == 1 and match in errors[0], result.output
    return errors[0]


@pytest.fixture(scope="module")
def sweeps(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A sweep log per preset, recorded on the simulator of SERIAL (as `tecctl excite` does)."""
    out = {}
    for preset, profile_name in SWEEP.items():
        path = tmp_path_factory.mktemp("sweeps") / preset
        profile = load_profile(profile_name)
        writer = LogWriter(path, {"kind": "excite", "sample_period_s": profile.sample_period},
                           with_truth=True)
        with SimDriver(preset=preset, module=SERIAL, seed=3) as drv:
            run_sweep(drv, profile, writer)
        writer.close(True)
        out[preset] = path
    return out


def test_oscillation_counts_half_cycles_beyond_the_band() -> None:
    t = [0.001 * k for k in range(2000)]
    import numpy as np

    e = 0.02 * np.sin(2 * np.pi * 2.0 * np.array(t))  # 2 Hz, 20 mK: 8 half-cycles in 2 s
    assert oscillation_half_cycles(e) == 8
    assert oscillation_half_cycles(0.2 * e) == 0  # 4 mK: inside ±10 mK


def test_too_aggressive_tune_is_detuned_until_it_passes(tmp_path: Path) -> None:
    with SimDriver(preset="paper", module=SERIAL) as drv:
        tuned = autotune(drv, "relay", "amigo", 25.0)
        aggressive = detuned(tuned, 3.0)  # Kp, Kd x3, Ki x9
        res = verify_gains(drv, aggressive, 25.0)
    ver = res.verification
    assert ver is not None and ver.passed and len(ver.tries) >= 2
    first, last = ver.tries[0], ver.tries[-1]
    assert first.failures and first.detune == 1.0
    assert last.detune == pytest.approx(0.7 ** (len(ver.tries) - 1))
    assert res.kp == pytest.approx(aggressive.kp * last.detune)
    assert res.ki == pytest.approx(aggressive.ki * last.detune ** 2)
    assert last.metrics["settling_worst_s"] < 10.0 and last.metrics["overshoot_mk"] <= 50.0
    res.save(tmp_path / "g.json")
    back = TuneResult.load(tmp_path / "g.json")
    assert back == res
    doc = json.loads((tmp_path / "g.json").read_text())
    assert doc["verification"]["passed"] is True
    assert doc["verification"]["tries"][0]["failures"] == first.failures


def test_nothing_passes_writes_nothing_and_exits_5(tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    import tecctl.control.autotune as at

    real = at.autotune

    def wild(*args: object, **kwargs: object) -> TuneResult:  # a relay result x40: rings
        return detuned(real(*args, **kwargs), 40.0)  # type: ignore[arg-type]

    monkeypatch.setattr(at, "autotune", wild)
    out = tmp_path / "g.json"
    result = CliRunner().invoke(app, ["tune", "--out", str(out), "--module", SERIAL,
                                      "--check-tries", "2"])
    line = _one_error(result, 5, "failed their closed-loop check")
    assert "nothing written" in line
    assert not out.exists()


@pytest.mark.parametrize("preset", ["paper", "butterfly"])
def test_from_log_simc_passes_its_check(preset: str, sweeps: dict[str, Path],
                                        tmp_path: Path) -> None:
    model, stats = identify_from_log(sweeps[preset], 25.0)
    # the identified static gain is the module's own dT/dI at 25 °C (holding currents, not the fit)
    p = module_params(preset, SERIAL)
    true_gain = 0.5 / (holding_current(p, 25.5) - holding_current(p, 25.0))
    assert model.gain_k_per_a == pytest.approx(true_gain, rel=0.2)
    assert stats["runs"]
    out = tmp_path / "g.json"
    result = CliRunner().invoke(app, ["tune", "--out", str(out), "--from-log", str(sweeps[preset]),
                                      "--preset", preset, "--module", SERIAL, "--json"])
    assert result.exit_code == 0, result.output
    res = TuneResult.load(out)
    assert res.method == "from-log" and res.rule == "simc" and res.verified
    assert res.verification is not None and res.verification.driver == "sim"
    m = res.verification.tries[-1].metrics
    assert m["settling_worst_s"] < 2.0 and m["overshoot_mk"] < 50.0


def test_unverified_gains_refused_by_autotuned_pid(tmp_path: Path) -> None:
    path = tmp_path / "old.json"
    TuneResult("relay", "amigo", 5.0, 50.0, 0.03, 0.0, 0.01, 0.1, Fopdt(9.0, 1.1, 0.01)).save(path)
    result = CliRunner().invoke(app, ["control", "-c", "autotuned-pid", "--gains", str(path),
                                      "--module", SERIAL])
    _one_error(result, 2, "tecctl tune")


def test_tunes_on_the_driver_it_is_given() -> None:
    """The serial says nothing about the plant: a butterfly sim of SN1001 gets butterfly gains,
    the very ones `autotune` + `verify_gains` give on that driver, not the paper module's."""
    on_butterfly = tune_on_driver(SimDriver(preset="butterfly", module=SERIAL), None, SERIAL)
    on_paper = tune_on_driver(SimDriver(preset="paper", module=SERIAL), None, SERIAL)
    with SimDriver(preset="butterfly", module=SERIAL) as drv:
        direct = verify_gains(drv, autotune(drv, "relay", "amigo", 25.0), 25.0)
    assert on_butterfly.verified and on_paper.verified
    assert on_butterfly.kp == pytest.approx(direct.kp) and on_butterfly.ki == pytest.approx(direct.ki)
    assert on_butterfly.test["device"]["preset"] == "butterfly"
    assert abs(on_butterfly.kp / on_paper.kp - 1.0) > 0.5
