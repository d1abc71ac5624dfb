"""The driver layer: one contract every built-in driver honours, the sim driver, and the registry.

The contract suite runs over ``BENCHES``: the simulator, and the MeCom, ASCII and CAN drivers each
against its board emulator (:mod:`virtual_boards`: MeCom and ASCII behind a ``script://`` pyserial
port, CAN on a python-can virtual bus), all on one virtual clock — no sockets, threads or sleeps.
A :class:`Bench` asks the *board* (the emulated output stage, or the simulated plant) what it is
doing, beyond the host's bookkeeping: whether its output is live, the limit written into it, the
current it was commanded and the current it drives.
"""

from __future__ import annotations

import json
import math
import sys
import textwrap
from collections.abc import Callable, Iterator
from importlib.metadata import EntryPoint
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner
from virtual_boards import Rig, make_rig

from tecctl import driver as registry
from tecctl.clock import VirtualClock
from tecctl.errors import (
    DriverError,
    DriverNotAvailable,
    DriverOperationError,
    LimitTrip,
    TecctlError,
)
from tecctl_drivers.base import Driver, Limits, Sample
from tecctl_drivers.sim import SimDriver

#: what each link carries of a current: CAN 1 mA, ASCII 4 decimals, MeCom FLOAT32, sim exact
CURRENT_TOL = {"sim": 1e-12, "mecom": 1e-6, "ascii": 1e-4, "can": 1e-3}
SETTLE_S = 0.3  # between a command and the reading that shows it (< every board's watchdog)


class Bench:
    """A board and the driver for it; the simulator's bench reads the plant."""

    name: str
    #: the host's clock (the driver's)
    clock: VirtualClock
    #: seconds after which the board's own watchdog turns the output off (None: no link)
    watchdog_s: float | None

    def driver(self, **kw: Any) -> Driver:
        raise NotImplementedError

    def settle(self, seconds: float) -> None:
        """Let ``seconds`` pass with the host silent."""
        raise NotImplementedError

    def output_live(self) -> bool:
        """The board's output stage is on, or drives a current."""
        raise NotImplementedError

    def hw_limit(self) -> float | None:
        """The current limit in the board's own register (None: the board has none)."""
        raise NotImplementedError

    def board_command(self) -> float:
        """The current the board's output stage was last commanded."""
        raise NotImplementedError

    def actual_current(self) -> float:
        """The current the board drives."""
        raise NotImplementedError

    def weaken_stage(self) -> None:
        """From now on the board drives less than it is commanded (at most 0.3 A)."""
        raise NotImplementedError

    def fail_sensor(self) -> None:
        """The cold-side sensor fails: its readings are NaN."""
        raise NotImplementedError

    def unplug(self) -> None:
        raise NotImplementedError

    def close(self) -> None:
        pass


class SimBench(Bench):
    name = "sim"
    watchdog_s = None

    def __init__(self) -> None:
        self.clock = VirtualClock()
        self.sim: SimDriver | None = None

    def driver(self, **kw: Any) -> Driver:
        self.sim = SimDriver(preset="butterfly", module="SN0001", clock=self.clock, **kw)
        return self.sim

    def _d(self) -> SimDriver:
        assert self.sim is not None
        return self.sim

    def settle(self, seconds: float) -> None:
        self.clock.advance(seconds)

    def output_live(self) -> bool:
        return self._d()._output or self._d().applied_current() != 0.0

    def hw_limit(self) -> float | None:
        return None

    def board_command(self) -> float:
        return self._d()._command

    def actual_current(self) -> float:
        return self._d().applied_current()

    def weaken_stage(self) -> None:
        self._d().current_disturbance = -0.2  # with the 0.5 A the tests command

    def fail_sensor(self) -> None:
        d = self._d()
        d.noise_k = math.nan
        module = getattr(d, "sim", None)  # where the plant is a SimulatedModule, its noise is
        if module is not None:
            module.noise_k = math.nan

    def unplug(self) -> None:
        pytest.skip("the simulator has no link to lose")


