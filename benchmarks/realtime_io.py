"""Real-time I/O figures: a 100 Hz read()/set_current() loop against each board emulator.

For each of MeCom over loopback TCP, MeCom over a pty, ASCII over loopback TCP and CAN on a
python-can virtual bus, the emulator runs in a *separate process* (``tecctl emulate``; CAN must
share the process, the virtual bus does not cross processes) and the loop runs on
:class:`tecctl.clock.MonotonicClock`, as a controller would. Reported: achieved rate, cycle
jitter (|actual start - scheduled start|) p50/p99/max, and round-trip time per request. These
emulators carry bytes instantly (``--baud 0``): the figures are the host's and the transport's.

``mecom-pty-57600-control`` is the real wire's case: ``tecctl control -c pid`` over a MeCom pty
whose emulator paces replies as a 57,600-baud line with a 1 ms board latency would. It reports
the period ``control`` chose (``--period auto``; the actual current read back every Nth cycle
where that lets a faster period fit), overruns (%) and the jitter p99 against half
that period, beside the host's floor (the empty loop at the same period, in the same run); the
section is written to ``benchmarks/reports/realtime_io.md``.

    python benchmarks/realtime_io.py [--seconds 10] [--rate 100] [--only NAME ...]
    python benchmarks/realtime_io.py --fast --report /tmp/realtime_io.md   # every case, 1 s each

``--fast`` (the test suite's): every case for :data:`FAST_SECONDS` instead of ``--seconds``, the
report to ``--report`` (default: the committed ``benchmarks/reports/realtime_io.md``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from tecctl.clock import MonotonicClock
from tecctl.driver import Limits

REPORT = Path(__file__).resolve().parent / "reports" / "realtime_io.md"
#: --fast: each loop's length (s)
FAST_SECONDS = 1.0


def loop(driver: Any, seconds: float, rate: float, requests_per_cycle: int) -> dict[str, Any]:
    clock = MonotonicClock()
    driver.clock = clock
    period = 1.0 / rate
    n = int(seconds * rate)
    starts = np.empty(n)
    busy = np.empty(n)
    with driver:
        driver.enable_output()
        t0 = clock.now() + 0.05
        for k in range(n):
            clock.sleep_until(t0 + k * period)
            a = clock.now()
            s = driver.read()
            driver.set_current(0.3 * np.sin(2 * np.pi * 0.2 * k * period))
            b = clock.now()
            starts[k], busy[k] = a, b - a
        t_end = clock.now()
    jitter = np.abs(starts - (t0 + np.arange(n) * period)) * 1e3
    return {
        "cycles": n, "achieved_hz": round((n - 1) / (starts[-1] - starts[0]), 2),
        "jitter_ms_p50": round(float(np.percentile(jitter, 50)), 3),
        "jitter_ms_p99": round(float(np.percentile(jitter, 99)), 3),
        "jitter_ms_max": round(float(jitter.max()), 3),
        "cycle_io_ms_p50": round(float(np.percentile(busy, 50)) * 1e3, 3),
        "cycle_io_ms_p99": round(float(np.percentile(busy, 99)) * 1e3, 3),
        "rtt_ms_per_request_p50": round(float(np.percentile(busy, 50)) * 1e3
                                        / requests_per_cycle, 3),
        "overruns": int(np.sum(busy > period)),
        "last_tc": round(s.tc, 3), "wall_s": round(t_end - t0, 2),
    }


def emulate(board: str, *args: str) -> tuple[subprocess.Popen[str], str]:
    proc = subprocess.Popen([sys.executable, "-m", "tecctl", "emulate", board, *args],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    assert proc.stdout is not None
    return proc, proc.stdout.readline().strip()


def bare_loop(seconds: float, rate: float) -> dict[str, Any]:
    """The fixed-rate loop on MonotonicClock with nothing in it: the jitter floor of the host."""
    clock = MonotonicClock()
    period = 1.0 / rate
    n = int(seconds * rate)
    jit = np.empty(n)
    t0 = clock.now() + 0.05
    for k in range(n):
        clock.sleep_until(t0 + k * period)
        jit[k] = clock.now() - (t0 + k * period)
    return {"cycles": n, "jitter_ms_p50": round(1e3 * float(np.percentile(jit, 50)), 3),
            "jitter_ms_p99": round(1e3 * float(np.percentile(jit, 99)), 3),
            "jitter_ms_max": round(1e3 * float(jit.max()), 3)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument("--only", nargs="*", default=None)
    ap.add_argument("--fast", action="store_true",
                    help=f"every case for {FAST_SECONDS:g} s (the test suite's smoke run)")
    ap.add_argument("--report", type=Path, default=REPORT,
                    help="where the report goes (default: benchmarks/reports/realtime_io.md)")
    args = ap.parse_args()
    if args.fast:
        args.seconds = FAST_SECONDS
    from tecctl_drivers.ascii import AsciiDriver
    from tecctl_drivers.can_driver import CanDriver
    from tecctl_drivers.mecom import MeComDriver

    limits = Limits(current_a=1.0)
    results: dict[str, Any] = {}
    # Baseline in the same run: the same clock loop doing no I/O at all. On a virtual machine
    # whose vCPUs the hypervisor preempts, this is the floor no driver can beat.
    results["bare-loop"] = bare_loop(args.seconds, args.rate)
    print("bare-loop", json.dumps(results["bare-loop"]), flush=True)
    cases = {
        # MeCom: 2 reads (1000, 1020) + 1 write (50001) per cycle, each a request/reply
        "mecom-tcp": (lambda: emulate("mecom", "--tcp", "0", "--baud", "0"), MeComDriver, 3),
        "mecom-pty": (lambda: emulate("mecom", "--pty", "--baud", "0"), MeComDriver, 3),
        # ASCII: 2 queries per cycle (the set command has no reply)
        "ascii-tcp": (lambda: emulate("ascii", "--tcp", "0", "--baud", "0"), AsciiDriver, 2),
    }
    for name, (start, cls, per_cycle) in cases.items():
        if args.only and name not in args.only:
            continue
        proc, where = start()
        try:
            time.sleep(0.3)
            results[name] = loop(cls(port=where, limits=limits, timeout=0.2), args.seconds,
                                 args.rate, per_cycle)
        finally:
            proc.terminate()
            proc.wait(5)
        print(name, json.dumps(results[name]), flush=True)
    if not args.only or "can-virtual" in args.only:
        from tecctl.commands.emulate import make_emulator

        emu = make_emulator("can", interface="virtual", channel="tecctl-bench")
        try:
            # CAN: one command frame out, the newest 100 Hz status frame in (no round trip)
            results["can-virtual"] = loop(CanDriver(interface="virtual", channel="tecctl-bench",
                                                    limits=limits, timeout=0.2),
                                          args.seconds, args.rate, 1)
        finally:
            emu["stop"]()
        print("can-virtual", json.dumps(results["can-virtual"]), flush=True)
    if not args.only or "mecom-pty-57600-control" in args.only:
        results["mecom-pty-57600-control"] = control_at_57600(args.seconds)
        print("mecom-pty-57600-control", json.dumps(results["mecom-pty-57600-control"]),
              flush=True)
        write_report(results["mecom-pty-57600-control"], args.report,
                     "python benchmarks/realtime_io.py"
                     + "".join(f" {a}" for a in sys.argv[1:]))


def control_at_57600(seconds: float) -> dict[str, Any]:
    """``tecctl control -c pid`` (``--period auto``) over a 57,600-baud MeCom pty emulator in its
    own process, and in the same run the host's floor at the chosen period and, for reference,
    the same control at 50 ms (the period a cycle reading the current every time needs)."""
    summary = _control_over_pty(seconds, [])
    row = summary["controllers"]["pid"]
    period = float(summary["period_s"])
    floor = bare_loop(seconds, 1.0 / period)
    ref = _control_over_pty(seconds, ["--period", "0.05"])["controllers"]["pid"]
    return {"period_ms": 1e3 * period, "period_reason": summary["period_reason"],
            "link_cycle_cost_ms": round(summary["link_cycle_cost_ms"], 2),
            "current_readback_every": int(summary["current_readback_every"]),
            "cycles": round(seconds / period), "overrun_pct": round(row["overrun_pct"], 2),
            "jitter_ms_p50": round(row["jitter_p50_ms"], 3),
            "jitter_ms_p99": round(row["jitter_p99_ms"], 3),
            "jitter_p99_over_period": round(row["jitter_p99_ms"] / (1e3 * period), 4),
            "host_floor_jitter_ms_p99": floor["jitter_ms_p99"],
            "at_50ms_overrun_pct": round(ref["overrun_pct"], 2),
            "at_50ms_jitter_ms_p99": round(ref["jitter_p99_ms"], 3),
            "load_avg_1min": round(os.getloadavg()[0], 2), "cpu_count": os.cpu_count(),
            "timing_warnings": row["timing_warnings"]}


def _control_over_pty(seconds: float, extra: list[str]) -> dict[str, Any]:
    """One ``control -c pid`` run's ``--json`` summary over a fresh 57,600-baud pty emulator."""
    proc, where = emulate("mecom", "--pty", "--baud", "57600", "--latency-ms", "1")
    try:
        time.sleep(0.3)
        with tempfile.TemporaryDirectory() as tmp:
            scen = Path(tmp) / "step.toml"
            scen.write_text(f'name = "rt-step"\ndescription = "realtime_io"\n'
                            f'duration = {seconds}\ninitial_tc = 25.7\n'
                            f'setpoints = [[0.0, 25.7], [{seconds / 4:g}, 26.0]]\n')
            run = subprocess.run([sys.executable, "-m", "tecctl", "control", "-c", "pid",
                                  "--driver", "mecom", "--port", where, "--no-check",
                                  "--preroll", "0", "-s", str(scen), "--json", *extra],
                                 capture_output=True, text=True, timeout=seconds + 60)
    finally:
        proc.terminate()
        proc.wait(5)
    if run.returncode != 0:
        raise SystemExit(f"control failed: {run.stderr.strip()}")
    summary: dict[str, Any] = json.loads(run.stdout)
    return summary


