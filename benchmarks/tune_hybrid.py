"""Choose the hybrid controllers' free constants on modules that no report evaluates.

    python benchmarks/tune_hybrid.py [--modules SN1001,SN1002,SN1003,SN1004] [--budget 100%]
                                     [--models TEMPLATE] [--out DIR] [--copy-to benchmarks/reports]
                                     [--fast] [--report-only]

The paper gives the hybrid's blend and PID but not the setpoint trajectory whose slope the
feedforward realises, and tecctl's ``+pull`` hybrid adds a pull onto that trajectory. Those are
the free constants (:data:`tecctl.control.hybrid.PAPER_TRAJECTORY` and ``PULL_DEFAULTS``). This
script sweeps and fits a PINN (``tecctl excite`` + ``tecctl fit --model pinn``) for each tuning
module (default SN1001-SN1004; the reports evaluate SN0001-SN0003), runs the step and
disturbance scenarios for every grid point, and scores each point against the fixed PID on the
same module:

    cost = mean over modules of (SS err / PID's + 2 % settling / PID's + peak deviation / PID's)

(a step that does not settle inside the record counts as the record length). It writes
``tune_hybrid.md`` (every grid point's cost, the winners) and ``tune_hybrid.json`` into ``--out``
(``--copy-to DIR``: both into DIR as well); the winners
are then copied into hybrid.py by hand, and the report says which values hybrid.py holds, so a
drift between the two shows. ``--models TEMPLATE`` reuses fitted PINNs (``{serial}`` in the
path), ``--fast`` runs one module on a 5 % budget, 20 epochs, two grid points and short records (for the
test suite). A budget below the default 100 % (to fit the run into the time at hand) is printed in the
report's header as a reduction. ``--report-only`` rebuilds ``tune_hybrid.md`` from ``OUT/tune_hybrid.json``
against the constants hybrid.py holds now (after the winners are copied in).
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import math
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from tecctl.control.controllers import PidController
from tecctl.control.hybrid import (
    CONSTANTS_CHOSEN_ON,
    PAPER_TRAJECTORY,
    PULL_DEFAULTS,
    BisectionInverter,
    HybridController,
    ReferenceModel,
    SurrogateRateModel,
)
from tecctl.control.loop import run_closed_loop
from tecctl.control.scenarios import Scenario, load_scenario
from tecctl.surrogate.infer import load_predictor
from tecctl_drivers.sim import SimDriver

TUNE_MODULES = ["SN1001", "SN1002", "SN1003", "SN1004"]
# the paper's hybrid: only the trajectory is free
PAPER_GRID = [{"tau_s": t, "max_rate_ks": m} for t, m in itertools.product((0.25, 0.5, 1.0), (4.0,))]
# the +pull hybrid: the pull's two time constants (trajectory as the original design)
PULL_GRID = [{"tau_s": 0.25, "max_rate_ks": 4.0, "tau_track_s": a, "tau_int_s": b}
             for a, b in itertools.product((0.07, 0.15, 0.3), (2.0, 4.0))]


def fit_pinn(serial: str, budget: str, out: Path, fast: bool) -> Path:
    tecctl = [sys.executable, "-m", "tecctl"]
    sweep, model = out / serial / "sweep", out / serial / "pinn"
    subprocess.run([*tecctl, "excite", "--profile", "calibration", "--preset", "paper", "--module",
                    serial, "--out", str(sweep), "--force", "--json"], check=True,
                   stdout=subprocess.DEVNULL)
    subprocess.run([*tecctl, "fit", str(sweep), "--budget", budget, "--model", "pinn",
                    "--no-greybox", "--accept", "none", "--out", str(model), "--force", "--json",
                    *(["--max-epochs", "20"] if fast else [])], check=True,
                   stdout=subprocess.DEVNULL)
    return model


def run_one(ctrl: Any, serial: str, scen: Scenario) -> dict[str, float]:
    drv = SimDriver(preset="paper", module=serial, seed=0)
    with drv:
        return dict(run_closed_loop(drv, ctrl, scen).metrics)


def score(m_step: dict[str, float], m_dist: dict[str, float], ref_step: dict[str, float],
          ref_dist: dict[str, float], record_s: float) -> float:
    def settle(m: dict[str, float]) -> float:
        v = m["settling_2pct_s"]
        return record_s if math.isnan(v) else v
    return (m_step["ss_error_mk"] / ref_step["ss_error_mk"] + settle(m_step) / settle(ref_step)
            + m_dist["peak_dev_mk"] / ref_dist["peak_dev_mk"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--modules", default=",".join(TUNE_MODULES))
    ap.add_argument("--budget", default="100%")
    ap.add_argument("--models", default=None, help="fitted PINN per module, '{serial}' in the path")
    ap.add_argument("--out", type=Path, default=Path("reports/tune_hybrid"))
    ap.add_argument("--copy-to", type=Path, default=None)
    ap.add_argument("--fast", action="store_true")
    ap.add_argument("--report-only", action="store_true",
                    help="rebuild the report from OUT/tune_hybrid.json (hybrid.py's constants now)")
    args = ap.parse_args()
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    if args.report_only:
        result = json.loads((out / "tune_hybrid.json").read_text())
        result["in_hybrid_py"] = {"paper": PAPER_TRAJECTORY, "pull": PULL_DEFAULTS}
        result["chosen_on"] = CONSTANTS_CHOSEN_ON
        (out / "tune_hybrid.json").write_text(json.dumps(result, indent=2, default=str))
        finish(out, result, args.copy_to)
        return
    modules = [m.strip() for m in args.modules.split(",") if m.strip()]
    paper_grid, pull_grid = PAPER_GRID, PULL_GRID
    step, dist = load_scenario("step"), load_scenario("disturbance")
    if args.fast:
        modules, args.budget = modules[:1], "5%"
        paper_grid, pull_grid = PAPER_GRID[:2], PULL_GRID[:2]
        step = dataclasses.replace(step, duration=15.0)
        dist = dataclasses.replace(dist, duration=40.0, disturbances=dist.disturbances[:1])
    t0 = time.perf_counter()
    models = {}
    for serial in modules:
        path = (Path(args.models.format(serial=serial)) if args.models
                else fit_pinn(serial, args.budget, out, args.fast))
        models[serial] = load_predictor(path)
    fit_s = time.perf_counter() - t0
    fit_r2 = {s: models[s].meta.get("metrics", {}).get("r2", math.nan) for s in modules}
    # what each PINN was fitted on (the budget of a reused model is its own, not --budget)
    fit_budget = {s: models[s].meta.get("budget", {}).get("spec", args.budget) for s in modules}

    refs = {s: (run_one(PidController(), s, step), run_one(PidController(), s, dist))
            for s in modules}
    rows: dict[str, list[dict[str, Any]]] = {"paper": [], "pull": []}
    for kind, grid in (("paper", paper_grid), ("pull", pull_grid)):
        for point in grid:
            per_module = {}
            for serial in modules:
                def make(point: dict[str, float] = point, serial: str = serial,
                         kind: str = kind) -> HybridController:
                    model = SurrogateRateModel(models[serial])
                    if kind == "paper":
                        return HybridController(model, "pinn+pid", reference=ReferenceModel(**point),
                                                feedback_on_trajectory=False,
                                                inverter=BisectionInverter())
                    return HybridController(model, "pinn+pid+pull", reference=ReferenceModel(**point))
                ms, md = run_one(make(), serial, step), run_one(make(), serial, dist)
                per_module[serial] = {"cost": score(ms, md, *refs[serial], step.duration),
                                      "ss_error_mk": ms["ss_error_mk"],
                                      "settling_2pct_s": ms["settling_2pct_s"],
                                      "peak_dev_mk": md["peak_dev_mk"]}
            cost = sum(v["cost"] for v in per_module.values()) / len(per_module)
            rows[kind].append({"point": point, "cost": cost, "modules": per_module})
            print(f"{kind:5s} {point} cost={cost:.3f}", flush=True)
    best = {k: min(v, key=lambda r: r["cost"])["point"] for k, v in rows.items()}
    result = {"command": command_as_run(), "modules": modules, "budget": args.budget,
              "fast": args.fast, "fit_s": fit_s, "fit_r2": fit_r2, "fit_budget": fit_budget,
              "models": args.models, "step_s": step.duration, "disturbance_s": dist.duration,
              "pid": {s: {"step": r[0], "disturbance": r[1]} for s, r in refs.items()},
              "rows": rows, "best": best,
              "in_hybrid_py": {"paper": PAPER_TRAJECTORY, "pull": PULL_DEFAULTS},
              "chosen_on": CONSTANTS_CHOSEN_ON}
    (out / "tune_hybrid.json").write_text(json.dumps(result, indent=2, default=str))
    finish(out, result, args.copy_to)


def command_as_run(script: str = "tune_hybrid.py") -> str:
    """The command line of ``benchmarks/<script>`` as run, less where it wrote."""
    argv, shown = sys.argv[1:], []
    while argv:
        a = argv.pop(0)
        if a in ("--out", "--copy-to"):
            argv = argv[1:]
        elif not a.startswith(("--out=", "--copy-to=")):
            shown.append(a)
    return " ".join([f"python benchmarks/{script}", *shown])


def finish(out: Path, result: dict[str, Any], copy_to: Path | None) -> None:
    write_report(out / "tune_hybrid.md", result)
    if copy_to is not None:
        copy_to.mkdir(parents=True, exist_ok=True)
        shutil.copy(out / "tune_hybrid.md", copy_to / "tune_hybrid.md")
        shutil.copy(out / "tune_hybrid.json", copy_to / "tune_hybrid.json")
    print(f"report: {out / 'tune_hybrid.md'}")


def write_report(path: Path, result: dict[str, Any]) -> None:
    mods = result["modules"]
    budgets = sorted(set(result.get("fit_budget", {}).values())) or [result["budget"]]
    budget = "/".join(budgets)
    reduced = "" if result["fast"] or budgets == ["100%"] else (
        " (**reduced** from the script's default 100 % so the run fits the time at hand; the "
        "reports' surrogates are fitted on 100 %)")
    source = (f"fitted by `tecctl fit --model pinn` into `{result['models']}`"
              if result.get("models") else "fitted per module")
    fitted = (f"a PINN {source} on a {budget} budget{reduced} of the module's `calibration` sweep "
              "(validation R² " + ", ".join(f"{m} {r2:.4f}" for m, r2 in
                                            result["fit_r2"].items()) + ")")
    fewer = "" if result["fast"] or mods == TUNE_MODULES else (
        f" (**reduced** from the default {', '.join(TUNE_MODULES)} to fit the time at hand)")
    L = ["# Tuning the hybrids' free constants (tuning modules only)\n",
         f"Generated by `{result['command']}` — "
         f"preset `paper`, tuning modules {', '.join(mods)}{fewer} (the reports evaluate SN0001-SN0003, "
         f"never these), {fitted}; step record {result['step_s']:.0f} s, disturbance record "
         f"{result['disturbance_s']:.0f} s, sensor-noise seed 0. Cost per module: SS err, 2 % settling and "
         "disturbance peak, each divided by the fixed PID's on that module, summed; the table "
         "gives the mean over the modules (lower is better).\n"]
    for kind, title in (("paper", "The paper's hybrid (`pinn+pid`): setpoint trajectory"),
                        ("pull", "tecctl's `pinn+pid+pull`: trajectory pull")):
        L.append(f"\n## {title}\n")
        keys = list(result["rows"][kind][0]["point"])
        L.append("| " + " | ".join(keys) + " | cost | " + " | ".join(
            f"{m}: SS err (mK) / 2 % settling (s) / peak (mK)" for m in mods) + " |")
        L.append("|" + "---|" * (len(keys) + 1 + len(mods)))
        for row in result["rows"][kind]:
            cells = [f"{row['point'][k]:g}" for k in keys] + [f"{row['cost']:.3f}"]
            for m in mods:
                v = row["modules"][m]
                cells.append(f"{v['ss_error_mk']:.2f} / {v['settling_2pct_s']:.1f} / "
                             f"{v['peak_dev_mk']:.0f}")
            L.append("| " + " | ".join(cells) + " |")
        grid_points = [row["point"] for row in result["rows"][kind]]
        edges = [k for k in keys if len({pt[k] for pt in grid_points}) > 1 and
                 result["best"][kind][k] in (min(pt[k] for pt in grid_points),
                                             max(pt[k] for pt in grid_points))]
        if edges:
            L.append(f"\nThe winner lies on the grid's edge in {', '.join(edges)}: the optimum may "
                     "lie beyond it (a wider grid would tell).")
        held = result["in_hybrid_py"][kind]
        L.append(f"\nBest: {result['best'][kind]}; hybrid.py holds {held}"
                 + (" (the same)." if held == result["best"][kind] else
                    " (**differs**: copy the winner into hybrid.py)."))
    L.append(f"\nhybrid.py says its constants were chosen on: {result['chosen_on']}.")
    L.append("\n## Fixed PID on the tuning modules (the cost's reference)\n")
    L.append("| module | step SS err (mK) | step 2 % settling (s) | disturbance peak (mK) |")
    L.append("|---|---|---|---|")
    for m in mods:
        s, d = result["pid"][m]["step"], result["pid"][m]["disturbance"]
        L.append(f"| {m} | {s['ss_error_mk']:.2f} | {s['settling_2pct_s']:.1f} | "
                 f"{d['peak_dev_mk']:.0f} |")
    L.append("\nPINNs fitted beforehand (`--models`); loading them took "
             f"{result['fit_s']:.1f} s." if result.get("models") else
             f"\nFits: {result['fit_s']:.0f} s wall (nice 19 on a shared machine).")
    path.write_text("\n".join(L) + "\n")


if __name__ == "__main__":
    main()
