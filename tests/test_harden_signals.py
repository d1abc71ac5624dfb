"""Issue 15: every way out of ``excite`` disables the output and leaves a loadable log whose
sample count matches its rows. Each test runs ``tecctl excite --realtime`` in a subprocess, waits
(bounded) until the log holds samples — never a fixed sleep — then signals it."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

from tecctl.commands.emulate import make_emulator
from tecctl.log import load_log

ROOT = Path(__file__).resolve().parents[1]
WAIT_S = 60.0  # bound on every wait: interpreter start, imports, first samples, shutdown
EXITS = {signal.SIGINT: 130, signal.SIGTERM: 143, signal.SIGHUP: 129}


def wait_for(pred: Callable[[], bool], timeout: float = WAIT_S) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.02)  # polling a condition, not waiting a fixed time for it
    return bool(pred())


def rows(log: Path) -> int:
    """Complete rows on disk (a torn last line is not a row)."""
    try:
        text = (log / "samples.csv").read_text()
    except FileNotFoundError:
        return 0
    return max(0, text.count("\n") - 1)


@contextmanager
def excite(out: Path, *link: str) -> Iterator[subprocess.Popen[str]]:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(ROOT / ".typecheck"),
                                                        os.environ.get("PYTHONPATH", "")]),
           "TECCTL_DB": "none"}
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


def finished(proc: subprocess.Popen[str]) -> tuple[int, str]:
    _, err = proc.communicate(timeout=WAIT_S)
    return proc.returncode, err


def check_closed_log(out: Path, reason: str) -> Any:
    log = load_log(out, allow_incomplete=True)
    meta = json.loads((out / "meta.json").read_text())
    assert meta["complete"] is False and meta["end_reason"] == reason
    assert meta["n_samples"] == log.n_samples == rows(out)  # the writer's count is the data's
    return log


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
    log = load_log(out, allow_incomplete=True)
    assert log.n_samples == rows(out) > 0
    assert log.meta["not_closed"] is True and "not closed" in log.meta["end_reason"]
    assert sum(r["n_samples"] for r in log.meta["runs"]) == log.n_samples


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
