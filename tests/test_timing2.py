"""Issue 17 item 3, follow-up: every loop at a period the link carries, gains verified there.

The MeCom driver's sparse current readback (frames, expected-exchange style), the period choice
it allows (costed from mecom.md's frames, not the driver's arithmetic), the runaway watch on a
reversed board with the sparse readback, ``tune``'s period, ``control``'s refusal of gains
verified at another period and ``auto``'s choice, ``excite``'s refusal of a sample period the
link cannot carry, and a retried current write marking its row late. Virtual time throughout.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scripted_port import PEERS, Script
from test_mecom import ack, open_script, req, value
from typer.testing import CliRunner
from virtual_boards import make_rig

from tecctl.cli import app
from tecctl.clock import VirtualClock
from tecctl.control.period import (
    LINK_BUDGET_FRACTION,
    READBACK_MAX_GAP_S,
    READBACK_MIN_EVERY,
    choose_period,
    readback_every,
)
from tecctl.control.scenarios import Scenario
from tecctl.driver import Limits
from tecctl.errors import ConfigError, LimitTrip
from tecctl_drivers import mecom

# mecom.md's frame sizes: a read request (21 bytes) and its value reply (20), a set request (28)
# and its acknowledge (12); 10 bits a byte at 57600 baud plus 1 ms board latency each
READ_S = (21 + 20) * 10 / 57600 + 1e-3
SET_S = (28 + 12) * 10 / 57600 + 1e-3
FULL_S = 2 * READ_S + SET_S  # read 1000, read 1020, set 50001: 24.2 ms


def _scripted(name: str, pairs: list[tuple[bytes, bytes | None]], **kw: Any
              ) -> tuple[Script, mecom.MeComDriver]:
    clock = VirtualClock()
    s = Script(pairs, clock)
    PEERS[name] = s
    return s, mecom.MeComDriver(port=f"script://{name}", sequence_start=0x15AA, timeout=0.05,
                                limits=Limits(current_a=1.5), clock=clock, **kw)


def test_sparse_readback_reads_1020_every_nth_cycle_and_marks_the_others() -> None:
    seq = 0x15AA + 7
    tc, i_meas = "?VR03E801", "?VR03FC01"
    pairs: list[tuple[bytes, bytes | None]] = []

    def exchange(payload: str, reply: str | None = None) -> None:
        r = req(seq + len(pairs) - 7, payload)
        pairs.append((r, ack(r) if reply is None else value(seq + len(pairs) - 7, reply)))

    pairs.extend(open_script())
    exchange("VS07DA0100000001")  # output on
    plan = [True, False, False, True, False]  # readback every 3rd read, the first included
    sets = ["3E800000", "3F000000", "3E800000", "3F000000", "3E800000"]  # 0.25 / 0.5 A
    for measured, cmd in zip(plan, sets, strict=True):
        exchange(tc, "41C80000")  # 25.0 °C
        if measured:
            exchange(i_meas, "3E000000")  # 0.125 A
        exchange(f"VSC35101{cmd}")
    exchange("VSC3510100000000")
    exchange("VS07DA0100000000")
    s, d = _scripted("sparse", pairs)
    got = []
    with d:
        d.set_current_readback_every(3)
        d.enable_output()
        for cmd in (0.25, 0.5, 0.25, 0.5, 0.25):
            smp = d.read()
            got.append((smp.current_measured, smp.current))
            d.set_current(cmd)
    s.assert_done()  # exactly these frames: 1020 on reads 1 and 4 only
    # measured: the board's 0.125 A; skipped: the command held since the previous cycle
    assert got == [(True, 0.125), (False, 0.25), (False, 0.5), (True, 0.125), (False, 0.5)]


def test_skipped_readback_reports_the_command_in_tecctls_sign_on_reversed_leads() -> None:
    seq = 0x15AA + 7
    on, setc = req(seq, "VS07DA0100000001"), req(seq + 3, "VSC35101BE800000")  # -0.25 A sent
    zero, off = req(seq + 5, "VSC3510100000000"), req(seq + 6, "VS07DA0100000000")
    s, d = _scripted("sparse-rev", [
        *open_script(), (on, ack(on)),
        (req(seq + 1, "?VR03E801"), value(seq + 1, "41C80000")),
        (req(seq + 2, "?VR03FC01"), value(seq + 2, "BF000000")),  # the board reports -0.5 A
        (setc, ack(setc)),
        (req(seq + 4, "?VR03E801"), value(seq + 4, "41C80000")),
        (zero, ack(zero)), (off, ack(off))], polarity="reversed")
    with d:
        d.set_current_readback_every(2)
        d.enable_output()
        first = d.read()
        d.set_current(0.25)
        second = d.read()
    s.assert_done()
    assert (first.current, first.current_measured) == (0.5, True)
    assert (second.current, second.current_measured) == (0.25, False)


def test_readback_interval_is_validated() -> None:
    d = mecom.MeComDriver(port="loop://")
    for bad in (0, -1, 1.5):
        with pytest.raises(ValueError, match="readback"):
            d.set_current_readback_every(bad)  # type: ignore[arg-type]


def test_57600_baud_mecom_runs_at_25_ms_with_a_sparse_readback() -> None:
    drv = mecom.MeComDriver(port="loop://")
    assert drv.current_readback_cost_s() == pytest.approx(READ_S)
    auto = choose_period(FULL_S, None, "mecom at 57600 baud", READ_S)
    assert auto.period_s == 0.025 and auto.readback_every == READBACK_MIN_EVERY
    assert "every 200th cycle" in auto.reason and "every 5 s" in auto.reason
    # what makes it sustainable: the mean cycle fits the host's budget, a readback cycle its
    # period, the readback cycles are at most 0.5 % of them and 5 s apart at most
    n = auto.readback_every
    assert (FULL_S - READ_S) + READ_S / n <= LINK_BUDGET_FRACTION * 0.025
    assert FULL_S <= 0.025 and n * 0.025 <= READBACK_MAX_GAP_S
    # 20 ms: a readback cycle (24.2 ms) would not fit its own period
    assert readback_every(0.02, FULL_S, READ_S) is None
    with pytest.raises(ConfigError, match=r"--period 0.02 s is too short.*use --period 0.025"):
        choose_period(FULL_S, 0.02, "mecom", READ_S)
    # 50 ms carries the full cycle: the current is read every cycle, as before
    assert readback_every(0.05, FULL_S, READ_S) == 1
    # a link that cannot skip its readback stays at 50 ms
    assert choose_period(FULL_S, None, "x").period_s == 0.05


def _step(duration: float, start: float, step: float) -> Scenario:
    return Scenario("s", "", duration, start, [(0.0, start), (0.5, start + step)])


def test_runaway_watch_trips_on_a_reversed_board_with_the_sparse_readback() -> None:
    """Reversed leads, the readback every 200th cycle at 25 ms: the runaway watch runs on Tc and
    the command, so it trips (output off) long before the next measured current."""
    from tecctl.control.controllers import PidController
    from tecctl.control.loop import run_closed_loop

    rig = make_rig("mecom", leads="reversed", initial_tc=30.0)
    try:
        drv = rig.driver(limits=Limits(current_a=1.0))
        with drv:
            drv.set_current_readback_every(200)
            with pytest.raises(LimitTrip, match="runaway") as exc:
                run_closed_loop(drv, PidController(), _step(30.0, 30.0, 2.0), dt=0.025)
            assert not rig.output_live()
        assert rig.clock.now() < 200 * 0.025, exc.value  # within the first readback gap
        assert rig.plant.sim.truth(0.0)["tc"] < 40.0
    finally:
        rig.close()


def _gains(tmp: Path, period_s: float | None) -> Path:
    from test_bad_inputs import gains_doc

    doc = gains_doc()
    if period_s is None:
        doc.pop("period_s")  # a file written before the field existed
    else:
        doc["period_s"] = period_s
    path = tmp / f"g{period_s}.json"
    path.write_text(json.dumps(doc))
    return path


def _control(*args: str) -> Any:
    return CliRunner().invoke(app, ["control", "-s", "step", "--json", *args])


def _one_error(r: Any) -> str:
    errors = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and "Traceback" not in r.output, r.output
    return errors[0]


def test_control_refuses_gains_verified_at_another_period(tmp_path: Path) -> None:
    at_50 = _gains(tmp_path, 0.05)
    for name in ("autotuned-pid", "searched-pid"):
        r = _control("-c", name, "--gains", str(at_50))
        assert r.exit_code == 2, r.output
        line = _one_error(r)
        assert "verified at a 50 ms period, this run is at 10 ms" in line
        assert "tecctl tune --period 0.01" in line and "--period 0.05" in line


def test_old_gains_without_a_period_are_taken_as_10_ms(tmp_path: Path) -> None:
    from tecctl.control.tuning import TuneResult

    old = _gains(tmp_path, None)
    assert TuneResult.load(old).period_s == 0.01
    r = _control("-c", "autotuned-pid", "--gains", str(old), "--period", "0.05")
    assert r.exit_code == 2 and "verified at a 10 ms period" in _one_error(r)


def test_auto_picks_only_what_is_verified_at_the_run_period(tmp_path: Path) -> None:
    r = _control("--gains", str(_gains(tmp_path, 0.05)))
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert out["controller_used"] == "pid" and "verified at 50 ms" in out["fallback_reason"]
    # at 50 ms the paper's pid (100 Hz gains) is not verified either, the 10 ms gains neither
    r = _control("--gains", str(_gains(tmp_path, 0.01)), "--period", "0.05")
    assert r.exit_code == 2
    assert "no controller is verified at the run's 50 ms period" in _one_error(r)


def test_tune_picks_its_period_on_a_board(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``tune`` on a 57,600-baud board runs its test, check and search at the period the link
    carries (25 ms, the sparse readback on), and refuses one it cannot carry before it drives."""
    seen: dict[str, Any] = {}

    def fake_tune(drv: Any, *args: Any, dt: float | None = None, **kw: Any) -> Any:
        seen.update(dt=dt, every=drv.current_readback_every)
        raise ConfigError("stop here")

    monkeypatch.setattr("tecctl.control.tunepipe.tune_verified", fake_tune)
    rig = make_rig("mecom")
    rig.drive_the_cli(monkeypatch)
    try:
        base = ["tune", "--driver", "mecom", *rig.cli_options, "--no-check",
                "--out", str(tmp_path / "g.json")]
        r = CliRunner().invoke(app, base)
        assert seen == {"dt": 0.025, "every": READBACK_MIN_EVERY}, r.output
        assert "period 25 ms" in r.stderr
        seen.clear()
        r = CliRunner().invoke(app, [*base, "--period", "0.01"])
        assert r.exit_code == 2 and "too short" in _one_error(r) and not seen
    finally:
        rig.close()


