"""Reproduce the seed paper's Table 4 (closed loop, section 5.4) on our simulator.

    python benchmarks/control.py [--out reports/control] [--budget 100%] [--models DIR]
                                 [--copy-to benchmarks/reports] [--fast]

Sweeps module SN0001 on the ``paper`` preset with the ``calibration`` profile, fits the PINN and
the NN (``tecctl fit --model both``), then runs every controller on the three scenarios (step,
tracking, disturbance) against the same simulated module, and writes the whole ``control.md``
(header included: Table 4 side by side with the paper for the paper's four controllers, tecctl's
additions as their own rows, an ablation of what each addition buys, the headline ratios, the
fixed PID on the nominal plant, per-cycle compute and wall times), ``results.json`` and one
Fig. 5-7 style PNG per scenario. The hybrids' free constants are tuned by
``benchmarks/tune_hybrid.py`` on modules no report evaluates; the header prints where the ones
in hybrid.py were chosen (``CONSTANTS_CHOSEN_ON``). ``--fast``: a capped sweep,
20 training epochs, no grey-box, short records and three controllers, for the test suite (the structure of
the report, not its numbers).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from tecctl.control.build import build_controller
from tecctl.control.controllers import Controller, Gains, PidController
from tecctl.control.hybrid import (
    CONSTANTS_CHOSEN_ON,
    PAPER_TRAJECTORY,
    PULL_DEFAULTS,
    BisectionInverter,
    HybridController,
    ReferenceModel,
    SurrogateRateModel,
    blend_weights,
    paper_hybrid,
)
from tecctl.control.loop import LoopResult, run_closed_loop
from tecctl.control.metrics import BAND_K
from tecctl.control.pid import PAPER_KI, PAPER_KP
from tecctl.control.plots import plot_runs
from tecctl.control.registry import ControllerResources, NoiseOptions
from tecctl.control.scenarios import Scenario, load_scenario
from tecctl.surrogate.infer import load_predictor
from tecctl_drivers.sim import SimDriver

# Table 4 of the paper: step/tracking columns (SS err mK, settling s, RMSE mK, stability mK);
# disturbance columns (peak deviation mK, recovery s, RMSE mK, stability mK).
PAPER_T4: dict[str, dict[str, tuple[float | None, ...]]] = {
    "step": {"pid": (8.2, 18.3, 145.6, 12.4), "is-pid": (5.7, 14.1, 112.3, 8.5),
             "nn+pid": (3.1, 9.4, 68.7, 5.2), "pinn+pid": (2.3, 7.2, 52.1, 3.6)},
    "tracking": {"pid": (12.5, None, 186.4, 15.3), "is-pid": (8.4, None, 143.7, 10.8),
                 "nn+pid": (4.2, None, 79.5, 6.1), "pinn+pid": (2.8, None, 58.3, 4.2)},
    "disturbance": {"pid": (6.8, 16.5, 4.3, 12.1), "is-pid": (5.1, 13.2, 3.2, 8.7),
                    "nn+pid": (2.9, 8.8, 1.9, 5.4), "pinn+pid": (1.8, 6.5, 1.2, 3.8)},
}
PAPER_HEADLINES = {"settling": -60.0, "tracking_rmse": -69.0, "disturbance_peak": -74.0}
PAPER_CONTROLLERS = ["pid", "is-pid", "nn+pid", "pinn+pid"]
# tecctl's additions: the hybrid with the trajectory pull, and the hidden-node estimation issue's
# feedforward from the identified three-node model at the Kalman-estimated state
PULL = ["nn+pid+pull", "pinn+pid+pull"]
ESTIMATED = ["ukf+ff+pid", "ekf+ff+pid"]
SCENARIOS = ["step", "tracking", "disturbance"]
#: the step record: the paper's Fig. 5 is 60 s; ours runs long enough that the slowest
#: controller compared (the fixed PID, ±10 mK) can be seen holding the band
STEP_RECORD_S = 125.0
#: the paper's step record (Fig. 5)
PAPER_STEP_RECORD_S = 60.0
#: a settling or recovery time counts only if the band then holds this long before the next event
#: or the end of the record; otherwise the row says "not settled within the record"
HOLD_S = 10.0
NOT_SETTLED = "not settled within the record"


def run(cmd: list[str]) -> None:
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)


def f(v: Any, nd: int = 1) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float) and math.isnan(v):
        return "n/a"
    return f"{v:.{nd}f}"


def pct(new: float, old: float) -> str:
    if any(isinstance(x, float) and math.isnan(x) for x in (new, old)) or old == 0:
        return "n/a"
    return f"{100.0 * (new - old) / old:+.0f} %"


def settle_hold(t: np.ndarray, e: np.ndarray, start: float, end: float, band: float
                ) -> tuple[float, float]:
    """(time from ``start`` until |e| stays inside ``band`` up to ``end``, how long it then holds
    before ``end``); (NaN, 0) if it is outside at the end. ``t``, ``e``: shape (n,)."""
    m = (t >= start) & (t < end)
    tw, ew = t[m], e[m]
    outside = np.flatnonzero(np.abs(ew) > band)
    if outside.size == 0:
        return 0.0, float(end - start)
    last = int(outside[-1])
    if last == len(ew) - 1:
        return math.nan, 0.0
    return float(tw[last + 1] - start), float(end - tw[last + 1])


def judged(res: LoopResult, scen: Scenario) -> dict[str, Any]:
    """Settling (±10 mK and 2 % of each step) and disturbance recovery with the report's rule:
    each counts only when the band then holds for HOLD_S before the next event or the end."""
    t = res.t
    tc = res.tc_true if res.tc_true is not None else res.tc_meas
    e = tc - scen.setpoint_array(t)
    events = [*scen.events(), scen.duration]
    out: dict[str, Any] = {}
    changes = scen.setpoints[1:]
    if changes:
        prev = scen.setpoints[0][1]
        per: list[dict[str, float]] = []
        for ts, v in changes:
            nxt = min(ev for ev in events if ev > ts)
            row = {}
            for key, band in (("s10", BAND_K), ("s2", max(0.02 * abs(v - prev), 1e-6))):
                st, hold = settle_hold(t, e, ts, nxt, band)
                row[key] = st if hold >= HOLD_S else math.nan
                row[key + "_hold"] = hold
            per.append(row)
            prev = v
        for key in ("s10", "s2"):
            vals = [p[key] for p in per]
            out[key] = vals[-1] if len(vals) == 1 else (
                float(np.mean(vals)) if not any(map(math.isnan, vals)) else math.nan)
            out[key + "_hold_min"] = min(p[key + "_hold"] for p in per)
    if scen.disturbances:
        recs, holds = [], []
        for d in scen.disturbances:
            nxt = min(ev for ev in events if ev > d.start)
            st, hold = settle_hold(t, e, d.start, nxt, BAND_K)
            recs.append(st if hold >= HOLD_S else math.nan)
            holds.append(hold)
        out["recovery"] = max(recs) if not any(map(math.isnan, recs)) else math.nan
        out["recovery_hold_min"] = min(holds)
    return out


def saturation(res: LoopResult) -> dict[str, float]:
    """How long the current sat at the output limit (within 1 mA), and its largest |u|."""
    limit = Gains().limit_a
    at_limit = np.abs(res.current) >= limit - 1e-3
    dt = float(np.median(np.diff(res.t))) if len(res.t) > 1 else 0.0
    return {"u_max_a": float(np.max(np.abs(res.current))), "u_limit_s": float(at_limit.sum() * dt)}


def tuning_set_note(module: str) -> str:
    """Which modules the committed ``tune_hybrid.py`` run tuned on, against the one evaluated
    here (from benchmarks/reports/tune_hybrid.json, the run hybrid.py's constants come from)."""
    path = Path(__file__).resolve().parent / "reports" / "tune_hybrid.json"
    try:
        tuned = list(json.loads(path.read_text())["modules"])
    except (OSError, ValueError, KeyError):
        return f"(no committed tuning run at {path.name}: the tuning set is not known here)."
    if module in tuned:
        return (f"**the module this report evaluates, {module}, is one of the tuning modules "
                f"({', '.join(tuned)})**.")
    return f"the tuning modules ({', '.join(tuned)}) do not include {module}, the module evaluated here."


def sv(v: float, unit: str = "") -> str:
    """A settling/recovery cell under the report's rule."""
    return NOT_SETTLED if math.isnan(v) else f"{v:.1f}{unit}"


def scenarios(fast: bool) -> dict[str, Scenario]:
    sc = {s: load_scenario(s) for s in SCENARIOS}
    sc["step"] = dataclasses.replace(sc["step"], duration=STEP_RECORD_S,
                                     description=sc["step"].description.replace(
                                         "60 s (the paper's Fig. 5)",
                                         "(the paper's Fig. 5 records 60 s)"))
    if fast:
        sc["step"] = dataclasses.replace(sc["step"], duration=20.0)
        sc["tracking"] = dataclasses.replace(sc["tracking"], duration=35.0,
                                             setpoints=sc["tracking"].setpoints[:2])
        sc["disturbance"] = dataclasses.replace(sc["disturbance"], duration=45.0,
                                                disturbances=sc["disturbance"].disturbances[:1])
    return sc


def ablation_controllers(pinn: Any) -> dict[str, Any]:
    """From the paper's pinn+pid to tecctl's pinn+pid+pull, one addition at a time: a factory,
    or the registered name whose Table 4 run it is (reused, not rerun)."""
    def model() -> SurrogateRateModel:
        return SurrogateRateModel(pinn)
    pt, pd = PAPER_TRAJECTORY, PULL_DEFAULTS
    traj = {"tau_s": pd["tau_s"], "max_rate_ks": pd["max_rate_ks"]}
    del pt  # the paper's row is the registered pinn+pid
    def as_is() -> HybridController:
        # the surrogate's central-difference output inverted as it is (Eq. 5 read literally),
        # instead of the future half-slope the registered pinn+pid inverts
        m = model()
        m.central = False
        return paper_hybrid(m, "a0")

    return {
        "pinn+pid, ŷ inverted as is (no future-half correction)": as_is,
        "pinn+pid (the paper's)": "pinn+pid",
        "+ PID and blend on the trajectory error r_f − T": lambda: HybridController(
            model(), "a1", reference=ReferenceModel(**traj), inverter=BisectionInverter()),
        "+ proportional pull e_f / τ_track": lambda: HybridController(
            model(), "a2", reference=ReferenceModel(**traj, tau_track_s=pd["tau_track_s"]),
            inverter=BisectionInverter()),
        "+ integral pull (= pinn+pid+pull, bisection)": lambda: HybridController(
            model(), "a3", reference=ReferenceModel.with_pull(), inverter=BisectionInverter()),
        "pinn+pid+pull (grid + quadratic inversion)": "pinn+pid+pull",
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("reports/control"))
    ap.add_argument("--copy-to", type=Path, default=None)
    ap.add_argument("--module", default="SN0001")
    ap.add_argument("--budget", default="100%")
    ap.add_argument("--models", type=Path, default=None,
                    help="reuse a `tecctl fit --model both` directory instead of fitting")
    ap.add_argument("--controllers", default=None)
    ap.add_argument("--seed", type=int, default=0, help="sensor-noise seed of the closed loops")
    ap.add_argument("--fast", action="store_true", help="structure only (for the test suite)")
    args = ap.parse_args()
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    tecctl = [sys.executable, "-m", "tecctl"]
    timings: dict[str, float] = {}
    load_start = os.getloadavg()[0]

    models_dir = args.models
    if models_dir is None:
        log_dir, models_dir = out / "sweep", out / "models"
        t0 = time.perf_counter()
        run([*tecctl, "excite", "--profile", "calibration", "--preset", "paper", "--module",
             args.module, "--out", str(log_dir), "--force", "--json",
             *(["--duration", "900"] if args.fast else [])])
        timings["sweep_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        run([*tecctl, "fit", str(log_dir), "--budget", args.budget, "--model", "both", "--out",
             str(models_dir), "--force", "--json", "--accept", "none",
             *(["--max-epochs", "20", "--no-greybox"] if args.fast else [])])
        timings["fit_s"] = time.perf_counter() - t0
    resources = ControllerResources(
        surrogates={k: load_predictor(models_dir / k) for k in ("pinn", "nn")})
    fit_meta = {k: m.meta.get("metrics", {}) for k, m in resources.surrogates.items()}
    try:
        from tecctl.surrogate.artifact import load_greybox

        gb = load_greybox(models_dir)
        resources.greybox = gb.params
        resources.noise = NoiseOptions(meas_std_k=0.002, q_dist_w=3e-3)
        fit_meta["greybox"] = {"validation_rmse_mk": gb.validation_rmse_mk,
                               "fraction_used": gb.fraction_used}
    except Exception as exc:  # no grey-box in the artifact: the estimator rows are skipped
        print(f"no grey-box model ({exc}); skipping {', '.join(ESTIMATED)}", flush=True)

    default = ["pid", "pinn+pid", "pinn+pid+pull"] if args.fast else \
        PAPER_CONTROLLERS + PULL + ESTIMATED
    wanted = args.controllers.split(",") if args.controllers else default
    names = [c.strip() for c in wanted
             if c.strip() not in ESTIMATED or resources.greybox is not None]
    scens = scenarios(args.fast)
    results: dict[str, dict[str, dict[str, Any]]] = {}
    for scen_name in SCENARIOS:
        scen = scens[scen_name]
        runs = {}
        results[scen_name] = {}
        for name in names:
            drv = SimDriver(preset="paper", module=args.module, seed=args.seed)
            ctrl = build_controller(name, resources)
            t0 = time.perf_counter()
            with drv:
                res = run_closed_loop(drv, ctrl, scen)
            wall = time.perf_counter() - t0
            runs[name] = res
            results[scen_name][name] = {**res.metrics, **res.timing(), **judged(res, scen),
                                        **saturation(res), "wall_s": wall}
            print(f"{scen_name:12s} {name:14s} " + " ".join(
                f"{k}={v:.2f}" for k, v in res.metrics.items() if isinstance(v, float)), flush=True)
        plot_runs(runs, f"{scen.name}: {scen.description}", out / f"control_{scen_name}.png")

    ablation: dict[str, dict[str, dict[str, Any]]] = {}
    for label, make in ablation_controllers(resources.surrogates["pinn"]).items():
        if isinstance(make, str):
            if make in names:
                ablation[label] = {s: results[s][make] for s in SCENARIOS}
            continue
        ablation[label] = {}
        for scen_name in SCENARIOS:
            scen = scens[scen_name]
            drv = SimDriver(preset="paper", module=args.module, seed=args.seed)
            ctrl: Controller = make()
            with drv:
                res = run_closed_loop(drv, ctrl, scen)
            ablation[label][scen_name] = {**res.metrics, **judged(res, scen)}
        print(f"ablation {label}", flush=True)

    # the fixed PID's step on the nominal plant (no serial: the preset without module spread)
    drv = SimDriver(preset="paper", module=None, seed=args.seed)
    with drv:
        res = run_closed_loop(drv, PidController(), scens["step"])
    nominal = {**res.metrics, **judged(res, scens["step"])}

    env = {"load_start": load_start, "load_end": os.getloadavg()[0], "cpus": os.cpu_count()}
    (out / "results.json").write_text(json.dumps(
        {"module": args.module, "budget": args.budget, "fast": args.fast, "timings": timings,
         "fit": fit_meta, "results": results, "ablation": ablation, "nominal_pid_step": nominal,
         "env": env, "constants": {"paper": PAPER_TRAJECTORY, "pull": PULL_DEFAULTS}},
        indent=2, default=str))
    write_report(out / "control.md", args, scens, results, ablation, nominal, fit_meta, timings,
                 names, env)
    if args.copy_to is not None:
        args.copy_to.mkdir(parents=True, exist_ok=True)
        shutil.copy(out / "control.md", args.copy_to / "control.md")
        for s in SCENARIOS:
            shutil.copy(out / f"control_{s}.png", args.copy_to / f"control_{s}.png")
    print(f"report: {out / 'control.md'}")


