"""Acceptance specs: the thresholds a fitted module must meet, and their evaluation.

A spec is a TOML file (the shipped default: ``profiles/acceptance/default.toml``, installed as
``tecctl_profiles/acceptance/default.toml``)::

    name = "default"
    [fit]
    min_validation_r2 = 0.95      # every fitted surrogate's validation R²
    max_greybox_rmse_mk = 5.0     # grey-box free-run RMSE, when the fit identified one
    [closed_loop]                 # optional: a closed-loop run on the simulator twin
    controller = "pinn+pid"
    scenario = "step"
    max_settling_s = 10.0         # ±10 mK band
    max_overshoot_mk = 50.0       # optional

The verdict is ``pass`` when no check failed (a check whose input the fit did not produce is
``skipped``), else ``fail`` with the failed checks named.
"""

from __future__ import annotations

import hashlib
import math
import tomllib
from dataclasses import asdict, dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from tecctl.errors import ConfigError

DEFAULT_SPEC = "default"
_FIT_KEYS = {"min_validation_r2", "max_greybox_rmse_mk"}
_LOOP_KEYS = {"controller", "scenario", "max_settling_s", "max_overshoot_mk", "seed"}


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
    closed_loop: ClosedLoopCheck | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> AcceptanceSpec:
        loop = d.get("closed_loop")
        return cls(**{**d, "closed_loop": ClosedLoopCheck(**loop) if loop else None})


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
        text, source = p.read_text(), str(p)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"acceptance spec {source}: invalid TOML ({exc})") from None
    unknown = set(data) - {"name", "description", "fit", "closed_loop"}
    if unknown:
        raise ConfigError(f"acceptance spec {source}: unknown keys {', '.join(sorted(unknown))}")
    fit = data.get("fit", {})
    loop = data.get("closed_loop")
    if not isinstance(fit, dict) or (loop is not None and not isinstance(loop, dict)):
        raise ConfigError(f"acceptance spec {source}: [fit] and [closed_loop] must be tables")
    bad = set(fit) - _FIT_KEYS
    if bad:
        raise ConfigError(f"acceptance spec {source}: unknown [fit] keys {', '.join(sorted(bad))}")
    check = None
    if loop is not None:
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
    return AcceptanceSpec(
        name=str(data.get("name", Path(source).stem)), source=source,
        sha256=hashlib.sha256(text.encode()).hexdigest(),
        description=str(data.get("description", "")),
        min_validation_r2=_number(fit, "min_validation_r2", source),
        max_greybox_rmse_mk=_number(fit, "max_greybox_rmse_mk", source), closed_loop=check)


def _check(name: str, value: float | None, op: str, limit: float, detail: str = ""
           ) -> dict[str, Any]:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return {"check": name, "value": None, "op": op, "limit": limit, "status": "fail",
                "detail": detail or "no value"}
    ok = value >= limit if op == ">=" else value <= limit
    return {"check": name, "value": float(value), "op": op, "limit": limit,
            "status": "pass" if ok else "fail", "detail": detail}


def _skip(name: str, op: str, limit: float, why: str) -> dict[str, Any]:
    return {"check": name, "value": None, "op": op, "limit": limit, "status": "skipped",
            "detail": why}


