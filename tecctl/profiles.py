"""Excitation profiles: TOML files describing one or more runs of a current waveform.

A profile is either an explicit list of runs::

    name = "sine"
    description = "..."
    sample_period = 0.1        # s between logged samples (the command is held in between)
    seed = 1
    [[runs]]
    kind = "sine"              # one of WAVEFORMS
    duration = 60              # s
    initial_tc = 25.0          # °C, where the simulator starts the run (optional)
    amplitude = 1.0            # kind-specific parameters ...

or designed per module from a probe of it (``[design]``, :mod:`tecctl.design`; the ``line``
profile), or a generated mix (the paper's calibration recipe, section 4.1)::

    [generate]
    runs = 80
    duration = [30, 120]       # s, uniform
    initial_tc = [15, 40]      # °C, uniform
    families = ["step", "sine", "ramp", "telegraph", "chirp", "random_walk"]
    amplitude = [0.3, 1.5]     # A, uniform

Every waveform is clipped to ±``max_current`` (1.5 A by default).
"""

from __future__ import annotations

import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from tecctl.errors import ConfigError
from tecctl.inputs import parse_toml, read_text

Gen = Callable[[int, float, dict[str, Any], np.random.Generator], np.ndarray]


def _p(params: dict[str, Any], key: str, default: float) -> float:
    v = params.get(key, default)
    if not isinstance(v, int | float) or isinstance(v, bool):
        raise ConfigError(f"profile parameter {key!r} must be a number, got {v!r}")
    return float(v)


