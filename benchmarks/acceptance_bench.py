"""Does acceptance tell a healthy module from a broken one? False-reject and reject rates.

    python benchmarks/acceptance_bench.py [--healthy 12] [--broken 4] [--jobs 2] [--fast]
                                          [--spec family|default] [--no-greybox]

Per family (paper, butterfly, the six foreign families): healthy modules SN0001… and each defect of
:mod:`tecctl.plant.defects` on the first ``--broken`` of them; each gets a ``calibration-small``
sweep on sim and ``tecctl.fitting.fit_module`` at a 3 % budget with the closed-form ``arxk``
surrogate (the checks need no PINN), the grey-box identification and the acceptance spec (the
family's own ``profiles/acceptance/<family>.toml``, or ``default``). Writes the whole of
``benchmarks/reports/acceptance.md``: per family the healthy modules' verdicts (false rejects:
``reject`` on a healthy module) and per family and defect the reject rate, with the checks that
failed. ``--fast``: two families, two healthy modules and one broken per defect, no grey-box,
into a temporary report (for tests).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from tecctl.plant.defects import DEFECTS
from tecctl.plant.foreign import FAMILIES

ROOT = Path(__file__).resolve().parent.parent
REPORT = ROOT / "benchmarks" / "reports" / "acceptance.md"


def accept_one(family: str, serial: str, defect: str | None, work: str, spec_name: str,
               greybox: bool) -> dict[str, Any]:
    """Sweep, fit and accept one module; its verdict and the failed checks."""
    from tecctl.acceptance import load_spec
    from tecctl.acceptance.simsweep import simulated_sweep
    from tecctl.fitting import FitOptions, fit_module, load_fit_inputs

    where = Path(work) / family / f"{serial}-{defect or 'healthy'}"
    row: dict[str, Any] = {"family": family, "serial": serial, "defect": defect}
    try:
        simulated_sweep(family, serial, where / "sweep", defect=defect)
    except Exception as exc:  # a defect the family cannot have (weak-bond on lagged-sensor)
        return {**row, "verdict": "n/a", "failed": [], "error": str(exc).splitlines()[0]}
    spec = load_spec(family if spec_name == "family" else spec_name)
    opts = FitOptions(budget="3%", model="arxk", seed=0, greybox=greybox,
                      accept=spec.to_dict())
    t0 = time.perf_counter()
    summary = fit_module(load_fit_inputs(where / "sweep", opts), where / "model", opts)
    acc = summary.acceptance or {}
    return {**row, "verdict": acc.get("verdict"), "failed": acc.get("failed", []),
            "skipped": acc.get("skipped", []), "seconds": time.perf_counter() - t0}


def report(rows: list[dict[str, Any]], args: argparse.Namespace, took: float) -> str:
    fams = list(dict.fromkeys(r["family"] for r in rows))
    out = ["# Acceptance: healthy against deliberately broken modules", "",
           f"Written by `benchmarks/acceptance_bench.py` ({'--fast, ' if args.fast else ''}"
           f"spec: {args.spec}, grey-box {'on' if args.greybox else 'off'}, "
           f"{took / 60:.1f} min on {args.jobs} processes). Per family: `calibration-small` "
           "sweeps on sim, a 3 % `arxk` fit with the grey-box identification, the acceptance "
           "spec. A false reject is `reject` on a healthy module; `model-unidentified` is not a "
           "reject (the module may be fine: no model validated).", "",
           "## Healthy modules", "",
           "| family | modules | pass | reject (false) | model-unidentified | unchecked | "
           "failed checks (rejects) |", "|---|---|---|---|---|---|---|"]
    for fam in fams:
        h = [r for r in rows if r["family"] == fam and r["defect"] is None]
        c = Counter(r["verdict"] for r in h)
        fails = Counter(f for r in h if r["verdict"] == "reject" for f in r["failed"])
        out.append(f"| {fam} | {len(h)} | {c['pass']} | {c['reject']} | "
                   f"{c['model-unidentified']} | {c['unchecked']} | "
                   f"{', '.join(f'{k} ×{n}' for k, n in fails.most_common()) or '—'} |")
    healthy = [r for r in rows if r["defect"] is None]
    n_false = sum(r["verdict"] == "reject" for r in healthy)
    out += ["", f"False-reject rate: {n_false}/{len(healthy)}.", "",
            "## Broken modules", "",
            "| family | defect | modules | rejected | rate | failed checks |",
            "|---|---|---|---|---|---|"]
    n_broken = n_rej = 0
    for fam in fams:
        for d in DEFECTS:
            b = [r for r in rows if r["family"] == fam and r["defect"] == d]
            if not b:
                continue
            if all(r["verdict"] == "n/a" for r in b):
                out.append(f"| {fam} | {d} | — | — | n/a | {b[0].get('error', '')} |")
                continue
            rej = [r for r in b if r["verdict"] == "reject"]
            n_broken, n_rej = n_broken + len(b), n_rej + len(rej)
            fails = Counter(f for r in rej for f in r["failed"])
            other = Counter(r["verdict"] for r in b if r["verdict"] != "reject")
            note = "" if not other else " (not rejected: " + ", ".join(
                f"{k} ×{n}" for k, n in other.items()) + ")"
            out.append(f"| {fam} | {d} | {len(b)} | {len(rej)} | {100 * len(rej) / len(b):.0f} % "
                       f"| {', '.join(f'{k} ×{n}' for k, n in fails.most_common())}{note} |")
    out += ["", f"Reject rate over every broken module: {n_rej}/{n_broken}.", ""]
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--healthy", type=int, default=12)
    ap.add_argument("--broken", type=int, default=4)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--spec", default="family", help="'family' (each its own) or a spec name")
    ap.add_argument("--no-greybox", dest="greybox", action="store_false")
    ap.add_argument("--fast", action="store_true")
    ap.add_argument("--families", default=",".join(["paper", "butterfly", *FAMILIES]))
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    families = args.families.split(",")
    if args.fast:
        families, args.healthy, args.broken, args.greybox = families[:2], 2, 1, False
    out = args.out or (Path(tempfile.mkdtemp()) / "acceptance.md" if args.fast else REPORT)
    work = tempfile.mkdtemp(prefix="tecctl-accept-")
    jobs = [(f, f"SN{k + 1:04d}", None) for f in families for k in range(args.healthy)]
    jobs += [(f, f"SN{k + 1:04d}", d) for f in families for d in DEFECTS
             for k in range(args.broken)]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(args.jobs) as pool:
        rows = list(pool.map(accept_one, *zip(*jobs, strict=True), *[[x] * len(jobs) for x in (
            work, args.spec, args.greybox)]))
    text = report(rows, args, time.perf_counter() - t0)
    out.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
