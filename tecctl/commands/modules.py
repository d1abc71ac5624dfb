"""``tecctl modules list|show|retire|unretire|correct|export``: what the calibration record knows
about each module, and the few changes a line makes to it (a module taken off the line, a serial
that was wrong), and its export for the MES."""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.table import Table

from tecctl.commands.common import (
    DbOpt,
    JsonOpt,
    err_console,
    error_edge,
    out_console,
    print_json,
)
from tecctl.errors import ConfigError
from tecctl.inputs import option_check

AllOpt = Annotated[bool, typer.Option("--all", help="Include retired modules.")]
SerialArg = Annotated[str, typer.Argument(help="Module serial number.")]
ReasonOpt = Annotated[str | None, typer.Option(help="Why (kept in the record).",
                                               callback=option_check("--reason"))]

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
                 all_: AllOpt = False, db: DbOpt = None, json_out: JsonOpt = False) -> None:
    """One line per module: lot, sweeps, the standing fit and its verdict (retired modules only
    with --all)."""
    from tecctl.db import CalibrationDB

    with error_edge(), CalibrationDB(db) as cdb:
        rows = cdb.modules(lot, retired=all_)
        if json_out:
            print_json({"modules": [{"module": r["serial"], "lot": r["lot"], "sweeps": r["sweeps"],
                         "fits": r["fits"], "failed_runs": r["failed_runs"],
                         "last_sweep": r["last_sweep"],
                         "fit_run": r["fit"]["id"] if r["fit"] else None,
                         "fitted_at": r["fit"]["finished_at"] if r["fit"] else None,
                         "station": r["fit"]["station"] if r["fit"] else None,
                         "verdict": r["fit"]["verdict"] if r["fit"] else None,
                         "failed_checks": (r["fit"]["acceptance"] or {}).get("failed", [])
                         if r["fit"] else [], "retired_at": r["retired_at"],
                         **fit_figures(r["fit"]),
                         "needs_recalibration": r.get("alert") is not None,
                         "alert": r.get("alert")} for r in rows]}, command="modules list")
            return
        t = Table(box=None, title=f"{len(rows)} modules in {cdb.path}" + (f", lot {lot}" if lot else ""),
                  caption="R²: each surrogate's validation R²; GB mK: the grey-box model's "
                          "free-run RMSE; settle s: the acceptance step's settling time",
                  caption_justify="left")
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
            if r["retired_at"] is not None:
                verdict += " (retired)"
            if r.get("alert") is not None:
                verdict += ", NEEDS RECALIBRATION"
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


#: where a run's detail lines start (under its kind), and each wrapped line of an entry
DETAIL = " " * 11
HANG = "  "


def _put(text: str, hang: str = HANG, indent: str = "") -> None:
    """One entry of ``modules show``, wrapped to the terminal with its continuations indented
    by ``hang``: no line runs past the width (80 columns: a long path or a station name wraps,
    and the layout of the entries stays)."""
    import textwrap

    width = max(out_console.width, 40)
    for line in textwrap.wrap(text, width=width, initial_indent=indent,
                              subsequent_indent=indent + hang, break_long_words=True,
                              break_on_hyphens=False) or [""]:
        out_console.print(line, highlight=False, markup=False, soft_wrap=True)


def _when(iso: str | None) -> str:
    """A record timestamp as the tables show it: ``YYYY-MM-DD HH:MM:SS`` (UTC)."""
    return "—" if not iso else iso[:19].replace("T", " ")


