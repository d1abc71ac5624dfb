"""The default pipeline on every plant family (issue 14, item 1): does it hold up on modules that
are not tecctl's simulator?

    python benchmarks/robustness.py --workers 2                    # the full run (~1 h, 2 cores)
    python benchmarks/robustness.py --families paper,four-node --modules 3
    python benchmarks/robustness.py --fast --out /tmp/rob            # 2 families x 2 modules, short
    python benchmarks/robustness.py --report-only                   # rebuild the report

Per family (``paper``, ``butterfly`` and the six foreign families of :mod:`tecctl.plant.foreign`)
and module (SN0001…), through the library, as the CLI would run it:

1. sweep: the ``calibration-small`` profile through :func:`tecctl.sweep.run_sweep` on a
   :class:`~tecctl_drivers.sim.SimDriver` of that preset and module (the noise seeded by the
   profile, as ``tecctl excite`` does);
2. fit: :func:`tecctl.fitting.fit_module` at ``tecctl fit``'s option defaults but a 3 % budget;
3. tune: ``tecctl tune`` at its defaults on the same driver class, through the command's own
   library call (:func:`tecctl.control.tunepipe.tune_verified`): relay test + AMIGO, the
   closed-loop check detuning until it passes, then tecctl's closed-loop gain search;
4. control: ``tecctl control``'s default controller (read from the command's option default, not
   written here), the paper's fixed ``pid``, ``autotuned-pid`` (the rule's verified gains) and
   ``searched-pid`` (the search's: the row that shows what ``auto`` owes to the search), on
   ``step``, ``tracking`` and ``disturbance``, scored on the true temperature of the sensed node;
5. the settling reference of the 25 -> 27 °C step on the module's true plant under a 20 mK
   overshoot limit (:func:`tecctl.control.bounds_sim.step_reference`).

Every stage's result is cached in ``OUT/runs/*.json`` as it finishes (sweeps and models under
``OUT/work/``), so an interrupted run resumes where it stopped; ``--report-only`` rebuilds the
report from the cache. The report (``--report``, default ``benchmarks/reports/robustness.md``) and
its figure are written entirely from the cache.
"""

from __future__ import annotations

import argparse
import inspect
import json
import math
import os
import platform
import shutil
import statistics
import sys
import time
import traceback
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

FAMILIES = ("paper", "butterfly", "junction-ceramic", "stray-path", "four-node", "lagged-sensor",
            "strong-tdep", "heavy-mount")
FAST_FAMILIES = ("paper", "four-node")
SCENARIOS = ("step", "tracking", "disturbance")
REFERENCE_CONTROLLERS = ("pid", "autotuned-pid", "searched-pid")
PROFILE = "calibration-small"
FAST_SWEEP_S = 1200.0  # --fast: half the profile, still enough samples for the 3 % budget
FIT_BUDGET = "3%"
STEP = (25.0, 27.0)  # the step scenario's change, the one the settling reference is computed for
HELD_MIN_S = 10.0  # a run must hold the band this long before the record ends to count settled
NOISE_FACTOR = 3.0  # a validated model's free-run RMSE must be within this many sensor noises


# -- what the CLI does by default (read, not restated) ---------------------------------------
def cli_default(command: Callable[..., Any], option: str) -> Any:
    """The default of ``option`` of a typer command function (its parameter default)."""
    return inspect.signature(command).parameters[option].default


def default_controller() -> str:
    from tecctl.commands.control import control

    return str(cli_default(control, "controller"))


def controllers() -> list[str]:
    return list(dict.fromkeys([default_controller(), *REFERENCE_CONTROLLERS]))


def fit_options() -> Any:
    """``tecctl fit``'s option defaults, with the 3 % budget of the issue."""
    from tecctl.commands.fit import fit
    from tecctl.fitting import FitOptions

    return FitOptions(budget=FIT_BUDGET, model=cli_default(fit, "model"),
                      seed=cli_default(fit, "seed"), max_epochs=cli_default(fit, "max_epochs"),
                      lags=not cli_default(fit, "no_lags"),
                      u_decimation=cli_default(fit, "u_decimation"),
                      greybox=not cli_default(fit, "no_greybox"), threads=1)


def tune_options() -> dict[str, Any]:
    """``tecctl tune``'s defaults, as the command passes them to ``autotune``."""
    from tecctl.commands.tune import tune

    d = {k: cli_default(tune, k) for k in ("method", "rule", "setpoint", "relay_a",
                                            "hysteresis_mk", "preroll", "seed", "check_step",
                                            "check_tries", "detune", "search", "search_evals",
                                            "current_limit")}
    # no --from-log: the command's own fallback for an unset --rule
    rule = d["rule"] or "amigo"
    return {"method": d["method"], "rule": rule, "setpoint": d["setpoint"], "seed": d["seed"],
            "test": {"preroll_s": d["preroll"], "relay_a": d["relay_a"],
                     "hysteresis_k": 1e-3 * d["hysteresis_mk"]},
            "check": {"check_step": d["check_step"], "check_tries": d["check_tries"],
                      "detune": d["detune"], "search": d["search"],
                      "search_evals": d["search_evals"], "limit_a": d["current_limit"]}}


