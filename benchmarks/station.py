"""One station sweeping several modules at once (issue 20 item 4): modules per station-hour end to
end (sweep + fit + acceptance) and the stations 10,000 modules a day need; writes its whole report
(``benchmarks/reports/station.md``) and ``results.json``.

    nice -n 10 python benchmarks/station.py [--modules 8] [--per-bus 3] [--out /tmp/station]
    nice -n 10 python benchmarks/station.py --fast --out /tmp/station-fast   # OUT/station.md

``--fast`` (the test suite's smoke run): 2 modules on one line, no one-module baseline, the
designed sweep capped at :data:`FAST_SWEEP_S` (``tecctl excite --duration``; the probe stays), the
report to ``OUT/station.md`` unless ``--report`` says otherwise.

The station: this machine's cores and N emulated MeCom boards in real time, ``--per-bus`` of them
at their own addresses on each emulated RS-485 line (``tecctl emulate mecom --pty --address
1,2,3``, 57600 baud, every transaction paced at 10 bits a byte plus the board's 1 ms), one
emulator process per line. One ``tecctl excite --driver mecom --port P1 --address 1,2,3 --port
P2 ... --module SN1,...,SNn --profile line`` sweeps them all (each module's commissioning check,
its probe, its designed 120 s sweep), then ``tecctl fit LOG --threads 1 --accept default`` per
module (two at a time: the station's two cores). A module counts when its sweep completed with no
late row (``fit`` refuses a log with one), its fit ran and acceptance passed.

Station time per batch of N: sequential, the sweep's wall time plus the fits' CPU time over the
cores; pipelined, the larger of the sweep's wall time and all the CPU the batch needs (the fits'
and the excite process's own) over the cores, as the next batch sweeps while this one fits. CPU
times, not wall times, because other sessions share this machine (the wall times are reported).
"""

from __future__ import annotations

import argparse
import contextlib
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
CORES = 2
REPORT = Path(__file__).resolve().parent / "reports" / "station.md"
#: the figures of benchmarks/reports/line_throughput.md (one module per station) it is set beside
LINE_THROUGHPUT = Path(__file__).resolve().parent / "reports" / "line_throughput.md"
#: --fast: the designed sweep's length (s; the shortest whose log ``fit`` trains on)
FAST_SWEEP_S = 30.0


def start_line(serials: list[str], baud: int) -> tuple[subprocess.Popen[str], str]:
    addresses = ",".join(str(k + 1) for k in range(len(serials)))
    # the boards are hardware, not the station's load: their emulators run at the default
    # priority (this script and the station's processes at nice 10, as run)
    p = subprocess.Popen([*TECCTL, "emulate", "mecom", "--pty", "--address", addresses,
                          "--module", ",".join(serials), "--baud", str(baud)],
                         stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                         preexec_fn=_default_priority)
    assert p.stdout is not None
    where = p.stdout.readline().strip()
    assert where.startswith("/dev/"), f"emulator did not start: {where!r}"
    return p, where


#: the station's modules are SN9201..: serials no development looked at (SN9101 was the module the
#: board-timing work of the identification was developed on; SN9100-SN9108 the earlier report's)
SERIAL_BASE = 9200
BASELINE_SERIAL = f"SN{SERIAL_BASE:04d}"


def single_baseline(root: Path, env: dict[str, str], baud: int) -> dict[str, object]:
    """The same sweep of one module alone on its own line, just before the station's (the
    in-process baseline of how late this machine's load makes a reading)."""
    em, where = start_line([BASELINE_SERIAL], baud)
    try:
        t0 = time.perf_counter()
        p = subprocess.run([*TECCTL, "excite", "--driver", "mecom", "--port", where, "--address",
                            "1", "--module", BASELINE_SERIAL, "--profile", "line", "--out",
                            str(root / "single"), "--db", "none", "--json"], env=env,
                           capture_output=True, text=True)
        wall = time.perf_counter() - t0
    finally:
        em.terminate()
        em.wait(10)
    assert p.returncode == 0, p.stderr
    print(f"baseline: one module alone, {wall:.1f} s", flush=True)
    return {"wall_s": wall, **late_stats(root / "single"), "load": list(os.getloadavg())}


