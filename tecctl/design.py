"""Excitation designed per module for a short line calibration (issue 20): a probe, then a design.

1. **Probe** (:func:`run_probe`, about 20 s on the driver): the output on at 0 A, then a small
   current doublet (+a, then -a) and back to 0. :func:`fit_probe` fits the response with two
   first-order modes driven by ``I`` and ``I²`` (the Peltier term and the Joule term), from a free
   initial state (a board starts wherever it is)::

       Tc(k) = T0 + Σ_i [ c_i a_i^k + (h_i * (b1_i I + b2_i I²))(k) ],  a_i = exp(-dt / τ_i)

   by variable projection: for each pair (τ_fast, τ_slow) on a log grid the rest is linear least
   squares; the best pair is refined on a finer grid. Out of it: the two time constants, the
   static map ``Tc_ss(I) = T0 + K1 I + K2 I²`` (so the holding current of any operating point)
   and a dynamic model to predict what a designed current does to the cold side.

2. **Design** (:func:`design_profile`). The criterion (README "A two-minute line calibration"):
   a crest-factor-minimised multisine per run whose *predicted cold-side response* is flat over
   the band ω ∈ [1/(5 τ_slow), 3/τ_fast] (rad/s), clipped to what one run and the fit's sampling
   can carry (f ≥ 1/run length, f ≤ :data:`F_MAX_HZ`), centred on the holding current of each of
   the controller's operating points, scaled as large as both constraints allow: the current
   inside ±``limit_fraction`` × the limit, the predicted cold side inside ±``window_fraction`` ×
   the window around the operating point. Flat in temperature, not in current: every
   frequency of the band then moves the measured node by the same amount, so no part of the band
   drowns in the sensor noise while the low frequencies (where the gain is large) would push the
   cold side out of its window.

Everything is seeded; nothing sleeps (the driver's clock paces the probe).
"""

from __future__ import annotations

import math
from collections.abc import Generator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from tecctl.errors import ConfigError
from tecctl.profiles import Profile, Run

if TYPE_CHECKING:
    from tecctl.sweep import Step

#: highest multisine frequency (Hz): half the Nyquist frequency of the surrogate's 0.5 s rows,
#: so every tone survives its decimation
F_MAX_HZ = 0.5
#: most tones per run (crest-factor minimisation and the fit gain little from more)
MAX_TONES = 60
#: the probe: a sizing step of PROBE_MIN_A for PROBE_SIZING_S, then the doublet: seconds at 0 A,
#: at +a, at -a, at 0 A again, with a sized to move the cold side about PROBE_TARGET_K
PROBE_MIN_A = 0.02
PROBE_SIZING_S = 3.0
PROBE_PHASES_S = (2.0, 6.0, 6.0, 6.0, 3.0)
PROBE_TARGET_K = 1.0
#: the square wave's half period (s) and its amplitude over the doublet's: fast enough that the
#: linear response averages out, so the cold side's shift is the Joule (I²) term's
PROBE_SQUARE_HALF_S = 0.5
PROBE_SQUARE_RATIO = 3.0
TAU_FAST_RANGE_S = (0.02, 4.0)
TAU_SLOW_RANGE_S = (0.5, 200.0)


