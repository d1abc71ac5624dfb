"""``tecctl fit LOG LOG … [--workers N | --cluster ADDR]``: the batch edge over
:mod:`tecctl.batch` — a progress bar and one line per module on stderr, a summary at the end, and
a non-zero exit when any module failed."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from tecctl.commands.common import err_console, out_console, print_json
from tecctl.errors import ConfigError

BATCH_FAILED_EXIT = 1


def _line(r: Any) -> str:
    if not r.ok:
        return f"[red]✗ {r.serial}[/] failed: {r.error}"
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
              station: str | None, lot: str | None) -> None:
    from tecctl.acceptance import spec_option
    from tecctl.batch import FitOptions, run_batch

    if workers is not None and cluster is not None:
        raise ConfigError("--workers and --cluster exclude each other (the cluster has its own)")
    if workers is not None and workers < 1:
        raise ConfigError("--workers must be at least 1")
    spec = spec_option(accept)
    opts = FitOptions(budget=budget, model=model, seed=seed, max_epochs=max_epochs, lags=lags,
                      u_decimation=u_decimation, greybox=greybox,
                      plots=str(plots) if plots is not None else None,
                      accept=spec.to_dict() if spec is not None else None)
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

        results = run_batch(logs, out, opts, workers=workers or 1, cluster=cluster, db_path=db,
                            station=station, lot=lot, force=force, on_start=start, on_done=done)
    bad = [r for r in results if not r.ok]
    rejected = [r for r in results if r.ok and r.verdict not in (None, "pass")]
    if json_out:
        print_json({"out": str(out), "workers": workers, "cluster": cluster,
                    "modules": len(results), "fitted": len(results) - len(bad),
                    "failed": len(bad), "accepted": sum(r.verdict == "pass" for r in results),
                    "rejected": len(rejected),
                    "results": [{k: v for k, v in r.to_dict().items() if k != "summary"}
                                | {"models": {m: {"path": x["path"], "metrics": x["metrics"],
                                                  "tensors_sha256": x["tensors_sha256"]}
                                              for m, x in (r.summary or {}).get("models",
                                                                               {}).items()}}
                                for r in results]})
    else:
        t = Table(title=f"{len(results)} modules: {len(results) - len(bad)} fitted "
                        f"({sum(r.verdict == 'pass' for r in results)} accepted, "
                        f"{len(rejected)} rejected), {len(bad)} failed")
        for c in ("module", "result", "run", "model / error"):
            t.add_column(c, overflow="fold")
        for r in sorted(results, key=lambda r: r.serial):
            res = "failed" if not r.ok else (r.verdict or "fitted")
            t.add_row(r.serial, res, str(r.run_id or "—"), r.out if r.ok else (r.error or ""))
        out_console.print(t)
    if bad:
        err_console.print(f"[bold red]error:[/] {len(bad)} of {len(results)} modules failed: "
                          f"{', '.join(r.serial for r in bad)}", highlight=False)
        raise typer.Exit(BATCH_FAILED_EXIT)
    if rejected:  # every module fitted, but not every one is accepted: the worst verdict's code
        from tecctl.errors import VERDICT_EXIT

        raise typer.Exit(max(VERDICT_EXIT.get(r.verdict or "pass", 1) for r in rejected))
