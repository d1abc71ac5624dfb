"""``tecctl deploy``: the board-loop parameters as expected exchanges (scripted frames), the
emulator's own PID loop and flash, and the command end to end on an emulated MeCom board on a
virtual clock (refusals, flash only on request and after a passing verify, the record, a failing
verify leaving the board off with its previous settings)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scripted_port import PEERS, BoardLink
from test_mecom import ack, open_script, req, scripted, value
from typer.testing import CliRunner, Result
from virtual_boards import Rig, rig

from tecctl.cli import app
from tecctl.clock import VirtualClock
from tecctl.control.tuning import TuneResult
from tecctl.db import CalibrationDB, deployments
from tecctl.deploy import SETTLE_MARGIN_S
from tecctl.driver import BoardLoopSettings, OnBoardLoop, on_board_loop
from tecctl.errors import DriverNotAvailable
from tecctl_drivers import mecom
from tecctl_drivers.base import Limits
from tecctl_drivers.emulators.board import PlantBoard
from tecctl_drivers.emulators.mecom_emu import MeComBoard

MODULE = "SN1001"
#: the board's own loop without the tune's prefilter overshoots a 2 K step by ~60-125 mK
#: (measured); this bound lets the rule's gains pass, the default (5 %: 100 mK) does not
LOOSE = ["--max-overshoot-mk", "200"]
SHORT = ["--hold", "8", "--preroll", "3", "--db", "none"]


def invoke(*args: str) -> Result:
    return CliRunner().invoke(app, list(args))


@pytest.fixture(scope="module")
def gains(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A verified gains file: `tecctl tune` on the simulated module (relay test, no search)."""
    out = tmp_path_factory.mktemp("gains") / "gains.json"
    r = invoke("tune", "--out", str(out), "--module", MODULE, "--no-search")
    assert r.exit_code == 0, r.output
    return out


@pytest.fixture
def board(monkeypatch: pytest.MonkeyPatch) -> Any:
    with rig("mecom", module=MODULE, initial_tc=25.0) as r:
        r.drive_the_cli(monkeypatch)
        yield r


def deploy(r: Rig, gains: Path, *extra: str) -> Result:
    return invoke("deploy", "--gains", str(gains), *r.cli_options, *extra)


def error_lines(res: Result) -> list[str]:
    return [ln for ln in res.output.splitlines() if ln.startswith("error:")]


# -- the driver's parameters, frame by frame ---------------------------------------------------
def test_board_loop_parameters_are_the_expected_frames() -> None:
    seq = 0x15AA + 7
    f = mecom.encode_float32
    sends = [f"VS07EE01{f(1.0)}", f"VS07EF01{f(6.0)}", f"VS0BC201{f(2.5)}",
             f"VS0BC301{f(0.5)}", f"VS0BC401{f(0.02)}", f"VS0BB801{f(30.0)}",
             "VS07D00100000002", "VS07DA0100000001", "VS006C0100000000"]
    pairs = open_script()
    for k, payload in enumerate(sends):
        r = req(seq + k, payload)
        pairs.append((r, ack(r)))
    n = seq + len(sends)
    pairs.append((req(n, "?VR006D01"), value(n, "00000001")))  # flash: pending
    pairs.append((req(n + 1, "?VR006D01"), value(n + 1, "00000000")))  # saved
    s, d = scripted("deploy-frames", pairs)
    assert isinstance(d, OnBoardLoop)
    d.open()
    written = d.write_board_loop(BoardLoopSettings(target_c=30.0, kp_a_per_k=2.5, ti_s=0.5,
                                                   td_s=0.02, current_limit_a=1.0,
                                                   voltage_limit_v=6.0))
    assert written["3010"] == 2.5 and written["3012"] == pytest.approx(0.02, rel=1e-7)
    d.start_board_loop()
    d.save_board_to_flash()
    d._open = False
    s.assert_done()


