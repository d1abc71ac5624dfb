"""Quality against sweep time (issue 20, item 2): the designed ``line`` profile against the recipe
truncated to the same time, on every family of the robustness bench.

    python benchmarks/line_time.py --workers 2                  # the committed report
    python benchmarks/line_time.py --fast --out /tmp/lt          # 2 families x 1 module, short
    python benchmarks/line_time.py --report-only --out DIR      # rebuild the report from a cache

Per family and module (SN0001…), through the library as the CLI runs it:

* the **recipe**: ``calibration`` on ``paper``; ``calibration-small`` elsewhere (the full
  ``calibration`` drives the stiff packages past the 75 °C window and trips; calibration-small is
  the shipped recipe for them), truncated to each duration (``excite --duration``) and whole;
* the **line** profile (``excite --profile line``: the probe, then the design) at each duration;
* each sweep fitted at ``tecctl fit``'s defaults (``arxk``, 100 % of the sweep, the grey-box's
  full structure search) — the grey-box and the closed loop only at :data:`GB_DURATIONS` and the
  full recipe (a grey-box fit costs ~45 s whatever the sweep's length);
* every model scored on one **common test sweep** per module (the recipe with another seed,
  :data:`TEST_S` s): the surrogate's R² on its rows and the grey-box's free-run RMSE against the
  true cold side over its runs; a fit's own validation figures are not comparable across sweeps;
* ``tecctl control``'s default controller (``auto``) with that model and the module's ``tecctl
  tune`` gains (tuned once per module: the relay test does not depend on the sweep) on ``step``,
  ``tracking`` and ``disturbance``: step settling (±10 mK), overshoot, disturbance peak.

Results are cached in ``OUT/runs/*.json`` as they finish; the report is written from the cache.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import platform
import shutil
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
FAMILIES = ("paper", "butterfly", "junction-ceramic", "stray-path", "four-node", "lagged-sensor",
            "strong-tdep", "heavy-mount")
FAST_FAMILIES = ("paper", "junction-ceramic")
DURATIONS = (30.0, 60.0, 120.0, 300.0)
FAST_DURATIONS = (30.0, 120.0)
GB_DURATIONS = (120.0,)  # + the full recipe
TEST_S = 600.0
TEST_SEED = 7001
FAST_FULL_S = 300.0  # --fast: the "full" recipe is cut here
LINE = "line"
SCEN_METRICS = {"step": ("settling_s", "overshoot_mk"), "tracking": ("settling_mean_s",),
                "disturbance": ("peak_dev_mk",)}
GOAL_RATIO = 1.10  # within 10 %
MODEL_FREE = {"pid", "autotuned-pid", "searched-pid"}  # what `auto` may run without the model
ARGS: list[str] = []


def _robustness() -> Any:
    """benchmarks/robustness.py, for the pipeline pieces it already runs as the CLI does."""
    spec = importlib.util.spec_from_file_location("robustness_bench",
                                                  ROOT / "benchmarks" / "robustness.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def recipe(family: str) -> str:
    return "calibration" if family == "paper" else "calibration-small"


def cells(fast: bool) -> list[tuple[str, float | None, bool]]:
    """(profile kind, duration or None for the whole recipe, with grey-box + closed loop)."""
    durs = FAST_DURATIONS if fast else DURATIONS
    out: list[tuple[str, float | None, bool]] = []
    for kind in (LINE, "recipe"):
        out += [(kind, d, d in GB_DURATIONS) for d in durs]
    out.append(("recipe", None, True))
    return out


def key(*parts: str) -> str:
    return "__".join(parts)


def _write(path: Path, data: dict[str, Any]) -> None:
    rob = _robustness()
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(rob._clean(data), indent=1))
    tmp.replace(path)


def test_scores(model_dir: Path, test: Any, greybox: bool) -> dict[str, Any]:
    """The model's scores on the module's common test sweep."""
    import numpy as np

    from tecctl.estimate.search import simulate_model
    from tecctl.estimate.segments import Segment, make_batch
    from tecctl.surrogate.efficient import load_efficient
    from tecctl.surrogate.features import build_dataset
    from tecctl.surrogate.metrics import r2_score

    ds = build_dataset(test)
    model = load_efficient(model_dir)
    pred, _ = model.predict(ds.cols)
    out: dict[str, Any] = {"r2_test": r2_score(ds.y, pred)}
    if ds.y_true is not None:
        out["r2_true_test"] = r2_score(ds.y_true, pred)
    if greybox:
        from tecctl.errors import ConfigError
        from tecctl.surrogate.artifact import load_greybox

        try:
            gb = load_greybox(model_dir)
        except ConfigError:
            return out
        runs = test.runs()
        batch = make_batch(runs, [Segment(k, len(r["t_s"])) for k, r in enumerate(runs)],
                           test.run_starts())
        sim = simulate_model(gb.state_model(), batch, test.period)
        m = batch.mask
        ref = batch.truth if batch.truth is not None else batch.meas
        err = float(1e3 * np.sqrt(np.mean((sim[m] - ref[m]) ** 2)))
        out["greybox_test_mk"] = err if math.isfinite(err) else None
    return out


def run_module(family: str, module: str, out: Path, fast: bool) -> dict[str, float]:
    """Every cell of one module (skipping cached ones); returns the seconds each stage took."""
    from tecctl.acceptance.simsweep import simulated_sweep
    from tecctl.driver import Limits
    from tecctl.fitting import fit_module
    from tecctl.log import load_log
    from tecctl_drivers.sim import SimDriver

    rob = _robustness()
    runs, work = out / "runs", out / "work" / family / module
    runs.mkdir(parents=True, exist_ok=True)
    work.mkdir(parents=True, exist_ok=True)
    limits = Limits(current_a=1.5, tc_min_c=-5.0, tc_max_c=85.0)
    cost: dict[str, float] = {}

    def driver(seed: int) -> Any:
        return SimDriver(preset=family, module=module, seed=seed, limits=limits)

    tune_path = runs / f"{key(family, module, 'tune')}.json"
    if not tune_path.is_file():
        t0 = time.perf_counter()
        _write(tune_path, rob.tune_module(family, module, driver))
        cost["tune_s"] = time.perf_counter() - t0
    tune = json.loads(tune_path.read_text())
    tuning = None
    if "gains" in tune:
        from tecctl.control.tuning import TuneResult

        tuning = TuneResult.from_dict(tune["gains"])
    test_dir = work / "test"
    if not (test_dir / "meta.json").is_file():
        simulated_sweep(family, module, test_dir, profile=recipe(family), duration=TEST_S,
                        seed=TEST_SEED)
    test = load_log(test_dir)
    scens = rob.scenarios(fast)
    auto = rob.default_controller()
    opts = rob.fit_options()
    for kind, dur, with_gb in cells(fast):
        label = "full" if dur is None else f"{dur:g}s"
        path = runs / f"{key(family, module, kind, label)}.json"
        if path.is_file():
            continue
        sweep, model = work / f"{kind}-{label}", work / f"{kind}-{label}-model"
        prof = LINE if kind == LINE else recipe(family)
        cut = dur if dur is not None else (FAST_FULL_S if fast else None)
        row: dict[str, Any] = {"family": family, "module": module, "kind": kind,
                               "profile": prof, "duration": label}
        try:
            t0 = time.perf_counter()
            if sweep.exists():
                shutil.rmtree(sweep)
            log = simulated_sweep(family, module, sweep, profile=prof, duration=cut)
            row["sweep_s"] = log.n_samples * log.period
            row["probe_s"] = float((log.meta.get("probe") or {}).get("duration_s", 0.0))
            row["runs"] = len(log.runs())
            row["sim_s"] = time.perf_counter() - t0
            if kind == LINE:
                import numpy as np

                lo_hi = [(r["tc_c"].min() - ops, r["tc_c"].max() - ops) for r, ops in zip(
                    log.runs(), [d["operating_point_c"] for d in log.meta["design"]["runs"]],
                    strict=True)]
                row["window_excursion_k"] = float(max(max(-a, b) for a, b in lo_hi))
                row["max_current_a"] = float(max(np.abs(r["i_set_a"]).max()
                                                 for r in log.runs()))
                row["design"] = {k: log.meta["design"][k] for k in ("band_hz", "run_s")}
                row["probe"] = {k: v for k, v in log.meta["probe"].items() if k != "samples"}
            t0 = time.perf_counter()
            from dataclasses import replace

            summary = fit_module(sweep, model, replace(opts, budget="100%", greybox=with_gb))
            row["fit_s"] = time.perf_counter() - t0
            row["r2_own"] = summary.models[opts.model].metrics.get("r2")
            gb = summary.greybox or {}
            row["greybox_ok"] = gb.get("ok") if with_gb else None
            row["greybox_own_mk"] = gb.get("validation_rmse_mk") if with_gb else None
            row.update(test_scores(model, test, with_gb))
            if with_gb:
                loops: dict[str, Any] = {}
                res = rob.controller_resources([auto], model, tuning)
                for name, scen in scens.items():
                    r = rob.closed_loop(auto, res, scen, driver)
                    loops[name] = {k: r.get(k) for k in (*SCEN_METRICS[name], "controller_used",
                                                         "failure", "held_s")}
                row["loops"] = loops
        except Exception as exc:  # a failure is a result here
            row.update(rob._failure(exc))
        _write(path, row)
        cost[f"{kind}-{label}"] = time.perf_counter() - t0
    return cost


def run_all(families: list[str], modules: list[str], out: Path, fast: bool, workers: int) -> None:
    jobs = [(f, m) for f in families for m in modules]
    fmt = _robustness()._fmt_cost
    if workers <= 1:
        for f, m in jobs:
            print(f"{f} {m}: {fmt(run_module(f, m, out, fast))}", flush=True)
        return
    with ProcessPoolExecutor(max_workers=workers) as pool:
        futures = {pool.submit(run_module, f, m, out, fast): (f, m) for f, m in jobs}
        for fut in as_completed(futures):
            f, m = futures[fut]
            print(f"{f} {m}: {fmt(fut.result())}", flush=True)


# -- the report -----------------------------------------------------------------------------------
def load(out: Path) -> list[dict[str, Any]]:
    return [json.loads(p.read_text()) for p in sorted((out / "runs").glob("*.json"))
            if not p.stem.endswith("__tune")]


def _med(xs: list[Any]) -> float | None:
    v = [float(x) for x in xs if isinstance(x, int | float) and math.isfinite(x)]
    return statistics.median(v) if v else None


def fmt(v: Any, nd: int = 2) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    return f"{v:.{nd}f}"


def cell_stats(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Medians over a cell's modules."""
    ok = [r for r in rows if "failure" not in r]
    loop = {f"{s}.{m}": _med([(r.get("loops") or {}).get(s, {}).get(m) for r in ok])
            for s, ms in SCEN_METRICS.items() for m in ms}
    used = sorted({(r.get("loops") or {}).get("step", {}).get("controller_used") or "n/a"
                   for r in ok if r.get("loops")})
    return {"n": len(rows), "failed": len(rows) - len(ok),
            "sweep_s": _med([r.get("sweep_s") for r in ok]),
            "probe_s": _med([r.get("probe_s") for r in ok]),
            "r2_test": _med([r.get("r2_test") for r in ok]),
            "r2_own": _med([r.get("r2_own") for r in ok]),
            "gb_test": _med([r.get("greybox_test_mk") for r in ok]),
            "gb_ok": sum(1 for r in ok if r.get("greybox_ok")),
            "window": max([r.get("window_excursion_k") or 0.0 for r in ok], default=None),
            "fit_s": _med([r.get("fit_s") for r in ok]), "used": used, **loop,
            "errors": [f"{r['module']}: {r['error']}" for r in rows if "failure" in r]}


