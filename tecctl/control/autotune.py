"""``autotuned-pid``: the PID a commercial TEC controller gives itself, as an honest baseline.

Two identification tests, each run through the :class:`~tecctl.driver.Driver` API only
(``read``/``set_current`` on the driver's own clock and period), so the same code tunes the
simulator and a board:

``relay`` (default; Åström–Hägglund, as Thorlabs' TED4015 critical-gain search)
    Hold the setpoint at a bias current u0, then switch u = u0 + d1 while T_c is below
    r − ε and u = u0 − d2 while above r + ε (a relay with hysteresis ε, asymmetric when
    d1 ≠ d2). After the oscillation is regular, the describing function of a relay with
    hysteresis gives one point of the frequency response at the oscillation frequency
    ω_u = 2π/P_u::

        |G(jω_u)| = π·a / (4·d),   ∠G(jω_u) = −π + asin(ε/a)

    (a: half the peak-to-peak of T_c, d = (d1 + d2)/2). The asymmetry gives the static gain
    K = mean(T_c − r) / mean(u − u0) over whole periods (Berner's asymmetric relay), and the
    FOPDT ``K e^{−Ls}/(1 + Ts)`` through that point follows: T = √((K/|G|)² − 1)/ω_u,
    L = (π − asin(ε/a) − atan(ω_u T))/ω_u.

``step`` (Keithley 2510-AT, SRS LDC500)
    From the held setpoint an open-loop current step of 10 % of the limit; K, T and L of the
    FOPDT are fitted to the measured response by least squares.

Rules (from the FOPDT K, T, L):

``amigo`` (default; Åström & Hägglund, *Advanced PID control*, 2006, §7.6, PID)
    Kp = (0.2 + 0.45 T/L)/K, Ti = L (0.4 L + 0.8 T)/(L + 0.1 T), Td = 0.5 L T/(0.3 L + T);
    setpoint weight b = 0 for τ = L/(L+T) ≤ 0.5, else 1.
``simc`` (Skogestad 2003; τ_c = L, at least ``SIMC_MIN_TAU_C_PERIODS`` periods)
    Kc = T/(K (τ_c + L)), τ_I = min(T, 4 (τ_c + L)): a PI on a FOPDT; on a SOPDT (second lag
    T2, :mod:`tecctl.control.fromlog`) the series PID with τ_D = T2, run in parallel form;
    b = 0 (the prefilter below).

The gains are checked in closed loop on the same driver, and detuned until they pass, by
:mod:`tecctl.control.verify`.

Either way the controller is :class:`~tecctl.control.pid.PID` with back-calculation anti-windup
(Tt = √(Ti·Td), or Ti for PI), a first-order derivative filter Tf = Td/N (N = 10, at least one
period) on the measurement, and the rule's setpoint weight.

The tuning is stored as JSON (:class:`TuneResult`): the gains and everything that produced them.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from typing import Any

import numpy as np

from tecctl.control.controllers import Controller
from tecctl.control.pid import PID
from tecctl.control.plantcontrols import PlantControls
from tecctl.control.registry import GAINS, ControllerResources, ControllerSpec, register
from tecctl.control.tuning import Fopdt, TuneResult
from tecctl.driver import Driver
from tecctl.errors import ConfigError

METHODS = ("relay", "step")
RULES = ("amigo", "simc")
DERIVATIVE_N = 10.0
#: SIMC's default closed-loop time constant: the delay, but at least this many control periods
#: (a sweep logged at 0.1 s cannot resolve a TEC's 5-40 ms delay; 1 period is the noise-hungry
#: limit, measured ~10 mK p-p on butterfly against ~6 mK at 2)
SIMC_MIN_TAU_C_PERIODS = 2.0


def driver_period(driver: object, default: float = 0.01) -> float:
    """The driver's sample period (s): a simulated plant's integration period, else ``default``
    (a board polled at the 100 Hz control rate)."""
    if isinstance(driver, PlantControls):
        return float(driver.plant.dt)
    return default


# -- rules -----------------------------------------------------------------------------------
def tuning_rule(model: Fopdt, rule: str = "amigo", dt: float = 0.01,
                tau_c_s: float | None = None) -> tuple[float, float, float, float, float]:
    """(Kp, Ki, Kd, b, Tf) from a FOPDT (or SOPDT, ``model.tau2_s`` > 0) by ``rule`` (see the
    module docstring). ``tau_c_s``: SIMC's closed-loop time constant (default: the delay, the
    rule's tight setting, at least ``SIMC_MIN_TAU_C_PERIODS`` periods)."""
    k, t, lag = model.gain_k_per_a, model.tau_s, max(model.delay_s, dt)
    t2 = max(model.tau2_s, 0.0)
    if not (k > 0 and t > 0):
        raise ConfigError(f"identified model is not usable for tuning (K={k:g}, T={t:g})")
    if rule == "amigo":
        kp = (0.2 + 0.45 * t / lag) / k
        ti = lag * (0.4 * lag + 0.8 * t) / (lag + 0.1 * t)
        td = 0.5 * lag * t / (0.3 * lag + t)
        b = 0.0 if lag / (lag + t) <= 0.5 else 1.0
    elif rule == "simc":
        tc = simc_tau_c(model, dt, tau_c_s)
        kc = t / (k * (tc + lag))
        tauc_i = min(t, 4.0 * (tc + lag))
        # SOPDT: the series PID's derivative cancels the second lag, τ_D = T2; as the parallel
        # (ideal) form the PID runs: Kp = Kc(1 + τ_D/τ_I), Ti = τ_I + τ_D, Td = τ_I τ_D/(τ_I + τ_D)
        kp = kc * (1.0 + t2 / tauc_i)
        ti = tauc_i + t2
        td = tauc_i * t2 / (tauc_i + t2)
        # the setpoint through the prefilter 1/(Ti s + 1) (b = 0): the PI zero at 1/Ti, far
        # faster than a TEC's slow hidden nodes, otherwise overshoots a setpoint step by 10-25 %
        b = 0.0
    else:
        raise ConfigError(f"unknown tuning rule {rule!r}; choose one of {', '.join(RULES)}")
    tf = max(td / DERIVATIVE_N, dt)
    return kp, kp / ti, kp * td, b, tf


