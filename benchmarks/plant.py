"""Plant and sweep throughput, beside the targets of the foundation issue.

    python benchmarks/plant.py [--quick]

1. one module (ThreeNodePlant) stepped at 10 ms: simulated seconds per wall second
   (target ≥ 1,000× real time);
2. 100 modules at once (PlantBatch) at 10 ms: module-seconds per wall second (target ≥ 20,000);
3. the grey-box fit's free run (:func:`tecctl.plant.freerun.simulate_batch`: a finite-difference
   Jacobian's 11 parameter sets x 3 runs x 300 samples of 0.1 s, 2 RK4 substeps) against the
   elementwise stepper it used before, in the same process (the ratio is the figure);
4. the full 80-run ``calibration`` sweep on ``sim``, end to end through the CLI in a subprocess
   (target < 10 s wall).

A benchmark, not a test: the machines are shared, so each figure is the best of a few repeats.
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

import numpy as np

from tecctl.plant.params import module_params
from tecctl.plant.threenode import PlantBatch, ThreeNodePlant, make_stepper

DT = 0.01
#: the clock the plant figures are timed on; ``--cpu-time`` switches it to this process's CPU time
#: (on a shared machine the wall clock also counts the other users' load)
_now = time.perf_counter


def bench_one(sim_s: float, repeats: int, preset: str) -> float:
    """Simulated s per wall s, one module, a new current every period (as the sim driver does)."""
    n = round(sim_s / DT)
    currents = (0.8 * np.sin(np.arange(n) * 0.01)).tolist()
    best = float("inf")
    for _ in range(repeats):
        plant = ThreeNodePlant(module_params(preset, "SN0001"), dt=DT)
        t0 = _now()
        for i in currents:
            plant.step(i)
        best = min(best, _now() - t0)
    return sim_s / best


def bench_batch(n_modules: int, sim_s: float, repeats: int, preset: str) -> float:
    """Module-seconds per wall s, ``n_modules`` stepped together, one current vector a period."""
    n = round(sim_s / DT)
    params = [module_params(preset, f"SN{k:04d}") for k in range(n_modules)]
    rng = np.random.default_rng(0)
    currents = rng.uniform(-1.0, 1.0, (n, n_modules))
    best = float("inf")
    for _ in range(repeats):
        batch = PlantBatch(params, dt=DT)
        t0 = _now()
        for k in range(n):
            batch.step(currents[k])
        best = min(best, _now() - t0)
        assert np.all(np.isfinite(batch.tc))
    return n_modules * sim_s / best


def bench_batch_generic(n_modules: int, sim_s: float, repeats: int, preset: str) -> float:
    """The same, through the generic make_stepper on stacked parameters: what PlantBatch did before
    it got its own stepper (kept as the before/after reference)."""
    n = round(sim_s / DT)
    params = [module_params(preset, f"SN{k:04d}") for k in range(n_modules)]
    ref = PlantBatch(params, dt=DT)
    step = make_stepper(ref.params, DT, 2)
    rng = np.random.default_rng(0)
    currents = rng.uniform(-1.0, 1.0, (n, n_modules))
    best = float("inf")
    for _ in range(repeats):
        tc, tm, th = ref.tc, ref.tm, ref.th
        t0 = _now()
        for k in range(n):
            tc, tm, th = step(tc, tm, th, currents[k], ref.q_laser, ref.t_amb)
        best = min(best, _now() - t0)
    return n_modules * sim_s / best


def bench_freerun(repeats: int, preset: str) -> tuple[float, float, float]:
    """Free runs per wall s through simulate_batch and through the elementwise stepper it used
    before (same parameters, currents and start), and their largest difference (K)."""
    from tecctl.plant.freerun import simulate_batch
    from tecctl.plant.params import PlantParams
    from tecctl.plant.states import start_hidden

    n_batch, n_runs, n_steps, dt, substeps = 11, 3, 300, 0.1, 2
    base = module_params(preset, "SN0001").to_dict()
    junction = base.pop("junction")
    rng = np.random.default_rng(0)
    p = PlantParams(**{k: np.asarray(v, float) * (1.0 + 0.05 * rng.standard_normal((n_batch, 1)))
                       for k, v in base.items()}, junction=junction)
    tc0 = np.array([25.0, 26.0, 27.0])
    current = rng.uniform(-1.0, 1.0, (n_steps, n_runs))

    def elementwise() -> np.ndarray:
        step = make_stepper(p, dt, substeps)
        tc = np.broadcast_to(tc0, (n_batch, n_runs)).astype(float)
        tm, th = start_hidden(p, tc)
        out = np.empty((n_steps, n_batch, n_runs))
        for k in range(n_steps):
            tc, tm, th = step(tc, tm, th, current[k], p.q_laser, p.t_amb)
            out[k] = tc
        return out

    def matrix() -> np.ndarray:
        return simulate_batch(p, tc0, current, dt, substeps)

    best = {}
    for name, f in (("elementwise", elementwise), ("matrix", matrix)):
        best[name] = float("inf")
        for _ in range(repeats):
            t0 = _now()
            f()
            best[name] = min(best[name], _now() - t0)
    diff = float(np.max(np.abs(matrix() - elementwise())))
    return 1.0 / best["matrix"], 1.0 / best["elementwise"], diff


def bench_sweep(repeats: int) -> tuple[float, dict[str, object]]:
    """Wall seconds of ``tecctl excite --profile calibration`` in a fresh process (imports included)."""
    exe = Path(sys.executable).with_name("tecctl")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "tecctl"]
    best, summary = float("inf"), {}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(repeats):
            out = Path(tmp) / "SN0001"
            t0 = time.perf_counter()
            proc = subprocess.run([*cmd, "excite", "--profile", "calibration", "--module", "SN0001",
                                   "--out", str(out), "--force", "--json"],
                                  capture_output=True, text=True, env={**os.environ, "TERM": "dumb"})
            wall = time.perf_counter() - t0
            if proc.returncode != 0:
                sys.exit(f"sweep failed ({proc.returncode}): {proc.stderr.strip()}")
            best = min(best, wall)
            summary = json.loads(proc.stdout)
        from tecctl.log import load_log

        log = load_log(Path(tmp) / "SN0001")
        summary["loader_runs"] = len(log.runs())
    return best, summary


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="shorter runs, one repeat")
    ap.add_argument("--preset", default="paper", choices=["paper", "butterfly"])
    ap.add_argument("--modules", type=int, default=100)
    ap.add_argument("--no-sweep", action="store_true", help="skip the end-to-end sweep")
    ap.add_argument("--cpu-time", action="store_true",
                    help="time the plant figures on process CPU time instead of wall time")
    args = ap.parse_args()
    global _now
    if args.cpu_time:
        _now = time.process_time
    rep = 1 if args.quick else 3
    one_s, batch_s = (60.0, 20.0) if args.quick else (300.0, 60.0)

    print(f"tecctl plant benchmark  (python {sys.version.split()[0]}, numpy {np.__version__}, "
          f"{os.cpu_count()} CPUs, preset {args.preset}, best of {rep}, "
          f"{'CPU' if args.cpu_time else 'wall'} time, load {os.getloadavg()[0]:.1f})")
    one = bench_one(one_s, rep, args.preset)
    print(f"  one module, 10 ms steps      {one:12,.0f} x real time      target >= 1,000   "
          f"{'OK' if one >= 1000 else 'MISSED'}")
    many = bench_batch(args.modules, batch_s, rep, args.preset)
    print(f"  {args.modules} modules, 10 ms steps    {many:12,.0f} module-s / s    target >= 20,000  "
          f"{'OK' if many >= 20000 else 'MISSED'}")
    generic = bench_batch_generic(args.modules, batch_s, rep, args.preset)
    print(f"    (same batch via the generic make_stepper, the old PlantBatch path: "
          f"{generic:,.0f} module-s / s; PlantBatch is {many / generic:.1f}x faster)")
    fast, slow, diff = bench_freerun(max(rep, 3), args.preset)
    print(f"  grey-box free run (11x3x300) {fast:12,.1f} runs / s       "
          f"{fast / slow:.1f}x the elementwise stepper's {slow:,.1f} (max difference {diff:.1e} K)")
    if not args.no_sweep:
        wall, summary = bench_sweep(1 if args.quick else 2)
        print(f"  calibration sweep (80 runs)  {wall:12.2f} s wall             target < 10 s     "
              f"{'OK' if wall < 10 else 'MISSED'}")
        print(f"    {summary['samples']} samples, {summary['runs']} runs, "
              f"{summary['duration_s']} simulated s, loader sees {summary['loader_runs']} runs")


if __name__ == "__main__":
    main()