def scenarios(fast: bool) -> dict[str, Any]:
    """The scenarios run: the built-ins, or in ``--fast`` mode shortened copies that still leave
    the slowest compared controller >= HELD_MIN_S in the band before the end (the report says
    "not settled within record" where one does not)."""
    from tecctl.control.scenarios import Disturbance, load_scenario

    full = {name: load_scenario(name) for name in SCENARIOS}
    if not fast:
        return full
    step, tr, dist = full["step"], full["tracking"], full["disturbance"]
    return {
        "step": replace(step, duration=20.0),
        "tracking": replace(tr, duration=50.0, setpoints=[(0.0, 25.0), (5.0, 27.0),
                                                          (25.0, 24.0)]),
        "disturbance": replace(dist, duration=25.0, disturbances=[
            Disturbance("current", 5.0, 1.0, 0.4)]),
    }


# -- one module ---------------------------------------------------------------------------------
def key(*parts: str) -> str:
    return "__".join(p.replace("+", "_") for p in parts)


def _clean(v: Any) -> Any:
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_clean(x) for x in v]
    return v


def _write(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(_clean(data), indent=1))
    tmp.replace(path)  # a reader never sees half a file; an interrupted write leaves none


def _failure(exc: BaseException) -> dict[str, Any]:
    from tecctl.errors import LimitTrip, TecctlError

    kind = ("limit trip" if isinstance(exc, LimitTrip) else
            "refused" if isinstance(exc, TecctlError) else "exception")
    return {"failure": kind, "error": f"{type(exc).__name__}: {exc}",
            "traceback": None if isinstance(exc, TecctlError) else traceback.format_exc(limit=4)}


def run_module(family: str, module: str, out: Path, fast: bool) -> dict[str, float]:
    """Every stage of one module (skipping what the cache holds); returns the seconds each
    stage took in this call (absent where cached)."""
    from tecctl.driver import Limits
    from tecctl_drivers.sim import SimDriver

    runs, work = out / "runs", out / "work" / family / module
    runs.mkdir(parents=True, exist_ok=True)
    work.mkdir(parents=True, exist_ok=True)
    # the window of the committed report (the CLI default before issue 17 made it 75 °C)
    limits = Limits(current_a=1.5, tc_min_c=-5.0, tc_max_c=85.0)
    cost: dict[str, float] = {}

    def driver(seed: int) -> Any:
        return SimDriver(preset=family, module=module, seed=seed, limits=limits)

    ident_path = runs / f"{key(family, module, 'ident')}.json"
    model_dir = work / "model"
    names = controllers()
    scens = scenarios(fast)
    loops_cached = all((runs / f"{key(family, module, s, c)}.json").is_file()
                       for s in scens for c in names)
    ident = json.loads(ident_path.read_text()) if ident_path.is_file() else None
    if ident is None or (not loops_cached and not model_dir.is_dir() and "failure" not in ident):
        ident = identify(family, module, work, fast, cost)
        _write(ident_path, ident)

    tuning = None
    tune_path = runs / f"{key(family, module, 'tune')}.json"
    if tune_path.is_file():
        tune = json.loads(tune_path.read_text())
    else:
        t0, c0 = time.perf_counter(), time.process_time()
        tune = tune_module(family, module, driver)
        cost["tune_s"] = time.perf_counter() - t0
        cost["tune_cpu_s"] = time.process_time() - c0
        _write(tune_path, tune)
    if "gains" in tune:
        from tecctl.control.tuning import TuneResult

        tuning = TuneResult.from_dict(tune["gains"])

    bound_path = runs / f"{key(family, module, 'bound')}.json"
    if not bound_path.is_file():
        t0, c0 = time.perf_counter(), time.process_time()
        _write(bound_path, reference(family, module, scens["step"]))
        cost["bound_s"] = time.perf_counter() - t0
        cost["bound_cpu_s"] = time.process_time() - c0

    resources = None
    t_loops = c_loops = 0.0
    for sc_name, scen in scens.items():
        for name in names:
            path = runs / f"{key(family, module, sc_name, name)}.json"
            if path.is_file():
                continue
            if resources is None:
                resources = controller_resources(names, model_dir if "failure" not in ident
                                                 else None, tuning)
            t0, c0 = time.perf_counter(), time.process_time()
            row = closed_loop(name, resources, scen, driver)
            t_loops += time.perf_counter() - t0
            c_loops += time.process_time() - c0
            _write(path, {"family": family, "module": module, "scenario": sc_name,
                          "controller": name, **row})
    if t_loops:
        cost["loops_s"], cost["loops_cpu_s"] = t_loops, c_loops
    if cost:
        cpath = runs / f"{key(family, module, 'cost')}.json"
        have = json.loads(cpath.read_text()) if cpath.is_file() else {}
        _write(cpath, {**have, **cost})
    return cost