@dataclass
class ProbeFit:
    """The probe's two-mode model. ``tau_s`` (2,), fast first; ``b_lin``, ``b_quad`` (2,): each
    mode's static gain to I (K/A) and to I² (K/A²); ``t_rest_c``: the cold side at 0 A, settled."""

    tau_s: np.ndarray
    b_lin: np.ndarray
    b_quad: np.ndarray
    t_rest_c: float
    rmse_mk: float
    at_bounds: list[str] = field(default_factory=list)

    @property
    def tau_fast_s(self) -> float:
        return float(self.tau_s[0])

    @property
    def tau_slow_s(self) -> float:
        return float(self.tau_s[1])

    @property
    def gain_k_per_a(self) -> float:
        """Static gain dTc/dI at 0 A (K/A; positive heats the cold side)."""
        return float(self.b_lin.sum())

    def steady_tc(self, current: float | np.ndarray) -> Any:
        """The settled cold side (°C) at a held ``current`` (A)."""
        i = np.asarray(current, dtype=float)
        return self.t_rest_c + self.b_lin.sum() * i + self.b_quad.sum() * i * i

    def hold_current(self, tc: float, limit_a: float) -> float:
        """The current (A) that holds the cold side at ``tc`` by the static map: the root nearest
        zero, clipped to ±``limit_a`` (the map's extremum where ``tc`` is out of its reach)."""
        k1, k2 = float(self.b_lin.sum()), float(self.b_quad.sum())
        d = tc - self.t_rest_c
        if abs(k2) < 1e-12:
            i = d / k1 if abs(k1) > 1e-12 else 0.0
        else:
            disc = k1 * k1 + 4.0 * k2 * d
            if disc < 0:
                i = -k1 / (2.0 * k2)  # out of reach: the extremum comes nearest
            else:
                roots = ((-k1 + math.sqrt(disc)) / (2 * k2), (-k1 - math.sqrt(disc)) / (2 * k2))
                i = min(roots, key=abs)
        return float(np.clip(i, -limit_a, limit_a))

    def predict(self, current: np.ndarray, dt: float, start_current: float | None = None
                ) -> np.ndarray:
        """The cold side (n,) under ``current`` (n,) held for ``dt`` each, from the steady state
        at ``start_current`` (default ``current[0]``); Tc[k] is the value before current[k]."""
        i0 = float(current[0]) if start_current is None else start_current
        a = np.exp(-dt / self.tau_s)
        x = self.b_lin * i0 + self.b_quad * i0 * i0  # (2,) settled modes
        out = np.empty(len(current))
        for k, amps in enumerate(current):
            out[k] = self.t_rest_c + x.sum()
            x = a * x + (1 - a) * (self.b_lin * amps + self.b_quad * amps * amps)
        return out

    def to_dict(self) -> dict[str, Any]:
        return {"tau_fast_s": self.tau_fast_s, "tau_slow_s": self.tau_slow_s,
                "gain_k_per_a": self.gain_k_per_a, "gain2_k_per_a2": float(self.b_quad.sum()),
                "b_lin": self.b_lin.tolist(), "b_quad": self.b_quad.tolist(),
                "t_rest_c": self.t_rest_c, "rmse_mk": self.rmse_mk, "at_bounds": self.at_bounds}


def _filtered(u: np.ndarray, a: float) -> np.ndarray:
    """ZOH first-order response with unit static gain to ``u`` (n,), from 0: y[0] = 0,
    y[k+1] = a y[k] + (1 - a) u[k]."""
    from scipy.signal import lfilter

    return np.asarray(lfilter([0.0, 1.0 - a], [1.0, -a], u))


def _lstsq(tc: np.ndarray, current: np.ndarray, dt: float, taus: tuple[float, float]
           ) -> tuple[float, np.ndarray]:
    """(sum of squared residuals, coefficients) of the linear part for fixed time constants.
    Coefficients: [T0, c_fast, c_slow, b1_fast, b1_slow, b2_fast, b2_slow]."""
    k = np.arange(len(tc))
    cols: list[np.ndarray] = [np.ones(len(tc))]
    a = [math.exp(-dt / t) for t in taus]
    cols += [ai ** k for ai in a]
    cols += [_filtered(current, ai) for ai in a]
    cols += [_filtered(current * current, ai) for ai in a]
    x = np.stack(cols, axis=1)
    coef, *_ = np.linalg.lstsq(x, tc, rcond=None)
    r = tc - x @ coef
    return float(r @ r), coef


