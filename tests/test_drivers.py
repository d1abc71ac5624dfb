"""The driver layer: one contract every driver must honour, the sim driver, and the registry.

The contract suite runs over ``DRIVER_CASES``: every driver that can be built without hardware
(the simulator today; the MeCom, ASCII and CAN drivers join with their board emulators — add a
:class:`DriverCase` whose ``make`` wires the driver to its emulator, and whose ``board_output_on``
asks the *emulated board* whether its output stage is live).
"""

from __future__ import annotations

import json
import sys
import textwrap
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from importlib.metadata import EntryPoint
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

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


@dataclass
class DriverCase:
    name: str
    #: build a closed driver on a virtual clock; keyword arguments go to the driver (``limits``)
    make: Callable[..., Driver]
    #: whether the board (or plant) itself has its output stage on, beyond the host's bookkeeping
    board_output_on: Callable[[Driver], bool]
    #: how long to let the virtual clock run between a command and a reading
    settle_s: float = 0.5


def _make_sim(**kw: Any) -> Driver:
    return SimDriver(preset="butterfly", module="SN0001", clock=VirtualClock(), **kw)


def _sim_output_on(d: Driver) -> bool:
    assert isinstance(d, SimDriver)
    return d._output or d.applied_current() != 0.0


DRIVER_CASES = [
    DriverCase("sim", _make_sim, _sim_output_on),
]


@pytest.fixture(params=DRIVER_CASES, ids=lambda c: c.name)
def case(request: pytest.FixtureRequest) -> DriverCase:
    c: DriverCase = request.param
    return c


def _advance(d: Driver, s: float) -> None:
    clock = d.clock
    assert isinstance(clock, VirtualClock)
    clock.advance(s)


def _assert_off(case: DriverCase, d: Driver) -> None:
    assert not d.output_enabled
    assert d.setpoint == 0.0
    assert not case.board_output_on(d)


# ----------------------------------------------------------------------------------- contract
def test_case_is_registered(case: DriverCase) -> None:
    assert case.name in registry.available_drivers()
    assert isinstance(case.make(), registry.get_driver_class(case.name))


def test_normal_exit_disables_output(case: DriverCase) -> None:
    d = case.make()
    with d as opened:
        assert opened is d and d.is_open
        d.enable_output()
        d.set_current(0.5)
        _advance(d, case.settle_s)
        s = d.read()
        assert isinstance(s, Sample)
        assert np.isfinite(s.tc) and s.current == pytest.approx(0.5)
        assert d.output_enabled and case.board_output_on(d)
    assert not d.is_open
    _assert_off(case, d)


@pytest.mark.parametrize("exc_type", [RuntimeError, KeyboardInterrupt])
def test_exception_and_ctrl_c_disable_output(case: DriverCase, exc_type: type[BaseException]
                                             ) -> None:
    d = case.make()
    with pytest.raises(exc_type), d:
        d.enable_output()
        d.set_current(-0.8)
        _advance(d, case.settle_s)
        d.read()
        raise exc_type("boom")
    assert not d.is_open
    _assert_off(case, d)


def test_limit_trip_disables_output_immediately(case: DriverCase) -> None:
    d = case.make(limits=Limits(tc_min_c=-200.0, tc_max_c=-199.0))  # every reading is outside
    with pytest.raises(LimitTrip, match="outside the window"), d:
        d.enable_output()
        d.set_current(0.3)
        _advance(d, case.settle_s)
        try:
            d.read()
        finally:
            _assert_off(case, d)  # already off before the context exits
    _assert_off(case, d)
    assert issubclass(LimitTrip, TecctlError)


@pytest.mark.parametrize("limit", [1.5, 0.4])
def test_current_commands_are_clamped(case: DriverCase, limit: float) -> None:
    d = case.make(limits=Limits(current_a=limit))
    with d:
        d.enable_output()
        assert d.set_current(0.1) == pytest.approx(0.1)
        assert d.set_current(5.0) == pytest.approx(limit)
        _advance(d, case.settle_s)
        assert abs(d.read().current) <= limit + 1e-9
        assert d.set_current(-5.0) == pytest.approx(-limit)
        assert d.setpoint == pytest.approx(-limit)
        assert d.clamped_commands == 2
        with pytest.raises(ValueError, match="finite"):
            d.set_current(float("nan"))


def test_closed_driver_refuses_io(case: DriverCase) -> None:
    d = case.make()
    with pytest.raises(DriverError, match="not open"):
        d.read()
    with d:
        pass
    for call in (d.read, d.enable_output, lambda: d.set_current(0.1)):
        with pytest.raises(DriverError, match="not open"):
            call()
    d.close()  # closing twice is harmless


def test_reopen_after_close(case: DriverCase) -> None:
    d = case.make()
    with d:
        pass
    with d:
        d.enable_output()
        _advance(d, case.settle_s)
        assert np.isfinite(d.read().tc)
    _assert_off(case, d)


def test_describe_names_the_driver(case: DriverCase) -> None:
    assert case.make().describe()["driver"] == case.name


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
    listed = json.loads(result.stdout)
    assert "fakeboard" in listed and "sim" in listed
    assert listed["sim"]["target"] == "tecctl_drivers.sim:SimDriver"
