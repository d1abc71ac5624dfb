"""Honest baselines (issue 8): autotuned PID, MPC and the physical bounds, on both presets.

    python benchmarks/baselines.py --out reports/baselines      # sweeps and fits SN0001 itself
    python benchmarks/baselines.py --models-paper DIR --models-butterfly DIR --out reports/baselines
    python benchmarks/baselines.py --report-only --out reports/baselines   # rebuild the markdown
    python benchmarks/baselines.py --fast --out /tmp/baselines   # every row, short (the tests)

Each ``--models-*`` directory is a ``tecctl fit --budget 20% --model both`` output fitted on module
SN0001 of that preset (paper: ``calibration`` profile; butterfly: ``calibration-small``), with its
grey-box entry; without one the script sweeps and fits it itself (``OUT/models/``). Every run is cached in ``OUT/runs/*.json`` as it finishes, so an interrupted benchmark
keeps what it measured and ``--report-only`` rebuilds the report from the cache.

Rows per preset and scenario: ``pid`` (paper gains), ``autotuned-pid`` (relay test + AMIGO on
SN0001), ``mpc`` (grey-box model of SN0001), ``mpc-fixed-q`` (the same with a fixed estimator
noise, the ablation of the adaptive filter), ``mpc-oracle`` (true parameters, bounds study only),
``pinn+pid+pull`` (tecctl's hybrid; ``pinn+pid`` is the paper's), ``ukf+ff+pid``; the time-optimal bound and the noise floor. Robustness: the same
SN0001 gains/models run on SN0002 (±10 % spread), and the step with a 1 K ambient drift.

``--fast`` runs the same code, every row and bound, for the test suite: the sweeps capped at
:data:`FAST_SWEEP_S`, :data:`FAST_EPOCHS` training epochs and the grey-box search's quick form,
and short scenario records (:func:`scenarios`); its report says so in its header. It refuses an
``OUT`` that holds a full run's cache, and a full run refuses one that holds a fast run's.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import itertools
import json
import math
import os
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from tecctl.commands.control_setup import tune_on_driver
from tecctl.control.autotune import TuneResult
from tecctl.control.build import build_controller, choose_auto
from tecctl.control.loop import run_closed_loop
from tecctl.control.metrics import BAND_K
from tecctl.control.registry import ControllerResources, NoiseOptions
from tecctl.control.scenarios import Disturbance, Scenario, load_scenario
from tecctl.plant.params import module_params
from tecctl_drivers.sim import SimDriver

PRESETS = ("paper", "butterfly")
SCENARIOS = ("step", "tracking", "disturbance")
CONTROLLERS = ("pid", "autotuned-pid", "searched-pid", "mpc", "mpc-fixed-q", "mpc-oracle",
               "pinn+pid+pull", "ukf+ff+pid", "auto")
ROBUST = ("autotuned-pid", "searched-pid", "mpc", "mpc-fixed-q", "auto")
# ablation: the same MPC with the estimators' default fixed process noise (no adaptation)
FIXED_Q = NoiseOptions(q_dist_w=3e-3, q_boost=1.0)
BEST = "mpc"
FIT_ON, RUN_ON = "SN0001", "SN0002"
# --fast: each sweep capped (s), the nets' epochs, and the records of scenarios(fast=True)
FAST_SWEEP_S = 600.0
FAST_EPOCHS = 20
FAST_MARKER = "fast.json"


def scenarios(fast: bool = False) -> dict[str, Scenario]:
    """The scenarios run: the built-ins, or in ``--fast`` mode shortened copies whose segments
    still end in a settled steady-state window (metrics' 10 s) and leave a settled step HOLD_S:
    the step's record cut, tracking's first two changes 15 s apart, the disturbance's first
    pulse alone, at t = 3 s. Fresh objects each call."""
    full = {sc: load_scenario(sc) for sc in SCENARIOS}
    if not fast:
        return full
    step, tr, dist = full["step"], full["tracking"], full["disturbance"]
    first = dist.disturbances[0]
    return {"step": dataclasses.replace(step, duration=20.0),
            "tracking": dataclasses.replace(tr, duration=35.0, setpoints=[
                tr.setpoints[0], tr.setpoints[1], (20.0, tr.setpoints[2][1])]),
            "disturbance": dataclasses.replace(dist, duration=18.0, disturbances=[
                dataclasses.replace(first, start=3.0)])}


def ambient_step(step: Scenario | None = None) -> Scenario:
    s = load_scenario("step") if step is None else step
    return Scenario("step+ambient", "step 25 -> 27 °C with the ambient drifting +1 K over the run",
                    s.duration, s.initial_tc, list(s.setpoints),
                    [Disturbance("ambient", 0.0, s.duration, 1.0)])


def clean(m: dict[str, Any]) -> dict[str, Any]:
    return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in m.items()}


def run_all(args: argparse.Namespace) -> None:
    from tecctl.surrogate.artifact import load_greybox
    from tecctl.surrogate.infer import load_predictor

    runs = args.out / "runs"
    runs.mkdir(parents=True, exist_ok=True)
    scens = scenarios(args.fast)  # the bounds' records; each job gets its own copy
    for preset in args.presets.split(","):
        given = getattr(args, f"models_{preset}")
        mdir = Path(given) if given else fit_models(preset, args.out / "models", args.fast)
        tune_path = args.out / f"gains_{preset}_{FIT_ON}.json"
        if tune_path.is_file():
            tuning = TuneResult.load(tune_path)
        else:
            tuning = tune_on_driver(SimDriver(preset=preset, module=FIT_ON, seed=0), preset,
                                    FIT_ON)
            tuning.save(tune_path)
        found = load_greybox(mdir)
        # the model-based rows plan with the identified parameters as given (the study of
        # issue 8); `auto` gets the fit's validation verdict with them and decides on it, as
        # `tecctl control --model` does
        resources = ControllerResources(surrogates={"pinn": load_predictor(mdir / "pinn")},
                                        greybox=found.params, tuning=tuning)
        auto_resources = dataclasses.replace(resources,
                                             greybox_validation=dict(found.validation))
        choice = choose_auto(auto_resources)
        (args.out / f"auto_{preset}.json").write_text(json.dumps(
            {"controller_used": choice[0], "fallback_reason": choice[1]}, indent=1))
        jobs: list[tuple[str, str, Scenario]] = []
        for sc in SCENARIOS:
            jobs += [(c, FIT_ON, scenarios(args.fast)[sc]) for c in CONTROLLERS]
        for sc in ("step", "disturbance"):
            jobs += [(c, RUN_ON, scenarios(args.fast)[sc]) for c in ROBUST]
        jobs += [(c, FIT_ON, ambient_step(scenarios(args.fast)["step"])) for c in ROBUST]
        for name, module, scen in jobs:
            key = f"{preset}__{scen.name}__{module}__{name.replace('+', '_')}"
            path = runs / f"{key}.json"
            if path.is_file():
                continue
            resources.oracle = module_params(preset, module)
            if name == "mpc-fixed-q":
                resources.noise = FIXED_Q
                ctrl = build_controller("mpc", resources)
                ctrl.name = name
                resources.noise = NoiseOptions()
            elif name == "auto":
                auto_resources.oracle = resources.oracle
                ctrl = build_controller(name, auto_resources)
            else:
                ctrl = build_controller(name, resources)
            t0 = time.perf_counter()
            with SimDriver(preset=preset, module=module, seed=0) as drv:
                res = run_closed_loop(drv, ctrl, scen)
            wall = time.perf_counter() - t0
            path.write_text(json.dumps({"preset": preset, "scenario": scen.name, "module": module,
                                        "controller": name, "wall_s": wall,
                                        **clean({**res.metrics, **res.timing()})}, indent=1))
            print(f"{key}: {res.metrics.get('settling_s', float('nan')):.2f} s, "
                  f"rmse {res.metrics['rmse_mk']:.1f}, wall {wall:.1f}", flush=True)
            tc = res.tc_true if res.tc_true is not None else res.tc_meas
            np.savez(runs / f"{key}.npz", t=res.t, tc=tc, u=res.current, r=res.setpoint)
        bpath = runs / f"{preset}__bounds.json"
        have = json.loads(bpath.read_text()) if bpath.is_file() else {}
        bpath.write_text(json.dumps(compute_bounds(preset, have, scens), indent=1))


SWEEP_PROFILE = {"paper": "calibration", "butterfly": "calibration-small"}


def fit_models(preset: str, work: Path, fast: bool = False) -> Path:
    """What ``tecctl excite`` + ``tecctl fit --budget 20% --model both`` make for module FIT_ON
    of ``preset`` (the profile of :data:`SWEEP_PROFILE`), through the library; reused when a
    complete fit is already under ``work``. ``fast``: the sweep capped at FAST_SWEEP_S, the nets
    trained FAST_EPOCHS epochs, the grey-box search's quick form (``TECCTL_GREYBOX_SEARCH``)."""
    from tecctl.acceptance.simsweep import simulated_sweep
    from tecctl.commands.fit import fit
    from tecctl.errors import ConfigError
    from tecctl.fitting import GREYBOX_SEARCH_ENV, FitOptions, fit_module
    from tecctl.surrogate.artifact import load_greybox

    out = work / preset
    try:
        load_greybox(out)
        if (out / "nn").is_dir():
            return out
    except ConfigError:
        pass
    sweep = work / f"sweep_{preset}"
    if not fast:
        simulated_sweep(preset, FIT_ON, sweep, profile=SWEEP_PROFILE[preset])
        default = inspect.signature(fit).parameters
        fit_module(sweep, out, FitOptions(budget="20%", model="both", seed=default["seed"].default,
                                          max_epochs=default["max_epochs"].default))
        return out
    simulated_sweep(preset, FIT_ON, sweep, profile=SWEEP_PROFILE[preset], duration=FAST_SWEEP_S)
    default = inspect.signature(fit).parameters
    before = os.environ.get(GREYBOX_SEARCH_ENV)
    os.environ[GREYBOX_SEARCH_ENV] = "quick"
    try:
        fit_module(sweep, out, FitOptions(budget="20%", model="both", seed=default["seed"].default,
                                          max_epochs=FAST_EPOCHS))
    finally:
        if before is None:
            del os.environ[GREYBOX_SEARCH_ENV]
        else:
            os.environ[GREYBOX_SEARCH_ENV] = before
    return out


def compute_bounds(preset: str, have: dict[str, Any] | None = None,
                   scens: dict[str, Scenario] | None = None) -> dict[str, Any]:
    """The bounds of one preset; the LP estimates (minutes) are kept from ``have`` when there,
    the certified brackets and the rest (seconds) are always recomputed. ``scens``: the
    scenarios run (:func:`scenarios`; the built-ins when None)."""
    from tecctl.control.bounds import (
        disturbance_bound,
        min_settling_time,
        noise_floor,
        settling_bracket,
    )

    have = have or {}
    p = module_params(preset, FIT_ON)
    out: dict[str, Any] = {}
    tr = load_scenario("tracking") if scens is None else scens["tracking"]
    if "settling_s" in have.get("step", {}):
        out["step"] = {k: have["step"][k] for k in ("settling_s", "settling_nonlinear_s",
                                                    "max_violation_mk")}
    else:
        st = min_settling_time(p, 25.0, 27.0)
        out["step"] = {k: st[k] for k in ("settling_s", "settling_nonlinear_s", "max_violation_mk")}
    if "settling_mean_s" in have.get("tracking", {}):
        out["tracking"] = {k: v for k, v in have["tracking"].items() if k != "bracket"}
    else:
        changes = [min_settling_time(p, a[1], b[1]) for a, b in itertools.pairwise(tr.setpoints)]
        out["tracking"] = {"settling_each_s": [c["settling_s"] for c in changes],
                           "settling_mean_s": float(np.mean([c["settling_s"] for c in changes])),
                           "settling_nonlinear_each_s": [c["settling_nonlinear_s"]
                                                         for c in changes]}
    step = load_scenario("step") if scens is None else scens["step"]
    out["step"]["bracket"] = with_rmse(settling_bracket(p, 25.0, 27.0), step.duration)
    brackets = [settling_bracket(p, a[1], b[1]) for a, b in itertools.pairwise(tr.setpoints)]
    out["tracking"]["bracket"] = with_rmse({
        "lower_s": float(np.mean([x["lower_s"] for x in brackets])),
        "upper_s": float(np.mean([x["upper_s"] for x in brackets])),
        "sq_err_lower": float(sum(x["sq_err_lower"] for x in brackets)),
        "sq_err_upper": float(sum(x["sq_err_upper"] for x in brackets)),
        "each": brackets}, tr.duration)
    out["disturbance"] = disturbance_bound(p, 25.0, 0.4, 1.0)
    # the robustness runs are measured against the bounds of the module they ran on
    q = module_params(preset, RUN_ON)
    out[f"step@{RUN_ON}"] = {"bracket": with_rmse(settling_bracket(q, 25.0, 27.0), step.duration)}
    out[f"disturbance@{RUN_ON}"] = disturbance_bound(q, 25.0, 0.4, 1.0)
    out["noise_floor"] = [noise_floor(f) for f in (0.5, 1.0, 2.0)]
    return out


def with_rmse(bracket: dict[str, Any], duration_s: float) -> dict[str, Any]:
    """Add the RMSE bracket (mK) of a run of ``duration_s`` to a settling bracket."""
    return {**bracket,
            "rmse_lower_mk": 1e3 * math.sqrt(bracket["sq_err_lower"] / duration_s),
            "rmse_upper_mk": 1e3 * math.sqrt(bracket["sq_err_upper"] / duration_s)}


# -- report -------------------------------------------------------------------------------------
#: a step's settling counts only when the band then holds this long before the record ends
#: (control.md's rule); otherwise the cell says so
HOLD_S = 10.0


def step_settling(r: dict[str, Any], step: Scenario | None = None) -> str:
    """A step run's ±10 mK settling cell under the HOLD_S rule (the record of ``step``, the
    step scenario run; the built-in when None)."""
    v = r.get("settling_s")
    step = load_scenario("step") if step is None else step
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "not settled within the record"
    held = step.duration - step.setpoints[-1][0] - float(v)
    if held < HOLD_S:
        return f"not settled within the record ({float(v):.2f} s, then {held:.1f} s inside)"
    return f(v)


def f(v: Any, nd: int = 2) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "n/a"
    return f"{v:.{nd}f}"


def load_runs(out: Path) -> dict[tuple[str, str, str, str], dict[str, Any]]:
    res = {}
    for p in sorted((out / "runs").glob("*.json")):
        if p.name.endswith("bounds.json"):
            continue
        d = json.loads(p.read_text())
        res[(d["preset"], d["scenario"], d["module"], d["controller"])] = d
    return res


def ratio(a: Any, b: Any) -> float:
    if a is None or b is None or b == 0:
        return math.nan
    return float(a) / float(b)


def under_lower_bound(runs: dict[Any, Any], preset: str, bracket: dict[str, Any]) -> str:
    """How far this preset's step runs come in under the RMSE lower bound (a sentence)."""
    lower = bracket.get("rmse_lower_mk")
    rmses = [r["rmse_mk"] for c in CONTROLLERS
             if (r := runs.get((preset, "step", FIT_ON, c))) is not None]
    if lower is None or not rmses or not lower > 0:
        return "no step run to compare"
    worst = min(rmses) / lower - 1.0
    if worst >= 0:
        return "no step run here does"
    return f"the furthest step run here is {100 * -worst:.2g} % under it"


def write_report(out: Path, fast: bool = False, command: str = "python benchmarks/baselines.py"
                 ) -> None:
    """``OUT/baselines.md`` from the cache; ``command``: the invocation the header names."""
    runs = load_runs(out)
    scens = scenarios(fast)
    bounds = {p: json.loads((out / "runs" / f"{p}__bounds.json").read_text())
              for p in PRESETS if (out / "runs" / f"{p}__bounds.json").is_file()}
    autos = {p: json.loads((out / f"auto_{p}.json").read_text())
             for p in PRESETS if (out / f"auto_{p}.json").is_file()}
    L = ["# Honest baselines: autotuned PID, MPC and the physical bounds (issue 8)\n",
         f"Generated by `{command}`. Plant: the simulator, 100 Hz, ±1.5 A, "
         "2 mK sensor noise (seed 0); metrics on the true T_c, as in `control.md`. Models and "
         f"gains are fitted/tuned on module {FIT_ON} (surrogates and grey-box: `tecctl fit "
         "--budget 20% --model both`, paper on the `calibration` sweep, butterfly on "
         "`calibration-small`; autotune: relay test + AMIGO, `tecctl tune`). `mpc-oracle` uses "
         "the true module parameters and is for the bounds study only. A step's settling "
         f"counts only when the band then holds ≥ {HOLD_S:.0f} s before the record ends "
         "(control.md's rule). The issue-8 goals "
         f"below are scored for **`{BEST}`** (EKF state with innovation-adaptive process "
         "noise, the board's current offset planned around, linearised move-blocked QP); "
         "`mpc-fixed-q` is the same MPC with the estimators' default fixed noise (3e-3 W/√s), "
         "the ablation of the adaptive filter. `searched-pid` is tecctl's closed-loop 2-DOF gain "
         "search (`tecctl tune`'s default, on the same driver); `auto` is `tecctl control`'s "
         "default with the fit's validation verdict: " + "; ".join(
             f"on `{p}` it ran **`{a['controller_used']}`**"
             + (f" ({a['fallback_reason']})" if a.get("fallback_reason") else "")
             for p, a in autos.items()) + ".\n"]
    if fast:
        L.append(f"**Fast mode** (`--fast`): every row and bound of the full run, on sweeps capped "
                 f"at {FAST_SWEEP_S:.0f} s, {FAST_EPOCHS} training epochs and the grey-box search's "
                 "quick form (where no `--models-*` was given) and short records ("
                 + "; ".join(f"{name} {sc.duration:.0f} s" for name, sc in scens.items())
                 + f", the disturbance's one pulse at {scens['disturbance'].disturbances[0].start:g}"
                 " s): a check of the report's structure, not the benchmark's figures (those are "
                 "the full run's, `benchmarks/reports/baselines.md`).\n")
    summary: dict[str, list[Goal]] = {}
    for preset in PRESETS:
        L.append(f"\n## Preset `{preset}`\n")
        b = bounds.get(preset, {})
        for sc in SCENARIOS:
            L.append(f"\n### {sc}\n")
            L.append("| controller | settling ±10 mK (s) | RMSE (mK) | stability p-p (mK) | "
                     "SS err (mK) | overshoot (mK) | peak dev (mK) | recovery (s) | compute "
                     "p50 / p99 (ms) |")
            L.append("|---|---|---|---|---|---|---|---|---|")
            sk = "settling_mean_s" if sc == "tracking" else "settling_s"
            for c in CONTROLLERS:
                r = runs.get((preset, sc, FIT_ON, c))
                if r is None:
                    L.append(f"| {c} | (not run) |||||||")
                    continue
                cell = step_settling(r, scens["step"]) if sc == "step" else f(r.get(sk))
                L.append(f"| {c} | {cell} | {f(r['rmse_mk'], 1)} | "
                         f"{f(r['stability_mk'])} | {f(r['ss_error_mk'])} | "
                         f"{f(r.get('overshoot_mk'), 1)} | {f(r.get('peak_dev_mk'), 1)} | "
                         f"{f(r.get('recovery_s'))} | {f(r['compute_p50_ms'], 3)} / "
                         f"{f(r['compute_p99_ms'], 3)} |")
            if sc in b:
                bb = b[sc]
                if sc == "disturbance":
                    L.append(f"| **bound** (true model, reacts 1 period late) | — | — | — | — | — "
                             f"| {f(bb.get('peak_dev_mk'), 1)} | — | — |")
                else:
                    br = bb.get("bracket", {})
                    L.append(f"| **bound, certified bracket** (true nonlinear plant) | "
                             f"{f(br.get('lower_s'))} – {f(br.get('upper_s'))} | "
                             f"{f(br.get('rmse_lower_mk'), 1)} – {f(br.get('rmse_upper_mk'), 1)} "
                             "| — | — | — | — | — | — |")
                    L.append(f"| time-optimal estimate (LP, linearised) | {f(bb.get(sk))} | — | — "
                             "| — | — | — | — | — |")
        if "noise_floor" in b:
            nf = {round(x["bandwidth_hz"], 1): x for x in b["noise_floor"]}
            L.append("\nNoise floor (2 mK white sensor noise through an ideal first-order loop): "
                     + "; ".join(f"{k:g} Hz: p-p {v['stability_pp_mk']:.2f} mK, mean |e| "
                                 f"{v['mean_abs_mk']:.2f} mK, RMS {v['rms_mk']:.2f} mK"
                                 for k, v in nf.items()) + ".")
        if "step" in b and "bracket" in b["step"]:
            L.append("\nThe certified bracket (`tecctl.control.bounds.settling_bracket`): the lower "
                     "end is the first time T_c can reach the band at all (full current toward "
                     "the setpoint); the upper end is the settling of an admissible policy on the "
                     "true plant (a greedy dead-beat law at 10 ms). The optimum lies between; where "
                     "the two coincide the bound is exact. Goals below are checked against the "
                     "upper end (the optimum is no later) and, to be strict, the lower end. The "
                     "RMSE bracket comes from the same two trajectories: until the full-current "
                     "trajectory reaches the band no admissible current has T_c nearer the "
                     "setpoint, so its error energy over the run's duration is a lower bound on "
                     "any controller's RMSE (computed from an exactly settled start; a run whose "
                     "sensor-noise offset at the step happens to point toward the target can come "
                     f"in under it: {under_lower_bound(runs, preset, b['step']['bracket'])}); "
                     "the upper end is the dead-beat law's RMSE.")
        if "disturbance" in b:
            L.append("\nDisturbance bound: the least peak |e| after the +0.4 A pulse when the "
                     "controller can first act one period after its onset (the readback shows it "
                     "then), from the linearised plant at the settled hold (the first period, "
                     "which no controller can touch, is most of it). A run can come in a few "
                     "tenths of a mK under it when its sensor-noise offset at the onset points "
                     "away from the kick. The same LP's recovery time "
                     f"({f(b['disturbance'].get('recovery_s'))} s) is not a bound (linearised "
                     "about the peak-minimising current; `mpc` recovers faster) and is not used.")
        if "step" in b:
            L.append(f"\nStep bound: LP solution {f(b['step']['settling_s'])} s; its re-simulation "
                     f"on the nonlinear plant settles at {f(b['step']['settling_nonlinear_s'])} s "
                     f"(largest violation after the LP's time {f(b['step']['max_violation_mk'])} "
                     "mK).")
        L.append("\n### Robustness\n")
        L.append(f"Gains/models of {FIT_ON} run on {RUN_ON} (±10 % spread), and the step with the "
                 "ambient drifting +1 K over the run.\n")
        L.append("| case | controller | settling (s) | RMSE (mK) | stability p-p (mK) | SS err (mK) "
                 "| overshoot (mK) | peak dev (mK) |")
        L.append("|---|---|---|---|---|---|---|---|")
        for sc, mod in (("step", RUN_ON), ("disturbance", RUN_ON), ("step+ambient", FIT_ON)):
            for c in ROBUST:
                r = runs.get((preset, sc, mod, c))
                if r is None:
                    continue
                cell = step_settling(r, scens["step"]) if sc in ("step", "step+ambient") else \
                    f(r.get("settling_s"))
                L.append(f"| {sc} on {mod} | {c} | {cell} | {f(r['rmse_mk'], 1)} "
                         f"| {f(r['stability_mk'])} | {f(r['ss_error_mk'])} | "
                         f"{f(r.get('overshoot_mk'), 1)} | {f(r.get('peak_dev_mk'), 1)} |")
            if sc == "step" and mod == RUN_ON:
                br = (b.get(f"step@{RUN_ON}") or {}).get("bracket", {})
                if br:
                    L.append(f"| {sc} on {mod} | **bound, certified bracket** | "
                             f"{f(br.get('lower_s'))} – {f(br.get('upper_s'))} | "
                             f"{f(br.get('rmse_lower_mk'), 1)} – {f(br.get('rmse_upper_mk'), 1)} "
                             "| — | — | — | — |")
            if sc == "disturbance" and mod == RUN_ON:
                bd = b.get(f"disturbance@{RUN_ON}") or {}
                if bd:
                    L.append(f"| {sc} on {mod} | **bound** | — | — | — | — | — | "
                             f"{f(bd.get('peak_dev_mk'), 1)} |")
        L.append("\n### Goals for the best controller\n")
        rows = goals(preset, runs, b)
        L.append("| goal | value | target | bound-limited best | met |\n|---|---|---|---|---|")
        L += [f"| {name} | {f(val)} | {f(target)} | "
              f"{f(possible) if possible is not None else '—'} | {verdict} |"
              for name, val, target, possible, verdict in rows]
        summary[preset] = rows
    L.append("\n## What is not met, and why\n")
    for preset, rows in summary.items():
        missed = [(name, val, verdict) for name, val, _, _, verdict in rows if verdict != "yes"]
        L.append(f"- `{preset}`: {len(rows) - len(missed)} of {len(rows)} goals met. "
                 + ("; ".join(f"{name} = {f(val)} ({verdict})" for name, val, verdict in missed)
                    or "all met") + ".")
    L.append(not_met_prose(runs, bounds, summary))
    L.append("\nFigures (both presets side by side, true T_c or its error above the current): "
             + ", ".join(f"`baselines_{k}.png` ({v[0]} on {v[1]}: {', '.join(v[2])})"
                         for k, v in FIGURES.items()) + ".\n")
    (out / "baselines.md").write_text("\n".join(L) + "\n")


def not_met_prose(runs: dict[Any, Any], bounds: dict[str, Any], summary: dict[str, list[Goal]]
                  ) -> str:
    """Why the unmet goals are unmet, and the trade-offs the goals do not score; every figure
    from the cached runs and bounds."""
    def g(preset: str, sc: str, c: str, k: str) -> Any:
        return (runs.get((preset, sc, FIT_ON, c)) or {}).get(k)

    def bracket(preset: str) -> dict[str, Any]:
        return (bounds.get(preset, {}).get("step") or {}).get("bracket") or {}

    out = []
    no = [(name, v) for rows in summary.values() for name, _, _, _, v in rows if v.startswith("NO")]
    hard_no = [name for name, v in no if "physically impossible" not in v]
    if no:
        out.append("\nEvery NO above is a goal that the bound alone already misses: no controller "
                   "can meet it on this plant." if not hard_no else
                   "\nNot every NO above is physically impossible: " + "; ".join(hard_no) + ".")
    pa, pb = bracket("paper"), bracket("butterfly")
    at_paper = g("paper", "step", "autotuned-pid", "settling_s")
    if pa and at_paper is not None:
        out.append(f" On `paper` the cold node is driven directly (the Peltier current reaches T_c "
                   f"within a period), so a well-tuned PI is already near the time-optimal step "
                   f"({f(at_paper)} s against {f(pa.get('upper_s'))} s) and '≤ 0.5× the auto-tuned "
                   "settling' would mean settling before T_c can even reach the band at full "
                   "current; the tracking RMSE of a multi-kelvin step is fixed by the "
                   "current-limited rise (every controller, the auto-tuned PID included, rides the "
                   "current limit there); the disturbance peak is the kick of the one period "
                   "before any controller can react.")
    undecided = [name for name, _, _, _, v in summary.get("butterfly", [])
                 if v.startswith("undecided")]
    if pb and undecided:
        out.append(f" 'Undecided' rows: on `butterfly` the bracket's ends differ "
                   f"({f(pb.get('lower_s'))} s: first entry to the band; {f(pb.get('upper_s'))} "
                   f"s: dead-beat), so whether `{BEST}` is within 1.5× of the true optimum can be "
                   "decided only against the upper end; the linearised LP estimate is not a "
                   "bound.")
    over = g("butterfly", "step", BEST, "overshoot_mk")
    amb, amb_at = (g("paper", "step+ambient", c, "ss_error_mk") for c in (BEST, "autotuned-pid"))
    trade = []
    if over is not None:
        trade.append(f"on `butterfly` `{BEST}` overshoots the step by {f(over, 1)} mK (minimising "
                     "squared error, it pre-heats the mount through the fast cold node; a laser "
                     "line that cares about the overshoot itself would want the opt-in overshoot "
                     "constraint)")
    if amb is not None and amb_at is not None:
        trade.append(f"the low steady-state process noise that gives the stability figures lets "
                     f"the ambient ramp through as a mean error of {f(amb)} mK on `paper` (vs "
                     f"{f(amb_at)} mK auto-tuned; {f(1e3 * BAND_K / amb, 1) if amb else 'n/a'}× "
                     f"inside ±{1e3 * BAND_K:.0f} mK)")
    if trade:
        out.append("\n\nTrade-offs the goals do not score, for the record: " + "; ".join(trade)
                   + ".")
    return "".join(out)


# (goal, value, target, bound-limited best or None, verdict)
Goal = tuple[str, float, float, float | None, str]


def goals(preset: str, runs: dict[Any, Any], b: dict[str, Any]) -> list[Goal]:
    """The goals of one preset. "bound-limited best" is the ratio the physical bound alone
    gives (the certified lower settling / RMSE, the disturbance bound) over the same baseline:
    where it already misses the target, no controller can meet the goal on this plant."""
    rows: list[Goal] = []

    def g(sc: str, c: str, k: str, mod: str = FIT_ON) -> Any:
        return (runs.get((preset, sc, mod, c)) or {}).get(k)

    def add(name: str, val: float, target: float, possible: float | None = None,
            undecided: bool = False) -> None:
        ok = val <= target
        if ok:
            verdict = "yes"
        elif undecided:
            verdict = ("undecided: the bracket is not tight here (the optimum lies between its "
                       "ends; against the upper end the goal is met)")
        elif possible is not None and possible > target:
            verdict = "NO: physically impossible (the bound alone is " + f(possible) + ")"
        else:
            verdict = "NO"
        rows.append((name, val, target, possible, verdict))

    nf = {round(x["bandwidth_hz"], 1): x for x in b.get("noise_floor", [])}.get(1.0)
    cases = [("step", FIT_ON, "step"), ("tracking", FIT_ON, "tracking"),
             ("step", RUN_ON, f"step@{RUN_ON}"), ("step+ambient", FIT_ON, "step")]
    for sc, mod, bkey in cases:
        label = sc if mod == FIT_ON and sc != "step+ambient" else f"robust {sc} on {mod}"
        sk = "settling_mean_s" if sc == "tracking" else "settling_s"
        best, at = g(sc, BEST, sk, mod), g(sc, "autotuned-pid", sk, mod)
        br = (b.get(bkey) or {}).get("bracket")
        if best is None:
            continue
        if br:
            r_up = ratio(best, br["upper_s"])
            add(f"{label}: settling / optimal (vs bracket upper end)", r_up, 1.5)
            add(f"{label}: settling / optimal (vs bracket lower end, strict)",
                ratio(best, br["lower_s"]), 1.5, undecided=r_up <= 1.5)
        if at:
            add(f"{label}: settling / autotuned", ratio(best, at), 0.5,
                ratio(br["lower_s"], at) if br else None)
        if sc == "tracking" and br:
            add("tracking RMSE / autotuned", ratio(g(sc, BEST, "rmse_mk"),
                                                   g(sc, "autotuned-pid", "rmse_mk")), 0.5,
                ratio(br["rmse_lower_mk"], g(sc, "autotuned-pid", "rmse_mk")))
        if nf:
            add(f"{label}: stability / noise floor (1 Hz)",
                ratio(g(sc, BEST, "stability_mk", mod), nf["stability_pp_mk"]), 1.5)
    for mod, bkey in ((FIT_ON, "disturbance"), (RUN_ON, f"disturbance@{RUN_ON}")):
        label = "disturbance" if mod == FIT_ON else f"robust disturbance on {mod}"
        at = g("disturbance", "autotuned-pid", "peak_dev_mk", mod)
        if g("disturbance", BEST, "peak_dev_mk", mod) is None:
            continue
        bound = (b.get(bkey) or {}).get("peak_dev_mk")
        add(f"{label}: peak / autotuned", ratio(g("disturbance", BEST, "peak_dev_mk", mod), at),
            0.3, ratio(bound, at) if bound is not None else None)
        if nf:
            add(f"{label}: stability / noise floor (1 Hz)",
                ratio(g("disturbance", BEST, "stability_mk", mod), nf["stability_pp_mk"]), 1.5)
    c = max((g(sc, BEST, "compute_p50_ms") or 0.0) for sc in SCENARIOS)
    add("compute p50 (ms), MPC (largest over the scenarios)", c, 2.0)
    return rows


# (scenario, module, controllers, time window (s), error zoom (mK) or None for absolute Tc)
FIGURES = {
    "step": ("step", FIT_ON, ("pid", "autotuned-pid", "mpc", "mpc-oracle", "ukf+ff+pid"),
             (4.5, 12.0), None),
    "tracking": ("tracking", FIT_ON, ("autotuned-pid", "mpc", "pinn+pid+pull", "ukf+ff+pid"),
                 (0.0, 155.0), None),
    "disturbance": ("disturbance", FIT_ON, ("pid", "autotuned-pid", "mpc", "pinn+pid+pull",
                                            "ukf+ff+pid"), (29.5, 36.0), 300.0),
    "robust": ("step", RUN_ON, ("autotuned-pid", "mpc", "mpc-fixed-q"), (4.9, 6.5), 60.0),
}


def plot(out: Path, fast: bool = False) -> None:
    """One PNG per figure: both presets side by side, T_c (or its error) above the current
    (``fast``: the disturbance window moved with the fast record's pulse)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shift = {}
    if fast:
        shift["disturbance"] = (scenarios(True)["disturbance"].disturbances[0].start
                                - load_scenario("disturbance").disturbances[0].start)
    for fig_name, (sc, mod, ctrls, (t0, t1), zoom) in FIGURES.items():
        if fig_name in shift:
            t0, t1 = t0 + shift[fig_name], t1 + shift[fig_name]
        fig, axes = plt.subplots(2, 2, figsize=(12, 7), squeeze=False, sharex="col")
        drawn = False
        for j, preset in enumerate(PRESETS):
            for c in ctrls:
                p = out / "runs" / f"{preset}__{sc}__{mod}__{c.replace('+', '_')}.npz"
                if not p.is_file():
                    continue
                d = np.load(p)
                m = (d["t"] >= t0) & (d["t"] <= t1)
                y = 1e3 * (d["tc"] - d["r"]) if zoom else d["tc"]
                axes[0][j].plot(d["t"][m], y[m], label=c, lw=1)
                axes[1][j].plot(d["t"][m], d["u"][m], label=c, lw=1)
                drawn = True
            if zoom:
                axes[0][j].axhspan(-10, 10, color="0.88")
                axes[0][j].set_ylim(-zoom, zoom)
                axes[0][j].set_ylabel("T_c − setpoint (mK)")
            else:
                axes[0][j].set_ylabel("true T_c (°C)")
            axes[0][j].set_title(f"{preset}: {sc} on {mod}")
            axes[1][j].set_ylabel("current (A)")
            axes[1][j].set_xlabel("t (s)")
            axes[0][j].legend(fontsize=8)
        fig.tight_layout()
        if drawn:
            fig.savefig(out / f"baselines_{fig_name}.png", dpi=110)
        plt.close(fig)


def check_cache(out: Path, fast: bool) -> None:
    """Refuse to mix a --fast run's cache with a full run's under one ``out``; mark a fast one."""
    marker = out / FAST_MARKER
    if not fast:
        if marker.is_file():
            raise SystemExit(f"{out} holds a --fast run's cache: give a full run another --out")
        return
    if not marker.is_file() and any((out / "runs").glob("*.json")):
        raise SystemExit(f"{out} holds a full run's cache: give the --fast run another --out")
    out.mkdir(parents=True, exist_ok=True)
    marker.write_text(json.dumps({"fast": True}, indent=1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("reports/baselines"))
    ap.add_argument("--models-paper", default=None)
    ap.add_argument("--models-butterfly", default=None)
    ap.add_argument("--presets", default=",".join(PRESETS))
    ap.add_argument("--report-only", action="store_true")
    ap.add_argument("--fast", action="store_true",
                    help="every row and bound on short sweeps, fits and records (the tests)")
    args = ap.parse_args()
    check_cache(args.out, args.fast)
    if not args.report_only:
        run_all(args)
    if args.fast:
        command = shlex.join(["python", "benchmarks/baselines.py", "--fast",
                              *(a for a in sys.argv[1:] if a != "--fast")])
        write_report(args.out, fast=True, command=command)
        plot(args.out, fast=True)
    else:
        write_report(args.out)
        plot(args.out)
    print(f"report: {args.out / 'baselines.md'}")


if __name__ == "__main__":
    main()
