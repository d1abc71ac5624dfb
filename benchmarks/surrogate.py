"""Reproduce the seed paper's surrogate results (Tables 1–3, section 5.3) on our simulator.

    python benchmarks/surrogate.py --out reports/surrogate [--copy-to benchmarks/reports]

Generates the calibration sweep (profile ``calibration``, preset ``paper``, the *nominal* module —
no serial, so no ±10 % spread) with ``tecctl excite``, fits every model the paper reports and writes
``report.md``, ``results.json`` and ``efficiency.png`` (Figure 3) into ``--out``. ``--copy-to DIR``
also writes ``DIR/surrogate.md`` and ``DIR/surrogate_efficiency.png`` (the committed copy).
``--fast`` (for the test suite): a 900 s sweep, 2 seeds, 20 epochs — the report's structure, not its
numbers.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from tecctl.log import load_log
from tecctl.surrogate.features import build_dataset, train_val_split
from tecctl.surrogate.plots import efficiency_plot
from tecctl.surrogate.schema import NET, Dense, NetSchema, Residual
from tecctl.surrogate.train import TrainConfig, fit_surrogate

#: Table 1's parameter counts (the paper)
PAPER_T1_PARAMS = {"pinn": 76_033, "physfeat": 76_033, "nn": 75_393}
#: section 3.2.3's text: "a four-layer fully connected network whose hidden widths are 128, 128,
#: 128, and 64", a skip "where two consecutive layers have equal width"
PAPER_TEXT_WIDTHS = (128, 128, 128, 64)


def layer_note(d_in: int) -> str:
    """Our correction net's layers (tecctl.surrogate.schema.NET) against the paper's text, both
    parameter counts computed from the layer shapes."""
    literal = NetSchema(stages=(*(Dense(f"h{i}", wd) for i, wd in enumerate(PAPER_TEXT_WIDTHS)),
                                Dense("out", 1, activation=None)))
    hidden = [d for name, d in NET.layer_dims(d_in).items() if name != "out"]
    return ("**Layers** (`tecctl/surrogate/schema.py`): "
            f"{len(hidden)} hidden linear layers, tanh: "
            + " → ".join(f"{o}" for o, _ in hidden)
            + f" (the square layers form {sum(isinstance(st, Residual) for st in NET.stages)} "
            "residual blocks of two, h + tanh(W_b tanh(W_a h))), then a linear output: "
            f"{NET.parameters(d_in):,} parameters on {d_in} inputs. Section 3.2.3 of the paper "
            f"says \"four-layer\" with hidden widths {'-'.join(map(str, PAPER_TEXT_WIDTHS))}; "
            f"taken literally that net has {literal.parameters(d_in):,} parameters on {d_in} "
            f"inputs, not Table 1's {PAPER_T1_PARAMS['pinn']:,}. The text and the table "
            "conflict; we follow the table's parameter count.")


PAPER_T2 = {"pinn": (0.0082, 0.0908, 0.0457, 0.9942, 1.430),
            "physfeat": (0.0096, 0.0979, 0.0454, 0.9933, 1.438),
            "nn": (0.0079, 0.0890, 0.0455, 0.9945, 1.440)}
PAPER_T3 = [  # fraction %, N, PINN MSE, NN MSE, PINN R², NN R²
    (3, 293, 0.0477, 0.0974, 0.9658, 0.9303), (5, 488, 0.0386, 0.0753, 0.9730, 0.9472),
    (10, 976, 0.0497, 0.0629, 0.9651, 0.9559), (20, 1953, 0.0155, 0.0405, 0.9891, 0.9716),
    (40, 3906, 0.0112, 0.0218, 0.9922, 0.9847), (70, 6926, 0.0094, 0.0125, 0.9934, 0.9912),
    (100, 9767, 0.0082, 0.0079, 0.9942, 0.9945)]
PAPER_3PCT_STD = (0.0060, 0.0250)
FRACTIONS = (3, 5, 10, 20, 40, 70, 100)


def eta(tau: float, nn_points: list[tuple[float, float]], n_pinn: float) -> tuple[float | None, str]:
    """η(τ) of section 5.2: NN samples to *first* reach R² = τ (linear interpolation between the
    budgets that bracket the first crossing) over the PINN's samples."""
    pts = sorted(nn_points)
    if pts[0][1] >= tau:
        return pts[0][0] / n_pinn, f"NN already reaches τ at its smallest budget ({pts[0][0]:.0f})"
    for (n0, r0), (n1, r1) in itertools.pairwise(pts):
        if r1 >= tau > r0:
            n = n0 + (tau - r0) / (r1 - r0) * (n1 - n0)
            return n / n_pinn, f"NN reaches τ at N≈{n:.0f} (between {n0:.0f} and {n1:.0f})"
    return None, f"NN never reaches τ (best R² {max(r for _, r in pts):.4f})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("reports/surrogate"))
    ap.add_argument("--copy-to", type=Path, default=None)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--max-epochs", type=int, default=1000)
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--module", default=None, help="module serial (default: nominal preset)")
    ap.add_argument("--fast", action="store_true", help="structure only (for the test suite)")
    args = ap.parse_args()
    if args.fast:
        args.seeds, args.max_epochs = 2, 20
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    cfg = TrainConfig(max_epochs=args.max_epochs)
    t_start = time.perf_counter()

    sweep = out / "sweep"
    cmd = [sys.executable, "-m", "tecctl", "excite", "--profile", "calibration", "--preset",
           args.preset, "--out", str(sweep), "--force", "--json"]
    if args.module:
        cmd += ["--module", args.module]
    if args.fast:
        cmd += ["--duration", "900"]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    log = load_log(sweep)
    plant = log.meta.get("device", {}).get("plant", {})
    datasets = {m: build_dataset(log, u_mode=m) for m in ("mean", "point")}
    ds = datasets["mean"]
    pool = len(train_val_split(ds.n)[0])
    results: list[dict[str, Any]] = []

    def run(tag: str, variant: str, budget: str, seed: int = 0, lags: bool = True,
            u_mode: str = "mean") -> dict[str, Any]:
        r = fit_surrogate(datasets[u_mode], variant, budget, seed=seed, lags=lags, config=cfg,
                          threads=args.threads)
        row = {"tag": tag, "variant": variant, "budget": budget, "seed": seed, "lags": lags,
               "u_mode": u_mode, "n": r.budget["n"], "epochs": r.history["epochs"],
               "best_epoch": r.history["best_epoch"], "d_in": len(r.features),
               "parameters": int(r.history["parameters"]), **r.metrics}
        results.append(row)
        print(f"{tag:10s} {variant:8s} {budget:>5s} seed={seed} lags={lags} u={u_mode}: "
              f"R²={row['r2']:.4f} mse={row['mse']:.4g} epochs={row['epochs']} "
              f"{row['fit_time_s']:.1f}s", flush=True)
        (out / "results.json").write_text(json.dumps(results, indent=1))
        return row

    t2 = {v: run("table2", v, "100%") for v in ("pinn", "physfeat", "nn")}
    t3: dict[int, dict[str, Any]] = {100: {"pinn": t2["pinn"], "nn": t2["nn"]}}
    for f in FRACTIONS[1:-1]:
        t3[f] = {v: run("table3", v, f"{f}%") for v in ("pinn", "nn")}
    three = {v: [run("3pct", v, "3%", seed=s) for s in range(args.seeds)] for v in ("pinn", "nn")}
    abl = {v: run("nolag", v, "100%", lags=False) for v in ("pinn", "physfeat", "nn")}
    pt = {(v, b): run("point", v, b, u_mode="point") for v in ("pinn", "nn") for b in ("3%", "100%")}

    def ms(rows: list[dict[str, Any]], key: str) -> tuple[float, float]:
        a = np.array([r[key] for r in rows])
        return float(a.mean()), float(a.std(ddof=1)) if len(a) > 1 else 0.0

    curve = []
    for f in FRACTIONS:
        if f == 3:
            n = three["pinn"][0]["n"]
            pm, ps = ms(three["pinn"], "r2")
            nm, ns = ms(three["nn"], "r2")
            curve.append({"f": 3, "n": n, "pinn_r2": pm, "pinn_r2_std": ps, "nn_r2": nm,
                          "nn_r2_std": ns, "pinn_mse": ms(three["pinn"], "mse")[0],
                          "nn_mse": ms(three["nn"], "mse")[0],
                          "pinn_s": ms(three["pinn"], "fit_time_s")[0],
                          "nn_s": ms(three["nn"], "fit_time_s")[0]})
        else:
            p, q = t3[f]["pinn"], t3[f]["nn"]
            curve.append({"f": f, "n": p["n"], "pinn_r2": p["r2"], "nn_r2": q["r2"],
                          "pinn_mse": p["mse"], "nn_mse": q["mse"], "pinn_s": p["fit_time_s"],
                          "nn_s": q["fit_time_s"]})
    tau = curve[0]["pinn_r2"]
    eta_v, eta_note = eta(tau, [(c["n"], c["nn_r2"]) for c in curve], curve[0]["n"])
    paper_curve = [{"n": p[1], "pinn_mse": p[2], "nn_mse": p[3], "pinn_r2": p[4], "nn_r2": p[5]}
                   for p in PAPER_T3]
    efficiency_plot(curve, out / "efficiency.png", paper=paper_curve)

    # ---- report ----------------------------------------------------------------------------
    L: list[str] = []
    w = L.append
    w("# Surrogate reproduction: seed paper Tables 1–3 and section 5.3 on our simulator\n")
    w(f"Generated by `python benchmarks/surrogate.py{' --fast' if args.fast else ''}` (tecctl, "
      f"{time.strftime('%Y-%m-%d')}) in {(time.perf_counter() - t_start) / 60:.1f} min on "
      f"{os.cpu_count()} shared CPU cores (load average {os.getloadavg()[0]:.1f} at the end), "
      f"torch threads = {args.threads}.\n")
    if args.fast:
        w("**Fast mode** (`--fast`): a 900 s sweep, 2 seeds, 20 epochs — the report's structure, "
          "not its numbers.\n")
    w(f"**Data**: `tecctl excite --profile calibration --preset {args.preset}` on the "
      f"{'module ' + args.module if args.module else 'nominal (no serial, no ±10 % spread)'} plant: "
      f"{len(log.runs())} runs, {log.n_samples} samples at 0.1 s → {ds.n} usable rows after "
      f"decimation by 5, lags (Δ = 0.5 s) and the central-difference stencil; fixed 80/20 split: "
      f"training pool {pool}, validation {ds.n - pool} (paper: ≈12,200 rows, pool 9,767). "
      f"Plant: c_c={plant.get('c_c')}, c_m={plant.get('c_m')}, c_h={plant.get('c_h')}, "
      f"g_cm={plant.get('g_cm')}, g_mh={plant.get('g_mh')}, g_ha={plant.get('g_ha')} "
      f"(the `paper` preset at the time of the run).\n")
    w("**Protocol** (tecctl/surrogate): target dT/dt = central difference (np.gradient interior "
      "stencil, h = 0.5 s) of the noisy decimated Tc within a run; u(t) = mean commanded current "
      "over the 0.5 s period starting at t (`u_mode=mean`, see below for the paper-literal "
      "point decimation); every fit draws its budget from the pool with its seed, carves 20 % of "
      "the budget out as the early-stopping/LR monitor, calibrates the PINN's one-node physics "
      "and the z-scores on its budget only, and is scored on the fixed validation set it never "
      "saw. Training as section 3.2.4 (Adam 1e-3, wd 1e-5, plateau ×0.5/30, early stop 100, "
      "batch 256, ≤ 1000 epochs; λ_corr = 0.01 for the PINN only, per Table 1).\n")
    w("## Table 1 — architecture\n")
    w("| Model | Input dim | Parameters (ours) | Parameters (paper) |\n|---|---|---|---|")
    for v, label in (("pinn", "PINN"), ("physfeat", "PhysFeat"), ("nn", "NN")):
        w(f"| {label} | {t2[v]['d_in']} | {t2[v]['parameters']:,} | {PAPER_T1_PARAMS[v]:,} |")
    w("\n" + layer_note(t2["pinn"]["d_in"]) + "\n")
    w("## Table 2 — full training budget, validation set\n")
    w("| Model | MSE | RMSE (K/s) | MAE (K/s) | R² | R² noise-free | mean abs(corr.) | "
      "paper MSE | paper RMSE | paper MAE | paper R² | paper abs(corr.) |")
    w("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for v, r in t2.items():
        p = PAPER_T2[v]
        w(f"| {v} | {r['mse']:.4f} | {r['rmse_ks']:.4f} | {r['mae_ks']:.4f} | {r['r2']:.4f} | "
          f"{r.get('r2_true', float('nan')):.4f} | {r['mean_abs_correction_ks']:.3f} | {p[0]} | "
          f"{p[1]} | {p[2]} | {p[3]} | {p[4]} |")
    w(f"\nPhysics only (one-node model calibrated on the full budget): validation R² = "
      f"{t2['pinn']['physics_r2']:.4f} (noise-free {t2['pinn'].get('physics_r2_true', float('nan')):.4f}); "
      "paper: ≈ −0.70 (section 6; section 5.5 prints 0.70).\n")
    w("## Table 3 — data efficiency (PINN vs NN)\n")
    w("| Fraction | N (ours) | PINN MSE | NN MSE | PINN R² | NN R² | fit s PINN / NN | "
      "paper N | paper PINN MSE | paper NN MSE | paper PINN R² | paper NN R² |")
    w("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for c, p in zip(curve, PAPER_T3, strict=True):
        if c["f"] == 3:
            pr = f"{c['pinn_r2']:.4f} ± {c['pinn_r2_std']:.4f}"
            nr = f"{c['nn_r2']:.4f} ± {c['nn_r2_std']:.4f}"
            ppr = f"{p[4]} ± {PAPER_3PCT_STD[0]}"
            pnr = f"{p[5]} ± {PAPER_3PCT_STD[1]}"
        else:
            pr, nr, ppr, pnr = f"{c['pinn_r2']:.4f}", f"{c['nn_r2']:.4f}", str(p[4]), str(p[5])
        w(f"| {c['f']} % | {c['n']} | {c['pinn_mse']:.4f} | {c['nn_mse']:.4f} | {pr} | {nr} | "
          f"{c['pinn_s']:.1f} / {c['nn_s']:.1f} | {p[1]} | {p[2]} | {p[3]} | {ppr} | {pnr} |")
    w(f"\nThe 3 % row is the mean ± sample std over {args.seeds} seeds (budget draw + weights); "
      "the other rows are seed 0. Fit time = wall seconds of one fit (training + "
      "calibration), the 3 % entry is the mean over seeds.\n")
    eta_s = f"{eta_v:.2f}×" if eta_v is not None else "not defined"
    w(f"**η(τ)** at τ = PINN's 3 % mean R² = {tau:.4f}: {eta_note}; η = {eta_s} "
      "(paper: τ = 0.9658, NN ≈ 1592 samples, η ≈ 5.4×).\n")
    w("![data efficiency](surrogate_efficiency.png)\n")
    w("## Section 5.3 — lag ablation (inputs [t, T, u] only; PINN/PhysFeat keep u·T, u², T−Ta)\n")
    w("| Model | R² without lags | R² with lags | paper without | paper with |\n|---|---|---|---|---|")
    for v in ("pinn", "physfeat", "nn"):
        w(f"| {v} | {abl[v]['r2']:.4f} | {t2[v]['r2']:.4f} | ≈ 0.77 | {PAPER_T2[v][3]} |")
    w("\n## Paper-literal point decimation of u (`u_mode=point`)\n")
    w("| Model | 3 % R² (seed 0) | 100 % R² | 100 % R² noise-free |\n|---|---|---|---|")
    for v in ("pinn", "nn"):
        a, b = pt[(v, "3%")], pt[(v, "100%")]
        w(f"| {v} | {a['r2']:.4f} | {b['r2']:.4f} | {b.get('r2_true', float('nan')):.4f} |")
    w("")
    # ---- claims --------------------------------------------------------------------------------
    c3, c100 = curve[0], curve[-1]
    lag_lift = all(abl[v]["r2"] < 0.9 and t2[v]["r2"] > 0.99 for v in abl)
    no_lag_txt = ", ".join(f"{v} {abl[v]['r2']:.3f}" for v in abl)
    lag_txt = ", ".join(f"{v} {t2[v]['r2']:.4f}" for v in t2)
    w("## Do the paper's qualitative claims hold here?\n")
    w(f"1. *Lags lift every model from ≈ 0.77 to > 0.99*: without lags R² = "
      f"{no_lag_txt}; with lags {lag_txt} → "
      f"**{'holds' if lag_lift else 'does not hold as stated'}**.")
    w(f"2. *PINN beats NN at 3 %*: {c3['pinn_r2']:.4f} ± {c3['pinn_r2_std']:.4f} vs "
      f"{c3['nn_r2']:.4f} ± {c3['nn_r2_std']:.4f} → "
      f"**{'holds' if c3['pinn_r2'] > c3['nn_r2'] else 'does not hold'}**; the PINN's seed spread "
      f"is {'smaller' if c3['pinn_r2_std'] < c3['nn_r2_std'] else 'not smaller'} than the NN's "
      f"(paper: ≈ 4× smaller).")
    gap3 = c3["pinn_r2"] - c3["nn_r2"]
    gap100 = c100["pinn_r2"] - c100["nn_r2"]
    w(f"3. *The gap closes at 100 %*: R² gap {gap3:+.4f} at 3 % → {gap100:+.4f} at 100 % → "
      f"**{'holds' if abs(gap100) < max(abs(gap3), 1e-4) else 'does not hold'}**.")
    w(f"4. *η ≈ 5.4×*: ours {eta_s} ({eta_note}).\n")
    w("## Why our numbers differ\n")
    w("- **The one-node physics is much better here.** Our three-node plant puts the Peltier "
      "junction on the measured node, so the calibrated one-node model explains most of dT/dt "
      f"(R² ≈ {t2['pinn']['physics_r2']:.2f}) where the paper's reports ≈ −0.70. The PINN's "
      "correction is therefore small (mean abs ≈ "
      f"{t2['pinn']['mean_abs_correction_ks']:.2f} K/s vs the paper's 1.43), and the PINN's prior "
      "is worth more at small budgets than the paper's.")
    w("- **u decimation.** With point decimation (the paper's literal recipe) the calibration "
      "profile's sine and chirp runs change the current between 0.5 s rows, unseen by any input; "
      "the central-difference target depends on that current, so every model is capped near "
      f"R² ≈ {pt[('pinn', '100%')]['r2']:.3f} (table above). Averaging the commanded current over "
      "the 0.5 s period it is held (our default) removes that aliasing; the paper's > 0.99 "
      "suggests its inputs were smoother at 0.5 s than ours.")
    w("- **Stencil and the lag ablation.** The central-difference target (T(t+Δ) − T(t−Δ))/2Δ "
      "contains (T(t) − T(t−Δ))/2Δ, which is half the lag feature dT1: with lags part of the "
      "target is an input (that is also why R² with lags can exceed 0.999); without lags it is "
      "not, which is a large part of the drop, not only the hidden states.")
    w("- **Monitor split.** The paper's early stopping watches a \"validation loss\"; we watch a "
      "monitor carved from each budget (20 %) so the reported validation set is untouched. At "
      "3 % that leaves the networks ≈ 80 % of the paper's 293 training rows.")
    noise_gap = max(abs(r["r2"] - r.get("r2_true", float("nan"))) for r in t2.values())
    w("- **Noise.** Sensor noise is 2 mK as in the paper; the R² against the noise-free target "
      "(same stencil on the simulator's true Tc) differs from the noisy one by at most "
      f"{noise_gap:.1e} at the full budget (Table 2)"
      + (", so noise is not what limits these numbers.\n" if noise_gap < 1e-3 else ".\n"))
    w("## Fit times\n")
    w(f"3 % fit: PINN {c3['pinn_s']:.1f} s, NN {c3['nn_s']:.1f} s (mean over seeds; target ≤ 10 s). "
      f"Full budget: PINN {t2['pinn']['fit_time_s']:.1f} s ({t2['pinn']['epochs']} epochs), "
      f"PhysFeat {t2['physfeat']['fit_time_s']:.1f} s, NN {t2['nn']['fit_time_s']:.1f} s "
      f"(target ≤ 120 s). Per-budget times are in Table 3.\n")
    text = "\n".join(L) + "\n"
    (out / "report.md").write_text(text.replace("surrogate_efficiency.png", "efficiency.png"))
    if args.copy_to:
        args.copy_to.mkdir(parents=True, exist_ok=True)
        (args.copy_to / "surrogate.md").write_text(text)
        shutil.copy(out / "efficiency.png", args.copy_to / "surrogate_efficiency.png")
    print(f"wrote {out / 'report.md'} in {(time.perf_counter() - t_start) / 60:.1f} min", flush=True)


if __name__ == "__main__":
    main()