def write_report(path: Path, args: Any, scens: dict[str, Scenario], results: dict[str, Any],
                 ablation: dict[str, Any], nominal: dict[str, Any], fit_meta: dict[str, Any],
                 timings: dict[str, float], names: list[str], env: dict[str, Any]) -> None:
    L: list[str] = []
    argv, shown = sys.argv[1:], []
    while argv:  # the command as run, less where it wrote
        a = argv.pop(0)
        if a in ("--out", "--copy-to"):
            argv = argv[1:]
        elif not a.startswith(("--out=", "--copy-to=")):
            shown.append(a)
    cmd = " ".join(["python benchmarks/control.py", *shown])
    L.append("# Table 4 on our simulator: closed-loop control (paper section 5.4)\n")
    models = (f"the PINN and NN of `{args.models}` (a `tecctl fit --model both` of the same sweep)"
              if args.models else
              f"the PINN and NN this run fitted on a {args.budget} budget of the `calibration` "
              "sweep it ran")
    L.append(f"Generated by `{cmd}` ({time.strftime('%Y-%m-%d')}, {env['cpus']} shared CPU "
             f"cores, load average {env['load_start']:.1f} at the start and "
             f"{env['load_end']:.1f} at the end) — preset `paper`, module `{args.module}`, "
             f"{models} (validation R²: PINN {fit_meta['pinn'].get('r2', float('nan')):.4f}, "
             f"NN {fit_meta['nn'].get('r2', float('nan')):.4f}); 100 Hz, ±1.5 A, 2 mK sensor "
             f"noise (seed {args.seed}). Every cell below is from this run. Metrics are scored on "
             "the simulator's true T_c (the laser's temperature) and defined in the README "
             "(\"Closed-loop metrics\"). Settling is reported in the ±10 mK DWDM band and in the "
             "2 % band (the paper does not state its band); a settling or recovery time is given "
             f"only when the band then holds for at least {HOLD_S:.0f} s before the next event or "
             f"the end of the record, otherwise the cell says \"{NOT_SETTLED}\".\n")
    if args.fast:
        L.append("**Fast mode** (`--fast`): capped sweep, 20 training epochs, short records — "
                 "the report's structure, not its numbers.\n")
    L.append("The rows `pid`, `is-pid`, `nn+pid`, `pinn+pid` are the paper's algorithms "
             "(section 3.3: the surrogate inverted by bounded bisection for the slope of the "
             "setpoint trajectory, the paper's blend on the setpoint error, integral separation "
             "in the PID), except that the inversion asks for the future half of the "
             "surrogate's central-difference slope (ablation, first two rows). The rows below the rule are tecctl's additions, not in the paper. "
             "Free constants (the paper gives no trajectory; the pull is ours): trajectory of the "
             f"paper's hybrids {PAPER_TRAJECTORY}; `+pull` {PULL_DEFAULTS}; chosen on "
             f"{CONSTANTS_CHOSEN_ON}; {tuning_set_note(args.module)} The paper gives no "
             "integral-separation band; ours is "
             f"±{Gains().separation_band_k:g} K (`Gains.separation_band_k`, not tuned).\n")
    paper_rows = [n for n in names if n in PAPER_CONTROLLERS]
    extra_rows = [n for n in names if n not in PAPER_CONTROLLERS]

    def rows_with_rule(render: Any) -> None:
        for n in paper_rows:
            L.append(render(n))
        if paper_rows and extra_rows:
            L.append("| *tecctl's additions* |" + " |" * (L[-1].count("|") - 2))
        for n in extra_rows:
            L.append(render(n))

    for scen in ("step", "tracking"):
        sc = scens[scen]
        L.append(f"\n## {scen.capitalize()} ({sc.description}; record {sc.duration:.0f} s)\n")
        L.append("| controller | SS err (mK) ours / paper | settling ±10 mK (s) ours | settling 2 % "
                 "(s) ours | settling (s) paper | RMSE (mK) ours / paper | stability p-p (mK) "
                 "ours / paper | overshoot (mK) ours |")
        L.append("|---|---|---|---|---|---|---|---|")

        def render(n: str, scen: str = scen) -> str:
            r = results[scen][n]
            p = PAPER_T4[scen].get(n, (None,) * 4)
            return (f"| {n} | {f(r['ss_error_mk'], 2)} / {f(p[0])} | {sv(r['s10'])} | "
                    f"{sv(r['s2'])} | {f(p[1])} | {f(r['rmse_mk'])} / {f(p[2])} | "
                    f"{f(r['stability_mk'], 2)} / {f(p[3])} | {f(r.get('overshoot_mk'))} |")
        rows_with_rule(render)
        if scen == "tracking":
            L.append(f"\nTracking settling is the mean over the {len(sc.setpoints) - 1} changes, "
                     f"each judged until the next change with the {HOLD_S:.0f} s hold rule.")
        if scen == "step":
            L.append(f"\nThe fixed PID on the **nominal** plant (the preset without module "
                     f"spread), same record: settling ±10 mK {sv(nominal['s10'], ' s')}, 2 % "
                     f"{sv(nominal['s2'], ' s')}, SS err {f(nominal['ss_error_mk'], 2)} mK (the band "
                     f"holds {nominal['s10_hold_min']:.1f} s before the end). The nominal plant's "
                     "parameters were searched so that this PID lands near the paper's step row "
                     "(`benchmarks/tune_paper_preset.py --search`): this row is a calibration of "
                     "the plant, not evidence about the controller.")
    scen = "disturbance"
    sc = scens[scen]
    L.append(f"\n## Disturbance ({sc.description}; record {sc.duration:.0f} s)\n")
    L.append("| controller | peak dev (mK) ours / paper | recovery (s) ours / paper | RMSE (mK) ours / "
             "paper | stability p-p (mK) ours / paper | SS err (mK) ours |")
    L.append("|---|---|---|---|---|---|")

    def render_d(n: str) -> str:
        r = results[scen][n]
        p = PAPER_T4[scen].get(n, (None,) * 4)
        return (f"| {n} | {f(r.get('peak_dev_mk'))} / {f(p[0])} | {sv(r['recovery'])} / "
                f"{f(p[1])} | {f(r['rmse_mk'], 2)} / {f(p[2])} | {f(r['stability_mk'], 2)} / "
                f"{f(p[3])} | {f(r['ss_error_mk'], 2)} |")
    rows_with_rule(render_d)

    L.append("\n## Ablation: what each of tecctl's additions buys (PINN, this module)\n")
    L.append("The first row inverts the PINN's output ŷ as it is; `pinn+pid` (second row, "
             "Table 4's) asks for the future half of its central-difference slope, 2ŷ − (T − "
             "T(t−Δ))/Δ, the one change to the paper's algorithm in its rows (half of a central "
             "slope is already past when the controller acts). From there to tecctl's "
             "`pinn+pid+pull`, one change per row (cumulative); the last row swaps the bisection "
             "for the one-pass grid search.\n")
    L.append("| variant | step SS err (mK) | step settling ±10 mK (s) | step settling 2 % (s) | "
             "tracking RMSE (mK) | tracking SS err (mK) | disturbance peak (mK) | "
             "disturbance recovery (s) |")
    L.append("|---|---|---|---|---|---|---|---|")
    for label, r in ablation.items():
        st, tr, di = r["step"], r["tracking"], r["disturbance"]
        L.append(f"| {label} | {f(st['ss_error_mk'], 2)} | {sv(st['s10'])} | {sv(st['s2'])} | "
                 f"{f(tr['rmse_mk'])} | {f(tr['ss_error_mk'], 2)} | {f(di['peak_dev_mk'])} | "
                 f"{sv(di['recovery'])} |")

    est = [n for n in names if n in ESTIMATED]
    if est:
        gb = fit_meta.get("greybox", {})
        L.append("\n## Hidden-node estimation (tecctl's estimator-fed controllers)\n")
        L.append(f"Grey-box model identified by `tecctl fit` on the same budget: free-run "
                 f"validation RMSE {gb.get('validation_rmse_mk', float('nan')):.2f} mK on held-out "
                 f"runs ({100 * gb.get('fraction_used', float('nan')):.1f} % of the sweep used). "
                 "These controllers use the `+pull` trajectory and feedback. RMSE of the Kalman "
                 "estimates of the unmeasured nodes against the simulator's truth:\n")
        L.append("| controller | " + " | ".join(f"{s}: T_m / T_h (mK)" for s in SCENARIOS) + " |")
        L.append("|---|" + "---|" * len(SCENARIOS))
        for n in est:
            L.append(f"| {n} | " + " | ".join(
                f"{f(results[s][n].get('tm_est_rmse_mk'), 2)} / "
                f"{f(results[s][n].get('th_est_rmse_mk'), 2)}" for s in SCENARIOS) + " |")
    L.append("\n## The paper's headline ratios (against the fixed PID)\n")
    L.append("| claim | paper (PINN+PID) | " + " | ".join(
        f"ours, {h}" for h in ("pinn+pid", "pinn+pid+pull") if h in names) + " |")
    heads = [h for h in ("pinn+pid", "pinn+pid+pull") if h in names]
    L.append("|---|---|" + "---|" * len(heads))
    if "pid" in names and heads:
        st, tr, di = results["step"], results["tracking"], results["disturbance"]
        L.append(f"| step settling | {PAPER_HEADLINES['settling']:+.0f} % | " + " | ".join(
            f"±10 mK: {pct(st[h]['s10'], st['pid']['s10'])}; 2 %: "
            f"{pct(st[h]['s2'], st['pid']['s2'])}" for h in heads) + " |")
        L.append(f"| tracking RMSE | {PAPER_HEADLINES['tracking_rmse']:+.0f} % | " + " | ".join(
            pct(tr[h]['rmse_mk'], tr['pid']['rmse_mk']) for h in heads) + " |")
        L.append(f"| disturbance peak | {PAPER_HEADLINES['disturbance_peak']:+.0f} % | " + " | ".join(
            pct(di[h]['peak_dev_mk'], di['pid']['peak_dev_mk']) for h in heads) + " |")
        L.append("\nA ratio is n/a where either controller does not settle within the record.")

    L.append("\n## Compute per control cycle and wall time per scenario\n")
    L.append("Controller compute alone (feedforward inversion + PID, no I/O), measured in the loop; "
             "wall time of the whole simulated scenario on `sim` (no `--realtime`), on the shared "
             "machine named in the header.\n")
    L.append("| controller | " + " | ".join(f"{s}: p50 / p99 (ms) | {s}: wall (s)" for s in SCENARIOS)
             + " |")
    L.append("|---|" + "---|---|" * len(SCENARIOS))
    for n in names:
        cells = []
        for s in SCENARIOS:
            r = results[s][n]
            cells.append(f"{r['compute_p50_ms']:.3f} / {r['compute_p99_ms']:.3f} | {r['wall_s']:.2f}")
        L.append(f"| {n} | " + " | ".join(cells) + " |")
    if timings:
        L.append(f"\nSweep {timings.get('sweep_s', 0):.1f} s, fit (PINN + NN) "
                 f"{timings.get('fit_s', 0):.1f} s wall.")
    L.append("\nFigures: `control_step.png`, `control_tracking.png`, `control_disturbance.png` "
             "(temperature, tracking error, current, steady-state zoom, as the paper's Figs. 5-7).")
    L.append("\n## Where ours differ from the paper, and why\n")
    L.append(discussion(results, ablation, names, scens["step"], scens["disturbance"]))
    path.write_text("\n".join(L) + "\n")