class RigBench(Bench):
    def __init__(self, kind: str) -> None:
        self.rig: Rig = make_rig(kind)
        self.name, self.clock = kind, self.rig.clock
        self.watchdog_s = self.rig.plant.watchdog_s

    def driver(self, **kw: Any) -> Driver:
        return self.rig.driver(**kw)

    def settle(self, seconds: float) -> None:
        self.rig.settle(seconds)

    def output_live(self) -> bool:
        return self.rig.output_live()

    def hw_limit(self) -> float | None:
        return self.rig.plant.limit_a

    def board_command(self) -> float:
        return self.rig.plant.command_a

    def actual_current(self) -> float:
        return self.rig.plant.applied_current()

    def weaken_stage(self) -> None:
        self.rig.plant.hw_limit_a = 0.3

    def fail_sensor(self) -> None:
        self.rig.plant.sensor_fault = "nan"

    def unplug(self) -> None:
        self.rig.unplug()

    def close(self) -> None:
        self.rig.close()


BENCHES: dict[str, Callable[[], Bench]] = {
    "sim": SimBench,
    "mecom": lambda: RigBench("mecom"),
    "ascii": lambda: RigBench("ascii"),
    "can": lambda: RigBench("can"),
}


def test_every_builtin_driver_is_on_a_bench() -> None:
    assert set(BENCHES) == set(registry.BUILTIN_DRIVERS)


@pytest.fixture(params=list(BENCHES))
def bench(request: pytest.FixtureRequest) -> Iterator[Bench]:
    b = BENCHES[request.param]()
    try:
        yield b
    finally:
        b.close()


def _assert_off(bench: Bench, d: Driver) -> None:
    assert not d.output_enabled
    assert d.setpoint == 0.0
    assert not bench.output_live(), "the board's output was left on"


def _approx_current(bench: Bench, amps: float) -> Any:
    return pytest.approx(amps, abs=CURRENT_TOL[bench.name])


# ----------------------------------------------------------------------------------- contract
def test_bench_builds_the_registered_driver(bench: Bench) -> None:
    assert isinstance(bench.driver(), registry.get_driver_class(bench.name))


def test_normal_exit_disables_output(bench: Bench) -> None:
    d = bench.driver()
    with d as opened:
        assert opened is d and d.is_open
        d.enable_output()
        d.set_current(0.5)
        bench.settle(SETTLE_S)
        s = d.read()
        assert isinstance(s, Sample)
        assert np.isfinite(s.tc) and s.current == _approx_current(bench, 0.5)
        assert d.output_enabled and bench.output_live()
    assert not d.is_open
    _assert_off(bench, d)


@pytest.mark.parametrize("exc_type", [RuntimeError, KeyboardInterrupt])
def test_exception_and_ctrl_c_disable_output(bench: Bench, exc_type: type[BaseException]
                                             ) -> None:
    d = bench.driver()
    with pytest.raises(exc_type), d:
        d.enable_output()
        d.set_current(-0.8)
        bench.settle(SETTLE_S)
        d.read()
        assert bench.output_live()
        raise exc_type("boom")
    assert not d.is_open
    _assert_off(bench, d)


def test_reading_outside_the_tc_window_trips_and_disables_at_once(bench: Bench) -> None:
    d = bench.driver(limits=Limits(tc_min_c=-200.0, tc_max_c=-199.0))  # every reading is outside
    with pytest.raises(LimitTrip, match="outside the window"), d:
        d.enable_output()
        d.set_current(0.3)
        bench.settle(SETTLE_S)
        try:
            d.read()
        finally:
            _assert_off(bench, d)  # already off before the context exits
    _assert_off(bench, d)
    assert issubclass(LimitTrip, TecctlError)


def test_non_numeric_reading_trips_and_disables_at_once(bench: Bench) -> None:
    d = bench.driver()
    with pytest.raises(LimitTrip, match="non-numeric"), d:
        d.enable_output()
        d.set_current(0.3)
        bench.settle(SETTLE_S)
        assert math.isfinite(d.read().tc)
        bench.fail_sensor()
        bench.settle(SETTLE_S)
        try:
            d.read()
        finally:
            _assert_off(bench, d)
    _assert_off(bench, d)


@pytest.mark.parametrize("limit", [1.5, 0.4])
def test_current_is_clamped_and_the_limit_written_to_the_board(bench: Bench, limit: float
                                                               ) -> None:
    d = bench.driver(limits=Limits(current_a=limit))
    with d:
        hw = bench.hw_limit()
        assert hw is None or hw == _approx_current(bench, limit), "limit not written to the board"
        d.enable_output()
        d.set_current(0.1)
        assert bench.board_command() == _approx_current(bench, 0.1)
        d.set_current(5.0)
        assert bench.board_command() == _approx_current(bench, limit)  # what the board got
        bench.settle(SETTLE_S)
        assert bench.actual_current() == _approx_current(bench, limit)
        assert d.read().current == _approx_current(bench, limit)
        d.set_current(-5.0)
        assert bench.board_command() == _approx_current(bench, -limit)
        assert d.clamped_commands == 2
        with pytest.raises(ValueError, match="finite"):
            d.set_current(float("nan"))
        assert bench.board_command() == _approx_current(bench, -limit)  # nothing was sent


