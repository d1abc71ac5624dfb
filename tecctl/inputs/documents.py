"""The schema of every file tecctl reads (:mod:`tecctl.inputs`): what each key may hold.

People write: :class:`ProfileDoc` (``tecctl excite --profile``), :class:`ScenarioDoc`
(``tecctl control --scenario``), :class:`SpecDoc` (``--accept``), :class:`AsciiTableDoc` (the
``ascii`` driver's command table). tecctl writes: :class:`GainsDoc` (``tecctl tune``),
:class:`LogMetaDoc` (a sweep log's ``meta.json``), :class:`ModelMetaDoc` (a model's).
"""

from __future__ import annotations

import codecs
from typing import Any

from pydantic import Field, model_validator

from tecctl.inputs import MAX_DURATION_S, MAX_ITEMS, SEED_MAX, TEMP_RANGE
from tecctl.inputs.schema import (
    Bool,
    Doc,
    Integer,
    Name,
    Number,
    NumberList,
    OneOf,
    Text,
    Window,
    WrittenDoc,
)

T_LO, T_HI = TEMP_RANGE
Seed = Integer(ge=0, le=SEED_MAX)
Temperature = Number(ge=T_LO, le=T_HI)
Amps = Number(ge=-100.0, le=100.0)  # a waveform's level; clipped to ±max_current afterwards
Hertz = Number(ge=0.0, le=1000.0)

# ---------------------------------------------------------------------------------- profiles
#: the parameters each waveform reads (tecctl.profiles.WAVEFORMS); any other is refused
WAVEFORM_PARAMS: dict[str, tuple[str, ...]] = {
    "step": ("levels", "at", "offset", "amplitude"),
    "sine": ("offset", "amplitude", "frequency", "phase"),
    "ramp": ("start", "stop"),
    "telegraph": ("amplitude", "offset", "dwell"),
    "chirp": ("f0", "f1", "offset", "amplitude"),
    "random_walk": ("amplitude", "sigma", "offset"),
    "prbs": ("order", "bit_period", "offset", "amplitude"),
    "multisine": ("frequencies", "offset", "amplitude"),
}
#: the most samples one profile may hold (about 400 MB of float64 current)
MAX_PROFILE_SAMPLES = 50_000_000


def _kind(v: Any) -> Any:
    if not isinstance(v, str) or v not in WAVEFORM_PARAMS:
        raise ValueError(f"unknown waveform {v!r}; choose from {', '.join(WAVEFORM_PARAMS)}")
    return v


def _duration(v: Any) -> float:
    from tecctl.inputs import check_number

    try:
        return float(check_number(v, gt=0.0, le=MAX_DURATION_S))
    except ValueError as exc:
        raise ValueError(f"every run needs a numeric duration ({exc})") from None


class RunDoc(Doc):
    """One ``[[runs]]`` entry: a waveform and its parameters."""

    kind: Any = None
    duration: Any = None
    initial_tc: Temperature | None = None  # type: ignore[valid-type]
    levels: NumberList(ge=-100.0, le=100.0) | None = None  # type: ignore[valid-type]
    at: Number(ge=0.0, le=MAX_DURATION_S) | None = None  # type: ignore[valid-type]
    offset: Amps | None = None  # type: ignore[valid-type]
    amplitude: Amps | None = None  # type: ignore[valid-type]
    frequency: Hertz | None = None  # type: ignore[valid-type]
    phase: Number(ge=-1e6, le=1e6) | None = None  # type: ignore[valid-type]
    start: Amps | None = None  # type: ignore[valid-type]
    stop: Amps | None = None  # type: ignore[valid-type]
    dwell: Number(gt=0.0, le=MAX_DURATION_S) | None = None  # type: ignore[valid-type]
    f0: Hertz | None = None  # type: ignore[valid-type]
    f1: Hertz | None = None  # type: ignore[valid-type]
    sigma: Number(ge=0.0, le=100.0) | None = None  # type: ignore[valid-type]
    order: Integer(ge=2, le=16, why="prbs order must be 2..16") | None = None  # type: ignore[valid-type]
    bit_period: Number(gt=0.0, le=MAX_DURATION_S) | None = None  # type: ignore[valid-type]
    frequencies: NumberList(ge=0.0, le=1000.0) | None = None  # type: ignore[valid-type]

    @model_validator(mode="after")
    def _params_of_the_kind(self) -> RunDoc:
        _kind(self.kind)
        _duration(self.duration)
        own = WAVEFORM_PARAMS[self.kind]
        for key in sorted(self.model_fields_set - {"kind", "duration", "initial_tc"}):
            if key not in own:
                raise ValueError(f"{key!r} is not a parameter of a {self.kind} run (its "
                                 f"parameters: {', '.join(own)})")
        return self


