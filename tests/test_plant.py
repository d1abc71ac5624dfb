"""Physics of the three-node plant and the one-node model.

Hand calculations use a plant with temperature-independent alpha and R: the balances are then
linear in the node temperatures (the Peltier term alpha·I·T is linear in T for a fixed current),
so a steady state is one 3×3 linear solve written out here from the physics, independently of
:func:`tecctl.plant.threenode.make_rhs`.

Sign convention under test: a positive TEC current heats the cold side.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from tecctl.plant.onenode import (
    OneNodeParams,
    calibrate_onenode,
    onenode_dtdt,
    onenode_features,
    torch_onenode,
)
from tecctl.plant.params import (
    BUTTERFLY,
    KELVIN,
    PRESETS,
    SPREAD_FIELDS,
    PlantParams,
    get_preset,
    module_params,
)
from tecctl.plant.threenode import (
    PlantBatch,
    ThreeNodePlant,
    holding_current,
    make_rhs,
    make_stepper,
    steady_state,
    time_constants,
)

PRESET_NAMES = sorted(PRESETS)


def linear_plant(junction: str = "c", **over: float) -> PlantParams:
    """A plant with constant alpha and R (and round numbers, so hand sums stay readable)."""
    base = dict(c_c=0.1, c_m=0.05, c_h=2.0, g_cm=0.2, g_mh=0.05, g_ch=0.004, g_ha=0.5,
                g_ca=0.001, alpha_ref=7.0e-3, r_ref=1.0, q_laser=0.15, t_amb=25.0,
                junction=junction, alpha_k1=0.0, alpha_k2=0.0, r_k1=0.0, r_k2=0.0)
    base.update(over)
    return PlantParams(**base)  # type: ignore[arg-type]


def hand_steady_state(p: PlantParams, i: float) -> np.ndarray:
    """Kirchhoff's law at each node, written as A·T = b with T in °C.

    Cold junction on node j: + alpha·I·(T_j + 273.15) + ½I²R; hot junction on h:
    − alpha·I·(T_h + 273.15) + ½I²R.
    """
    a, r = p.alpha_ref, p.r_ref
    joule = 0.5 * i * i * r
    mat = np.array([
        [-(p.g_cm + p.g_ch + p.g_ca), p.g_cm, p.g_ch],
        [p.g_cm, -(p.g_cm + p.g_mh), p.g_mh],
        [p.g_ch, p.g_mh, -(p.g_mh + p.g_ch + p.g_ha) - a * i],
    ])
    b = np.array([-(p.q_laser + p.g_ca * p.t_amb), 0.0,
                  -(p.g_ha * p.t_amb - a * i * KELVIN + joule)])
    j = 0 if p.junction == "c" else 1
    mat[j, j] += a * i
    b[j] -= a * i * KELVIN + joule
    return np.linalg.solve(mat, b)


# ---------------------------------------------------------------------------------- steady states
def test_steady_state_without_current_closed_form() -> None:
    """No current, no cold-to-ambient leak: all of the laser's heat crosses the package."""
    p = linear_plant(g_ca=0.0)
    tc, tm, th = steady_state(p, 0.0)
    th_hand = p.t_amb + p.q_laser / p.g_ha
    g_series = p.g_cm * p.g_mh / (p.g_cm + p.g_mh)
    tc_hand = th_hand + p.q_laser / (p.g_ch + g_series)
    tm_hand = th_hand + g_series * (tc_hand - th_hand) / p.g_mh
    assert th == pytest.approx(th_hand, abs=1e-9)  # 25.3 °C
    assert tc == pytest.approx(tc_hand, abs=1e-9)
    assert tm == pytest.approx(tm_hand, abs=1e-9)


@pytest.mark.parametrize("junction", ["c", "m"])
@pytest.mark.parametrize("current", [-1.2, -0.3, 0.0, 0.4, 1.0])
def test_steady_state_matches_linear_network(junction: str, current: float) -> None:
    p = linear_plant(junction)
    got = np.array(steady_state(p, current))
    np.testing.assert_allclose(got, hand_steady_state(p, current), atol=1e-8)


