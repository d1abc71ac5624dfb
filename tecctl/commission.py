"""Commissioning: the checks a board passes before anything drives its module (``tecctl check``,
and implicitly, quickly, at the start of ``excite``, ``tune`` and ``control`` on a board).

On an *open* driver, output off, then a small bounded pulse:

1. **sensor** (output off, ``sensor_s``): the reading rate the link achieves, the sensor noise
   (RMS about a straight-line fit, so a slow drift is not noise) and plausibility (a number
   inside the Tc window: the driver's own trip, reported here as a failed check);
2. **current readback**: during the pulse the board must report the commanded current
   (within ``readback_tol_a`` + 5 %); an open output or a wrong range shows here;
3. **polarity**: a ``pulse_a`` current (tecctl's sign: + heats) for at most ``pulse_max_s``,
   stopped as soon as the cold side's departure from its pre-pulse trend is clear — beyond
   ``max(sign_k, 6 x noise)`` on ``confirm`` consecutive readings — or at ``abort_k``. A pulse that
   cools is a module wired the wrong way round; one that moves nothing, a sensor that does not
   see the module.

At the check's defaults (±0.3 A for ≤ 1 s) it costs a board about a second and moves its cold
side a few tens of mK (measured: ``benchmarks/polarity.py``). The output is off again when
:func:`commission` returns or raises.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from tecctl.driver import Driver
from tecctl.errors import LimitTrip


@dataclass(frozen=True)
class CheckSettings:
    """The check's bounds and pass criteria (s, Hz, K, A)."""

    sensor_s: float = 0.3
    baseline_s: float = 0.2
    dt: float = 0.01
    min_rate_hz: float = 10.0
    max_noise_k: float = 0.05
    pulse_a: float = 0.3
    pulse_max_s: float = 1.0
    readback_tol_a: float = 0.03
    sign_k: float = 0.02
    confirm: int = 3
    abort_k: float = 0.5


@dataclass
class CheckItem:
    name: str
    ok: bool
    value: str
    detail: str = ""


@dataclass
class CheckResult:
    """What :func:`commission` found: ``items`` in order, the ``polarity`` the pulse showed
    (``normal``: it heated as commanded, ``reversed``, or ``unknown``), the largest departure of
    the cold side from its start during the check (``excursion_k``) and, when it failed, the one
    line that names the fix (``fix``)."""

    driver: str
    configured_polarity: str
    items: list[CheckItem] = field(default_factory=list)
    polarity: str = "unknown"
    excursion_k: float = 0.0
    duration_s: float = 0.0
    fix: str | None = None

    @property
    def ok(self) -> bool:
        return all(i.ok for i in self.items) and self.polarity == "normal"

    def failure(self) -> str:
        """The first failed item and its fix, one line."""
        bad = next((i for i in self.items if not i.ok), None)
        what = f"{bad.name}: {bad.detail or bad.value}" if bad is not None else "polarity unknown"
        return what + (f"; {self.fix}" if self.fix else "")

    def summary(self) -> str:
        return ", ".join(f"{i.name} {i.value}" for i in self.items)

    def to_dict(self) -> dict[str, Any]:
        return {"ok": self.ok, "driver": self.driver, "polarity": self.polarity,
                "configured_polarity": self.configured_polarity,
                "excursion_k": self.excursion_k, "duration_s": self.duration_s, "fix": self.fix,
                "items": [asdict(i) for i in self.items]}


def _noise(t: np.ndarray, y: np.ndarray) -> tuple[float, np.ndarray]:
    """RMS about the least-squares line, and the line's coefficients (slope, intercept)."""
    if len(t) < 3:
        return 0.0, np.array([0.0, float(y[-1])])
    coef = np.polyfit(t, y, 1)
    return float(np.sqrt(np.mean((y - np.polyval(coef, t)) ** 2))), coef


def commission(driver: Driver, settings: CheckSettings | None = None) -> CheckResult:
    """Run the checks on an *open* driver (see the module docstring); returns what they found.
    The output is disabled on every way out; a fault of the link itself propagates."""
    cfg = settings or CheckSettings()
    res = CheckResult(driver.name, driver.polarity)
    clock = driver.clock
    t_start = clock.now()
    times: list[float] = []
    temps: list[float] = []
    try:
        _sensor(driver, cfg, res, times, temps)
        if all(i.ok for i in res.items):
            _pulse(driver, cfg, res, times, temps)
    finally:
        driver.disable_output()
        res.duration_s = clock.now() - t_start
        if temps:
            res.excursion_k = float(np.max(np.abs(np.array(temps) - temps[0])))
    return res