def paper_record_verdict(settling_s: float, step: Scenario) -> str:
    """Whether the paper's step record would judge a ±10 mK settling by this report's rule."""
    step_at = step.setpoints[1][0]
    if not math.isnan(settling_s) and step_at + settling_s + HOLD_S <= PAPER_STEP_RECORD_S:
        return "would judge it too"
    return f"would not judge it (it needs {HOLD_S:.0f} s in the band before the end)"


def discussion(results: dict[str, Any], ablation: dict[str, Any], names: list[str],
               step: Scenario, dist: Scenario) -> str:
    """The differences from the paper, with every figure taken from this run, the paper's
    tables or the code's constants."""
    st, tr, di = results["step"], results["tracking"], results["disturbance"]
    a_fb_small = blend_weights(0.0)[1]
    limit = Gains().limit_a
    out: list[str] = []
    if {"pid", "pinn+pid"} <= set(names):
        p, h = st["pid"], st["pinn+pid"]
        worse = h["ss_error_mk"] > p["ss_error_mk"] or \
            di["pinn+pid"]["peak_dev_mk"] > di["pid"]["peak_dev_mk"]
        verdict = "does not reproduce" if worse else "reproduces the direction of"
        out.append(
            f"- **The paper's `pinn+pid` {verdict} the paper's gain on this plant.** On "
            f"the step its SS error is {f(h['ss_error_mk'], 2)} mK against the fixed PID's "
            f"{f(p['ss_error_mk'], 2)} mK, 2 % settling {sv(h['s2'], ' s')} against {sv(p['s2'], ' s')}, and "
            f"its disturbance peak {f(di['pinn+pid']['peak_dev_mk'])} against "
            f"{f(di['pid']['peak_dev_mk'])} mK. With the desired rate set to the trajectory's "
            "slope only, the feedforward supplies the surrogate's holding current, and at small "
            f"error the blend gives the PID only {100 * a_fb_small:.0f} % authority (a_fb = "
            f"{a_fb_small:g}): any bias in that holding current is corrected by that share of a "
            f"slow (Ki = {PAPER_KI:g}) integrator, and a disturbance the surrogate does not know "
            "(the injected current is in the readback but its heat is not yet in T) meets the "
            f"same {100 * a_fb_small:.0f} %. The paper's figures imply a "
            "feedforward that is nearly exact; ours is the fitted surrogate's.")
    if {"pid", "pinn+pid+pull"} <= set(names) and ablation:
        rows = list(ablation.items())
        parts = [f"{label}: step SS err {f(r['step']['ss_error_mk'], 2)} mK, disturbance peak "
                 f"{f(r['disturbance']['peak_dev_mk'])} mK" for label, r in rows]
        out.append(
            "- **tecctl's additions carry the hybrid's gain** (ablation table): "
            + "; ".join(parts) + ". Moving the PID and the blend onto the trajectory error keeps "
            "a_ff high through the transient; the pull asks the surrogate for the rate that "
            "closes the remaining error, and its integral removes the holding-current bias the "
            "blend otherwise leaves. They are tecctl's, not the paper's, and named `+pull`.")
    if "pid" in names:
        p = st["pid"]
        out.append(
            f"- **Settling of the fixed PID.** Its ±10 mK settling is {sv(p['s10'], ' s')} (band held "
            f"{p['s10_hold_min']:.1f} s before the end of the "
            f"{step.duration - step.setpoints[1][0]:.0f} s after the "
            "step), dominated by its slow integral (Kp/Ki ≈ "
            f"{PAPER_KP / PAPER_KI:.0f} s); the paper's {PAPER_STEP_RECORD_S:.0f} s record "
            f"{paper_record_verdict(p['s10'], step)}. The 2 % band is the fairer comparison "
            f"with the paper's {PAPER_T4['step']['pid'][1]:g} s.")
    hybrids = [h for h in ("pinn+pid", "pinn+pid+pull") if h in names]
    if "pid" in names and hybrids:
        def traj(c: dict[str, float]) -> str:
            return f"τ = {c['tau_s']:g} s, ≤ {c['max_rate_ks']:g} K/s"
        shapes = (traj(PULL_DEFAULTS) if traj(PAPER_TRAJECTORY) == traj(PULL_DEFAULTS) else
                  f"the paper's hybrids {traj(PAPER_TRAJECTORY)}, `+pull` {traj(PULL_DEFAULTS)}")
        out.append(
            f"- **RMSE of a setpoint step is dominated by the step itself.** The fixed PID "
            f"peaks at {f(st['pid']['u_max_a'], 2)} A on the step (at the ±{limit:g} A limit for "
            f"{f(st['pid']['u_limit_s'], 2)} s; step RMSE {f(st['pid']['rmse_mk'])} mK); the "
            "hybrids follow a shaped trajectory "
            f"({shapes}) that cannot be much faster: "
            + "; ".join(f"`{h}` step RMSE {f(st[h]['rmse_mk'])} mK "
                        f"({pct(st[h]['rmse_mk'], st['pid']['rmse_mk'])}), tracking "
                        f"{pct(tr[h]['rmse_mk'], tr['pid']['rmse_mk'])}" for h in hybrids)
            + f" against the fixed PID, where the paper has "
            f"{PAPER_HEADLINES['tracking_rmse']:+.0f} % on tracking.")
    if "pid" in names and dist.disturbances:
        pulses = ", ".join(f"{d.amplitude:+g} A for {d.duration:g} s at t = {d.start:g} s"
                           for d in dist.disturbances)
        out.append(
            f"- **Disturbance magnitudes.** Rectangular current pulses ({pulses}; our documented "
            f"choice, the paper gives no shape) move our cold node by "
            f"{f(di['pid']['peak_dev_mk'])} mK under the PID, not "
            f"{PAPER_T4['disturbance']['pid'][0]:g} mK: the paper's figure "
            "implies a much smaller or shorter injection. The ratios between controllers are "
            "the comparable quantity.")
    if {"pid", "is-pid"} <= set(names):
        ip, pp = st["is-pid"], st["pid"]
        slower = math.isnan(ip["s2"]) or (not math.isnan(pp["s2"]) and ip["s2"] >= pp["s2"])
        why = ("with bumpless starts the plain PID never winds up, so separating the integrator "
               "only delays it" if slower else "separating the integrator helps here too, as in "
               "the paper")
        out.append(
            f"- **IS-PID against PID** (step SS err {f(ip['ss_error_mk'], 2)} vs "
            f"{f(pp['ss_error_mk'], 2)} mK, 2 % settling {sv(ip['s2'], ' s')} vs "
            f"{sv(pp['s2'], ' s')}; the paper has IS-PID's step SS error "
            f"{pct(PAPER_T4['step']['is-pid'][0], PAPER_T4['step']['pid'][0])} and its settling "
            f"{pct(PAPER_T4['step']['is-pid'][1], PAPER_T4['step']['pid'][1])} against its "
            f"PID): {why}.")
    if {"nn+pid", "pinn+pid"} <= set(names):
        out.append(
            f"- **NN+PID against PINN+PID** (step SS err {f(st['nn+pid']['ss_error_mk'], 2)} vs "
            f"{f(st['pinn+pid']['ss_error_mk'], 2)} mK, tracking RMSE "
            f"{f(tr['nn+pid']['rmse_mk'])} vs {f(tr['pinn+pid']['rmse_mk'])} mK). With lags and "
            "the full budget both surrogates fit well (validation R² in the header), so their "
            "feedforwards are close; the paper's NN+PID gap comes from its NN's poorer fit.")
    if any(n in names for n in ESTIMATED):
        out.append(
            "- **Estimator-fed rows** (`ukf+ff+pid`, `ekf+ff+pid`) are not in the paper: the "
            "`+pull` trajectory and feedback, but the feedforward inverts the identified "
            "three-node model at the Kalman-estimated hidden state and the PID sees the "
            "filtered T_c.")
    return "\n".join(out) + "\n"


if __name__ == "__main__":
    main()