def simc_tau_c(model: Fopdt, dt: float, tau_c_s: float | None = None) -> float:
    """SIMC's τ_c: ``tau_c_s`` if given (at least one period), else the delay, at least
    ``SIMC_MIN_TAU_C_PERIODS`` periods."""
    if tau_c_s is not None:
        return max(tau_c_s, dt)
    return max(model.delay_s, SIMC_MIN_TAU_C_PERIODS * dt)


def tuning_from_model(model: Fopdt, method: str, rule: str, dt: float, limit_a: float,
                      test: dict[str, Any], tau_c_s: float | None = None) -> TuneResult:
    """The :class:`TuneResult` of ``rule`` on ``model`` (gains, anti-windup tracking time
    Tt = √(Ti·Td), or Ti for a PI)."""
    kp, ki, kd, b, tf = tuning_rule(model, rule, dt, tau_c_s)
    ti = kp / ki
    td = kd / kp
    tt = math.sqrt(ti * td) if td > 0 else ti
    test = {**test, "period_dt_s": dt}
    if rule == "simc":
        test["tau_c_s"] = simc_tau_c(model, dt, tau_c_s)
    return TuneResult(method, rule, kp, ki, kd, b, tf, tt, model, test, limit_a=limit_a,
                      period_s=dt)


def fopdt_from_relay(gain: float, amplitude_k: float, relay_a: float, hysteresis_k: float,
                     period_s: float) -> Fopdt:
    """The FOPDT through the relay's frequency-response point with static gain ``gain``."""
    w = 2.0 * math.pi / period_s
    mag = math.pi * amplitude_k / (4.0 * relay_a)
    lag_hyst = math.asin(min(1.0, hysteresis_k / amplitude_k))
    ratio = gain / mag
    if not ratio > 1.0:
        raise ConfigError(f"relay test: static gain {gain:g} K/A is not above the gain at the "
                          f"oscillation ({mag:g} K/A); use --method step")
    t = math.sqrt(ratio * ratio - 1.0) / w
    lag = (math.pi - lag_hyst - math.atan(w * t)) / w
    return Fopdt(gain, t, max(lag, 0.0))


