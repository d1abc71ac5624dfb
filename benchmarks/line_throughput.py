"""The production line: modules fitted per minute at 1 and 2 workers, the 10,000-modules-a-day
projection, and the "done when" demo (20 simulated modules swept, fitted on 3 % in parallel and
on a Dask LocalCluster, every result recorded with its verdict, `tecctl modules list`); and,
end to end (issue 20), modules per station-hour and the stations 10,000 modules a day need, for
the recipe and for the line flow (`--e2e-only` runs that part alone).

    python benchmarks/line_throughput.py --out reports/line [--modules 20] [--bench 4]
    python benchmarks/line_throughput.py --out /tmp/e2e --e2e-only [--e2e-modules 3]
    python benchmarks/line_throughput.py --out /tmp/e2e-fast --fast   # OUT/line_throughput.md

``--fast`` (the test suite's smoke run): the end-to-end part only, one module per flow, each sweep
capped (``tecctl excite --duration``, :data:`FAST_DURATION_S`), the report to
``OUT/line_throughput.md`` unless ``--e2e-report`` says otherwise.

End to end, per module and flow, through the CLI as on a station: `tecctl excite` (the recipe:
`calibration`, or `calibration-small` with `--preset butterfly`; the line flow: `--profile line`,
the probe and the designed 120 s), then `tecctl fit` at its defaults (arxk on 100 %, the grey-box
search) with the shipped acceptance spec. A station is one board: its time per module is the
profile's duration in real time (plus the line flow's probe: what a board spends, read from the
log) plus the fit-and-acceptance wall time measured here. Sequential: the board waits for the fit;
pipelined: the fit of one module runs on the station's cores while the next one sweeps.

Everything goes through the `tecctl` CLI, as on a station: `tecctl excite` per module, then
`tecctl fit runs/* --budget 3% --model pinn --workers W` (and `--cluster tcp://…`) with the
shipped acceptance spec (validation R², grey-box free-run RMSE, pinn+pid step on the twin).
Throughput is the wall time of the fit command (process start, imports, worker spawn, grey-box
identification, PINN training, acceptance closed loop, records) over the first --bench modules.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

TECCTL = [sys.executable, "-m", "tecctl"]
DAY_MODULES = 10_000


def run(cmd: list[str], env: dict[str, str], log: Path) -> tuple[int, float, str]:
    t0 = time.perf_counter()
    p = subprocess.run(cmd, env=env, capture_output=True, text=True)
    dt = time.perf_counter() - t0
    with log.open("a") as f:
        f.write(f"$ {' '.join(cmd)}\n# rc {p.returncode}, {dt:.1f} s\n{p.stdout}{p.stderr}\n")
    return p.returncode, dt, p.stdout


def fingerprint(db: Path) -> dict[str, object]:
    from tecctl.db import CalibrationDB

    with CalibrationDB(db) as cdb:
        out: dict[str, object] = {}
        for r in cdb.runs(kind="fit"):
            m = {v: {k: x for k, x in mm.items() if k != "fit_time_s"}
                 for v, mm in r["metrics"].items() if isinstance(mm, dict) and "r2" in mm}
            gb = (r["metrics"].get("greybox") or {}).get("validation_rmse_mk")
            cl = {k: v for k, v in (r["metrics"].get("closed_loop") or {}).items()}
            tens = {v: x.get("tensors_sha256") for v, x in r["details"].get("models", {}).items()}
            out[r["serial"]] = json.dumps([m, gb, cl, tens, r["verdict"]], sort_keys=True)
        return out


def run_cpu(cmd: list[str], env: dict[str, str], log: Path) -> tuple[int, float, float, str]:
    """:func:`run`, and the CPU seconds (user + sys) the command's process used: what a station's
    own cores would spend, whatever else shares this machine."""
    import resource

    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    rc, wall, out = run(cmd, env, log)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return rc, wall, cpu, out


FLOWS = {"recipe": ["--profile", "calibration"], "line": ["--profile", "line"]}
#: --fast: each flow's sweep capped at this (s; the line flow's probe comes before it)
FAST_DURATION_S = {"recipe": 400.0, "line": 30.0}


def end_to_end(root: Path, env: dict[str, str], log: Path, n_modules: int,
               preset: str = "paper", durations: dict[str, float] | None = None
               ) -> dict[str, object]:
    """Modules per station-hour and stations for DAY_MODULES a day, per flow (module docstring)."""
    from tecctl.errors import VERDICT_EXIT

    out: dict[str, object] = {"preset": preset, "modules": n_modules, "day_modules": DAY_MODULES}
    for flow, profile in FLOWS.items():
        if flow == "recipe" and preset != "paper":
            profile = ["--profile", "calibration-small"]
        if durations is not None:
            profile = [*profile, "--duration", f"{durations[flow]:g}"]
        rows = []
        for k in range(1, n_modules + 1):
            sn = f"SN{9000 + k:04d}"
            sweep, model = root / "e2e" / flow / sn, root / "e2e" / flow / f"{sn}-model"
            rc, sim_s, _ = run([*TECCTL, "excite", *profile, "--preset", preset, "--module", sn,
                                "--out", str(sweep), "--force", "--db", "none"], env, log)
            assert rc == 0, f"excite {flow} {sn} failed (see {log})"
            meta = json.loads((sweep / "meta.json").read_text())
            board_s = meta["n_samples"] * meta["sample_period_s"] + float(
                (meta.get("probe") or {}).get("duration_s", 0.0))
            rc, fit_wall, fit_cpu, stdout = run_cpu(
                [*TECCTL, "fit", str(sweep), "--out", str(model), "--force", "--threads", "1",
                 "--accept", "default", "--db", "none", "--json"], env, log)
            # 0/1, or the exit code of a verdict (a module not accepted: the verdicts column)
            assert rc in (0, 1, *VERDICT_EXIT.values()), f"fit {flow} {sn} crashed (see {log})"
            verdict = (json.loads(stdout).get("acceptance") or {}).get("verdict")
            rows.append({"serial": sn, "board_s": board_s, "fit_accept_cpu_s": fit_cpu,
                         "fit_accept_wall_s": fit_wall, "sim_s": sim_s, "verdict": verdict})
        board = sum(r["board_s"] for r in rows) / len(rows)
        # one core's time: the fit runs single-threaded (--threads 1) on the station's own core
        fit = sum(r["fit_accept_cpu_s"] for r in rows) / len(rows)
        per_hour = {"sequential": 3600.0 / (board + fit), "pipelined": 3600.0 / max(board, fit)}
        out[flow] = {"profile": profile[1], "rows": rows, "board_s_per_module": board,
                     "fit_accept_s_per_module": fit,
                     "fit_accept_wall_s_per_module": sum(r["fit_accept_wall_s"] for r in rows)
                     / len(rows), "modules_per_station_hour": per_hour,
                     "stations_10k_day": {k: math.ceil(DAY_MODULES / (24.0 * v))
                                          for k, v in per_hour.items()}}
        print(f"{flow}: board {board:.0f} s + fit/accept {fit:.1f} CPU s per module: "
              f"{per_hour['sequential']:.2f} modules/station-hour sequential "
              f"({out[flow]['stations_10k_day']['sequential']} stations for "  # type: ignore[index]
              f"{DAY_MODULES}/day), {per_hour['pipelined']:.2f} pipelined", flush=True)
    return out


def e2e_markdown(res: dict[str, object], load: float, fast: bool = False) -> str:
    cmd = ("python benchmarks/line_throughput.py --fast" if fast else
           f"python benchmarks/line_throughput.py --e2e-only --e2e-modules {res['modules']}")
    lines = ["# End-to-end line throughput: modules per station-hour (issue 20)", "",
             f"Generated by `{cmd}` ({os.cpu_count()} CPUs, 1-min load {load:.1f} when written). A "
             "station is one board; its time per module is the profile's real-time duration (the "
             "line flow's probe included) plus the CPU time of `tecctl fit --threads 1` (its "
             "defaults otherwise: arxk on 100 %, the grey-box search, the shipped acceptance "
             "spec) on one core of its own — the CPU time, not the wall time, because this "
             "machine was shared (the wall time is in the last column). Preset "
             f"`{res['preset']}`, {res['modules']} module(s) per flow.", "",
             "| flow | profile | board s/module | fit + acceptance CPU s/module | "
             "modules/station-hour (sequential / pipelined) | stations for 10,000/day "
             "(sequential / pipelined) | verdicts | fit wall s/module (shared machine) |",
             "|---|---|---|---|---|---|---|---|"]
    for flow in FLOWS:
        r = res[flow]
        assert isinstance(r, dict)
        ph, st = r["modules_per_station_hour"], r["stations_10k_day"]
        verdicts = ", ".join(str(x["verdict"]) for x in r["rows"])
        lines.append(f"| {flow} | `{r['profile']}` | {r['board_s_per_module']:.0f} | "
                     f"{r['fit_accept_s_per_module']:.1f} | {ph['sequential']:.2f} / "
                     f"{ph['pipelined']:.2f} | {st['sequential']} / {st['pipelined']} | "
                     f"{verdicts} | {r['fit_accept_wall_s_per_module']:.1f} |")
    line = res["line"]
    assert isinstance(line, dict)
    board = float(line["board_s_per_module"])
    lines += ["", "The issue's goal of <= 4 stations for 10,000 modules a day needs several "
              "modules per station at once (its item 4: benchmarks/station.py, reported in "
              "station.md; not measured here): one board per station "
              f"is bounded by the sweep itself (24 x 3600 / {board:.0f} s = "
              f"{24 * 3600 / board:.0f} modules a day at most for the line flow, "
              f"{math.ceil(DAY_MODULES / (24 * 3600 / board))} stations)."]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=Path("reports/line"))
    ap.add_argument("--modules", type=int, default=20)
    ap.add_argument("--bench", type=int, default=4, help="modules in the 1-vs-2-worker timing")
    ap.add_argument("--budget", default="3%")
    ap.add_argument("--model", default="pinn")
    ap.add_argument("--e2e-modules", type=int, default=3,
                    help="modules per flow in the end-to-end station throughput")
    ap.add_argument("--e2e-only", action="store_true", help="run the end-to-end part only")
    ap.add_argument("--e2e-report", type=Path, default=None,
                    help="default: benchmarks/reports/line_throughput.md (--fast: "
                         "OUT/line_throughput.md)")
    ap.add_argument("--fast", action="store_true",
                    help="the end-to-end part only, 1 module per flow, short sweeps (the test "
                         "suite's smoke run)")
    args = ap.parse_args()
    if args.fast:
        args.e2e_only, args.e2e_modules = True, 1
    if args.e2e_report is None:
        args.e2e_report = (args.out / "line_throughput.md" if args.fast else
                           Path(__file__).resolve().parent / "reports" / "line_throughput.md")
    root = args.out
    shutil.rmtree(root, ignore_errors=True)
    (root / "runs").mkdir(parents=True)
    log = root / "commands.log"
    env = {**os.environ, "TECCTL_STATION": "line-bench", "COLUMNS": "120"}
    if args.e2e_only:
        e2e = end_to_end(root, env, log, args.e2e_modules,
                         durations=FAST_DURATION_S if args.fast else None)
        (root / "results.json").write_text(json.dumps({"end_to_end": e2e}, indent=2) + "\n")
        args.e2e_report.parent.mkdir(parents=True, exist_ok=True)
        args.e2e_report.write_text(e2e_markdown(e2e, os.getloadavg()[0], args.fast))
        print(f"wrote {args.e2e_report}")
        return
    serials = [f"SN{k:04d}" for k in range(1, args.modules + 1)]
    res: dict[str, object] = {"cpus": os.cpu_count(), "budget": args.budget,
                              "model": args.model}

    t0 = time.perf_counter()
    for sn in serials:
        rc, _, _ = run([*TECCTL, "excite", "--profile", "calibration", "--module", sn, "--out",
                        str(root / "runs" / sn), "--lot", "LOT-A", "--db",
                        str(root / "sweeps.db")], env, log)
        assert rc == 0, f"excite {sn} failed (see {log})"
    res["sweep_s_per_module"] = (time.perf_counter() - t0) / len(serials)
    print(f"swept {len(serials)} modules, {res['sweep_s_per_module']:.1f} s each", flush=True)

    fit = [*TECCTL, "fit", "--budget", args.budget, "--model", args.model, "--json"]
    bench = [str(root / "runs" / sn) for sn in serials[:args.bench]]
    rates = {}
    for w in (1, 2):
        rc, dt, _ = run([*fit, *bench, "--workers", str(w), "--out", str(root / f"bench{w}"),
                         "--db", str(root / f"bench{w}.db")], env, log)
        assert rc in (0, 1), f"bench fit at {w} workers crashed (see {log})"
        rates[w] = 60.0 * len(bench) / dt
        res[f"bench_{w}_workers_s"] = dt
        print(f"{w} worker(s): {len(bench)} modules in {dt:.1f} s = {rates[w]:.2f} modules/min",
              flush=True)
    res["modules_per_min"] = rates
    res["ratio_2_to_1"] = rates[2] / rates[1]
    res["bench_identical"] = fingerprint(root / "bench1.db") == fingerprint(root / "bench2.db")
    need_per_min = DAY_MODULES / (24 * 60)
    res["line_need_modules_per_min"] = need_per_min
    res["workers_needed_10k_day"] = math.ceil(need_per_min / rates[1])
    res["machines_like_this_10k_day"] = math.ceil(need_per_min / rates[2])

    # the demo: every module in parallel, then on a Dask LocalCluster, each into its own record
    runs = [str(root / "runs" / sn) for sn in serials]
    db_w = root / "line.db"
    shutil.copy(root / "sweeps.db", db_w)  # the sweeps' records: fit checks their hashes
    rc, dt, out = run([*fit, *runs, "--workers", "2", "--out", str(root / "models"), "--db",
                       str(db_w), "--lot", "LOT-A"], env, log)
    res["demo_workers"] = {"rc": rc, "wall_s": dt, **{k: json.loads(out)[k] for k in (
        "modules", "fitted", "failed", "accepted", "rejected")}}
    print(f"demo --workers 2: {res['demo_workers']}", flush=True)

    from distributed import LocalCluster

    db_c = root / "line-cluster.db"
    shutil.copy(root / "sweeps.db", db_c)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster:
        rc, dt, out = run([*fit, *runs, "--cluster", cluster.scheduler_address, "--out",
                           str(root / "models-cluster"), "--db", str(db_c), "--lot", "LOT-A"],
                          env, log)
    res["demo_cluster"] = {"rc": rc, "wall_s": dt, **{k: json.loads(out)[k] for k in (
        "modules", "fitted", "failed", "accepted", "rejected")}}
    res["demo_identical"] = fingerprint(db_w) == fingerprint(db_c)
    print(f"demo --cluster: {res['demo_cluster']}, identical to --workers: "
          f"{res['demo_identical']}", flush=True)
    rc, _, listing = run([*TECCTL, "modules", "list", "--db", str(db_w)], env, log)
    (root / "modules-list.txt").write_text(listing)
    print(listing, flush=True)
    res["end_to_end"] = end_to_end(root, env, log, args.e2e_modules)
    (root / "results.json").write_text(json.dumps(res, indent=2) + "\n")
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
