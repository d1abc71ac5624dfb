"""Closed-loop scenarios: setpoint schedules and disturbances, as TOML data.

A scenario file (built-ins in ``profiles/scenarios/``; any path works)::

    name = "step"
    duration = 65.0            # s
    initial_tc = 25.0          # °C: the loop starts settled here (simulator) or waits for it
    setpoints = [[0.0, 25.0], [5.0, 27.0]]     # [time s, setpoint °C]; holds until the next
    [[disturbances]]
    kind = "current"           # "current": added to the TEC current after the controller (A)
    start = 30.0               # "heat_load": added to the laser heat load (W, simulator only)
    duration = 1.0             # "ambient": added to the ambient temperature (K, simulator only),
    amplitude = 0.4            #   ramped linearly over the duration (a drift)
    [aging]                    # optional: a long hold across the module's aging (simulator)
    hours_per_s = 15.0         # operating hours the module ages per simulated second
                               #   (fast-forward; the driver's --aging profile says how)
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from tecctl.errors import ConfigError
from tecctl.inputs import parse_toml, read_text

DISTURBANCE_KINDS = ("current", "heat_load", "ambient")


@dataclass(frozen=True)
class Disturbance:
    kind: str
    start: float
    duration: float
    amplitude: float

    def value(self, t: float) -> float:
        if self.kind == "ambient":  # a drift: ramps, then holds
            if t < self.start:
                return 0.0
            return self.amplitude * min(1.0, (t - self.start) / max(self.duration, 1e-9))
        return self.amplitude if self.start <= t < self.start + self.duration else 0.0


@dataclass
class Scenario:
    name: str
    description: str
    duration: float
    initial_tc: float
    setpoints: list[tuple[float, float]]
    disturbances: list[Disturbance] = field(default_factory=list)
    source: str = ""
    #: operating hours the module ages per simulated second (0: it does not age in the run)
    aging_hours_per_s: float = 0.0

    def setpoint(self, t: float) -> float:
        value = self.setpoints[0][1]
        for ts, v in self.setpoints:
            if t >= ts:
                value = v
            else:
                break
        return value

    def setpoint_array(self, t: np.ndarray) -> np.ndarray:
        times = np.array([s[0] for s in self.setpoints])
        values = np.array([s[1] for s in self.setpoints])
        idx = np.searchsorted(times, t, side="right") - 1
        return values[np.clip(idx, 0, len(values) - 1)]

    def disturbance(self, kind: str, t: float) -> float:
        return sum(d.value(t) for d in self.disturbances if d.kind == kind)

    def events(self) -> list[float]:
        """Times at which something changes (setpoint changes and disturbance onsets)."""
        ev = [ts for ts, _ in self.setpoints[1:]] + [d.start for d in self.disturbances]
        return sorted(ev)

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "duration": self.duration, "initial_tc": self.initial_tc,
                "setpoints": [list(s) for s in self.setpoints],
                "disturbances": [d.__dict__ for d in self.disturbances],
                **({"aging": {"hours_per_s": self.aging_hours_per_s}}
                   if self.aging_hours_per_s else {})}


def parse_scenario(doc: dict[str, Any], source: str) -> Scenario:
    """A scenario from its parsed TOML ``doc``, checked against
    :class:`tecctl.inputs.documents.ScenarioDoc` first (keys, types, ranges, sizes)."""
    from tecctl.inputs.documents import ScenarioDoc
    from tecctl.inputs.schema import validate

    validate(ScenarioDoc, doc, source)
    try:
        setpoints = [(float(a), float(b)) for a, b in doc["setpoints"]]
        duration = float(doc["duration"])
        initial = float(doc.get("initial_tc", setpoints[0][1]))
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigError(f"{source}: a scenario needs duration and setpoints [[t, °C], …] ({exc})"
                          ) from None
    if not setpoints or setpoints[0][0] != 0.0:
        raise ConfigError(f"{source}: the first setpoint must be at t = 0")
    if any(b[0] <= a[0] for a, b in itertools.pairwise(setpoints)):
        raise ConfigError(f"{source}: setpoint times must increase")
    if duration <= 0:
        raise ConfigError(f"{source}: duration must be positive")
    dist = []
    for d in doc.get("disturbances", []):
        kind = d.get("kind", "current")
        if kind not in DISTURBANCE_KINDS:
            raise ConfigError(f"{source}: disturbance kind must be one of {DISTURBANCE_KINDS}")
        try:
            dist.append(Disturbance(kind, float(d["start"]), float(d["duration"]),
                                    float(d["amplitude"])))
        except (KeyError, TypeError, ValueError):
            raise ConfigError(f"{source}: a disturbance needs start, duration, amplitude") from None
    aging = float((doc.get("aging") or {}).get("hours_per_s", 0.0))
    return Scenario(str(doc.get("name", Path(source).stem)), str(doc.get("description", "")),
                    duration, initial, setpoints, dist, source, aging)


def builtin_scenarios() -> dict[str, Any]:
    root = resources.files("tecctl_profiles") / "scenarios"
    return {p.name[:-5]: p for p in root.iterdir() if p.name.endswith(".toml")}


def load_scenario(name_or_path: str) -> Scenario:
    builtins = builtin_scenarios()
    if name_or_path in builtins:
        text, source = builtins[name_or_path].read_text(), f"profiles/scenarios/{name_or_path}.toml"
    else:
        path = Path(name_or_path)
        if not path.is_file():
            raise ConfigError(f"unknown scenario {name_or_path!r}; built-in: "
                              f"{', '.join(sorted(builtins))}")
        text, source = read_text(path, "scenario"), str(path)
    return parse_scenario(parse_toml(text, source), source)
