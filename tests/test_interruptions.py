"""Issue 15, the interruption matrix: {excite, control, tune} x {sim, mecom, ascii, can} x
{SIGINT, SIGTERM, SIGHUP, SIGKILL, double SIGINT}.

Each case runs the command in a subprocess (``--realtime`` on sim; on a board, against an
emulator in this process, with its commissioning check on), waits (bounded, polling) until it
drives the module, signals it and checks:

- the exit code (130 / 143 / 129, -9 for SIGKILL) and no traceback;
- the output off: from the host (the emulator's watchdog off, so only the host can have turned
  it off) or, after SIGKILL, by the emulator's watchdog within its stated time;
- ``excite --out`` and ``control --log``: a loadable log whose meta says why it ended and whose
  sample count is its rows' (after SIGKILL the loader's, from the rows);
- ``tune``: nothing at ``--out`` (a gains file only appears complete).

The default run holds one case per command and signal class (a handled signal, a double Ctrl-C,
SIGKILL), spread over the links; the rest of the matrix is ``slow``. The CAN board is reached
over python-can's ``udp_multicast`` interface (the ``virtual`` one only reaches its own
process), on a group and port of the test's own.
"""

from __future__ import annotations

import itertools
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
from signal_runs import (
    EXITS,
    Tecctl,
    check_closed_log,
    check_killed_log,
    rows,
    tecctl_env,
    wait_for,
)

from tecctl.commands.emulate import make_emulator

COMMANDS = ("excite", "control", "tune")
LINKS = ("sim", "mecom", "ascii", "can")
SIGNALS = ("SIGINT", "SIGTERM", "SIGHUP", "SIGKILL", "double-SIGINT")
#: one case per command and signal class, every link in some
DEFAULT = {("excite", "ascii", "SIGHUP"), ("excite", "can", "double-SIGINT"),
           ("excite", "can", "SIGKILL"),
           ("control", "mecom", "SIGTERM"), ("control", "sim", "double-SIGINT"),
           ("control", "ascii", "SIGKILL"),
           ("tune", "can", "SIGINT"), ("tune", "ascii", "double-SIGINT"),
           ("tune", "mecom", "SIGKILL")}
#: the emulators' watchdog in the SIGKILL cases; and the most its turn-off may take beyond it
#: (the emulator's loop tick, this process polling on a loaded machine)
WATCHDOG_S = 0.5
WATCHDOG_SLACK_S = 1.0
LOG_ROWS = 5  # rows a log holds before the signal: the run is past its start
_groups = itertools.count(1)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextmanager
def board(kind: str, watchdog: float, monkeypatch: pytest.MonkeyPatch
          ) -> Iterator[tuple[dict[str, Any], list[str], dict[str, str]]]:
    """An emulated ``kind`` board in this process: (the emulator, the CLI's link options, the
    subprocess's extra environment)."""
    env: dict[str, str] = {}
    if kind == "can":
        # a multicast socket bound to a port gets every group joined on it: a port of its own
        env["CAN_CONFIG"] = json.dumps({"port": free_udp_port()})
        monkeypatch.setenv("CAN_CONFIG", env["CAN_CONFIG"])  # python-can reads it in can.Bus
        group = f"239.74.{os.getpid() % 250}.{next(_groups) % 250 + 1}"
        emu = make_emulator("can", interface="udp_multicast", channel=group, watchdog=watchdog)
        link = ["--interface", "udp_multicast", "--channel", group]
    else:
        emu = make_emulator(kind, tcp=0, watchdog=watchdog)
        link = ["--port", emu["where"]]
    try:
        yield emu, ["--driver", kind, *link], env
    finally:
        emu["stop"]()


def command_args(command: str, link: str, out: Path) -> list[str]:
    """The command line of ``command`` writing to ``out`` (its log, or the gains file)."""
    rt = ["--realtime"] if link == "sim" else []
    if command == "excite":
        return ["excite", *rt, "--profile", "step", "--out", str(out)]
    if command == "control":
        # a short unlogged pre-roll on a board (60 s by default); the step scenario runs 65 s.
        # -c pid: at a board link's period (20-25 ms) `auto` has no controller verified there
        return ["control", "-c", "pid", *rt, "--scenario", "step", "--log", str(out),
                "--preroll", "0.5"]
    return ["tune", *rt, "--out", str(out)]


def driving(run: Tecctl, command: str, out: Path, emu: dict[str, Any] | None) -> bool:
    """Whether the run is past its start and drives the module (on a board: its output on)."""
    if emu is not None and not emu["plant"].output_on:
        return False
    if command == "tune":  # said on stderr once the check is done and the test starts
        return "tune: the relay test" in run.stderr
    return rows(out) >= LOG_ROWS


@contextmanager
def linked_to(link: str, watchdog: float, monkeypatch: pytest.MonkeyPatch
              ) -> Iterator[tuple[dict[str, Any] | None, list[str], dict[str, str]]]:
    """The simulator (no emulator; ``--driver sim``) or an emulated board."""
    if link == "sim":
        yield None, ["--driver", "sim"], {}
        return
    with board(link, watchdog, monkeypatch) as linked:
        yield linked