@pytest.mark.parametrize("junction", ["c", "m"])
def test_cold_node_balance_by_hand(junction: str) -> None:
    """At the steady state the cold node's inflows sum to zero, term by term."""
    p = linear_plant(junction)
    i = -0.6
    tc, tm, th = steady_state(p, i)
    inflow = (p.q_laser + p.g_cm * (tm - tc) + p.g_ch * (th - tc) + p.g_ca * (p.t_amb - tc))
    if junction == "c":
        inflow += p.alpha_ref * i * (tc + KELVIN) + 0.5 * i * i * p.r_ref
    assert inflow == pytest.approx(0.0, abs=1e-10)
    # and the whole package rejects laser heat + electrical power to ambient
    tj = tc if junction == "c" else tm
    v = p.alpha_ref * (tj - th) + i * p.r_ref
    rejected = p.g_ha * (th - p.t_amb) + p.g_ca * (tc - p.t_amb)
    assert rejected == pytest.approx(p.q_laser + v * i, abs=1e-10)


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_holding_current_holds(name: str) -> None:
    p = get_preset(name)
    i = holding_current(p, 25.0)
    assert steady_state(p, i)[0] == pytest.approx(25.0, abs=1e-6)


def test_butterfly_holding_current_matches_plant_md() -> None:
    """plant.md (I > 0 cools there): ≈ +0.08 A at 25 °C; in tecctl's convention that cools, so < 0."""
    i = holding_current(BUTTERFLY, 25.0)
    assert -0.09 < i < -0.07


# ------------------------------------------------------------------------------------ heat balance
@pytest.mark.parametrize("junction", ["c", "m"])
def test_heat_balance_pointwise(junction: str) -> None:
    """Σ C·dT/dt + heat to ambient = laser load + V·I, with V = alpha·(T_j − T_h) + I·R."""
    p = linear_plant(junction)
    rhs = make_rhs(p)
    rng = np.random.default_rng(1)
    for _ in range(50):
        tc, tm, th = rng.uniform(5.0, 60.0, 3)
        i = float(rng.uniform(-1.5, 1.5))
        dtc, dtm, dth = rhs(tc, tm, th, i, p.q_laser, p.t_amb)
        stored = p.c_c * dtc + p.c_m * dtm + p.c_h * dth
        to_ambient = p.g_ha * (th - p.t_amb) + p.g_ca * (tc - p.t_amb)
        tj = tc if junction == "c" else tm
        v = p.alpha_ref * (tj - th) + i * p.r_ref
        assert stored + to_ambient == pytest.approx(p.q_laser + v * i, rel=1e-12, abs=1e-12)


def test_heat_balance_integrated_over_a_trajectory() -> None:
    """Energy stored over 20 s of a varying current equals the integrated power budget."""
    p = linear_plant("m")
    dt, n = 0.01, 2000
    step = make_stepper(p, dt, substeps=4)
    rhs = make_rhs(p)
    currents = 1.2 * np.sin(2 * np.pi * 0.2 * np.arange(n) * dt)
    x = steady_state(p, 0.0)
    e0 = p.c_c * x[0] + p.c_m * x[1] + p.c_h * x[2]
    budget = 0.0
    for i in currents:
        # Simpson over the period of the net power into the package (ZOH current)
        def net(s: tuple[float, float, float], i: float = float(i)) -> float:
            d = rhs(*s, i, p.q_laser, p.t_amb)
            return p.c_c * d[0] + p.c_m * d[1] + p.c_h * d[2]

        x_half = make_stepper(p, dt / 2, substeps=2)(*x, i, p.q_laser, p.t_amb)
        x_new = step(*x, i, p.q_laser, p.t_amb)
        budget += dt / 6 * (net(x) + 4 * net(x_half) + net(x_new))
        x = x_new
    e1 = p.c_c * x[0] + p.c_m * x[1] + p.c_h * x[2]
    assert e1 - e0 == pytest.approx(budget, rel=1e-6, abs=1e-8)