def test_the_ids_are_pymecoms() -> None:
    """pyMeCom's mecom/commands.py TEC_PARAMETERS (commit 12aac00): the ids deploy writes."""
    assert (mecom.INPUT_SELECTION, mecom.TARGET_OBJECT_TEMP, mecom.BOARD_KP, mecom.BOARD_TI,
            mecom.BOARD_TD, mecom.CURRENT_LIMITATION, mecom.VOLTAGE_LIMITATION,
            mecom.SAVE_TO_FLASH, mecom.FLASH_STATUS) == (2000, 3000, 3010, 3011, 3012, 2030,
                                                         2031, 108, 109)


def test_driver_refuses_a_limit_above_its_own_and_a_target_outside_the_window() -> None:
    clock = VirtualClock()
    PEERS["deploy-lim"] = BoardLink(MeComBoard(PlantBoard(clock=clock, noise=False)))
    d = mecom.MeComDriver(port="script://deploy-lim", clock=clock, limits=Limits(current_a=1.0))
    from tecctl.errors import ConfigError

    with d:
        with pytest.raises(ConfigError, match="current limit"):
            d.write_board_loop(BoardLoopSettings(25.0, 1.0, 1.0, 0.0, current_limit_a=1.5))
        with pytest.raises(ConfigError, match="outside the Tc safety window"):
            d.set_board_target(90.0)


def test_gains_convert_to_isa_form() -> None:
    s = BoardLoopSettings.from_gains(2.0, 4.0, 0.1, target_c=25.0, current_limit_a=1.5)
    assert (s.kp_a_per_k, s.ti_s, s.td_s) == (2.0, 0.5, pytest.approx(0.05))
    with pytest.raises(ValueError, match="Kp > 0"):
        BoardLoopSettings.from_gains(0.0, 1.0, 0.0, target_c=25.0, current_limit_a=1.5)


# -- the emulator's own loop and flash ---------------------------------------------------------
def test_emulated_board_loop_holds_its_target_and_a_reset_reloads_flash() -> None:
    clock = VirtualClock()
    plant = PlantBoard(module=MODULE, clock=clock, noise=False, initial_tc=25.0)
    emu = MeComBoard(plant)
    emu.store.update({3010: 2.0, 3011: 0.5, 3012: 0.0, 3000: 27.0, 2000: 2, 2010: 1})
    emu._apply()
    for _ in range(1000):  # 10 s with the host silent: no watchdog on the board's own loop
        clock.advance(0.01)
        emu.tick()
    assert plant.output_on and plant.watchdog_trips == 0
    assert abs(plant.cold_side() - 27.0) < 0.005
    emu.feed(req(1, mecom.set_payload(108, mecom.encode_int32(0))))
    assert emu.flash_writes == 1 and emu.flash[3010] == 2.0
    emu.store[3010] = 9.0  # RAM only: a reset brings back the saved value
    emu.feed(req(2, "RS"))
    assert emu.store[3010] == 2.0 and plant.output_on
    fresh = MeComBoard(PlantBoard(clock=clock, noise=False))
    fresh.store[3010] = 9.0
    fresh.feed(req(3, "RS"))  # nothing saved: the factory values
    assert fresh.store[3010] == fresh.factory[3010] and not fresh.board.output_on


# -- the command -------------------------------------------------------------------------------
@pytest.mark.parametrize("driver", ["sim", "ascii", "can"])
def test_deploy_refuses_drivers_without_a_board_loop(gains: Path, driver: str) -> None:
    r = invoke("deploy", "--gains", str(gains), "--driver", driver, "--db", "none")
    assert r.exit_code == 3
    assert len(error_lines(r)) == 1 and "cannot run a loop on its board" in r.output
    with pytest.raises(DriverNotAvailable):
        from tecctl_drivers.sim import SimDriver

        on_board_loop(SimDriver)


def test_deploy_refuses_unverified_gains(gains: Path, tmp_path: Path, board: Rig) -> None:
    raw = json.loads(gains.read_text())
    raw["verification"] = None
    bad = tmp_path / "unverified.json"
    bad.write_text(json.dumps(raw))
    r = deploy(board, bad, *SHORT)
    assert r.exit_code == 2 and len(error_lines(r)) == 1
    assert "no passing closed-loop check" in r.output
    assert board.board.requests == 0  # refused before the board was touched


