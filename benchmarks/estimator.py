"""Benchmark of the grey-box identification and the hidden-node estimators.

    python benchmarks/estimator.py [--log DIR] [--preset paper] [--module SN0001]

Prints: identification time and free-run validation RMSE at 100 % and 3 % of the sweep, parameter
errors against the true module, UKF/EKF per-cycle cost (median / p99 µs, 100 Hz), and estimation
RMSE of Tm, Th on closed-loop trajectories driven by an inline PI (a 25 -> 27 °C step and a
heat-load disturbance), with the estimator over the identified and over the true model.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

from tecctl.estimate.greybox import identify
from tecctl.estimate.kalman import make_estimator, make_step4, run_estimator
from tecctl.log import load_log
from tecctl.plant.params import PlantParams, module_params
from tecctl.plant.threenode import ThreeNodePlant, holding_current

DT = 0.01


def closed_loop(p: PlantParams, scenario: str, seed: int = 0) -> dict[str, np.ndarray]:
    """PI with back-calculation anti-windup (Kp 0.5 A/K, Ki 1 A/(K s)) on the true plant."""
    plant = ThreeNodePlant(p, dt=DT)
    plant.reset(25.0)
    rng = np.random.default_rng(seed)
    dur = 40.0
    n = round(dur / DT)
    out = {k: np.empty(n) for k in ("meas", "current", "tc", "tm", "th", "q")}
    integ = holding_current(p, 25.0)
    for k in range(n):
        t = k * DT
        sp = 27.0 if (scenario == "step" and t >= 2.0) else 25.0
        if scenario == "disturbance" and t >= 5.0:
            plant.q_laser = p.q_laser + (0.05 if t < 25.0 else -0.03)
        s = plant.state
        meas = s.tc + 0.002 * rng.standard_normal()
        e = sp - meas
        u = 0.5 * e + integ
        sat = min(1.5, max(-1.5, u))
        integ += 1.0 * e * DT + 0.5 * (sat - u)
        for key, v in (("meas", meas), ("current", sat), ("tc", s.tc), ("tm", s.tm),
                       ("th", s.th), ("q", plant.q_laser)):
            out[key][k] = v
        plant.step(sat)
    return out


def cost_us(kind: str, p: PlantParams, tr: dict[str, np.ndarray]) -> tuple[float, float]:
    est = make_estimator(kind, p)
    est.reset(float(tr["meas"][0]))
    ts = []
    for k in range(1, len(tr["meas"])):
        t0 = time.perf_counter()
        est.step(float(tr["meas"][k]), float(tr["current"][k - 1]), DT)
        ts.append(time.perf_counter() - t0)
    a = np.array(ts) * 1e6
    return float(np.median(a)), float(np.percentile(a, 99))


def stock_ukf_cost_us(p: PlantParams, tr: dict[str, np.ndarray]) -> tuple[float, float]:
    """filterpy's UKF as shipped (its sigma loop and cross-covariance), same model and noise."""
    f = make_step4(p)

    def fx(s: np.ndarray, dt: float, current: float = 0.0) -> np.ndarray:
        return np.array(f(float(s[0]), float(s[1]), float(s[2]), float(s[3]), current, dt))

    ukf = UnscentedKalmanFilter(4, 1, DT, lambda s: s[:1], fx,
                                MerweScaledSigmaPoints(4, alpha=0.5, beta=2.0, kappa=0.0))
    ukf.x = np.array([tr["meas"][0], tr["tm"][0], tr["th"][0], 0.0])
    ukf.P = np.diag([0.002, 0.3, 0.3, 0.02]) ** 2
    ukf.R = np.array([[4e-6]])
    ukf.Q = np.diag(np.array([1e-3, 1e-3, 1e-3, 3e-3]) ** 2 * DT)
    ts = []
    for k in range(1, 2001):
        t0 = time.perf_counter()
        ukf.predict(current=float(tr["current"][k - 1]))
        ukf.update(np.array([tr["meas"][k]]))
        ukf.P = 0.5 * (ukf.P + ukf.P.T)
        ts.append(time.perf_counter() - t0)
    a = np.array(ts) * 1e6
    return float(np.median(a)), float(np.percentile(a, 99))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log", default="/tmp/bench_estimator/SN0001")
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--profile", default="calibration")
    ap.add_argument("--module", default="SN0001")
    ap.add_argument("--skip-full", action="store_true", help="only the 3 %% fit")
    args = ap.parse_args()
    path = Path(args.log)
    if not (path / "meta.json").is_file():
        print(f"making the sweep {path} ...", flush=True)
        subprocess.run([sys.executable, "-m", "tecctl", "excite", "--profile", args.profile,
                        "--preset", args.preset, "--module", args.module, "--out", str(path),
                        "--force", "--json"], check=True, stdout=subprocess.DEVNULL)
    log = load_log(path)
    truth = module_params(log.meta["preset"], log.meta["module"])
    print(f"sweep {path}: preset {log.meta['preset']}, module {log.meta['module']}, "
          f"{log.n_samples} samples, {len(log.runs())} runs")

    fits = {}
    for label, budget in (("100%", None), ("3%", 0.03)):
        if budget is None and args.skip_full:
            continue
        t0 = time.perf_counter()
        res = identify(log, budget=budget)
        dt_fit = time.perf_counter() - t0
        fits[label] = res
        print(f"\nidentification {label}: {dt_fit:.1f} s ({res.fit['nfev']} evaluations, "
              f"{res.fit['message']}), fraction used {res.fraction_used:.3f}, "
              f"{len(res.fit['segments'])} segments")
        print(f"  free-run validation RMSE on {len(res.fit['holdout_runs'])} held-out runs: "
              f"{res.validation_rmse_mk:.2f} mK vs measured, "
              f"{res.fit['validation_rmse_truth_mk']:.2f} mK vs true Tc (train "
              f"{res.fit['train_rmse_mk']:.2f} mK)")
        errs = res.param_errors or {}
        raw = ", ".join(f"{k} {100 * v:+.2f}%" for k, v in errs.items()
                        if not k.endswith("_per_alpha") and not k.endswith("_k"))
        per = ", ".join(f"{k.removesuffix('_per_alpha')} {100 * v:+.2f}%"
                        for k, v in errs.items() if k.endswith("_per_alpha"))
        print(f"  parameter errors: {raw}, t_amb {errs.get('t_amb_k', float('nan')):+.3f} K")
        print(f"  errors with the scale symmetry removed (x alpha_true/alpha_fixed): {per}")
        ident = res.identifiability
        null = ident["all_params"]["unidentifiable_directions"]
        for d in null:
            print(f"  unidentifiable (rel. singular value {d['relative_singular_value']:.1e}): "
                  f"{d['direction']}")
        fit = ident["fitted"]
        se = ", ".join(f"{k} {v:.3g}" for k, v in fit["standard_errors"].items())
        print(f"  fitted condition number {fit['condition_number']:.3g}; standard errors "
              f"(log / K): {se}")
        print(f"  weakly identified (prior-regularised): "
              f"{ident['regularised']['weakly_identified']}")

    ident_p = fits["100%" if "100%" in fits else "3%"].params
    print("\nestimator cost per cycle (100 Hz, 4 states), median / p99:")
    tr_step = closed_loop(truth, "step")
    for kind in ("ukf", "ekf"):
        med, p99 = cost_us(kind, ident_p, tr_step)
        print(f"  {kind}: {med:.0f} / {p99:.0f} µs")
    med, p99 = stock_ukf_cost_us(ident_p, tr_step)
    print(f"  filterpy UKF unmodified (python loops for sigma points and Pxz): "
          f"{med:.0f} / {p99:.0f} µs")

    print("\nestimation RMSE (mK) on closed-loop trajectories (inline PI, 40 s at 100 Hz, "
          "2 mK noise); q error in mW:")
    for scen in ("step", "disturbance"):
        tr = closed_loop(truth, scen, seed=1)
        truth_cols = {k: tr[k] for k in ("tc", "tm", "th", "q")}
        for model_label, model in (("identified", ident_p), ("true", truth)):
            for kind in ("ukf", "ekf"):
                run = run_estimator(make_estimator(kind, model), tr["meas"], tr["current"], DT,
                                    truth_cols)
                r = run.rmse_mk
                print(f"  {scen:11s} {kind} over {model_label:10s} model: Tc {r['tc']:.2f}  "
                      f"Tm {r['tm']:.2f}  Th {r['th']:.2f}  (q {r['q_mw']:.2f} mW; "
                      f"min eig P {run.min_eig_p:.1e})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
