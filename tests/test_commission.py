"""Issue 17: commissioning (``tecctl check``, run first on a board by excite/tune/control), the
polarity flip at the driver edge, the runaway watch of every driver, the laser-safe window.

Boards are the emulators on a virtual clock (:mod:`virtual_boards`): no sockets, no sleeps."""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner, Result
from virtual_boards import Rig, make_rig

from tecctl.cli import app
from tecctl.clock import VirtualClock
from tecctl.commission import commission
from tecctl.driver import DEFAULT_TC_MAX_C, Limits
from tecctl.errors import EXIT_CHECK_FAILED, LimitTrip
from tecctl.safety import RunawayGuard, RunawayLimits
from tecctl_drivers.sim import SimDriver

SCENARIO = """\
name = "check-step"
description = "commissioning test: +1 K at 1 s"
duration = {duration}
initial_tc = {start}
setpoints = [[0.0, {start}], [1.0, {end}]]
"""


class Truth:
    """Every true cold-side temperature the emulated module passes through."""

    def __init__(self, rig: Rig) -> None:
        self.plant = rig.plant
        self.start = self.now()
        self.seen = [self.start]
        orig = rig.plant.sim.advance

        def advance(now: float, current: float) -> None:
            orig(now, current)
            self.seen.append(self.now())

        rig.plant.sim.advance = advance  # type: ignore[method-assign]

    def now(self) -> float:
        return float(self.plant.sim.truth(0.0)["tc"])

    @property
    def excursion(self) -> float:
        return max(abs(t - self.start) for t in self.seen)

    @property
    def peak(self) -> float:
        return max(self.seen)


@contextmanager
def board(monkeypatch: pytest.MonkeyPatch, **kw: Any) -> Iterator[tuple[Rig, Truth]]:
    rig = make_rig("mecom", **kw)
    rig.drive_the_cli(monkeypatch)
    try:
        yield rig, Truth(rig)
    finally:
        rig.close()


def invoke(*args: str) -> Result:
    return CliRunner().invoke(app, list(args))


def control(rig: Rig, tmp: Path, *extra: str, start: float = 25.7, step: float = 1.0,
            duration: float = 8.0) -> Result:
    (tmp / "s.toml").write_text(SCENARIO.format(duration=duration, start=start,
                                                end=start + step))
    # costed as a fast line (the scripted link is instant): the paper PID runs at its 10 ms
    # design period, as these polarity checks assume (`--period auto` would choose 50 ms at
    # the default 57600 baud, where the paper gains overshoot)
    return invoke("control", "-c", "pid", "--driver", "mecom", *rig.cli_options, "--baud=460800",
                  "-s",
                  str(tmp / "s.toml"), "--preroll", "2", "--log", str(tmp / "log"), "--force",
                  "--json", *extra)


def test_check_passes_on_sim() -> None:
    r = invoke("check", "--json")
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert out["ok"] and out["polarity"] == "normal" and out["driver"] == "sim"
    names = [i["name"] for i in out["items"]]
    assert names == ["reading rate", "sensor noise", "reading", "current, output off",
                     "current readback", "polarity"]
    assert out["duration_s"] < 2.0 and out["excursion_k"] < 0.2


@pytest.mark.parametrize("start", [15.0, 40.0])
def test_reversed_board_is_stopped_by_the_check_before_it_moves_1k(
        monkeypatch: pytest.MonkeyPatch, start: float) -> None:
    with board(monkeypatch, leads="reversed", initial_tc=start, module="SN0007") as (rig, truth):
        r = invoke("check", "--driver", "mecom", *rig.cli_options)
        assert r.exit_code == EXIT_CHECK_FAILED, r.output
        line = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
        assert len(line) == 1 and "swap them, or pass --polarity reversed" in line[0]
        assert "Traceback" not in r.output
        assert truth.excursion < 1.0 and abs(truth.start - start) < 0.05
        assert not rig.output_live()


