"""The fault matrix: every injected fault against ``tecctl excite`` through each emulator.

Each case asserts the exit code and a one-line message, that the board's output ends disabled
(by the host where the link allows, by the board's watchdog where it does not), and that the log
keeps every sample taken so far and is marked incomplete with the reason. Transient faults (one
lost, corrupt, garbled or late reply; a busy board) are survived by the retries.
"""

from __future__ import annotations

import csv
import itertools
import json
import threading
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from tecctl.cli import app
from tecctl.commands.emulate import make_emulator

_chan = (f"tecctl-faults-{k}" for k in itertools.count())
OK, DRIVER, TRIP = 0, 3, 4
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


def wait_for(pred: Any, timeout: float) -> bool:
    ev = threading.Event()
    for _ in range(int(timeout / 0.01)):
        if pred():
            return True
        ev.wait(0.01)
    return bool(pred())


def run_excite(board: str, faults: list[str], out: Path, duration: float = 1.0
               ) -> tuple[Any, dict[str, Any]]:
    """``tecctl excite`` in-process against an emulator running in a thread."""
    chan = next(_chan)
    # a late reply just past the 0.1 s request timeout; a status gap well past it on CAN
    emu = make_emulator(board, tcp=0, faults=faults, fault_delay=0.5 if board == "can" else 0.15,
                        watchdog=0.3,
                        channel=chan if board == "can" else None)
    try:
        link = (["--interface", "virtual", "--channel", chan, "--timeout", "0.1"] if board == "can"
                else ["--port", emu["where"], "--timeout", "0.1"])
        result = CliRunner().invoke(app, [
            "excite", "--driver", board, *link, "--profile", "quick", "--duration",
            str(duration), "--out", str(out), "--force"])
        # the output ends disabled: by the host, or by the board's watchdog
        off = wait_for(lambda: not emu["plant"].output_on, 1.5)
    finally:
        emu["stop"]()
    return result, {"off": off, "plant": emu["plant"], "board": emu["board"]}


def read_log(out: Path) -> tuple[dict[str, Any], list[dict[str, str]]]:
    meta = json.loads((out / "meta.json").read_text())
    with (out / "samples.csv").open() as f:
        rows = list(csv.DictReader(f))
    return meta, rows


@pytest.mark.parametrize(("board", "fault", "code", "text"), MATRIX,
                         ids=[f"{b}-{f}" for b, f, _, _ in MATRIX])
def test_fault_matrix(tmp_path: Path, board: str, fault: str, code: int, text: str) -> None:
    spec = fault.replace("+", AT[board] + "+") if fault.endswith("+") else fault + AT[board]
    result, st = run_excite(board, [spec], tmp_path / "log")
    out = result.output
    assert result.exit_code == code, out
    assert st["off"], "the board's output was left on"
    assert st["board"].faults.fired, "the fault never fired"
    meta, rows = read_log(tmp_path / "log")
    assert meta["n_samples"] == len(rows)
    if code == OK:
        assert meta["complete"] and len(rows) == 10
        return
    assert not meta["complete"]
    assert 0 < len(rows) < 10, "samples taken before the fault must be kept"
    assert meta["end_reason"] not in ("completed", "in progress")
    errors = [line for line in out.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, out
    assert text.lower() in errors[0].lower(), errors[0]
    assert "Traceback" not in out


def test_host_killed_watchdog_turns_output_off(tmp_path: Path) -> None:
    """The host stops commanding with the output on (as if killed): the board turns it off."""
    from tecctl_drivers.mecom import MeComDriver

    emu = make_emulator("mecom", tcp=0, watchdog=0.2)
    try:
        d = MeComDriver(port=emu["where"], timeout=0.1)
        d.open()
        d.enable_output()
        d.set_current(0.5)
        assert emu["plant"].output_on
        d._release()  # vanish without disabling: no close sequence
        assert wait_for(lambda: not emu["plant"].output_on, 1.0)
        assert emu["plant"].watchdog_trips == 1
    finally:
        emu["stop"]()