def _default_priority() -> None:
    # not allowed to raise it back: the emulators stay at nice 10
    with contextlib.suppress(PermissionError):
        os.setpriority(os.PRIO_PROCESS, 0, 0)


def wait_cpu(p: subprocess.Popen[str]) -> float:
    """Wait for ``p``; its CPU seconds (user + sys)."""
    _, status, ru = os.wait4(p.pid, 0)
    p.returncode = os.waitstatus_to_exitcode(status)
    return ru.ru_utime + ru.ru_stime


def late_stats(log: Path) -> dict[str, float]:
    from tecctl.log import load_log

    lg = load_log(log, allow_incomplete=True)
    d = lg.data
    lateness = d["t_meas_s"] - d["t_s"]
    return {"samples": int(lg.n_samples), "late_samples": int(lg.meta.get("late_samples", 0)),
            "late_fraction": float(lg.meta.get("late_samples", 0)) / max(1, lg.n_samples),
            "lateness_p99_ms": 1e3 * float(sorted(lateness)[int(0.99 * (len(lateness) - 1))]),
            "lateness_max_ms": 1e3 * float(max(lateness)),
            "tolerance_ms": 1e3 * float(lg.meta["late_tolerance_s"]),
            "complete": bool(lg.meta.get("complete"))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--modules", type=int, default=8)
    ap.add_argument("--per-bus", type=int, default=3)
    ap.add_argument("--baud", type=int, default=57600)
    ap.add_argument("--out", type=Path, default=Path("/tmp/tecctl-station"))
    ap.add_argument("--report", type=Path, default=None,
                    help="default: benchmarks/reports/station.md (--fast: OUT/station.md)")
    ap.add_argument("--no-baseline", dest="baseline", action="store_false",
                    help="skip the one-module-alone sweep before the station's")
    ap.add_argument("--render", type=Path, default=None,
                    help="only write the report again from this run's results.json")
    ap.add_argument("--fast", action="store_true",
                    help=f"2 modules on one line, no baseline, {FAST_SWEEP_S:g} s sweeps "
                         "(the test suite's smoke run)")
    args = ap.parse_args()
    if args.fast:
        # two: one module alone takes excite's single-module path, not the station's
        args.modules, args.per_bus, args.baseline = 2, 2, False
    if args.report is None:
        args.report = args.out / "station.md" if args.fast else REPORT
    if args.render is not None:  # the report of a run again, from its results.json
        res = json.loads(args.render.read_text())
        res["projection"] = projection(res)
        args.report.write_text(markdown(res))
        print(f"wrote {args.report}")
        return
    root = args.out
    shutil.rmtree(root, ignore_errors=True)
    root.mkdir(parents=True)
    serials = [f"SN{SERIAL_BASE + k:04d}" for k in range(1, args.modules + 1)]
    buses = [serials[i:i + args.per_bus] for i in range(0, len(serials), args.per_bus)]
    env = {**os.environ, "COLUMNS": "120"}
    load_before = os.getloadavg()
    baseline = single_baseline(root, env, args.baud) if args.baseline else None
    emulators = [start_line(b, args.baud) for b in buses]
    try:
        cmd = [*TECCTL, "excite", "--driver", "mecom"]
        for (_, where), b in zip(emulators, buses, strict=True):
            cmd += ["--port", where, "--address", ",".join(str(k + 1) for k in range(len(b)))]
        cmd += ["--module", ",".join(serials), "--profile", "line", "--out", str(root / "runs"),
                "--db", "none", "--json", *(["--duration", f"{FAST_SWEEP_S:g}"] if args.fast
                                            else [])]
        t0 = time.perf_counter()
        p = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True)
        excite_cpu = wait_cpu(p)
        sweep_wall = time.perf_counter() - t0
        assert p.stdout is not None and p.stderr is not None
        stdout, stderr = p.stdout.read(), p.stderr.read()
        (root / "excite.out").write_text(stdout + stderr)
        load_sweep = os.getloadavg()
    finally:
        for em, _ in emulators:
            em.terminate()
            em.wait(10)
    station = json.loads(stdout)
    print(f"excite: rc {p.returncode}, {sweep_wall:.1f} s wall, {excite_cpu:.1f} CPU s",
          flush=True)
    rows = {m["module"]: {"sweep_complete": m["complete"], "error": m["error"],
                          **late_stats(root / "runs" / m["module"])}
            for m in station["modules"] if m["log"] is not None}
    # the fits, two at a time (the station's cores); each one's CPU from its own rusage
    queue = [sn for sn in serials if sn in rows and rows[sn]["complete"]
             and rows[sn]["late_samples"] == 0]
    if baseline is not None and baseline["late_samples"] == 0:
        # the baseline module is fitted too (not counted in the station's figures): whether
        # its verdict is the station modules' tells a station effect from a board-link one
        rows[BASELINE_SERIAL] = {"baseline": True, **baseline}
        queue.append(BASELINE_SERIAL)
    running: dict[int, tuple[str, float]] = {}
    t_fit = time.perf_counter()
    while queue or running:
        while queue and len(running) < CORES:
            sn = queue.pop(0)
            with (root / f"fit-{sn}.json").open("w") as fo, \
                    (root / f"fit-{sn}.err").open("w") as fe:
                log_dir = root / "single" if sn == BASELINE_SERIAL else root / "runs" / sn
                fp = subprocess.Popen([*TECCTL, "fit", str(log_dir), "--out",
                                       str(root / "models" / sn), "--threads", "1", "--accept",
                                       "default", "--db", "none", "--json"], env=env,
                                      stdout=fo, stderr=fe)
            running[fp.pid] = (sn, time.perf_counter())
        pid, status, ru = os.wait4(-1, 0)
        sn, started = running.pop(pid)
        rows[sn]["fit_rc"] = os.waitstatus_to_exitcode(status)
        rows[sn]["fit_wall_s"] = time.perf_counter() - started
        rows[sn]["fit_accept_cpu_s"] = ru.ru_utime + ru.ru_stime
        try:
            out = json.loads((root / f"fit-{sn}.json").read_text())
            rows[sn]["verdict"] = (out.get("acceptance") or {}).get("verdict")
        except json.JSONDecodeError:
            rows[sn]["verdict"] = None
            lines = (root / f"fit-{sn}.err").read_text().strip().splitlines()
            rows[sn]["fit_error"] = lines[-1] if lines else ""
    fits_wall = time.perf_counter() - t_fit
    base_row = rows.pop(BASELINE_SERIAL, None)
    if baseline is not None and base_row is not None:
        baseline = {**baseline, **{k: base_row[k] for k in ("verdict", "fit_accept_cpu_s")
                                   if k in base_row}}
    res = summarize(args, serials, station, rows, sweep_wall, excite_cpu, fits_wall,
                    load_before, load_sweep, os.getloadavg())
    res["baseline_single_module"] = baseline
    res["command"] = "nice -n 10 python benchmarks/station.py" + (
        " --fast" if args.fast else f" --modules {args.modules} --per-bus {args.per_bus}")
    (root / "results.json").write_text(json.dumps(res, indent=2) + "\n")
    args.report.write_text(markdown(res))
    print(json.dumps({k: v for k, v in res.items() if k != "rows"}, indent=2, default=str))
    print(f"wrote {args.report}")