def _within(a: float | None, ref: float | None, higher_better: bool = False) -> bool | None:
    """Whether ``a`` is within GOAL_RATIO of ``ref`` (no worse than 10 % off it)."""
    if a is None or ref is None:
        return None
    if higher_better:
        return a >= ref / GOAL_RATIO
    return a <= ref * GOAL_RATIO + 1e-9


def _cache_origin(out: Path) -> list[str]:
    """A line naming the run that filled the cache (where it recorded itself), for --report-only."""
    p = out / "run.json"
    if not p.is_file():
        return []
    run = json.loads(p.read_text())
    return [f"The cache was filled by `python benchmarks/line_time.py {' '.join(run['args'])}`, "
            f"started {run['started']}, wall time {run['wall_s'] / 60:.1f} min.", ""]


def report(out: Path, path: Path, families: list[str], fast: bool, wall: float | None) -> None:
    rows = load(out)
    labels = [f"{d:g}s" for d in (FAST_DURATIONS if fast else DURATIONS)]
    load_avg = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    lines = [
        "# Quality against sweep time: the designed `line` profile vs the recipe",
        "",
        f"Generated by `python benchmarks/line_time.py{' ' + ' '.join(ARGS) if ARGS else ''}` on "
        f"{datetime.now(UTC):%Y-%m-%d %H:%M} UTC ({platform.node() or 'host'}, "
        f"{platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}); "
        + (f"wall time {wall / 60:.1f} min" if wall is not None else "report only (from the "
           "cache)") + f", 1-min load {load_avg:.1f}. Every number below comes from the cache "
        f"`{out}/runs/*.json`; nothing is written by hand.",
        "",
        *_cache_origin(out),
        "Each cell: a sweep of the family's module(s) (`line`: the probe, then the design, at that "
        "duration; `recipe`: `calibration` on paper, `calibration-small` elsewhere, cut to that "
        "duration, and whole), fitted at `tecctl fit`'s defaults on 100 % of it. **R² test** is "
        f"the arxk surrogate's R² on one common test sweep per module (the recipe with seed "
        f"{TEST_SEED}, {TEST_S:g} s; it is the recipe's distribution, so it favours the recipe), "
        "**GB test** the grey-box model's free-run RMSE against the true cold side over that "
        "sweep's runs; **R² own** the fit's own validation rows (not comparable across sweeps). "
        "The grey-box and `auto` closed-loop columns are run at "
        f"{', '.join(f'{d:g} s' for d in GB_DURATIONS)} and on the full recipe only. "
        "`sweep` is the profile's length; `line` also spends its probe (column `probe`) on the "
        "station. Figures are medians over the modules.",
        "",
    ]
    goal_rows: list[tuple[str, str, str, str]] = []
    for fam in families:
        fam_rows = [r for r in rows if r["family"] == fam]
        if not fam_rows:
            continue
        mods = sorted({r["module"] for r in fam_rows})
        lines += [f"## {fam} ({len(mods)} module(s): {', '.join(mods)})", "",
                  "| profile | duration | sweep (s) | probe (s) | R² test | R² own | GB test (mK) "
                  "| GB validated | step settling (s) | overshoot (mK) | tracking settling (s) | "
                  "disturbance peak (mK) | `auto` ran | max window excursion (K) | fit (s) |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        stats: dict[tuple[str, str], dict[str, Any]] = {}
        for kind in (LINE, "recipe"):
            for label in [*labels, *(["full"] if kind == "recipe" else [])]:
                sel = [r for r in fam_rows if r["kind"] == kind and r["duration"] == label]
                if not sel:
                    continue
                st = stats[(kind, label)] = cell_stats(sel)
                gb_cell = st["gb_test"] is not None or st["step.settling_s"] is not None
                validated = f"{st['gb_ok']}/{st['n']}" if gb_cell else "—"
                lines.append(
                    f"| {kind if kind == LINE else sel[0]['profile']} | {label} | "
                    f"{fmt(st['sweep_s'], 0)} | {fmt(st['probe_s'], 0)} | {fmt(st['r2_test'], 4)} | "
                    f"{fmt(st['r2_own'], 4)} | {fmt(st['gb_test'])} | "
                    f"{validated} | "
                    f"{fmt(st['step.settling_s'])} | {fmt(st['step.overshoot_mk'], 1)} | "
                    f"{fmt(st['tracking.settling_mean_s'])} | "
                    f"{fmt(st['disturbance.peak_dev_mk'], 1)} | "
                    f"{', '.join(st['used']) if gb_cell else '—'} | "
                    f"{fmt(st['window']) if kind == LINE else '—'} | {fmt(st['fit_s'], 1)} |")
        errs = [f"{k[0]} {k[1]}: {e}" for k, st in stats.items() for e in st["errors"]]
        if errs:
            lines += ["", "Failures: " + "; ".join(errs)]
        lines.append("")
        goal_rows += goals(fam, stats, labels)
    missing = [f for f in families if not any(r["family"] == f for r in rows)]
    if missing:
        lines += [f"Not in the cache (not run): {', '.join(missing)}.", ""]
    lines += ["## Goals (issue 20)", "",
              "The default line flow is `line` at 120 s; its reference is the full recipe. "
              "Within 10 %: R² ≥ ref/1.1, an error or a time ≤ 1.1 × ref; 'beats' compares the "
              "R² test (higher) and the GB test (lower) of `line` and the recipe cut to the same "
              "time.", "",
              "| family | goal | measured | met |", "|---|---|---|---|"]
    lines += [f"| {f} | {g} | {m} | {met} |" for f, g, m, met in goal_rows]
    n_met = sum(1 for *_, met in goal_rows if met.startswith("yes"))
    lines += ["", f"{n_met} of {len(goal_rows)} goal rows met."]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")


def goals(fam: str, stats: dict[tuple[str, str], dict[str, Any]], labels: list[str]
          ) -> list[tuple[str, str, str, str]]:
    out: list[tuple[str, str, str, str]] = []
    line, ref = stats.get((LINE, "120s")), stats.get(("recipe", "full"))

    def yn(v: bool | None) -> str:
        return "n/a" if v is None else ("yes" if v else "no")

    if line is not None and ref is not None:
        out.append((fam, "line 120 s: R² test within 10 % of the full recipe's",
                    f"{fmt(line['r2_test'], 4)} vs {fmt(ref['r2_test'], 4)}",
                    yn(_within(line["r2_test"], ref["r2_test"], higher_better=True))))
        out.append((fam, "line 120 s: GB test within 10 % of the full recipe's",
                    f"{fmt(line['gb_test'])} vs {fmt(ref['gb_test'])} mK",
                    yn(_within(line["gb_test"], ref["gb_test"]))))
        for m, name in (("step.settling_s", "step settling"), ("step.overshoot_mk", "overshoot"),
                        ("disturbance.peak_dev_mk", "disturbance peak")):
            # an overshoot under 1 mK is noise either way: compared on a 1 mK floor
            floor = 1.0 if m == "step.overshoot_mk" else 0.0
            a, b = line[m], ref[m]
            met = _within(None if a is None else max(a, floor), None if b is None else
                          max(b, floor))
            note = ""
            if line["used"] == ref["used"] and not set(line["used"]) - MODEL_FREE:
                # auto chose a PID with both models: the figures do not depend on the model
                note = (f" (`auto` ran {', '.join(line['used'])} with both models: the figures "
                        "are the PID's, the model only chose it)")
            out.append((fam, f"line 120 s: {name} within 10 % of the full-recipe model's",
                        f"{fmt(a)} vs {fmt(b)}", yn(met) + note))
    for label in labels:
        a, b = stats.get((LINE, label)), stats.get(("recipe", label))
        if a is None or b is None:
            continue
        r2 = None if a["r2_test"] is None or b["r2_test"] is None else a["r2_test"] > b["r2_test"]
        out.append((fam, f"line beats the recipe cut to {label} (R² test)",
                    f"{fmt(a['r2_test'], 4)} vs {fmt(b['r2_test'], 4)}", yn(r2)))
        if a["gb_test"] is not None or b["gb_test"] is not None:
            gbb = (None if a["gb_test"] is None else
                   (b["gb_test"] is None or a["gb_test"] < b["gb_test"]))
            out.append((fam, f"line beats the recipe cut to {label} (GB test)",
                        f"{fmt(a['gb_test'])} vs {fmt(b['gb_test'])} mK", yn(gbb)))
    return out


def main(argv: list[str] | None = None) -> None:
    global ARGS
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=Path("/tmp/line_time"))
    ap.add_argument("--report", type=Path, default=None,
                    help="default: benchmarks/reports/line_time.md (--fast: OUT/line_time.md)")
    ap.add_argument("--families", default=None)
    ap.add_argument("--modules", type=int, default=2)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--fast", action="store_true")
    ap.add_argument("--report-only", action="store_true")
    args = ap.parse_args(argv)
    given = list(argv if argv is not None else sys.argv[1:])
    # the run's options as typed, less where it wrote (the header names the cache anyway)
    ARGS = [a for k, a in enumerate(given) if a not in ("--out", "--report")
            and (k == 0 or given[k - 1] not in ("--out", "--report"))]
    fams = (args.families.split(",") if args.families else
            list(FAST_FAMILIES if args.fast else FAMILIES))
    modules = [f"SN{k:04d}" for k in range(1, (1 if args.fast else args.modules) + 1)]
    path = args.report or (args.out / "line_time.md" if args.fast else
                           ROOT / "benchmarks" / "reports" / "line_time.md")
    wall = None
    if not args.report_only:
        t0 = time.perf_counter()
        started = datetime.now(UTC)
        run_all(fams, modules, args.out, args.fast, args.workers)
        wall = time.perf_counter() - t0
        (args.out / "run.json").write_text(json.dumps(
            {"args": ARGS, "wall_s": wall, "started": f"{started:%Y-%m-%d %H:%M} UTC"}))
    report(args.out, path, fams, args.fast, wall)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