def test_read_reports_the_current_the_board_drives(bench: Bench) -> None:
    d = bench.driver()
    with d:
        d.set_current(0.5)  # commanded, but the output stage is off
        bench.settle(SETTLE_S)
        assert d.read().current == _approx_current(bench, 0.0) == bench.actual_current()
        d.enable_output()
        bench.weaken_stage()  # the board drives less than the 0.5 A commanded
        d.set_current(0.5)
        bench.settle(SETTLE_S)
        s = d.read()
        assert bench.actual_current() == pytest.approx(0.3)
        assert s.current == _approx_current(bench, 0.3)
        assert d.setpoint == 0.5


def test_closed_driver_refuses_io(bench: Bench) -> None:
    d = bench.driver()
    with pytest.raises(DriverError, match="not open"):
        d.read()
    with d:
        pass
    for call in (d.read, d.enable_output, lambda: d.set_current(0.1)):
        with pytest.raises(DriverError, match="not open"):
            call()
    d.close()  # closing twice is harmless


def test_reopen_after_close(bench: Bench) -> None:
    d = bench.driver(limits=Limits(current_a=0.7))
    with d:
        d.enable_output()
        d.set_current(0.7)
    with d:
        hw = bench.hw_limit()
        assert hw is None or hw == _approx_current(bench, 0.7)
        d.enable_output()
        d.set_current(-0.4)
        bench.settle(SETTLE_S)
        s = d.read()
        assert np.isfinite(s.tc) and s.current == _approx_current(bench, -0.4)
    _assert_off(bench, d)


def test_describe_is_json_and_names_the_driver(bench: Bench) -> None:
    d = bench.driver()
    described = [d.describe()]
    with d:
        described.append(d.describe())
    described.append(d.describe())
    for desc in described:
        assert json.loads(json.dumps(desc, allow_nan=False))["driver"] == bench.name


def test_lost_link_is_one_line_driver_error_and_the_board_watchdog_ends_it(bench: Bench
                                                                          ) -> None:
    d = bench.driver()
    with pytest.raises(DriverError) as info, d:
        d.enable_output()
        d.set_current(0.5)
        bench.settle(SETTLE_S)
        d.read()
        bench.unplug()
        d.read()
    assert not isinstance(info.value, LimitTrip)
    assert len(str(info.value).splitlines()) == 1 and str(info.value).strip(), str(info.value)
    assert not d.is_open  # close released the port despite the dead link
    assert bench.watchdog_s is not None
    bench.settle(bench.watchdog_s + 0.1)  # the host cannot reach the board; its watchdog can
    assert not bench.output_live()


@pytest.mark.parametrize("kind", ["mecom", "ascii", "can"])
def test_closed_driver_over_a_dead_link_does_not_report_its_output_enabled(kind: str) -> None:
    bench = RigBench(kind)
    try:
        d = bench.driver()
        with d:
            d.enable_output()
            bench.unplug()
        assert not d.output_enabled
    finally:
        bench.close()


# ---------------------------------------------------------------------------- base-class guards
def test_limits_and_timeout_validation() -> None:
    with pytest.raises(ValueError, match="positive"):
        Limits(current_a=0.0)
    with pytest.raises(ValueError, match="positive"):
        Limits(current_a=float("inf"))
    with pytest.raises(ValueError, match="tc_min_c < tc_max_c"):
        Limits(tc_min_c=30.0, tc_max_c=20.0)
    with pytest.raises(ValueError, match="timeout"):
        SimDriver(timeout=0.0)


class _FlakySim(SimDriver):
    """A board whose link dies: the zero-current command fails while closing."""

    fail = False

    def _set_current(self, amps: float) -> None:
        if self.fail:
            raise DriverOperationError("link lost")
        super()._set_current(amps)


def test_close_turns_the_stage_off_even_when_the_zero_command_fails() -> None:
    d = _FlakySim(preset="butterfly", clock=VirtualClock())
    d.open()
    d.enable_output()
    d.set_current(0.7)
    d.fail = True
    d.close()
    assert not d.is_open and not d.output_enabled and not d._output
    assert d.applied_current() == 0.0


