"""``tecctl report SN``: a one-page calibration report (markdown or self-contained HTML) of a
module's standing fit — what a line engineer hands to quality control."""

from __future__ import annotations

import base64
import html
import math
import os
from pathlib import Path
from typing import Annotated, Any

import typer

from tecctl.commands.common import DbOpt, error_edge, out_console
from tecctl.errors import ConfigError


def report(serial: Annotated[str, typer.Argument(help="Module serial number.")],
           out: Annotated[Path | None, typer.Option(
               "--out", "-o", help="report.md or report.html (default SERIAL-report.md).")] = None,
           db: DbOpt = None) -> None:
    """Write the module's calibration report: verdict and checks, sweep and model (with their
    hashes re-checked against the files now), metrics, and the plots the fit wrote."""
    from tecctl.db import CalibrationDB
    from tecctl.durable import atomic_write_text
    from tecctl.serials import inside, validate_serial

    with error_edge():
        validate_serial(serial)  # the default file name is made of it: never a path
        dest = out or Path(f"{serial}-report.md")
        if out is None:
            inside(Path.cwd(), dest.name)
        with CalibrationDB(db) as cdb:
            if dest.suffix.lower() not in (".md", ".html", ".htm"):
                raise ConfigError(f"--out {dest}: write a .md or .html report")
            mod = cdb.module(serial)
            if mod is None:
                raise ConfigError(f"module {serial} is not in {cdb.path}")
            runs = cdb.runs(serial)
            fit = cdb.current_fit(serial)
            if fit is None:
                raise ConfigError(f"module {serial} has no recorded fit (fit it with `tecctl fit`)")
            sections = build_sections(mod, fit, runs, cdb.path)
            try:
                dest.parent.mkdir(parents=True, exist_ok=True)
                text = (to_html(sections, serial) if dest.suffix.lower() != ".md"
                        else to_markdown(sections, dest))
                atomic_write_text(dest, text)  # temp file, fsync, rename: never a torn report
            except OSError as exc:
                raise ConfigError(f"cannot write {dest}: {exc.strerror or exc}") from None
            out_console.print(f"wrote the calibration report of {serial} ({fit['verdict'] or 'no'} "
                              f"verdict) to {dest}")


def _f(v: Any, fmt: str = ".4f") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    return format(v, fmt) if isinstance(v, int | float) else str(v)


def _integrity(path: str | None, recorded: str | None, kind: str) -> str:
    from tecctl.db import artifact_sha256, sweep_sha256

    if not path or not recorded:
        return "not recorded"
    try:
        now = sweep_sha256(path) if kind == "sweep" else artifact_sha256(path)
    except (ConfigError, OSError):
        return "MISSING on disk"
    return "matches the record" if now == recorded else "CHANGED since it was recorded"


def build_sections(mod: dict[str, Any], fit: dict[str, Any], runs: list[dict[str, Any]],
                   db_path: Path) -> dict[str, Any]:
    acc = fit.get("acceptance") or {}
    sweep = next((r for r in reversed(runs) if r["kind"] == "excite" and r["status"] == "ok"
                  and r["log_path"] == fit["log_path"]), None)
    head = [("Module", mod["serial"]), ("Lot", mod["lot"] or "—"),
            ("Verdict", (fit["verdict"] or "not evaluated").upper()),
            ("Acceptance spec", f"{(acc.get('spec') or {}).get('name', '—')} "
                                f"({(acc.get('spec') or {}).get('source', '—')})"),
            ("Fitted", f"{fit['finished_at'][:19]} UTC at {fit['station']} (run {fit['id']}, "
                       f"tecctl {fit['tecctl_version']})"),
            ("Budget", fit["budget"] or "—"), ("Record", str(db_path))]
    checks = [(c["check"], _f(c["value"]), f"{c['op']} {c['limit']:g}", c["status"].upper(),
               c.get("detail") or "") for c in acc.get("checks", [])]
    data = [("Sweep log", fit["log_path"] or "—"), ("Sweep sha256", fit["log_sha256"] or "—"),
            ("Sweep file now", _integrity(fit["log_path"], fit["log_sha256"], "sweep")),
            ("Swept", f"{sweep['finished_at'][:19]} UTC at {sweep['station']} (run {sweep['id']})"
             if sweep else "not recorded in this database"),
            ("Model", fit["model_path"] or "—"), ("Model sha256", fit["model_sha256"] or "—"),
            ("Model files now", _integrity(fit["model_path"], fit["model_sha256"], "model"))]
    metrics = []
    for v, m in (fit.get("metrics") or {}).items():
        if isinstance(m, dict) and "r2" in m:
            metrics.append((v, _f(m.get("r2")), _f(m.get("rmse_ks")), _f(m.get("mae_ks")),
                            _f(m.get("physics_r2")), _f(m.get("r2_true"))))
    extra = []
    gb = (fit.get("metrics") or {}).get("greybox")
    if gb:
        extra.append(("Grey-box three-node model, free-run validation RMSE",
                      f"{_f(gb.get('validation_rmse_mk'), '.2f')} mK"))
    cl = (fit.get("metrics") or {}).get("closed_loop")
    if cl:
        extra.append((f"Closed loop on the simulator twin ({cl.get('controller')}, "
                      f"{cl.get('scenario')})",
                      f"settling ±10 mK {_f(cl.get('settling_s'), '.2f')} s, overshoot "
                      f"{_f(cl.get('overshoot_mk'), '.1f')} mK, steady-state error "
                      f"{_f(cl.get('ss_error_mk'), '.2f')} mK"))
    for r in runs:
        if r["kind"] == "control" and r["status"] == "ok":
            for name, m in (r.get("metrics") or {}).items():
                if isinstance(m, dict):
                    extra.append((f"Control run {r['id']} ({name}, {r['details'].get('scenario')})",
                                  f"settling {_f(m.get('settling_s'), '.2f')} s, RMSE "
                                  f"{_f(m.get('rmse_mk'), '.1f')} mK"))
    plots: list[str] = []
    det = fit.get("details") or {}
    for m in (det.get("models") or {}).values():
        plots += [p for p in (m.get("plots") or []) if Path(p).is_file()]
    if det.get("step_plot") and Path(det["step_plot"]).is_file():
        plots.append(det["step_plot"])
    history = [(str(r["id"]), r["kind"], r["finished_at"][:19], r["station"], r["status"],
                r["verdict"] or "", f"superseded by {r['superseded_by']}" if r.get("superseded_by")
                else "") for r in runs]
    return {"head": head, "checks": checks, "data": data, "metrics": metrics, "extra": extra,
            "plots": plots, "history": history}


