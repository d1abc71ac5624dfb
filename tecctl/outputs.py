"""The versioned JSON of every ``--json``: schema ``tecctl/1``.

Every command's ``--json`` prints one object (never a bare list)::

    {"schema": "tecctl/1", "command": "<command>", ...the command's keys...}

- ``schema`` names this document's version; a key is only ever *added* within a version (a
  consumer ignores keys it does not know), a renamed or removed key is a new version.
- ``command`` is the command that printed it (``fit``, ``fit-batch``, ``modules list``, ...).
- Names are one vocabulary across commands: ``module`` is a serial number (never ``serial``),
  ``log`` a sweep or run log directory, ``model`` a model directory, ``gains`` a gains file,
  ``out`` what the command wrote when it is none of those, ``record_run`` the calibration
  record's run id of what was just recorded (null: recording off or the write failed, said on
  stderr).
- Figures are rounded to :data:`SIGNIFICANT` significant digits (a float's binary noise is not
  information); NaN and infinities are null (strict JSON has no literal for them).

The per-command models below are the documentation *and* the check: ``tecctl schema`` prints
them as JSON Schema (draft 2020-12), the test suite validates what every command prints against
them (``TECCTL_STRICT_JSON=1`` makes :func:`tecctl.commands.common.print_json` do so at run time),
and a top-level key that is not declared here fails that check. Nested detail (metrics, checks,
verification tries) is typed as objects: their keys are documented where they are made.
"""

from __future__ import annotations

import math
from typing import Any, Literal

SCHEMA = "tecctl/1"
#: significant digits of every float in a --json
SIGNIFICANT = 7


