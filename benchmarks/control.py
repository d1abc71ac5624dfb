"""Reproduce the seed paper's Table 4 (closed loop, section 5.4) on our simulator.

    python benchmarks/control.py --out reports/control [--budget 100%] [--copy-to benchmarks/reports]

Sweeps module SN0001 on the ``paper`` preset with the ``calibration`` profile, fits the PINN and
the NN (``tecctl fit --model both``), then runs every controller on the three scenarios (step,
tracking, disturbance) against the same simulated module, and writes ``control.md`` (Table 4 side
by side with the paper, the headline ratios, per-cycle compute and wall times), ``results.json``
and one Fig. 5-7 style PNG per scenario.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from tecctl.control.build import build_controller
from tecctl.control.loop import run_closed_loop
from tecctl.control.plots import plot_runs
from tecctl.control.registry import ControllerResources, NoiseOptions
from tecctl.control.scenarios import load_scenario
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
# tecctl's additions (hidden-node estimation issue): feedforward from the identified three-node
# model at the Kalman-estimated state, PID on the filtered Tc
ESTIMATED = ["ukf+ff+pid", "ekf+ff+pid"]
SCENARIOS = ["step", "tracking", "disturbance"]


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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("reports/control"))
    ap.add_argument("--copy-to", type=Path, default=None)
    ap.add_argument("--module", default="SN0001")
    ap.add_argument("--budget", default="100%")
    ap.add_argument("--models", type=Path, default=None,
                    help="reuse a `tecctl fit --model both` directory instead of fitting")
    ap.add_argument("--controllers", default=",".join(PAPER_CONTROLLERS + ESTIMATED))
    ap.add_argument("--seed", type=int, default=0, help="sensor-noise seed of the closed loops")
    args = ap.parse_args()
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    tecctl = [sys.executable, "-m", "tecctl"]
    timings: dict[str, float] = {}

    models_dir = args.models
    if models_dir is None:
        log_dir, models_dir = out / "sweep", out / "models"
        t0 = time.perf_counter()
        run([*tecctl, "excite", "--profile", "calibration", "--preset", "paper", "--module",
             args.module, "--out", str(log_dir), "--force", "--json"])
        timings["sweep_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        run([*tecctl, "fit", str(log_dir), "--budget", args.budget, "--model", "both", "--out",
             str(models_dir), "--force", "--json"])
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

    names = [c.strip() for c in args.controllers.split(",")
             if c.strip() not in ESTIMATED or resources.greybox is not None]
    results: dict[str, dict[str, dict[str, float]]] = {}
    for scen_name in SCENARIOS:
        scen = load_scenario(scen_name)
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
            results[scen_name][name] = {**res.metrics, **res.timing(), "wall_s": wall}
            print(f"{scen_name:12s} {name:10s} " + " ".join(
                f"{k}={v:.2f}" for k, v in res.metrics.items() if isinstance(v, float)), flush=True)
        plot_runs(runs, f"{scen.name}: {scen.description}", out / f"control_{scen_name}.png")

    (out / "results.json").write_text(json.dumps(
        {"module": args.module, "budget": args.budget, "timings": timings, "fit": fit_meta,
         "results": results}, indent=2, default=str))
    write_report(out / "control.md", args, results, fit_meta, timings, names)
    if args.copy_to is not None:
        args.copy_to.mkdir(parents=True, exist_ok=True)
        shutil.copy(out / "control.md", args.copy_to / "control.md")
        for s in SCENARIOS:
            shutil.copy(out / f"control_{s}.png", args.copy_to / f"control_{s}.png")
    print(f"report: {out / 'control.md'}")


def write_report(path: Path, args: Any, results: dict[str, Any], fit_meta: dict[str, Any],
                 timings: dict[str, float], names: list[str]) -> None:
    L: list[str] = []
    L.append("# Table 4 on our simulator: closed-loop control (paper section 5.4)\n")
    L.append(f"Generated by `python benchmarks/control.py` — preset `paper`, module "
             f"`{args.module}`, surrogates fitted on a {args.budget} budget of the `calibration` "
             f"sweep (validation R²: PINN {fit_meta['pinn'].get('r2', float('nan')):.4f}, "
             f"NN {fit_meta['nn'].get('r2', float('nan')):.4f}); 100 Hz, ±1.5 A, 2 mK sensor "
             f"noise (seed {args.seed}). Every cell below is from this run. Metrics are scored on "
             "the simulator's true T_c (the laser's temperature) and defined in the README "
             "(\"Closed-loop metrics\"). Settling is reported in the ±10 mK DWDM band and in the "
             "2 % band (the paper does not state its band; see the README's paper-preset notes).\n")
    for scen in ("step", "tracking"):
        L.append(f"\n## {scen.capitalize()} ({load_scenario(scen).description})\n")
        L.append("| controller | SS err (mK) ours / paper | settling ±10 mK (s) ours | settling 2 % (s) "
                 "ours | settling (s) paper | RMSE (mK) ours / paper | stability p-p (mK) ours / "
                 "paper | overshoot (mK) ours |")
        L.append("|---|---|---|---|---|---|---|---|")
        for n in names:
            r = results[scen][n]
            p = PAPER_T4[scen].get(n, (None,) * 4)
            sk = "settling_s" if scen == "step" else "settling_mean_s"
            sk2 = "settling_2pct_s"
            L.append(f"| {n} | {f(r['ss_error_mk'], 2)} / {f(p[0])} | {f(r.get(sk))} | "
                     f"{f(r.get(sk2))} | {f(p[1])} | {f(r['rmse_mk'])} / {f(p[2])} | "
                     f"{f(r['stability_mk'], 2)} / {f(p[3])} | {f(r.get('overshoot_mk'))} |")
        if scen == "tracking":
            L.append("\nTracking settling is the mean over the four changes (each until the next "
                     "change; n/a if any change does not settle with a 2 s hold before the next).")
    scen = "disturbance"
    L.append(f"\n## Disturbance ({load_scenario(scen).description})\n")
    L.append("| controller | peak dev (mK) ours / paper | recovery (s) ours / paper | RMSE (mK) ours / "
             "paper | stability p-p (mK) ours / paper | SS err (mK) ours |")
    L.append("|---|---|---|---|---|---|")
    for n in names:
        r = results[scen][n]
        p = PAPER_T4[scen].get(n, (None,) * 4)
        L.append(f"| {n} | {f(r.get('peak_dev_mk'))} / {f(p[0])} | {f(r.get('recovery_s'))} / "
                 f"{f(p[1])} | {f(r['rmse_mk'], 2)} / {f(p[2])} | {f(r['stability_mk'], 2)} / "
                 f"{f(p[3])} | {f(r['ss_error_mk'], 2)} |")

    est = [n for n in names if n in ESTIMATED]
    if est:
        gb = fit_meta.get("greybox", {})
        L.append("\n## Hidden-node estimation (tecctl's estimator-fed controllers)\n")
        L.append(f"Grey-box model identified by `tecctl fit` on the same budget: free-run "
                 f"validation RMSE {gb.get('validation_rmse_mk', float('nan')):.2f} mK on held-out "
                 f"runs ({100 * gb.get('fraction_used', float('nan')):.1f} % of the sweep used). "
                 "RMSE of the Kalman estimates of the unmeasured nodes against the simulator's "
                 "truth, over each scenario:\n")
        L.append("| controller | " + " | ".join(f"{s}: T_m / T_h (mK)" for s in SCENARIOS) + " |")
        L.append("|---|" + "---|" * len(SCENARIOS))
        for n in est:
            L.append(f"| {n} | " + " | ".join(
                f"{f(results[s][n].get('tm_est_rmse_mk'), 2)} / "
                f"{f(results[s][n].get('th_est_rmse_mk'), 2)}" for s in SCENARIOS) + " |")
    L.append("\n## The paper's headline ratios (PINN+PID against PID)\n")
    if "pinn+pid" in names and "pid" in names:
        st, tr, di = results["step"], results["tracking"], results["disturbance"]
        L.append("| claim | paper | ours |")
        L.append("|---|---|---|")
        L.append(f"| step settling | {PAPER_HEADLINES['settling']:+.0f} % | ±10 mK: "
                 f"{pct(st['pinn+pid']['settling_s'], st['pid']['settling_s'])}; 2 %: "
                 f"{pct(st['pinn+pid']['settling_2pct_s'], st['pid']['settling_2pct_s'])} |")
        L.append(f"| tracking RMSE | {PAPER_HEADLINES['tracking_rmse']:+.0f} % | "
                 f"{pct(tr['pinn+pid']['rmse_mk'], tr['pid']['rmse_mk'])} |")
        L.append(f"| disturbance peak | {PAPER_HEADLINES['disturbance_peak']:+.0f} % | "
                 f"{pct(di['pinn+pid']['peak_dev_mk'], di['pid']['peak_dev_mk'])} |")

    L.append("\n## Compute per control cycle and wall time per scenario\n")
    L.append("Controller compute alone (feedforward inversion + PID, no I/O), measured in the loop; "
             "wall time of the whole simulated scenario on `sim` (no `--realtime`).\n")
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
    L.append(DISCUSSION)
    path.write_text("\n".join(L) + "\n")


DISCUSSION = """\
- **The feedforward controllers win by far more than the paper's 60 % on settling.** On our plant
  the paper's fixed-gain PID has a ±10 mK settling dominated by its slow integral (Kp/Ki ≈ 19 s),
  while the hybrid's feedforward delivers the holding current of the new operating point at once
  and its reference model carries a small integral pull. The 2 % band tells the same story.
