"""How today's pipeline fares on plants it does not assume (the foreign families).

    python benchmarks/foreign_probe.py [--families four-node,stray-path] [--modules 3] [--work DIR]

Per family and module (SN0001…): a `calibration-small` sweep on sim, today's default `tecctl fit`
at a 3 % budget (arxk + the grey-box identification from the butterfly prior, as for a real
board), then the 2 K step scenario (25 -> 27 °C) with the paper's fixed PID (`-c pid`) and the
default `-c mpc` on the fitted model. Prints one row per module: arxk validation R², grey-box
free-run validation RMSE against the measured and the true laser temperature and its `ok` flag,
and each controller's settling time (±10 mK), steady-state error and RMSE, scored on the true
laser node. Everything goes through the CLI, as a user would run it. ~30 s per module.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from tecctl.plant.foreign import FAMILIES


def tecctl(*args: str) -> dict[str, Any]:
    """Run ``python -m tecctl ARGS --json``; its JSON summary, or {"error": stderr tail}."""
    proc = subprocess.run([sys.executable, "-m", "tecctl", *args, "--json"], capture_output=True,
                          text=True, check=False)
    if proc.returncode != 0:
        return {"error": proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else "?"}
    return json.loads(proc.stdout)


def probe(family: str, module: str, work: Path) -> dict[str, Any]:
    sweep, model = work / family / module / "sweep", work / family / module / "model"
    row: dict[str, Any] = {"family": family, "module": module}
    s = tecctl("excite", "--driver", "sim", "--preset", family, "--module", module, "--profile",
               "calibration-small", "--out", str(sweep), "--force")
    if "error" in s:
        return {**row, "error": f"excite: {s['error']}"}
    f = tecctl("fit", str(sweep), "--out", str(model), "--budget", "3%", "--force")
    if "error" in f:
        return {**row, "error": f"fit: {f['error']}"}
    gb = f.get("greybox") or {}
    row.update(r2=f["models"]["arxk"]["metrics"]["r2"], gb_ok=gb.get("ok"),
               gb_rmse=gb.get("validation_rmse_mk"), gb_rmse_true=gb.get("validation_rmse_truth_mk"))
    for ctrl, extra in (("pid", ()), ("mpc", ("--model", str(model)))):
        c = tecctl("control", "--driver", "sim", "--preset", family, "--module", module, "-c", ctrl,
                   "-s", "step", *extra)
        m = c.get("controllers", {}).get(ctrl, {})
        row[ctrl] = {"settling_s": m.get("settling_s"), "ss_mk": m.get("ss_error_mk"),
                     "rmse_mk": m.get("rmse_mk"), "error": c.get("error")}
    return row


def _num(v: Any, fmt: str) -> str:
    return "—" if v is None else format(v, fmt)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--families", default=",".join(FAMILIES))
    ap.add_argument("--modules", type=int, default=3)
    ap.add_argument("--work", type=Path, default=None, help="keep sweeps and models here")
    args = ap.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="foreign_probe_"))
    print("| family | module | arxk R² | grey-box RMSE meas / true (mK) | ok | pid settle (s) / SS / RMSE (mK) | mpc settle (s) / SS / RMSE (mK) |")
    print("|---|---|---|---|---|---|---|")
    for family in args.families.split(","):
        for k in range(1, args.modules + 1):
            r = probe(family, f"SN{k:04d}", work)
            if "error" in r:
                print(f"| {family} | {r['module']} | {r['error']} |||||")
                continue
            cells = []
            for ctrl in ("pid", "mpc"):
                m = r[ctrl]
                cells.append(m["error"] or f"{_num(m['settling_s'], '.1f')} / "
                             f"{_num(m['ss_mk'], '.1f')} / {_num(m['rmse_mk'], '.1f')}")
            print(f"| {family} | {r['module']} | {r['r2']:.4f} | {_num(r['gb_rmse'], '.1f')} / "
                  f"{_num(r['gb_rmse_true'], '.1f')} | {r['gb_ok']} | {cells[0]} | {cells[1]} |",
                  flush=True)


if __name__ == "__main__":
    main()
