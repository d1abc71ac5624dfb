"""``tecctl fit LOG LOG … [--workers N | --cluster ADDR]``: the batch edge over
:func:`tecctl.api.fit_batch` — a progress bar and one line per module on stderr, a summary at
the end, and a non-zero exit when any module failed or was not accepted."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from tecctl.commands.common import err_console, out_console, print_json

BATCH_FAILED_EXIT = 1


def _line(r: Any) -> str:
    if not r.ok:
        return f"[red]✗ {r.serial}[/] failed: {r.error}"
    if r.skipped:
        verdict = "" if r.verdict is None else f", verdict {r.verdict}"
        return (f"[dim]= {r.serial} current: fit run {r.run_id}{verdict}, model {r.out} "
                "(same sweep and settings; --refit fits it again)[/]")
    figs = []
    for v, m in (r.summary or {}).get("models", {}).items():
        figs.append(f"{v} R² {m['metrics']['r2']:.4f}")
    gb = (r.summary or {}).get("greybox") or {}
    if math.isfinite(gb.get("validation_rmse_mk", math.nan)):
        figs.append(f"grey-box {gb['validation_rmse_mk']:.2f} mK"
                    + ("" if gb.get("ok") else " (NOT validated)"))
    cl = (r.acceptance or {}).get("closed_loop") or {}
    if cl:
        figs.append(f"settle {cl.get('settling_s', math.nan):.2f} s")
    verdict = "" if r.verdict is None else (
        " [green]pass[/]" if r.verdict == "pass" else
        f" [yellow]{r.verdict.upper()}[/] ({', '.join(r.failed_checks)})")
    return (f"[green]✓ {r.serial}[/]{verdict}  {', '.join(figs)}  "
            f"[dim]{r.elapsed_s or 0:.1f} s on {r.worker}, run {r.run_id}[/]")


def fit_batch(logs: list[Path], out: Path, *, budget: str, model: str, seed: int,
              max_epochs: int, plots: Path | None, lags: bool, u_decimation: str,
              greybox: bool, force: bool, json_out: bool, workers: int | None,
              cluster: str | None, accept: str | None, db: str | None,
              station: str | None, lot: str | None, refit: bool = False) -> None:
    """The batch through :func:`tecctl.api.fit_batch`: its progress and one line per module on
    stderr, the summary (table or ``--json``) on stdout, the exit code from the summary."""
    from tecctl import api

    where = f"on {cluster}" if cluster else f"in {workers or 1} worker process(es)"
    with Progress(TextColumn(f"[bold]fit batch[/] {where}"), BarColumn(), MofNCompleteColumn(),
                  TextColumn("{task.description}"), TimeElapsedColumn(), console=err_console,
                  transient=json_out, disable=not err_console.is_terminal and json_out) as bar:
        task = bar.add_task("", total=None)
        failed = [0]

        def start(n: int) -> None:
            bar.update(task, total=n)

        def done(r: Any) -> None:
            failed[0] += not r.ok
            bar.console.print(_line(r), highlight=False, soft_wrap=True)
            for w in r.warnings:  # the worker only returned them: shown here, once per module
                bar.console.print(f"warning: {r.serial}: {w}", highlight=False, soft_wrap=True,
                                  markup=False)
            bar.update(task, advance=1, description=f"{failed[0]} failed" if failed[0] else "")

        batch = api.fit_batch(logs, out, budget, model, seed=seed, max_epochs=max_epochs,
                              lags=lags, u_decimation=u_decimation, greybox=greybox,
                              plots=plots, accept=accept, workers=workers, cluster=cluster,
                              force=force, refit=refit, station=station, lot=lot,
                              record=db if db is not None else api.DEFAULT_RECORD,
                              on_start=start, on_done=done)
    results, bad, rejected = batch.results, batch.failed, batch.rejected
    if json_out:
        print_json(batch.to_dict(), command="fit-batch")
    else:
        current = f"{len(batch.skipped)} current (skipped), " if batch.skipped else ""
        t = Table(title=f"{len(results)} modules: {len(batch.fitted)} fitted, {current}"
                        f"{len(batch.accepted)} accepted, {len(rejected)} rejected, "
                        f"{len(bad)} failed")
        for c in ("module", "result", "run", "model"):
            t.add_column(c, overflow="fold")
        for r in sorted(results, key=lambda r: r.serial):
            # a failed module's error was its line above: once is enough
            res = "failed" if not r.ok else (r.verdict or "fitted") + (
                " (current)" if r.skipped else "")
            t.add_row(r.serial, res, str(r.run_id or "—"), r.out if r.ok else "—")
        out_console.print(t)
    if bad:
        err_console.print(f"[bold red]error:[/] {len(bad)} of {len(results)} modules failed: "
                          f"{', '.join(r.serial for r in bad)}", highlight=False)
        raise typer.Exit(BATCH_FAILED_EXIT)
    if rejected:  # every module fitted, but not every one is accepted: the worst verdict's code
        from tecctl.errors import VERDICT_EXIT

        # a rejected module first: the one a line must not ship, whatever else the batch holds
        verdicts = {r.verdict for r in rejected}
        raise typer.Exit(next((VERDICT_EXIT[v] for v in ("reject", "model-unidentified",
                                                          "unchecked") if v in verdicts), 1))
