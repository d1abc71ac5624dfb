"""Issue 17 item 3: a loop rate the link can carry, and true sample times in every log.

The link's cost is checked against mecom.md's frames (not the driver's own arithmetic), the
emulator's line model against the clock, ``control``'s period choice and refusal, a lossy link's
sweep (measured times, late marks, an incomplete end) and ``fit``'s refusal of mis-timed rows.
Everything but the two real-time checks runs on a virtual clock (:mod:`virtual_boards`).
"""

from __future__ import annotations

import csv
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner
from virtual_boards import make_rig

from tecctl.cli import app
from tecctl.control.period import (
    LINK_BUDGET_FRACTION,
    PERIOD_LADDER,
    choose_period,
    parse_period,
)
from tecctl.errors import ConfigError, LogError
from tecctl.fitting import FitOptions, load_fit_inputs
from tecctl.log import load_log
from tecctl.plant.foreign import FAMILIES
from tecctl.plant.params import PRESETS

# mecom.md's golden frames: a read request (21 bytes), a value reply (20), a set request (28)
# and an acknowledge (12); a cycle is two reads and one set
READ, VALUE = b"#0015AB?VR03E801C21A\r", b"!0015AB41C8000023C5\r"
SET, ACK = b"#0015B0VS0BB80141AE0000C482\r", b"!0015AE8F97\r"
CYCLE_BYTES = 2 * (len(READ) + len(VALUE)) + len(SET) + len(ACK)


def test_mecom_cycle_cost_is_the_line_time_of_its_three_transactions() -> None:
    from tecctl_drivers.mecom import MeComDriver

    assert CYCLE_BYTES == 122
    cost = MeComDriver(port="loop://").cycle_cost_s()
    # 10 bits a byte at 57600 baud, plus the stated 1 ms board latency per transaction
    assert cost == pytest.approx(CYCLE_BYTES * 10 / 57600 + 3e-3)
    assert MeComDriver(port="loop://", baud=115200).cycle_cost_s() == pytest.approx(
        CYCLE_BYTES * 10 / 115200 + 3e-3)


def test_period_choice() -> None:
    cost = CYCLE_BYTES * 10 / 57600 + 3e-3  # 24.2 ms: 10, 20 and 25 ms do not leave the host 20 %
    auto = choose_period(cost, None, "mecom at 57600 baud")  # (a readback it cannot skip)
    assert auto.period_s == 0.05 and "fastest period" in auto.reason
    assert auto.readback_every == 1
    assert choose_period(0.0, None, "sim").period_s == 0.01  # the design period
    assert choose_period(cost, 0.04, "mecom").period_s == 0.04  # sustainable, as requested
    with pytest.raises(ConfigError, match=r"--period 0.01 s is too short.*use --period 0.05"):
        choose_period(cost, 0.01, "mecom at 57600 baud")
    # the boundary: exactly the budget fraction of the period is sustainable
    assert choose_period(LINK_BUDGET_FRACTION * 0.02, None, "x").period_s == 0.02
    assert parse_period("auto") is None and parse_period("0.05") == 0.05
    for bad in ("0", "-1", "fast", "nan", "5"):
        with pytest.raises(ConfigError, match="--period"):
            parse_period(bad)


def _transaction_s(emu_baud: int | None) -> float:
    """The fastest of five ``?VR`` round trips to a MeCom emulator on a pty."""
    from tecctl.commands.emulate import make_emulator
    from tecctl_drivers.mecom import OBJECT_TEMPERATURE, MeComDriver

    emu = make_emulator("mecom", pty=True, baud=emu_baud, watchdog=0.0)
    try:
        with MeComDriver(port=emu["where"]) as drv:
            times = []
            for _ in range(5):
                t0 = time.perf_counter()
                drv.read_float(OBJECT_TEMPERATURE)
                times.append(time.perf_counter() - t0)
        return min(times)
    finally:
        emu["stop"]()