def test_normal_board_passes_and_reversed_one_passes_with_polarity_reversed(
        monkeypatch: pytest.MonkeyPatch) -> None:
    with board(monkeypatch, module="SN0003") as (rig, _):
        r = invoke("check", "--driver", "mecom", *rig.cli_options, "--json")
        assert r.exit_code == 0, r.output
        assert json.loads(r.stdout)["polarity"] == "normal"
    with board(monkeypatch, leads="reversed", module="SN0003") as (rig, _):
        r = invoke("check", "--driver", "mecom", *rig.cli_options, "--polarity", "reversed",
                   "--json")
        assert r.exit_code == 0, r.output
        res = json.loads(r.stdout)
        assert res["ok"] and res["configured_polarity"] == "reversed"
        # the readback is in tecctl's sign too: the board drove -0.3 A for the +0.3 A pulse
        assert any(i["name"] == "current readback" and i["value"].startswith("+0.300")
                   for i in res["items"])


def test_control_on_a_reversed_board_stops_before_driving(monkeypatch: pytest.MonkeyPatch,
                                                          tmp_path: Path) -> None:
    """The implicit check of ``control``: exit 9 before the pre-roll (the issue's 33 -> 85 °C)."""
    with board(monkeypatch, leads="reversed", initial_tc=33.0) as (rig, truth):
        r = control(rig, tmp_path, start=33.0)
        assert r.exit_code == EXIT_CHECK_FAILED, r.output
        assert "--polarity reversed" in r.output and "Traceback" not in r.output
        assert truth.excursion < 1.0 and not rig.output_live()


def test_polarity_reversed_runs_the_reversed_board_correctly(monkeypatch: pytest.MonkeyPatch,
                                                             tmp_path: Path) -> None:
    with board(monkeypatch, leads="reversed") as (rig, truth):
        r = control(rig, tmp_path, "--polarity", "reversed")
        assert r.exit_code == 0, r.output
        row = json.loads(r.stdout)["controllers"]["pid"]
        assert row["status"] == "ok"
        # the paper PID on the paper plant: the 1 K step is on its way, without overshoot
        # (the same run as on a normally wired board, below)
        assert abs(truth.now() - 26.7) < 0.3 and truth.peak < 26.8
        assert not rig.output_live()
        log = (tmp_path / "log" / "samples.csv").read_text().splitlines()
        header = log[0].split(",")
        cur = [float(ln.split(",")[header.index("i_set_a")]) for ln in log[1:]]
        assert max(cur) > 1.0  # heating in tecctl's sign: + heats, whatever the wiring
    with board(monkeypatch) as (rig, normal):
        r = control(rig, tmp_path)
        assert r.exit_code == 0, r.output
        assert abs(normal.now() - truth.now()) < 0.05


def test_runaway_on_a_reversed_board_without_the_check(monkeypatch: pytest.MonkeyPatch,
                                                       tmp_path: Path) -> None:
    """``--no-check`` on reversed leads: the runaway watch stops the pre-roll (exit 4, output
    off, the log says why) long before the window."""
    with board(monkeypatch, leads="reversed", initial_tc=33.0) as (rig, truth):
        r = control(rig, tmp_path, "--no-check", start=33.0)
        assert r.exit_code == 4, r.output
        assert "runaway" in r.output and "Traceback" not in r.output
        assert not rig.output_live()
        assert truth.peak < DEFAULT_TC_MAX_C - 20.0 and truth.excursion < 7.0