def _show(cdb: Any, serial: str, json_out: bool) -> None:
    """The body of ``modules show`` over an open record ``cdb``."""
    mod = cdb.module(serial)
    if mod is None:
        raise ConfigError(f"module {serial} is not in {cdb.path}")
    from tecctl.db import tunes

    runs, tuned = cdb.runs(serial), tunes(cdb, serial)
    alert = cdb.active_alert(serial)
    versions = cdb.model_versions(serial)
    if json_out:
        print_json({"module": mod, "runs": runs, "corrections": cdb.corrections(serial),
                    "tunes": tuned, "needs_recalibration": alert is not None, "alert": alert,
                    "model_versions": versions}, command="modules show")
        return
    # minutes here (as `modules list`), so the header holds on one line at 80 columns
    _put(f"{serial}  lot {mod['lot'] or '—'}  first seen {_when(mod['first_seen'])[:16]}  "
         f"last {_when(mod['last_seen'])[:16]}")
    _put(f"record {cdb.path} (times in UTC)")
    if mod.get("retired_at") is not None:
        _put(f"RETIRED {_when(mod['retired_at'])}"
             + (f" ({mod['retired_reason']})" if mod.get("retired_reason") else ""))
    for c in cdb.corrections(serial):
        _put(f"serial corrected {c['old_serial']} -> {c['new_serial']} on "
             f"{_when(c['corrected_at'])} at {c['station']} ({c['runs']} runs)"
             + (f": {c['reason']}" if c["reason"] else ""))
    if alert is not None:
        ev = alert["evidence"]
        hours = ev.get("operating_hours")
        _put(f"NEEDS RECALIBRATION (raised {_when(alert['raised_at'])} by run {alert['run_id']}"
             + (f", at {hours:.0f} operating hours" if hours is not None else "")
             + f"): {ev.get('reason', '')}")
    for v in versions:
        val = (v["change"].get("validation") or {})
        b, a = val.get("before") or {}, val.get("after") or {}
        _put(f"model version {v['version']} ({v['kind']}, run {v['run_id']}, "
             f"{_when(v['created_at'])}): free run {_f(b.get('free_run_mk'), '.1f')} -> "
             f"{_f(a.get('free_run_mk'), '.1f')} mK on the held-back window")
    for r in runs:
        verdict = f"  verdict {r['verdict']}" if r["verdict"] else ""
        if r["verdict"] == "fail":
            acc = r["acceptance"] or {}
            # the failed checks; none failed (every model check skipped): the spec's verdict
            verdict += f" ({', '.join(acc.get('failed', [])) or acc.get('verdict') or '?'})"
        sup = f"  (superseded by run {r['superseded_by']})" if r.get("superseded_by") else ""
        status = r["status"] + (f": {r['error']}" if r["error"] else "")
        _put(f"run {r['id']:<4} {r['kind']:<7} {_when(r['finished_at'])}  {r['station']}  "
             f"{status}{verdict}{sup}", hang=DETAIL)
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
            _put(ln, indent=DETAIL)
    for tr in tuned:  # `tecctl tune` runs: their own table in the record
        status = tr["status"] + (f": {tr['error']}" if tr["error"] else "")
        _put(f"tune {tr['id']:<3} {tr['method'] or '':<8}{_when(tr['finished_at'])}  "
             f"{tr['station']}  {status}  check {'passed' if tr['passed'] else 'FAILED'}",
             hang=DETAIL)
        g = tr["gains"]
        if tr["gains_path"]:
            _put(f"gains {tr['gains_path']}  sha256 {(tr['gains_sha256'] or '')[:16]}",
                 indent=DETAIL)
            _put(f"Kp {_f(g.get('kp'), '.4g')} A/K  Ki {_f(g.get('ki'), '.4g')} A/(K·s)  "
                 f"Kd {_f(g.get('kd'), '.4g')} A·s/K", indent=DETAIL)
        dev = tr["device"]
        if dev:
            _put(f"device {dev.get('driver') or dev.get('name') or dev}", indent=DETAIL)


@app.command("retire")
def retire(serial: SerialArg, reason: ReasonOpt = None, db: DbOpt = None) -> None:
    """Take a module off the list (scrapped, shipped, a test serial): `modules list` hides it
    unless --all; every run of it stays in the record."""
    from tecctl.db import CalibrationDB
    from tecctl.serials import validate_serial

    with error_edge():
        validate_serial(serial)
        with CalibrationDB(db) as cdb:
            cdb.retire(serial, reason)
            out_console.print(f"retired {serial} in {cdb.path}", highlight=False)


@app.command("unretire")
def unretire(serial: SerialArg, db: DbOpt = None) -> None:
    """Bring a retired module back onto the list."""
    from tecctl.db import CalibrationDB
    from tecctl.serials import validate_serial

    with error_edge():
        validate_serial(serial)
        with CalibrationDB(db) as cdb:
            cdb.unretire(serial)
            out_console.print(f"{serial} is back on the list in {cdb.path}", highlight=False)