def identify(family: str, module: str, work: Path, fast: bool,
             cost: dict[str, float]) -> dict[str, Any]:
    """Sweep and fit one module: the fit's identification outcome, or the failure."""
    from tecctl.acceptance.simsweep import simulated_sweep
    from tecctl.fitting import fit_module

    sweep_dir = work / "sweep"
    try:
        t0, c0 = time.perf_counter(), time.process_time()
        if sweep_dir.exists():
            shutil.rmtree(sweep_dir)
        # the sweep `tecctl excite --driver sim` writes (noise seeded by the profile, the CLI's
        # limits), shared with the acceptance bench
        simulated_sweep(family, module, sweep_dir, profile=PROFILE,
                        duration=FAST_SWEEP_S if fast else None)
        cost["sweep_s"] = time.perf_counter() - t0
        cost["sweep_cpu_s"] = time.process_time() - c0
        t0, c0 = time.perf_counter(), time.process_time()
        summary = fit_module(sweep_dir, work / "model", fit_options())
        cost["fit_s"] = time.perf_counter() - t0
        cost["fit_cpu_s"] = time.process_time() - c0
    except Exception as exc:  # a failure is a result here, reported per family
        return _failure(exc)
    gb = summary.greybox or {}
    return {"family": family, "module": module, "profile": PROFILE, "fast": fast,
            "options": fit_options().__dict__,
            "greybox": {k: gb.get(k) for k in (
                "ok", "validation", "validation_rmse_mk", "validation_rmse_truth_mk",
                "train_rmse_mk", "at_bounds", "fixed", "error", "structure")},
            "surrogates": {v: m.metrics for v, m in summary.models.items()},
            "warnings": summary.warnings}


def tune_module(family: str, module: str, driver: Callable[[int], Any]) -> dict[str, Any]:
    """``tecctl tune`` at its defaults, through the command's library call on the same open
    driver; gains that fail their check are not kept (the command writes none)."""
    from tecctl.control.tunepipe import tune_verified
    from tecctl.errors import VerificationFailed

    opts = tune_options()
    out: dict[str, Any] = {}
    try:
        with driver(opts["seed"]) as drv:
            try:
                res = tune_verified(drv, opts["method"], opts["rule"], opts["setpoint"],
                                    opts["test"], **opts["check"])
            except VerificationFailed as exc:  # the command keeps no gains
                out["verification"] = {"passed": False, **_failure(exc)}
                return out
        ver = res.verification
        out["verification"] = {"passed": True, "tries": len(ver.tries) if ver else 0}
        out["search"] = res.test.get("search")
        res.test["module"], res.test["preset"] = module, family
    except Exception as exc:
        return {**out, **_failure(exc)}
    out["gains"] = res.to_dict()
    return out


def reference(family: str, module: str, step_scenario: Any) -> dict[str, Any]:
    """The settling reference of the step on the module's true plant (noise-free)."""
    from tecctl.control.bounds_sim import step_reference
    from tecctl.plant.factory import make_plant

    horizon = step_scenario.duration - step_scenario.setpoints[1][0]
    try:
        ref = step_reference(make_plant(family, module), *STEP, horizon_s=horizon)
    except Exception as exc:
        return _failure(exc)
    return ref.to_dict()


def controller_resources(names: list[str], model: Path | None, tuning: Any) -> Any:
    """What ``tecctl control --model MODEL --gains GAINS`` hands its controllers: the identified
    model with its validation verdict (a model-based controller refuses one that failed it),
    the tuning, and the CLI's default MPC overshoot option. A controller whose need is missing
    is refused when it is built (a failure row)."""
    from tecctl.commands.control import control
    from tecctl.control.registry import ControllerResources
    from tecctl.errors import ConfigError

    res = ControllerResources(tuning=tuning, overshoot_mk=cli_default(control, "overshoot_mk"))
    if model is not None:
        from tecctl.surrogate.artifact import load_greybox

        try:
            found = load_greybox(model)
            res.greybox, res.greybox_validation = found.params, dict(found.validation)
        except ConfigError:
            pass  # no identified model in it: the controllers that need one are refused
    return res