def evaluate(spec: AcceptanceSpec, fit_summary: dict[str, Any], model_dir: str | Path,
             serial: str | None, preset: str | None = "paper",
             step_plot: str | Path | None = None) -> dict[str, Any]:
    """Evaluate ``spec`` on one ``tecctl fit`` summary (its ``models`` and ``greybox`` entries)
    and, if the spec asks, on a closed-loop run against the simulator twin. Returns the stored
    acceptance entry: spec, verdict, checks, failed (check names) and the closed-loop metrics."""
    checks: list[dict[str, Any]] = []
    models = fit_summary.get("models", {})
    if spec.min_validation_r2 is not None:
        for v, r in models.items():
            checks.append(_check(f"validation_r2[{v}]", r["metrics"].get("r2"), ">=",
                                 spec.min_validation_r2))
    if spec.max_greybox_rmse_mk is not None:
        gb = fit_summary.get("greybox") or {}
        rmse = gb.get("validation_rmse_mk") if gb.get("ok") else None
        if rmse is None or not math.isfinite(float(rmse)):
            checks.append(_skip("greybox_rmse_mk", "<=", spec.max_greybox_rmse_mk,
                                "the fit reports no validated grey-box model"))
        else:
            checks.append(_check("greybox_rmse_mk", float(rmse), "<=",
                                 spec.max_greybox_rmse_mk))
    loop_metrics: dict[str, Any] | None = None
    plot_path: str | None = None
    cl = spec.closed_loop
    if cl is not None:
        label = f"{cl.controller} {cl.scenario}"  # surrogate+pid: resolved when run
        limits = [("settling_s", "max_settling_s", cl.max_settling_s, 1.0),
                  ("overshoot_mk", "max_overshoot_mk", cl.max_overshoot_mk, 1.0)]
        try:
            loop_metrics, plot_path = closed_loop_check(cl, model_dir, serial, preset, step_plot)
        except ConfigError as exc:
            for key, _, lim, _ in limits:
                if lim is not None:
                    checks.append(_skip(f"{key}[{label}]", "<=", lim, str(exc)))
        else:
            for key, _, lim, _ in limits:
                if lim is not None:
                    checks.append(_check(f"{key}[{label}]", loop_metrics.get(key), "<=", lim,
                                         "never settled" if key == "settling_s" else ""))
    failed = [c["check"] for c in checks if c["status"] == "fail"]
    return {"spec": {"name": spec.name, "source": spec.source, "sha256": spec.sha256},
            "verdict": "fail" if failed else "pass", "failed": failed, "checks": checks,
            "closed_loop": loop_metrics, "step_plot": plot_path}


def closed_loop_check(cl: ClosedLoopCheck, model_dir: str | Path, serial: str | None,
                      preset: str | None, plot: str | Path | None = None
                      ) -> tuple[dict[str, Any], str | None]:
    """Run ``cl.controller`` on ``cl.scenario`` against ``sim`` (module ``serial``) with the
    models in ``model_dir``; the scored metrics (and the written plot's path)."""
    from tecctl.control.build import build_controller
    from tecctl.control.loop import run_closed_loop
    from tecctl.control.registry import (
        GREYBOX,
        ORACLE,
        SURROGATE_VARIANTS,
        describe_need,
        requirements,
    )
    from tecctl.control.resources import load_model_resources
    from tecctl.control.scenarios import load_scenario
    from tecctl.driver import Limits, get_driver_class
    from tecctl.plant.params import module_params
    from tecctl.surrogate.artifact import find_models

    found = find_models(model_dir)
    name = cl.controller
    if name == "surrogate+pid":  # whichever surrogate the fit made, the paper's PINN first
        pick = next((k for k in ("pinn", *SURROGATE_VARIANTS) if k in found), None)
        if pick is None:
            raise ConfigError("surrogate+pid needs a surrogate model; the fit made none")
        name = f"{pick}+pid"
    needs = requirements([name])
    missing = {n for n in needs if n.startswith("surrogate:") and n.split(":", 1)[1] not in found}
    if missing:
        raise ConfigError(f"{cl.controller} needs {'; '.join(map(describe_need, sorted(missing)))}"
                          "; the fit made none")
    # what the model directory holds; the oracle is the twin's own module (a sim run)
    resources = load_model_resources(needs & ({GREYBOX} | {f"surrogate:{k}" for k in found}),
                                     Path(model_dir))
    if ORACLE in needs:
        resources.oracle = module_params(preset or "paper", serial)
    ctrl = build_controller(name, resources)  # a need no one provided (gains): ConfigError, skipped
    scen = load_scenario(cl.scenario)
    drv = get_driver_class("sim")(limits=Limits(current_a=1.5, tc_min_c=-5.0, tc_max_c=85.0),
                                  preset=preset or "paper", module=serial, seed=cl.seed)
    with drv:
        res = run_closed_loop(drv, ctrl, scen)
    keep = ("settling_s", "settling_2pct_s", "overshoot_mk", "ss_error_mk", "rmse_mk",
            "stability_mk")
    metrics: dict[str, Any] = {k: float(res.metrics[k]) for k in keep if k in res.metrics}
    metrics.update(controller=name, scenario=cl.scenario, module=serial,
                   preset=preset or "paper", scored_on=res.metrics.get("scored_on"))
    written = None
    if plot is not None:
        from tecctl.control.plots import plot_runs

        written = str(plot_runs({name: res}, f"{scen.name} on sim {serial or preset} "
                                f"(acceptance)", plot))
    return metrics, written