def test_passing_deploy_without_flash_saves_nothing_and_leaves_the_output_off(
        gains: Path, board: Rig) -> None:
    r = deploy(board, gains, *SHORT, *LOOSE, "--no-board-search")
    assert r.exit_code == 0, r.output
    assert "PASS" in r.output and "not saved to flash" in r.output
    emu = board.board
    assert emu.flash_writes == 0 and not board.output_live()
    tuned = TuneResult.load(gains)
    assert emu.store[3010] == pytest.approx(tuned.kp, rel=1e-6)  # the gains stay in RAM
    assert emu.store[3011] == pytest.approx(tuned.kp / tuned.ki, rel=1e-6)
    assert emu.store[2000] == 2  # its own controller stays selected


def test_flash_and_leave_running_after_a_pass_survive_a_reset(gains: Path, board: Rig) -> None:
    r = deploy(board, gains, *SHORT, *LOOSE, "--flash", "--leave-running", "--target", "30")
    assert r.exit_code == 0, r.output
    emu, plant = board.board, board.plant
    assert emu.flash_writes == 1 and plant.output_on
    assert emu.flash[3000] == 30.0 and emu.flash[2000] == 2 and emu.flash[2010] == 1
    board.settle(20.0)  # the host is gone: the board holds its target on its own
    assert plant.watchdog_trips == 0 and abs(plant.cold_side() - 30.0) < 0.01
    emu.feed(req(9, "RS"))  # a reboot: the saved loop runs again
    board.settle(5.0)
    assert plant.output_on and abs(plant.cold_side() - 30.0) < 0.01


def test_failing_verify_leaves_the_board_off_with_its_settings_back_and_no_flash(
        gains: Path, board: Rig) -> None:
    emu = board.board
    before = {k: emu.store[k] for k in (3000, 3010, 3011, 3012, 2031)}
    r = deploy(board, gains, *SHORT, "--flash", "--max-overshoot-mk", "1", "--board-evals", "3")
    assert r.exit_code == 5 and len(error_lines(r)) == 1
    assert "failed its verify" in r.output and "overshoot" in r.output
    assert emu.flash_writes == 0 and not board.output_live()
    assert {k: emu.store[k] for k in before} == before


def test_the_record_stores_what_was_written(gains: Path, board: Rig, tmp_path: Path) -> None:
    dbp = tmp_path / "rec.db"
    r = deploy(board, gains, "--hold", "8", "--preroll", "3", *LOOSE, "--db", str(dbp),
               "--module", MODULE, "--voltage-limit", "5", "--no-board-search")
    assert r.exit_code == 0, r.output
    r = deploy(board, gains, "--hold", "8", "--preroll", "3", "--max-overshoot-mk", "1",
               "--db", str(dbp), "--module", MODULE, "--board-evals", "2")
    assert r.exit_code == 5
    with CalibrationDB(dbp) as db:
        ok, failed = deployments(db, MODULE)
    emu = board.board
    tuned = TuneResult.load(gains)
    assert ok["passed"] and ok["status"] == "ok" and not ok["flashed"]
    assert ok["written"]["3010"] == pytest.approx(tuned.kp, rel=1e-6)
    assert ok["written"]["2031"] == 5.0 and ok["read_back"]["voltage_limit_v"] == 5.0
    assert ok["board"]["identification"].startswith("TEC-1091")
    assert np.isfinite(ok["verify"]["metrics"]["settling_worst_s"])
    assert not failed["passed"] and failed["status"] == "failed"
    assert failed["verify"]["restored_previous"] and "overshoot" in failed["error"]
    assert emu.store[2031] == 5.0  # the first deploy's limit, put back after the second failed


def test_reversed_polarity_is_refused(gains: Path, board: Rig) -> None:
    r = deploy(board, gains, *SHORT, "--polarity", "reversed")
    assert r.exit_code == 2 and "swap the module's leads" in r.output
    assert board.board.requests == 0