def summarize(args: argparse.Namespace, serials: list[str], station: dict, rows: dict,
              sweep_wall: float, excite_cpu: float, fits_wall: float, load_before: tuple,
              load_sweep: tuple, load_after: tuple) -> dict:
    passed = [sn for sn, r in rows.items() if r.get("verdict") == "pass"]
    fit_cpu = sum(r.get("fit_accept_cpu_s", 0.0) for r in rows.values())
    sequential = sweep_wall + fit_cpu / CORES
    pipelined = max(sweep_wall, (fit_cpu + excite_cpu) / CORES)
    per_hour = {"sequential": 3600.0 * len(passed) / sequential,
                "pipelined": 3600.0 * len(passed) / pipelined}
    late = [r["late_fraction"] for r in rows.values()]
    res = {
        "modules": len(serials), "per_bus": args.per_bus, "baud": args.baud,
        "buses": station["buses"], "period_s": station["period_s"],
        "sweeps_complete": sum(1 for r in rows.values() if r["complete"]),
        "modules_with_late_rows": sum(1 for r in rows.values() if r["late_samples"] > 0),
        "late_fraction_max": max(late) if late else None,
        "lateness_max_ms": max((r["lateness_max_ms"] for r in rows.values()), default=None),
        "lateness_p99_max_ms": max((r["lateness_p99_ms"] for r in rows.values()), default=None),
        "passed": len(passed), "sweep_wall_s": sweep_wall, "excite_cpu_s": excite_cpu,
        "fit_accept_cpu_s_total": fit_cpu, "fits_wall_s": fits_wall,
        "batch_s": {"sequential": sequential, "pipelined": pipelined},
        "modules_per_station_hour": per_hour,
        "stations_10k_day": {k: (math.ceil(DAY_MODULES / (24.0 * v)) if v > 0 else None)
                             for k, v in per_hour.items()},
        "cpus": os.cpu_count(), "load_before": list(load_before),
        "load_during_sweep": list(load_sweep), "load_after": list(load_after), "rows": rows}
    res["projection"] = projection(res)
    return res


