"""The production line: modules fitted per minute at 1 and 2 workers, the 10,000-modules-a-day
projection, and the "done when" demo (20 simulated modules swept, fitted on 3 % in parallel and
on a Dask LocalCluster, every result recorded with its verdict, `tecctl modules list`).

    python benchmarks/line_throughput.py --out reports/line [--modules 20] [--bench 4]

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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=Path("reports/line"))
    ap.add_argument("--modules", type=int, default=20)
    ap.add_argument("--bench", type=int, default=4, help="modules in the 1-vs-2-worker timing")
    ap.add_argument("--budget", default="3%")
    ap.add_argument("--model", default="pinn")
    args = ap.parse_args()
    root = args.out
    shutil.rmtree(root, ignore_errors=True)
    (root / "runs").mkdir(parents=True)
    log = root / "commands.log"
    env = {**os.environ, "TECCTL_STATION": "line-bench", "COLUMNS": "120"}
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
    (root / "results.json").write_text(json.dumps(res, indent=2) + "\n")
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