class GenerateDoc(Doc):
    """``[generate]``: a seeded random mix of runs."""

    runs: Integer(ge=1, le=MAX_ITEMS) = 80  # type: ignore[valid-type]
    duration: Window(gt=0.0, le=MAX_DURATION_S) = (30.0, 120.0)  # type: ignore[valid-type]
    initial_tc: Window(ge=T_LO, le=T_HI) = (15.0, 40.0)  # type: ignore[valid-type]
    amplitude: Window(ge=0.0, le=100.0) = (0.3, 1.5)  # type: ignore[valid-type]
    families: list[OneOf(tuple(WAVEFORM_PARAMS), "unknown waveform")] | None = None  # type: ignore[valid-type]

    @model_validator(mode="after")
    def _some_families(self) -> GenerateDoc:
        if self.families is not None and not 1 <= len(self.families) <= 100:
            raise ValueError("families must name 1 to 100 waveforms")
        return self


class DesignDoc(Doc):
    """``[design]``: a profile designed per module from a probe (:mod:`tecctl.design`)."""

    duration: Number(ge=1.0, le=MAX_DURATION_S) = 120.0  # type: ignore[valid-type]
    run_s: Number(ge=5.0, le=3600.0) = 30.0  # type: ignore[valid-type]
    operating_points: NumberList(ge=T_LO, le=T_HI) = (25.0, 27.0, 24.0, 26.0)  # type: ignore[valid-type]
    window_k: Number(gt=0.0, le=50.0) = 1.5  # type: ignore[valid-type]
    window_fraction: Number(gt=0.0, le=1.0) = 0.6  # type: ignore[valid-type]
    limit_fraction: Number(gt=0.0, le=1.0) = 0.95  # type: ignore[valid-type]

    @model_validator(mode="after")
    def _some_points(self) -> DesignDoc:
        if not 1 <= len(self.operating_points) <= 100:
            raise ValueError("operating_points must name 1 to 100 temperatures")
        return self


class ProfileDoc(Doc):
    """An excitation profile (:mod:`tecctl.profiles`)."""

    name: Name | None = None
    description: Text = ""
    sample_period: Number(ge=0.001, le=10.0,  # type: ignore[valid-type]
                          why="sample_period must be within 1 ms .. 10 s") = 0.1
    seed: Seed = 0  # type: ignore[valid-type]
    runs: list[RunDoc] | None = None
    generate: GenerateDoc | None = None
    design: DesignDoc | None = None

    @model_validator(mode="after")
    def _runs_or_generate(self) -> ProfileDoc:
        if self.design is not None:
            if self.generate is not None or self.runs is not None:
                raise ValueError("a designed profile ([design]) has no [[runs]] or [generate]")
            return self
        if self.generate is None and self.runs is None:
            raise ValueError("a profile needs [[runs]] or a [generate] table (or a [design] one)")
        if self.generate is None and self.runs is not None:
            if not self.runs:
                raise ValueError("profile has no runs")
            if len(self.runs) > MAX_ITEMS:
                raise ValueError(f"at most {MAX_ITEMS} runs, got {len(self.runs)}")
            total = sum(float(r.duration) for r in self.runs)
        else:
            assert self.generate is not None
            total = self.generate.runs * self.generate.duration[1]
        if total / self.sample_period > MAX_PROFILE_SAMPLES:
            raise ValueError(f"up to {total / self.sample_period:.3g} samples, at most "
                             f"{MAX_PROFILE_SAMPLES:.3g} (shorten the runs or the sample rate)")
        return self


# --------------------------------------------------------------------------------- scenarios
DISTURBANCE_KINDS = ("current", "heat_load", "ambient")


class DisturbanceDoc(Doc):
    kind: OneOf(DISTURBANCE_KINDS) = "current"  # type: ignore[valid-type]
    start: Number(ge=0.0, le=MAX_DURATION_S)  # type: ignore[valid-type]
    duration: Number(ge=0.0, le=MAX_DURATION_S)  # type: ignore[valid-type]
    amplitude: Number(ge=-1000.0, le=1000.0)  # type: ignore[valid-type]


class AgingDoc(Doc):
    """A long hold's fast-forwarded aging: operating hours the module ages per simulated second."""

    hours_per_s: Number(gt=0.0, le=1e6)  # type: ignore[valid-type]


Setpoint = Window(ordered=False, ge=0.0, le=MAX_DURATION_S)  # [t s, °C]: the °C checked below