def closed_loop(name: str, resources: Any, scen: Any, driver: Callable[[int], Any]
                ) -> dict[str, Any]:
    """One closed-loop run as ``tecctl control`` makes it by default (seed 0, the online
    supervisor on unless the command's default says otherwise; ``auto`` says what it ran): its
    metrics, how long the band was held before the record's end, or the failure."""
    import numpy as np

    from tecctl.commands.control import control
    from tecctl.control.build import build_controller, choose_auto
    from tecctl.control.loop import run_closed_loop
    from tecctl.control.metrics import BAND_K
    from tecctl.control.registry import AUTO

    t0 = time.perf_counter()
    chosen: dict[str, Any] = {}
    try:
        if name == AUTO:
            used, why = choose_auto(resources)
            chosen = {"controller_used": used, "fallback_reason": why}
        ctrl = build_controller(name, resources)
        if not cli_default(control, "no_supervisor"):
            from tecctl.control.base import Gains
            from tecctl.control.supervisor import Supervisor

            tuned = resources.tuning
            safe = None if tuned is None else Gains(tuned.kp, tuned.ki, tuned.kd, tuned.limit_a)
            ctrl = Supervisor(ctrl, safe, safe_name="pid" if tuned is None else "autotuned-pid",
                              disturbance_windows=tuple((d.start, d.start + d.duration)
                                                        for d in scen.disturbances))
        with driver(0) as drv:
            res = run_closed_loop(drv, ctrl, scen)
    except Exception as exc:
        return {**chosen, **_failure(exc)}
    tc = res.tc_true if res.tc_true is not None else res.tc_meas
    out = np.flatnonzero(np.abs(tc - res.setpoint) > BAND_K)
    held = scen.duration if out.size == 0 else float(scen.duration - res.t[out[-1]] - 0.01)
    return {**chosen, **res.metrics, **res.timing(), "held_s": held,
            "wall_s": time.perf_counter() - t0,
            "supervisor_events": list(getattr(res, "supervisor_events", []))}


# -- the run --------------------------------------------------------------------------------------
def module_names(spec: str) -> list[str]:
    """``--modules``: a count (SN0001..SNnnnn) or a comma-separated list of serials."""
    if spec.isdigit():
        return [f"SN{k:04d}" for k in range(1, int(spec) + 1)]
    return [m.strip() for m in spec.split(",") if m.strip()]


def run_all(families: list[str], modules: list[str], out: Path, fast: bool, workers: int) -> None:
    jobs = [(f, m) for f in families for m in modules]
    if workers <= 1:
        for f, m in jobs:
            print(f"{f} {m}: {_fmt_cost(run_module(f, m, out, fast))}", flush=True)
        return
    with ProcessPoolExecutor(max_workers=workers) as pool:
        futures = {pool.submit(run_module, f, m, out, fast): (f, m) for f, m in jobs}
        for fut in as_completed(futures):
            f, m = futures[fut]
            print(f"{f} {m}: {_fmt_cost(fut.result())}", flush=True)


def _fmt_cost(cost: dict[str, float]) -> str:
    return ", ".join(f"{k} {v:.1f}" for k, v in cost.items()) or "cached"


# -- the report -----------------------------------------------------------------------------------
def load(out: Path) -> dict[tuple[str, ...], dict[str, Any]]:
    """Every cached result by its key's parts: (family, module, stage) or (family, module,
    scenario, controller)."""
    res: dict[tuple[str, ...], dict[str, Any]] = {}
    for p in sorted((out / "runs").glob("*.json")):
        res[tuple(p.stem.split("__"))] = json.loads(p.read_text())
    return res


def f(v: Any, nd: int = 2) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    return f"{v:.{nd}f}"


def _median(xs: Iterable[float | None]) -> float | None:
    v = [x for x in xs if x is not None and math.isfinite(x)]
    return statistics.median(v) if v else None


def _max(xs: Iterable[float | None]) -> float | None:
    v = [x for x in xs if x is not None and math.isfinite(x)]
    return max(v) if v else None


def settled(row: dict[str, Any] | None, scenario: str) -> bool:
    """Whether a run settled: the scenario's settling (every change, or recovery after every
    disturbance) is finite and the band was held >= HELD_MIN_S before the record ended."""
    if row is None or "failure" in row:
        return False
    metric = {"step": "settling_s", "tracking": "settling_mean_s",
              "disturbance": "recovery_s"}[scenario]
    v = row.get(metric)
    return v is not None and math.isfinite(v) and (row.get("held_s") or 0.0) >= HELD_MIN_S


def step_settling(row: dict[str, Any] | None) -> float | None:
    return row.get("settling_s") if settled(row, "step") and row is not None else None


def noise_mk(family: str) -> float:
    from tecctl.plant.factory import make_plant

    return 1e3 * float(make_plant(family).noise_k)


