"""Check the Kalman filters' free noise constants on modules that no report evaluates.

    python benchmarks/tune_estimator.py [--modules SN1001,SN1002] [--out DIR]
                                        [--copy-to benchmarks/reports] [--fast] [--report-only]

The estimator-fed hybrids (``ukf+ff+pid``, ``ekf+ff+pid``) and the ``mpc`` filter the measured
T_c over the identified three-node model. Their measurement noise is the sensor's (2 mK,
shared/reference/plant.md: not a free constant); their free constants are the heat-load random
walk's intensity ``q_dist_w`` (W/√s) and the cap ``q_boost`` of the innovation-adaptive scale
(1 = a fixed Q): :data:`tecctl.estimate.kalman.DEFAULT_Q_DIST_W` with ``q_boost`` 1 for the
hybrids, :data:`tecctl.control.mpc.MPC_Q_DIST_W` / ``MPC_Q_BOOST`` for the MPC. Those were set
before this check existed (the MPC's while looking at SN0002, which ``baselines.md`` evaluates);
this script scores a grid of both on the tuning modules (default SN1001, SN1002, the hybrid
tuning's set; the reports evaluate SN0001-SN0003) and says whether the shipped values are the
grid's best there.

Per tuning module: ``tecctl excite --profile calibration`` and ``tecctl fit --model arxk``
(its grey-box identification is the model the filters use). Each grid point runs the step and
the disturbance scenario on every (model, plant) pair of the tuning modules: a module with its
own model, and with the other module's (the mismatch an adaptive Q is for). Cost of a pair:

    SS err / PID's + ±10 mK step settling / PID's + disturbance peak / PID's

(the fixed PID on the same plant; a step that does not settle inside the record counts as the
record length); the grid's cost is the mean over the pairs (lower is better). ``--fast`` runs one
module, two grid points per controller and short records (the test suite's smoke run);
``--report-only`` rebuilds the report from ``OUT/tune_estimator.json`` against the constants the
code holds now.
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

from tune_hybrid import command_as_run  # benchmarks/ (the script's directory)

from tecctl.control.build import build_controller
from tecctl.control.controllers import PidController
from tecctl.control.loop import run_closed_loop
from tecctl.control.mpc import MPC_Q_BOOST, MPC_Q_DIST_W
from tecctl.control.registry import NoiseOptions
from tecctl.control.resources import load_model_resources
from tecctl.control.scenarios import Scenario, load_scenario
from tecctl.estimate.kalman import DEFAULT_MEAS_STD_K, DEFAULT_Q_DIST_W
from tecctl_drivers.sim import SimDriver

TUNE_MODULES = ["SN1001", "SN1002"]
#: the hybrids' filter: a fixed Q by default (q_boost 1)
HYBRID = "ukf+ff+pid"
HYBRID_GRID = [{"q_dist_w": q, "q_boost": b}
               for q, b in itertools.product((3e-4, 1e-3, 3e-3, 1e-2, 3e-2), (1.0, 10.0))]
MPC_GRID = [{"q_dist_w": q, "q_boost": b}
            for q, b in itertools.product((1e-4, 3e-4, 1e-3, 3e-3), (10.0, 100.0))]
SHIPPED = {HYBRID: {"q_dist_w": DEFAULT_Q_DIST_W, "q_boost": 1.0},
           "mpc": {"q_dist_w": MPC_Q_DIST_W, "q_boost": MPC_Q_BOOST}}
TECCTL = [sys.executable, "-m", "tecctl"]
#: points whose cost is within this fraction of the best are reported as ties: a smaller gap
#: on one noise seed and two modules is not taken as a reason to change a constant (a choice)
TIE_FRACTION = 0.02


def fit_module(serial: str, out: Path, fast: bool) -> Path:
    """Sweep and fit one tuning module; returns its model directory (grey-box inside)."""
    sweep, model = out / serial / "sweep", out / serial / "model"
    subprocess.run([*TECCTL, "excite", "--profile", "calibration", "--preset", "paper",
                    "--module", serial, "--out", str(sweep), "--force", "--json",
                    *(["--duration", "900"] if fast else [])], check=True,
                   stdout=subprocess.DEVNULL)
    subprocess.run([*TECCTL, "fit", str(sweep), "--model", "arxk", "--accept", "none",
                    "--out", str(model), "--force", "--json", "--threads", "1"], check=True,
                   stdout=subprocess.DEVNULL)
    return model


def run_one(make: Any, plant: str, scen: Scenario) -> dict[str, float]:
    with SimDriver(preset="paper", module=plant, seed=0) as drv:
        return dict(run_closed_loop(drv, make(), scen).metrics)


def score(ms: dict[str, float], md: dict[str, float], ref_s: dict[str, float],
          ref_d: dict[str, float], record_s: float) -> float:
    def settle(m: dict[str, float]) -> float:
        v = m["settling_s"]
        return record_s if math.isnan(v) else v
    return (ms["ss_error_mk"] / ref_s["ss_error_mk"] + settle(ms) / settle(ref_s)
            + md["peak_dev_mk"] / ref_d["peak_dev_mk"])


def scenarios(fast: bool) -> tuple[Scenario, Scenario]:
    step, dist = load_scenario("step"), load_scenario("disturbance")
    if fast:
        step = dataclasses.replace(step, duration=15.0)
        dist = dataclasses.replace(dist, duration=40.0, disturbances=dist.disturbances[:1])
    return step, dist


def evaluate(models: dict[str, Path], grids: dict[str, list[dict[str, float]]],
             step: Scenario, dist: Scenario) -> dict[str, Any]:
    """Every grid point of every controller on every (model, plant) pair."""
    serials = list(models)
    pairs = list(itertools.product(serials, serials))  # (model of, run on)
    refs = {p: (run_one(PidController, p, step), run_one(PidController, p, dist))
            for p in serials}
    loaded = {s: load_model_resources({"greybox"}, path) for s, path in models.items()}
    rows: dict[str, list[dict[str, Any]]] = {}
    for name, grid in grids.items():
        rows[name] = []
        for point in grid:
            noise = NoiseOptions(meas_std_k=DEFAULT_MEAS_STD_K, **point)
            per_pair = {}
            for model_of, plant in pairs:
                res = dataclasses.replace(loaded[model_of], noise=noise)

                def make(res: Any = res, name: str = name) -> Any:
                    return build_controller(name, res)
                ms, md = run_one(make, plant, step), run_one(make, plant, dist)
                per_pair[f"{model_of}>{plant}"] = {
                    "cost": score(ms, md, *refs[plant], step.duration),
                    "ss_error_mk": ms["ss_error_mk"], "settling_s": ms["settling_s"],
                    "overshoot_mk": ms["overshoot_mk"], "peak_dev_mk": md["peak_dev_mk"]}
            cost = sum(v["cost"] for v in per_pair.values()) / len(per_pair)
            rows[name].append({"point": point, "cost": cost, "pairs": per_pair})
            print(f"{name:11s} {point} cost={cost:.3f}", flush=True)
    return {"rows": rows,
            "pid": {p: {"step": r[0], "disturbance": r[1]} for p, r in refs.items()},
            "best": {k: min(v, key=lambda r: r["cost"])["point"] for k, v in rows.items()}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--modules", default=",".join(TUNE_MODULES))
    ap.add_argument("--out", type=Path, default=Path("reports/tune_estimator"))
    ap.add_argument("--copy-to", type=Path, default=None)
    ap.add_argument("--fast", action="store_true")
    ap.add_argument("--report-only", action="store_true",
                    help="rebuild the report from OUT/tune_estimator.json (the code's constants now)")
    args = ap.parse_args()
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    if args.report_only:
        result = json.loads((out / "tune_estimator.json").read_text())
        result["shipped"] = SHIPPED
        finish(out, result, args.copy_to)
        return
    modules = [m.strip() for m in args.modules.split(",") if m.strip()]
    grids = {HYBRID: HYBRID_GRID, "mpc": MPC_GRID}
    if args.fast:
        modules = modules[:1]
        grids = {k: [SHIPPED[k], v[0] if v[0] != SHIPPED[k] else v[1]] for k, v in grids.items()}
    step, dist = scenarios(args.fast)
    t0 = time.perf_counter()
    models = {s: fit_module(s, out, args.fast) for s in modules}
    fit_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    result = {"command": command_as_run("tune_estimator.py"), "modules": modules, "fast": args.fast,
              "fit_s": fit_s, "step_s": step.duration, "disturbance_s": dist.duration,
              "greybox": {s: _greybox_summary(p) for s, p in models.items()},
              **evaluate(models, grids, step, dist), "shipped": SHIPPED}
    result["runs_s"] = time.perf_counter() - t0
    (out / "tune_estimator.json").write_text(json.dumps(result, indent=2, default=str))
    finish(out, result, args.copy_to)


def _greybox_summary(model: Path) -> dict[str, Any]:
    from tecctl.surrogate.artifact import load_greybox

    gb = load_greybox(model)
    return {"validation_rmse_mk": gb.validation_rmse_mk, "ok": bool(gb.validation.get("ok"))}


def finish(out: Path, result: dict[str, Any], copy_to: Path | None) -> None:
    write_report(out / "tune_estimator.md", result)
    if copy_to is not None:
        copy_to.mkdir(parents=True, exist_ok=True)
        shutil.copy(out / "tune_estimator.md", copy_to / "tune_estimator.md")
        shutil.copy(out / "tune_estimator.json", copy_to / "tune_estimator.json")
    print(f"report: {out / 'tune_estimator.md'}")


def _fmt(v: float, spec: str) -> str:
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)


def _spread(rows: list[dict[str, Any]]) -> str:
    out = []
    for key, label, unit, spec in (("ss_error_mk", "SS err", "mK", ".2f"),
                                   ("settling_s", "settling", "s", ".2f"),
                                   ("overshoot_mk", "overshoot", "mK", ".1f"),
                                   ("peak_dev_mk", "disturbance peak", "mK", ".0f")):
        means = [sum(v[key] for v in r["pairs"].values()) / len(r["pairs"]) for r in rows]
        finite = [m for m in means if math.isfinite(m)]
        out.append(f"{label} {format(min(finite), spec)}–{format(max(finite), spec)} {unit}"
                   if finite else f"{label} n/a")
    return ", ".join(out)


def write_report(path: Path, result: dict[str, Any]) -> None:
    mods = result["modules"]
    gb = ", ".join(f"{m} {g['validation_rmse_mk']:.1f} mK ({'ok' if g['ok'] else 'NOT ok'})"
                   for m, g in result["greybox"].items())
    L = ["# The Kalman filters' noise constants, checked on tuning modules only\n",
         f"Generated by `{result['command']}` — preset `paper`, tuning modules {', '.join(mods)} "
         "(the reports evaluate SN0001-SN0003, never these); per module a `calibration` sweep "
         "and `tecctl fit --model arxk`, whose grey-box identification the filters use "
         f"(free-run validation RMSE {gb}); step record {result['step_s']:.0f} s, disturbance "
         f"record {result['disturbance_s']:.0f} s, sensor-noise seed 0, measurement noise "
         f"{1e3 * DEFAULT_MEAS_STD_K:g} mK (the sensor's, not tuned). Each point runs every "
         "(model, plant) pair: `A>B` is module A's model on module B. Cost of a pair: SS err, "
         "±10 mK step settling and disturbance peak, each divided by the fixed PID's on that "
         "plant, summed; the table gives the mean over the pairs (lower is better).\n"]
    pairs = list(result["rows"][next(iter(result["rows"]))][0]["pairs"])
    for name, rows in result["rows"].items():
        L.append(f"\n## `{name}`\n")
        L.append("| q_dist_w (W/√s) | q_boost | cost | " + " | ".join(
            f"{p}: SS err (mK) / settling (s) / overshoot (mK) / peak (mK)" for p in pairs) + " |")
        L.append("|" + "---|" * (3 + len(pairs)))
        for row in rows:
            cells = [f"{row['point']['q_dist_w']:g}", f"{row['point']['q_boost']:g}",
                     f"{row['cost']:.3f}"]
            for p in pairs:
                v = row["pairs"][p]
                cells.append(f"{_fmt(v['ss_error_mk'], '.2f')} / {_fmt(v['settling_s'], '.2f')} / "
                             f"{_fmt(v['overshoot_mk'], '.1f')} / {_fmt(v['peak_dev_mk'], '.0f')}")
            L.append("| " + " | ".join(cells) + " |")
        best = result["best"][name]
        held = result["shipped"][name]
        ranked = sorted(rows, key=lambda r: r["cost"])
        rank = next((k + 1 for k, r in enumerate(ranked) if r["point"] == held), None)
        grid_q = sorted({r["point"]["q_dist_w"] for r in rows})
        edge = ("" if len(grid_q) < 2 or best["q_dist_w"] not in (grid_q[0], grid_q[-1]) else
                " The winner lies on the grid's edge in q_dist_w: the optimum may lie beyond it.")
        top = ranked[0]["cost"]
        held_cost = next((r["cost"] for r in rows if r["point"] == held), math.nan)
        verdict = ("the same: the shipped constants are the grid's best on the tuning modules"
                   if held == best else
                   f"a tie: the shipped point ranks {rank} of {len(rows)}, its cost "
                   f"{held_cost:.3f} within {100 * TIE_FRACTION:g} % of the best's {top:.3f}"
                   if held_cost <= top * (1 + TIE_FRACTION) else
                   f"**differs**: the shipped point ranks {rank} of {len(rows)}, cost "
                   f"{held_cost:.3f} against the best's {top:.3f}"
                   if rank is not None else "the shipped point is not on this grid")
        L.append(f"\nBest: {best}; the code holds {held} ({verdict}).{edge}")
        L.append("\nWhat the cost's differences are made of, the range over the grid of each "
                 "figure's mean over the pairs: " + _spread(rows) + ".")
    L.append("\n## Fixed PID on the tuning modules (the cost's reference)\n")
    L.append("| module | step SS err (mK) | step settling ±10 mK (s) | disturbance peak (mK) |")
    L.append("|---|---|---|---|")
    for m in mods:
        s, d = result["pid"][m]["step"], result["pid"][m]["disturbance"]
        L.append(f"| {m} | {_fmt(s['ss_error_mk'], '.2f')} | {_fmt(s['settling_s'], '.1f')} | "
                 f"{_fmt(d['peak_dev_mk'], '.0f')} |")
    L.append(f"\nFits {result['fit_s']:.0f} s, closed-loop runs {result['runs_s']:.0f} s wall "
             "(a shared machine).")
    path.write_text("\n".join(L) + "\n")


if __name__ == "__main__":
    main()