# -- the board's setpoint ramp (issue 17 item 4 follow-up) -------------------------------------
def test_the_ramp_ids_are_pymecoms() -> None:
    """pyMeCom's mecom/commands.py TEC_PARAMETERS (commit 12aac00): 3002 "Proximity Width",
    3003 "Coarse Temp Ramp" (no units there; K and K/s are mecom.md's)."""
    assert (mecom.PROXIMITY_WIDTH, mecom.COARSE_TEMP_RAMP) == (3002, 3003)


def test_ramp_is_written_before_the_target_and_read_back_frame_by_frame() -> None:
    seq = 0x15AA + 7
    f = mecom.encode_float32
    sends = [f"VS07EE01{f(1.0)}", f"VS0BC201{f(2.5)}", f"VS0BC301{f(0.5)}",
             f"VS0BC401{f(0.0)}", f"VS0BBB01{f(6.5)}", f"VS0BB801{f(30.0)}"]
    pairs = open_script()
    for k, payload in enumerate(sends):
        r = req(seq + k, payload)
        pairs.append((r, ack(r)))
    n = seq + len(sends)
    reads = [("0BB8", f(30.0)), ("0BC2", f(2.5)), ("0BC3", f(0.5)), ("0BC4", f(0.0)),
             ("07EE", f(1.0)), ("07EF", f(8.0))]
    for rounds, ramp_reply in ((0, value(n + 6, f(6.5))), (1, value(n + 13, "+05"))):
        base = n + 7 * rounds
        for k, (pid, hex8) in enumerate(reads):
            pairs.append((req(base + k, f"?VR{pid}01"), value(base + k, hex8)))
        pairs.append((req(base + 6, "?VR0BBB01"), ramp_reply))
    s, d = scripted("deploy-ramp-frames", pairs)
    d.open()
    written = d.write_board_loop(BoardLoopSettings(30.0, 2.5, 0.5, 0.0, current_limit_a=1.0,
                                                   ramp_k_per_s=6.5))
    assert list(written) == ["2030", "3010", "3011", "3012", "3003", "3000"]
    assert d.read_board_loop().ramp_k_per_s == 6.5
    assert d.read_board_loop().ramp_k_per_s is None  # error 5: a firmware without the ramp
    d._open = False
    s.assert_done()


def _emulated_loop(ramp: bool) -> tuple[VirtualClock, PlantBoard, MeComBoard]:
    clock = VirtualClock()
    plant = PlantBoard(module=MODULE, clock=clock, noise=False, initial_tc=25.0)
    emu = MeComBoard(plant, ramp=ramp)
    emu.store.update({3010: 2.0, 3011: 0.5, 3012: 0.0, 2000: 2, 2010: 1})
    if ramp:
        emu.store[3003] = 2.0
    emu._apply()
    for _ in range(100):  # 1 s holding 25 °C
        clock.advance(0.01)
        emu.tick()
    emu.feed(req(1, mecom.set_payload(3000, mecom.encode_float32(27.0))))
    return clock, plant, emu


def test_emulated_board_ramps_its_target_at_coarse_temp_ramp() -> None:
    clock, _plant, emu = _emulated_loop(ramp=True)
    ramped = []
    for _ in range(150):  # 1.5 s: the ramp takes 1 s at 2 K/s
        clock.advance(0.01)
        emu.tick()
        ramped.append(emu.ramped_target())
    assert ramped[49] == pytest.approx(26.0, abs=0.021)  # 0.5 s in: halfway
    assert max(ramped) == 27.0 and ramped.index(27.0) in range(98, 102)
    assert np.all(np.diff(ramped) <= 2.0 * 0.01 + 1e-9)  # never faster than the ramp
    (out,) = emu.feed(req(2, mecom.read_payload(1011)))  # Ramp Object Temperature
    assert mecom.decode_float32(out.data[7:15].decode()) == 27.0
    emu.store[2010] = 0
    emu._apply()
    assert emu.ramped_target() == 27.0  # loop off: the set target


