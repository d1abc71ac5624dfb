"""The fault matrix: every injected fault against ``tecctl excite`` through each emulator.

Each case asserts the exit code and a one-line message, that the board's output ends disabled
(by the host where the link allows, by the board's watchdog where it does not), and that the log
keeps every sample taken so far and is marked incomplete with the reason. Transient faults (one
lost, corrupt, garbled or late reply; a busy board) are survived by the retries.

The CLI runs in-process against the emulator on a virtual clock (:mod:`virtual_boards`): the
driver's timeouts, the sweep's and the loop's schedule, the emulator's fault schedule, its delays
and its watchdog all run on that clock, so each case is the same sequence of requests on every
run, however loaded the machine (in real time, a starved emulator thread once turned
``can-error2`` into a status timeout before the fault was due: "the fault never fired").
"""

from __future__ import annotations

import csv
import json
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner
from virtual_boards import Rig, make_rig

from tecctl.cli import app

OK, DRIVER, TRIP = 0, 3, 4
WATCHDOG_S = 0.3
AT = {"mecom": "@16", "ascii": "@8", "can": "@40"}

# (board, fault, expected exit code, text the message must contain)
MATRIX: list[tuple[str, str, int, str]] = [
    *[("mecom", f, OK, "") for f in ("drop", "badcrc", "garble", "delay", "error2", "error3")],
    *[("mecom", f"error{c}", DRIVER, f"device error {c}") for c in (1, 4, 5, 6, 7, 8, 9)],
    ("mecom", "drop+", DRIVER, "no valid reply"),
    ("mecom", "delay+", DRIVER, "no valid reply"),
    ("mecom", "nan", TRIP, "nan"),
    ("mecom", "range", TRIP, "outside the window"),
    ("mecom", "disconnect", DRIVER, "lost"),
    *[("ascii", f, OK, "") for f in ("drop", "garble", "delay")],
    *[("ascii", f"error{c}", DRIVER, f"device error {c}") for c in range(101, 107)],
    ("ascii", "drop+", DRIVER, "no valid reply"),
    ("ascii", "nan", TRIP, "nan"),
    ("ascii", "range", TRIP, "outside the window"),
    ("ascii", "disconnect", DRIVER, ""),
    *[("can", f, OK, "") for f in ("drop", "badcrc", "garble")],
    *[("can", f"error{c}", DRIVER, f"device error {c}") for c in range(1, 8)],
    ("can", "delay", DRIVER, "no fresh status"),
    ("can", "stuck", DRIVER, "no fresh status"),
    ("can", "nan", TRIP, "nan"),
    ("can", "range", TRIP, "outside the window"),
    ("can", "disconnect", DRIVER, "no fresh status"),
]


@contextmanager
def emulated(board: str, faults: list[str], monkeypatch: pytest.MonkeyPatch) -> Iterator[Rig]:
    """An emulator with ``faults`` that ``--driver BOARD`` reaches, on one virtual clock."""
    # a late reply just past the 0.1 s request timeout; a status gap well past it on CAN
    rig = make_rig(board, faults=faults, fault_delay=0.5 if board == "can" else 0.15,
                   watchdog=WATCHDOG_S)
    rig.drive_the_cli(monkeypatch)
    try:
        yield rig
    finally:
        rig.close()


def output_ends_off(rig: Rig) -> bool:
    """Whether the output is off once the board's watchdog has had its time (the host's close
    has already run: off by the host, or, over a dead link, by the watchdog)."""
    rig.settle(WATCHDOG_S + 0.1)
    return not rig.output_live()


def run_excite(board: str, faults: list[str], out: Path, monkeypatch: pytest.MonkeyPatch,
               duration: float = 1.0) -> tuple[Any, dict[str, Any]]:
    """``tecctl excite`` in-process against an emulator on a virtual clock."""
    with emulated(board, faults, monkeypatch) as rig:
        result = CliRunner().invoke(app, [
            # --no-check: the faults are scheduled by request number within the run itself
            "excite", "--driver", board, *rig.cli_options, "--no-check", "--timeout", "0.1",
            "--profile", "quick", "--duration", str(duration), "--out", str(out), "--force"])
        off = output_ends_off(rig)
    return result, {"off": off, "plant": rig.plant, "board": rig.board}