def _md_table(header: list[str], rows: list[tuple[str, ...]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(str(c).replace("|", "\\|") for c in r) + " |" for r in rows]
    return "\n".join(out)


def to_markdown(s: dict[str, Any], dest: Path) -> str:
    serial = s["head"][0][1]
    parts = [f"# Calibration report — {serial}", "", _md_table(["", ""], s["head"]), "",
             "## Acceptance checks", "",
             _md_table(["check", "value", "limit", "result", "note"], s["checks"])
             if s["checks"] else "No acceptance checks were evaluated.", "",
             "## Sweep and model", "", _md_table(["", ""], s["data"]), "",
             "## Surrogate, validation set (K/s)", "",
             _md_table(["model", "R²", "RMSE", "MAE", "physics R²", "R² noise-free"],
                       s["metrics"]), ""]
    if s["extra"]:
        parts += ["## Model and loop figures", "", _md_table(["", ""], s["extra"]), ""]
    if s["plots"]:
        parts += ["## Plots", ""]
        parts += [f"![{Path(p).stem}]({os.path.relpath(Path(p).resolve(), dest.resolve().parent)})"
                  for p in s["plots"]]
        parts.append("")
    parts += ["## Record history", "",
              _md_table(["run", "kind", "when (UTC)", "station", "status", "verdict", ""],
                        s["history"]), ""]
    return "\n".join(parts)


def to_html(s: dict[str, Any], serial: str) -> str:
    def table(header: list[str] | None, rows: list[tuple[str, ...]]) -> str:
        h = ("<tr>" + "".join(f"<th>{html.escape(c)}</th>" for c in header) + "</tr>"
             if header else "")
        body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in r) + "</tr>"
                       for r in rows)
        return f"<table>{h}{body}</table>"

    verdict = s["head"][2][1]
    colour = "#1a7f37" if verdict == "PASS" else "#cf222e"
    imgs = "".join(
        f'<figure><img alt="{html.escape(Path(p).stem)}" src="data:image/png;base64,'
        f'{base64.b64encode(Path(p).read_bytes()).decode()}"><figcaption>'
        f"{html.escape(Path(p).name)}</figcaption></figure>" for p in s["plots"])
    return f"""<!doctype html>
<html><head><meta charset="utf-8"><title>Calibration report {html.escape(serial)}</title>
<style>body{{font-family:sans-serif;max-width:60em;margin:1em auto;font-size:13px}}
table{{border-collapse:collapse;margin:.5em 0}}td,th{{border:1px solid #ccc;padding:2px 6px;
text-align:left}}h1 span{{color:{colour}}}img{{max-width:29em}}figure{{display:inline-block;
margin:0 .5em}}</style></head><body>
<h1>Calibration report — {html.escape(serial)} <span>{html.escape(verdict)}</span></h1>
{table(None, s["head"])}
<h2>Acceptance checks</h2>{table(["check", "value", "limit", "result", "note"], s["checks"])}
<h2>Sweep and model</h2>{table(None, s["data"])}
<h2>Surrogate, validation set (K/s)</h2>
{table(["model", "R²", "RMSE", "MAE", "physics R²", "R² noise-free"], s["metrics"])}
{"<h2>Model and loop figures</h2>" + table(None, s["extra"]) if s["extra"] else ""}
{"<h2>Plots</h2>" + imgs if imgs else ""}
<h2>Record history</h2>
{table(["run", "kind", "when (UTC)", "station", "status", "verdict", ""], s["history"])}
</body></html>
"""