# -- tests on a driver -----------------------------------------------------------------------
#: ``progress(phase, fraction)``: the test's phase ("pre-roll", "relay test 1/2", …) and how far
#: it is (0..1; a relay phase ends early once its oscillation is measured)
PhaseProgress = Callable[[str, float], None]
#: cycles between progress calls (a 10 ms loop: four a second)
PROGRESS_EVERY = 25


def _hold(driver: Driver, setpoint: float, dt: float, preroll_s: float,
          progress: PhaseProgress | None = None) -> float:
    """Bring the module to ``setpoint`` and return the bias current that holds it: the
    simulator's settle, or, on a board, a gentle PI for ``preroll_s`` seconds (mean current over
    its last quarter)."""
    if isinstance(driver, PlantControls):  # a simulated plant settles; a board is pre-rolled
        u0 = float(driver.settle_at(setpoint))
        driver.enable_output()
        driver.set_current(u0)
        return u0
    driver.enable_output()
    driver.set_target(setpoint)  # the runaway watch knows what the pre-roll holds
    first = driver.read()
    pi = PID(0.3, 0.05, 0.0, limit_a=driver.limits.current_a, integrator=first.current)
    clock = driver.clock
    t0 = clock.now()
    n = max(1, round(preroll_s / dt))
    us = []
    for k in range(n):
        clock.sleep_until(t0 + k * dt)
        s = driver.read()
        u = float(pi.update(setpoint, s.tc, dt))
        driver.set_current(u)
        if k >= 3 * n // 4:
            us.append(u)
        if progress is not None and k % PROGRESS_EVERY == 0:
            progress("pre-roll", k / n)
    return float(np.mean(us))


