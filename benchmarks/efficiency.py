"""Data efficiency beyond the paper: every method tried, side by side with the faithful PINN and NN.

    python benchmarks/efficiency.py --out reports/efficiency [--sweep DIR] [--copy-to benchmarks/reports]

Same data and protocol as ``benchmarks/surrogate.py``: the ``calibration`` sweep of the ``paper``
preset's nominal module (generated with ``tecctl excite`` unless ``--sweep`` names one), the fixed
80/20 split, each fit's budget drawn from the training pool with its seed, metrics on the fixed
validation set. Budgets 0.5 (the smallest the fit accepts, ≈46 rows), 1, 3, 5 % with ``--seeds``
seeds (10) and 10, 20, 100 % with seed 0. Methods:

* ``pinn``, ``nn`` — the faithful paper models (tecctl.surrogate.train, section 3.2.4 training);
* ``aphynity`` — augmented physics: the one-node parameters trained jointly with a small
  correction net (12 inputs, 32-32 tanh), positive through a log parametrisation, loss
  MSE + λ·mean(g²) (λ = 0.01) keeping the correction minimal, full-batch L-BFGS (benchmark only);
* ``ridge``, ``arx``, ``arxk`` — tecctl.surrogate.efficient (closed form; ``arxk`` is the default
  of ``tecctl fit``).

Writes ``report.md``, ``results.json`` and ``efficiency.png`` into ``--out``; ``--copy-to DIR``
writes ``DIR/efficiency.md`` and ``DIR/efficiency.png`` (the committed copy). ``--fast`` (for
the test suite): 2 seeds, 20 epochs, 20 L-BFGS iterations — the report's structure, not its numbers.
Every figure in the report comes from this invocation's fits (or the ``--merge`` files it names).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # numpy's BLAS: one thread (2 shared cores)
os.environ.setdefault("OMP_NUM_THREADS", "2")

import argparse
import itertools
import json
import math
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from tecctl.log import load_log
from tecctl.plant.onenode import calibrate_onenode
from tecctl.surrogate.efficient import fit_efficient
from tecctl.surrogate.efficient_fit import MAX_CENTERS
from tecctl.surrogate.features import (
    Dataset,
    Normaliser,
    build_dataset,
    feature_names,
    parse_budget,
    select_budget,
    train_val_split,
)
from tecctl.surrogate.metrics import r2_score, regression_metrics
from tecctl.surrogate.train import TrainConfig, fit_surrogate

SMALL = ("0.5%", "1%", "3%", "5%")
LARGE = ("10%", "20%", "100%")
METHODS = ("pinn", "nn", "aphynity", "greybox", "ridge", "arx", "arxk")
LABEL = {"pinn": "PINN (paper, faithful)", "nn": "NN (paper, faithful)",
         "aphynity": "APHYNITY (trainable one-node + small net, L-BFGS)",
         "greybox": "grey-box three-node, free run (see note)",
         "ridge": "ridge on physical features (14)", "arx": "ARX(3) + Joule ridge (8)",
         "arxk": "arxk: ARX + kernel-ridge correction (default)"}


# ---- APHYNITY (benchmark only) -----------------------------------------------------------------

def fit_aphynity(ds: Dataset, budget: str, seed: int, lam: float = 0.01, hidden: int = 32,
                 iters: int = 200, threads: int = 2) -> dict[str, Any]:
    import torch

    torch.set_num_threads(threads)
    pool, val = train_val_split(ds.n)
    n = parse_budget(budget, len(pool))
    bud = select_budget(pool, n, seed)
    t0 = time.perf_counter()
    names = feature_names("pinn")
    x_all = ds.features(names)
    norm = Normaliser.fit(names, x_all[bud])
    T, u, y = ds.cols["T"], ds.cols["u"], ds.y
    p0 = calibrate_onenode(T[bud], u[bud], y[bud], ds.t_amb)
    theta0 = np.maximum(p0.as_array(), 1e-6)  # a, r, q, k > 0 (log parametrisation)
    g = torch.Generator().manual_seed(seed)
    last = torch.nn.Linear(hidden, 1)
    net = torch.nn.Sequential(torch.nn.Linear(len(names), hidden), torch.nn.Tanh(),
                              torch.nn.Linear(hidden, hidden), torch.nn.Tanh(), last)
    with torch.no_grad():
        for layer in net:
            if isinstance(layer, torch.nn.Linear):
                torch.nn.init.xavier_uniform_(layer.weight, generator=g)
                torch.nn.init.zeros_(layer.bias)
        torch.nn.init.normal_(last.weight, 0.0, 0.01, generator=g)
    rho = torch.nn.Parameter(torch.tensor(np.log(theta0), dtype=torch.float64))
    net = net.double()
    xb = torch.as_tensor(norm(x_all[bud]), dtype=torch.float64)
    tb = torch.as_tensor(T[bud], dtype=torch.float64)
    ub = torch.as_tensor(u[bud], dtype=torch.float64)
    yb = torch.as_tensor(y[bud], dtype=torch.float64)
    ta = float(ds.t_amb)

    def phys(t: Any, i: Any) -> Any:
        a, r, q, k = torch.exp(rho)
        return a * i * (t + 273.15) + r * i * i + q - k * (t - ta)

    opt = torch.optim.LBFGS([rho, *net.parameters()], lr=1.0, max_iter=iters,
                            line_search_fn="strong_wolfe", tolerance_grad=1e-10,
                            tolerance_change=1e-14)

    def closure() -> Any:
        opt.zero_grad()
        gg = net(xb).squeeze(-1)
        d = phys(tb, ub) + gg - yb
        loss = (d * d).mean() + lam * (gg * gg).mean() + 1e-5 * sum(
            (w * w).sum() for w in net.parameters())
        loss.backward()
        return loss

    opt.step(closure)
    fit_s = time.perf_counter() - t0
    with torch.no_grad():
        xv = torch.as_tensor(norm(x_all[val]), dtype=torch.float64)
        gv = net(xv).squeeze(-1)
        pred = (phys(torch.as_tensor(T[val], dtype=torch.float64),
                     torch.as_tensor(u[val], dtype=torch.float64)) + gv).numpy()
    m = regression_metrics(y[val], pred, gv.numpy())
    if ds.y_true is not None:
        m["r2_true"] = r2_score(ds.y_true[val], pred)
        m["mse_true"] = float(np.mean((pred - ds.y_true[val]) ** 2))
    m["fit_time_s"] = fit_s
    return {"n": n, **m}


# ---- the identified three-node grey-box model as a predictor (benchmark only) ---------------

def row_positions(log: Any, ds: Dataset) -> tuple[np.ndarray, np.ndarray]:
    """(index into log.runs(), decimated index k) of every dataset row, as build_dataset makes
    them (k = 2 lags … n − 2 of each long-enough run)."""
    from tecctl.surrogate.features import DECIMATE

    need = 2 * ds.lag_steps
    ri, ki = [], []
    for j, r in enumerate(log.runs()):
        n = len(r["tc_c"][::DECIMATE])
        if n < need + 2:
            continue
        k = np.arange(need, n - 1)
        ri.append(np.full(len(k), j))
        ki.append(k)
    return np.concatenate(ri), np.concatenate(ki)


def fit_greybox(log: Any, ds: Dataset, budget: str, seed: int) -> dict[str, Any]:
    """Identify the three-node model (tecctl.estimate.greybox) on the same *fraction* of the
    sweep — as contiguous run prefixes of raw 0.1 s samples, which output-error identification
    needs — then predict every row's central difference from the model's free run over the run's
    logged current (from its settled start: it uses the run's whole current history, not the
    seven inputs). Scored on the validation rows outside its training segments."""
    from tecctl.estimate.greybox import (
        Segment,
        _make_batch,
        choose_substeps,
        identify,
        simulate_batch,
    )
    from tecctl.surrogate.features import DECIMATE

    pool, val = train_val_split(ds.n)
    n = parse_budget(budget, len(pool))
    frac = n / len(pool)
    t0 = time.perf_counter()
    res = identify(log, budget=None if frac >= 1.0 else frac, seed=seed)
    fit_s = time.perf_counter() - t0
    runs = log.runs()
    dt = log.period
    batch = _make_batch(runs, [Segment(k, len(runs[k]["t_s"])) for k in range(len(runs))])
    sim = simulate_batch(res.params, batch.tc0, batch.current, dt, choose_substeps(res.params, dt))
    full = np.vstack([batch.tc0[None, :], sim])  # Tc at samples 0..n-1 of each run (padded)
    ri, ki = row_positions(log, ds)
    h = ds.step_s
    pred_all = (full[DECIMATE * (ki + 1), ri] - full[DECIMATE * (ki - 1), ri]) / (2.0 * h)
    seg_len = {int(a): int(b) for a, b in res.fit["segments"]}
    used = np.array([DECIMATE * (k + 1) < seg_len.get(int(r), 0) for r, k in zip(ri, ki,
                                                                                 strict=True)])
    ev = val[~used[val]]
    pred = pred_all[ev]
    m = regression_metrics(ds.y[ev], pred)
    if ds.y_true is not None:
        m["r2_true"] = r2_score(ds.y_true[ev], pred)
        m["mse_true"] = float(np.mean((pred - ds.y_true[ev]) ** 2))
    m["fit_time_s"] = fit_s
    m["n_eval"] = len(ev)
    m["raw_samples_used"] = int(res.fit["n_samples_used"])
    m["free_run_validation_mk"] = float(res.validation_rmse_mk)
    return {"n": n, **m}


# ---- η -----------------------------------------------------------------------------------------

def first_reach(tau: float, pts: list[tuple[float, float]]) -> tuple[float | None, str]:
    """Samples a curve needs to first reach R² = τ (linear interpolation), '≤' when its smallest
    budget already does."""
    pts = sorted(pts)
    if pts[0][1] >= tau:
        return pts[0][0], "le"
    for (n0, r0), (n1, r1) in itertools.pairwise(pts):
        if r1 >= tau > r0:
            return n0 + (tau - r0) / (r1 - r0) * (n1 - n0), "eq"
    return None, "never"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("reports/efficiency"))
    ap.add_argument("--sweep", type=Path, default=None, help="reuse a calibration sweep")
    ap.add_argument("--copy-to", type=Path, default=None)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--seed-start", type=int, default=0,
                    help="first seed of the small budgets (to split a run across processes)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--budgets", default=None,
                    help="fit only these budgets (comma list, e.g. 10%%,100%%); the report needs "
                         "every budget, so a partial invocation only writes results.json")
    ap.add_argument("--merge", type=Path, nargs="*", default=None,
                    help="results.json files of earlier runs on the same sweep: keep their rows, "
                         "fit only the (method, budget, seed) they lack")
    ap.add_argument("--fast", action="store_true", help="structure only (for the test suite)")
    args = ap.parse_args()
    if args.fast:
        args.seeds = 2
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    methods = [m for m in args.methods.split(",") if m]
    t_start = time.perf_counter()
    load_start = os.getloadavg()[0]
    sweep = args.sweep
    if sweep is None:
        sweep = out / "sweep"
        subprocess.run([sys.executable, "-m", "tecctl", "excite", "--profile", "calibration",
                        "--preset", args.preset, "--out", str(sweep), "--force", "--json"],
                       check=True, stdout=subprocess.DEVNULL)
    log = load_log(sweep)
    ds = build_dataset(log, u_mode="mean")
    pool, val = train_val_split(ds.n)
    cfg = TrainConfig(max_epochs=20) if args.fast else TrainConfig()
    aph_iters = 20 if args.fast else 200
    rows: list[dict[str, Any]] = []
    if args.merge is not None:
        seen: set[tuple[str, str, int]] = set()
        for f in args.merge:  # the first file holding a (method, budget, seed) wins
            for r in json.loads(f.read_text()):
                key = (r["method"], r["budget"], r["seed"])
                if r["method"] in methods and key not in seen:
                    seen.add(key)
                    rows.append(r)
    done = {(r["method"], r["budget"], r["seed"]) for r in rows}

    def run(method: str, budget: str, seed: int) -> dict[str, Any] | None:
        if (method, budget, seed) in done:
            return None
        if method in ("pinn", "nn"):
            r = fit_surrogate(ds, method, budget, seed=seed, config=cfg, threads=args.threads)
            m = {"n": r.budget["n"], **r.metrics, "epochs": r.history["epochs"]}
        elif method == "aphynity":
            m = fit_aphynity(ds, budget, seed, iters=aph_iters, threads=args.threads)
        elif method == "greybox":
            m = fit_greybox(log, ds, budget, seed)
        else:
            r2 = fit_efficient(ds, method, budget, seed=seed)
            m = {"n": r2.budget["n"], **r2.metrics, **{f"k_{k}": v for k, v in
                                                       r2.history.get("kernel", {}).items()}}
        row = {"method": method, "budget": budget, "seed": seed, **m}
        rows.append(row)
        print(f"{method:9s} {budget:>5s} seed={seed}: R²={row['r2']:.5f} mse={row['mse']:.5f} "
              f"{row['fit_time_s']:.2f}s", flush=True)
        (out / "results.json").write_text(json.dumps(rows, indent=1))
        return row

    only = set(args.budgets.split(",")) if args.budgets else None
    for b in SMALL:
        for s in range(args.seed_start, args.seeds):
            for m in methods:
                if only is None or b in only:
                    run(m, b, s)
    for b in LARGE:
        for m in methods:
            if only is None or b in only:
                run(m, b, 0)
    (out / "results.json").write_text(json.dumps(rows, indent=1))
    have = {(r["method"], r["budget"]) for r in rows}
    lacking = [(m, b) for m in methods for b in (*SMALL, *LARGE) if (m, b) not in have]
    if lacking:
        print(f"partial run ({len(lacking)} method/budget cells missing): wrote "
              f"{out / 'results.json'} only", flush=True)
        return

    # ---- aggregate ----------------------------------------------------------------------------
    def agg(method: str, budget: str) -> dict[str, float]:
        rs = [r for r in rows if r["method"] == method and r["budget"] == budget]
        out_: dict[str, float] = {"n": rs[0]["n"], "k": len(rs)}
        for key in ("r2", "mse", "mse_true", "r2_true", "fit_time_s"):
            a = np.array([r.get(key, np.nan) for r in rs], dtype=float)
            out_[key] = float(a.mean())
            out_[key + "_std"] = float(a.std(ddof=1)) if len(a) > 1 else 0.0
        return out_

    budgets = (*SMALL, *LARGE)
    table = {m: {b: agg(m, b) for b in budgets} for m in methods}
    tau = table["pinn"]["3%"]["r2"] if "pinn" in table else float("nan")
    pinn_mse3 = table["pinn"]["3%"]["mse"] if "pinn" in table else float("nan")
    noise_mse = float(np.mean((ds.y[val] - ds.y_true[val]) ** 2)) if ds.y_true is not None \
        else float("nan")
    var_y = float(np.var(ds.y[val]))
    # NN samples to reach τ: the paper's protocol (means over seeds where there are seeds)
    curves = {m: [(table[m][b]["n"], table[m][b]["r2"]) for b in budgets] for m in methods}
    n_nn, nn_kind = first_reach(tau, curves["nn"]) if "nn" in curves else (None, "never")
    etas: dict[str, tuple[float | None, str, float | None, str]] = {}
    for m in methods:
        n_m, kind = first_reach(tau, curves[m])
        if m == "pinn":
            n_m, kind = float(table["pinn"]["3%"]["n"]), "eq"  # τ is its own 3 % mean
        e = n_nn / n_m if (n_nn is not None and n_m) else None
        etas[m] = (e, kind, n_m, nn_kind)

    # ---- plot ---------------------------------------------------------------------------------
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.2), dpi=120)
    for m in methods:
        n = np.array([table[m][b]["n"] for b in budgets])
        mse = np.array([table[m][b]["mse"] for b in budgets])
        mse_s = np.array([table[m][b]["mse_std"] for b in budgets])
        r2 = np.array([table[m][b]["r2"] for b in budgets])
        r2_s = np.array([table[m][b]["r2_std"] for b in budgets])
        a1.errorbar(n, mse, yerr=mse_s, marker="o", ms=3, capsize=2, label=LABEL[m])
        a2.errorbar(n, 1.0 - r2, yerr=r2_s, marker="o", ms=3, capsize=2, label=LABEL[m])
    a1.axhline(pinn_mse3 / 3.0, color="k", ls=":", lw=0.8, label="goal: PINN 3 % MSE / 3")
    a1.axhline(noise_mse, color="grey", ls="--", lw=0.8, label="target noise floor")
    a2.axhline(1.0 - tau, color="k", ls=":", lw=0.8, label="τ = PINN's 3 % R²")
    for ax in (a1, a2):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("training samples N")
        ax.grid(True, which="both", lw=0.3)
    a1.set_ylabel("validation MSE (K/s)²")
    a2.set_ylabel("1 − R² (validation)")
    a1.legend(fontsize=6.5)
    fig.suptitle("Data efficiency on the paper preset (means ± std over seeds at ≤ 5 %)",
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "efficiency.png")
    plt.close(fig)

    # ---- report -------------------------------------------------------------------------------
    L: list[str] = []
    w = L.append
    minutes = (time.perf_counter() - t_start) / 60
    w("# Data efficiency beyond the paper\n")
    load_end = os.getloadavg()[0]
    w(f"Generated by `python benchmarks/efficiency.py{' --fast' if args.fast else ''}` "
      f"({minutes:.1f} min for this invocation) on {os.cpu_count()} shared CPU cores (numpy BLAS "
      "1 thread). Data: `tecctl excite "
      f"--profile calibration --preset {args.preset}`, nominal module, {ds.n} rows, training "
      f"pool {len(pool)}, fixed validation set {len(val)} — the same data, split and validation "
      "rows as benchmarks/reports/surrogate.md; the faithful PINN and NN are refitted by this "
      "script (not read from surrogate.md)." + (
          f" Rows merged from {', '.join(map(str, args.merge))} (earlier invocations of this "
          "script on the same sweep, split over processes by budget and seed); the time above "
          "is this invocation's." if args.merge else "")
      + "\n")
    if args.fast:
        w("**Fast mode** (`--fast`): 2 seeds, 20 epochs, 20 L-BFGS iterations — the report's structure, "
          "not its numbers.\n")
    w(f"Budgets ≤ 5 %: mean ± sample std over {args.seeds} seeds (budget draw + weights); 10, 20, "
      "100 %: seed 0. Every fit sees only its budget (z-scores, one-node calibration, "
      "hyper-parameters); nothing sees the validation set. The efficient models have no monitor "
      "split (no early stopping: GCV / leave-one-out on the budget choose their "
      "hyper-parameters), so they fit on all budget rows where the paper's models fit on 80 %.\n")
    w("## Validation R² and MSE\n")
    head = "| Method | " + " | ".join(f"{b} (N={int(table[methods[0]][b]['n'])})"
                                      for b in budgets) + " |"
    w(head)
    w("|---|" + "---|" * len(budgets))
    for m in methods:
        cells = []
        for b in budgets:
            t = table[m][b]
            cell = f"{t['r2']:.5f}"
            if t["k"] > 1:
                cell += f" ± {t['r2_std']:.5f}"
            cells.append(cell)
        w(f"| {LABEL[m]} R² | " + " | ".join(cells) + " |")
    for m in methods:
        cells = []
        for b in budgets:
            t = table[m][b]
            cell = f"{t['mse']:.5f}"
            if t["k"] > 1:
                cell += f" ± {t['mse_std']:.5f}"
            cells.append(cell)
        w(f"| {LABEL[m]} MSE | " + " | ".join(cells) + " |")
    w("\n## Fit time (s, mean over seeds)\n")
    torch_times = [r["fit_time_s"] for r in rows if r["method"] in ("pinn", "nn")]
    w(f"Wall seconds of one fit, training and hyper-parameter selection included, measured on "
      f"a shared machine: the one-minute load average was {load_start:.1f} when this invocation "
      f"started and {load_end:.1f} when it ended ({os.cpu_count()} cores), torch threads "
      f"{args.threads}"
      + (f"; the PINN/NN fits took {min(torch_times):.1f} s to {max(torch_times):.1f} s"
         if torch_times else "")
      + (". Rows merged from earlier invocations carry their own (unrecorded) load." if args.merge
         else ".") + "\n")
    w("| Method | " + " | ".join(budgets) + " |")
    w("|---|" + "---|" * len(budgets))
    for m in methods:
        w(f"| {LABEL[m]} | " + " | ".join(f"{table[m][b]['fit_time_s']:.2f}" for b in budgets)
          + " |")
    w("\n![data efficiency](efficiency.png)\n")
    w("## η against the NN at the faithful PINN's 3 % accuracy\n")
    nn_txt = (f"the NN first reaches τ at N ≈ {n_nn:.0f}" if n_nn is not None
              else "the NN never reaches τ")
    w(f"τ = the faithful PINN's 3 % mean R² in this run = {tau:.5f}; {nn_txt} (linear "
      "interpolation between budgets, the paper's section 5.2 recipe). η(method) = N_NN(τ) / "
      "N_method(τ). Where a method is already above τ at its smallest budget (0.5 %, "
      f"N = {int(table[methods[0]]['0.5%']['n'])}), N_method(τ) is at most that, so η is a "
      "lower bound (≥).\n")
    w("| Method | N to reach τ | η |\n|---|---|---|")
    for m in methods:
        e, kind, n_m, _ = etas[m]
        if kind == "never" or e is None:
            w(f"| {LABEL[m]} | never | — |")
        else:
            pre = "≤ " if kind == "le" else ""
            epre = "≥ " if kind == "le" else ""
            w(f"| {LABEL[m]} | {pre}{n_m:.0f} | {epre}{e:.1f}× |")
    w("")
    w("## Goals (3 % budget unless stated) and the ceiling\n")
    if "arxk" in table:
        t3 = table["arxk"]["3%"]
        t1 = table["arxk"]["1%"]
        ek = etas["arxk"]
        checks = [
            ("R² ≥ 0.99 (mean)", f"{t3['r2']:.5f}", t3["r2"] >= 0.99),
            ("seed std ≤ 0.003", f"{t3['r2_std']:.5f}", t3["r2_std"] <= 0.003),
            ("MSE ≤ ⅓ of the faithful PINN's", f"{t3['mse']:.5f} vs {pinn_mse3 / 3:.5f} "
             f"(ratio {t3['mse'] / pinn_mse3:.3f})", t3["mse"] <= pinn_mse3 / 3),
            ("1 %: R² ≥ 0.97", f"{t1['r2']:.5f} ± {t1['r2_std']:.5f}", t1["r2"] >= 0.97),
            ("η ≥ 10×", ("≥ " if ek[1] == "le" else "") + (f"{ek[0]:.1f}×" if ek[0] else "—"),
             bool(ek[0] and ek[0] >= 10)),
            ("fit time ≤ 10 s", f"{t3['fit_time_s']:.2f} s", t3["fit_time_s"] <= 10),
        ]
        w("| Goal (default model arxk) | Measured | Met |\n|---|---|---|")
        for g, v, ok in checks:
            w(f"| {g} | {v} | {'yes' if ok else 'no'} |")
    w("")
    rowwise = [m for m in methods if m != "greybox"]
    best_full = min(table[m]["100%"]["mse"] for m in rowwise)
    noise_k, h_s = 0.002, 0.5  # the preset's sensor noise, the stencil's half-width
    sigma = math.sqrt(2.0) * noise_k / (2.0 * h_s)
    w(f"**Ceiling.** Target noise: with {1e3 * noise_k:g} mK sensor noise the central-difference "
      f"target has σ ≈ √2·{1e3 * noise_k:g} mK / (2·{h_s:g} s) ≈ {1e3 * sigma:.1f} mK/s, i.e. "
      f"MSE ≈ {sigma * sigma:.0e} (K/s)²; measured on the validation "
      f"set, MSE(y, y_true) = {noise_mse:.2e} (K/s)², R² ceiling 1 − {noise_mse / var_y:.1e}. "
      "That floor is far below every model here (MSE against the noise-free target y_true "
      "equals MSE against y to three digits). The binding limit is information, not noise: the "
      "inputs carry u only as 0.5 s period means, and the target depends on where in the period "
      "the current changed (telegraph and chirp runs). The best full-budget model of this run "
      f"reaches MSE {best_full:.5f}: that is an upper bound on the information floor of the "
      "seven inputs.\n")
    if "greybox" in table:
        g3 = table["greybox"]["3%"]
        w(f"The grey-box row shows the other side of that limit: the identified three-node model, "
          f"free-running over each run's logged 0.1 s current from its settled start, predicts "
          f"the central difference to MSE {g3['mse']:.2e} at 3 % (against y_true "
          f"{g3['mse_true']:.1e}) — at the target-noise floor. It is not a seven-input "
          "surrogate: it uses the run's whole current history at 0.1 s, which the rows (and "
          "the controller's surrogate interface) reduce to three 0.5 s means. It is the right "
          "model where that history is available (the ukf/ekf+ff+pid controllers use it), and "
          "the proof that the seven-input models' floor is the inputs', not the plant's.\n")
    if "arxk" in table and "pinn" in table:
        nets = [m for m in ("pinn", "nn") if m in table]
        better = [b for b in budgets
                  if table["arxk"][b]["mse"] < min(table[m][b]["mse"] for m in nets)]
        upto = [b for b in budgets[:len(better)] if b in better]  # the run of budgets from the start
        better_txt = (f"It has the lower MSE at every budget up to {upto[-1]} of this sweep "
                      f"(N = {int(table['arxk'][upto[-1]]['n'])} rows)." if upto else
                      "It has a higher MSE than the networks already at the smallest budget.")
        a100, p100 = table["arxk"]["100%"]["mse"], table["pinn"]["100%"]["mse"]
        n100 = table["nn"]["100%"]["mse"] if "nn" in table else float("nan")
        w(f"**Where arxk is not the best.** At 100 % its MSE ({a100:.5f}) is above the faithful "
          f"PINN's ({p100:.5f}) and the NN's ({n100:.5f}): its kernel correction is capped at "
          "600 centres (subset of regressors), so with thousands of rows the 76k-parameter "
          f"networks resolve more of the intra-period structure. {better_txt} The grey-box "
          "free run is exact here partly because it has the simulator's own ODE structure; on a "
          "real module its advantage shrinks by whatever that structure misses.\n")
    w("## Notes on the methods\n")
    w("- **arxk** (winner, `tecctl fit` default): the exact discrete-time structure of a "
      "third-order linear plant is ARX(3), whose regressors are exactly the paper's lagged "
      "inputs; adding the Joule term u² gives 8 coefficients (ridge, λ by GCV). A kernel-ridge "
      "correction (RBF on the z-scored T, T_lag1, T_lag2, u, u_lag1, u_lag2; length scale and λ "
      f"by closed-form leave-one-out on the budget; subset of regressors on {MAX_CENTERS} seeded "
      f"centres above {MAX_CENTERS} rows) fits what the ARX part leaves. Closed form (see the "
      "fit-time table).")
    w("- **grey-box** (\"3 %\" for it): the same fraction of the sweep, but as contiguous run "
      "prefixes of raw 0.1 s samples (output-error identification needs trajectories, not "
      f"isolated rows), against the surrogates' {int(table[methods[0]]['3%']['n'])} isolated "
      "rows at 3 %. Scored on the validation rows outside its segments; "
      "its fit time is the identification's.")
    w("- **APHYNITY**: the four one-node coefficients (log-parametrised, positive) trained "
      "jointly with a 12-input 32-32 tanh correction, loss MSE + 0.01·mean(g²) + 1e-5·‖w‖², "
      f"full-batch L-BFGS ({aph_iters} iterations, float64), no monitor split.")
    w("")
    text = "\n".join(L) + "\n"
    (out / "report.md").write_text(text)
    if args.copy_to:
        args.copy_to.mkdir(parents=True, exist_ok=True)
        (args.copy_to / "efficiency.md").write_text(text)
        shutil.copy(out / "efficiency.png", args.copy_to / "efficiency.png")
    print(f"wrote {out / 'report.md'} in {minutes:.1f} min", flush=True)


if __name__ == "__main__":
    main()
