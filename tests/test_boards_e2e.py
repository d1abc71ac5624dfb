"""``tecctl excite`` → ``tecctl fit`` → ``tecctl control`` end to end through every board link.

Each transport — MeCom over loopback TCP (``--port socket://…``), MeCom through a pseudo-terminal,
the ASCII protocol over TCP, and tecctl's CAN profile on a python-can ``virtual`` bus — gets one
emulator (in a thread of this process: the virtual bus only reaches its own process, and the
tests ask the emulator for the output state) and the CLI runs in-process through typer's
CliRunner, in real time:

1. ``excite`` a short 100 Hz step profile: a valid log without simulator truth, output off;
2. ``fit`` a PINN on that log (no truth columns: the R² true column is absent);
3. ``control -c pid`` and ``control -c pinn+pid --model …`` on a short scenario with
   ``--preroll 0`` and ``--log``: exit 0, metrics and loop timing in ``--json``, a complete
   control log, output disabled by the host at the end (not by the board's watchdog).

The default run keeps each chain to a few seconds of wall time (~50 s for the four). The slow
pass adds a realistic chain: a 40 s sweep at 0.1 s, a fit at the default epoch cap, and a
10 s control run after a real preroll, with the emulator in another process.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner, Result

from tecctl.cli import app
from tecctl.commands.emulate import make_emulator
from tecctl.control.loop import CONTROL_COLUMNS
from tecctl.log import load_log
from tecctl.log.writer import BASE_COLUMNS, TIME_COLUMNS, TRUTH_COLUMNS

TRANSPORTS = ("mecom-tcp", "mecom-pty", "ascii-tcp", "can-virtual")
_chan = (f"tecctl-boards-e2e-{k}" for k in itertools.count())

# 4 s at 100 Hz: 400 samples -> 80 decimated rows -> 59 usable -> a training pool of 47 (>= 40)
PROFILE = """\
name = "e2e-steps"
description = "end-to-end test: 0.3 A steps at 100 Hz"
sample_period = 0.01
[[runs]]
kind = "step"
duration = 4
levels = [0.0, 0.3, -0.3, 0.0]
"""
# a small setpoint step; the emulated module idles near 25.7 °C
SCENARIO = """\
name = "e2e-step"
description = "end-to-end test: +0.3 K at 0.5 s"
duration = 2.0
initial_tc = 25.7
setpoints = [[0.0, 25.7], [0.5, 26.0]]
"""
CONTROL_S = 2.0
METRICS = ("rmse_mk", "ss_error_mk", "stability_mk", "overshoot_mk", "settling_s",
           "jitter_p50_ms", "jitter_p99_ms", "compute_p50_ms", "compute_p99_ms", "overruns")


def wait_for(pred: Callable[[], bool], timeout: float) -> bool:
    ev = threading.Event()
    for _ in range(int(timeout / 0.01)):
        if pred():
            return True
        ev.wait(0.01)
    return bool(pred())


@contextmanager
def board(transport: str) -> Iterator[tuple[list[str], dict[str, Any]]]:
    """An emulator for ``transport`` and the CLI options that reach it."""
    kind = transport.split("-")[0]
    if kind == "can":
        chan = next(_chan)
        emu = make_emulator("can", interface="virtual", channel=chan)
        link = ["--driver", "can", "--interface", "virtual", "--channel", chan]
    else:
        emu = make_emulator(kind, tcp=None if transport.endswith("pty") else 0,
                            pty=transport.endswith("pty"))
        # the emulator carries bytes instantly: cost the link as a fast line, so a 100 Hz sweep
        # is one it carries (at the drivers' default baud `excite` refuses it, tests/test_timing2)
        link = ["--driver", kind, "--port", emu["where"], "--baud=460800"]
    try:
        yield link, emu
    finally:
        emu["stop"]()


def invoke(*args: str) -> Result:
    return CliRunner().invoke(app, list(args))


def assert_output_off_by_host(emu: dict[str, Any]) -> None:
    """The host's close sequence disabled the output: off at once, and not by the watchdog."""
    assert wait_for(lambda: not emu["plant"].output_on, 0.5), "the board's output was left on"
    assert emu["plant"].watchdog_trips == 0, "the output went off by the watchdog, not the host"
    assert emu["plant"].applied_current() == 0.0


