"""An autotune result (:class:`TuneResult`, the gains and the model that produced them), its
closed-loop check (:class:`Verification`) and its JSON file: what ``tecctl tune`` writes and
``autotuned-pid`` is built from (:mod:`tecctl.control.autotune` runs the tests)."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from tecctl.control.pid import PID
from tecctl.errors import ConfigError


@dataclass
class Fopdt:
    """First order plus dead time: K e^{−Ls} / (1 + T s); K in K/A, T and L in s.

    A second-order model (SOPDT, K e^{−Ls} / ((1 + T s)(1 + T2 s))) sets ``tau2_s`` > 0
    (``tau_s`` ≥ ``tau2_s``: the dominant lag first)."""

    gain_k_per_a: float
    tau_s: float
    delay_s: float
    tau2_s: float = 0.0


@dataclass
class VerifyTry:
    """One closed-loop check of one set of gains: the gains, the cumulative detune factor that
    made them from the rule's (1 = as tuned), the run's metrics and why it failed (empty: passed).
    """

    kp: float
    ki: float
    kd: float
    tracking_time_s: float
    detune: float
    metrics: dict[str, Any]
    failures: list[str]

    @property
    def passed(self) -> bool:
        return not self.failures


@dataclass
class Verification:
    """The closed-loop check of a tuning on the driver it was tuned on: every try, in order.

    ``criteria``: what a try must meet (band, overshoot, oscillation window, …); ``passed``: the
    last try met them (tries stop at the first that does)."""

    driver: str
    setpoint_c: float
    step_k: float
    hold_s: float
    criteria: dict[str, float]
    tries: list[VerifyTry] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return bool(self.tries) and self.tries[-1].passed

    @property
    def passing(self) -> VerifyTry | None:
        """The try that passed, or None."""
        return self.tries[-1] if self.passed else None

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "passed": self.passed}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Verification:
        d = dict(d)
        d.pop("passed", None)
        d["tries"] = [VerifyTry(**t) for t in d.get("tries", [])]
        return cls(**d)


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
    #: the closed-loop check on the driver (None: never checked); the gains above are the
    #: passing try's when it passed
    verification: Verification | None = None
    #: tecctl's closed-loop gain search from these gains (``searched-pid``,
    #: :mod:`tecctl.control.gainsearch`), verified; None: not run, or no candidate passed
    searched: TuneResult | None = None
    #: the setpoint prefilter's time constant (s) of the weight b; None: Ti, the exact
    #: equivalent of setpoint weighting (a searched tuning sets its own)
    prefilter_s: float | None = None
    #: ``searched-pid``'s setpoint-change schedule of (b, prefilter time): ``small_k``,
    #: ``large_k`` (K, the change sizes between which it interpolates), ``b_large``,
    #: ``prefilter_large_s`` (at and above ``large_k``; ``setpoint_weight`` and
    #: ``prefilter_s`` hold at and below ``small_k``); None: no schedule
    schedule: dict[str, float] | None = None
    #: the control period (s) the gains were derived and verified at: they hold at that period
    #: only (a file written before this field: the 10 ms design period)
    period_s: float = 0.01

    def make_pid(self) -> PID:
        """The feedback PID (unit setpoint weight: the rule's weight b is applied by
        :class:`AutotunedPid` as the equivalent setpoint prefilter)."""
        return PID(self.kp, self.ki, self.kd, limit_a=self.limit_a,
                   derivative_tau_s=self.derivative_tau_s, tracking_time_s=self.tracking_time_s,
                   setpoint_weight=1.0)

    @property
    def verified(self) -> bool:
        return self.verification is not None and self.verification.passed

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["verification"] = None if self.verification is None else self.verification.to_dict()
        d["searched"] = None if self.searched is None else self.searched.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TuneResult:
        d = dict(d)
        d["fopdt"] = Fopdt(**d["fopdt"])
        v = d.get("verification")
        d["verification"] = None if v is None else Verification.from_dict(v)
        s = d.get("searched")
        d["searched"] = None if s is None else cls.from_dict(s)
        return cls(**d)

    def save(self, path: str | Path) -> None:
        from tecctl.durable import atomic_write_text

        # atomic: a crash mid-write leaves the old file or the new one, never half of either
        atomic_write_text(path, json.dumps({"kind": "tecctl-autotune", **self.to_dict()},
                                           indent=2) + "\n")

    @classmethod
    def load(cls, path: str | Path, require_verified: bool = True) -> TuneResult:
        """Read a gains file; unless ``require_verified`` is False, one whose gains did not pass
        their closed-loop check (or were never checked) is a ConfigError naming the fix."""
        from tecctl.inputs import MAX_FILE_BYTES, read_json
        from tecctl.inputs.documents import GainsDoc
        from tecctl.inputs.schema import validate

        d = read_json(path, "gains file", limit=MAX_FILE_BYTES)
        if not isinstance(d, dict):
            raise ConfigError(f"{path}: not a `tecctl tune` gains file")
        validate(GainsDoc, d, f"{path}: not a valid `tecctl tune` gains file")
        d.pop("kind", None)
        try:
            res = cls.from_dict(d)
        except (KeyError, TypeError) as exc:
            raise ConfigError(f"{path}: not a `tecctl tune` gains file ({exc})") from None
        if require_verified and not res.verified:
            raise ConfigError(f"{path}: these gains carry no passing closed-loop check; re-run "
                              f"`tecctl tune --out {path} --force` on the driver in use (it "
                              f"verifies the gains before writing them)")
        return res