def test_emulator_paces_replies_as_the_line_would() -> None:
    """A reply comes no sooner than request + reply at 10 bits a byte plus the 1 ms latency
    (a lower bound: it holds however loaded the machine)."""
    line = (len(READ) + len(VALUE)) * 10 / 9600 + 1e-3  # 43.7 ms at 9600 baud
    assert _transaction_s(9600) >= line
    assert _transaction_s(None) < line  # the instant link of the unit tests stays instant


def _control(rig_faults: list[str], tmp: Path, monkeypatch: pytest.MonkeyPatch,
             *extra: str) -> tuple[object, Path]:
    rig = make_rig("mecom", faults=rig_faults, watchdog=0.3)
    rig.drive_the_cli(monkeypatch)
    (tmp / "s.toml").write_text('name = "t"\ndescription = "t"\nduration = 1.0\n'
                                'initial_tc = 25.7\nsetpoints = [[0.0, 25.7], [0.3, 26.0]]\n')
    try:
        r = CliRunner().invoke(app, [
            "control", "-c", "pid", "--driver", "mecom", *rig.cli_options, "--no-check",
            "-s", str(tmp / "s.toml"), "--preroll", "0", "--log", str(tmp / "log"),
            "--force", "--json", *extra])
    finally:
        rig.close()
    return r, tmp / "log"


