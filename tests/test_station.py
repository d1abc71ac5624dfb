"""Issue 18: the station file (`--station-file`, or tecctl-station.toml in the working
directory) gives a bench's driver, port, limits, profile and spec; a flag overrides it; a bad
one is one error line, like every validated input."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from test_excite_cli import assert_clean_error
from typer.testing import CliRunner

from tecctl.cli import app
from tecctl.commands.emulate import make_emulator
from tecctl.log import load_log

STATION = """\
driver = "sim"
profile = "quick"
[limits]
current = 0.3
window = [0.0, 60.0]
"""


def invoke(*args: str) -> object:
    return CliRunner().invoke(app, list(args))


def test_the_station_file_in_the_working_directory(tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "tecctl-station.toml").write_text(STATION)
    r = CliRunner().invoke(app, ["excite", "--out", "a", "--json"])
    assert r.exit_code == 0, r.output
    meta = load_log(tmp_path / "a").meta
    assert meta["profile"] == "quick" and meta["driver"] == "sim"
    assert meta["limits"] == {"current_a": 0.3, "tc_min_c": 0.0, "tc_max_c": 60.0}
    # flags override it, one by one
    r = CliRunner().invoke(app, ["excite", "--out", "b", "--profile", "step",
                                 "--current-limit", "0.5", "--tc-max", "70"])
    assert r.exit_code == 0, r.output
    meta = load_log(tmp_path / "b").meta
    assert meta["profile"] == "step"
    assert meta["limits"] == {"current_a": 0.5, "tc_min_c": 0.0, "tc_max_c": 70.0}


def test_an_explicit_station_file_and_its_relative_profile(tmp_path: Path) -> None:
    bench = tmp_path / "bench"
    bench.mkdir()
    (bench / "short.toml").write_text('name = "short"\nsample_period = 0.1\n'
                                      '[[runs]]\nkind = "step"\nduration = 3.0\nlevels = [0.1]\n')
    (bench / "station.toml").write_text('profile = "short.toml"\n[limits]\ncurrent = 0.4\n')
    r = CliRunner().invoke(app, ["excite", "--station-file", str(bench / "station.toml"),
                                 "--out", str(tmp_path / "log"), "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["samples"] == 30
    assert load_log(tmp_path / "log").meta["limits"]["current_a"] == 0.4


@pytest.mark.parametrize(("body", "match"), [
    ("colour = 1\n", "unknown key 'colour'"),
    ("adress = 3\n", "did you mean 'address'"),
    ("address = 300\n", "address: must be >= 0 and <= 255, got 300"),
    ('address = "3"\n', "address: must be an integer"),
    ('polarity = "backwards"\n', "polarity"),
    ("[limits]\nwindow = [60, 0]\n", "limits.window: has low 60 above high 0"),
    ("[limits]\ncurrent = -1\n", "limits.current: must be > 0"),
    ("driver = \n", "malformed TOML"),
])
def test_a_bad_station_file_is_one_line(tmp_path: Path, body: str, match: str) -> None:
    f = tmp_path / "station.toml"
    f.write_text(body)
    for command in ("excite", "check", "tune", "control", "accept"):
        extra = ["--out", str(tmp_path / "o")] if command in ("excite", "tune") else []
        if command == "accept":
            extra = [str(tmp_path)]
        r = CliRunner().invoke(app, [command, "--station-file", str(f), *extra])
        assert_clean_error(r, 2, match)  # type: ignore[arg-type]
    assert not (tmp_path / "o").exists()


def test_a_missing_station_file(tmp_path: Path) -> None:
    r = CliRunner().invoke(app, ["check", "--station-file", str(tmp_path / "none.toml")])
    assert_clean_error(r, 2, "cannot read the station file")


def test_check_reaches_the_board_the_station_names(tmp_path: Path) -> None:
    emu = make_emulator("mecom", tcp=0, address=2)
    try:
        f = tmp_path / "station.toml"
        f.write_text(f'driver = "mecom"\nport = "{emu["where"]}"\naddress = 2\n'
                     '[limits]\ncurrent = 1.0\n')
        r = CliRunner().invoke(app, ["check", "--station-file", str(f), "--json"])
        assert r.exit_code == 0, r.output
        got = json.loads(r.stdout)
        assert got["ok"] is True and got["driver"] == "mecom"
        assert emu["board"].requests > 0
        # the address on the command line wins: nobody answers at 5
        r = CliRunner().invoke(app, ["check", "--station-file", str(f), "--address", "5",
                                     "--timeout", "0.05"])
        assert r.exit_code == 3, r.output
        assert "address 5" in r.stderr
    finally:
        emu["stop"]()


def test_accept_takes_the_station_spec(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("TECCTL_ACCEPT")  # the suite's default would override the station file
    log = tmp_path / "SN-BAD"
    assert invoke("excite", "--module", "SN-BAD", "--defect", "high-r", "--duration", "400",
                  "--out", str(log)).exit_code == 0  # type: ignore[attr-defined]
    f = tmp_path / "station.toml"
    f.write_text('spec = "paper"\n')
    r = CliRunner().invoke(app, ["accept", str(log), "--station-file", str(f), "--json"])
    assert r.exit_code == 6, r.output
    assert json.loads(r.stdout)["acceptance"]["spec"]["name"] == "paper"