@app.command("correct")
def correct(old: Annotated[str, typer.Argument(help="The serial as recorded.")],
            new: Annotated[str, typer.Argument(help="The module's real serial.")],
            reason: ReasonOpt = None, db: DbOpt = None) -> None:
    """Correct a module's serial: every run of OLD moves to NEW (merged with NEW's runs when it
    has some); the correction is kept in the record (`modules show NEW`)."""
    from tecctl.db import CalibrationDB
    from tecctl.serials import validate_serial

    with error_edge():
        validate_serial(old, "old serial")
        validate_serial(new, "new serial")
        with CalibrationDB(db) as cdb:
            moved = cdb.correct_serial(old, new, reason)
            out_console.print(f"{moved} runs of {old} are now {new}'s in {cdb.path}",
                              highlight=False)


EXPORT_FORMATS = ("csv", "parquet")


def export_rows(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One flat row per module for the MES: identity, counts, and the standing fit (its run,
    verdict, failed checks, model and sweep hashes, R² per surrogate, grey-box and settling)."""
    out = []
    for r in rows:
        fit = r["fit"] or {}
        fig = fit_figures(r["fit"])
        row: dict[str, Any] = {
            "serial": r["serial"], "lot": r["lot"], "first_seen": r["first_seen"],
            "last_seen": r["last_seen"], "retired_at": r.get("retired_at"),
            "sweeps": r["sweeps"], "fits": r["fits"], "failed_runs": r["failed_runs"],
            "last_sweep": r["last_sweep"], "fit_run": fit.get("id"),
            "fitted_at": fit.get("finished_at"), "station": fit.get("station"),
            "verdict": fit.get("verdict"),
            "failed_checks": ";".join((fit.get("acceptance") or {}).get("failed", [])) or None,
            "model_path": fit.get("model_path"), "model_sha256": fit.get("model_sha256"),
            "log_path": fit.get("log_path"), "log_sha256": fit.get("log_sha256"),
            "greybox_rmse_mk": fig.get("greybox_rmse_mk"), "settling_s": fig.get("settling_s")}
        for variant, r2 in (fig.get("r2") or {}).items():
            row[f"r2_{variant}"] = r2
        out.append(row)
    return out


@app.command("export")
def export(fmt: Annotated[str, typer.Option("--format", help="csv or parquet (needs the `mes` "
                                                              "extra: pyarrow).")] = "csv",
           out: Annotated[Path | None, typer.Option(
               "--out", "-o", help="File to write; csv: stdout when not given.")] = None,
           lot: Annotated[str | None, typer.Option(help="Only this lot.")] = None,
           all_: AllOpt = False, db: DbOpt = None) -> None:
    """Export one row per module (the standing fit's verdict, figures and hashes) for the MES."""
    from tecctl.db import CalibrationDB

    with error_edge():
        if fmt not in EXPORT_FORMATS:
            raise ConfigError(f"--format {fmt!r}: choose one of {', '.join(EXPORT_FORMATS)}")
        if fmt == "parquet":
            if out is None:
                raise ConfigError("--format parquet writes a file: give --out PATH")
            try:
                import pyarrow  # noqa: F401
            except ImportError:
                raise ConfigError("--format parquet needs pyarrow: install tecctl's `mes` extra "
                                  "(pip install 'tecctl[mes]')") from None
        with CalibrationDB(db) as cdb:
            rows = export_rows(cdb.modules(lot, retired=all_))
        columns = list(dict.fromkeys(k for r in rows for k in r)) or ["serial"]
        if fmt == "csv":
            _write_csv(rows, columns, out)
        else:
            _write_parquet(rows, columns, out)  # type: ignore[arg-type]
        if out is not None:
            err_console.print(f"wrote {len(rows)} modules to {out}", highlight=False)


def _write_csv(rows: list[dict[str, Any]], columns: list[str], out: Path | None) -> None:
    import csv
    import io

    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=columns, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: "" if v is None else v for k, v in r.items()})
    if out is None:
        sys.stdout.write(buf.getvalue())
        sys.stdout.flush()
    else:
        from tecctl.durable import atomic_write_text

        atomic_write_text(out, buf.getvalue())


def _write_parquet(rows: list[dict[str, Any]], columns: list[str], out: Path) -> None:
    import pyarrow as pa  # the `mes` extra; checked by the caller
    import pyarrow.parquet as pq

    table = pa.table({c: [r.get(c) for r in rows] for c in columns})
    tmp = out.with_name(f".{out.name}.tmp")
    try:
        pq.write_table(table, tmp)
        tmp.replace(out)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise ConfigError(f"cannot write {out}: {exc.strerror or exc}") from None