def test_tune_records_the_period_it_verified_at(tmp_path: Path) -> None:
    from tecctl.control.tuning import TuneResult

    out = tmp_path / "g.json"
    r = CliRunner().invoke(app, ["tune", "--out", str(out), "--no-search", "--period", "0.05",
                                 "--preroll", "5", "--json"])
    assert r.exit_code == 0, r.output
    res = TuneResult.load(out)
    assert res.period_s == 0.05 and res.test["period_dt_s"] == 0.05
    assert res.test["period"]["period_s"] == 0.05
    # control runs them at that period, and not at another
    assert _control("-c", "autotuned-pid", "--gains", str(out), "--period", "0.05"
                    ).exit_code == 0
    assert _control("-c", "autotuned-pid", "--gains", str(out)).exit_code == 2


def test_excite_refuses_a_sample_period_the_link_cannot_carry(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    prof = tmp_path / "fast.toml"
    prof.write_text('name = "fast"\ndescription = "t"\nsample_period = 0.02\n[[runs]]\n'
                    'kind = "step"\nduration = 2\nlevels = [0.0, 0.2]\n')
    rig = make_rig("mecom")
    rig.drive_the_cli(monkeypatch)
    try:
        r = CliRunner().invoke(app, ["excite", "--driver", "mecom", *rig.cli_options,
                                     "--no-check", "--profile", str(prof),
                                     "--out", str(tmp_path / "log")])
        line = _one_error(r)
        assert r.exit_code == 2 and "sample period 20 ms is too short" in line
        assert "24.2 ms" in line and "0.05 s or longer" in line
        assert not (tmp_path / "log").exists() and not rig.output_live()
    finally:
        rig.close()


def test_a_retried_current_write_marks_its_row_late(tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """Lost replies spread over a sweep's three requests a cycle: the rows whose current write
    was retried are late although their reading was on time."""
    rig = make_rig("mecom", faults=[f"drop@{n}" for n in (40, 45, 50)], watchdog=0.5)
    rig.drive_the_cli(monkeypatch)
    try:
        r = CliRunner().invoke(app, [
            "excite", "--driver", "mecom", *rig.cli_options, "--no-check", "--timeout", "0.1",
            "--profile", "quick", "--duration", "60", "--out", str(tmp_path / "log")])
    finally:
        rig.close()
    assert r.exit_code == 0, r.output
    meta = json.loads((tmp_path / "log" / "meta.json").read_text())
    with (tmp_path / "log" / "samples.csv").open() as f:
        rows = list(csv.DictReader(f))
    late = [row for row in rows if row["late"] == "1"]
    on_time_but_late = [row for row in late if float(row["t_meas_s"]) - float(row["t_s"])
                        <= meta["late_tolerance_s"]]
    assert on_time_but_late, late  # the command was applied a timeout late
    assert len(late) == meta["late_samples"] <= 6


def test_auto_on_a_slow_link_without_gains_is_refused_before_the_board_is_driven(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    rig = make_rig("mecom")
    rig.drive_the_cli(monkeypatch)
    try:
        r = CliRunner().invoke(app, ["control", "--driver", "mecom", *rig.cli_options,
                                     "-s", "step", "--log", str(tmp_path / "log")])
        line = _one_error(r)
        assert r.exit_code == 2 and "no controller is verified at the run's 25 ms" in line
        assert "tecctl tune --period 0.025" in line
        assert "check:" not in r.output and not (tmp_path / "log").exists()
        assert not rig.output_live() and rig.plant.applied_current() == 0.0
    finally:
        rig.close()


class _LateClock:
    """A clock whose every wake-up is ``late`` s after the time asked (a loaded host)."""

    def __init__(self, late: list[float]) -> None:
        self.t, self.late = 0.0, list(late)

    def now(self) -> float:
        return self.t

    def sleep_until(self, t: float) -> None:
        self.t = max(self.t, t) + (self.late.pop(0) if self.late else 0.0)


def test_a_late_host_gets_a_longer_period() -> None:
    """The host's measured wake-up lateness shrinks the link's budget: the 57600-baud MeCom
    cycle (24.2 ms, 16.1 without the readback) runs at 25 ms on an idle host and at 50 ms on
    one that wakes 4 ms late (the loaded host, p99 6.6 ms, where 25 ms overran 10 % of its cycles)."""
    from tecctl.control.period import HOST_MARGIN, choose_period, host_lateness_s

    idle = host_lateness_s(_LateClock([]))
    loaded = host_lateness_s(_LateClock([0.0005] * 30 + [0.004] * 10))
    assert idle == 0.0 and abs(loaded - 0.004) < 1e-9
    full, readback = 0.0242, 0.0081
    assert choose_period(full, None, "mecom", readback, HOST_MARGIN * idle).period_s == 0.025
    slow = choose_period(full, None, "mecom", readback, HOST_MARGIN * loaded)
    assert slow.period_s == 0.05 and slow.readback_every == 1
    assert "for this host" in slow.reason


@pytest.fixture(scope="module")
def arxk_model(tmp_path_factory: pytest.TempPathFactory) -> Any:
    """A closed-form arxk surrogate of a foreign-family module (four-node), from a 120 s sweep."""
    from tecctl.log import load_log
    from tecctl.surrogate.efficient import fit_efficient
    from tecctl.surrogate.features import build_dataset

    out = tmp_path_factory.mktemp("arxk") / "log"
    r = CliRunner().invoke(app, ["excite", "--preset", "four-node", "--module", "SN5001",
                                 "--profile", "calibration-small", "--duration", "120",
                                 "--out", str(out), "--db", "none"])
    assert r.exit_code == 0, r.output
    return fit_efficient(build_dataset(load_log(out)), "arxk").model


@pytest.mark.parametrize("period", [0.01, 0.05])
def test_every_controller_is_discretised_at_the_period_it_runs_at(period: float,
                                                                  arxk_model: Any) -> None:
    """Issue 17: a controller designed for 10 ms runs discretised at the period actually run. The
    hybrid's lagged inputs span the surrogate's 0.5 s lag in periods of the run, the MPC plans in
    blocks of the run's period, and every one integrates the dt the loop passes: at 50 ms as at
    10 ms (a hybrid built for 10 ms but run at 50 ms would feed its surrogate a 2.5 s lag)."""
    from tecctl.control.build import build_controller
    from tecctl.control.loop import run_closed_loop
    from tecctl.control.mpc import DEFAULT_BLOCKS
    from tecctl.control.registry import ControllerResources
    from tecctl.plant.params import PRESETS
    from tecctl_drivers.sim import SimDriver

    res = ControllerResources(surrogates={"arxk": arxk_model}, greybox=PRESETS["paper"],
                              dt=period)
    hybrid = build_controller("arxk+pid", res)
    assert hybrid.history.k * period == pytest.approx(arxk_model.lag_s)  # type: ignore[attr-defined]
    mpc = build_controller("mpc", res)
    assert mpc.dt == period  # type: ignore[attr-defined]
    assert np.allclose(mpc.h, np.asarray(DEFAULT_BLOCKS) * period)  # type: ignore[attr-defined]
    step = Scenario("p", "+0.5 K", 2.0, 25.0, [(0.0, 25.0), (0.5, 25.5)], [])
    with SimDriver(preset="four-node", module="SN5001") as drv:
        out = run_closed_loop(drv, hybrid, step, dt=period, preroll_s=0.0)
    n = round(2.0 / period)
    assert len(out.t) == n and out.period_s == period
    assert hybrid.t == pytest.approx(n * period)  # type: ignore[attr-defined]


def test_control_builds_its_controllers_at_the_period_it_chose(tmp_path: Path) -> None:
    """``tecctl control --period 0.05`` (the API behind it): the resources every controller is
    built from carry the run's period, the run and its log are at it, and the fixed 10 ms gains
    are warned about."""
    from tecctl import api

    said: list[str] = []
    summary = api.control("sim", "pid", "step", period="0.05", preroll=0.0,
                          log=tmp_path / "log", record=None, say=said.append)
    assert summary.resources.dt == 0.05
    assert summary.rows["pid"]["period_ms"] == 50.0
    assert any("not the 10 ms the default gains were designed for" in s for s in said), said