def summarise(out: Path, families: list[str]) -> dict[str, Any]:
    """Every figure of the report, from the cache: per family, per controller, and the goals."""
    data = load(out)
    names = controllers()
    default = names[0]
    fams: dict[str, Any] = {}
    for fam in families:
        mods = sorted({k[1] for k in data if k[0] == fam})
        if not mods:
            continue
        rows: dict[str, Any] = {}
        for c in names:
            runs = {(m, s): data.get((fam, m, s, c.replace("+", "_"))) for m in mods
                    for s in SCENARIOS}
            present = {k: v for k, v in runs.items() if v is not None}
            ratios = []
            for m in mods:
                b = data.get((fam, m, "bound"), {})
                st = step_settling(runs.get((m, "step")))
                if st is not None and b.get("settling_s"):
                    ratios.append(st / b["settling_s"])
            overs = [r.get("overshoot_mk") for (m, s), r in present.items()
                     if s in ("step", "tracking") and "failure" not in r]
            rows[c] = {
                "runs": len(present),
                "settled": sum(settled(r, s) for (m, s), r in present.items()),
                "settled_by_scenario": {s: (sum(settled(present.get((m, s)), s) for m in mods),
                                            sum((m, s) in present for m in mods))
                                        for s in SCENARIOS},
                "not_within_record": sum(1 for (m, s), r in present.items() if "failure" not in r
                                         and (r.get("held_s") or 0.0) < HELD_MIN_S),
                "step_settling": [step_settling(runs.get((m, "step"))) for m in mods],
                "overshoots": overs,
                "overshoot_median": _median(overs), "overshoot_max": _max(overs),
                "pp_median": _median(r.get("stability_mk") for r in present.values()
                                     if "failure" not in r),
                "pp_max": _max(r.get("stability_mk") for r in present.values()
                               if "failure" not in r),
                "failures": [f"{m} {s}: {r['failure']} ({r['error']})"
                             for (m, s), r in present.items() if "failure" in r],
                "events": [f"{m} {s}: {r['supervisor_events']}" for (m, s), r in present.items()
                           if r.get("supervisor_events")],
                "used": sorted(r["controller_used"] for r in present.values()
                               if r.get("controller_used")),
                "ratio_to_reference": ratios,
            }
        ident = {m: data.get((fam, m, "ident"), {}) for m in mods}
        tune = {m: data.get((fam, m, "tune"), {}) for m in mods}
        bound = {m: data.get((fam, m, "bound"), {}) for m in mods}
        fams[fam] = {"modules": mods, "controllers": rows, "ident": ident, "tune": tune,
                     "bound": bound, "noise_mk": noise_mk(fam)}
    return {"families": fams, "default": default, "controllers": names,
            "goals": goals(fams, default)}


Goal = tuple[str, str, str, str]  # (goal, measured, target, met)