def test_reported_overcurrent_trips() -> None:
    d = SimDriver(preset="butterfly", clock=VirtualClock(), limits=Limits(current_a=0.5))
    with d:
        d.enable_output()
        d.set_current(0.5)
        d.current_disturbance = 0.3  # the board reports 0.8 A against a 0.5 A limit
        with pytest.raises(LimitTrip, match="beyond"):
            d.read()
        assert not d._output


# ------------------------------------------------------------------------------------ sim driver
def _advance(d: Driver, s: float) -> None:
    clock = d.clock
    assert isinstance(clock, VirtualClock)
    clock.advance(s)


def test_sim_positive_current_heats_the_cold_side() -> None:
    readings = {}
    for amps in (0.5, -0.5):
        d = SimDriver(preset="butterfly", clock=VirtualClock(), noise_k=0.0)
        with d:
            d.start_run(25.0)
            d.enable_output()
            d.set_current(amps)
            _advance(d, 3.0)
            readings[amps] = d.read().tc
    assert readings[0.5] > 25.5 and readings[-0.5] < 24.5


def test_sim_trips_on_a_physical_overheat() -> None:
    d = SimDriver(preset="butterfly", clock=VirtualClock(), limits=Limits(tc_max_c=27.0))
    clock = d.clock
    assert isinstance(clock, VirtualClock)
    with pytest.raises(LimitTrip), d:
        d.start_run(25.0)
        d.enable_output()
        d.set_current(1.0)
        for _ in range(1000):
            clock.advance(0.1)
            d.read()
    assert clock.now() < 100.0  # it tripped, the loop did not run out
    assert not d._output and d.applied_current() == 0.0


def test_sim_time_is_virtual_and_quantised() -> None:
    d = SimDriver(preset="butterfly", clock=VirtualClock(), dt=0.01)
    with d:
        _advance(d, 1.234)
        s = d.read()
    assert s.t == pytest.approx(1.23)
    assert s.truth is not None and set(s.truth) == {"tc", "tm", "th", "q_load", "dtc_dt"}
    assert "t_sink" in s.extra


def test_sim_output_off_means_no_current() -> None:
    d = SimDriver(preset="butterfly", clock=VirtualClock())
    with d:
        d.set_current(1.0)  # commanded, but the stage is off
        _advance(d, 1.0)
        s = d.read()
        assert s.current == 0.0
        assert s.truth is not None
        assert s.truth["tc"] == pytest.approx(d.plant.state.tc)


def test_sim_start_run_pins_the_cold_side() -> None:
    d = SimDriver(preset="butterfly", clock=VirtualClock(), noise_k=0.0)
    with d:
        d.start_run(18.5)
        s = d.read()
        assert s.tc == pytest.approx(18.5)
        # the module is at rest at 18.5 °C: the steady state its holding current keeps there
        # (what a module held at the run's start temperature looks like when the profile begins)
        from tecctl.plant.threenode import holding_current

        i_hold = holding_current(d.params, 18.5)
        st = d.plant.state
        dtc, dtm, dth = d.plant._rhs(st.tc, st.tm, st.th, i_hold, d.plant.q_laser, d.plant.t_amb)
        assert max(abs(dtc), abs(dtm), abs(dth)) < 1e-7


def test_sim_noise_is_seeded_and_about_2_mk() -> None:
    def trace(seed: int, module: str) -> np.ndarray:
        d = SimDriver(preset="butterfly", module=module, seed=seed, clock=VirtualClock())
        out = []
        with d:
            for _ in range(2000):
                _advance(d, 0.01)
                s = d.read()
                assert s.truth is not None
                out.append(s.tc - s.truth["tc"])
        return np.array(out)

    a = trace(1, "SN0001")
    np.testing.assert_array_equal(a, trace(1, "SN0001"))
    assert not np.array_equal(a, trace(2, "SN0001"))
    assert not np.array_equal(a, trace(1, "SN0002"))
    assert np.std(a) == pytest.approx(0.002, rel=0.1)
    assert abs(np.mean(a)) < 0.0003


def test_sim_modules_differ() -> None:
    a = SimDriver(preset="butterfly", module="SN0001").params
    b = SimDriver(preset="butterfly", module="SN0002").params
    assert a != b


def test_sim_unknown_preset_is_a_config_error() -> None:
    with pytest.raises(TecctlError, match="unknown plant preset"):
        SimDriver(preset="nope")


