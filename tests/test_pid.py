"""The discrete PID: anti-windup, integral separation, derivative on measurement, clamp, dt."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tecctl.control.pid import PID
from tecctl.control.simloop import run_loop, setpoint_array, step_metrics
from tecctl.plant.params import BUTTERFLY


def test_paper_defaults() -> None:
    pid = PID()
    assert (pid.kp, pid.ki, pid.kd, pid.limit_a) == (1.5, 0.08, 0.3, 1.5)
    # Tt = sqrt(Ti * Td) = sqrt(18.75 * 0.2)
    assert pid.tracking_time_s == pytest.approx(math.sqrt(18.75 * 0.2))


def test_output_clamp() -> None:
    pid = PID(limit_a=0.8)
    assert pid.update(100.0, 0.0, 0.01) == 0.8
    assert pid.update(-100.0, 0.0, 0.01) == -0.8
    assert abs(PID().update(1e6, -1e6, 0.01)) == 1.5


def test_back_calculation_bounds_integrator_under_saturation() -> None:
    # constant 2 K error, P = 1 A, output pinned at 1.5 A: the integrator settles at the
    # back-calculation fixed point u_sat - P + Tt*Ki*e = 1.5 - 1.0 + 1.0*0.1*2 = 0.7 A
    pid = PID(0.5, 0.1, 0.0, tracking_time_s=1.0, integrator=1.0)
    for _ in range(3000):
        u = pid.update(2.0, 0.0, 0.01)
        assert u == 1.5
        assert abs(pid.integrator) <= 1.5
    assert pid.integrator == pytest.approx(0.7, abs=1e-3)
    # without back-calculation only the hard clamp holds it, at the limit
    raw = PID(0.5, 0.1, 0.0, tracking_time_s=math.inf, integrator=1.0)
    for _ in range(3000):
        raw.update(2.0, 0.0, 0.01)
    assert raw.integrator == 1.5
    # so when the error reverses the back-calculated one answers at once (0.7 - 0.25 A), the
    # wound-up one still pushes 1.25 A the wrong way
    assert pid.update(-0.5, 0.0, 0.01) == pytest.approx(0.45)
    assert raw.update(-0.5, 0.0, 0.01) == pytest.approx(1.25)


def test_integral_separation_freezes_outside_band() -> None:
    pid = PID(1.0, 0.5, 0.0, separation_band_k=0.5, integrator=0.2)
    for _ in range(500):
        pid.update(26.0, 25.0, 0.01)  # |e| = 1 K >= band
    assert pid.integrator == 0.2
    for _ in range(100):
        pid.update(25.1, 25.0, 0.01)  # |e| = 0.1 K < band: integrates Ki*e*dt each period
    assert pid.integrator == pytest.approx(0.2 + 100 * 0.5 * 0.1 * 0.01)


def test_derivative_on_measurement_does_not_kick() -> None:
    pid = PID(1.5, 0.0, 0.3)
    u0 = pid.update(25.0, 25.0, 0.01)  # first call: derivative primed, no kick
    assert u0 == 0.0 and pid.last["d"] == 0.0
    u1 = pid.update(25.5, 25.0, 0.01)  # setpoint step, measurement unchanged
    assert pid.last["d"] == 0.0
    assert u1 == pytest.approx(1.5 * 0.5)
    # a measurement step does move the derivative (against it)
    pid.update(25.5, 25.1, 0.01)
    assert pid.last["d"] < 0.0


def test_first_call_with_offset_measurement_is_bumpless() -> None:
    pid = PID()
    pid.reset(0.3)
    assert pid.update(30.0, 30.0, 0.01) == pytest.approx(0.3)


def test_setpoint_weight() -> None:
    pid = PID(2.0, 0.0, 0.0, setpoint_weight=0.5)
    pid.update(0.0, 0.0, 0.01)
    assert pid.update(1.0, 0.0, 0.01) == pytest.approx(1.0)


def test_dt_is_injected_and_deterministic() -> None:
    rng = np.random.default_rng(3)
    meas = 25.0 + 0.01 * rng.standard_normal(500)
    runs = []
    for _ in range(2):
        pid = PID()
        runs.append([pid.update(25.2, float(y), 0.01) for y in meas])
    assert runs[0] == runs[1]
    # the integral follows the dt passed in, not any clock
    a, b = PID(0.0, 1.0, 0.0), PID(0.0, 1.0, 0.0)
    for _ in range(10):
        a.update(1.0, 0.0, 0.01)
        b.update(1.0, 0.0, 0.02)
    assert a.integrator == pytest.approx(0.1) and b.integrator == pytest.approx(0.2)
    with pytest.raises(ValueError):
        PID().update(1.0, 0.0, 0.0)


def test_arrays_match_scalars() -> None:
    sp = np.array([25.0, 27.0, 20.0])
    ys = 25.0 + 0.1 * np.sin(np.arange(200) / 7.0)
    vec = PID(separation_band_k=1.0)
    scal = [PID(separation_band_k=1.0) for _ in sp]
    for y in ys:
        u = vec.update(sp, np.full(3, y), 0.01)
        assert np.allclose(u, [c.update(float(s), float(y), 0.01) for c, s in zip(scal, sp,
                                                                                  strict=True)])


def test_simloop_holds_bumpless_and_steps() -> None:
    r = run_loop(PID(), BUTTERFLY, 25.0, 5.0, seed=1)
    assert len(r.t) == len(r.tc_true) == len(r.current) == 500
    assert np.max(np.abs(r.tc_true - 25.0)) < 0.005  # started at rest: nothing to correct
    assert setpoint_array([(0.0, 25.0), (1.0, 27.0)], np.array([0.0, 0.99, 1.0, 3.0])).tolist() \
        == [25.0, 25.0, 27.0, 27.0]
    m = step_metrics(np.arange(5.0), np.array([25.0, 26.5, 27.3, 27.05, 27.0]), 27.0, 25.0, 0.0,
                     0.1)
    assert m["settling_s"] == 3.0 and m["overshoot_k"] == pytest.approx(0.3)


def test_scalar_fast_path_equals_the_array_path() -> None:
    """The float-only path of PID.update (used by every 100 Hz loop) computes the same law as
    the numpy path, with and without integral separation, through saturation."""
    import numpy as np

    rng = np.random.default_rng(0)
    for band in (None, 0.3):
        a, b = PID(separation_band_k=band), PID(separation_band_k=band)
        for k in range(3000):
            r = 25.0 if k < 100 else 27.0
            y = 25.0 + 2.0 * (1.0 - np.exp(-k / 300.0)) + 0.002 * rng.standard_normal()
            ua = a.update(r, float(y), 0.01)
            ub = b.update(np.array([r]), np.array([y]), 0.01)
            assert isinstance(ua, float)
            assert abs(ua - float(ub[0])) < 1e-12