def goals(fams: dict[str, Any], default: str) -> list[Goal]:
    rows: list[Goal] = []
    if not fams:
        return rows
    worst = min(((fam, s, *d["controllers"][default]["settled_by_scenario"][s])
                 for fam, d in fams.items() for s in SCENARIOS),
                key=lambda x: x[2] / x[3] if x[3] else 0.0)
    rate = worst[2] / worst[3] if worst[3] else 0.0
    rows.append((f"`{default}` settles (±10 mK) on 100 % of modules of every family, every "
                 "scenario", f"lowest {100 * rate:.0f} % ({worst[0]}, {worst[1]}: "
                 f"{worst[2]}/{worst[3]})", "100 %", "yes" if rate == 1.0 else "NO"))

    def fraction(test: Callable[[float, float | None], bool], ref: str) -> tuple[int, int]:
        hit = n = 0
        for d in fams.values():
            best = d["controllers"][default]["step_settling"]
            for k, m in enumerate(d["modules"]):
                n += 1
                other = (d["bound"][m].get("settling_s") if ref == "reference" else
                         d["controllers"][ref]["step_settling"][k])
                if best[k] is not None and test(best[k], other):
                    hit += 1
        return hit, n

    for label, ref, test in (
            ("≤ 0.5× the paper's fixed `pid`", "pid",
             lambda a, b: b is None or a <= 0.5 * b),
            ("≤ the auto-tuned PID", "autotuned-pid", lambda a, b: b is None or a <= b),
            ("within 1.5× of the time-optimal reference (20 mK overshoot limit, true plant)",
             "reference", lambda a, b: b is not None and a <= 1.5 * b)):
        hit, n = fraction(test, ref)
        rows.append((f"`{default}` step settling {label}, on ≥ 95 % of modules",
                     f"{hit}/{n} ({100 * hit / max(n, 1):.0f} %)", "≥ 95 %",
                     "yes" if hit >= 0.95 * n else "NO"))
    med = _median(o for d in fams.values() for o in d["controllers"][default]["overshoots"])
    mx = _max(o for d in fams.values() for o in d["controllers"][default]["overshoots"])
    rows.append((f"`{default}` overshoot median (step and tracking, all modules)",
                 f"{f(med, 1)} mK", "≤ 10 mK", "yes" if med is not None and med <= 10 else "NO"))
    rows.append((f"`{default}` overshoot max", f"{f(mx, 1)} mK", "≤ 20 mK",
                 "yes" if mx is not None and mx <= 20 else "NO"))
    silent, oks = [], 0
    for fam, d in fams.items():
        lim = NOISE_FACTOR * d["noise_mk"]
        for m, ident in d["ident"].items():
            gb = ident.get("greybox") or {}
            if gb.get("ok"):
                oks += 1
                worst_rmse = _max([gb.get("validation_rmse_mk"), gb.get("validation_rmse_truth_mk")])
                if worst_rmse is None or worst_rmse > lim:
                    silent.append(f"{fam} {m}")
    rows.append(("no silent identification failure: every `ok: true` has free-run RMSE "
                 "(measured and true) ≤ 3× the sensor noise",
                 f"{len(silent)} of {oks} `ok` models over it"
                 + (f" ({', '.join(silent)})" if silent else ""), "0",
                 "yes" if not silent else "NO"))
    hit = n = 0
    for d in fams.values():
        st = d["controllers"].get("autotuned-pid", {}).get("settled_by_scenario", {})
        for s in SCENARIOS:
            a, b = st.get(s, (0, 0))
            hit, n = hit + a, n + b
    verified = [t.get("verification") for d in fams.values() for t in d["tune"].values()]
    if all(v is None for v in verified):
        rows.append(("`tecctl tune` gains settle on their own check (no `verify_gains` in the "
                     "library yet: the closed-loop runs of `autotuned-pid` stand in)",
                     f"{hit}/{n} runs settled", "100 %", "yes" if n and hit == n else "NO"))
    else:
        passed = sum(1 for v in verified if v and v.get("passed"))
        rows.append(("`tecctl tune` gains pass their own check (`verify_gains`), and their "
                     "`autotuned-pid` runs settle",
                     f"{passed}/{len(verified)} modules passed; {hit}/{n} runs settled", "100 %",
                     "yes" if passed == len(verified) and n and hit == n else "NO"))
        searched = [t.get("search") for d in fams.values() for t in d["tune"].values()]
        found = sum(1 for x in searched if x == "passed")
        hit = n = 0
        for d in fams.values():
            st = d["controllers"].get("searched-pid", {}).get("settled_by_scenario", {})
            for sc in SCENARIOS:
                a, b = st.get(sc, (0, 0))
                hit, n = hit + a, n + b
        rows.append(("the closed-loop gain search finds gains that pass their check, and their "
                     "`searched-pid` runs settle",
                     f"{found}/{len(searched)} modules; {hit}/{n} runs settled", "100 %",
                     "yes" if found == len(searched) and n and hit == n else "NO"))
    return rows


