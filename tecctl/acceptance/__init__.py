"""Acceptance specs: the windows a module must meet, and their evaluation into a verdict.

A spec is a TOML file (shipped: ``profiles/acceptance/default.toml``, generic, wide enough for
every healthy module of every family, and one per family written by
``benchmarks/acceptance_spec.py`` from golden modules; installed as ``tecctl_profiles/acceptance``)::

    name = "default"
    [fit]                         # is there a validated model of the module?
    min_validation_r2 = 0.95      # every fitted surrogate's validation R²
    greybox_validated = true      # the grey-box free run within 3x the sensor noise
    [physical]                    # model-independent measurements of the sweep, [low, high]
    tec_resistance_ohm = [0.6, 1.6]   # (tecctl.acceptance.physical.MEASUREMENTS)
    [combined.hot_side]           # optional: a Hotelling T² over measurements that share a
    measurements = [...]          # physical cause, against the golden mean and covariance
    max_t2 = 56.3                 # (tecctl.acceptance.combined)
    [closed_loop]                 # optional: a closed-loop run on the module (a driver), else on
    controller = "pinn+pid"       # the validated model's plant; never on an unvalidated twin
    scenario = "step"
    max_settling_s = 10.0         # ±10 mK band
    max_overshoot_mk = 50.0       # optional

Verdicts (:data:`VERDICTS`): ``reject`` when a check on the module failed (a physical window, a
combined check ``combined[<name>]`` or the closed loop; named in ``failed``); else ``model-unidentified`` when no model validated (the
module may be fine), or a model check could not run; else ``unchecked`` when no check ran at all; else ``pass``. A check whose
input is missing is ``skipped`` and counts for nothing.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from tecctl.acceptance.combined import CombinedCheck, parse_combined
from tecctl.acceptance.physical import MEASUREMENTS
from tecctl.errors import ConfigError
from tecctl.inputs import parse_toml, read_text

DEFAULT_SPEC = "default"
_FIT_KEYS = {"min_validation_r2", "max_greybox_rmse_mk", "greybox_validated"}
_LOOP_KEYS = {"controller", "scenario", "max_settling_s", "max_overshoot_mk", "seed"}
#: every verdict; the CLI's exit code for each that is not a pass (tecctl.errors)
VERDICTS = ("pass", "reject", "model-unidentified", "unchecked")


@dataclass(frozen=True)
class ClosedLoopCheck:
    controller: str = "pinn+pid"
    scenario: str = "step"
    max_settling_s: float | None = None
    max_overshoot_mk: float | None = None
    seed: int = 0


@dataclass(frozen=True)
class AcceptanceSpec:
    name: str
    source: str
    sha256: str
    description: str = ""
    min_validation_r2: float | None = None
    max_greybox_rmse_mk: float | None = None
    greybox_validated: bool = False
    #: measurement name -> (low, high); either may be None (one-sided)
    physical: dict[str, tuple[float | None, float | None]] = field(default_factory=dict)
    closed_loop: ClosedLoopCheck | None = None
    #: group name -> its T² check (tecctl.acceptance.combined)
    combined: dict[str, CombinedCheck] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> AcceptanceSpec:
        loop = d.get("closed_loop")
        phys = {k: (v[0], v[1]) for k, v in (d.get("physical") or {}).items()}
        combined = {k: CombinedCheck.from_dict(v) for k, v in (d.get("combined") or {}).items()}
        return cls(**{**d, "physical": phys, "combined": combined,
                      "closed_loop": ClosedLoopCheck(**loop) if loop else None})


def builtin_specs() -> dict[str, Any]:
    root = resources.files("tecctl_profiles") / "acceptance"
    return {p.name[:-5]: p for p in root.iterdir() if p.name.endswith(".toml")}


def spec_option(value: str | Path | None) -> AcceptanceSpec | None:
    """``--accept``: a spec name or file, the default spec when unset, None for ``none``."""
    if value is not None and str(value).lower() == "none":
        return None
    return load_spec(value)


def _number(table: dict[str, Any], key: str, where: str) -> float | None:
    v = table.get(key)
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise ConfigError(f"{where}: {key} must be a finite number, got {v!r}")
    return float(v)


def _window(table: dict[str, Any], key: str, where: str) -> tuple[float | None, float | None]:
    v = table[key]
    if not isinstance(v, list) or len(v) != 2:
        raise ConfigError(f"{where}: [physical] {key} must be [low, high], got {v!r}")
    lo, hi = _number({"low": v[0]}, "low", f"{where} {key}"), _number({"high": v[1]}, "high",
                                                                      f"{where} {key}")
    if lo is not None and hi is not None and lo > hi:
        raise ConfigError(f"{where}: [physical] {key} has low {lo} above high {hi}")
    return lo, hi


def _parse_closed_loop(loop: dict[str, Any], source: str) -> ClosedLoopCheck:
    bad = set(loop) - _LOOP_KEYS
    if bad:
        raise ConfigError(f"acceptance spec {source}: unknown [closed_loop] keys "
                          f"{', '.join(sorted(bad))}")
    check = ClosedLoopCheck(
        controller=str(loop.get("controller", "pinn+pid")),
        scenario=str(loop.get("scenario", "step")),
        max_settling_s=_number(loop, "max_settling_s", source),
        max_overshoot_mk=_number(loop, "max_overshoot_mk", source),
        seed=int(loop.get("seed", 0)))
    if check.max_settling_s is None and check.max_overshoot_mk is None:
        raise ConfigError(f"acceptance spec {source}: [closed_loop] needs max_settling_s "
                          "and/or max_overshoot_mk")
    return check


def load_spec(name_or_path: str | Path | None = None) -> AcceptanceSpec:
    """A built-in spec by name (default: ``default``) or a TOML file; one-line errors."""
    key = str(name_or_path or DEFAULT_SPEC)
    builtins = builtin_specs()
    if key in builtins:
        text, source = builtins[key].read_text(), f"profiles/acceptance/{key}.toml"
    else:
        p = Path(key)
        if not p.is_file():
            raise ConfigError(f"acceptance spec {key!r}: no such file (built-in: "
                              f"{', '.join(sorted(builtins))})")
        text, source = read_text(p, "acceptance spec"), str(p)
    data = parse_toml(text, f"acceptance spec {source}", how="invalid TOML")
    unknown = set(data) - {"name", "description", "fit", "physical", "combined", "closed_loop"}
    if unknown:
        raise ConfigError(f"acceptance spec {source}: unknown keys {', '.join(sorted(unknown))}")
    fit, phys = data.get("fit", {}), data.get("physical", {})
    loop = data.get("closed_loop")
    if not isinstance(fit, dict) or not isinstance(phys, dict) or (
            loop is not None and not isinstance(loop, dict)):
        raise ConfigError(f"acceptance spec {source}: [fit], [physical] and [closed_loop] "
                          "must be tables")
    bad = set(fit) - _FIT_KEYS
    if bad:
        raise ConfigError(f"acceptance spec {source}: unknown [fit] keys {', '.join(sorted(bad))}")
    bad = set(phys) - set(MEASUREMENTS)
    if bad:
        raise ConfigError(f"acceptance spec {source}: unknown [physical] keys "
                          f"{', '.join(sorted(bad))} (known: {', '.join(MEASUREMENTS)})")
    validated = fit.get("greybox_validated", False)
    if not isinstance(validated, bool):
        raise ConfigError(f"acceptance spec {source}: greybox_validated must be true or false")
    from tecctl.inputs.documents import SpecDoc
    from tecctl.inputs.schema import validate

    validate(SpecDoc, data, f"acceptance spec {source}")  # types and ranges of every key
    return AcceptanceSpec(
        name=str(data.get("name", Path(source).stem)), source=source,
        sha256=hashlib.sha256(text.encode()).hexdigest(),
        description=str(data.get("description", "")),
        min_validation_r2=_number(fit, "min_validation_r2", source),
        max_greybox_rmse_mk=_number(fit, "max_greybox_rmse_mk", source),
        greybox_validated=validated,
        physical={k: _window(phys, k, f"acceptance spec {source}") for k in phys},
        combined=parse_combined(data.get("combined", {}), source),
        closed_loop=None if loop is None else _parse_closed_loop(loop, source))


def _check(name: str, value: float | None, op: str, limit: Any, detail: str = "",
           kind: str = "module") -> dict[str, Any]:
    """One check's entry; ``kind`` is what a failure says: ``module`` (out of spec) or ``model``
    (not identified)."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return {"check": name, "kind": kind, "value": None, "op": op, "limit": limit,
                "status": "fail", "detail": detail or "no value"}
    if op == "in":
        lo, hi = limit
        ok = (lo is None or value >= lo) and (hi is None or value <= hi)
    else:
        ok = value >= limit if op == ">=" else value <= limit
    return {"check": name, "kind": kind, "value": float(value), "op": op, "limit": limit,
            "status": "pass" if ok else "fail", "detail": detail}


