"""`tecctl excite` end to end through typer's CliRunner, and the CLI's import discipline."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner, Result

from tecctl.cli import app
from tecctl.driver import Sample
from tecctl.log import load_log
from tecctl.log.writer import BASE_COLUMNS, TIME_COLUMNS, TRUTH_COLUMNS
from tecctl_drivers.sim import SimDriver


@pytest.fixture
def runner() -> CliRunner:
    return CliRunner()


def excite(runner: CliRunner, out: Path, *args: str) -> Result:
    return runner.invoke(app, ["excite", "--out", str(out), *args])


def assert_clean_error(result: Result, code: int | None = None, match: str = "",
                       only: bool = True) -> str:
    """A non-zero exit with one ``error:`` message on stderr, nothing on stdout, no traceback.

    ``only``: the error is all there is on stderr (bad input); an interrupted sweep may first say
    how many samples it kept (and a progress bar may have drawn its last frame).
    """
    assert result.exit_code != 0, result.output
    if code is not None:
        assert result.exit_code == code, result.output
    assert "Traceback" not in result.output
    assert isinstance(result.exception, SystemExit), repr(result.exception)
    assert result.stdout == ""
    lines = [ln for ln in result.stderr.splitlines() if ln.strip()]
    starts = [k for k, ln in enumerate(lines) if ln.startswith("error: ")]
    assert len(starts) == 1, result.stderr
    if only:
        assert starts == [0], result.stderr
    # rich wraps a message longer than the console (see test_long_errors_stay_on_one_line)
    message = " ".join(ln.strip() for ln in lines[starts[0]:])
    assert match in message, message
    return message


@pytest.fixture
def spy_drivers(monkeypatch: pytest.MonkeyPatch) -> list[SimDriver]:
    """Every SimDriver the CLI opens, to look at after the command returns."""
    made: list[SimDriver] = []
    orig_open = SimDriver.open

    def open_(self: SimDriver) -> SimDriver:
        made.append(self)
        return orig_open(self)  # type: ignore[return-value]

    monkeypatch.setattr(SimDriver, "open", open_)
    return made


def _assert_output_off(d: SimDriver) -> None:
    assert not d.is_open and not d.output_enabled
    assert not d._output and d.applied_current() == 0.0


# --------------------------------------------------------------------------------- happy path
def test_excite_json_writes_a_valid_log(runner: CliRunner, tmp_path: Path,
                                        spy_drivers: list[SimDriver]) -> None:
    out = tmp_path / "SN0001"
    r = excite(runner, out, "--profile", "calibration", "--duration", "75", "--module", "SN0001",
               "--json")
    assert r.exit_code == 0, r.output
    summary = json.loads(r.stdout)
    assert summary["log"] == str(out)
    assert summary["samples"] == 750
    assert summary["runs"] >= 1 and summary["duration_s"] == pytest.approx(75.0)
    assert summary["complete"] is True and summary["module"] == "SN0001"
    log = load_log(out)
    assert log.n_samples == 750 and len(log.runs()) == summary["runs"]
    # the sweep logs the board's sink temperature and terminal voltage beside the object's (NaN where
    # a board does not report them): what acceptance's model-independent checks measure
    assert list(log.data) == BASE_COLUMNS + TIME_COLUMNS + TRUTH_COLUMNS + ["t_sink_c", "v_meas_v"]
    meta = log.meta
    assert meta["module"] == "SN0001" and meta["driver"] == "sim" and meta["preset"] == "paper"
    assert meta["profile"] == "calibration" and meta["sample_period_s"] == 0.1
    assert meta["device"]["module"] == "SN0001" and "plant" in meta["device"]
    assert meta["complete"] is True and meta["end_reason"] == "completed"
    assert [r["n_samples"] for r in meta["runs"]] == [len(x["t_s"]) for x in log.runs()]
    # runs start where the profile says (the cold side is pinned at the run's first sample)
    first = log.runs()[0]
    assert first["sim_tc_c"][0] == pytest.approx(meta["runs"][0]["initial_tc_c"], abs=1e-6)
    [d] = spy_drivers
    _assert_output_off(d)


def test_excite_human_output_and_seed(runner: CliRunner, tmp_path: Path) -> None:
    a = excite(runner, tmp_path / "a", "--profile", "telegraph", "--duration", "5", "--seed", "7")
    assert a.exit_code == 0, a.output
    assert "wrote 50 samples in 1 runs" in a.stdout
    b = excite(runner, tmp_path / "b", "--profile", "telegraph", "--duration", "5", "--seed", "7")
    c = excite(runner, tmp_path / "c", "--profile", "telegraph", "--duration", "5", "--seed", "8")
    assert b.exit_code == c.exit_code == 0
    la, lb, lc = (load_log(tmp_path / x) for x in "abc")
    assert la.meta["profile_seed"] == 7
    assert (la.data["tc_c"] == lb.data["tc_c"]).all()
    assert not (la.data["i_set_a"] == lc.data["i_set_a"]).all()


def test_excite_force_overwrites(runner: CliRunner, tmp_path: Path) -> None:
    out = tmp_path / "log"
    assert excite(runner, out, "--profile", "quick").exit_code == 0
    r = excite(runner, out, "--profile", "quick", "--duration", "2", "--force", "--json")
    assert r.exit_code == 0, r.output
    assert load_log(out).n_samples == 20


def test_excite_profile_from_a_path(runner: CliRunner, tmp_path: Path) -> None:
    prof = tmp_path / "mine.toml"
    prof.write_text('name = "mine"\ndescription = "x"\nsample_period = 0.2\n'
                    '[[runs]]\nkind = "sine"\nduration = 4\namplitude = 0.2\n')
    r = excite(runner, tmp_path / "log", "--profile", str(prof), "--json")
    assert r.exit_code == 0, r.output
    log = load_log(tmp_path / "log")
    assert log.period == 0.2 and log.n_samples == 20


def test_current_limit_clamps_the_profile(runner: CliRunner, tmp_path: Path) -> None:
    r = excite(runner, tmp_path / "log", "--profile", "step", "--current-limit", "0.2", "--json")
    assert r.exit_code == 0, r.output
    log = load_log(tmp_path / "log")
    assert abs(log.data["i_set_a"]).max() <= 0.2 + 1e-9
    assert log.meta["limits"]["current_a"] == 0.2


# ---------------------------------------------------------------------------------- bad input
def test_unknown_driver(runner: CliRunner, tmp_path: Path) -> None:
    r = excite(runner, tmp_path / "log", "--driver", "nope")
    assert_clean_error(r, 3, "unknown driver 'nope'; available: ")
    assert not (tmp_path / "log").exists()


def test_unknown_profile(runner: CliRunner, tmp_path: Path) -> None:
    r = excite(runner, tmp_path / "log", "--profile", "nope")
    assert_clean_error(r, 2, "unknown profile 'nope'")


def test_malformed_profile_toml(runner: CliRunner, tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("name = \n")
    r = excite(runner, tmp_path / "log", "--profile", str(bad))
    assert_clean_error(r, 2, "malformed TOML")


def test_unknown_waveform(runner: CliRunner, tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[[runs]]\nkind = "square"\nduration = 10\n')
    assert_clean_error(excite(runner, tmp_path / "log", "--profile", str(bad)), 2,
                       "unknown waveform 'square'")


def test_unwritable_output(runner: CliRunner, tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("")
    r = excite(runner, blocker / "log", "--profile", "quick")
    assert_clean_error(r, 2, "cannot write to")


def test_non_empty_output_without_force(runner: CliRunner, tmp_path: Path) -> None:
    out = tmp_path / "log"
    out.mkdir()
    (out / "keep.txt").write_text("precious")
    r = excite(runner, out, "--profile", "quick")
    assert_clean_error(r, 2, "not empty (use --force to overwrite)")
    assert (out / "keep.txt").read_text() == "precious"


def test_option_the_driver_does_not_take(runner: CliRunner, tmp_path: Path) -> None:
    r = excite(runner, tmp_path / "log", "--profile", "quick", "--port", "/dev/ttyUSB0")
    assert_clean_error(r, 2, "does not take --port")


def test_unknown_preset(runner: CliRunner, tmp_path: Path) -> None:
    r = excite(runner, tmp_path / "log", "--profile", "quick", "--preset", "nope")
    assert_clean_error(r, 2, "unknown plant preset 'nope'")


@pytest.mark.parametrize("args", [["--tc-max", "-10"], ["--current-limit", "0"],
                                  ["--tc-min", "50", "--tc-max", "40"]])
def test_invalid_limits(runner: CliRunner, tmp_path: Path, args: list[str]) -> None:
    r = excite(runner, tmp_path / "log", "--profile", "quick", *args)
    assert_clean_error(r, 2, "invalid safety limits")
    assert not (tmp_path / "log").exists()


def test_env_var_selects_the_driver(runner: CliRunner, tmp_path: Path,
                                    monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TECCTL_DRIVER", "nope")
    assert_clean_error(excite(runner, tmp_path / "log", "--profile", "quick"), 3,
                       "unknown driver 'nope'")


def test_long_errors_stay_on_one_line(runner: CliRunner, tmp_path: Path) -> None:
    """A long message (the unknown-profile list runs past 120 columns) must stay on one line."""
    r = excite(runner, tmp_path / "log", "--profile", "no-such-profile-" + "x" * 60)
    assert_clean_error(r, 2)
    assert len([ln for ln in r.stderr.splitlines() if ln.strip()]) == 1, r.stderr


# ---------------------------------------------------------------------------- interrupted sweeps
def test_ctrl_c_keeps_the_samples_and_marks_the_log(runner: CliRunner, tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch,
                                                     spy_drivers: list[SimDriver]) -> None:
    n_ok = 137
    orig_read = SimDriver._read
    count = {"n": 0}

    def read(self: SimDriver) -> Sample:
        if count["n"] >= n_ok:
            raise KeyboardInterrupt
        count["n"] += 1
        return orig_read(self)

    monkeypatch.setattr(SimDriver, "_read", read)
    out = tmp_path / "log"
    r = excite(runner, out, "--profile", "calibration", "--json")
    assert r.exit_code == 130, r.output
    assert "Traceback" not in r.output and r.stdout == ""
    assert "interrupted" in r.stderr and f"{n_ok} samples kept" in r.stderr
    log = load_log(out, allow_incomplete=True)
    assert log.n_samples == n_ok
    assert log.meta["complete"] is False
    assert log.meta["end_reason"] == "interrupted (Ctrl-C)"
    assert log.meta["n_samples"] == n_ok
    with pytest.raises(Exception, match="incomplete log"):
        load_log(out)
    [d] = spy_drivers
    _assert_output_off(d)


def test_limit_trip_keeps_the_samples_and_marks_the_log(runner: CliRunner, tmp_path: Path,
                                                         spy_drivers: list[SimDriver]) -> None:
    out = tmp_path / "log"
    # butterfly at 0 A sits at ≈34 °C; the step profile heats with +0.5 A after 10 s
    r = excite(runner, out, "--profile", "step", "--preset", "butterfly", "--tc-max", "40",
               "--json")
    msg = assert_clean_error(r, 4, "outside the window [-5, 40] °C", only=False)
    assert "marked incomplete" in r.stderr
    log = load_log(out, allow_incomplete=True)
    assert 100 <= log.n_samples < 200  # it ran until the heating step pushed Tc past 40 °C
    assert f"{log.n_samples} samples kept" in r.stderr
    assert log.meta["complete"] is False
    assert log.meta["end_reason"] == "limit trip: " + msg.removeprefix("error: ")
    assert log.data["tc_c"].max() <= 40.0
    [d] = spy_drivers
    _assert_output_off(d)


def test_driver_fault_keeps_the_samples(runner: CliRunner, tmp_path: Path,
                                        monkeypatch: pytest.MonkeyPatch) -> None:
    from tecctl.errors import DriverTimeout

    orig_read = SimDriver._read
    count = {"n": 0}

    def read(self: SimDriver) -> Sample:
        count["n"] += 1
        if count["n"] > 42:
            raise DriverTimeout("no reply within 1 s")
        return orig_read(self)

    monkeypatch.setattr(SimDriver, "_read", read)
    r = excite(runner, tmp_path / "log", "--profile", "sine")
    assert_clean_error(r, 3, "no reply within 1 s", only=False)
    log = load_log(tmp_path / "log", allow_incomplete=True)
    assert log.n_samples == 42
    assert log.meta["end_reason"] == "DriverTimeout: no reply within 1 s"


# ------------------------------------------------------------------------------ import discipline
HEAVY = ("torch", "serial", "can", "cantools", "filterpy", "matplotlib")


@pytest.mark.parametrize("argv", [["--help"], ["excite", "--help"], ["drivers"], ["profiles"]])
def test_light_commands_import_no_heavy_module(argv: list[str]) -> None:
    code = (
        "import sys\n"
        "import tecctl.cli\n"
        "try:\n"
        f"    tecctl.cli.app({argv!r})\n"
        "except SystemExit as exc:\n"
        "    assert not exc.code, exc.code\n"
        f"print('HEAVY', sorted(m for m in {HEAVY!r} if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, env={"COLUMNS": "120", "TERM": "dumb", "PATH": ""})
    assert out.returncode == 0, out.stderr
    assert "HEAVY []" in out.stdout, out.stdout[-500:]


def test_help_lists_the_commands(runner: CliRunner) -> None:
    r = runner.invoke(app, ["--help"])
    assert r.exit_code == 0
    for cmd in ("excite", "drivers", "profiles"):
        assert cmd in r.stdout


def test_profiles_command(runner: CliRunner) -> None:
    r = runner.invoke(app, ["profiles", "--json"])
    assert r.exit_code == 0
    assert "calibration" in json.loads(r.stdout)["profiles"]


# ---------------------------------------------------------------------------------- end to end
@pytest.mark.slow
def test_full_calibration_sweep(runner: CliRunner, tmp_path: Path) -> None:
    out = tmp_path / "SN0001"
    r = runner.invoke(app, ["excite", "--driver", "sim", "--profile", "calibration", "--module",
                            "SN0001", "--out", str(out), "--json"])
    assert r.exit_code == 0, r.output
    summary = json.loads(r.stdout)
    assert summary["runs"] == 80 and 58_000 <= summary["samples"] <= 62_000
    log = load_log(out)
    assert len(log.runs()) == 80 and log.n_samples == summary["samples"]
    assert log.has_truth and log.meta["complete"] is True
    assert abs(log.data["i_set_a"]).max() <= 1.5
