"""Per-cycle compute of the controllers, estimator-fed ones included, in the closed loop on sim.

    python benchmarks/control_latency.py --model DIR [--scenarios step,tracking,disturbance]
        [--controllers pid,pinn+pid,ukf+ff+pid,ekf+ff+pid] [--module SN0001] [--repeat 1]

DIR is a `tecctl fit` output with a PINN and its grey-box entry. For every scenario and
controller, runs the scenario on the paper-preset simulator (virtual clock) and reports the
distribution of ``controller.update`` times that the loop records (LoopResult.compute_s:
estimator step + feedforward inversion + PID + blend, no I/O), median and p99 in ms, plus the
scenario's metrics and, for estimator-fed controllers, the Tm / Th estimation RMSE (mK).
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np

from tecctl.control.build import build_controller
from tecctl.control.loop import run_closed_loop
from tecctl.control.registry import requirements
from tecctl.control.resources import load_model_resources
from tecctl.control.scenarios import load_scenario
from tecctl_drivers.sim import SimDriver

COLS = ("ss_error_mk", "settling_s", "settling_2pct_s", "rmse_mk", "stability_mk",
        "overshoot_mk", "peak_dev_mk", "recovery_s", "tm_est_rmse_mk", "th_est_rmse_mk")


def _f(v: object) -> str:
    if isinstance(v, float):
        return "n/a" if math.isnan(v) else f"{v:.2f}"
    return "" if v is None else str(v)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", required=True, type=Path)
    ap.add_argument("--scenarios", default="step,tracking,disturbance")
    ap.add_argument("--controllers", default="pid,pinn+pid,ukf+ff+pid,ekf+ff+pid")
    ap.add_argument("--module", default="SN0001")
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    names = args.controllers.split(",")
    # each controller's own noise defaults
    resources = load_model_resources(requirements(names), args.model)
    all_comp: dict[str, list[np.ndarray]] = {n: [] for n in names}
    print(f"| scenario | controller | {' | '.join(COLS)} | compute p50 (ms) | p99 (ms) | wall (s) |")
    print("|" + "---|" * (len(COLS) + 5))
    for sc_name in args.scenarios.split(","):
        sc = load_scenario(sc_name)
        for name in names:
            ctrl = build_controller(name, resources)
            drv = SimDriver(preset=args.preset, module=args.module, seed=args.seed)
            t0 = time.perf_counter()
            with drv:
                res = run_closed_loop(drv, ctrl, sc)
            wall = time.perf_counter() - t0
            all_comp[name].append(res.compute_s)
            tm = res.timing()
            cells = " | ".join(_f(res.metrics.get(k)) for k in COLS)
            print(f"| {sc_name} | {name} | {cells} | {tm['compute_p50_ms']:.3f} | "
                  f"{tm['compute_p99_ms']:.3f} | {wall:.1f} |", flush=True)
    print("\nper-cycle compute over all scenarios (ms): controller, median, p99")
    for name, parts in all_comp.items():
        c = 1e3 * np.concatenate(parts)
        print(f"  {name:12s} {np.median(c):.3f}  {np.percentile(c, 99):.3f}  ({len(c)} cycles)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