def check_sweep(result: Result, out: Path, samples: int) -> None:
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["samples"] == samples
    log = load_log(out)  # validates: complete, columns, fixed period, finite values
    assert log.n_samples == samples and not log.has_truth
    # a board has no simulator truth; it logs its sink temperature and voltage where it reports
    # them (NaN where not: acceptance's physical checks then say they could not run)
    assert list(log.data) == [*BASE_COLUMNS, *TIME_COLUMNS, "t_sink_c", "v_meas_v"]
    assert not any(c in log.data for c in TRUTH_COLUMNS)
    assert log.meta["device"]["driver"] == log.meta["driver"]


def check_fit(result: Result, model_dir: Path) -> dict[str, Any]:
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    pinn = summary["models"]["pinn"]
    assert pinn["budget"]["n"] >= 40
    for key in ("rmse_ks", "mae_ks", "r2", "physics_r2"):
        assert math.isfinite(pinn["metrics"][key]), pinn["metrics"]
    assert "r2_true" not in pinn["metrics"]  # no simulator truth in a board's log
    assert (model_dir / "meta.json").is_file() and (model_dir / "model.safetensors").is_file()
    return summary


def check_control(result: Result, log_dir: Path, controller: str, duration: float = CONTROL_S
                  ) -> dict[str, Any]:
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    row = summary["controllers"][controller]
    for key in METRICS:
        assert key in row, (key, row)
    for key in ("rmse_mk", "stability_mk", "jitter_p50_ms", "jitter_p99_ms", "compute_p50_ms"):
        assert math.isfinite(row[key]) and row[key] >= 0, (key, row[key])
    assert row["scored_on"] == "measured Tc"
    assert row["rmse_mk"] < 1000.0, row  # the loop controlled something (the step is 300 mK)
    log = load_log(log_dir)
    period = log.period  # the period the run chose for its link (`--period auto`)
    assert period == pytest.approx(summary["period_s"]) and row["period_ms"] == 1e3 * period
    n = round(duration / period)
    assert log.n_samples == n and log.meta["complete"] and log.meta["end_reason"] == "completed"
    assert list(log.data) == BASE_COLUMNS + TIME_COLUMNS + CONTROL_COLUMNS
    assert log.meta["kind"] == "control" and log.meta["controller"] == controller
    assert log.meta["device"]["driver"] == log.meta["driver"]
    assert log.data["t_s"][-1] == pytest.approx((n - 1) * period)
    # each sample's measured time is when it was taken: after its schedule, or (CAN: a status
    # frame that arrived before it, reused while no newer one came) before it, then marked
    # late where that was more than the tolerance
    lag = log.data["t_meas_s"] - log.data["t_s"]
    if log.meta["driver"] != "can":
        assert np.all(lag >= -1e-6)
    tol = log.meta["late_tolerance_s"]
    assert np.all((np.abs(lag) <= tol) | (log.data["late"] == 1))
    assert abs(log.data["i_set_a"]).max() <= 1.5 + 1e-9
    return row