def cases() -> Iterator[Any]:
    for command, link, sig in itertools.product(COMMANDS, LINKS, SIGNALS):
        marks = () if (command, link, sig) in DEFAULT else (pytest.mark.slow,)
        yield pytest.param(command, link, sig, id=f"{command}-{link}-{sig}", marks=marks)


@pytest.mark.parametrize(("command", "link", "sig"), list(cases()))
def test_an_interrupted_run_leaves_the_output_off_and_its_files_whole(
        command: str, link: str, sig: str, tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch) -> None:
    killed = sig == "SIGKILL"
    out = tmp_path / ("gains.json" if command == "tune" else "log")
    with linked_to(link, WATCHDOG_S if killed else 0.0, monkeypatch) as (emu, opts, env):
        run = Tecctl([*command_args(command, link, out), *opts], cwd=tmp_path,
                     env=tecctl_env(**env))
        try:
            run.wait_until(lambda: driving(run, command, out, emu), "driving the module")
            if killed:
                trips = emu["plant"].watchdog_trips if emu is not None else 0
                run.signal(signal.SIGKILL)
                t_kill = time.monotonic()
            elif sig == "double-SIGINT":  # a second Ctrl-C while the first one's cleanup runs
                run.signal(signal.SIGINT)
                run.signal(signal.SIGINT)
            else:
                run.signal(signal.Signals[sig])
            code, err = run.finish()
            if emu is not None and killed:
                plant = emu["plant"]
                assert wait_for(lambda: not plant.output_on, WATCHDOG_S + WATCHDOG_SLACK_S), \
                    "the board's watchdog left the output on after SIGKILL"
                assert time.monotonic() - t_kill <= WATCHDOG_S + WATCHDOG_SLACK_S
                assert plant.watchdog_trips == trips + 1
                assert plant.applied_current() == 0.0
            elif emu is not None:  # the watchdog is off: the host turned the output off
                plant = emu["plant"]
                assert not plant.output_on and plant.applied_current() == 0.0
                assert plant.watchdog_trips == 0
        finally:
            run.close()
    assert "Traceback" not in err, err
    if killed:
        assert code == -signal.SIGKILL
    else:
        handled = signal.SIGINT if sig == "double-SIGINT" else signal.Signals[sig]
        assert code == EXITS[handled], err
        assert "output disabled" in err, err
    if command == "tune":
        assert not out.exists() and list(tmp_path.iterdir()) == [], "tune left a file behind"
    elif killed:
        check_killed_log(out)
    else:
        reason = ("interrupted (Ctrl-C)" if handled == signal.SIGINT
                  else f"terminated ({handled.name})")
        check_closed_log(out, reason)



@pytest.mark.parametrize("late", [pytest.param(signal.SIGINT, id="SIGINT"),
                                  pytest.param(signal.SIGTERM, id="SIGTERM",
                                               marks=pytest.mark.slow)])
def test_a_signal_after_the_cleanup_cannot_change_how_the_run_ends(
        late: signal.Signals, tmp_path: Path) -> None:
    """Ctrl-C, then another signal once the output is off ("output disabled" is printed after
    the handlers are gone): the run still exits 130, without a traceback or "Aborted!" (it
    died of the second SIGINT, -2, when the interpreter's own handlers were back)."""
    out = tmp_path / "log"
    run = Tecctl([*command_args("excite", "sim", out), "--driver", "sim"], cwd=tmp_path)
    try:
        run.wait_until(lambda: rows(out) >= LOG_ROWS, "logging")
        run.signal(signal.SIGINT)
        assert wait_for(lambda: "output disabled" in run.stderr or not run.running())
        if run.running():  # else it is gone already and nothing can reach it
            run.signal(late)
        code, err = run.finish()
    finally:
        run.close()
    assert code == 130, err
    assert "Traceback" not in err and "Aborted" not in err, err
    check_closed_log(out, "interrupted (Ctrl-C)")


def test_ctrl_c_inside_code_run_from_a_string_still_exits_130(tmp_path: Path) -> None:
    """CPython ends a process by re-raising SIGINT (-2) when a bare KeyboardInterrupt left code
    that ``exec`` ran from a string, even one caught further out; a Ctrl-C during a lazy import
    (dataclasses, namedtuple and scipy run such strings) made ``tune`` exit -2 under load. The
    handler's own subclass is never marked: here the signal lands inside such code, every time,
    in a module run as ``python -m`` (as ``tecctl`` is: a script's SystemExit skips the mark).
    """
    script = tmp_path / "ctrl_c_in_exec.py"
    script.write_text(
        "import os, signal, sys\n"
        "import typer\n"
        "from tecctl.commands.common import error_edge\n"
        "try:\n"
        "    with error_edge():\n"
        "        exec('os.kill(os.getpid(), signal.SIGINT)\\n'\n"
        "             'for _ in range(10 ** 8):\\n    pass\\n')\n"
        "except typer.Exit as stop:\n"
        "    sys.exit(stop.exit_code)\n")
    done = subprocess.run([sys.executable, "-m", script.stem], env=tecctl_env(), cwd=tmp_path,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 130, done.stderr
    assert "interrupted" in done.stderr and "Traceback" not in done.stderr