def write_report(out: Path, report: Path, families: list[str], meta: dict[str, Any]) -> None:
    s = summarise(out, families)
    default, names = s["default"], s["controllers"]
    L = ["# Robustness: the default pipeline on every plant family (issue 14)\n",
         f"Generated by `{meta['command']}` on {meta['date']} ({meta['machine']}); "
         f"wall time {meta['wall']}. Cache: `{out}/runs/*.json`. Every number below comes from "
         "that cache; nothing is written by hand.\n",
         f"Pipeline per module, through the library: `{PROFILE}` sweep on sim → `fit_module` at "
         f"`tecctl fit`'s defaults with a {FIT_BUDGET} budget (model `{fit_options().model}`, "
         "grey-box identification on) → `tecctl tune` defaults (relay + AMIGO, its closed-loop "
         "check, then tecctl's closed-loop 2-DOF gain search on the same driver) → "
         f"`tecctl control`'s default controller **`{default}`** (read from the command's "
         f"option default), with the paper's fixed `pid`, `autotuned-pid` (the rule's verified "
         f"gains) and `searched-pid` (the search's gains: the ablation of what `auto` owes to "
         f"the search) beside it, on "
         f"{', '.join(f'`{x}`' for x in SCENARIOS)}, scored on the true temperature of the "
         "sensed node (noise seed 0), each wrapped in the online supervisor as the command "
         "does by default." + (" **Fast mode: short scenarios and sweeps; not the "
                                          "benchmark's figures.**" if meta.get("fast") else ""),
         "\nA run counts as settled when the scenario's settling (step; every change of "
         "tracking; recovery after every disturbance pulse) is within ±10 mK and the band is "
         f"held ≥ {HELD_MIN_S:g} s before the record ends; rows with runs that do not hold it "
         "that long are marked 'not settled within record'. The time-optimal reference "
         "(`tecctl.control.bounds_sim.step_reference`) is computed on each module's true plant "
         "under a 20 mK overshoot limit: the fastest settling of bang–hold, bang–bang–hold and "
         "greedy dead-beat inputs found by search at 10 ms — an achievable input, so an *upper* "
         "bound on the true optimum (a ratio ≤ 1.5 against it is necessary, not sufficient, for "
         "being within 1.5× of the optimum); `reach` is the first time the full current reaches "
         "the band (a lower bound under the monotonicity the module docstring states). The "
         "reference is an open-loop input on the true plant, noise-free: it knows what no "
         "controller measures (on `lagged-sensor` the node itself moves in tens of ms while "
         "the thermistor reads it 0.3 s late).\n"]
    L.append("\n## Goals\n")
    L.append("| goal | measured | target | met |\n|---|---|---|---|")
    L += [f"| {g} | {m} | {t} | {ok} |" for g, m, t, ok in s["goals"]]
    L.append("\n## Closed loop, per family and controller\n")
    L.append("| family | controller | settled (step / tracking / disturbance) | step settling "
             "median / max (s) | settling / reference median / max | overshoot median / max (mK)"
             " | p-p median / max (mK) | failures | note |")
    L.append("|---|---|---|---|---|---|---|---|---|")
    for fam, d in s["families"].items():
        for c in names:
            r = d["controllers"][c]
            sbs = " / ".join(f"{a}/{b}" for a, b in r["settled_by_scenario"].values())
            st = [x for x in r["step_settling"] if x is not None]
            note = (f"{r['not_within_record']} run(s) not settled within record (band not "
                    f"held ≥ {HELD_MIN_S:g} s before the end)" if r["not_within_record"] else "")
            if r["events"]:
                note += f"; {len(r['events'])} run(s) with supervisor switches"
            if r["used"]:
                used = {u: r["used"].count(u) for u in sorted(set(r["used"]))}
                note += "; ran " + ", ".join(f"{u} ×{n}" for u, n in used.items())
            note = note.lstrip("; ")
            L.append(f"| {fam} | `{c}` | {sbs} | {f(_median(st))} / {f(_max(st))} | "
                     f"{f(_median(r['ratio_to_reference']))} / {f(_max(r['ratio_to_reference']))} "
                     f"| {f(r['overshoot_median'], 1)} / {f(r['overshoot_max'], 1)} | "
                     f"{f(r['pp_median'], 1)} / {f(r['pp_max'], 1)} | {len(r['failures'])} | "
                     f"{note} |")
    L.append("\n## Identification, tuning and the reference, per family\n")
    L.append("| family | modules | grey-box `ok` | free-run RMSE meas / true, median (mK) | "
             "3× noise (mK) | `ok` over 3× noise | fit failures | structure | tune failures | "
             "tune verification | reference settling median (s) / reach median (s) |")
    L.append("|---|---|---|---|---|---|---|---|---|---|---|")
    for fam, d in s["families"].items():
        ids = list(d["ident"].values())
        gbs = [i.get("greybox") or {} for i in ids]
        lim = NOISE_FACTOR * d["noise_mk"]
        over = sum(1 for g in gbs if g.get("ok") and (_max([g.get("validation_rmse_mk"),
                                                            g.get("validation_rmse_truth_mk")])
                                                      or math.inf) > lim)
        structures = sorted({str(g.get("structure") or "three-node") for g in gbs})
        tunes = list(d["tune"].values())  # a failed check is not a tune failure: counted apart
        ver = [t.get("verification") for t in tunes]
        ver_s = ("not in the library" if all(v is None for v in ver)
                 else f"{sum(1 for v in ver if v and v.get('passed'))}/{len(ver)} passed")
        refs = list(d["bound"].values())
        L.append(f"| {fam} | {len(ids)} | {sum(1 for g in gbs if g.get('ok'))}/{len(ids)} | "
                 f"{f(_median(g.get('validation_rmse_mk') for g in gbs), 1)} / "
                 f"{f(_median(g.get('validation_rmse_truth_mk') for g in gbs), 1)} | "
                 f"{lim:.1f} | {over} | {sum(1 for i in ids if 'failure' in i)} | "
                 f"{', '.join(structures)} | {sum(1 for t in tunes if 'failure' in t and not t.get('verification'))} | {ver_s} | "
                 f"{f(_median(b.get('settling_s') for b in refs))} / "
                 f"{f(_median(b.get('reach_s') for b in refs))} |")
    fails = [(fam, c, x) for fam, d in s["families"].items() for c in names
             for x in d["controllers"][c]["failures"]]
    fit_fails = [(fam, m, i["error"]) for fam, d in s["families"].items()
                 for m, i in d["ident"].items() if "failure" in i]
    if fails or fit_fails:
        L.append("\n## Failures\n")
        L += [f"- {fam} {m}: fit: {e}" for fam, m, e in fit_fails]
        # one line per family, controller and reason: the runs it hit, listed
        grouped: dict[tuple[str, str, str], list[str]] = {}
        for fam, c, x in fails:
            where, _, why = x.partition(": ")
            grouped.setdefault((fam, c, why), []).append(where)
        L += [f"- {fam} `{c}` ({len(runs)} run(s): {', '.join(runs)}): {why}"
              for (fam, c, why), runs in grouped.items()]
    cost = meta.get("cost") or {}
    if cost:
        L.append("\n## Cost per module (wall and CPU seconds, as measured when each stage ran)\n")
        L.append("| stage | median (s) | max (s) | modules |\n|---|---|---|---|")
        for stage, xs in cost.items():
            L.append(f"| {stage} | {f(_median(xs), 1)} | {f(_max(xs), 1)} | {len(xs)} |")
        cpu = {k: v for k, v in cost.items() if k.endswith("_cpu_s")}
        per_module = sum(statistics.fmean(xs) for xs in (cpu or cost).values() if xs)
        full = len(FAMILIES) * 12
        L.append(f"\nA module costs ~{per_module:.0f} s of one core (sum of the CPU means; "
                 f"the families differ: see the max); the full run ({len(FAMILIES)} families × "
                 f"12 modules) at this rate: ~{per_module * full / 2 / 60:.0f} min with "
                 "`--workers 2` on two free cores. The wall times were taken with other work on the "
                 f"machine (1-min load average {meta.get('load', 'n/a')} when the report was "
                 "written); the CPU times do not depend on it.")
    L.append("\nFigure: `robustness_reference.png` (step settling over the time-optimal reference, "
             "per family and controller; the dashed line is 1.5×).\n")
    report.parent.mkdir(parents=True, exist_ok=True)
    report.write_text("\n".join(L) + "\n")
    plot(s, report.parent / "robustness_reference.png")