def test_emulated_board_without_the_ramp_steps_and_answers_error_5() -> None:
    clock, _plant, emu = _emulated_loop(ramp=False)
    clock.advance(0.02)
    emu.tick()
    assert emu.ramped_target() == 27.0
    (out,) = emu.feed(req(3, mecom.set_payload(3003, mecom.encode_float32(2.0))))
    assert out.data[7:10] == b"+05"


def test_ramp_rule_matches_the_prefilters_mean_lag(gains: Path) -> None:
    """The weighted prefilter r_w = b r + (1 - b) r/(Tr s + 1) lags a step Δ by the area
    ∫(Δ - r_w) dt, integrated here numerically; the ramp at the rule's rate lags it by Δ²/(2R)."""
    import dataclasses

    from tecctl.deploy import ramp_for

    tuned = TuneResult.load(gains)
    for b, tr, step in ((0.0, None, 2.0), (0.4, 0.3, -1.5), (1.0, 0.2, 2.0)):
        g = dataclasses.replace(tuned, setpoint_weight=b, prefilter_s=tr)
        rate = ramp_for(g, step)
        if b == 1.0:
            assert rate is None  # no prefilter: nothing to stand in for
            continue
        assert rate is not None
        t_r = tr if tr is not None else tuned.kp / tuned.ki
        t = np.linspace(0.0, 40 * t_r, 400_001)
        lag = abs(step) * (1 - b) * np.exp(-t / t_r)
        area = float(np.sum((lag[1:] + lag[:-1]) / 2 * np.diff(t)))
        assert step ** 2 / (2 * rate) == pytest.approx(area, rel=1e-4)


def test_deploy_passes_at_the_default_limits_with_the_ramp(gains: Path, board: Rig,
                                                            tmp_path: Path) -> None:
    """Without --max-overshoot-mk nor the board search: the rule's ramp, slowed after
    overshoots, passes; the board keeps the rate that passed, and the record holds every try."""
    dbp = tmp_path / "rec.db"
    r = deploy(board, gains, "--hold", "8", "--preroll", "3", "--db", str(dbp), "--module",
               MODULE, "--no-board-search")
    assert r.exit_code == 0, r.output
    assert "PASS" in r.output and "setpoint ramp:" in r.output
    with CalibrationDB(dbp) as db:
        (row,) = deployments(db, MODULE)
    tries = row["verify"]["trials"]
    kp = TuneResult.load(gains).kp
    assert all(t["kp_a_per_k"] == pytest.approx(kp) for t in tries)  # the file's gains
    assert tries[-1]["failures"] == [] and all("overshoot" in t["failures"][0]
                                               for t in tries[:-1])
    rates = [t["ramp_k_per_s"] for t in tries]
    assert rates == sorted(rates, reverse=True)  # fastest first
    assert board.board.store[3003] == pytest.approx(rates[-1], rel=1e-6)
    assert row["written"]["3003"] == pytest.approx(rates[-1], rel=1e-6)


def test_a_given_ramp_is_tried_alone_and_a_failure_restores_the_old_ramp(
        gains: Path, board: Rig) -> None:
    emu = board.board
    old = emu.store[3003]
    r = deploy(board, gains, *SHORT, "--ramp", "40", "--max-overshoot-mk", "1", "--json",
               "--board-evals", "3")
    assert r.exit_code == 5
    out = json.loads(r.stdout)
    assert [t["ramp_k_per_s"] for t in out["trials"]] == [40.0] * 3  # the gains searched at it
    assert emu.store[3003] == old and not board.output_live()