def fit_probe(tc: np.ndarray, current: np.ndarray, dt: float) -> ProbeFit:
    """Fit the two-mode model to a probe: ``tc`` (n,) measured before each ``current`` (n,) was
    applied for ``dt`` s. Raises :class:`ConfigError` when the response is too short or flat."""
    tc, current = np.asarray(tc, dtype=float), np.asarray(current, dtype=float)
    if len(tc) < 50 or len(tc) != len(current):
        raise ConfigError("probe: too few samples to fit the module's time constants")
    if np.ptp(current) <= 0:
        raise ConfigError("probe: the current never changed")

    def best_on(fast: np.ndarray, slow: np.ndarray) -> tuple[float, tuple[float, float]]:
        best = (math.inf, (float(fast[0]), float(slow[-1])))
        for tf in fast:
            for ts in slow:
                if ts < 2.0 * tf:
                    continue
                sse, _ = _lstsq(tc, current, dt, (float(tf), float(ts)))
                if sse < best[0]:
                    best = (sse, (float(tf), float(ts)))
        return best

    coarse_f = np.geomspace(*TAU_FAST_RANGE_S, 16)
    coarse_s = np.geomspace(*TAU_SLOW_RANGE_S, 20)
    _, (tf, ts) = best_on(coarse_f, coarse_s)
    for width in (1.6, 1.15):  # two finer grids around the best pair, inside the ranges
        fine_f = np.clip(np.geomspace(tf / width, tf * width, 7), *TAU_FAST_RANGE_S)
        fine_s = np.clip(np.geomspace(ts / width, ts * width, 7), *TAU_SLOW_RANGE_S)
        _, (tf, ts) = best_on(fine_f, fine_s)
    sse, coef = _lstsq(tc, current, dt, (tf, ts))
    if not np.all(np.isfinite(coef)):
        raise ConfigError("probe: the response could not be fitted (non-finite model)")
    at = [name for name, v, (lo, hi) in (("tau_fast_s", tf, TAU_FAST_RANGE_S),
                                          ("tau_slow_s", ts, TAU_SLOW_RANGE_S))
          if v <= lo * 1.01 or v >= hi / 1.01]
    # the current's share of the fitted response must stand out of the residual (the noise)
    driven = (coef[3] * _filtered(current, math.exp(-dt / tf))
              + coef[4] * _filtered(current, math.exp(-dt / ts)))
    if not np.ptp(driven) > 10.0 * math.sqrt(sse / len(tc)):
        raise ConfigError("probe: the cold side did not respond to the current (is the TEC "
                          "connected and the sensor on the module?)")
    return ProbeFit(tau_s=np.array([tf, ts]), b_lin=coef[3:5].copy(), b_quad=coef[5:7].copy(),
                    t_rest_c=float(coef[0]), rmse_mk=1e3 * math.sqrt(sse / len(tc)),
                    at_bounds=at)