def plot(s: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fams = list(s["families"])
    if not fams:
        return
    fig, ax = plt.subplots(figsize=(max(6.0, 1.3 * len(fams)), 4.5))
    width = 0.8 / len(s["controllers"])
    for j, c in enumerate(s["controllers"]):
        for i, fam in enumerate(fams):
            ys = s["families"][fam]["controllers"][c]["ratio_to_reference"]
            xs = [i + (j - (len(s["controllers"]) - 1) / 2) * width] * len(ys)
            ax.scatter(xs, ys, s=14, color=f"C{j}", label=c if i == 0 else None)
    ax.axhline(1.5, ls="--", color="0.4", lw=1)
    ax.axhline(1.0, ls=":", color="0.6", lw=1)
    ax.set_yscale("log")
    ax.set_xticks(range(len(fams)), fams, rotation=30, ha="right")
    ax.set_ylabel("step settling / time-optimal reference")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def collect_cost(out: Path) -> dict[str, list[float]]:
    cost: dict[str, list[float]] = {}
    for p in sorted((out / "runs").glob("*__cost.json")):
        for k, v in json.loads(p.read_text()).items():
            cost.setdefault(k, []).append(float(v))
    return cost


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("reports/robustness"),
                    help="cache and work directory (runs/*.json, work/)")
    ap.add_argument("--report", type=Path, default=Path("benchmarks/reports/robustness.md"))
    ap.add_argument("--families", default=None, help=f"comma-separated (default all: "
                                                        f"{','.join(FAMILIES)})")
    ap.add_argument("--modules", default=None, help="a count (12: SN0001..SN0012, the default) "
                                                      "or a comma-separated list of serials")
    ap.add_argument("--workers", type=int, default=2, help="processes (one module each)")
    ap.add_argument("--fast", action="store_true",
                    help="2 families x 2 modules, short sweeps and scenarios (the test suite's)")
    ap.add_argument("--report-only", action="store_true")
    args = ap.parse_args(argv)
    families = (args.families.split(",") if args.families
                else list(FAST_FAMILIES if args.fast else FAMILIES))
    unknown = [x for x in families if x not in FAMILIES]
    if unknown:
        sys.exit(f"error: unknown families {', '.join(unknown)}; choose from {', '.join(FAMILIES)}")
    modules = module_names(args.modules or ("2" if args.fast else "12"))
    if not modules:
        sys.exit("error: --modules names no module")
    t0 = time.perf_counter()
    if not args.report_only:
        run_all(families, modules, args.out, args.fast, args.workers)
    wall = time.perf_counter() - t0
    meta = {"command": "python benchmarks/robustness.py " + " ".join(argv if argv is not None
                                                                      else sys.argv[1:]),
            "date": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
            "machine": f"{platform.node()}, {platform.processor() or platform.machine()}, "
                       f"{os.cpu_count()} CPUs, Python {platform.python_version()}, "
                       f"--workers {args.workers}",
            "wall": "report only (from the cache)" if args.report_only else f"{wall:.0f} s",
            "fast": args.fast, "cost": collect_cost(args.out),
            "load": f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs"}
    write_report(args.out, args.report, families, meta)
    print(f"report: {args.report}")


if __name__ == "__main__":
    main()
