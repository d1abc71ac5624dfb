"""``tecctl modules list|show``: what the calibration record knows about each module."""

from __future__ import annotations

import math
from typing import Annotated, Any

import typer
from rich.table import Table

from tecctl.commands.common import DbOpt, JsonOpt, error_edge, out_console, print_json
from tecctl.errors import ConfigError

app = typer.Typer(name="modules", help="Modules in the calibration record (tecctl.db).",
                  no_args_is_help=True, add_completion=False)


def _f(v: Any, fmt: str = ".4f") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    return format(v, fmt)


def fit_figures(fit: dict[str, Any] | None) -> dict[str, Any]:
    """Headline figures of a fit record: R² per model, grey-box mK, step settling (s)."""
    if fit is None:
        return {}
    m = fit.get("metrics") or {}
    r2 = {v: x.get("r2") for v, x in m.items() if isinstance(x, dict) and "r2" in x}
    return {"r2": r2, "greybox_rmse_mk": (m.get("greybox") or {}).get("validation_rmse_mk"),
            "settling_s": (m.get("closed_loop") or {}).get("settling_s")}


@app.command("list")
def list_modules(lot: Annotated[str | None, typer.Option(help="Only this lot.")] = None,
                 db: DbOpt = None, json_out: JsonOpt = False) -> None:
    """One line per module: lot, sweeps, the standing fit and its verdict."""
    from tecctl.db import CalibrationDB

    with error_edge(), CalibrationDB(db) as cdb:
        rows = cdb.modules(lot)
        if json_out:
            print_json([{"serial": r["serial"], "lot": r["lot"], "sweeps": r["sweeps"],
                         "fits": r["fits"], "failed_runs": r["failed_runs"],
                         "last_sweep": r["last_sweep"],
                         "fit_run": r["fit"]["id"] if r["fit"] else None,
                         "fitted_at": r["fit"]["finished_at"] if r["fit"] else None,
                         "station": r["fit"]["station"] if r["fit"] else None,
                         "verdict": r["fit"]["verdict"] if r["fit"] else None,
                         "failed_checks": (r["fit"]["acceptance"] or {}).get("failed", [])
                         if r["fit"] else [], **fit_figures(r["fit"])} for r in rows])
            return
        t = Table(box=None, title=f"{len(rows)} modules in {cdb.path}" + (f", lot {lot}" if lot else ""))
        for c in ("module", "lot", "sweeps", "fits", "fitted (UTC)", "R²", "GB mK", "settle s",
                  "verdict"):
            t.add_column(c, justify="left" if c in ("module", "lot", "fitted (UTC)",
                                                     "verdict") else "right",
                         no_wrap=c != "verdict", min_width=12 if c == "verdict" else None)
        for r in rows:
            fit = r["fit"]
            fig = fit_figures(fit)
            verdict = "—" if fit is None else (fit["verdict"] or "none")
            if fit is not None and fit["verdict"] == "fail":
                verdict = "FAIL " + ", ".join(c.split("[")[0] for c in
                                              (fit["acceptance"] or {}).get("failed", []))
            t.add_row(r["serial"], r["lot"] or "—", str(r["sweeps"]), str(r["fits"]),
                      fit["finished_at"][:16].replace("T", " ") if fit else "—",
                      " ".join(_f(x, ".3f") for x in fig.get("r2", {}).values()) or "—",
                      _f(fig.get("greybox_rmse_mk"), ".2f"), _f(fig.get("settling_s"), ".2f"),
                      verdict)
        out_console.print(t)


@app.command("show")
def show(serial: Annotated[str, typer.Argument(help="Module serial number.")],
         db: DbOpt = None, json_out: JsonOpt = False) -> None:
    """Every recorded run of one module: sweeps, fits (verdicts, failed checks), control runs."""
    from tecctl.db import CalibrationDB
    from tecctl.serials import validate_serial

    with error_edge():
        validate_serial(serial)  # before the record is opened (or created)
        with CalibrationDB(db) as cdb:
            _show(cdb, serial, json_out)


def _show(cdb: Any, serial: str, json_out: bool) -> None:
    """The body of ``modules show`` over an open record ``cdb``."""
    mod = cdb.module(serial)
    if mod is None:
        raise ConfigError(f"module {serial} is not in {cdb.path}")
    runs = cdb.runs(serial)
    if json_out:
        print_json({"module": mod, "runs": runs})
        return
    out_console.print(f"[bold]{serial}[/]  lot {mod['lot'] or '—'}  first seen "
                      f"{mod['first_seen'][:19]}  last {mod['last_seen'][:19]}  ({cdb.path})")
    for r in runs:
        verdict = f"  verdict {r['verdict']}" if r["verdict"] else ""
        if r["verdict"] == "fail":
            verdict += " (" + ", ".join((r["acceptance"] or {}).get("failed", [])) + ")"
        sup = f"  (superseded by run {r['superseded_by']})" if r.get("superseded_by") else ""
        status = r["status"] + (f": {r['error']}" if r["error"] else "")
        out_console.print(f"run {r['id']:<4} {r['kind']:<7} {r['finished_at'][:19]}  "
                          f"{r['station']}  {status}{verdict}{sup}", highlight=False,
                          markup=False, soft_wrap=True)
        lines = []
        if r["log_path"]:
            lines.append(f"sweep {r['log_path']}  sha256 {(r['log_sha256'] or '')[:16]}")
        if r["model_path"]:
            lines.append(f"model {r['model_path']}  sha256 {(r['model_sha256'] or '')[:16]}")
        if r["kind"] == "fit" and r["status"] == "ok":
            fig = fit_figures(r)
            what = (f"budget {r['budget']}  R² "
                    + " ".join(f"{v} {_f(x)}" for v, x in fig.get("r2", {}).items()))
            if fig.get("greybox_rmse_mk") is not None:
                what += f"  grey-box {_f(fig['greybox_rmse_mk'], '.2f')} mK"
            if fig.get("settling_s") is not None:
                what += f"  step settling {_f(fig['settling_s'], '.2f')} s"
            lines.append(what)
        elif r["kind"] == "control":
            lines.append(", ".join(f"{k} settling {_f(v.get('settling_s'), '.2f')} s"
                                   for k, v in r["metrics"].items() if isinstance(v, dict)))
        for ln in lines:
            out_console.print(f"           {ln}", highlight=False, markup=False,
                              soft_wrap=True)