def test_control_runs_at_the_period_the_link_sustains(tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    r, log_dir = _control([], tmp_path, monkeypatch)
    assert r.exit_code == 0, r.output  # type: ignore[attr-defined]
    summary = json.loads(r.stdout)  # type: ignore[attr-defined]
    # 25 ms: the actual current read every 200th cycle (tests/test_timing2.py)
    assert summary["period_s"] == 0.025 and "57600 baud" in summary["period_reason"]
    assert summary["current_readback_every"] == 200
    row = summary["controllers"]["pid"]
    assert row["period_ms"] == 25.0 and row["timing_warnings"] == []
    log = load_log(log_dir)
    assert log.period == 0.025 and log.n_samples == 40
    assert np.allclose(log.data["t_s"], 0.025 * np.arange(40))
    # the run's first reading (before the log) measured the current; the logged ones report
    # the command held since the previous cycle, marked
    assert not log.data["i_measured"].any()
    assert np.array_equal(log.data["i_meas_a"][1:], log.data["i_set_a"][:-1])
    # measured: never before the schedule; the scripted link is instant, so never late
    assert np.all(log.data["t_meas_s"] >= log.data["t_s"] - 1e-9)
    assert not log.late_mask().any()


def test_control_refuses_a_period_the_link_cannot_carry(tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    r, log_dir = _control([], tmp_path, monkeypatch, "--period", "0.01")
    out = r.output  # type: ignore[attr-defined]
    assert r.exit_code == 2, out  # type: ignore[attr-defined]
    errors = [ln for ln in out.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and "too short" in errors[0] and "24.2 ms" in errors[0], out
    assert "Traceback" not in out and not log_dir.exists()  # refused before the board is run


def test_control_warns_about_overruns(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Late replies (0.15 s, past the 0.1 s timeout, retried) every few cycles overrun the 50 ms
    period: a warning on stderr and in --json."""
    faults = [f"delay@{n}" for n in range(20, 60, 6)]
    rig = make_rig("mecom", faults=faults, fault_delay=0.15, watchdog=0.3)
    rig.drive_the_cli(monkeypatch)
    (tmp_path / "s.toml").write_text('name = "t"\ndescription = "t"\nduration = 1.0\n'
                                     'initial_tc = 25.7\nsetpoints = [[0.0, 25.7]]\n')
    try:
        r = CliRunner().invoke(app, [
            "control", "-c", "pid", "--driver", "mecom", *rig.cli_options, "--no-check",
            "--timeout", "0.1", "-s", str(tmp_path / "s.toml"), "--preroll", "0", "--json"])
    finally:
        rig.close()
    assert r.exit_code == 0, r.output
    row = json.loads(r.stdout)["controllers"]["pid"]
    assert row["overruns"] > 0.01 * 20
    assert any("overruns" in w for w in row["timing_warnings"]), row
    assert "warning: pid:" in r.stderr and "overruns" in r.stderr


def _rows(log_dir: Path) -> list[dict[str, str]]:
    with (log_dir / "samples.csv").open() as f:
        return list(csv.DictReader(f))


def test_sweep_over_a_lossy_link_logs_true_times_and_ends_incomplete(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Every fifth request's reply lost from the 20th on: each costs the 0.1 s timeout, so the
    samples fall ever further behind their schedule; the log says when each was taken, marks
    the late ones, and the sweep ends incomplete once more are late than it allows."""
    rig = make_rig("mecom", faults=[f"drop@{n}" for n in range(20, 400, 5)], watchdog=0.3)
    rig.drive_the_cli(monkeypatch)
    try:
        r = CliRunner().invoke(app, [
            "excite", "--driver", "mecom", *rig.cli_options, "--no-check", "--timeout", "0.1",
            "--profile", "quick", "--duration", "10", "--out", str(tmp_path / "log")])
        end = rig.clock.now()
    finally:
        rig.close()
    assert r.exit_code == 3, r.output
    errors = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and "cannot keep the 0.1 s sample period" in errors[0], r.output
    meta = json.loads((tmp_path / "log" / "meta.json").read_text())
    assert not meta["complete"] and meta["end_reason"].startswith("LinkTooSlow")
    rows = _rows(tmp_path / "log")
    t_s = np.array([float(x["t_s"]) for x in rows])
    t_meas = np.array([float(x["t_meas_s"]) for x in rows])
    late = np.array([int(x["late"]) for x in rows], dtype=bool)
    assert np.allclose(t_s, 0.1 * np.arange(len(rows)))  # the schedule, as before
    assert np.all(np.diff(t_meas) >= 0) and t_meas[-1] < end  # real instants, in order
    assert late.sum() == meta["late_samples"] and late.sum() > 2  # it allows ceil(0.1/0.1)+1
    # every row taken too late is marked, and so are those whose current write was retried
    # (applied a timeout late: tests/test_timing2.py) though their reading was on time
    taken_late = t_meas - t_s > meta["late_tolerance_s"]
    assert np.all(late[taken_late]) and late.sum() > taken_late.sum()
    # the lost replies' timeouts are in the measured times: 0.1 s each
    assert (t_meas - t_s).max() >= 0.1 - 1e-9


def test_fit_refuses_a_log_with_late_rows(tmp_path: Path) -> None:
    clean = tmp_path / "clean"
    r = CliRunner().invoke(app, ["excite", "--profile", "calibration-small", "--duration", "120", "--out",
                                 str(clean)])
    assert r.exit_code == 0, r.output
    sweep = load_log(clean)
    assert sweep.has_measured_times and not sweep.late_mask().any()
    assert np.allclose(sweep.data["t_meas_s"], sweep.data["t_s"])  # the simulator keeps time
    assert load_fit_inputs(clean, FitOptions(budget="100%")).dataset.n > 0
    # the same log with one sample taken 50 ms late (as a retried reply would make it)
    lines = (clean / "samples.csv").read_text().splitlines()
    header = lines[0].split(",")
    cells = lines[40].split(",")
    cells[header.index("t_meas_s")] = f"{float(cells[header.index('t_s')]) + 0.05:.6f}"
    cells[header.index("late")] = "1"
    lines[40] = ",".join(cells)
    (clean / "samples.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(LogError, match=r"1 of \d+ samples were taken more than 0.02 s after"):
        load_fit_inputs(clean, FitOptions(budget="100%"))
    r = CliRunner().invoke(app, ["fit", str(clean), "--budget", "100%", "--out", str(tmp_path / "m")])
    errors = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
    assert r.exit_code == 2 and len(errors) == 1 and "fit refuses mis-timed rows" in errors[0]
    assert not (tmp_path / "m").exists()


@pytest.mark.slow
def test_57600_baud_pty_control_run_keeps_its_period(tmp_path: Path) -> None:
    """The issue's goal in real time: over a 57,600-baud emulated MeCom pty, ``control`` runs at
    the period it chose with overruns <= 1 % and jitter p99 <= half the period."""
    from tecctl.commands.emulate import make_emulator

    emu = make_emulator("mecom", pty=True, baud=57600)
    (tmp_path / "s.toml").write_text('name = "t"\ndescription = "t"\nduration = 5.0\n'
                                     'initial_tc = 25.7\nsetpoints = [[0.0, 25.7], [1.0, 26.0]]\n')
    try:
        r = CliRunner().invoke(app, [
            "control", "-c", "pid", "--driver", "mecom", "--port", emu["where"], "--no-check",
            "-s", str(tmp_path / "s.toml"), "--preroll", "0", "--json"])
    finally:
        emu["stop"]()
    assert r.exit_code == 0, r.output
    summary = json.loads(r.stdout)
    row = summary["controllers"]["pid"]
    # the fastest period the link sustains on this host: 25 ms on an idle one (the cycle's
    # 24.2 ms at 57,600 baud with the sparse readback), longer where the host wakes late (a
    # loaded machine chose 50 ms); whichever it chose, it says so and keeps it
    period = summary["period_s"]
    assert period in PERIOD_LADDER and period >= 0.025, summary
    assert f"period {1e3 * period:g} ms" in r.stderr and "57600 baud" in summary["period_reason"]
    assert row["overrun_pct"] <= 1.0 and row["jitter_p99_ms"] <= 500.0 * period, row
    assert row["timing_warnings"] == []


def _response_mk(family: str, current: Any) -> np.ndarray:
    """The noise-free cold side (mK from rest) of ``family``'s nominal module every 0.1 s for 3 s
    under ``current(t)``."""
    from tecctl.plant.module import build_module

    m = build_module(family, None, noise_k=0.0)
    m.advance(0.0, 0.0)
    base = m.truth(0.0)["tc"]
    out = []
    for i in range(1, 301):
        u = current(i * 0.01)
        m.advance(i * 0.01, u)
        if i % 10 == 0:
            out.append(1e3 * (m.truth(u)["tc"] - base))
    return np.array(out)


@pytest.mark.parametrize("family", [*PRESETS, *FAMILIES])
def test_a_healthy_module_never_reads_one_value_while_its_current_moves(family: str) -> None:
    """The physics behind ``fit``'s frozen-sensor refusal (tecctl.log.loader.FROZEN_MIN_S), on
    every plant, foreign families included: a 0.05 A step moves the cold side more than 0.1 K
    within 1 s, and even a ±0.025 A square wave of 0.1 s half-period (a fast PRBS's dither)
    moves it more than the coarsest wire's 1 mK (CAN) peak to peak."""
    step = _response_mk(family, lambda t: 0.05)
    assert abs(step[9]) > 100.0, step[:10]
    dither = _response_mk(family, lambda t: 0.025 if int(t / 0.1 + 1e-9) % 2 else -0.025)
    assert np.ptp(dither) > 1.0, dither


def test_fit_refuses_a_log_whose_sensor_froze(tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                                              ) -> None:
    """The emulator's ``frozen`` fault (the sensor comes off the module and reads the value it
    had) mid-sweep: no timing is wrong and the sweep completes, but the temperature no longer
    follows the current: ``fit`` refuses, naming the stretch; the clean log of the same board
    fits."""
    logs = {}
    for name, faults in (("clean", []), ("frozen", ["frozen@20s"])):
        rig = make_rig("mecom", faults=faults, module="SN1701")
        rig.drive_the_cli(monkeypatch)
        try:
            r = CliRunner().invoke(app, [
                "excite", "--driver", "mecom", *rig.cli_options, "--no-check",
                "--profile", "calibration-small", "--duration", "40",
                "--out", str(tmp_path / name), "--db", "none"])
        finally:
            rig.close()
        assert r.exit_code == 0, r.output
        logs[name] = load_log(tmp_path / name)
        assert not logs[name].late_mask().any()
    assert logs["clean"].sensor_problem() is None
    assert load_fit_inputs(tmp_path / "clean", FitOptions(budget="100%")).dataset.n > 0
    why = logs["frozen"].sensor_problem()
    assert why is not None and "unchanged for" in why and "frozen, or off it" in why
    r = CliRunner().invoke(app, ["fit", str(tmp_path / "frozen"), "--out", str(tmp_path / "m"),
                                 "--db", "none"])
    errors = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
    assert r.exit_code == 2 and len(errors) == 1, r.output
    assert "fit refuses a log that does not follow its module" in errors[0]
    assert not (tmp_path / "m").exists()


def test_a_stale_can_status_is_stamped_when_it_arrived_and_marked(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A CAN board that stops streaming (``stuck``: its frames repeat with a frozen counter): the
    driver reuses its last fresh status until the timeout, and each row that reuses it is
    stamped when that status arrived — older than its schedule — and marked late, so no row's
    time says the reading is newer than it is."""
    rig = make_rig("can", faults=["stuck@5s"])
    rig.drive_the_cli(monkeypatch)
    try:
        r = CliRunner().invoke(app, [
            "excite", "--driver", "can", *rig.cli_options, "--no-check", "--timeout", "0.25",
            "--profile", "quick", "--duration", "10", "--out", str(tmp_path / "log"),
            "--db", "none"])
    finally:
        rig.close()
    assert r.exit_code == 3 and "no fresh status" in r.output, r.output
    rows = _rows(tmp_path / "log")
    meta = json.loads((tmp_path / "log" / "meta.json").read_text())
    tol = meta["late_tolerance_s"]
    lag = np.array([float(x["t_meas_s"]) - float(x["t_s"]) for x in rows])
    late = np.array([x["late"] == "1" for x in rows])
    stale = lag < -tol
    assert stale.sum() >= 1, lag[-5:]  # rows reusing the status that stopped coming
    assert np.all(late[stale]) and np.all(late == (np.abs(lag) > tol))
    # every stale row reuses the one status that stopped coming: its reading and its arrival
    stale_rows = [rows[k] for k in np.flatnonzero(stale)]
    assert len({(x["tc_c"], x["t_meas_s"]) for x in stale_rows}) == 1, stale_rows
    assert meta["late_samples"] == late.sum()


@pytest.mark.parametrize(("late_ms", "warned"), [(4.0, False), (6.0, True)])
def test_jitter_p99_beyond_half_the_period_is_a_warning(late_ms: float, warned: bool) -> None:
    """Issue 17: a p99 cycle-start jitter above half the period is a timing warning (what
    ``control`` prints on stderr and puts in --json's ``timing_warnings``), without an overrun:
    8 of a 10 ms loop's 200 cycles (4 %) starting ``late_ms`` late put the p99 there."""
    from tecctl.control.loop import LoopResult

    n = 200
    z = np.zeros(n)
    jitter = np.full(n, 1e-4)
    jitter[::50] = jitter[1::50] = 1e-3 * late_ms
    res = LoopResult(0.01 * np.arange(n), z, None, None, None, z, z, z, z, jitter, z, 0,
                     period_s=0.01)
    warnings = res.timing_warnings()
    assert res.timing()["jitter_p99_ms"] == pytest.approx(late_ms, rel=0.05)
    assert [w for w in warnings if "jitter p99" in w] == (
        [f"cycle-start jitter p99 {res.timing()['jitter_p99_ms']:.2f} ms exceeds 0.5 of the 10 ms "
         "period"] if warned else [])
    assert not any("overruns" in w for w in warnings)