def _finite(value: Any) -> float | None:
    """``value`` as a float, None when it is missing or not finite (a loop that never settled)."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _skip(name: str, op: str, limit: Any, why: str, kind: str = "module") -> dict[str, Any]:
    return {"check": name, "kind": kind, "value": None, "op": op, "limit": limit,
            "status": "skipped", "detail": why}


def stored_fit_summary(model_dir: str | Path) -> dict[str, Any]:
    """The ``fit_summary`` :func:`evaluate` reads, from a model directory ``tecctl fit`` wrote
    (one model, or ``--model both``'s pinn/ and nn/): each model's ``module`` and validation
    ``metrics``, and the grey-box entry as a report (``ok`` only when it validated; None when
    the fit stored none). A directory without a model is a one-line :class:`ConfigError`."""
    import json

    from tecctl.surrogate.artifact import META, find_models

    models: dict[str, Any] = {}
    greybox: dict[str, Any] | None = None
    for variant, where in find_models(model_dir).items():
        try:
            meta = json.loads((where / META).read_text())
            entry = meta.get("greybox")
            models[variant] = {"module": meta.get("module"), "metrics": dict(meta["metrics"])}
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
            raise ConfigError(f"{where / META}: unreadable model meta ({exc})") from None
        if greybox is None and isinstance(entry, dict) and entry.get("params"):
            validation = entry.get("validation") or {}
            greybox = {"ok": bool(validation.get("ok", False)), "params": entry["params"],
                       "validation_rmse_mk": entry.get("validation_rmse_mk"),
                       "validation": validation}
    return {"models": models, "greybox": greybox}


def verdict_of(checks: list[dict[str, Any]]) -> str:
    """The verdict of a list of checks (see the module docstring)."""
    failed = [c for c in checks if c["status"] == "fail"]
    if any(c["kind"] == "module" for c in failed):
        return "reject"
    # a model check that failed or could not run (no validated model for the closed loop)
    if failed or any(c["kind"] == "model" and c["status"] == "skipped" for c in checks):
        return "model-unidentified"
    if not any(c["status"] == "pass" for c in checks):
        return "unchecked"
    return "pass"


def evaluate(spec: AcceptanceSpec, fit_summary: dict[str, Any], model_dir: str | Path | None,
             serial: str | None, preset: str | None = "paper",
             step_plot: str | Path | None = None, *, sweep: Any = None,
             driver: Any = None,
             progress: Callable[[str, float], None] | None = None) -> dict[str, Any]:
    """Evaluate ``spec`` on one module: its sweep's physical measurements (``sweep``, a
    :class:`tecctl.log.SweepLog`; None: those checks skipped), its fit (``fit_summary``'s
    ``models`` and ``greybox``) and, if the spec asks, a closed-loop run on ``driver`` (a
    not yet open driver of the module itself) or else on the validated grey-box model's plant,
    with the controller's models from ``model_dir`` (None: a closed loop that needs one is
    skipped, model-unidentified). ``progress(check, fraction)``: the closed-loop run's progress
    through its scenario (``check`` names it: "closed loop CONTROLLER SCENARIO"), the one step
    that takes seconds. Returns the stored acceptance entry: spec, verdict, checks, failed and
    skipped (check names), the physical measurements and the closed-loop metrics."""
    checks: list[dict[str, Any]] = []
    measured: dict[str, float | None] = {}
    if spec.physical or spec.combined:
        if sweep is not None:
            from tecctl.acceptance.physical import measure

            measured = measure(sweep)
        for key, window in spec.physical.items():
            value = measured.get(key)
            if value is None:
                why = ("no sweep given" if sweep is None else
                       "the log lacks its columns (no sink or voltage readback) or the fit failed")
                checks.append(_skip(key, "in", list(window), why))
            else:
                checks.append(_check(key, value, "in", list(window), MEASUREMENTS[key]))
        for group, combo in spec.combined.items():
            name, detail = f"combined[{group}]", "T² of " + ", ".join(combo.measurements)
            t2 = combo.t2(measured)
            if t2 is None:
                why = ("no sweep given" if sweep is None else
                       "a measurement of the group is missing or not positive")
                checks.append(_skip(name, "<=", combo.max_t2, why))
            else:
                checks.append(_check(name, t2, "<=", combo.max_t2, detail))
    models = fit_summary.get("models", {})
    if spec.min_validation_r2 is not None:
        for v, r in models.items():
            checks.append(_check(f"validation_r2[{v}]", r["metrics"].get("r2"), ">=",
                                 spec.min_validation_r2, kind="model"))
    gb = fit_summary.get("greybox") or {}
    if spec.greybox_validated:
        if not gb:
            checks.append(_skip("greybox_validated", "==", True, "no grey-box identification",
                                kind="model"))
        else:
            reason = (gb.get("validation") or {}).get("reason") or gb.get("error") or ""
            checks.append({"check": "greybox_validated", "kind": "model",
                           "value": gb.get("validation_rmse_mk"), "op": "==", "limit": True,
                           "status": "pass" if gb.get("ok") else "fail", "detail": reason})
    if spec.max_greybox_rmse_mk is not None:
        rmse = gb.get("validation_rmse_mk") if gb.get("ok") else None
        if rmse is None or not math.isfinite(float(rmse)):
            # the legacy limit: no grey-box model skips it (``greybox_validated`` insists)
            checks.append(_skip("greybox_rmse_mk", "<=", spec.max_greybox_rmse_mk,
                                "the fit reports no validated grey-box model"))
        else:
            checks.append(_check("greybox_rmse_mk", float(rmse), "<=",
                                 spec.max_greybox_rmse_mk, kind="model"))
    loop_metrics: dict[str, Any] | None = None
    plot_path: str | None = None
    cl = spec.closed_loop
    if cl is not None:
        label = f"{cl.controller} {cl.scenario}"  # surrogate+pid: resolved when run
        limits = [(k, lim) for k, lim in (("settling_s", cl.max_settling_s),
                                          ("overshoot_mk", cl.max_overshoot_mk))
                  if lim is not None]
        from tecctl.acceptance.closedloop import closed_loop_check, validated_model_driver

        target = driver
        if target is None and gb.get("ok") and gb.get("params"):
            target = validated_model_driver(gb["params"], cl.seed)
        if target is None:
            why = ("no driver attached and no validated model: the closed-loop check never runs "
                   "on an unvalidated twin")
            checks.extend(_skip(f"{k}[{label}]", "<=", lim, why, kind="model")
                          for k, lim in limits)
        elif model_dir is None:
            checks.extend(_skip(f"{k}[{label}]", "<=", lim, "no model directory for the "
                                "controller", kind="model") for k, lim in limits)
        else:
            def loop_progress(fraction: float) -> None:
                if progress is not None:
                    progress(f"closed loop {label}", fraction)

            try:
                loop_metrics, plot_path = closed_loop_check(cl, model_dir, target, serial,
                                                            preset, step_plot,
                                                            progress=loop_progress)
            except ConfigError as exc:
                # the controller could not be built (no such surrogate, no gains): the check
                # did not run, so the module is not accepted on it
                checks.extend(_skip(f"{k}[{label}]", "<=", lim, str(exc), kind="model")
                              for k, lim in limits)
            else:
                # "never settled" only where it did not (a NaN settling): not on every row
                checks.extend(_check(f"{k}[{label}]", _finite(loop_metrics.get(k)), "<=", lim,
                                     "never settled" if k == "settling_s"
                                     and _finite(loop_metrics.get(k)) is None else "")
                              for k, lim in limits)
    return {"spec": {"name": spec.name, "source": spec.source, "sha256": spec.sha256},
            "verdict": verdict_of(checks),
            "failed": [c["check"] for c in checks if c["status"] == "fail"],
            "skipped": [c["check"] for c in checks if c["status"] == "skipped"],
            "checks": checks, "physical": measured, "closed_loop": loop_metrics,
            "step_plot": plot_path}