def test_runaway_on_a_frozen_sensor(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """The sensor comes off the module mid-run (reads a constant): the loop saturates toward the
    setpoint with no response, the watch stops it (exit 4, output off, log kept)."""
    with board(monkeypatch, faults=["frozen@2s"]) as (rig, truth):
        r = control(rig, tmp_path, start=25.7, step=2.0, duration=20.0)
        assert r.exit_code == 4, r.output
        assert "runaway" in r.output and "toward the" in r.output
        assert not rig.output_live()
        meta = json.loads((tmp_path / "log" / "meta.json").read_text())
        assert not meta["complete"] and "runaway" in meta["end_reason"]
        assert meta["n_samples"] > 100  # the samples before the stop are kept
        assert truth.peak < DEFAULT_TC_MAX_C


def test_polarity_flips_at_the_driver_edge() -> None:
    with SimDriver(polarity="reversed") as d:
        d.enable_output()
        assert d.set_current(0.4) == 0.4
        assert d.applied_current() == pytest.approx(-0.4)  # through the module
        assert d.read().current == pytest.approx(0.4)  # the readback in tecctl's sign
    with pytest.raises(ValueError, match="polarity"):
        SimDriver(polarity="sideways")


def test_guard_rules() -> None:
    lim = RunawayLimits()
    g = RunawayGuard(1.5, lim)
    # healthy: pinned heating, the cold side rises
    assert all(g.observe(0.01 * k, 25.0 + 0.01 * k, 1.5, 27.0) is None for k in range(500))
    g.reset()
    # against: pinned heating, the cold side falls 0.6 K/s; trips once half a second has shown it
    why = [g.observe(0.01 * k, 25.0 - 0.6 * 0.01 * k, 1.5, None) for k in range(300)]
    k_trip = next(k for k, w in enumerate(why) if w is not None)
    assert 50 <= k_trip <= 51 and "other way" in str(why[k_trip])
    g.reset()
    # a constant reading with the current pinned toward the setpoint: trips at stall_s ...
    why = [g.observe(0.01 * k, 25.0, 1.5, 27.0) for k in range(400)]
    k_trip = next(k for k, w in enumerate(why) if w is not None)
    assert round(k_trip * 0.01, 2) == lim.stall_s and "toward the" in str(why[k_trip])
    g.reset()
    # ... but not in a sweep (no setpoint: a held current at steady state is no fault)
    assert all(g.observe(0.01 * k, 25.0, 1.5, None) is None for k in range(600))
    g.reset()
    # not saturated: no rule but the rate's
    assert all(g.observe(0.01 * k, 25.0 - 0.01 * k, 1.4, 27.0) is None for k in range(600))
    g.reset()
    # a jump: 20 K in 0.1 s
    assert g.observe(0.0, 25.0, 0.0, None) is None
    assert "K/s" in str(g.observe(0.1, 45.0, 0.0, None))


def test_guard_trips_through_the_driver_and_disables_the_output() -> None:
    """A sim whose command the driver flips (--polarity reversed on a normal module): the
    loop's current pushes one way, the module goes the other; the driver trips (LimitTrip)."""
    clock = VirtualClock()
    with SimDriver(polarity="reversed", clock=clock) as d:
        d.settle_at(25.0)
        d.enable_output()
        with pytest.raises(LimitTrip, match="runaway"):
            for k in range(1, 500):
                d.set_current(1.5)
                clock.sleep_until(0.01 * k)
                d.read()
        assert not d.output_enabled and d.applied_current() == 0.0


def test_laser_safe_default_window() -> None:
    assert Limits().tc_max_c == DEFAULT_TC_MAX_C == 75.0
    for cmd in ("excite", "control", "tune", "check", "accept"):
        r = invoke(cmd, "--help")
        assert "default 75" in r.output, cmd


def test_commission_on_a_frozen_sensor_finds_no_response() -> None:
    rig = make_rig("mecom", faults=["frozen@1"])
    try:
        with rig.driver() as d:
            res = commission(d)
        assert not res.ok and res.polarity == "unknown"
        assert "does not see this module" in res.failure()
    finally:
        rig.close()


def test_accept_on_a_reversed_board_stops_before_its_closed_loop(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """``accept --driver``: the closed-loop check drives the module, so the commissioning check
    runs first (exit 9, output off, the cold side never moved 1 K), as for control and tune."""
    r = invoke("excite", "--profile", "quick", "--out", str(tmp_path / "sweep"), "--json")
    assert r.exit_code == 0, r.output
    (tmp_path / "spec.toml").write_text('name = "loop-only"\n[closed_loop]\ncontroller = "pid"\n'
                                        'scenario = "step"\nmax_settling_s = 30.0\n')
    with board(monkeypatch, leads="reversed", initial_tc=33.0) as (rig, truth):
        r = invoke("accept", str(tmp_path / "sweep"), "--accept", str(tmp_path / "spec.toml"),
                   "--driver", "mecom", *rig.cli_options)
        assert r.exit_code == EXIT_CHECK_FAILED, r.output
        assert "--polarity reversed" in r.output and "Traceback" not in r.output
        assert truth.excursion < 1.0 and not rig.output_live()