def test_peltier_pumps_toward_the_cold_side_for_positive_current() -> None:
    """Isothermal package, no load, tiny current (Joule negligible): the cold junction warms and
    the hot one cools by the same Peltier heat alpha·I·T."""
    p = linear_plant("c", q_laser=0.0, g_ca=0.0)
    rhs = make_rhs(p)
    i = 0.01
    dtc, dtm, dth = rhs(25.0, 25.0, 25.0, i, 0.0, 25.0)
    peltier = p.alpha_ref * i * (25.0 + KELVIN)
    joule = 0.5 * i * i * p.r_ref
    assert p.c_c * dtc == pytest.approx(peltier + joule)
    assert p.c_h * dth == pytest.approx(-peltier + joule)
    assert dtm == 0.0
    assert dtc > 0 > dth
    # reversed current reverses the pumping
    dtc2, _, dth2 = rhs(25.0, 25.0, 25.0, -i, 0.0, 25.0)
    assert dtc2 < 0 < dth2


def test_joule_heats_both_faces() -> None:
    p = linear_plant("c", q_laser=0.0, g_ca=0.0)
    rhs = make_rhs(p)
    up = rhs(25.0, 25.0, 25.0, 0.5, 0.0, 25.0)
    down = rhs(25.0, 25.0, 25.0, -0.5, 0.0, 25.0)
    # the Peltier part is odd in I, Joule even: the sum is twice the Joule heat on each face
    assert p.c_c * (up[0] + down[0]) == pytest.approx(0.5 * 0.25 * p.r_ref * 2)
    assert p.c_h * (up[2] + down[2]) == pytest.approx(0.5 * 0.25 * p.r_ref * 2)


# ---------------------------------------------------------------------------- sign of the response
@pytest.mark.parametrize("name", PRESET_NAMES)
def test_positive_current_heats_negative_cools(name: str) -> None:
    p = get_preset(name)
    base = steady_state(p, 0.0)[0]
    for i in (0.3, -0.3):
        plant = ThreeNodePlant(p)
        plant.step(i, 5.0)
        moved = plant.state.tc - base
        assert moved > 0.1 if i > 0 else moved < -0.1
    assert steady_state(p, 0.3)[0] > base > steady_state(p, -0.3)[0]


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_cooling_saturates_with_joule_heat(name: str) -> None:
    """Cooling is bounded: past the optimum current Joule heat wins (the ΔTmax knee)."""
    p = get_preset(name)
    cold = [steady_state(p, -i)[0] for i in (0.2, 0.6, 1.0)]
    assert cold[0] > cold[1]  # more current cools more at first ...
    heat = [steady_state(p, i)[0] for i in (0.2, 0.6, 1.0)]
    assert heat[0] < heat[1] < heat[2]  # ... while heating only grows


# ----------------------------------------------------------------------- integrator vs solve_ivp
def _reference_and_rk4(p: PlantParams, substeps: int) -> float:
    rhs = make_rhs(p)
    levels = 1.2 * np.sin(np.arange(40) * 1.3)  # a new current every 0.5 s for 20 s
    x_ref = np.array(steady_state(p, 0.0))
    step = make_stepper(p, 0.01, substeps)
    x: tuple[float, float, float] = (float(x_ref[0]), float(x_ref[1]), float(x_ref[2]))
    err = 0.0
    for lv in levels:
        sol = solve_ivp(lambda t, y, lv=lv: rhs(y[0], y[1], y[2], lv, p.q_laser, p.t_amb),
                        (0.0, 0.5), x_ref, method="DOP853", rtol=1e-12, atol=1e-12)
        x_ref = sol.y[:, -1]
        for _ in range(50):
            x = step(*x, lv, p.q_laser, p.t_amb)
        err = max(err, float(np.max(np.abs(np.array(x) - x_ref))))
    return err


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_rk4_converges_to_solve_ivp(name: str) -> None:
    assert _reference_and_rk4(get_preset(name), substeps=2) < 1e-5


def test_rk4_is_fourth_order() -> None:
    """Halving the sub-step cuts the error ~16× on the stiff butterfly set."""
    ratio = _reference_and_rk4(BUTTERFLY, 1) / _reference_and_rk4(BUTTERFLY, 2)
    assert 8 < ratio < 32


