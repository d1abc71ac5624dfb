"""``tecctl fit``: fit a module's surrogate (the paper's PINN / PhysFeat / NN) on a data budget."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from tecctl.commands.common import (
    DbOpt,
    JsonOpt,
    LotOpt,
    StationOpt,
    err_console,
    error_edge,
    out_console,
    print_json,
)
from tecctl.errors import ConfigError

MODEL_CHOICES = ("arxk", "arx", "ridge", "pinn", "physfeat", "nn", "both")


def fit(
    logs: Annotated[list[Path], typer.Argument(
        help="Sweep log directories written by `tecctl excite`; several (runs/*) fit a batch, "
             "each into OUT/<serial>.", metavar="LOG...")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Model directory to write.")],
    budget: Annotated[str, typer.Option(
        "--budget", "-b", help="Training budget: a percentage of the training pool (3%) or a "
                               "sample count (293).")] = "100%",
    model: Annotated[str, typer.Option(
        "--model", help="arxk (default: ARX + kernel correction, see README 'Data efficiency "
                        "beyond the paper'), arx, ridge, pinn, physfeat, nn, or both (pinn and nn "
                        "into OUT/pinn and OUT/nn).")] = "arxk",
    seed: Annotated[int, typer.Option(help="Seed of the budget draw and the weights.")] = 0,
    max_epochs: Annotated[int, typer.Option(help="Epoch cap (the paper's 1000).")] = 1000,
    threads: Annotated[int, typer.Option(help="torch CPU threads.")] = 2,
    plots: Annotated[Path | None, typer.Option(
        help="Write the scatter (Fig. 2) and correction (Fig. 4) PNGs here.")] = None,
    no_lags: Annotated[bool, typer.Option(
        "--no-lags", help="Ablation: drop the lagged inputs (paper section 5.3).")] = False,
    u_decimation: Annotated[str, typer.Option(
        help="How u is decimated: mean (over the held 0.5 s period) or point (the instant).")
                            ] = "mean",
    force: Annotated[bool, typer.Option(help="Overwrite a non-empty output directory.")] = False,
    no_greybox: Annotated[bool, typer.Option(
        "--no-greybox", help="Skip identifying the three-node grey-box model (for `tecctl control "
                             "--estimator`; it costs seconds).")] = False,
    json_out: JsonOpt = False,
    workers: Annotated[int | None, typer.Option(
        help="Batch: fit in N local worker processes (one torch thread each).")] = None,
    cluster: Annotated[str | None, typer.Option(
        help="Batch: fit on this Dask distributed scheduler (tcp://host:8786).")] = None,
    accept: Annotated[str | None, typer.Option(
        help="Acceptance spec (TOML path or built-in name; default the shipped 'default'; "
             "'none' skips acceptance).", envvar="TECCTL_ACCEPT")] = None,
    db: DbOpt = None,
    station: StationOpt = None,
    lot: LotOpt = None,
) -> None:
    """Fit the surrogate dT/dt = f_physics(T, u) + g(x) of one module on a data budget.

    The sweep is decimated to 0.5 s, lagged (Δ = 0.5 s) and split 80/20 with a fixed seed; the
    validation 20 % is never used for fitting. Metrics are on that validation set.

    Unless --no-greybox, the three-node grey-box model is identified from the same sweep on the
    same budget fraction (contiguous run prefixes, seeded by --seed; 20 % of the runs held out for
    its free-run validation) and stored as the "greybox" entry of each model's meta.json.
    """
    with error_edge():
        if model not in MODEL_CHOICES:
            raise ConfigError(f"--model {model!r}: choose one of {', '.join(MODEL_CHOICES)}")
        if max_epochs < 1:
            raise ConfigError("--max-epochs must be at least 1")
        if threads < 1:
            raise ConfigError("--threads must be at least 1")
        if len(logs) > 1 or workers is not None or cluster is not None:  # tecctl.batch
            from tecctl.commands.fitbatch import fit_batch

            fit_batch(logs, out, budget=budget, model=model, seed=seed, max_epochs=max_epochs,
                      plots=plots, lags=not no_lags, u_decimation=u_decimation,
                      greybox=not no_greybox, force=force, json_out=json_out, workers=workers,
                      cluster=cluster, accept=accept, db=db, station=station, lot=lot)
            return
        log = logs[0]
        from tecctl.log import load_log
        from tecctl.surrogate.artifact import prepare_out
        from tecctl.surrogate.features import build_dataset, parse_budget, train_val_split

        sweep = load_log(log)
        ds = build_dataset(sweep, u_mode=u_decimation)
        pool_n = len(train_val_split(ds.n)[0])
        n_budget = parse_budget(budget, pool_n)  # fail fast, before touching --out
        from tecctl.commands.fitbatch import SingleFitRecord, verdict_line

        record = SingleFitRecord(log, accept, db, station, lot, force)  # refit / changed sweep
        if out.exists() and (not out.is_dir() or any(out.iterdir())) and not force:
            raise ConfigError(f"output {out} exists and is not empty (use --force to overwrite)")

        from tecctl.surrogate.artifact import save_model
        from tecctl.surrogate.efficient import EFFICIENT_VARIANTS, fit_and_save
        from tecctl.surrogate.infer import NumpySurrogate
        from tecctl.surrogate.train import TrainConfig, fit_surrogate

        variants = ["pinn", "nn"] if model == "both" else [model]
        prepare_out(out, force)
        cfg = TrainConfig(max_epochs=max_epochs)
        greybox, gb_summary = (None, None) if no_greybox else _identify(sweep, n_budget / pool_n,
                                                                        seed)
        results: dict[str, Any] = {}
        for v in variants:
            dest = out / v if model == "both" else out
            if v in EFFICIENT_VARIANTS:  # closed-form fit, no epochs (tecctl.surrogate.efficient)
                results[v] = fit_and_save(ds, v, budget, seed, not no_lags, dest, greybox, plots)
                continue
            with Progress(TextColumn(f"[bold]fit {v}[/]"), BarColumn(),
                          TextColumn("epoch {task.completed}/{task.total}"),
                          TextColumn("{task.description}"), TimeElapsedColumn(),
                          console=err_console, transient=json_out,
                          disable=not err_console.is_terminal and json_out) as bar:
                task = bar.add_task("", total=max_epochs)

                def show(epoch: int, total: int, mon: float, best: float) -> None:
                    bar.update(task, completed=epoch,  # noqa: B023 (called inside this loop)
                               description=f"monitor loss {mon:.3e} (best {best:.3e})")

                res = fit_surrogate(ds, v, budget, seed=seed, lags=not no_lags, config=cfg,
                                    progress=show, threads=threads)
                bar.update(task, completed=max_epochs)
            save_model(res, dest, force=True, greybox=greybox)
            written: list[str] = []
            if plots is not None:
                from tecctl.surrogate.plots import fit_plots

                written = [str(p) for p in fit_plots(res, ds, NumpySurrogate.load(dest), plots)]
            results[v] = {"path": str(dest), "variant": v, "features": res.features,
                          "parameters": res.history["parameters"], "budget": res.budget,
                          "epochs": res.history["epochs"], "best_epoch": res.history["best_epoch"],
                          "metrics": res.metrics, "plots": written}
        summary = {"log": str(log), "out": str(out), "module": ds.source.get("module"),
                   "seed": seed, "lags": not no_lags, "models": results, "greybox": gb_summary}
        summary.update(record.finish(summary, out, sweep.meta, plots, budget))
        if json_out:
            print_json(summary)
            return
        _table(results, ds.y_true is not None)
        out_console.print(verdict_line(summary))
        if gb_summary is not None and gb_summary.get("ok"):
            out_console.print(
                f"grey-box three-node model: free-run validation RMSE "
                f"{gb_summary['validation_rmse_mk']:.2f} mK on {gb_summary['holdout_runs']} "
                f"held-out runs, {100 * gb_summary['fraction_used']:.1f} % of the sweep in "
                f"{gb_summary['segments']} segments, {gb_summary['fit_time_s']:.1f} s")


def _identify(sweep: Any, fraction: float, seed: int) -> tuple[dict[str, Any] | None,
                                                                 dict[str, Any]]:
    """Identify the grey-box model on ``fraction`` of the sweep: (the artifact's entry, the
    report). Failure or parameters at their bounds is a one-line warning, never an error."""
    import math
    import time

    from tecctl.estimate.greybox import identify

    t0 = time.perf_counter()
    try:
        res = identify(sweep, budget=None if fraction >= 1.0 else fraction, seed=seed)
    except (ValueError, RuntimeError, FloatingPointError, np.linalg.LinAlgError) as exc:
        err_console.print(f"warning: grey-box identification failed ({exc}); stored none")
        return None, {"ok": False, "error": str(exc)}
    took = time.perf_counter() - t0
    fit, ident = res.fit, res.identifiability
    if fit.get("at_bounds"):
        err_console.print(f"warning: grey-box parameters at their bounds: "
                          f"{', '.join(fit['at_bounds'])} (the sweep may not excite them)")
    elif not math.isfinite(res.validation_rmse_mk):
        err_console.print("warning: grey-box model not validated (no held-out run in this sweep)")
    summary = {
        "ok": True, "validation_rmse_mk": res.validation_rmse_mk,
        "validation_rmse_truth_mk": fit.get("validation_rmse_truth_mk"),
        "train_rmse_mk": fit.get("train_rmse_mk"), "fraction_used": res.fraction_used,
        "segments": len(fit.get("segments", [])), "holdout_runs": len(fit.get("holdout_runs", [])),
        "fixed": sorted(ident.get("fixed", {})),
        "regularised": ident.get("regularised", {}).get("weakly_identified", []),
        "prior_sigma_log": ident.get("regularised", {}).get("sigma_log"),
        "unidentifiable_directions": ident.get("all_params", {}).get(
            "unidentifiable_directions", []),
        "at_bounds": fit.get("at_bounds", []), "param_errors": res.param_errors,
        "params": res.params.to_dict(), "fit_time_s": took,
    }
    return res.to_dict(), summary


def _table(results: dict[str, Any], truth: bool) -> None:
    from rich import box

    t = Table(title="validation set (RMSE, MAE, |corr| in K/s; R² true: noise-free target)",
              box=box.SIMPLE_HEAD, padding=(0, 1))
    cols = ["model", "N", "MSE", "RMSE", "MAE", "R²", "|corr|", "phys R²"]
    if truth:
        cols += ["R² true"]
    for c in cols:
        t.add_column(c, justify="left" if c == "model" else "right", no_wrap=True)
    for v, r in results.items():
        m = r["metrics"]
        row = [v, str(r["budget"]["n"]), f"{m['mse']:.4f}", f"{m['rmse_ks']:.4f}",
               f"{m['mae_ks']:.4f}", f"{m['r2']:.4f}", f"{m['mean_abs_correction_ks']:.2f}",
               f"{m['physics_r2']:.4f}"]
        if truth:
            row.append(f"{m['r2_true']:.4f}")
        t.add_row(*row)
    out_console.print(t)
    for v, r in results.items():
        out_console.print(f"wrote {v} model to {r['path']} ({r['epochs']} epochs, best "
                          f"{r['best_epoch']}, {r['metrics']['fit_time_s']:.1f} s)")