def projection(res: dict) -> dict | None:
    """The same batch if every complete sweep were fitted and accepted, each fit costing the
    mean CPU measured on the modules fitted here: what a station whose readings are never late
    (a host of its own) would do. None when no module was fitted."""
    fitted = [r["fit_accept_cpu_s"] for r in res["rows"].values() if "fit_accept_cpu_s" in r]
    if not fitted:
        return None
    n = res["sweeps_complete"]
    fit = n * sum(fitted) / len(fitted)
    batch = {"sequential": res["sweep_wall_s"] + fit / CORES,
             "pipelined": max(res["sweep_wall_s"], (fit + res["excite_cpu_s"]) / CORES)}
    per_hour = {k: 3600.0 * n / v for k, v in batch.items()}
    return {"modules": n, "fit_accept_cpu_s_per_module": sum(fitted) / len(fitted),
            "fitted_for_the_mean": len(fitted), "batch_s": batch,
            "modules_per_station_hour": per_hour,
            "stations_10k_day": {k: math.ceil(DAY_MODULES / (24.0 * v))
                                 for k, v in per_hour.items()}}


def _old_figures() -> str:
    """The one-module-per-station line of line_throughput.md (its `line` row), quoted."""
    if not LINE_THROUGHPUT.is_file():
        return "(benchmarks/reports/line_throughput.md not found)"
    row = next((ln for ln in LINE_THROUGHPUT.read_text().splitlines()
                if ln.startswith("| line |")), None)
    return row or "(no line row in line_throughput.md)"


def _projection_lines(pr: dict | None) -> list[str]:
    if pr is None:
        return []
    ph, st, b = pr["modules_per_station_hour"], pr["stations_10k_day"], pr["batch_s"]
    return [
        f"Had all {pr['modules']} complete sweeps been fitted and accepted (no late row, every "
        f"verdict pass: a projection, not measured; each fit at the "
        f"{pr['fit_accept_cpu_s_per_module']:.1f} CPU s measured here, the mean of "
        f"{pr['fitted_for_the_mean']} fitted): a batch takes "
        f"{b['sequential']:.1f} / {b['pipelined']:.1f} s sequential / pipelined, "
        f"{ph['sequential']:.1f} / {ph['pipelined']:.1f} modules per station-hour, "
        f"{st['sequential']} / {st['pipelined']} stations for 10,000 modules a day.", ""]