def _relay_phase(driver: Any, setpoint: float, u0: float, d1: float, d2: float,
                 hysteresis_k: float, periods: int, min_time_s: float, max_time_s: float,
                 dt: float, progress: PhaseProgress | None = None,
                 phase: str = "relay test") -> dict[str, Any]:
    """One relay run at ``setpoint``; the statistics of its second half (whole periods)."""
    clock = driver.clock
    driver.set_target(setpoint)
    t0 = clock.now()
    n = round(max_time_s / dt)
    y_arr, u_arr = np.empty(n), np.empty(n)
    high = True  # start heating: the first half-period drives T_c above r + ε
    switches: list[int] = []  # indices of switches to "high" (start of a period)
    k_end = n
    for k in range(n):
        clock.sleep_until(t0 + k * dt)
        s = driver.read()
        e = s.tc - setpoint
        if high and e > hysteresis_k:
            high = False
        elif not high and e < -hysteresis_k:
            high = True
            switches.append(k)
        u = u0 + d1 if high else u0 - d2
        driver.set_current(u)
        y_arr[k], u_arr[k] = s.tc, u
        if len(switches) >= periods + 2 and k * dt >= min_time_s:
            k_end = k
            break
        if progress is not None and k % PROGRESS_EVERY == 0:
            progress(phase, k / n)
    if len(switches) < 3:
        raise ConfigError(f"relay test: no sustained oscillation within {max_time_s:g} s "
                          f"(relay +{d1:g}/-{d2:g} A, hysteresis {1e3 * hysteresis_k:g} mK)")
    # whole periods of the second half: the slow hidden nodes have reached the periodic
    # steady state there
    half = [i for i in switches if i >= switches[-1] // 2]
    sw = half if len(half) >= 3 else switches[1:]
    amps = [0.5 * float(np.ptp(y_arr[i:j])) for i, j in itertools.pairwise(sw)]
    return {"period_s": float(np.mean(np.diff(np.array(sw)))) * dt,
            "amplitude_k": float(np.mean(amps)),
            "mean_y": float(np.mean(y_arr[sw[0]:sw[-1]])),
            "mean_u": float(np.mean(u_arr[sw[0]:sw[-1]])),
            "duration_s": float(k_end * dt)}


def relay_test(driver: Any, setpoint: float = 25.0, relay_a: float = 0.3,
               hysteresis_k: float = 0.01, periods: int = 4, min_time_s: float = 30.0,
               max_time_s: float = 120.0, gain_step_k: float = 0.5, preroll_s: float = 60.0,
               dt: float | None = None, progress: PhaseProgress | None = None
               ) -> dict[str, Any]:
    """Run the relay test on an open driver; returns its measurements and the FOPDT fitted from
    them (``"fopdt"``).

    Two symmetric relay runs of at least ``min_time_s`` each, at the setpoint and at
    setpoint + ``gain_step_k``: the first gives the oscillation (P_u, a), and the shift of the
    mean current between them the static gain K = Δ mean(T_c)/Δ mean(u). (Berner's asymmetric
    relay reads K off one run, mean(y)/mean(u); on a TEC, whose static gain is ~100× its gain at
    the relay frequency, both means are ~0 and that ratio is noise.)"""
    dt = driver_period(driver) if dt is None else dt
    u0 = _hold(driver, setpoint, dt, preroll_s, progress)
    lim = driver.limits.current_a
    d = min(relay_a, lim - abs(u0))
    one = _relay_phase(driver, setpoint, u0, d, d, hysteresis_k, periods, min_time_s,
                       max_time_s, dt, progress, "relay test 1/2")
    two = _relay_phase(driver, setpoint + gain_step_k, u0, d, d, hysteresis_k, periods,
                       min_time_s, max_time_s, dt, progress, "relay test 2/2")
    driver.set_current(u0)
    du = two["mean_u"] - one["mean_u"]
    gain = (two["mean_y"] - one["mean_y"]) / du if abs(du) > 1e-9 else math.nan
    a, pu = one["amplitude_k"], one["period_s"]
    model = fopdt_from_relay(gain, a, d, hysteresis_k, pu)
    return {"bias_a": u0, "relay_a": d, "hysteresis_k": hysteresis_k,
            "period_s": pu, "amplitude_k": a, "static_gain_k_per_a": gain,
            "ultimate_gain_a_per_k": 4.0 * d / (math.pi * math.sqrt(max(a * a - hysteresis_k ** 2,
                                                                      1e-12))),
            "mean_current_a": [one["mean_u"], two["mean_u"]],
            "duration_s": one["duration_s"] + two["duration_s"], "setpoint_c": setpoint,
            "fopdt": model}


def fit_fopdt(t: np.ndarray, y: np.ndarray, du: float) -> Fopdt:
    """Least-squares FOPDT to a step response ``y`` (deviation from the start, K) of a current
    step ``du`` (A) at t = 0."""
    from scipy.optimize import least_squares

    def model(p: np.ndarray) -> np.ndarray:
        k, tau, lag = p
        tt = np.maximum(t - lag, 0.0)
        return k * du * (1.0 - np.exp(-tt / tau))

    k0 = float(y[-1] / du) if du != 0 else 1.0
    tau0 = max(float(t[np.argmax(np.abs(y) >= 0.63 * abs(y[-1]))]), 0.05)
    sol = least_squares(lambda p: model(p) - y, [k0, tau0, 0.05],
                        bounds=([1e-6, 1e-3, 0.0], [np.inf, 1e3, t[-1] / 2]), loss="soft_l1",
                        f_scale=0.005)
    k, tau, lag = (float(v) for v in sol.x)
    return Fopdt(k, tau, lag)


def step_test(driver: Any, setpoint: float = 25.0, step_fraction: float = 0.1,
              duration_s: float = 30.0, preroll_s: float = 60.0, dt: float | None = None,
              progress: PhaseProgress | None = None) -> dict[str, Any]:
    """Open-loop current step of ``step_fraction`` of the limit from the held setpoint; returns
    the raw record summary and the fitted FOPDT (``"fopdt"``)."""
    dt = driver_period(driver) if dt is None else dt
    u0 = _hold(driver, setpoint, dt, preroll_s, progress)
    lim = driver.limits.current_a
    du = step_fraction * lim
    if u0 + du > lim:
        du = -du
    driver.set_target(None)  # open loop from here: the watch's setpoint-free rules only
    clock = driver.clock
    t0 = clock.now()
    n = round(duration_s / dt)
    y = np.empty(n)
    y0 = []
    for k in range(n):
        clock.sleep_until(t0 + k * dt)
        s = driver.read()
        y[k] = s.tc
        if k == 0:
            y0.append(s.tc)
            driver.set_current(u0 + du)
        if progress is not None and k % PROGRESS_EVERY == 0:
            progress("step test", k / n)
    driver.set_current(u0)
    t = np.arange(n) * dt
    base = float(y0[0])
    model = fit_fopdt(t[1:] - dt, y[1:] - base, du)
    return {"bias_a": u0, "step_a": du, "duration_s": duration_s, "setpoint_c": setpoint,
            "fopdt": model}


def autotune(driver: Any, method: str = "relay", rule: str = "amigo", setpoint: float = 25.0,
             dt: float | None = None, progress: PhaseProgress | None = None,
             **test_options: Any) -> TuneResult:
    """Run the identification test on an *open* driver at the period ``dt`` (s; None:
    :func:`driver_period`) and derive the gains by ``rule`` for that period (unverified:
    :func:`tune_verified` adds the closed-loop check)."""
    dt = driver_period(driver) if dt is None else dt
    if method == "relay":
        test = relay_test(driver, setpoint, dt=dt, progress=progress, **test_options)
    elif method == "step":
        test = step_test(driver, setpoint, dt=dt, progress=progress, **test_options)
    else:
        raise ConfigError(f"unknown tuning method {method!r}; choose one of {', '.join(METHODS)}")
    model: Fopdt = test.pop("fopdt")
    return tuning_from_model(model, method, rule, dt, float(driver.limits.current_a), test)


class AutotunedPid(Controller):
    """The PID with autotuned gains, back-calculation anti-windup, derivative filter and the
    rule's setpoint weight b.

    The weight is realised as its exact two-degree-of-freedom equivalent, a setpoint prefilter
    F(s) = (b·Ti·s + 1)/(Ti·s + 1) in front of a unit-weight PID (for the P and I paths
    Kp(b r − y) + Ki∫(r − y) ≡ Kp(r_w − y) + Ki∫(r_w − y) with r_w = F r). Written as
    Kp(b r − y) in absolute units, b < 1 would need an integrator of Kp(1 − b)·Δr (14 A for a 2 K
    step at Kp 7 A/K) that the PID's ±limit integrator clamp does not allow.
    """

    name = "autotuned-pid"

    def __init__(self, tuning: TuneResult) -> None:
        super().__init__()
        self.tuning = tuning
        self.pid = tuning.make_pid()
        self.b = float(tuning.setpoint_weight)
        # the prefilter's time constant: Ti (the exact equivalent of the weight b), or a searched
        # tuning's own
        self.prefilter_s = (tuning.prefilter_s if tuning.prefilter_s is not None
                            else tuning.kp / tuning.ki if tuning.ki > 0 else math.inf)
        self.r_f = 0.0

    def reset(self, measurement: float, current: float) -> None:
        self.r_f = measurement
        self.pid.reset(current)

    def update(self, setpoint: float, measurement: float, current: float, dt: float) -> float:
        a = math.exp(-dt / self.prefilter_s) if math.isfinite(self.prefilter_s) else 1.0
        self.r_f = a * self.r_f + (1.0 - a) * setpoint
        r_w = self.b * setpoint + (1.0 - self.b) * self.r_f
        u = float(self.pid.update(r_w, measurement, dt))
        self.last = {"u_fb": u, "u_ff": 0.0, "alpha_ff": 0.0}
        return u


def _build_autotuned(res: ControllerResources, _state: object) -> Controller:
    assert res.tuning is not None  # the registry checks GAINS
    return AutotunedPid(res.tuning)


register(ControllerSpec("autotuned-pid", frozenset({GAINS}), _build_autotuned,
                        "the PID a commercial TEC controller gives itself: relay test + AMIGO "
                        "(tecctl tune)"))