def test_sim_disturbances() -> None:
    d = SimDriver(preset="butterfly", clock=VirtualClock(), noise_k=0.0)
    with d:
        d.start_run(25.0)
        d.set_heat_load(0.0)
        d.set_ambient(20.0)
        _advance(d, 30.0)
        assert d.read().tc < 24.0


# ---------------------------------------------------------------------------------- registry
def test_unknown_driver_lists_the_available_ones() -> None:
    with pytest.raises(DriverNotAvailable) as info:
        registry.get_driver_class("nope")
    msg = str(info.value)
    assert "unknown driver 'nope'" in msg
    for name in registry.BUILTIN_DRIVERS:
        assert name in msg


def test_builtin_table_points_at_the_sim_driver() -> None:
    assert registry.get_driver_class("sim") is SimDriver
    assert registry.available_drivers()["sim"][1]


FAKE_BOARD = '''
from tecctl_drivers.base import Driver, Sample


class FakeBoard(Driver):
    name = "fakeboard"
    description = "a test board"

    def __init__(self, *, port=None, **kw):
        super().__init__(**kw)
        self.port = port
        self.on = False
        self.amps = 0.0

    def _open_device(self):
        pass

    def _close_device(self):
        pass

    def _set_output(self, on):
        self.on = on

    def _set_current(self, amps):
        self.amps = amps

    def _read(self):
        return Sample(t=self.clock.now(), tc=25.0, current=self.amps if self.on else 0.0)
'''


@pytest.fixture
def plugin(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """A third-party package with a driver, announced through the ``tecctl.drivers`` group."""
    pkg = tmp_path / "tecctl_test_plugin"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "board.py").write_text(textwrap.dedent(FAKE_BOARD))
    monkeypatch.syspath_prepend(str(tmp_path))
    eps = [
        EntryPoint("fakeboard", "tecctl_test_plugin.board:FakeBoard", registry.ENTRY_POINT_GROUP),
        EntryPoint("sim", "tecctl_test_plugin.board:FakeBoard", registry.ENTRY_POINT_GROUP),
        EntryPoint("ghost", "tecctl_test_plugin.missing:Ghost", registry.ENTRY_POINT_GROUP),
        EntryPoint("noclass", "tecctl_test_plugin.board:NoSuchClass", registry.ENTRY_POINT_GROUP),
    ]

    def fake_entry_points(*, group: str) -> list[EntryPoint]:
        return eps if group == registry.ENTRY_POINT_GROUP else []

    monkeypatch.setattr(registry, "entry_points", fake_entry_points)
    yield
    sys.modules.pop("tecctl_test_plugin.board", None)
    sys.modules.pop("tecctl_test_plugin", None)


def test_entry_point_driver_is_discovered(plugin: None) -> None:
    drivers = registry.available_drivers()
    assert drivers["fakeboard"][0] == "tecctl_test_plugin.board:FakeBoard"
    assert "tecctl_test_plugin" in drivers["fakeboard"][1]
    cls = registry.get_driver_class("fakeboard")
    assert cls.__name__ == "FakeBoard" and issubclass(cls, Driver)
    d = registry.open_driver("fakeboard", port="loop://", clock=VirtualClock())
    with d:
        d.enable_output()
        d.set_current(0.2)
        assert d.read().current == pytest.approx(0.2)
    assert not d.on and d.amps == 0.0  # the base class turned the plug-in board off too


def test_entry_point_cannot_shadow_a_builtin(plugin: None) -> None:
    assert registry.available_drivers()["sim"][0] == registry.BUILTIN_DRIVERS["sim"][0]
    assert registry.get_driver_class("sim") is SimDriver


def test_broken_entry_points_are_not_available(plugin: None) -> None:
    with pytest.raises(DriverNotAvailable, match="cannot be loaded"):
        registry.get_driver_class("ghost")
    with pytest.raises(DriverNotAvailable, match="has no NoSuchClass"):
        registry.get_driver_class("noclass")
    with pytest.raises(DriverNotAvailable, match="does not take these options"):
        registry.open_driver("fakeboard", baud=9600)


def test_drivers_command_lists_entry_points(plugin: None) -> None:
    from tecctl.cli import app

    result = CliRunner().invoke(app, ["drivers", "--json"])
    assert result.exit_code == 0, result.output
    listed = json.loads(result.stdout)["drivers"]
    assert "fakeboard" in listed and "sim" in listed
    assert listed["sim"]["target"] == "tecctl_drivers.sim:SimDriver"