def _step(n: int, dt: float, p: dict[str, Any], rng: np.random.Generator) -> np.ndarray:
    """Levels held for equal parts of the run (``levels``), or 0 -> ``amplitude`` at ``at`` s."""
    if "levels" in p:
        levels = np.asarray(p["levels"], dtype=float)
        return levels[np.minimum((np.arange(n) * len(levels)) // n, len(levels) - 1)]
    at = _p(p, "at", 0.2 * n * dt)
    out = np.full(n, _p(p, "offset", 0.0))
    out[np.arange(n) * dt >= at] += _p(p, "amplitude", 1.0)
    return out


def _sine(n: int, dt: float, p: dict[str, Any], rng: np.random.Generator) -> np.ndarray:
    t = np.arange(n) * dt
    return _p(p, "offset", 0.0) + _p(p, "amplitude", 1.0) * np.sin(
        2 * np.pi * _p(p, "frequency", 0.05) * t + _p(p, "phase", 0.0))


def _ramp(n: int, dt: float, p: dict[str, Any], rng: np.random.Generator) -> np.ndarray:
    return np.linspace(_p(p, "start", -1.0), _p(p, "stop", 1.0), n)


def _telegraph(n: int, dt: float, p: dict[str, Any], rng: np.random.Generator) -> np.ndarray:
    """Random telegraph: ±amplitude around offset, exponential dwell times of mean ``dwell`` s."""
    amp, off, dwell = _p(p, "amplitude", 1.0), _p(p, "offset", 0.0), _p(p, "dwell", 5.0)
    out = np.empty(n)
    k, level = 0, 1.0 if rng.random() < 0.5 else -1.0
    while k < n:
        m = max(1, round(rng.exponential(dwell) / dt))
        out[k:k + m] = off + amp * level
        level = -level
        k += m
    return out


def _chirp(n: int, dt: float, p: dict[str, Any], rng: np.random.Generator) -> np.ndarray:
    """Linear chirp from f0 to f1 (Hz)."""
    t = np.arange(n) * dt
    f0, f1 = _p(p, "f0", 0.01), _p(p, "f1", 1.0)
    dur = max(n * dt, dt)
    phase = 2 * np.pi * (f0 * t + 0.5 * (f1 - f0) / dur * t * t)
    return _p(p, "offset", 0.0) + _p(p, "amplitude", 1.0) * np.sin(phase)


def _random_walk(n: int, dt: float, p: dict[str, Any], rng: np.random.Generator) -> np.ndarray:
    """Gaussian random walk with ``sigma`` A/√s, reflected inside ±amplitude."""
    amp, sigma = _p(p, "amplitude", 1.0), _p(p, "sigma", 0.3)
    x = np.empty(n)
    v = _p(p, "offset", 0.0)
    steps = rng.standard_normal(n) * sigma * np.sqrt(dt)
    for k in range(n):
        v += steps[k]
        if v > amp:
            v = 2 * amp - v
        elif v < -amp:
            v = -2 * amp - v
        x[k] = v
    return x


def _prbs(n: int, dt: float, p: dict[str, Any], rng: np.random.Generator) -> np.ndarray:
    """Maximum-length PRBS from a linear-feedback shift register (``order`` 2..16), one bit per
    ``bit_period`` s, mapped to offset ± amplitude."""
    order = int(_p(p, "order", 7))
    taps = {2: (2, 1), 3: (3, 2), 4: (4, 3), 5: (5, 3), 6: (6, 5), 7: (7, 6), 8: (8, 6, 5, 4),
            9: (9, 5), 10: (10, 7), 11: (11, 9), 12: (12, 6, 4, 1), 13: (13, 4, 3, 1),
            14: (14, 5, 3, 1), 15: (15, 14), 16: (16, 15, 13, 4)}
    if order not in taps:
        raise ConfigError(f"prbs order must be 2..16, got {order}")
    state = int(rng.integers(1, 2**order))
    per = max(1, round(_p(p, "bit_period", 1.0) / dt))
    bits = np.empty(n // per + 1)
    for k in range(len(bits)):
        fb = 0
        for tp in taps[order]:
            fb ^= (state >> (tp - 1)) & 1
        state = ((state << 1) | fb) & ((1 << order) - 1)
        bits[k] = 1.0 if state & 1 else -1.0
    return _p(p, "offset", 0.0) + _p(p, "amplitude", 1.0) * np.repeat(bits, per)[:n]


def _multisine(n: int, dt: float, p: dict[str, Any], rng: np.random.Generator) -> np.ndarray:
    """Sum of sines at ``frequencies`` (Hz) with Schroeder phases (low crest factor), scaled so the
    peak is ``amplitude``."""
    freqs = np.asarray(p.get("frequencies", [0.02, 0.05, 0.1, 0.2, 0.5]), dtype=float)
    t = np.arange(n) * dt
    k = np.arange(1, len(freqs) + 1)
    phases = -np.pi * k * (k - 1) / len(freqs)
    x = np.sin(2 * np.pi * freqs[:, None] * t[None, :] + phases[:, None]).sum(axis=0)
    peak = np.max(np.abs(x)) or 1.0
    return _p(p, "offset", 0.0) + _p(p, "amplitude", 1.0) * x / peak


WAVEFORMS: dict[str, Gen] = {
    "step": _step, "sine": _sine, "ramp": _ramp, "telegraph": _telegraph, "chirp": _chirp,
    "random_walk": _random_walk, "prbs": _prbs, "multisine": _multisine,
}


@dataclass
class Run:
    kind: str
    duration: float
    initial_tc: float | None
    params: dict[str, Any]
    current: np.ndarray = field(repr=False)  # shape (n_samples,), A

    def info(self) -> dict[str, Any]:
        return {"kind": self.kind, "duration_s": self.duration, "initial_tc_c": self.initial_tc,
                "params": self.params}


@dataclass
class Profile:
    name: str
    description: str
    sample_period: float
    seed: int
    runs: list[Run]
    source: str

    @property
    def duration(self) -> float:
        return sum(r.duration for r in self.runs)


def _random_params(kind: str, amp: float, dur: float, rng: np.random.Generator) -> dict[str, Any]:
    if kind == "step":
        return {"levels": [round(float(v), 4) for v in rng.uniform(-amp, amp, rng.integers(2, 5))]}
    if kind == "sine":
        return {"amplitude": amp, "frequency": float(rng.uniform(0.02, 0.5)),
                "phase": float(rng.uniform(0, 2 * np.pi))}
    if kind == "ramp":
        a, b = rng.uniform(-amp, amp, 2)
        return {"start": float(a), "stop": float(b)}
    if kind == "telegraph":
        return {"amplitude": amp, "dwell": float(rng.uniform(1.0, 8.0))}
    if kind == "chirp":
        return {"amplitude": amp, "f0": float(rng.uniform(0.01, 0.05)), "f1": float(rng.uniform(0.3, 1.0))}
    if kind == "random_walk":
        return {"amplitude": amp, "sigma": float(rng.uniform(0.1, 0.5))}
    if kind == "prbs":
        return {"amplitude": amp, "bit_period": float(rng.uniform(0.5, 4.0)), "order": 7}
    if kind == "multisine":
        return {"amplitude": amp}
    raise ConfigError(f"unknown waveform {kind!r}")


def build_profile(doc: dict[str, Any], source: str, seed: int | None = None,
                  duration: float | None = None, max_current: float = 1.5) -> Profile:
    """Turn a parsed TOML document into concrete runs. ``seed`` and ``duration`` override the
    file's (a duration override truncates the total length, keeping at least one run). The
    document is checked against :class:`tecctl.inputs.documents.ProfileDoc` first (keys, types,
    ranges, sizes); the runs are built from it as written."""
    from tecctl.inputs.documents import ProfileDoc
    from tecctl.inputs.schema import validate

    validate(ProfileDoc, doc, source,
             phrase=lambda loc: "bad [generate] table" if loc[:1] == ("generate",) else None)
    name = str(doc.get("name", Path(source).stem))
    period = float(doc.get("sample_period", 0.1))
    if not 0.001 <= period <= 10:
        raise ConfigError(f"{source}: sample_period must be within 1 ms .. 10 s, got {period}")
    seed = int(doc.get("seed", 0)) if seed is None else seed
    rng = np.random.default_rng(seed)
    specs: list[dict[str, Any]] = []
    if "design" in doc:
        raise ConfigError(f"{source}: profile {name!r} is designed per module from a probe of "
                          "the module (tecctl.design): `tecctl excite` runs the probe on the "
                          "driver and designs it there")
    if "generate" in doc:
        g = doc["generate"]
        try:
            n_runs = int(g.get("runs", 80))
            d_lo, d_hi = (float(x) for x in g.get("duration", [30, 120]))
            t_lo, t_hi = (float(x) for x in g.get("initial_tc", [15, 40]))
            a_lo, a_hi = (float(x) for x in g.get("amplitude", [0.3, 1.5]))
            families = list(g.get("families", ["step", "sine", "ramp", "telegraph", "chirp",
                                               "random_walk"]))
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"{source}: bad [generate] table ({exc})") from None
        for k in range(n_runs):
            kind = families[k % len(families)]
            dur = float(np.round(rng.uniform(d_lo, d_hi), 1))
            amp = float(rng.uniform(a_lo, a_hi))
            specs.append({"kind": kind, "duration": dur,
                          "initial_tc": float(np.round(rng.uniform(t_lo, t_hi), 2)),
                          **_random_params(kind, amp, dur, rng)})
    elif "runs" in doc:
        specs = [dict(r) for r in doc["runs"]]
    else:
        raise ConfigError(f"{source}: a profile needs [[runs]] or a [generate] table")
    if not specs:
        raise ConfigError(f"{source}: profile has no runs")
    runs: list[Run] = []
    total = 0.0
    for spec in specs:
        kind = spec.pop("kind", None)
        if kind not in WAVEFORMS:
            raise ConfigError(f"{source}: unknown waveform {kind!r}; choose from {', '.join(WAVEFORMS)}")
        try:
            dur = float(spec.pop("duration"))
        except (KeyError, TypeError, ValueError):
            raise ConfigError(f"{source}: every run needs a numeric duration") from None
        init = spec.pop("initial_tc", None)
        if dur < 2 * period:
            raise ConfigError(f"{source}: run duration {dur} s is shorter than two samples")
        # The waveform is generated at its full length and then cut, so a --duration cap
        # truncates a run instead of squeezing its waveform into less time.
        n_full = round(dur / period)
        cur = np.clip(WAVEFORMS[kind](n_full, period, spec, rng), -max_current, max_current)
        if duration is not None:
            remaining = duration - total
            if runs and remaining < 2 * period:  # nothing left worth a run (or a rounding sliver)
                break
            if remaining < 2 * period:
                raise ConfigError(f"--duration {duration:g} s is shorter than two samples")
            cur = cur[:min(n_full, round(remaining / period))]
        n = len(cur)
        runs.append(Run(kind, n * period, None if init is None else float(init), spec, cur))
        total += n * period
    return Profile(name, str(doc.get("description", "")), period, seed, runs, source)


def builtin_profile_files() -> dict[str, Any]:
    root = resources.files("tecctl_profiles")
    return {p.name[:-5]: p for p in root.iterdir() if p.name.endswith(".toml")}


def read_profile_doc(name_or_path: str) -> tuple[dict[str, Any], str]:
    """A profile by built-in name or by path to a TOML file."""
    path = Path(name_or_path)
    builtins = builtin_profile_files()
    if name_or_path in builtins:
        text, source = builtins[name_or_path].read_text(), f"profiles/{name_or_path}.toml"
    elif path.suffix == ".toml" or path.exists():
        if not path.is_file():
            raise ConfigError(f"profile file {path} not found")
        text, source = read_text(path, "profile"), str(path)
    else:
        raise ConfigError(f"unknown profile {name_or_path!r}; built-in: {', '.join(sorted(builtins))}")
    return parse_toml(text, source), source


def load_profile(name_or_path: str, seed: int | None = None, duration: float | None = None,
                 max_current: float = 1.5) -> Profile:
    doc, source = read_profile_doc(name_or_path)
    return build_profile(doc, source, seed=seed, duration=duration, max_current=max_current)


def list_profiles() -> list[tuple[str, str]]:
    out = []
    for name, f in sorted(builtin_profile_files().items()):
        try:
            desc = str(tomllib.loads(f.read_text()).get("description", ""))
        except tomllib.TOMLDecodeError:
            desc = "(malformed)"
        out.append((name, desc))
    return out