# --------------------------------------------------------------------------------- time constants
def test_butterfly_time_constants_match_plant_md() -> None:
    tau = time_constants(BUTTERFLY)
    np.testing.assert_allclose(tau, [0.09, 2.8, 5.0], rtol=0.05)


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_time_constants_at_zero_current_match_hand_matrix(name: str) -> None:
    """At I = 0 the Peltier terms vanish, so the Jacobian is the conductance matrix over C."""
    p = get_preset(name)
    g = np.array([
        [-(p.g_cm + p.g_ch + p.g_ca), p.g_cm, p.g_ch],
        [p.g_cm, -(p.g_cm + p.g_mh), p.g_mh],
        [p.g_ch, p.g_mh, -(p.g_mh + p.g_ch + p.g_ha)],
    ])
    jac = g / np.array([[p.c_c], [p.c_m], [p.c_h]])
    tau_hand = np.sort(-1.0 / np.linalg.eigvals(jac).real)
    np.testing.assert_allclose(time_constants(p), tau_hand, rtol=1e-5)
    assert np.all(tau_hand > 0)


# -------------------------------------------------------------------------------- module spread
@pytest.mark.parametrize("name", PRESET_NAMES)
def test_module_spread_reproducible_distinct_and_bounded(name: str) -> None:
    base = get_preset(name)
    a = module_params(name, "SN0001")
    assert a == module_params(name, "SN0001")
    serials = [f"SN{k:04d}" for k in range(1, 41)]
    mods = [module_params(name, s) for s in serials]
    assert len({dataclasses.astuple(m) for m in mods}) == len(serials)
    for m in mods:
        for f in SPREAD_FIELDS:
            ratio = getattr(m, f) / getattr(base, f)
            assert 0.9 <= ratio <= 1.1, (f, ratio)
        for f in ("junction", "t_amb", "noise_k", "alpha_k1", "r_k1"):
            assert getattr(m, f) == getattr(base, f)
    # the spread actually uses its range (not, say, ±1 %)
    ratios = np.array([[getattr(m, f) / getattr(base, f) for f in SPREAD_FIELDS] for m in mods])
    assert ratios.min() < 0.93 and ratios.max() > 1.07
    assert module_params(name, None) == base