class ScenarioDoc(Doc):
    """A closed-loop scenario (:mod:`tecctl.control.scenarios`)."""

    name: Name | None = None
    description: Text = ""
    duration: Number(gt=0.0, le=MAX_DURATION_S)  # type: ignore[valid-type]
    initial_tc: Temperature | None = None  # type: ignore[valid-type]
    setpoints: list[list[Any]]
    disturbances: list[DisturbanceDoc] = Field(default_factory=list)
    aging: AgingDoc | None = None

    @model_validator(mode="after")
    def _setpoints(self) -> ScenarioDoc:
        from tecctl.inputs import check_number

        if not 1 <= len(self.setpoints) <= MAX_ITEMS:
            raise ValueError(f"setpoints must hold 1 to {MAX_ITEMS} [t, °C] pairs, got "
                             f"{len(self.setpoints)}")
        if len(self.disturbances) > MAX_ITEMS:
            raise ValueError(f"at most {MAX_ITEMS} disturbances")
        for k, pair in enumerate(self.setpoints):
            if len(pair) != 2:
                raise ValueError(f"setpoints[{k}] must be [t s, °C], got {pair!r}")
            try:
                check_number(pair[0], ge=0.0, le=MAX_DURATION_S)
                check_number(pair[1], ge=T_LO, le=T_HI)
            except ValueError as exc:
                raise ValueError(f"setpoints[{k}]: {exc}") from None
        return self


# ---------------------------------------------------------------------------- acceptance spec
class FitChecksDoc(Doc):
    min_validation_r2: Number(ge=-1e6, le=1e6) | None = None  # type: ignore[valid-type]
    max_greybox_rmse_mk: Number(gt=0.0, le=1e6) | None = None  # type: ignore[valid-type]
    greybox_validated: Bool = False


class ClosedLoopDoc(Doc):
    controller: Name = "pinn+pid"
    scenario: Name = "step"
    max_settling_s: Number(gt=0.0, le=MAX_DURATION_S) | None = None  # type: ignore[valid-type]
    max_overshoot_mk: Number(ge=0.0, le=1e6) | None = None  # type: ignore[valid-type]
    seed: Seed = 0  # type: ignore[valid-type]


class SpecDoc(Doc):
    """An acceptance spec (:mod:`tecctl.acceptance`); ``[physical]``'s keys are checked there
    (against the measurements it knows) and here as windows."""

    name: Name | None = None
    description: Text = ""
    fit: FitChecksDoc = FitChecksDoc()
    physical: dict[str, Window(ge=-1e9, le=1e9)] = Field(default_factory=dict)  # type: ignore[valid-type]
    #: the combined (T²) checks: their shapes and numbers are checked by
    #: :func:`tecctl.acceptance.combined.parse_combined`
    combined: dict[str, dict[str, Any]] = Field(default_factory=dict)
    closed_loop: ClosedLoopDoc | None = None


# ----------------------------------------------------------------------------- ASCII tables
def _codec(v: Any) -> str:
    if not isinstance(v, str):
        raise ValueError(f"must be text, got {v!r}")
    try:
        codecs.lookup(v)
    except LookupError:
        raise ValueError(f"unknown text encoding {v!r}") from None
    return v


class AsciiTableDoc(Doc):
    """The ``ascii`` driver's command table (``tecctl_drivers/arroyo.toml``)."""

    name: Name | None = None
    description: Text = ""
    baud: Integer(ge=50, le=10_000_000) | None = None  # type: ignore[valid-type]
    terminator: Text = "\n"
    reply_terminator: Text = "\n"
    encoding: Any = "ascii"
    commands: dict[str, Text]
    errors: dict[str, Text] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _encoding_and_codes(self) -> AsciiTableDoc:
        _codec(self.encoding)
        for code in self.errors:
            if not code.lstrip("+-").isdigit():
                raise ValueError(f"errors: code {code!r} must be an integer")
        return self


# ------------------------------------------------------------------------------ gains files
class FopdtDoc(Doc):
    gain_k_per_a: Number(ge=-1e6, le=1e6)  # type: ignore[valid-type]
    tau_s: Number(ge=0.0, le=1e6)  # type: ignore[valid-type]
    delay_s: Number(ge=0.0, le=1e6)  # type: ignore[valid-type]
    tau2_s: Number(ge=0.0, le=1e6) = 0.0  # type: ignore[valid-type]


Gain = Number(ge=0.0, le=1e6)


class VerifyTryDoc(Doc):
    kp: Gain  # type: ignore[valid-type]
    ki: Gain  # type: ignore[valid-type]
    kd: Gain  # type: ignore[valid-type]
    tracking_time_s: Number(gt=0.0, le=1e6)  # type: ignore[valid-type]
    detune: Number(gt=0.0, le=100.0)  # type: ignore[valid-type]
    metrics: dict[str, Any]
    failures: list[Text]


