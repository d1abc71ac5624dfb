"""An autotune result (:class:`TuneResult`, the gains and the FOPDT model that produced them)
and its JSON file: what ``tecctl tune`` writes and ``autotuned-pid`` is built from
(:mod:`tecctl.control.autotune` runs the tests)."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from tecctl.control.pid import PID
from tecctl.errors import ConfigError


@dataclass
class Fopdt:
    """First order plus dead time: K e^{−Ls} / (1 + T s); K in K/A, T and L in s."""

    gain_k_per_a: float
    tau_s: float
    delay_s: float


@dataclass
class TuneResult:
    method: str
    rule: str
    kp: float
    ki: float
    kd: float
    setpoint_weight: float
    derivative_tau_s: float
    tracking_time_s: float
    fopdt: Fopdt
    test: dict[str, Any] = field(default_factory=dict)
    limit_a: float = 1.5

    def make_pid(self) -> PID:
        """The feedback PID (unit setpoint weight: the rule's weight b is applied by
        :class:`AutotunedPid` as the equivalent setpoint prefilter)."""
        return PID(self.kp, self.ki, self.kd, limit_a=self.limit_a,
                   derivative_tau_s=self.derivative_tau_s, tracking_time_s=self.tracking_time_s,
                   setpoint_weight=1.0)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TuneResult:
        d = dict(d)
        d["fopdt"] = Fopdt(**d["fopdt"])
        return cls(**d)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps({"kind": "tecctl-autotune", **self.to_dict()}, indent=2)
                              + "\n")

    @classmethod
    def load(cls, path: str | Path) -> TuneResult:
        try:
            d = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{path}: cannot read the gains file ({exc})") from None
        d.pop("kind", None)
        try:
            return cls.from_dict(d)
        except (KeyError, TypeError) as exc:
            raise ConfigError(f"{path}: not a `tecctl tune` gains file ({exc})") from None