def chain(transport: str, tmp: Path) -> dict[str, dict[str, Any]]:
    """excite → fit → control pid → control pinn+pid on one emulator; returns the control rows."""
    (tmp / "profile.toml").write_text(PROFILE)
    (tmp / "scenario.toml").write_text(SCENARIO)
    sweep, model = tmp / "sweep", tmp / "model"
    rows: dict[str, dict[str, Any]] = {}
    with board(transport) as (link, emu):
        r = invoke("excite", *link, "--profile", str(tmp / "profile.toml"), "--out", str(sweep),
                   "--json")
        check_sweep(r, sweep, 400)
        assert_output_off_by_host(emu)

        r = invoke("fit", str(sweep), "--budget", "100%", "--model", "pinn", "--out", str(model),
                   "--max-epochs", "10", "--threads", "1", "--json")
        check_fit(r, model)
        if transport == "mecom-tcp":  # the human output on a truthless log: no 'R² true' column
            r = invoke("fit", str(sweep), "--model", "pinn", "--out", str(tmp / "model-h"),
                       "--max-epochs", "3", "--threads", "1")
            assert r.exit_code == 0, r.output
            header = next(ln for ln in r.stdout.splitlines() if "phys R²" in ln)
            assert "R² true" not in header, r.stdout
            assert "wrote pinn model" in r.stdout

        for ctrl in ("pid", "pinn+pid"):
            log_dir = tmp / f"control-{ctrl.replace('+', '_')}"
            extra = ["--model", str(model)] if "+" in ctrl else []
            r = invoke("control", "-c", ctrl, *extra, *link, "-s", str(tmp / "scenario.toml"),
                       "--preroll", "0", "--log", str(log_dir), "--json")
            rows[ctrl] = check_control(r, log_dir, ctrl)
            assert_output_off_by_host(emu)
            if ctrl == "pinn+pid":
                ff = load_log(log_dir).data["u_ff_a"]
                assert abs(ff).max() > 0, "the surrogate's feedforward never acted"
    return rows


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_excite_fit_control_end_to_end(transport: str, tmp_path: Path) -> None:
    rows = chain(transport, tmp_path)
    assert set(rows) == {"pid", "pinn+pid"}


# -- the slow pass: a realistic chain, the emulator in another process -------------------------
TECCTL = [sys.executable, "-m", "tecctl"]


@pytest.mark.slow
def test_realistic_chain_two_processes(tmp_path: Path) -> None:
    """A 40 s sweep at 0.1 s, a fit at the default epoch cap, a 10 s run after a 2 s preroll."""
    (tmp_path / "profile.toml").write_text(
        'name = "e2e-slow"\ndescription = "slow e2e"\nsample_period = 0.1\n'
        '[[runs]]\nkind = "step"\nduration = 40\nlevels = [0.0, 0.4, -0.4, 0.2, 0.0]\n')
    (tmp_path / "scenario.toml").write_text(
        'name = "e2e-step10"\ndescription = "slow e2e"\nduration = 10.0\ninitial_tc = 25.7\n'
        'setpoints = [[0.0, 25.7], [2.0, 26.2]]\n')
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    emu = subprocess.Popen([*TECCTL, "emulate", "mecom", "--tcp", "0", "--duration", "300"],
                           stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env)
    try:
        assert emu.stdout is not None
        url = emu.stdout.readline().strip()
        assert url.startswith("socket://")
        link = ["--driver", "mecom", "--port", url]
        r = invoke("excite", *link, "--profile", str(tmp_path / "profile.toml"),
                   "--out", str(tmp_path / "sweep"), "--json")
        check_sweep(r, tmp_path / "sweep", 400)
        r = invoke("fit", str(tmp_path / "sweep"), "--budget", "100%", "--model", "pinn",
                   "--out", str(tmp_path / "model"), "--json")
        check_fit(r, tmp_path / "model")
        for ctrl in ("pid", "pinn+pid"):
            log_dir = tmp_path / ctrl.replace("+", "_")
            p = subprocess.run([*TECCTL, "control", "-c", ctrl, "--model", str(tmp_path / "model"),
                                *link, "-s", str(tmp_path / "scenario.toml"), "--preroll", "2",
                                "--log", str(log_dir), "--json"],
                               capture_output=True, text=True, timeout=60, env=env)
            check_control(_as_result(p), log_dir, ctrl, duration=10.0)
    finally:
        emu.terminate()
        emu.wait(5)


class _Proc:
    """A finished subprocess with the attributes ``check_control`` reads from a Result."""

    def __init__(self, p: subprocess.CompletedProcess[str]) -> None:
        self.exit_code = p.returncode
        self.stdout = p.stdout
        self.output = p.stdout + p.stderr


def _as_result(p: subprocess.CompletedProcess[str]) -> Any:
    return _Proc(p)