class VerificationDoc(Doc):
    driver: Name
    setpoint_c: Temperature  # type: ignore[valid-type]
    step_k: Number(ge=-100.0, le=100.0)  # type: ignore[valid-type]
    hold_s: Number(ge=0.0, le=MAX_DURATION_S)  # type: ignore[valid-type]
    criteria: dict[str, Any]
    tries: list[VerifyTryDoc] = Field(default_factory=list)
    passed: Bool | None = None


class ScheduleDoc(Doc):
    """``searched-pid``'s prefilter schedule on the setpoint-change size
    (:class:`tecctl.control.gainsearch.SearchedPid`)."""

    small_k: Number(ge=0.0, le=100.0)  # type: ignore[valid-type]
    large_k: Number(gt=0.0, le=100.0)  # type: ignore[valid-type]
    b_large: Number(ge=0.0, le=1.0)  # type: ignore[valid-type]
    prefilter_large_s: Number(gt=0.0, le=1e6)  # type: ignore[valid-type]

    @model_validator(mode="after")
    def _ordered(self) -> ScheduleDoc:
        if not self.large_k > self.small_k:
            raise ValueError("large_k must exceed small_k")
        return self


class GainsDoc(Doc):
    """A ``tecctl tune`` gains file (:class:`tecctl.control.tuning.TuneResult`)."""

    kind: OneOf(("tecctl-autotune",)) | None = None  # type: ignore[valid-type]
    method: Name
    rule: Name
    kp: Gain  # type: ignore[valid-type]
    ki: Gain  # type: ignore[valid-type]
    kd: Gain  # type: ignore[valid-type]
    setpoint_weight: Number(ge=0.0, le=10.0)  # type: ignore[valid-type]
    derivative_tau_s: Number(ge=0.0, le=1e6)  # type: ignore[valid-type]
    tracking_time_s: Number(gt=0.0, le=1e6)  # type: ignore[valid-type]
    fopdt: FopdtDoc
    test: dict[str, Any] = Field(default_factory=dict)
    limit_a: Number(gt=0.0, le=100.0) = 1.5  # type: ignore[valid-type]
    verification: VerificationDoc | None = None
    searched: GainsDoc | None = None
    prefilter_s: Number(gt=0.0, le=1e6) | None = None  # type: ignore[valid-type]
    schedule: ScheduleDoc | None = None
    period_s: Number(gt=0.0, le=1.0) = 0.01  # type: ignore[valid-type]


# ---------------------------------------------------------------------- files tecctl writes
class LogMetaDoc(WrittenDoc):
    """A sweep or control log's ``meta.json`` (:mod:`tecctl.log`): the keys the loader reads."""

    format: Text
    complete: Bool = False
    sample_period_s: Number(gt=0.0, le=3600.0)  # type: ignore[valid-type]
    module: Text | None = None
    n_samples: Integer(ge=0) | None = None  # type: ignore[valid-type]
    end_reason: Text | None = None
    runs: list[dict[str, Any]] | None = None


class ModelMetaDoc(WrittenDoc):
    """A model directory's ``meta.json`` (:mod:`tecctl.surrogate.artifact`): its identity (the
    rest is checked against the tensors by :mod:`tecctl.surrogate.validate`)."""

    format: Text
    tecctl_version: Text = ""
    variant: Text | None = None
    module: Text | None = None
    greybox: dict[str, Any] | None = None


# ------------------------------------------------------------------------------ station file
class StationLimitsDoc(Doc):
    current: Number(gt=0.0, le=100.0) | None = None  # type: ignore[valid-type]  # A
    window: Window(ge=T_LO, le=T_HI) | None = None  # type: ignore[valid-type]  # [Tc min, max] °C


class StationDoc(Doc):
    """A station file (``tecctl-station.toml``, ``--station-file``): what one bench always uses,
    so its command lines need not repeat it (:mod:`tecctl.station`)."""

    station: Name | None = None  # the record's station name
    driver: Name | None = None
    port: Name | None = None  # a device or a pyserial URL
    baud: Integer(ge=50, le=10_000_000) | None = None  # type: ignore[valid-type]
    address: Integer(ge=0, le=255) | None = None  # type: ignore[valid-type]
    polarity: OneOf(("normal", "reversed")) | None = None  # type: ignore[valid-type]
    limits: StationLimitsDoc = StationLimitsDoc()
    profile: Name | None = None  # excite's --profile: a name or a TOML path
    spec: Name | None = None  # accept's --accept: a name or a TOML path
