"""The drift monitor's constants, chosen on modules the adaptation bench does not evaluate (issue 19).

    python benchmarks/drift_tuning.py --workers 2                 # SN0101 per family
    python benchmarks/drift_tuning.py --modules SN0101 --families paper --out /tmp/dt
    python benchmarks/drift_tuning.py --report-only
    python benchmarks/drift_tuning.py --fast --out /tmp/dt      # paper SN0101, one drift, short

``--fast`` (the test suite's smoke run): the adaptation bench's own ``--fast`` stages (its short
sweep and hold) on ``paper`` only, one fresh hold beside the baseline (:data:`FAST_FRESH_SEEDS`)
and its fast trajectories only; the report to ``OUT/drift_tuning.md`` unless ``--report`` says
otherwise.

``benchmarks/adaptation.py`` evaluates the monitor (tecctl/estimate/drift.py) on SN0001…; its
constants (:data:`~tecctl.estimate.drift.BIAS_LIMIT`, ``PERSIST``, ``SETTLE_S``, ``SKIP_S``) are
chosen here, on other serials of the same families (default SN0101), never on those.
Per module, with the adaptation bench's own stages (:func:`adaptation.prepare`,
:func:`adaptation.run`, the same hold scenario, controller and ``--adapt``): a baseline hold on
the fresh module (noise seed 0), :data:`FRESH_SEEDS` more fresh holds, and one aged hold per
drift trajectory with its threshold crossing (:func:`adaptation.threshold_crossing`). Each hold
keeps the monitor's rows, so every candidate rule is replayed offline on the same data
(:meth:`~tecctl.estimate.drift.DriftMonitor.feed_rows`): false alerts on the fresh holds, and on
the aged ones the alerts raised, raised before the crossing, and their latency. The report
(``benchmarks/reports/drift_tuning.md``) is written entirely from the cache.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import adaptation as bench
import robustness as rob

MODULES = "SN0101"
#: fresh holds per module beyond the baseline's (noise seeds 1..)
FRESH_SEEDS = (1, 2)
FAST_FRESH_SEEDS = (1,)
#: the candidate rules replayed: (bias limit K/s, persist windows, settle s, skip s)
LIMITS = (4e-3, 6e-3, 8e-3)
PERSISTS = (1, 2)
SETTLES = (0.0, 10.0, 20.0, 30.0)
SKIPS = (0.0, 120.0)
#: per-degree statistic: the median (the fix) or the mean (the rule before it)
MEDIANS = (False, True)


def fresh_seeds(fast: bool) -> tuple[int, ...]:
    return FAST_FRESH_SEEDS if fast else FRESH_SEEDS


def trajectories(fast: bool) -> tuple[str, ...]:
    return tuple(bench.FAST_TRAJECTORIES if fast else bench.TRAJECTORIES)


def run_module(family: str, module: str, out: Path, fast: bool = False) -> None:
    """The holds of one module (skipping what the cache holds)."""
    from tecctl.estimate.drift import DriftBaseline

    runs = out / "runs"
    prepared = bench.prepare(family, module, out, fast, {})
    if prepared is None:
        return
    res, fitted = prepared
    hold = bench.hold_scenario(fast)

    def stage(name: str, make: Any) -> dict[str, Any]:
        p = runs / f"{rob.key(family, module, name)}.json"
        if p.is_file():
            return dict(json.loads(p.read_text()))
        row = {"family": family, "module": module, "stage": name, **make()}
        bench._write(p, row)
        return row

    base_row = stage("baseline-hold", lambda: bench.run(
        bench.ADAPTIVE, res, hold, family, module, aging=None, hours=0.0,
        monitor_model=fitted, keep_rows=True))
    base_doc = (base_row.get("drift") or {}).get("baseline")
    baseline = DriftBaseline.from_dict(base_doc) if base_doc else None
    for seed in fresh_seeds(fast):
        stage(f"fresh-hold-{seed}", lambda seed=seed: bench.run(
            bench.ADAPTIVE, res, hold, family, module, aging=None, hours=0.0, seed=seed,
            adapt=True, monitor_model=fitted, baseline=baseline, keep_rows=True))
    degrees = sorted({float(sp) for _, sp in hold.setpoints})
    for traj in trajectories(fast):
        stage(f"aged-hold-{traj}", lambda traj=traj: {
            **bench.run(bench.ADAPTIVE, res, hold, family, module, aging=traj, hours=0.0,
                        adapt=True, monitor_model=fitted, baseline=baseline, keep_rows=True),
            "crossing": bench.threshold_crossing(family, module, fitted, traj, degrees)})


def replay(model: Any, base_rows: np.ndarray, rows: np.ndarray, hours_per_s: float,
           rule: dict[str, float]) -> Any:
    """The monitor with ``rule``'s constants replayed on a hold's rows (n, 8: the row and its
    target), on the baseline the same rule takes from the baseline hold's rows."""
    from tecctl.estimate.drift import DriftMonitor

    kw = {"bias_limit": rule["limit"], "persist": int(rule["persist"]),
          "settle_s": rule["settle"], "skip_s": rule["skip"], "median": bool(rule["median"])}
    first = DriftMonitor(model, **kw)  # type: ignore[arg-type]
    first.feed_rows(base_rows[:, :7], base_rows[:, 7])
    base = first.finish()
    mon = DriftMonitor(model, baseline=base, **kw)  # type: ignore[arg-type]
    mon.hours = lambda: hours_per_s * mon.clock_s
    mon.feed_rows(rows[:, :7], rows[:, 7])
    return mon


