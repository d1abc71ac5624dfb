"""Real-time I/O figures: a 100 Hz read()/set_current() loop against each board emulator.

For each of MeCom over loopback TCP, MeCom over a pty, ASCII over loopback TCP and CAN on a
python-can virtual bus, the emulator runs in a *separate process* (``tecctl emulate``; CAN must
share the process, the virtual bus does not cross processes) and the loop runs on
:class:`tecctl.clock.MonotonicClock`, as a controller would. Reported: achieved rate, cycle
jitter (|actual start - scheduled start|) p50/p99/max, and round-trip time per request.

    python benchmarks/realtime_io.py [--seconds 10] [--rate 100]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from typing import Any

import numpy as np

from tecctl.clock import MonotonicClock
from tecctl.driver import Limits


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
    args = ap.parse_args()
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
        "mecom-tcp": (lambda: emulate("mecom", "--tcp", "0"), MeComDriver, 3),
        "mecom-pty": (lambda: emulate("mecom", "--pty"), MeComDriver, 3),
        # ASCII: 2 queries per cycle (the set command has no reply)
        "ascii-tcp": (lambda: emulate("ascii", "--tcp", "0"), AsciiDriver, 2),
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


if __name__ == "__main__":
    main()