def test_a_board_without_the_ramp_is_verified_without_and_says_so(
        gains: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    with rig("mecom", module=MODULE, initial_tc=25.0) as r:
        PEERS[r.name] = BoardLink(MeComBoard(r.plant, ramp=False))
        r.board = PEERS[r.name].board
        r.drive_the_cli(monkeypatch)
        res = deploy(r, gains, *SHORT, "--json")  # the default criteria: the search passes
        assert res.exit_code == 0, res.output
        out = json.loads(res.stdout)
        assert out["ramp_k_per_s"] is None and out["trials"][out["search"]["chosen"]]["passed"]
        assert all(t["ramp_k_per_s"] is None for t in out["trials"])
        assert r.board.store[3010] == pytest.approx(out["read_back"]["kp_a_per_k"])
        assert any("this board has none" in d for d in out["dropped"])
        assert "3003" not in out["written"]


# -- an error on the way: recorded, output off, the old settings back --------------------------
@pytest.mark.parametrize(("fault", "what"), [("disconnect@6s", "lost"),
                                              ("range@6s", "outside the window")])
def test_a_deploy_that_dies_is_recorded_with_output_off_and_old_settings_back(
        gains: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, fault: str,
        what: str) -> None:
    """A link lost (the port is opened again to put the board back) or a safety trip (the
    sensor reads 120 °C) in the middle of the verify step."""
    with rig("mecom", module=MODULE, initial_tc=25.0, faults=[fault]) as r:
        r.drive_the_cli(monkeypatch)
        emu = r.board
        dbp = tmp_path / "rec.db"
        r1 = deploy(r, gains, "--hold", "8", "--preroll", "3", "--no-check", "--db", str(dbp),
                    "--module", MODULE, "--flash")
        before = {k: emu.store[k] for k in (3000, 3003, 3010, 3011, 3012, 2031)}
        assert r1.exit_code not in (0, 5) and len(error_lines(r1)) == 1, r1.output
        assert what in error_lines(r1)[0]
        assert not r.output_live() and emu.flash_writes == 0
        assert {k: emu.store[k] for k in before} == {3000: 25.0, 3003: 1.0, 3010: 1.0,
                                                     3011: 30.0, 3012: 0.0, 2031: 8.0}
        with CalibrationDB(dbp) as db:
            (row,) = deployments(db, MODULE)
        assert row["status"] == "error" and not row["passed"] and what in row["error"]
        assert row["verify"]["restored_previous"]
        assert row["verify"]["reconnected"] == (what == "lost")
        assert row["written"]["3010"] == pytest.approx(TuneResult.load(gains).kp, rel=1e-6)


def test_a_first_version_deployments_table_takes_error_rows(tmp_path: Path) -> None:
    """The table as it first landed checked status IN ('ok', 'failed'): its rows move to the
    widened table, ids kept, the first time an error row is recorded."""
    import sqlite3

    from tecctl.db import DEPLOYMENTS_SQL, record_deployment

    dbp = tmp_path / "old.db"
    kw: dict[str, Any] = dict(serial=MODULE, board={}, gains_path=None, gains_sha256=None,
                              written={"3010": 2.0}, read_back={}, verify={}, flashed=False,
                              left_running=False)
    with CalibrationDB(dbp) as db:
        record_deployment(db, passed=True, **kw)  # creates the table; then make it the old one
    con = sqlite3.connect(dbp)
    con.execute("DROP TABLE deployments")
    con.execute(DEPLOYMENTS_SQL.replace(", 'error'", ""))
    con.commit()
    con.close()
    with CalibrationDB(dbp) as db:
        record_deployment(db, passed=True, **kw)
        record_deployment(db, passed=False, status="error", error="link lost", **kw)
        rows = deployments(db, MODULE)
    assert [(r["id"], r["status"]) for r in rows] == [(1, "ok"), (2, "error")]
    assert rows[1]["error"] == "link lost" and rows[0]["written"] == {"3010": 2.0}


# -- the board search: gains for the board's own loop ------------------------------------------
def test_board_search_keeps_the_fastest_passing_trial_and_records_every_one(
        gains: Path, board: Rig, tmp_path: Path) -> None:
    """At the default criteria the file's gains overshoot on the board's plain PID at the
    fastest ramp; the search steps them, keeps the pass that settles soonest, writes it back
    (it need not be the last trial run) and records every trial."""
    dbp = tmp_path / "rec.db"
    r = deploy(board, gains, "--hold", "8", "--preroll", "3", "--db", str(dbp), "--module",
               MODULE, "--json", "--board-evals", "8")
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    trials, chosen = out["trials"], out["search"]["chosen"]
    tuned = TuneResult.load(gains)
    assert trials[0]["kp_a_per_k"] == pytest.approx(tuned.kp) and not trials[0]["passed"]
    assert 1 < len(trials) <= 8 and out["search"]["evals_used"] == len(trials)
    passing = [t for t in trials if t["passed"]]
    kept = trials[chosen]
    assert kept["passed"] and kept["metrics"]["settling_worst_s"] <= min(
        t["metrics"]["settling_worst_s"] for t in passing) + SETTLE_MARGIN_S
    assert out["metrics"]["settling_worst_s"] == kept["metrics"]["settling_worst_s"]
    emu = board.board
    for pid, key in ((3010, "kp_a_per_k"), (3011, "ti_s"), (3012, "td_s"),
                     (3003, "ramp_k_per_s")):
        assert emu.store[pid] == pytest.approx(kept[key], rel=1e-6)
    with CalibrationDB(dbp) as db:
        (row,) = deployments(db, MODULE)
    recorded = row["verify"]["trials"]  # full precision (the --json: 7 significant digits)
    assert row["passed"] and [t["passed"] for t in recorded] == [t["passed"] for t in trials]
    assert [t["kp_a_per_k"] for t in recorded] == pytest.approx(
        [t["kp_a_per_k"] for t in trials], rel=1e-6)
    assert row["written"]["3010"] == pytest.approx(kept["kp_a_per_k"], rel=1e-6)


def test_board_search_flashes_only_the_passing_trial_it_kept(gains: Path, board: Rig) -> None:
    """Trials after the kept one fail or settle later: the flash holds the kept one."""
    r = deploy(board, gains, *SHORT, "--json", "--flash")
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    trials, chosen = out["trials"], out["search"]["chosen"]
    assert trials[chosen]["passed"] and chosen < len(trials) - 1
    emu = board.board
    assert emu.flash_writes == 1
    assert emu.flash[3010] == pytest.approx(trials[chosen]["kp_a_per_k"], rel=1e-6)
    assert emu.flash[3011] == pytest.approx(trials[chosen]["ti_s"], rel=1e-6)


def test_board_search_stays_in_its_budget_and_never_flashes_a_failure(
        gains: Path, board: Rig) -> None:
    emu = board.board
    before = {k: emu.store[k] for k in (3000, 3003, 3010, 3011, 3012)}
    r = deploy(board, gains, *SHORT, "--json", "--flash", "--board-evals", "4",
               "--max-overshoot-mk", "5")
    assert r.exit_code == 5
    out = json.loads(r.stdout)
    assert len(out["trials"]) == 4 and not any(t["passed"] for t in out["trials"])
    assert len({(t["kp_a_per_k"], t["ti_s"], t["td_s"]) for t in out["trials"]}) == 4
    assert emu.flash_writes == 0 and not board.output_live()
    assert {k: emu.store[k] for k in before} == before
    r = deploy(board, gains, *SHORT, "--board-evals", "0")
    assert r.exit_code == 2 and len(error_lines(r)) == 1


def test_the_verify_steps_report_their_progress(gains: Path, board: Rig) -> None:
    """Each verify step is over a minute of board time at the defaults: deploy reports through
    it (what `tecctl deploy` draws on a terminal), rising, within the budget's share."""
    from tecctl.deploy import deploy_to_board, plan_deploy

    plan = plan_deploy(TuneResult.load(gains), "rule", 25.0)
    seen: list[tuple[str, float]] = []
    with board.driver() as drv:
        res = deploy_to_board(drv, plan, hold_s=8.0, preroll_s=3.0, board_search=False,
                              board_evals=2, progress=lambda s, f: seen.append((s, f)))
    fractions = [f for _, f in seen]
    assert len(res.tries) >= 1 and len(fractions) >= 19 * len(res.tries)  # once a board second
    assert fractions == sorted(fractions) and fractions[0] >= 0.0 and fractions[-1] <= 1.0
    assert fractions[-1] > 0.9 * len(res.tries) / 2  # each step's share of the two reached
    assert {s for s, _ in seen} == {"verify steps on the board's loop (at most 2)"}
    assert not board.plant.output_on  # and the output off after, as ever