def probe_current(amplitude: float, dt: float, limit_a: float) -> np.ndarray:
    """The probe after its sizing step (n,): :data:`PROBE_PHASES_S` at 0, +a, -a, a square wave
    of ±:data:`PROBE_SQUARE_RATIO` a (at most 0.3 x ``limit_a``), 0."""
    b = min(PROBE_SQUARE_RATIO * amplitude, 0.3 * limit_a)
    n_sq = round(PROBE_PHASES_S[3] / dt)
    half = max(1, round(PROBE_SQUARE_HALF_S / dt))
    square = b * np.where((np.arange(n_sq) // half) % 2 == 0, 1.0, -1.0)
    parts = [np.full(round(PROBE_PHASES_S[0] / dt), 0.0),
             np.full(round(PROBE_PHASES_S[1] / dt), amplitude),
             np.full(round(PROBE_PHASES_S[2] / dt), -amplitude), square,
             np.full(round(PROBE_PHASES_S[4] / dt), 0.0)]
    return np.concatenate(parts)


def probe_amplitude(gain_k_per_a: float, limit_a: float, target_k: float = PROBE_TARGET_K
                    ) -> float:
    """The doublet's amplitude (A) that moves the cold side about ``target_k`` by a (lower-bound)
    gain estimate: within [:data:`PROBE_MIN_A`, 0.3 x ``limit_a``]."""
    g = max(abs(gain_k_per_a), 1e-3)
    return float(np.clip(target_k / g, PROBE_MIN_A, 0.3 * limit_a))


@dataclass
class Probe:
    """What the probe ran and measured, and its fit. Arrays (n,)."""

    t_s: np.ndarray
    current_a: np.ndarray
    tc_c: np.ndarray
    period_s: float
    fit: ProbeFit

    @property
    def duration_s(self) -> float:
        return len(self.t_s) * self.period_s

    def to_dict(self) -> dict[str, Any]:
        return {"duration_s": self.duration_s, "period_s": self.period_s,
                "amplitude_a": float(np.max(np.abs(self.current_a))), **self.fit.to_dict(),
                "samples": {"t_s": np.round(self.t_s, 4).tolist(),
                            "i_set_a": np.round(self.current_a, 5).tolist(),
                            "tc_c": np.round(self.tc_c, 5).tolist()}}


def run_probe(driver: Any, limit_a: float, period: float = 0.1) -> Probe:
    """Run the probe on an *open* driver and fit it: a sizing step of :data:`PROBE_MIN_A` (its
    response over :data:`PROBE_SIZING_S` s bounds the gain from below), then the doublet sized by
    it (:func:`probe_amplitude`). The caller owns the driver's context (which disables the output
    on every exit); the output is disabled again when the probe ends."""
    from tecctl.sweep import drive

    return drive(probe_steps(driver, limit_a, period), driver.clock)


def probe_steps(driver: Any, limit_a: float, period: float = 0.1
                ) -> Generator[Step, float, Probe]:
    """:func:`run_probe` as steps (:func:`tecctl.sweep.drive`; a station runs several modules'
    probes on one bus, :mod:`tecctl.station_sweep`)."""
    from tecctl.sweep import SLOT, START, At

    yield SLOT
    driver.start_run(None)  # from wherever the module is: the fit's initial state is free
    driver.set_current(0.0)
    driver.enable_output()
    tc: list[float] = []
    applied: list[float] = []
    t0 = yield START
    try:
        n_size = round(PROBE_SIZING_S / period)
        for amps in [0.0] + [PROBE_MIN_A] * n_size:
            yield At(t0 + len(tc) * period)
            tc.append(driver.read().tc)
            applied.append(driver.set_current(amps))
        # lower bound of the static gain: the rise so far (the slow mode has not settled)
        rise = float(np.mean(tc[-3:]) - np.mean(tc[:2]))
        amplitude = probe_amplitude(rise / PROBE_MIN_A, limit_a)
        for amps in probe_current(amplitude, period, limit_a):
            yield At(t0 + len(tc) * period)
            tc.append(driver.read().tc)
            applied.append(driver.set_current(float(amps)))
        yield SLOT
    finally:
        driver.disable_output()
    cur, meas = np.asarray(applied), np.asarray(tc)
    return Probe(t_s=np.arange(len(meas)) * period, current_a=cur, tc_c=meas, period_s=period,
                 fit=fit_probe(meas, cur, period))


# -- the design ------------------------------------------------------------------------------
@dataclass(frozen=True)
class DesignSpec:
    """The ``[design]`` table of a designed profile (``profiles/line.toml``)."""

    duration_s: float = 120.0
    run_s: float = 30.0  # target length of one run (at least two runs: the grey-box holds one out)
    operating_points_c: tuple[float, ...] = (25.0, 27.0, 24.0, 26.0)
    window_k: float = 1.5  # the cold side stays within ± this of the run's operating point
    window_fraction: float = 0.6  # of the window the probe's prediction may use (its error)
    limit_fraction: float = 0.95  # of the current limit the command may use

    @classmethod
    def from_doc(cls, d: dict[str, Any]) -> DesignSpec:
        ops = tuple(float(v) for v in d.get("operating_points", cls.operating_points_c))
        return cls(duration_s=float(d.get("duration", cls.duration_s)),
                   run_s=float(d.get("run_s", cls.run_s)), operating_points_c=ops,
                   window_k=float(d.get("window_k", cls.window_k)),
                   window_fraction=float(d.get("window_fraction", cls.window_fraction)),
                   limit_fraction=float(d.get("limit_fraction", cls.limit_fraction)))


def band_hz(fit: ProbeFit, run_s: float) -> tuple[float, float]:
    """The multisine band (Hz): ω ∈ [1/(5 τ_slow), 3/τ_fast], clipped to [1/run_s, F_MAX_HZ]."""
    lo = max(1.0 / (5.0 * fit.tau_slow_s) / (2 * math.pi), 1.0 / run_s)
    hi = min(3.0 / fit.tau_fast_s / (2 * math.pi), F_MAX_HZ)
    return lo, max(hi, lo)


def tone_frequencies(lo: float, hi: float, run_s: float) -> np.ndarray:
    """Harmonics of 1/run_s inside [lo, hi], log-spaced when there are more than MAX_TONES."""
    f0 = 1.0 / run_s
    harmonics = np.arange(max(1, math.ceil(lo / f0 - 1e-9)), math.floor(hi / f0 + 1e-9) + 1)
    if len(harmonics) == 0:
        harmonics = np.array([max(1, round(lo / f0))])
    if len(harmonics) > MAX_TONES:
        pick = np.unique(np.round(np.geomspace(harmonics[0], harmonics[-1], MAX_TONES)))
        harmonics = pick.astype(int)
    return harmonics * f0


def _linear_gain(fit: ProbeFit, f_hz: np.ndarray, i0: float) -> np.ndarray:
    """|dTc/dI| (K/A) of the probe model, linearised at ``i0``, at ``f_hz``."""
    w = 2 * math.pi * np.asarray(f_hz)[:, None]
    b = fit.b_lin + 2.0 * fit.b_quad * i0  # (2,) each mode's small-signal gain
    g = (b[None, :] / (1 + 1j * w * fit.tau_s[None, :])).sum(axis=1)
    return np.maximum(np.abs(g), 1e-9)


def multisine(freqs: np.ndarray, amplitudes: np.ndarray, n: int, dt: float,
              rng: np.random.Generator, iterations: int = 40) -> np.ndarray:
    """A multisine (n,) of the given tones whose crest factor is minimised by the iterative
    clipping of Van der Ouderaa et al. (1988): clip the peaks, keep the phases of the clipped
    signal, restore the amplitudes; the best (lowest-peak) signal is returned, scaled to peak 1."""
    t = np.arange(n) * dt
    phases = rng.uniform(0, 2 * np.pi, len(freqs))

    def synth(ph: np.ndarray) -> np.ndarray:
        return (amplitudes[:, None] * np.cos(2 * np.pi * freqs[:, None] * t[None, :]
                                             + ph[:, None])).sum(axis=0)

    basis_c = np.cos(2 * np.pi * freqs[:, None] * t[None, :])
    basis_s = np.sin(2 * np.pi * freqs[:, None] * t[None, :])
    best = synth(phases)
    best_peak = float(np.max(np.abs(best)))
    x = best
    for _ in range(iterations):
        peak = float(np.max(np.abs(x)))
        clipped = np.clip(x, -0.8 * peak, 0.8 * peak)
        # the phase of each tone in the clipped signal (projection on the tone's basis)
        phases = np.arctan2(-(basis_s @ clipped), basis_c @ clipped)
        x = synth(phases)
        p = float(np.max(np.abs(x)))
        if p < best_peak:
            best, best_peak = x, p
    return best / (best_peak or 1.0)


def design_runs(fit: ProbeFit, spec: DesignSpec, limit_a: float, dt: float,
                rng: np.random.Generator) -> tuple[list[Run], dict[str, Any]]:
    """The designed runs and the design's record (band, tones, scale, predicted excursions)."""
    n_runs = max(2, round(spec.duration_s / spec.run_s))
    run_s = spec.duration_s / n_runs
    n = round(run_s / dt)
    if n < 20:
        raise ConfigError(f"design: runs of {run_s:g} s are too short")
    lo, hi = band_hz(fit, run_s)
    freqs = tone_frequencies(lo, hi, run_s)
    cap = spec.limit_fraction * limit_a
    window = spec.window_fraction * spec.window_k
    runs: list[Run] = []
    rows: list[dict[str, Any]] = []
    for j in range(n_runs):
        op = spec.operating_points_c[j % len(spec.operating_points_c)]
        i_hold = fit.hold_current(op, cap)
        amps = 1.0 / _linear_gain(fit, freqs, i_hold)  # flat predicted Tc spectrum
        shape = multisine(freqs, amps, n, dt, rng)  # peak 1
        scale = max(0.0, cap - abs(i_hold))  # the current limit
        bound = "current"
        for _ in range(30):  # shrink until the predicted cold side stays in its window
            cur = i_hold + scale * shape
            pred = fit.predict(cur, dt, start_current=i_hold)
            dev = float(np.max(np.abs(pred - op)))
            if dev <= window or scale < 1e-4:
                break
            # the static offset (Joule heating, an imprecise hold) is not shrunk by the scale:
            # re-centre on the predicted mean, then shrink the swing
            i_hold = float(np.clip(i_hold - (float(np.mean(pred)) - op)
                                   / max(abs(fit.gain_k_per_a), 1e-6), -cap, cap))
            scale = min(0.85 * scale, max(0.0, cap - abs(i_hold)))
            bound = "window"
        cur = np.clip(i_hold + scale * shape, -cap, cap)
        pred = fit.predict(cur, dt, start_current=i_hold)
        runs.append(Run("multisine", n * dt, op,
                        {"designed": True, "operating_point_c": op, "hold_a": round(i_hold, 5),
                         "swing_a": round(scale, 5), "tones": len(freqs)}, cur))
        rows.append({"operating_point_c": op, "hold_a": i_hold, "swing_a": scale, "bound": bound,
                     "predicted_tc_range_c": [float(pred.min()), float(pred.max())],
                     "crest_factor": float(np.max(np.abs(cur - cur.mean()))
                                           / (np.std(cur) or 1.0))})
    record = {"criterion": "crest-factor-minimised multisine, flat predicted cold-side spectrum "
                           "over w in [1/(5 tau_slow), 3/tau_fast], clipped to [1/run, "
                           f"{F_MAX_HZ:g} Hz]; current <= {spec.limit_fraction:g} x limit, "
                           f"predicted Tc within {spec.window_fraction:g} x window",
              "band_hz": [lo, hi], "tones_hz": freqs.tolist(), "run_s": n * dt,
              "window_k": spec.window_k, "limit_a": limit_a, "runs": rows,
              "spec": {k: (list(v) if isinstance(v, tuple) else v)
                       for k, v in spec.__dict__.items()}}
    return runs, record


def design_profile(doc: dict[str, Any], source: str, probe: Probe, limit_a: float,
                   seed: int | None = None, duration: float | None = None
                   ) -> tuple[Profile, dict[str, Any]]:
    """The profile a ``[design]`` document gives this module (``probe``): (profile, record).
    ``duration`` overrides the table's (``excite --duration``)."""
    spec = DesignSpec.from_doc(dict(doc.get("design") or {}))
    if duration is not None:
        spec = DesignSpec(**{**spec.__dict__, "duration_s": float(duration)})
    period = float(doc.get("sample_period", 0.1))
    seed = int(doc.get("seed", 0)) if seed is None else seed
    runs, record = design_runs(probe.fit, spec, limit_a, period, np.random.default_rng(seed))
    name = str(doc.get("name", "line"))
    return Profile(name, str(doc.get("description", "")), period, seed, runs, source), record


def check_design_doc(doc: dict[str, Any], source: str) -> None:
    """Check a designed profile's document against its schema (one :class:`ConfigError` line)."""
    from tecctl.inputs.documents import ProfileDoc
    from tecctl.inputs.schema import validate

    validate(ProfileDoc, doc, source,
             phrase=lambda loc: "bad [design] table" if loc[:1] == ("design",) else None)


def is_designed(doc: dict[str, Any]) -> bool:
    """Whether a profile document is designed per module (has a ``[design]`` table)."""
    return "design" in doc


@dataclass(frozen=True)
class ProfileChoice:
    """A profile as a sweep starts it: its document and source, and either the fixed profile
    (``profile``) or, for a designed one, None until a probe of the module designs it; the
    name, seed and sample period are known either way."""

    doc: dict[str, Any]
    source: str
    profile: Profile | None
    name: str
    seed: int
    period: float


def choose_profile(profile: str, *, seed: int | None, duration: float | None,
                   max_current: float) -> ProfileChoice:
    """Read and check ``profile`` (a name or a path): a fixed profile is built now, a designed
    one only checked (its runs come from :func:`design_profile` after the probe)."""
    from pathlib import Path

    from tecctl.profiles import build_profile, read_profile_doc

    doc, source = read_profile_doc(profile)
    if is_designed(doc):
        check_design_doc(doc, source)
        return ProfileChoice(doc, source, None, str(doc.get("name", Path(source).stem)),
                             int(doc.get("seed", 0)) if seed is None else seed,
                             float(doc.get("sample_period", 0.1)))
    prof = build_profile(doc, source, seed=seed, duration=duration, max_current=max_current)
    return ProfileChoice(doc, source, prof, prof.name, prof.seed, prof.sample_period)