def due_of(family: str, module: str, model: Any, stage: str, d: dict[str, Any],
           fast: bool = False) -> tuple[float, float]:
    """(first, due): an aged hold's crossing hours (:func:`adaptation.due_hour`), from the crossing
    per degree the stage cached (computed here for a cache that lacks it)."""
    hold = bench.hold_scenario(fast)
    crossing = d.get("crossing")
    if crossing is None:
        degrees = sorted({float(sp) for _, sp in hold.setpoints})
        crossing = bench.threshold_crossing(family, module, model,
                                            stage.removeprefix("aged-hold-"), degrees)
    return bench.due_hour(hold, crossing["by_degree"])


def evaluate(out: Path, families: list[str], modules: list[str], fast: bool = False
             ) -> list[dict[str, Any]]:
    """Every candidate rule's figures over the cached holds."""
    from tecctl.control.watch import load_closed_form
    from tecctl.estimate.drift import WINDOW_S

    hours_per_s = bench.hold_scenario(fast).aging_hours_per_s
    data = bench.load(out)
    holds = []
    for fam in families:
        for mod in modules:
            base = data.get((fam, mod, "baseline-hold"))
            if base is None or "failure" in base or "rows" not in (base.get("drift") or {}):
                continue
            model = load_closed_form(out / "work" / fam / mod / "model")
            holds.append((fam, mod, model, np.asarray(base["drift"]["rows"]),
                          {k[2]: v for k, v in data.items() if k[:2] == (fam, mod)}))
    due = {(fam, mod, name): due_of(fam, mod, model, name, d, fast)
           for fam, mod, model, _, stages in holds for name, d in stages.items()
           if name.startswith("aged-hold-")}
    # the window figures depend on (settle, skip) only: one replay each, then every (limit,
    # persist) judged on the same figures as the monitor does (persist consecutive windows)
    figures: dict[tuple[float, float, bool], list[tuple[str, str, str, list[tuple[float, float]]]]
                  ] = {}
    for settle, skip, median in itertools.product(SETTLES, SKIPS, MEDIANS):
        rule = {"limit": math.inf, "persist": 1, "settle": settle, "skip": skip,
                "median": median}
        figures[(settle, skip, median)] = [
            (fam, mod, name, [(w.hours, w.held_bias) for w in replay(
                model, base_rows, np.asarray(d["drift"]["rows"]), hours_per_s, rule).windows])
            for fam, mod, model, base_rows, stages in holds for name, d in stages.items()
            if name != "baseline-hold" and "failure" not in d
            and (d.get("drift") or {}).get("rows") is not None]
    results = []
    for median, limit, persist, settle, skip in itertools.product(MEDIANS, LIMITS, PERSISTS,
                                                                  SETTLES, SKIPS):
        rule = {"limit": limit, "persist": persist, "settle": settle, "skip": skip,
                "median": median}
        bound = (persist + max(1, math.ceil(skip / WINDOW_S))) * WINDOW_S * hours_per_s
        fresh = aged = raised = early = late = 0
        false_alerts = 0
        lat: list[float] = []
        fresh_level = 0.0
        for fam, mod, name, windows in figures[(settle, skip, median)]:
            alert_h = alert_hour(windows, limit, persist)
            if name.startswith("fresh-hold-"):
                fresh += 1
                false_alerts += alert_h is not None
                fresh_level = max(fresh_level, persistent_level(windows, persist))
                continue
            first, cross = due[(fam, mod, name)]
            if alert_h is not None and not alert_h >= first:
                early += 1
            if not math.isfinite(cross):
                continue
            aged += 1
            if alert_h is not None:
                raised += 1
                lat.append(alert_h - cross)
                late += lat[-1] > bound
        results.append({**rule, "fresh": fresh, "false_alerts": false_alerts, "aged": aged,
                        "fresh_level": fresh_level,
                        "raised": raised, "early": early, "late": late,
                        "worst_latency_h": max(lat) if lat else None, "bound_h": bound})
    return results


