"""``tecctl fit``: fit a module's surrogate (the paper's PINN / PhysFeat / NN) on a data budget."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.progress import (
    BarColumn,
    Progress,
    TaskID,
    TaskProgressColumn,
    TextColumn,
    TimeElapsedColumn,
)
from rich.table import Table

from tecctl.commands.common import (
    SEED,
    DbOpt,
    JsonOpt,
    LotOpt,
    StationOpt,
    err_console,
    error_edge,
    out_console,
    print_json,
)
from tecctl.fitting import MODEL_CHOICES
from tecctl.inputs import option_check

if TYPE_CHECKING:
    from tecctl.fitting import FitProgress, FitSummary

__all__ = ["MODEL_CHOICES", "fit", "verdict_line"]


def fit(
    logs: Annotated[list[Path], typer.Argument(
        help="Sweep log directories written by `tecctl excite`; several (runs/*) fit a batch, "
             "each into OUT/<serial>.", metavar="LOG...")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Model directory to write.")],
    budget: Annotated[str, typer.Option(
        "--budget", "-b", help="Training budget: a percentage of the training pool (3%), a "
                               "sample count (293), or a sweep time (120s, 2min: what the "
                               "sweep's first 120 s hold, grey-box included).")] = "100%",
    model: Annotated[str, typer.Option(
        "--model", help="arxk (default: ARX + kernel correction, see README 'Data efficiency "
                        "beyond the paper'), arx, ridge, pinn, physfeat, nn, or both (pinn and nn "
                        "into OUT/pinn and OUT/nn).")] = "arxk",
    seed: Annotated[int, typer.Option(callback=SEED,
        help="Seed of the budget draw and the weights.")] = 0,
    max_epochs: Annotated[int, typer.Option(callback=option_check("--max-epochs", ge=1, le=1_000_000),
        help="Epoch cap (the paper's 1000).")] = 1000,
    threads: Annotated[int, typer.Option(callback=option_check("--threads", ge=1, le=1024),
        help="torch CPU threads.")] = 2,
    plots: Annotated[Path | None, typer.Option(
        help="Write the scatter (Fig. 2) and correction (Fig. 4) PNGs here.")] = None,
    no_lags: Annotated[bool, typer.Option(
        "--no-lags", help="Ablation: drop the lagged inputs (paper section 5.3).")] = False,
    u_decimation: Annotated[str, typer.Option(
        help="How u is decimated: mean (over the held 0.5 s period) or point (the instant).")
                            ] = "mean",
    force: Annotated[bool, typer.Option(help="Overwrite a non-empty output directory.")] = False,
    refit: Annotated[bool, typer.Option(
        "--refit", help="Fit again a module whose model is current (the same sweep content and "
                        "fit settings as its recorded fit), which a batch skips; the earlier "
                        "fit is superseded and its output replaced, as with --force.")] = False,
    no_greybox: Annotated[bool, typer.Option(
        "--no-greybox", help="Skip identifying the three-node grey-box model (for `tecctl control "
                             "--estimator`; it costs seconds).")] = False,
    json_out: JsonOpt = False,
    workers: Annotated[int | None, typer.Option(
        callback=option_check("--workers", ge=1, le=1024),
        help="Batch: fit in N local worker processes (one torch thread each).")] = None,
    cluster: Annotated[str | None, typer.Option(
        callback=option_check("--cluster"),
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
        if len(logs) > 1 or workers is not None or cluster is not None:  # api.fit_batch
            from tecctl.commands.fitbatch import fit_batch

            fit_batch(logs, out, budget=budget, model=model, seed=seed, max_epochs=max_epochs,
                      plots=plots, lags=not no_lags, u_decimation=u_decimation,
                      greybox=not no_greybox, force=force, json_out=json_out, workers=workers,
                      cluster=cluster, accept=accept, db=db, station=station, lot=lot,
                      refit=refit)
            return
        from tecctl import api

        with _stage_bar(json_out) as progress:
            summary = api.fit(logs[0], out, budget, model, seed=seed, max_epochs=max_epochs,
                              lags=not no_lags, u_decimation=u_decimation,
                              greybox=not no_greybox, plots=plots, threads=threads,
                              accept=accept, force=force, refit=refit, station=station,
                              lot=lot, record=db if db is not None else api.DEFAULT_RECORD,
                              progress=progress)
        for line in summary.warnings:
            err_console.print(f"warning: {line}", highlight=False, soft_wrap=True, markup=False)
        rec = summary.record
        from tecctl.errors import VERDICT_EXIT

        code = VERDICT_EXIT.get(summary.verdict or "pass", 1)  # not accepted: non-zero
        if json_out:
            print_json({**summary.to_dict(), "record": rec,
                        "record_run": None if rec is None else rec.get("run")}, command="fit")
            if code:
                raise typer.Exit(code)
            return
        _table(summary)
        out_console.print(verdict_line(summary.acceptance, rec))
        gb = summary.greybox
        if gb is not None and "validation_rmse_mk" in gb:
            state = "validated" if summary.greybox_ok else "[yellow]NOT validated[/]"
            out_console.print(
                f"grey-box three-node model ({state}): free-run validation RMSE "
                f"{gb['validation_rmse_mk']:.2f} mK on {gb['holdout_runs']} "
                f"held-out runs, {100 * gb['fraction_used']:.1f} % of the sweep in "
                f"{gb['segments']} segments, {gb['fit_time_s']:.1f} s")
        if code:
            raise typer.Exit(code)


@contextmanager
def _stage_bar(json_out: bool) -> Iterator[FitProgress]:
    """A rich progress bar on stderr, one row per stage of the fit (transient under --json)."""
    with Progress(TextColumn("[bold]{task.description}[/]"), BarColumn(), TaskProgressColumn(),
                  TimeElapsedColumn(), console=err_console, transient=json_out,
                  disable=not err_console.is_terminal and json_out) as bar:
        rows: dict[str, TaskID] = {}

        def show(stage: str, fraction: float) -> None:
            if stage == "done":  # every row is complete by then
                return
            if stage not in rows:
                rows[stage] = bar.add_task(stage, total=1.0)
            bar.update(rows[stage], completed=fraction)

        try:
            yield show
        except BaseException:
            bar.live.transient = True  # a failed fit leaves its one error line, not the bar
            raise


def verdict_line(acceptance: dict[str, Any] | None, record: dict[str, Any] | None) -> str:
    """One line: the acceptance verdict and where the fit was recorded."""
    where = f" (recorded as run {record['run']} in {record['db']})" if record else ""
    if acceptance is None:
        return f"no acceptance spec evaluated{where}"
    name, verdict = acceptance["spec"]["name"], acceptance["verdict"]
    skipped = acceptance.get("skipped") or []
    unchecked = f" ({len(skipped)} skipped: {', '.join(skipped)})" if skipped else ""
    if verdict == "pass":
        return f"[green]accepted[/] by spec {name}{unchecked}{where}"
    if verdict == "model-unidentified":
        return (f"[yellow]MODEL NOT IDENTIFIED[/] (spec {name}; the module may be fine): "
                f"failed {', '.join(acceptance['failed']) or 'nothing'}{unchecked}{where}")
    if verdict == "unchecked":
        return f"[yellow]NOT CHECKED[/]: no check of spec {name} could run{unchecked}{where}"
    return (f"[yellow]REJECTED[/] by spec {name}: failed "
            f"{', '.join(acceptance['failed'])}{where}")


def _table(summary: FitSummary) -> None:
    from rich import box

    results = summary.models
    truth = all("r2_true" in r.metrics for r in results.values())  # a simulator's sweep

    t = Table(title="validation set (RMSE, MAE, |corr| in K/s; R² true: noise-free target)",
              box=box.SIMPLE_HEAD, padding=(0, 1))
    cols = ["model", "N", "MSE", "RMSE", "MAE", "R²", "|corr|", "phys R²"]
    if truth:
        cols += ["R² true"]
    for c in cols:
        t.add_column(c, justify="left" if c == "model" else "right", no_wrap=True)
    for v, r in results.items():
        m = r.metrics
        row = [v, str(r.budget["n"]), f"{m['mse']:.4f}", f"{m['rmse_ks']:.4f}",
               f"{m['mae_ks']:.4f}", f"{m['r2']:.4f}", f"{m['mean_abs_correction_ks']:.2f}",
               f"{m['physics_r2']:.4f}"]
        if truth:
            row.append(f"{m['r2_true']:.4f}")
        t.add_row(*row)
    out_console.print(t)
    for v, r in results.items():
        out_console.print(f"wrote {v} model to {r.path} ({r.epochs} epochs, best "
                          f"{r.best_epoch}, {r.metrics['fit_time_s']:.1f} s)")