def rounded(o: Any) -> Any:
    """``o`` with every float rounded to :data:`SIGNIFICANT` significant digits and every
    non-finite float None, recursively through dicts, lists and tuples."""
    if isinstance(o, float):
        return float(f"{o:.{SIGNIFICANT}g}") if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: rounded(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [rounded(v) for v in o]
    return o


def envelope(command: str, payload: dict[str, Any]) -> dict[str, Any]:
    """The printed object: ``schema`` and ``command`` first, then the command's keys."""
    clash = {"schema", "command"} & set(payload)
    if clash:  # a programming error: the envelope's keys are reserved
        raise ValueError(f"--json payload of {command} uses reserved keys {sorted(clash)}")
    return {"schema": SCHEMA, "command": command, **payload}


def _models() -> dict[str, Any]:
    """The per-command pydantic models (built on first use: pydantic is not needed to print)."""
    from pydantic import BaseModel, ConfigDict, Field

    Obj = dict[str, Any]

    class Out(BaseModel):
        # a key the schema does not declare is a mismatch between code and documentation
        model_config = ConfigDict(extra="forbid", populate_by_name=True)
        schema_: Literal["tecctl/1"] = Field(alias="schema")
        command: str

    class Excite(Out):
        """``tecctl excite``: the sweep written."""
        command: Literal["excite"]
        log: str = Field(description="the log directory written")
        samples: int
        runs: int
        duration_s: float = Field(description="the profile's duration (s)")
        probe_s: float = Field(0.0, description="a designed profile's probe before it (s)")
        driver: str
        module: str | None
        profile: str
        complete: bool
        record_run: int | None
        resumed_after_runs: int | None = None
        log_samples: int | None = Field(None, description="rows in the log after a --resume")

    class ExciteStation(Out):
        """``tecctl excite --module A,B,...``: several modules swept at once (a station)."""
        command: Literal["excite station"]
        out: str = Field(description="the directory holding one log per module (OUT/<module>)")
        driver: str
        profile: str
        period_s: float = Field(description="the sample period every bus carries (s)")
        complete: bool = Field(description="every module completed")
        failed: int = Field(description="modules whose sweep did not complete")
        modules: list[Obj] = Field(description="per module: module, log, bus, samples, "
                                               "duration_s, probe_s, late_samples, complete, "
                                               "error, record_run")
        buses: list[Obj] = Field(description="per bus (a port, or a module's own link): bus, "
                                             "modules, cycle_cost_ms, budget_ms")

    class Fit(Out):
        """``tecctl fit LOG``: one module's fit."""
        command: Literal["fit"]
        log: str
        out: str = Field(description="the model directory written")
        module: str | None
        seed: int
        lags: bool
        models: dict[str, Obj] = Field(description="per surrogate variant: path, metrics, ...")
        greybox: Obj | None
        acceptance: Obj | None
        log_sha256: str | None
        model_sha256: str | None
        warnings: list[str]
        record: Obj | None
        record_run: int | None

    class FitBatch(Out):
        """``tecctl fit LOG...`` (several logs): the batch."""
        command: Literal["fit-batch"]
        out: str
        workers: int | None
        cluster: str | None
        modules: int
        fitted: int
        skipped: int
        failed: int
        accepted: int
        rejected: int
        results: list[Obj]

    class Tune(Out):
        """``tecctl tune``: the gains written, their test and verification."""
        command: Literal["tune"]
        gains: str = Field(description="the gains file written")
        method: str
        rule: str
        kp: float
        ki: float
        kd: float
        setpoint_weight: float
        derivative_tau_s: float
        tracking_time_s: float
        prefilter_s: float | None = None
        schedule: Obj | None = None
        fopdt: Obj
        test: Obj
        limit_a: float
        period_s: float | None = Field(None, description="the period the gains were verified at")
        verification: Obj | None
        searched: Obj | None = None
        module: str | None = None
        record_run: int | None = None

    class Control(Out):
        """``tecctl control``: one row per controller (its metrics), the auto choice."""
        command: Literal["control"]
        scenario: str
        driver: str
        module: str | None
        controllers: dict[str, Obj]
        record_run: int | None
        controller_used: str | None = Field(None, description="auto: what it ran")
        fallback_reason: str | None = Field(None, description="auto: why not the first choice")
        period_s: float | None = Field(None, description="the control period run (s)")
        link_cycle_cost_ms: float | None = Field(None, description="the link's cost of a cycle")
        period_reason: str | None = None
        current_readback_every: int | None = Field(
            None, description="the board's actual current is read every N-th cycle")
        estimator: Obj | None = None

    class Accept(Out):
        """``tecctl accept``: the acceptance entry (verdict, checks)."""
        command: Literal["accept"]
        log: str
        model: str | None
        driver: str | None
        module: str | None
        acceptance: Obj

    class Check(Out):
        """``tecctl check``: the commissioning items."""
        command: Literal["check"]
        ok: bool
        driver: str
        polarity: str | None
        configured_polarity: str
        excursion_k: float | None
        duration_s: float | None
        fix: str | None
        items: list[Obj]

    class Deploy(Out):
        """``tecctl deploy``: what was written into the board's own loop, its verify."""
        model_config = ConfigDict(extra="allow", populate_by_name=True)  # the verify's keys
        command: Literal["deploy"]
        driver: str
        written: Obj
        read_back: Obj
        flashed: bool
        left_running: bool

    class Drivers(Out):
        command: Literal["drivers"]
        drivers: dict[str, Obj]

    class Profiles(Out):
        command: Literal["profiles"]
        profiles: dict[str, str]

    class ModulesList(Out):
        command: Literal["modules list"]
        modules: list[Obj] = Field(description="one row per module: module, lot, sweeps, ...")

    class ModulesShow(Out):
        command: Literal["modules show"]
        module: Obj
        runs: list[Obj]
        corrections: list[Obj]
        tunes: list[Obj] = Field([], description="the module's `tecctl tune` runs, oldest first")
        needs_recalibration: bool
        alert: Obj | None
        model_versions: list[Obj]

    class Ports(Out):
        command: Literal["ports"]
        ports: list[Obj]

    class PortsScan(Out):
        command: Literal["ports scan"]
        port: str
        addresses: str
        found: list[Obj]

    models = (Excite, ExciteStation, Fit, FitBatch, Tune, Control, Accept, Check, Deploy, Drivers, Profiles,
              ModulesList, ModulesShow, Ports, PortsScan)
    names = ("excite", "excite station", "fit", "fit-batch", "tune", "control", "accept", "check", "deploy",
             "drivers", "profiles", "modules list", "modules show", "ports", "ports scan")
    return dict(zip(names, models, strict=True))


_CACHE: dict[str, Any] = {}


def models() -> dict[str, Any]:
    """command -> its pydantic model."""
    if not _CACHE:
        _CACHE.update(_models())
    return _CACHE


def check(obj: dict[str, Any]) -> None:
    """Validate a printed object against its command's model; ValueError naming the mismatch."""
    from pydantic import ValidationError

    command = obj.get("command")
    model = models().get(str(command))
    if obj.get("schema") != SCHEMA or model is None:
        raise ValueError(f"--json: schema {obj.get('schema')!r} / command {command!r} unknown")
    try:
        model.model_validate(obj)
    except ValidationError as exc:
        raise ValueError(f"--json of {command} does not match schema {SCHEMA}: {exc}") from None


def json_schema(command: str | None = None) -> dict[str, Any]:
    """The JSON Schema of one command's output, or of all (``oneOf``, by ``command``)."""
    ms = models()
    if command is not None:
        if command not in ms:
            from tecctl.errors import ConfigError

            raise ConfigError(f"no --json schema for command {command!r}; known: "
                              f"{', '.join(sorted(ms))}")
        return {"$schema": "https://json-schema.org/draft/2020-12/schema", "$id": SCHEMA,
                **ms[command].model_json_schema(by_alias=True)}
    from pydantic.json_schema import models_json_schema

    refs, body = models_json_schema([(m, "validation") for m in ms.values()], by_alias=True)
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "$id": SCHEMA,
            "title": f"tecctl --json ({SCHEMA})",
            "oneOf": [refs[(m, "validation")] for m in ms.values()], **body}