def write_report(r: dict[str, Any], path: Path, command: str) -> None:
    """The report (whole file) at ``path``; ``command``: the invocation, as run."""
    ok = r["overrun_pct"] <= 1.0 and r["jitter_p99_over_period"] <= 0.5
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(
        "# A control loop over a 57,600-baud MeCom link\n\n"
        f"Written by `{command}`: "
        "`tecctl control -c pid --period auto` over a MeCom pty emulator (its own process) "
        "that paces each reply as a 57,600-baud 8N1 line plus 1 ms board latency would; the "
        "host floor is the empty loop at the same period, in the same run.\n\n"
        "| quantity | value |\n|---|---|\n"
        f"| period chosen | {r['period_ms']:g} ms ({r['period_reason']}) |\n"
        f"| link cost of a cycle | {r['link_cycle_cost_ms']} ms (3 transactions; 2 on a cycle "
        f"that skips the current readback) |\n"
        f"| current readback | every {r['current_readback_every']} cycles "
        f"(the others report the commanded current, marked) |\n"
        f"| cycles | {r['cycles']} |\n"
        f"| overruns | {r['overrun_pct']} % (goal <= 1 %) |\n"
        f"| jitter p50 / p99 | {r['jitter_ms_p50']} / {r['jitter_ms_p99']} ms |\n"
        f"| jitter p99 / period | {r['jitter_p99_over_period']} (goal <= 0.5) |\n"
        f"| host floor jitter p99 | {r['host_floor_jitter_ms_p99']} ms |\n"
        f"| same run at 50 ms (the current read every cycle): overruns / jitter p99 | "
        f"{r['at_50ms_overrun_pct']} % / {r['at_50ms_jitter_ms_p99']} ms |\n"
        f"| host load average (1 min) / cores | {r['load_avg_1min']} / {r['cpu_count']} |\n"
        f"| warnings | {'; '.join(r['timing_warnings']) or 'none'} |\n\n"
        f"Goals {'met' if ok else 'NOT met'} on this run.\n")


if __name__ == "__main__":
    main()