def _sensor(driver: Driver, cfg: CheckSettings, res: CheckResult, times: list[float],
            temps: list[float]) -> None:
    clock = driver.clock
    driver.disable_output()
    t0 = clock.now()
    currents = []
    k = 0
    try:
        while clock.now() - t0 < cfg.sensor_s:
            clock.sleep_until(t0 + k * cfg.dt)
            s = driver.read()
            times.append(clock.now())
            temps.append(s.tc)
            currents.append(s.current)
            k += 1
    except LimitTrip as exc:
        res.items.append(CheckItem("sensor", False, "implausible", str(exc)))
        res.fix = "check the thermistor and its wiring, and the --tc-min/--tc-max window"
        return
    span = times[-1] - times[0]
    rate = (len(times) - 1) / span if span > 0 else 0.0
    res.items.append(CheckItem(
        "reading rate", rate >= cfg.min_rate_hz, f"{rate:.0f} Hz",
        "" if rate >= cfg.min_rate_hz else f"{rate:.1f} Hz, under the {cfg.min_rate_hz:g} Hz a "
                                           "loop needs: check the link (baud, timeout)"))
    noise, _ = _noise(np.array(times), np.array(temps))
    res.items.append(CheckItem(
        "sensor noise", noise <= cfg.max_noise_k, f"{1e3 * noise:.1f} mK rms",
        "" if noise <= cfg.max_noise_k else f"{1e3 * noise:.0f} mK rms, over "
                                            f"{1e3 * cfg.max_noise_k:g} mK: a loose sensor?"))
    lim = driver.limits
    res.items.append(CheckItem("reading", True, f"{temps[-1]:.2f} °C in "
                                                f"[{lim.tc_min_c:g}, {lim.tc_max_c:g}]"))
    idle = float(np.max(np.abs(currents)))
    ok = idle <= cfg.readback_tol_a
    res.items.append(CheckItem("current, output off", ok, f"{idle:.3f} A",
                               "" if ok else f"the board reports {idle:.3f} A with its output "
                                             "off: check the output stage"))
    if not all(i.ok for i in res.items) and res.fix is None:
        res.fix = "fix the board or its link before driving the module"


def _pulse(driver: Driver, cfg: CheckSettings, res: CheckResult, times: list[float],
           temps: list[float]) -> None:
    clock = driver.clock
    amps = min(cfg.pulse_a, driver.limits.current_a)
    driver.set_current(0.0)
    driver.enable_output()
    t0 = clock.now()
    k = 0
    while clock.now() - t0 < cfg.baseline_s:  # output on at 0 A: the trend before the pulse
        clock.sleep_until(t0 + k * cfg.dt)
        s = driver.read()
        times.append(clock.now())
        temps.append(s.tc)
        k += 1
    noise, trend = _noise(np.array(times), np.array(temps))
    threshold = max(cfg.sign_k, 6.0 * noise)
    driver.set_current(amps)
    t_pulse = clock.now()
    readback: list[float] = []
    streak, sign, moved, k = 0, 0.0, 0.0, 1
    while clock.now() - t_pulse < cfg.pulse_max_s:
        clock.sleep_until(t_pulse + k * cfg.dt)
        k += 1
        s = driver.read()
        now = clock.now()
        times.append(now)
        temps.append(s.tc)
        readback.append(s.current)
        moved = s.tc - float(np.polyval(trend, now))
        this = float(np.sign(moved)) if abs(moved) > threshold else 0.0
        streak = streak + 1 if this != 0.0 and this == sign else (1 if this != 0.0 else 0)
        sign = this
        if streak >= cfg.confirm or abs(moved) > cfg.abort_k:
            break
    driver.set_current(0.0)
    driver.disable_output()
    took = clock.now() - t_pulse
    seen = float(np.median(readback)) if readback else float("nan")
    tol = cfg.readback_tol_a + 0.05 * amps
    ok = abs(seen - amps) <= tol
    res.items.append(CheckItem(
        "current readback", ok, f"{seen:+.3f} A for {amps:+.3f} A",
        "" if ok else f"the board reports {seen:+.3f} A for {amps:+.3f} A commanded (beyond "
                      f"{tol:.3f} A): an open output, a wrong range or a current limit"))
    if sign == 0.0:
        res.polarity = "unknown"
        res.items.append(CheckItem(
            "polarity", False, "no response",
            f"a {amps:+.2f} A pulse for {took:.2f} s moved the cold side {1e3 * moved:+.0f} mK "
            f"(under {1e3 * threshold:.0f} mK)"))
        res.fix = ("the sensor does not see this module, or no current flows through it: check "
                   "the thermistor's placement and the TEC wiring")
        return
    # the pulse's sign in the board's own frame: what the wiring does, whatever --polarity said
    heats = sign > 0
    res.polarity = "normal" if heats else "reversed"
    verb = "heated" if heats else "cooled"
    res.items.append(CheckItem(
        "polarity", heats, f"{res.polarity}",
        f"a {amps:+.2f} A pulse {verb} the cold side by {1e3 * abs(moved):.0f} mK in "
        f"{took:.2f} s"))
    if not heats:
        res.fix = ("the module's leads are reversed: swap them, or pass --polarity reversed"
                   if driver.polarity == "normal" else
                   "with --polarity reversed the pulse cools: the leads are not reversed, drop "
                   "--polarity reversed")