def read_log(out: Path) -> tuple[dict[str, Any], list[dict[str, str]]]:
    meta = json.loads((out / "meta.json").read_text())
    with (out / "samples.csv").open() as f:
        rows = list(csv.DictReader(f))
    return meta, rows


@pytest.mark.parametrize(("board", "fault", "code", "text"), MATRIX,
                         ids=[f"{b}-{f}" for b, f, _, _ in MATRIX])
def test_fault_matrix(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, board: str, fault: str,
                      code: int, text: str) -> None:
    spec = fault.replace("+", AT[board] + "+") if fault.endswith("+") else fault + AT[board]
    result, st = run_excite(board, [spec], tmp_path / "log", monkeypatch)
    out = result.output
    assert result.exit_code == code, out
    assert st["off"], "the board's output was left on"
    assert st["board"].faults.fired, "the fault never fired"
    meta, rows = read_log(tmp_path / "log")
    assert meta["n_samples"] == len(rows)
    # every row's measured time is when it was taken (the rig's clock), and a row taken more
    # than the tolerance off its schedule is marked: a retried reply costs its 0.1 s timeout; a
    # CAN reading is stamped when its status arrived, so one reused while the board sent none
    # (stale) is older than its schedule, by at most the driver's 0.1 s timeout
    tol = meta["late_tolerance_s"]
    for r in rows:
        lag = float(r["t_meas_s"]) - float(r["t_s"])
        assert lag >= (-0.1 if board == "can" else 0.0) - 1e-6, r
        assert int(r["late"]) == (abs(lag) > tol), r
    if code == OK:
        assert meta["complete"] and len(rows) == 10
        assert meta["late_samples"] == sum(int(r["late"]) for r in rows), rows
        if fault in ("drop", "delay") and board != "can":  # a reply waited out: late rows
            assert meta["late_samples"] >= 1, rows
        return
    assert not meta["complete"]
    assert 0 < len(rows) < 10, "samples taken before the fault must be kept"
    assert meta["end_reason"] not in ("completed", "in progress")
    errors = [line for line in out.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, out
    assert text.lower() in errors[0].lower(), errors[0]
    assert "Traceback" not in out


def test_host_killed_watchdog_turns_output_off() -> None:
    """The host stops commanding with the output on (as if killed): the board turns it off."""
    rig = make_rig("mecom", watchdog=0.2)
    try:
        d = rig.driver(timeout=0.1)
        d.open()
        d.enable_output()
        d.set_current(0.5)
        assert rig.plant.output_on
        d._release()  # vanish without disabling: no close sequence
        rig.settle(0.15)
        assert rig.plant.output_on  # not before the watchdog's time
        rig.settle(0.1)
        assert not rig.output_live() and rig.plant.watchdog_trips == 1
    finally:
        rig.close()


# -- the same matrix against ``tecctl control`` --------------------------------------------------
# A 1.5 s closed-loop run at 100 Hz (150 cycles) with --preroll 0; the fault fires ~0.3 s in.
# MeCom: ~10 requests to open, 3 a cycle; ASCII: ~5 to open, 2 a cycle; CAN counts status frames
# (100 Hz) from the host's first command.
CONTROL_AT = {"mecom": "@100", "ascii": "@60", "can": "@30"}
CONTROL_CYCLES = 150
# what the board receives of a command: MeCom FLOAT32, ASCII '{amps:.4f}', CAN 1 mA
QUANTUM = {"mecom": 1e-6, "ascii": 1e-4, "can": 1e-3}
# ASCII and CAN: a representative of each outcome in the default run, the rest in the slow pass
REPRESENTATIVE = {("ascii", f) for f in ("garble", "error103", "nan", "disconnect")} | {
    ("can", f) for f in ("drop", "error3", "stuck", "disconnect")}
# faults after which the link is dead: the host cannot disable, the board's watchdog does
LINK_DEAD = {"drop+", "delay+", "disconnect", "stuck", "delay"}
CONTROL_MATRIX = [
    pytest.param(b, f, c, t, marks=() if b == "mecom" or (b, f) in REPRESENTATIVE
                 else (pytest.mark.slow,), id=f"control-{b}-{f}")
    for b, f, c, t in MATRIX]

SCENARIO = """\
name = "fault-step"
description = "fault matrix: +0.3 K at 0.3 s, 1.5 s"
duration = 1.5
initial_tc = 25.7
setpoints = [[0.0, 25.7], [0.3, 26.0]]
"""


def run_control(board: str, faults: list[str], tmp: Path, monkeypatch: pytest.MonkeyPatch
                ) -> tuple[Any, dict[str, Any]]:
    """``tecctl control -c pid`` in-process against an emulator on a virtual clock; records
    every current command the board's output stage received."""
    with emulated(board, faults, monkeypatch) as rig:
        plant = rig.plant
        received: list[float] = []
        orig = plant.set_command

        def record(amps: float) -> None:
            received.append(float(amps))
            orig(amps)

        monkeypatch.setattr(plant, "set_command", record)
        (tmp / "scenario.toml").write_text(SCENARIO)
        # the scripted link carries bytes instantly: costed as a fast line, the loop keeps the
        # 100 Hz (150 cycles) this matrix is scheduled for (`--period auto` would choose it)
        fast = {"mecom": ["--baud=460800"], "ascii": ["--baud=115200"]}.get(board, [])
        result = CliRunner().invoke(app, [
            "control", "-c", "pid", "--driver", board, *rig.cli_options, *fast, "--no-check",
            "--timeout", "0.1", "-s", str(tmp / "scenario.toml"), "--preroll", "0", "--log", str(tmp / "log"),
            "--force", "--json"])
        off = output_ends_off(rig)
    return result, {"off": off, "plant": plant, "board": rig.board, "received": received}


def assert_log_holds_every_command(logged: list[float], received: list[float], q: float,
                                   link_dead: bool) -> None:
    """The log's commands are the board's, in order: none the board executed is missing, except
    the failing cycle's (its command may have reached the board, its row never closed). Where the
    link died, the host went on commanding (and logging) until it noticed: the board then holds
    a prefix of the log.

    ``received`` is every value the board's output stage was set to (repeats included); ``q`` is
    the command's resolution on the wire, so consecutive logged commands closer than ``q`` may be
    one value on the board.
    """
    board = [v for k, v in enumerate(received) if k == 0 or v != received[k - 1]]
    assert logged
    tol = 1.5 * q

    def near(a: float, b: float) -> bool:
        return abs(a - b) <= tol

    # align the log on the board's sequence: reach = board indices logged[k - 1] can sit at
    reach = {j for j, v in enumerate(board) if near(v, logged[0])}
    k = 1 if reach else 0
    while reach and k < len(logged):
        v = logged[k]
        nxt = {j for j in reach if near(board[j], v)}  # the same value on the wire
        nxt |= {j + 1 for j in reach if j + 1 < len(board) and near(board[j + 1], v)}
        if not nxt:
            break
        reach, k = nxt, k + 1
    p = max(reach, default=0)
    assert k, f"the board never received the log's first command {logged[0]}"
    if link_dead:  # commanded after the link died, before the host noticed (<= 0.3 s)
        assert len(logged) - k <= 30, f"only {k} of the log's {len(logged)} commands arrived"
    else:
        assert k == len(logged), f"only {k} of the log's {len(logged)} commands reached the board"
    tail = [v for v in board[p + 1:] if abs(v) > q / 2]
    assert len(tail) <= 1, f"the board executed {len(tail)} commands the log lacks: {tail}"


@pytest.mark.parametrize(("board", "fault", "code", "text"), CONTROL_MATRIX)
def test_fault_matrix_control(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, board: str,
                              fault: str, code: int, text: str) -> None:
    at = CONTROL_AT[board]
    spec = fault.replace("+", at + "+") if fault.endswith("+") else fault + at
    result, st = run_control(board, [spec], tmp_path, monkeypatch)
    out = result.output
    assert result.exit_code == code, out
    assert "Traceback" not in out
    assert st["board"].faults.fired, "the fault never fired"
    assert st["off"], "the board's output was left on"
    if fault not in LINK_DEAD:
        assert st["plant"].watchdog_trips == 0, "the host did not disable the output"
    meta, rows = read_log(tmp_path / "log")
    assert meta["kind"] == "control" and meta["n_samples"] == len(rows)
    n = len(rows)
    # contiguous: one row per cycle from the first, none lost
    assert [round(float(r["t_s"]) * 100) for r in rows] == list(range(n))
    if code == OK:
        assert meta["complete"] and meta["end_reason"] == "completed"
        assert n == CONTROL_CYCLES
        summary = json.loads(result.stdout)
        assert "jitter_p99_ms" in summary["controllers"]["pid"]
        return
    assert not meta["complete"]
    assert 0 < n < CONTROL_CYCLES, "samples taken before the fault must be kept"
    assert meta["end_reason"] not in ("completed", "in progress", "interrupted")
    errors = [line for line in out.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, out
    assert text.lower() in errors[0].lower(), errors[0]
    assert text.lower() in meta["end_reason"].lower(), meta["end_reason"]
    assert result.stdout == ""  # no --json summary for a failed run
    assert_log_holds_every_command([float(r["i_set_a"]) for r in rows], st["received"],
                                   QUANTUM[board], link_dead=fault in LINK_DEAD)


def test_the_command_alignment_catches_a_lost_sample() -> None:
    """The check above is not vacuous: a row missing from the log, or commands the board executed
    after the log's end, fail it; wire quantisation and repeats do not."""
    board = [0.0, 0.0, 0.101, 0.101, 0.203, 0.305, 0.407, 0.0]
    logged = [0.1012, 0.1008, 0.2031, 0.3049, 0.4071]  # two cycles that are one value on CAN
    assert_log_holds_every_command(logged, board, 1e-3, link_dead=False)
    assert_log_holds_every_command(logged[:-1], board, 1e-3, link_dead=False)  # failing cycle
    with pytest.raises(AssertionError, match="commands reached the board"):
        assert_log_holds_every_command([0.1012, 0.3049, 0.4071], board, 1e-3, link_dead=False)
    with pytest.raises(AssertionError, match="commands the log lacks"):
        assert_log_holds_every_command(logged[:2], board, 1e-3, link_dead=False)
    assert_log_holds_every_command([*logged, 0.5, 0.6], board[:-1], 1e-3, link_dead=True)


def test_control_log_names_an_unexpected_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                                               ) -> None:
    """A bug mid-run (not a TecctlError) keeps its traceback, but the log keeps the samples and
    says what ended the run (not 'interrupted')."""
    from tecctl.control.controllers import PidController

    orig = PidController.update
    calls = {"n": 0}

    def update(self: Any, *args: Any) -> float:
        calls["n"] += 1
        if calls["n"] == 40:
            raise RuntimeError("controller bug")
        return orig(self, *args)

    monkeypatch.setattr(PidController, "update", update)
    (tmp_path / "s.toml").write_text(SCENARIO)
    r = CliRunner().invoke(app, ["control", "-c", "pid", "-s", str(tmp_path / "s.toml"),
                                 "--log", str(tmp_path / "log")])
    assert isinstance(r.exception, RuntimeError)
    meta, rows = read_log(tmp_path / "log")
    assert not meta["complete"] and len(rows) == 39
    assert meta["end_reason"] == "unexpected RuntimeError: controller bug"


def test_control_survives_a_can_delay_at_1_5_s(tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                                               ) -> None:
    """The issue's case: a CAN status gap (``delay@1.5s``, by the emulator's clock) in the middle
    of a 3 s ``tecctl control`` run is survived as ``excite`` survives it: a driver error (exit
    3) in one line, the output off, the samples before it kept in an incomplete log."""
    scenario = SCENARIO.replace("duration = 1.5", "duration = 3.0")
    with emulated("can", ["delay@1.5s"], monkeypatch) as rig:
        (tmp_path / "scenario.toml").write_text(scenario)
        result = CliRunner().invoke(app, [
            "control", "-c", "pid", "--driver", "can", *rig.cli_options, "--timeout", "0.1",
            "-s", str(tmp_path / "scenario.toml"), "--preroll", "0", "--log",
            str(tmp_path / "log"), "--db", "none"])
        off = output_ends_off(rig)
        fired = rig.board.faults.fired
    out = result.output
    assert result.exit_code == DRIVER, out
    assert "Traceback" not in out and fired == ["delay"]
    assert off, "the board's output was left on"
    errors = [line for line in out.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "no fresh status" in errors[0], out
    meta, rows = read_log(tmp_path / "log")
    assert not meta["complete"] and "no fresh status" in meta["end_reason"]
    assert meta["n_samples"] == len(rows)
    # the gap opens ~1.5 s after the emulator starts: the rows before it are all there
    assert 100 <= len(rows) < 300
    assert [round(float(r["t_s"]) * 100) for r in rows] == list(range(len(rows)))
