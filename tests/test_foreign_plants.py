"""The foreign plant families (tecctl.plant.foreign), the ModulePlant interface and the factory.

Physics checks are made against quantities the integrator does not compute itself (the electrical
power from the terminal voltage, the eigenvalues of the linearised network, a direct delay line),
and the three-node path is checked to give exactly what ThreeNodePlant gives.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from tecctl.cli import app
from tecctl.errors import ConfigError
from tecctl.log import load_log
from tecctl.plant.factory import ThreeNodeModule, make_plant, preset_names
from tecctl.plant.foreign import FAMILIES
from tecctl.plant.foreign.families import STATED_TIME_CONSTANTS_S, family_network
from tecctl.plant.foreign.network import (
    ForeignPlant,
    Network,
    holding_state,
    make_rhs,
    steady_state,
    terminal_voltage,
    time_constants,
)
from tecctl.plant.params import module_params, module_seed, prior_preset
from tecctl.plant.protocol import ModulePlant
from tecctl.plant.threenode import ThreeNodePlant
from tecctl_drivers.emulators.board import PlantBoard
from tecctl_drivers.sim import SimDriver

AT_LEAST = ("junction-ceramic", "stray-path", "four-node", "lagged-sensor", "strong-tdep",
            "heavy-mount")


def test_every_required_family_is_a_preset() -> None:
    assert set(AT_LEAST) <= set(FAMILIES)
    assert set(AT_LEAST) | {"paper", "butterfly"} <= set(preset_names())


def _stored_power(net: Network, x: list[float], current: float) -> float:
    """sum_k C_k dT_k/dt (W) from the right-hand side."""
    lag_state = [x[net.sensor.node] - 0.3] if net.sensor.lag_s else []  # holds no heat
    d = make_rhs(net)([*x, *lag_state], current, net.q_laser, net.t_amb)
    return float(sum(c * dk for c, dk in zip(net.c, d[:net.n], strict=True)))


def _ambient_power(net: Network, x: list[float]) -> float:
    """Heat in from the ambient through the links that reach it (W), from the link table."""
    out = 0.0
    for ln in net.links:
        if ln.b is None:
            g = ln.g * (1.0 + ln.slope * (0.5 * (x[ln.a] + net.t_amb) - 25.0))
            out += g * (net.t_amb - x[ln.a])
    return out


@pytest.mark.parametrize("family", FAMILIES)
@pytest.mark.parametrize("constant", [True, False], ids=["constant", "t-dependent"])
def test_heat_is_conserved(family: str, constant: bool) -> None:
    """Stored power = electrical power I·V + laser load + heat from the ambient, at random
    off-equilibrium states and currents (exactly for constant coefficients; the T-dependent laws
    lump the Thomson heat into the junctions, so they conserve it too)."""
    net = family_network(family, "SN0007")
    if constant:
        net = net.constant()
    rng = np.random.default_rng(11)
    for _ in range(20):
        x = list(rng.uniform(5.0, 70.0, net.n))
        i = float(rng.uniform(-1.5, 1.5))
        balance = i * terminal_voltage(net, x, i) + net.q_laser + _ambient_power(net, x)
        assert _stored_power(net, x, i) == pytest.approx(balance, rel=1e-12, abs=1e-12)


@pytest.mark.parametrize("family", FAMILIES)
def test_positive_current_heats_the_laser(family: str) -> None:
    for sign in (+1.0, -1.0):
        plant = ForeignPlant(family_network(family, "SN0001"))
        i_hold = plant.settle(25.0)
        t0 = plant.truth(i_hold)["tc"]
        plant.step(i_hold + sign * 0.2, 3.0)
        assert sign * (plant.truth(0.0)["tc"] - t0) > 0.5
        assert sign * (plant.measured_tc() - 25.0) > 0.5


@pytest.mark.parametrize("family", FAMILIES)
@pytest.mark.parametrize("serial", [None, "SN0001", "SN0002"])
def test_holding_current_and_the_75_degree_bound(family: str, serial: str | None) -> None:
    """At 25 °C ambient with the laser load on, holding the laser at 25 °C takes a small cooling
    current well inside ±1.5 A; 75 °C is reached only by sustained heating of at least 0.2 A, and
    a sustained 0.1 A keeps it below 60 °C."""
    net = family_network(family, serial)
    i25, _ = holding_state(net, 25.0)
    assert -1.5 < i25 < 0.0
    i75, _ = holding_state(net, 75.0)
    assert 0.2 <= i75 <= 1.5
    assert steady_state(net, 0.1)[net.load] < 60.0


@pytest.mark.parametrize("family", FAMILIES)
def test_settle_is_a_fixed_point(family: str) -> None:
    plant = ForeignPlant(family_network(family, "SN0003"))
    i_hold = plant.settle(31.0)
    assert plant.measured_tc() == pytest.approx(31.0, abs=1e-9)
    plant.step(i_hold, 20.0)
    assert plant.measured_tc() == pytest.approx(31.0, abs=1e-7)
    assert max(abs(d) for d in plant.derivatives(i_hold)) < 1e-8


@pytest.mark.parametrize("family", FAMILIES)
def test_time_constants_match_the_docstring_and_the_step_response(family: str) -> None:
    """The stated time constants are the network's (eigenvalues at rest), and a small current
    step integrated by the plant is a sum of exponentials with those time constants: a linear
    least-squares fit of their amplitudes leaves a residual < 1e-4 of the step, ten times less
    than with every constant 10 % off."""
    net = family_network(family)
    stated = np.array(STATED_TIME_CONSTANTS_S[family])
    taus = time_constants(net)
    assert taus == pytest.approx(stated, rel=0.01)
    if net.sensor.lag_s:
        assert net.sensor.lag_s == pytest.approx(0.3)

    plant = ForeignPlant(net)  # at rest under zero current, where the constants are stated
    node = net.sensor.node
    y0 = plant.temperatures[node]
    dt_log = 0.01 if taus[0] < 0.05 else 0.05
    t = dt_log * np.arange(1, int(6.0 * taus[-1] / dt_log) + 1)
    y = np.array([plant.step(0.001, dt_log)[node] for _ in t])

    def misfit(time_constants_s: np.ndarray) -> float:
        basis = np.column_stack([np.ones_like(t), *(np.exp(-t / tau) for tau in time_constants_s)])
        coef, *_ = np.linalg.lstsq(basis, y, rcond=None)
        return float(np.max(np.abs(basis @ coef - y)))

    step = abs(y[-1] - y0)
    assert step > 0.01
    assert misfit(time_constants(net, 0.001)) < 2e-5 * step  # linearised at the step's current
    assert misfit(1.1 * taus) > 2e-4 * step


def test_spread_is_reproducible_per_serial_and_differs_between_serials() -> None:
    for family in FAMILIES:
        a, b = family_network(family, "SN0001"), family_network(family, "SN0001")
        assert a == b
        assert family_network(family, "SN0002") != a
        assert family_network(family, None) == family_network(family, "")
        assert family_network(family, "SN0001", spread=0.0) == family_network(family)
    # the same serial in two families draws different factors (seeded by family/serial)
    f1 = np.array(family_network("stray-path", "SN0001").c) / family_network("stray-path").c
    f2 = np.array(family_network("strong-tdep", "SN0001").c) / family_network("strong-tdep").c
    assert not np.allclose(f1, f2)


def test_spread_is_log_normal_of_the_given_width() -> None:
    nominal = family_network("four-node")
    logs = np.array([[np.log(m.g / n.g) for m, n in zip(family_network("four-node", f"SN{k:04d}",
                                                                        spread=0.2).links,
                                                         nominal.links, strict=True)]
                     for k in range(400)])
    assert np.abs(logs.mean(axis=0)).max() < 0.04  # 400 draws: sd of the mean 0.01
    assert logs.std(axis=0) == pytest.approx(np.full(logs.shape[1], 0.2), rel=0.15)
    # not uniform: a normal has tails past 1.5 sigma in ~13 % of draws, a ±sqrt(3) sigma
    # uniform in ~13 % too, but past 2 sigma only the normal (~4.6 %)
    assert 0.02 < np.mean(np.abs(logs) > 0.4) < 0.08


def test_lagged_sensor_lags_and_delays_the_true_value() -> None:
    net = family_network("lagged-sensor")
    lag, dead = net.sensor.lag_s, net.sensor.dead_steps
    assert 0.1 <= lag <= 0.5 and dead >= 2
    plant = ForeignPlant(net)
    i_hold = plant.settle(25.0)
    node, lagged, measured = [], [], []
    for _ in range(200):
        plant.step(i_hold + 0.5)
        node.append(plant.x[0])
        lagged.append(plant.x[-1])
        measured.append(plant.measured_tc())
    node_a, lagged_a, meas = np.array(node), np.array(lagged), np.array(measured)
    # dead time: the reading is the lagged value exactly `dead` periods old
    assert np.array_equal(meas[dead:], lagged_a[:-dead])
    assert np.all(meas[:dead] == 25.0)
    # first-order lag: ds/dt = (T - s)/tau, checked by finite differences at the midpoints
    ds = np.diff(lagged_a) / plant.dt
    mid = 0.5 * ((node_a - lagged_a)[1:] + (node_a - lagged_a)[:-1]) / lag
    assert ds == pytest.approx(mid, rel=2e-3, abs=1e-5)
    # while heating, the reading trails the node
    assert np.all(meas[5:] < node_a[5:] - 1e-4)
    # and the other families read their node directly
    other = ForeignPlant(family_network("stray-path"))
    other.step(0.3, 0.5)
    assert other.measured_tc() == other.x[0]


def test_four_node_measures_the_submount_not_the_laser() -> None:
    plant = ForeignPlant(family_network("four-node"))
    plant.settle(25.0)
    truth = plant.truth(0.0)
    # the laser chip carries the heat load, so it sits above the measured submount; what is
    # scored (``tc``) is the submount the thermistor is on, the chip is reported beside it
    assert truth["laser"] > plant.measured_tc() + 1e-3
    assert truth["tc"] == plant.measured_tc()


def test_both_kinds_satisfy_the_protocol() -> None:
    for name in preset_names():
        assert isinstance(make_plant(name, "SN0001"), ModulePlant)
    assert isinstance(make_plant("paper"), ThreeNodeModule)
    assert isinstance(make_plant("four-node"), ForeignPlant)


def test_three_node_path_is_unchanged() -> None:
    """A fixed-seed trajectory through the sim driver equals ThreeNodePlant stepped by hand with
    the same noise generator (bit for bit)."""
    for preset in ("paper", "butterfly"):
        params = module_params(preset, "SN0004")
        drv = SimDriver(preset=preset, module="SN0004", seed=5)
        plant = ThreeNodePlant(params)
        rng = np.random.default_rng([5, module_seed("SN0004")])
        currents = np.random.default_rng(1).uniform(-0.3, 0.2, 60)
        with drv:
            drv.start_run(None)
            drv.enable_output()
            for i in currents:
                s = drv.read()
                want = plant.state.tc + params.noise_k * float(rng.standard_normal())
                assert s.tc == want
                assert s.truth == {"tc": plant.state.tc, "tm": plant.state.tm,
                                   "th": plant.state.th, "q_load": plant.q_laser,
                                   "dtc_dt": plant.derivative(s.current)}
                drv.set_current(float(i))
                drv.clock.sleep_until(drv.clock.now() + 0.1)
                plant.step(float(i), 0.1)
        assert drv.describe()["plant"] == params.to_dict()


def test_foreign_parameters_never_reach_the_three_node_code() -> None:
    with pytest.raises(ValueError, match="foreign plant family"):
        module_params("four-node", "SN0001")
    assert prior_preset("four-node") == "butterfly"
    assert prior_preset(None) == "butterfly"
    assert prior_preset("paper") == "paper"
    drv = SimDriver(preset="four-node", module="SN0001")
    assert drv.params is None
    assert drv.describe()["plant"]["family"] == "four-node"
    with pytest.raises(ConfigError, match="four-node"):
        SimDriver(preset="no-such-plant")


def test_board_emulator_runs_a_foreign_family() -> None:
    from tecctl.clock import VirtualClock

    clock = VirtualClock()
    board = PlantBoard(preset="lagged-sensor", module="SN0001", clock=clock, noise=False)
    t0 = board.cold_side()
    board.set_output(True)
    board.set_command(0.4)
    clock.advance(3.0)
    assert board.cold_side() > t0 + 1.0
    # V·I is the electrical power: positive in heating with the laser above the hot side
    assert board.voltage() > 0.4 * 1.0 * 0.9
    assert np.isfinite(board.sink())


@pytest.mark.parametrize("family", FAMILIES)
def test_excite_on_sim_writes_a_loadable_log(family: str, tmp_path: Path) -> None:
    out = tmp_path / family
    res = CliRunner().invoke(app, ["excite", "--driver", "sim", "--preset", family, "--module",
                                   "SN0001", "--profile", "calibration-small", "--duration", "20",
                                   "--out", str(out), "--json"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["complete"]
    log = load_log(out)
    assert log.meta["preset"] == family
    assert log.meta["device"]["plant"]["family"] == family
    assert log.has_truth
    run = log.runs()[0]
    assert len(run["t_s"]) >= 100
    assert np.all(np.isfinite(run["tc_c"])) and np.all(np.isfinite(run["sim_tc_c"]))
    net = family_network(family, "SN0001")
    if net.sensor.node == net.roles[0] and not net.sensor.lag_s:
        # the laser node read directly: the reading is the truth plus the 2 mK sensor noise
        assert np.std(run["tc_c"] - run["sim_tc_c"]) == pytest.approx(0.002, rel=0.25)


def test_control_runs_on_a_foreign_family() -> None:
    res = CliRunner().invoke(app, ["control", "--driver", "sim", "--preset", "four-node",
                                   "--module", "SN0001", "-c", "pid", "--json"])
    assert res.exit_code == 0, res.output
    metrics = json.loads(res.stdout)["controllers"]["pid"]
    assert np.isfinite(metrics["rmse_mk"])


def test_unknown_preset_is_one_error_line(tmp_path: Path) -> None:
    res = CliRunner().invoke(app, ["excite", "--driver", "sim", "--preset", "nope",
                                   "--out", str(tmp_path / "x")])
    assert res.exit_code == 2
    assert "Traceback" not in res.output
    assert "error:" in res.stderr and "four-node" in res.stderr


def test_spread_rejects_a_negative_width() -> None:
    with pytest.raises(ValueError, match="spread"):
        family_network("four-node", "SN0001", spread=-0.1)
    with pytest.raises(ValueError, match="unknown foreign family"):
        family_network("butterfly")


def test_network_validation() -> None:
    net = family_network("stray-path")
    with pytest.raises(ValueError, match="ambient"):
        replace(net, links=tuple(ln for ln in net.links if ln.b is not None))
    with pytest.raises(ValueError, match="heat capacity"):
        replace(net, c=(0.05, -1.0, 1.5))
