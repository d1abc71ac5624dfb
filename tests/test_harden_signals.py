"""Issue 15: every way out of ``excite`` disables the output and leaves a loadable log whose
sample count matches its rows. Each test runs ``tecctl excite --realtime`` in a subprocess, waits
(bounded) until the log holds samples — never a fixed sleep — then signals it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
from signal_runs import (
    EXITS,
    ROOT,
    WAIT_S,
    check_closed_log,
    check_killed_log,
    finished,
    rows,
    tecctl_env,
    wait_for,
)

from tecctl.commands.emulate import make_emulator
from tecctl.log import load_log


@contextmanager
def excite(out: Path, *link: str) -> Iterator[subprocess.Popen[str]]:
    env = tecctl_env()
    proc = subprocess.Popen(
        [sys.executable, "-m", "tecctl", "excite", *link, "--realtime", "--profile", "step",
         "--out", str(out)], cwd=out.parent, env=env, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        assert wait_for(lambda: rows(out) >= 5 or proc.poll() is not None), "no samples in time"
        assert proc.poll() is None, proc.communicate()
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate(timeout=WAIT_S)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP])
def test_a_signal_stops_excite_cleanly(tmp_path: Path, sig: signal.Signals) -> None:
    out = tmp_path / "log"
    with excite(out, "--driver", "sim") as proc:
        proc.send_signal(sig)
        code, err = finished(proc)
    assert code == EXITS[sig], err
    assert "Traceback" not in err and "output disabled" in err
    reason = "interrupted (Ctrl-C)" if sig == signal.SIGINT else f"terminated ({sig.name})"
    check_closed_log(out, reason)


def test_a_second_ctrl_c_cannot_cut_the_shutdown_short(tmp_path: Path) -> None:
    out = tmp_path / "log"
    with excite(out, "--driver", "sim") as proc:
        proc.send_signal(signal.SIGINT)
        proc.send_signal(signal.SIGINT)
        code, err = finished(proc)
    assert code == 130, err
    assert "Traceback" not in err
    check_closed_log(out, "interrupted (Ctrl-C)")


def test_after_sigkill_the_loader_recovers_the_true_count(tmp_path: Path) -> None:
    out = tmp_path / "log"
    with excite(out, "--driver", "sim") as proc:
        assert wait_for(lambda: rows(out) >= 20)
        proc.kill()
        code, _ = finished(proc)
    assert code == -signal.SIGKILL
    check_killed_log(out)


@pytest.fixture
def mecom() -> Iterator[dict[str, Any]]:
    emu = make_emulator("mecom", tcp=0, watchdog=0.0)  # no board watchdog, as MeCom ships
    try:
        yield emu
    finally:
        emu["stop"]()


def test_sigterm_turns_a_boards_output_off_from_the_host(tmp_path: Path,
                                                        mecom: dict[str, Any]) -> None:
    out = tmp_path / "log"
    plant = mecom["plant"]
    with excite(out, "--driver", "mecom", "--port", mecom["where"]) as proc:
        assert wait_for(lambda: plant.output_on)
        proc.send_signal(signal.SIGTERM)
        code, err = finished(proc)
    assert code == 143, err
    assert not plant.output_on and plant.applied_current() == 0.0 and plant.watchdog_trips == 0
    check_closed_log(out, "terminated (SIGTERM)")


def test_after_sigkill_the_emulators_watchdog_turns_the_output_off(tmp_path: Path) -> None:
    emu = make_emulator("mecom", tcp=0, watchdog=0.3)
    try:
        out = tmp_path / "log"
        plant = emu["plant"]
        with excite(out, "--driver", "mecom", "--port", emu["where"]) as proc:
            assert wait_for(lambda: plant.output_on)
            proc.kill()
            finished(proc)
        assert wait_for(lambda: not plant.output_on, 5.0), "output left on after SIGKILL"
        assert plant.watchdog_trips == 1
        log = load_log(out, allow_incomplete=True)
        assert log.n_samples == rows(out) and log.meta["not_closed"] is True
    finally:
        emu["stop"]()


def test_sigterm_stops_an_emulator_cleanly(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(ROOT / ".typecheck")])}
    proc = subprocess.Popen([sys.executable, "-m", "tecctl", "emulate", "mecom", "--tcp", "0"],
                            cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        assert proc.stdout is not None
        where = proc.stdout.readline()  # the one line a script reads: printed once it serves
        assert where.startswith("socket://"), where
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=WAIT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=WAIT_S)
    assert proc.returncode == 143, err
    assert "terminated (SIGTERM)" in err and "Traceback" not in err