def markdown(res: dict) -> str:
    ph, st, b = res["modules_per_station_hour"], res["stations_10k_day"], res["batch_s"]
    buses = "; ".join(f"{x['bus']}: {len(x['modules'])} modules, {x['cycle_cost_ms']:.1f} of "
                      f"{x['budget_ms']:.0f} ms" for x in res["buses"])
    # a results.json from before the command was kept: the form its run had
    command = res.get("command") or (f"nice -n 10 python benchmarks/station.py --modules "
                                     f"{res['modules']} --per-bus {res['per_bus']}")
    lines = [
        "# One station, several modules at once (issue 20 item 4)", "",
        f"Generated by `{command}` ({res['cpus']} CPUs shared with other sessions; 1-min load "
        f"{res['load_before'][0]:.1f} before, {res['load_during_sweep'][0]:.1f} at the end of "
        f"the sweep, {res['load_after'][0]:.1f} after the fits). {res['modules']} emulated MeCom "
        f"boards in real time on {len(res['buses'])} emulated RS-485 lines at {res['baud']} baud "
        f"(each transaction paced at 10 bits a byte plus 1 ms), {res['per_bus']} addresses a "
        "line, one emulator process a line at the default priority (the boards are hardware, "
        "not the station's load; the station's processes at nice 10); one `tecctl excite "
        "--profile line` process sweeps them all (commissioning check, "
        "probe, designed sweep), then `tecctl fit --threads 1 --accept default` per module, two "
        "at a time. A module counts when its sweep completed without a late row (fit refuses "
        "one), and acceptance passed.", "",
        f"Buses (summed cycle cost of their modules, of the link's 80 % share of the "
        f"{1e3 * res['period_s']:g} ms period): {buses}.", "",
        "| figure | value |", "|---|---|",
        f"| modules swept concurrently | {res['modules']} ({res['sweeps_complete']} complete) |",
        f"| modules with a late row | {res['modules_with_late_rows']} |",
        f"| late samples, worst module | {100 * (res['late_fraction_max'] or 0):.2f} % "
        "(limits: a sweep ends at 2 %, a control run's overruns <= 1 %) |",
        f"| lateness of a reading after its schedule: worst p99 / max | "
        f"{res['lateness_p99_max_ms']:.1f} / {res['lateness_max_ms']:.1f} ms (late above 20 ms) |",
        f"| accepted (fit + acceptance pass) | {res['passed']} of {res['modules']} |",
        f"| sweep wall time for the batch | {res['sweep_wall_s']:.1f} s |",
        f"| excite process CPU | {res['excite_cpu_s']:.1f} s |",
        f"| fit + acceptance CPU, whole batch | {res['fit_accept_cpu_s_total']:.1f} s "
        f"(wall {res['fits_wall_s']:.1f} s, two at a time, shared machine) |",
        f"| batch time sequential / pipelined | {b['sequential']:.1f} / {b['pipelined']:.1f} s |",
        f"| modules per station-hour sequential / pipelined | {ph['sequential']:.1f} / "
        f"{ph['pipelined']:.1f} |",
        f"| stations for 10,000 modules a day sequential / pipelined | {st['sequential']} / "
        f"{st['pipelined']} |", "",
        *_projection_lines(res.get("projection")),
        *([f"The same sweep of one module alone on one line just before (the baseline of "
           f"this machine's lateness, 1-min load {res['baseline_single_module']['load'][0]:.1f} "
           f"after it): {res['baseline_single_module']['late_samples']} late of "
           f"{res['baseline_single_module']['samples']}, lateness p99 / max "
           f"{res['baseline_single_module']['lateness_p99_ms']:.1f} / "
           f"{res['baseline_single_module']['lateness_max_ms']:.1f} ms; its fit + acceptance "
           f"verdict {res['baseline_single_module'].get('verdict')} "
           f"({res['baseline_single_module'].get('fit_accept_cpu_s', float('nan')):.1f} CPU s).",
           ""]
          if res.get("baseline_single_module") else []),
        "One module per station, from `benchmarks/reports/line_throughput.md` (columns: flow, "
        "profile, board s/module, fit + acceptance CPU s/module, modules/station-hour "
        "sequential / pipelined, stations for 10,000/day sequential / pipelined, verdicts, fit "
        "wall s):", "", _old_figures(), "",
        "Per module:", "",
        "| module | sweep complete | late samples | lateness p99 / max ms | fit + acceptance "
        "CPU s | verdict |", "|---|---|---|---|---|---|"]
    for sn, r in res["rows"].items():
        lines.append(f"| {sn} | {r['complete']} | {r['late_samples']} of {r['samples']} | "
                     f"{r['lateness_p99_ms']:.1f} / {r['lateness_max_ms']:.1f} | "
                     f"{r.get('fit_accept_cpu_s', float('nan')):.1f} | {r.get('verdict')} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