def test_module_spread_survives_a_new_process() -> None:
    """The seed must not come from Python's salted hash()."""
    code = ("import json; from tecctl.plant.params import module_params; "
            "print(json.dumps(module_params('butterfly', 'SN0042').to_dict()))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={"PYTHONHASHSEED": "12345", "PATH": ""})
    assert json.loads(out.stdout) == module_params("butterfly", "SN0042").to_dict()


def test_module_spread_bounds_follow_the_argument() -> None:
    m = module_params("butterfly", "SN0007", spread=0.01)
    for f in SPREAD_FIELDS:
        assert abs(getattr(m, f) / getattr(BUTTERFLY, f) - 1) <= 0.01


def test_unknown_preset_is_a_value_error() -> None:
    with pytest.raises(ValueError, match="unknown plant preset 'nope'"):
        get_preset("nope")


def test_params_roundtrip_and_unknown_fields() -> None:
    assert PlantParams.from_dict(BUTTERFLY.to_dict()) == BUTTERFLY
    with pytest.raises(ValueError, match="unknown plant parameters"):
        PlantParams.from_dict({**BUTTERFLY.to_dict(), "bogus": 1.0})


# ------------------------------------------------------------------------- plant and plant batch
def test_plant_starts_at_rest_and_reset_pins_the_cold_side() -> None:
    plant = ThreeNodePlant(BUTTERFLY)
    ss = steady_state(BUTTERFLY, 0.0)
    assert (plant.state.tc, plant.state.tm, plant.state.th) == pytest.approx(ss)
    plant.step(0.0, 10.0)
    assert plant.state.tc == pytest.approx(ss[0], abs=1e-9)
    assert plant.time == pytest.approx(10.0)
    plant.reset(18.0)
    assert plant.state.tc == 18.0 and plant.time == 0.0
    rhs = make_rhs(BUTTERFLY)
    d = rhs(plant.state.tc, plant.state.tm, plant.state.th, 0.0, plant.q_laser, plant.t_amb)
    assert d[1] == pytest.approx(0.0, abs=1e-9) and d[2] == pytest.approx(0.0, abs=1e-9)
    assert plant.derivative(0.0) == pytest.approx(d[0])


def test_plant_step_duration_is_a_number_of_periods() -> None:
    a, b = ThreeNodePlant(BUTTERFLY), ThreeNodePlant(BUTTERFLY)
    a.step(0.5, 1.0)
    for _ in range(100):
        b.step(0.5)
    assert a.state == b.state


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_batch_agrees_with_single_plants(name: str) -> None:
    serials = [f"SN{k:04d}" for k in range(1, 7)]
    params = [module_params(name, s) for s in serials]
    batch = PlantBatch(params)
    singles = [ThreeNodePlant(p) for p in params]
    np.testing.assert_allclose(batch.tc, [s.state.tc for s in singles], rtol=0, atol=1e-12)
    currents = np.linspace(-1.2, 1.2, len(params))
    for k in range(3):
        cur = currents * (-1) ** k
        batch.step(cur, n=150)
        for s, i in zip(singles, cur, strict=True):
            s.step(float(i), 1.5)
    np.testing.assert_allclose(batch.tc, [s.state.tc for s in singles], rtol=0, atol=1e-10)
    np.testing.assert_allclose(batch.tm, [s.state.tm for s in singles], rtol=0, atol=1e-10)
    np.testing.assert_allclose(batch.th, [s.state.th for s in singles], rtol=0, atol=1e-10)
    tc = batch.step(0.2, n=10)  # a scalar current broadcasts over modules
    assert tc.shape == (len(params),)


@pytest.mark.parametrize("junction", ["c", "m"])
def test_batch_stepper_matches_the_scalar_stepper(junction: str) -> None:
    """Temperature-dependent alpha and R, disturbances in load and ambient, a set state."""
    from tecctl.plant.params import ALPHA_K1, ALPHA_K2, R_K1, R_K2

    params = [module_params(linear_plant(junction, alpha_k1=ALPHA_K1, alpha_k2=ALPHA_K2,
                                         r_k1=R_K1, r_k2=R_K2), f"M{k}") for k in range(4)]
    batch = PlantBatch(params)
    singles = [ThreeNodePlant(p) for p in params]
    batch.tc = np.array([15.0, 22.0, 31.0, 40.0])
    batch.q_laser = np.array([0.0, 0.1, 0.15, 0.2])
    batch.t_amb = np.array([20.0, 25.0, 30.0, 35.0])
    for s, tc, q, ta in zip(singles, batch.tc, batch.q_laser, batch.t_amb, strict=True):
        s.state = dataclasses.replace(s.state, tc=float(tc))
        s.q_laser, s.t_amb = float(q), float(ta)
    cur = np.array([-1.4, -0.2, 0.3, 1.1])
    before = batch.tc
    batch.step(cur, n=300)
    assert before[0] == 15.0  # the returned/viewed state is never written in place
    for s, i in zip(singles, cur, strict=True):
        s.step(float(i), 3.0)
    np.testing.assert_allclose(batch.x.T, [[s.state.tc, s.state.tm, s.state.th] for s in singles],
                               rtol=0, atol=1e-10)


def test_batch_rejects_empty_and_mixed_topologies() -> None:
    with pytest.raises(ValueError, match="at least one"):
        PlantBatch([])
    with pytest.raises(ValueError, match="junction"):
        PlantBatch([linear_plant("c"), linear_plant("m")])


# ------------------------------------------------------------------------------- one-node model
TRUE_ONE = OneNodeParams(a=2.0e-3, r=0.8, q=0.25, k=0.05, t_amb=25.0)


def _one_node_samples(n: int = 500, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.uniform(15.0, 40.0, n), rng.uniform(-1.5, 1.5, n)


def test_onenode_features_shape_and_meaning() -> None:
    x = onenode_features(np.array([25.0, 30.0]), np.array([1.0, -0.5]), 25.0)
    assert x.shape == (2, 4)
    np.testing.assert_allclose(x[1], [-0.5 * (30.0 + KELVIN), 0.25, 1.0, -5.0])
    assert onenode_dtdt(TRUE_ONE, 25.0, 0.0) == pytest.approx(TRUE_ONE.q)


def test_onenode_calibration_recovers_exact_coefficients() -> None:
    t, i = _one_node_samples()
    fit = calibrate_onenode(t, i, onenode_dtdt(TRUE_ONE, t, i), t_amb=25.0)
    np.testing.assert_allclose(fit.as_array(), TRUE_ONE.as_array(), rtol=1e-8)


def test_onenode_calibration_on_noisy_integrated_data() -> None:
    """Integrate the one-node ODE, differentiate the noisy trace as a fit would, recover ±5 %."""
    dt, n = 0.1, 6000
    rng = np.random.default_rng(3)
    i = np.repeat(rng.uniform(-1.5, 1.5, n // 50), 50)
    t = np.empty(n)
    t[0] = 25.0
    for k in range(n - 1):  # RK4 at dt on the ZOH current
        f = lambda x, k=k: onenode_dtdt(TRUE_ONE, x, i[k])  # noqa: E731
        k1 = f(t[k])
        k2 = f(t[k] + dt / 2 * k1)
        k3 = f(t[k] + dt / 2 * k2)
        k4 = f(t[k] + dt * k3)
        t[k + 1] = t[k] + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    meas = t + 0.002 * rng.standard_normal(n)
    dtdt = (meas[1:] - meas[:-1]) / dt
    mid = 0.5 * (meas[1:] + meas[:-1])
    fit = calibrate_onenode(mid, i[:-1], dtdt, t_amb=25.0)
    np.testing.assert_allclose(fit.as_array(), TRUE_ONE.as_array(), rtol=0.05)


def test_onenode_calibration_needs_four_samples() -> None:
    with pytest.raises(ValueError, match="at least 4"):
        calibrate_onenode(np.ones(3), np.ones(3), np.ones(3))


def test_onenode_params_roundtrip() -> None:
    assert OneNodeParams.from_dict(TRUE_ONE.to_dict()) == TRUE_ONE


def test_onenode_torch_matches_numpy() -> None:
    torch = pytest.importorskip("torch")
    t, i = _one_node_samples(200, seed=5)
    ref = onenode_dtdt(TRUE_ONE, t, i)
    model = torch_onenode(TRUE_ONE)
    got = model(torch.tensor(t, dtype=torch.float32), torch.tensor(i, dtype=torch.float32))
    assert got.shape == (200,)
    np.testing.assert_allclose(got.detach().numpy(), ref, rtol=1e-4, atol=1e-5)
    assert not list(model.parameters())  # frozen: a buffer, not a parameter
    trainable = torch_onenode(TRUE_ONE, trainable=True)
    assert [p.shape for p in trainable.parameters()] == [torch.Size([4])]
    out = trainable(torch.tensor(t[:10], dtype=torch.float32),
                    torch.tensor(i[:10], dtype=torch.float32)).sum()
    out.backward()
    assert trainable.theta.grad is not None and torch.all(torch.isfinite(trainable.theta.grad))


# ------------------------------------------------------------- equilibria and the shared module
def _balances(p: PlantParams, tc: object, tm: object, th: object, current: object) -> np.ndarray:
    """The three heat balances (W) at a state, from the plant's own right-hand side."""
    from tecctl.plant.dynamics import make_rhs

    d = make_rhs(p)(tc, tm, th, current, p.q_laser, p.t_amb)
    return np.array([d[0] * p.c_c, d[1] * p.c_m, d[2] * p.c_h], dtype=float)


@pytest.mark.parametrize("preset", sorted(PRESETS))
@pytest.mark.parametrize("current", [0.0, 0.3, -0.6])
def test_rest_state_is_a_fixed_point_of_the_hidden_balances(preset: str, current: float) -> None:
    from tecctl.plant.states import rest_hidden

    p = module_params(preset, "SN0003")
    for tc in (12.0, 25.0, 41.0):
        tm, th = rest_hidden(p, tc, current)
        bal = _balances(p, tc, tm, th, current)
        assert np.max(np.abs(bal[1:])) < 1e-9  # W: m and h settle; the pinned c node need not
    # vectorised at rest: the same values element by element
    tcs = np.array([12.0, 25.0, 41.0])
    vec = np.array(rest_hidden(p, tcs))
    one_by_one = np.array([rest_hidden(p, float(t)) for t in tcs]).T
    assert np.allclose(vec, one_by_one, rtol=0, atol=1e-12)


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_settled_state_is_a_fixed_point_of_all_three_balances(preset: str) -> None:
    """The settled state holds Tc with every node in equilibrium under its holding current,
    vectorised over cold-side temperatures and parameter sets at once, and its current is the
    one :func:`holding_current` finds by a different route (bracketed root of the steady state)."""
    from tecctl.plant.states import settled_state

    p1, p2 = module_params(preset, "SN0001"), module_params(preset, "SN0002")
    tcs = np.array([23.5, 25.0, 27.5])
    both = dataclasses.replace(p1, **{k: np.array([[getattr(p1, k)], [getattr(p2, k)]])
                                      for k in SPREAD_FIELDS})
    s = settled_state(both, tcs)
    assert s.current.shape == (2, 3) and bool(s.ok.all())
    for row, p in enumerate((p1, p2)):
        for col, tc in enumerate(tcs):
            i, tm, th = s.current[row, col], s.tm[row, col], s.th[row, col]
            assert np.max(np.abs(_balances(p, tc, tm, th, i))) < 1e-9
            assert i == pytest.approx(holding_current(p, float(tc)), abs=1e-8)


def test_settled_state_flags_a_temperature_no_current_holds() -> None:
    from tecctl.plant.states import HOLD_BRACKET_A, settled_state

    s = settled_state(get_preset("paper"), np.array([25.0, 150.0]))
    assert bool(s.ok[0]) and not bool(s.ok[1])
    assert HOLD_BRACKET_A[0] <= s.current[0] <= HOLD_BRACKET_A[1]


def test_kalman_step_is_the_plant_step_with_the_disturbance_on_the_heat_load() -> None:
    from tecctl.estimate.kalman import make_step4

    p = module_params("butterfly", "SN0004")
    qd, i, dt = 0.02, 0.4, 0.01
    loaded = dataclasses.replace(p, q_laser=p.q_laser + qd)
    want = make_stepper(loaded, dt)(24.0, 25.0, 26.0, i, loaded.q_laser, p.t_amb)
    got = make_step4(p)(24.0, 25.0, 26.0, qd, i, dt)
    assert got[:3] == want and got[3] == qd


def _drive(read: object, command: object, clock: object, period: float, n: int) -> list[float]:
    """Command a fixed current pattern once per ``period`` on a virtual clock; the readings."""
    out = []
    for k in range(n):
        command(0.5 if (k // 20) % 2 else -0.4)  # type: ignore[operator]
        clock.advance(period)  # type: ignore[attr-defined]
        out.append(read())  # type: ignore[operator]
    return out


@pytest.mark.parametrize("period", [0.1, 0.015, 0.0333])
def test_sim_driver_and_emulated_board_run_the_same_module(period: float) -> None:
    """Same preset, serial, seed and commands: the ``sim`` driver and an emulated board give the
    same readings, noise included — also for a period that is not a multiple of the 10 ms step
    (where truncating the step count instead of rounding it made the board lag)."""
    from tecctl.clock import VirtualClock
    from tecctl_drivers.emulators.board import PlantBoard
    from tecctl_drivers.sim import SimDriver

    c1, c2 = VirtualClock(), VirtualClock()
    drv = SimDriver(preset="paper", module="SN0002", seed=5, clock=c1)
    board = PlantBoard(preset="paper", module="SN0002", seed=5, clock=c2, watchdog_s=0)
    with drv:
        drv.enable_output()
        via_driver = _drive(lambda: drv.read().tc, drv.set_current, c1, period, 120)
    board.set_output(True)
    via_board = _drive(board.cold_side, board.set_command, c2, period, 120)
    assert via_driver == via_board
    # and the plant kept pace with the clock: never more than half a step behind or ahead
    assert abs(board.sim.t_plant - c2.now()) <= 0.5 * board.sim.dt + 1e-12


def test_module_timeline_rounds_a_float_period_to_whole_steps() -> None:
    """100 reads 0.1 s apart (a float period: 0.1 / 0.01 is not exactly 10) advance the plant
    exactly 1000 steps, as one 10 s step would."""
    from tecctl.plant.module import build_module

    a, b = build_module("paper", None), build_module("paper", None)
    now = 0.0
    for _ in range(100):
        now += 0.1
        a.advance(now, 0.3)
    b.plant.step(0.3, 1000 * b.dt)
    assert a.plant.time  # type: ignore[attr-defined] == pytest.approx(10.0, abs=1e-9)
    assert a.truth(0.0)["tc"] == pytest.approx(b.truth(0.0)["tc"], abs=1e-12)
