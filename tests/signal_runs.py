"""Running ``tecctl`` in a subprocess and stopping it with a signal (issue 15): the bounded waits,
the log checks and a process whose output is read as it comes (tests/test_harden_signals.py,
tests/test_interruptions.py). Every wait polls a condition under a bound, never a fixed sleep."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from tecctl.log import load_log

ROOT = Path(__file__).resolve().parents[1]
WAIT_S = 60.0  # bound on every wait: interpreter start, imports, first samples, shutdown
#: the exit code of a run stopped by each signal it handles (tecctl.commands.common)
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


def tecctl_env(**extra: str) -> dict[str, str]:
    """The environment of a ``tecctl`` subprocess: this worktree first on the path, no
    calibration record."""
    path = os.pathsep.join([str(ROOT), str(ROOT / ".typecheck"), os.environ.get("PYTHONPATH", "")])
    return {**os.environ, "PYTHONPATH": path, "TECCTL_DB": "none", **extra}


def finished(proc: subprocess.Popen[str]) -> tuple[int, str]:
    _, err = proc.communicate(timeout=WAIT_S)
    return proc.returncode, err


def check_closed_log(out: Path, reason: str) -> Any:
    """A log a signal stopped: loadable, marked incomplete with ``reason``, and the writer's
    sample count (meta.json) that of the rows on disk."""
    log = load_log(out, allow_incomplete=True)
    meta = json.loads((out / "meta.json").read_text())
    assert meta["complete"] is False and meta["end_reason"] == reason, meta["end_reason"]
    assert meta["n_samples"] == log.n_samples == rows(out)  # the writer's count is the data's
    return log


def check_killed_log(out: Path) -> Any:
    """A log whose writer was SIGKILLed: the loader recovers the count from the rows."""
    log = load_log(out, allow_incomplete=True)
    assert log.n_samples == rows(out) > 0
    assert log.meta["not_closed"] is True and "not closed" in log.meta["end_reason"]
    assert sum(r["n_samples"] for r in log.meta["runs"]) == log.n_samples
    return log


class Tecctl:
    """``python -m tecctl ARGS`` in its own session (a signal reaches only it), its stdout and
    stderr read by threads as they come (a full pipe never blocks it; a test can wait for a
    line)."""

    def __init__(self, args: Sequence[str], cwd: Path, env: dict[str, str] | None = None) -> None:
        self.args = list(args)
        self.proc = subprocess.Popen([sys.executable, "-m", "tecctl", *self.args], cwd=cwd,
                                     env=env or tecctl_env(), stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, start_new_session=True)
        self._out: list[str] = []
        self._err: list[str] = []
        self._readers = [threading.Thread(target=self._drain, args=(pipe, sink), daemon=True)
                         for pipe, sink in ((self.proc.stdout, self._out),
                                            (self.proc.stderr, self._err))]
        for reader in self._readers:
            reader.start()

    @staticmethod
    def _drain(pipe: Any, sink: list[str]) -> None:
        for line in pipe:
            sink.append(line)

    @property
    def stderr(self) -> str:
        return "".join(self._err)

    @property
    def stdout(self) -> str:
        return "".join(self._out)

    def running(self) -> bool:
        return self.proc.poll() is None

    def wait_until(self, pred: Callable[[], bool], what: str) -> None:
        """Wait (bounded) until ``pred``; fail, saying ``what`` and why, if the run ends first."""
        ok = wait_for(lambda: pred() or not self.running())
        assert self.running(), f"exited {self.proc.returncode} before {what}:\n{self.finish()[1]}"
        assert ok, f"not {what} in {WAIT_S:g} s:\n{self.stderr}"

    def signal(self, sig: signal.Signals) -> None:
        self.proc.send_signal(sig)

    def finish(self) -> tuple[int, str]:
        """Wait (bounded) for the exit; (exit code, all of stderr)."""
        self.proc.wait(timeout=WAIT_S)
        for reader in self._readers:
            reader.join(timeout=WAIT_S)
        return self.proc.returncode, self.stderr

    def close(self) -> None:
        if self.running():
            self.proc.kill()
        self.finish()