- **RMSE of a setpoint step is dominated by the step itself.** Our PID saturates at +1.5 A and
  heats the light cold node at ~9 K/s, so its RMSE over the run is mostly the unavoidable first
  few hundred ms. The hybrid follows a shaped trajectory (τ = 0.25 s, ≤ 4 K/s), which cannot be
  much faster, so step and tracking RMSE stay near the PID's instead of the paper's −69 %.
- **Disturbance magnitudes.** A 1 s, ±0.4 A rectangular pulse (our documented choice; the paper
  does not give its shape) moves our cold node by ~0.2 K under the PID, not 6.8 mK: the paper's
  figure implies a much smaller or shorter injection. The ratios between controllers are the
  comparable quantity. The hybrid's blend gives the PID only 20 % authority at small error, so its
  peak deviation gains less than its recovery time.
- **IS-PID is not better than PID here** (the paper has it 20-25 % better): with bumpless starts
  the plain PID never winds up, so separating the integrator only delays it.
- **Estimator-fed rows** (`ukf+ff+pid`, `ekf+ff+pid`) are not in the paper: same blend and
  reference trajectory, but the feedforward inverts the identified three-node model at the
  Kalman-estimated hidden state and the PID sees the filtered T_c. They trade a slightly larger
  disturbance peak (the injected current pulse is not in the model) for the lowest noise p-p.
- **NN+PID ≈ PINN+PID.** With lags and the full budget both surrogates reach R² > 0.999 (see
  surrogate.md), so their feedforwards are nearly identical; the paper's NN+PID gap comes from
  its NN's poorer fit.
"""


if __name__ == "__main__":
    main()