def persistent_level(windows: list[tuple[float, float]], persist: int) -> float:
    """The largest |held bias| (K/s) that ``persist`` consecutive windows all exceed: a limit
    below it raises an alert on these windows, one above it does not."""
    b = [abs(x) if math.isfinite(x) else 0.0 for _, x in windows]
    return max((min(b[i:i + persist]) for i in range(len(b) - persist + 1)), default=0.0)


def alert_hour(windows: list[tuple[float, float]], limit: float, persist: int) -> float | None:
    """The hour the monitor's rule raises its alert on these (hours, held bias) windows: the
    end of the first run of ``persist`` consecutive windows beyond ``limit`` (NaN: no verdict,
    which breaks a run)."""
    run = 0
    for hours, bias in windows:
        run = run + 1 if abs(bias) > limit else 0  # NaN: False
        if run >= persist:
            return hours
    return None


def write_report(out: Path, report: Path, families: list[str], modules: list[str],
                 meta: dict[str, Any]) -> None:
    from tecctl.estimate import drift as D

    fast = bool(meta.get("fast"))
    res = evaluate(out, families, modules, fast)
    L = ["# Drift monitor constants, chosen on other serials (issue 19)", ""]
    L.append(f"Generated by `{meta['command']}` on {meta['date']}; it took {meta['wall']} wall. "
             f"Cache: `{out}/runs/*.json`. Families {', '.join(families)}; modules "
             f"{', '.join(modules)} (none of them evaluated by benchmarks/adaptation.py, which "
             "uses SN0001…). Per module: a fresh baseline hold (seed 0), fresh holds with seeds "
             f"{', '.join(map(str, fresh_seeds(fast)))}, one aged hold per trajectory "
             f"({', '.join(trajectories(fast))}), the adaptation bench's hold and controller. "
             "Every rule below is the monitor replayed on the same rows.")
    expected = ["baseline-hold", *(f"fresh-hold-{k}" for k in fresh_seeds(fast)),
                *(f"aged-hold-{t}" for t in trajectories(fast))]
    cached = bench.load(out)
    missing = [f"{f} {m} {st}" for f in families for m in modules for st in expected
               if (f, m, st) not in cached]
    if missing:
        L.append("")
        L.append("Not in the cache (not run; every figure below is without them): "
                 + ", ".join(missing) + ".")
    L.append("")
    L.append(f"Chosen (tecctl/estimate/drift.py): BIAS_LIMIT {1e3 * D.BIAS_LIMIT:g} mK/s, "
             f"PERSIST {D.PERSIST}, SETTLE_S {D.SETTLE_S:g} s, SKIP_S {D.SKIP_S:g} s, WINDOW_S "
             f"{D.WINDOW_S:g} s, per-degree medians. How: the rules with no false alert and "
             "no early alert, then the most aged holds alerted within the stated latency; "
             "among those the lowest fresh level (the largest |held bias| that PERSIST "
             "consecutive fresh windows all exceed: the margin under the limit). The median "
             "and SETTLE_S were chosen on the replays of paper, butterfly and stray-path (the "
             "heavy-mount fresh holds had finished, its aged holds had not); BIAS_LIMIT and "
             "PERSIST kept their values (persist 1 alerts on a heat-load disturbance's single "
             "window); SKIP_S stays 0 (120 s changes no verdict beside SETTLE_S but adds "
             "latency). Alerted in bound / due: aged holds whose due hour is finite "
             "(benchmarks/adaptation.py's `due_hour`), alerted by due + the bound; early: "
             "alerted before the drift crossed at any degree held.")
    L.append("")
    L.append("| statistic | limit (mK/s) | persist | settle (s) | skip (s) | false alerts "
             "(fresh) | fresh level (mK/s) | early alerts (aged) | alerted in bound / due | "
             "worst latency after due (h) | bound (h) |")
    L.append("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in res:
        chosen = (r["limit"] == D.BIAS_LIMIT and r["persist"] == D.PERSIST
                  and r["settle"] == D.SETTLE_S and r["skip"] == D.SKIP_S and r["median"])
        mark = " **(chosen)**" if chosen else ""
        L.append(f"| {'median' if r['median'] else 'mean'}{mark} | {1e3 * r['limit']:g} | {r['persist']} | {r['settle']:g} | "
                 f"{r['skip']:g} | {r['false_alerts']}/{r['fresh']} | "
                 f"{1e3 * r['fresh_level']:.1f} | {r['early']} | "
                 f"{r['raised'] - r['late']}/{r['aged']} | "
                 f"{bench.fmt(r['worst_latency_h'], 0)} | {r['bound_h']:.0f} |")
    L.append("")
    L.append("Held bias per window (mK/s) of the chosen rule, per hold (`·`: no verdict):")
    L.append("")
    L.append("| family | module | hold | alert due (h) | windows | alert (h) |")
    L.append("|---|---|---|---|---|---|")
    from tecctl.control.watch import load_closed_form

    hours_per_s = bench.hold_scenario(fast).aging_hours_per_s
    data = bench.load(out)
    rule = {"limit": D.BIAS_LIMIT, "persist": D.PERSIST, "settle": D.SETTLE_S, "skip": D.SKIP_S,
            "median": True}
    for fam in families:
        for mod in modules:
            base = data.get((fam, mod, "baseline-hold"))
            if base is None or "rows" not in (base.get("drift") or {}):
                continue
            model = load_closed_form(out / "work" / fam / mod / "model")
            for (f, m, name), d in sorted(data.items()):
                rows = (d.get("drift") or {}).get("rows")
                if (f, m) != (fam, mod) or rows is None or name == "baseline-hold":
                    continue
                mon = replay(model, np.asarray(base["drift"]["rows"]), np.asarray(rows),
                             hours_per_s, rule)
                cross = (due_of(fam, mod, model, name, d, fast)[1] if name.startswith("aged-hold-")
                         else None)
                ws = ", ".join("·" if not math.isfinite(w.held_bias) else
                               f"{1e3 * w.held_bias:+.1f}" for w in mon.windows)
                L.append(f"| {fam} | {mod} | {name} | "
                         f"{'' if name.startswith('fresh') else bench.fmt(cross, 0)} | {ws} | "
                         f"{'none' if mon.alert is None else bench.fmt(mon.alert.hours, 0)} |")
    L.append("")
    report.parent.mkdir(parents=True, exist_ok=True)
    report.write_text("\n".join(L))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("/tmp/drift-tuning"))
    ap.add_argument("--report", type=Path, default=None,
                    help="default benchmarks/reports/drift_tuning.md (--fast: "
                         "OUT/drift_tuning.md)")
    ap.add_argument("--fast", action="store_true",
                    help="paper only, the adaptation bench's --fast sweep and hold, one fresh "
                         "hold and one drift (the test suite's smoke run)")
    ap.add_argument("--families", default=None,
                    help=f"default {','.join(bench.FAMILIES)} (--fast: "
                         f"{','.join(bench.FAST_FAMILIES)})")
    ap.add_argument("--modules", default=MODULES, help="serials (comma-separated) or a count")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--report-only", action="store_true")
    a = ap.parse_args(argv)
    families = (a.families or ",".join(bench.FAST_FAMILIES if a.fast else bench.FAMILIES)
                ).split(",")
    unknown = [f for f in families if f not in rob.FAMILIES]
    if unknown:
        sys.exit(f"error: unknown family {', '.join(unknown)}; choose from "
                 f"{', '.join(rob.FAMILIES)}")
    modules = rob.module_names(a.modules)
    evaluated = set(rob.module_names("3"))
    if evaluated & set(modules):
        sys.exit(f"error: {', '.join(sorted(evaluated & set(modules)))} are evaluated by "
                 "benchmarks/adaptation.py: choose constants on other serials")
    t0 = time.perf_counter()
    if not a.report_only:
        jobs = [(f, m) for f in families for m in modules]
        with ProcessPoolExecutor(max_workers=max(1, a.workers)) as pool:
            futures = {pool.submit(run_module, f, m, a.out, a.fast): (f, m) for f, m in jobs}
            for fut in as_completed(futures):
                fut.result()
                print(f"{' '.join(futures[fut])}: done", flush=True)
    wall = time.perf_counter() - t0
    cmd = "python benchmarks/drift_tuning.py" + "".join(f" {x}" for x in (argv or sys.argv[1:]))
    meta = {"command": cmd, "date": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
            "wall": "report only" if a.report_only else f"{wall / 60:.1f} min",
            "load": f"{os.getloadavg()[0]:.1f}", "fast": a.fast}
    report = a.report or (a.out / "drift_tuning.md" if a.fast else
                          Path(__file__).resolve().parent / "reports" / "drift_tuning.md")
    write_report(a.out, report, families, modules, meta)
    print(f"wrote {report}")


if __name__ == "__main__":
    main()
