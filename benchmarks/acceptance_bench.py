"""Does acceptance tell a healthy module from a broken one? False-reject and reject rates.

    python benchmarks/acceptance_bench.py [--healthy 12] [--broken 4] [--jobs 2] [--fast]
                                          [--spec family|default] [--no-greybox] [--work DIR]

Per family (paper, butterfly, the six foreign families): healthy modules SN0001… and each defect of
:mod:`tecctl.plant.defects` on the first ``--broken`` of them; each gets a ``calibration-small``
sweep on sim and ``tecctl.fitting.fit_module`` at a 3 % budget with the closed-form ``arxk``
surrogate (the checks need no PINN), the grey-box identification (unless ``--no-greybox``) and
the acceptance spec (the family's own ``profiles/acceptance/<family>.toml``, or ``default``);
the generic ``default`` spec's physical windows are judged on the same sweeps. Writes the whole
of ``benchmarks/reports/acceptance.md``: per family the healthy modules' verdicts (false
rejects: ``reject`` on a healthy module) and per family and defect the reject rate, with the
checks that failed; each defect's signature measurement against the windows, each combined
check's T² over its limit, and every broken module not rejected against its healthy twin. ``--work DIR`` keeps the sweeps and reuses complete ones. ``--fast``: the
paper family on ``FAST_DURATION`` s sweeps, one healthy module and one broken per defect, no
grey-box, a 10 % budget, into a temporary report (for tests).
"""

from __future__ import annotations

import argparse
import sys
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
#: --fast: the sweep capped to this many seconds of the profile (the full one is ~2400 s)
FAST_DURATION = 600.0


def accept_one(family: str, serial: str, defect: str | None, work: str, spec_name: str,
               greybox: bool, duration: float | None = None, budget: str = "3%"
               ) -> dict[str, Any]:
    """Sweep (or reuse a complete sweep in ``work``), fit and accept one module; its verdict and
    failed checks, and the generic ``default`` spec's physical verdict on the same sweep."""
    from tecctl.acceptance import DEFAULT_SPEC, evaluate, load_spec
    from tecctl.acceptance.simsweep import simulated_sweep
    from tecctl.errors import LogError
    from tecctl.fitting import FitOptions, fit_module, load_fit_inputs
    from tecctl.log import load_log

    where = Path(work) / family / f"{serial}-{defect or 'healthy'}"
    row: dict[str, Any] = {"family": family, "serial": serial, "defect": defect}
    try:
        sweep = load_log(where / "sweep")
        row["reused"] = True
    except LogError:
        try:
            sweep = simulated_sweep(family, serial, where / "sweep", defect=defect,
                                    duration=duration)
        except Exception as exc:  # a defect the family cannot have (weak-bond on lagged-sensor)
            return {**row, "verdict": "n/a", "failed": [], "error": str(exc).splitlines()[0]}
    spec = load_spec(family if spec_name == "family" else spec_name)
    opts = FitOptions(budget=budget, model="arxk", seed=0, greybox=greybox,
                      accept=spec.to_dict())
    t0 = time.perf_counter()
    summary = fit_module(load_fit_inputs(where / "sweep", opts), where / "model", opts)
    acc = summary.acceptance or {}
    # the generic spec's windows alone (no model: its fit checks are skipped, never passed)
    generic = evaluate(load_spec(DEFAULT_SPEC), {}, None, serial, family, sweep=sweep)
    return {**row, "verdict": acc.get("verdict"), "failed": acc.get("failed", []),
            "skipped": acc.get("skipped", []), "seconds": time.perf_counter() - t0,
            "default_verdict": generic["verdict"], "default_failed": generic["failed"],
            "physical": generic["physical"]}


def rates(rows: list[dict[str, Any]], verdict: str, failed: str) -> list[str]:
    """The healthy and broken tables of one spec (``verdict`` / ``failed``: the row's keys)."""
    fams = list(dict.fromkeys(r["family"] for r in rows))
    out = ["| family | modules | pass | reject (false) | model-unidentified | unchecked | "
           "failed checks (rejects) |", "|---|---|---|---|---|---|---|"]
    for fam in fams:
        h = [r for r in rows if r["family"] == fam and r["defect"] is None]
        c = Counter(r[verdict] for r in h)
        fails = Counter(f for r in h if r[verdict] == "reject" for f in r[failed])
        out.append(f"| {fam} | {len(h)} | {c['pass']} | {c['reject']} | "
                   f"{c['model-unidentified']} | {c['unchecked']} | "
                   f"{', '.join(f'{k} ×{n}' for k, n in fails.most_common()) or '—'} |")
    healthy = [r for r in rows if r["defect"] is None]
    n_false = sum(r[verdict] == "reject" for r in healthy)
    out += ["", f"False-reject rate: {n_false}/{len(healthy)}.", "",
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
            rej = [r for r in b if r[verdict] == "reject"]
            n_broken, n_rej = n_broken + len(b), n_rej + len(rej)
            fails = Counter(f for r in rej for f in r[failed])
            other = Counter(r[verdict] for r in b if r[verdict] != "reject")
            note = "" if not other else " (not rejected: " + ", ".join(
                f"{k} ×{n}" for k, n in other.items()) + ")"
            out.append(f"| {fam} | {d} | {len(b)} | {len(rej)} | {100 * len(rej) / len(b):.0f} % "
                       f"| {', '.join(f'{k} ×{n}' for k, n in fails.most_common())}{note} |")
    out += ["", f"Reject rate over every broken module: {n_rej}/{n_broken}.", ""]
    return out


#: the measurement each defect is meant to move (the other checks may move too)
SIGNATURE = {"weak-sink": "sink_joule_gain_k_per_a2", "sensor-offset": "sensor_offset_k",
             "high-r": "tec_resistance_ohm", "weak-bond": "sensor_offset_k"}


def margins(rows: list[dict[str, Any]]) -> list[str]:
    """Per defect and family: its signature measurement on the healthy and the broken modules,
    against the family's window and the generic one (why a window does or does not reject)."""
    from tecctl.acceptance import DEFAULT_SPEC, load_spec

    generic = load_spec(DEFAULT_SPEC).physical
    out = ["## The numbers: each defect's signature measurement", "",
           "Min–max over the modules; a defect is caught on this check when its range leaves "
           "the window (other checks may catch it too: the tables above).", "",
           "| defect | measurement | family | healthy | broken | family window | "
           "default window |", "|---|---|---|---|---|---|---|"]

    def span(vals: list[float]) -> str:
        return f"{min(vals):.4g} – {max(vals):.4g}" if vals else "—"

    win = _window_text

    for d, key in SIGNATURE.items():
        for fam in dict.fromkeys(r["family"] for r in rows):
            broken = _values(rows, fam, d, key)
            if not broken:
                continue
            own = load_spec(fam).physical.get(key) if fam in _builtin() else None
            out.append(f"| {d} | {key} | {fam} | {span(_values(rows, fam, None, key))} | "
                       f"{span(broken)} | "
                       f"{win(own)} | {win(generic.get(key))} |")
    return [*out, ""]


def combined_margins(rows: list[dict[str, Any]]) -> list[str]:
    """Per family and defect: each combined check's T² over its limit, min–max over the modules
    (above 1: rejected on it), from the same measurements as the tables above."""
    from tecctl.acceptance import load_spec

    fams = [f for f in dict.fromkeys(r["family"] for r in rows) if f in _builtin()]
    groups = list(dict.fromkeys(g for f in fams for g in load_spec(f).combined))
    if not groups:
        return []
    out = ["## The combined checks: T² over its limit", "",
           "Hotelling T² of each group against the family's golden mean and covariance, divided "
           "by the spec's `max_t2` (the limit at the stated false-reject probability; "
           "`benchmarks/acceptance_spec.py`), min–max over the modules: above 1 the check "
           "rejects.", "", "| family | defect | modules | " + " | ".join(groups) + " |",
           "|---|---|---|" + "---|" * len(groups)]
    for fam in fams:
        combined = load_spec(fam).combined
        for d in (None, *DEFECTS):
            mods = [r for r in rows if r["family"] == fam and r["defect"] == d
                    and r.get("physical")]
            if not mods:
                continue
            cells = []
            for g in groups:
                check = combined.get(g)
                ratios = [t / check.max_t2 for t in (check.t2(r["physical"]) for r in mods)
                          if t is not None] if check else []
                cells.append(f"{min(ratios):.2f} – {max(ratios):.2f}" if ratios else "—")
            out.append(f"| {fam} | {d or 'healthy'} | {len(mods)} | " + " | ".join(cells) + " |")
    return [*out, ""]


def _window_text(w: tuple[float | None, float | None] | None) -> str:
    if w is None:
        return "—"
    lo, hi = ("-inf" if w[0] is None else f"{w[0]:.4g}"), ("inf" if w[1] is None
                                                          else f"{w[1]:.4g}")
    return f"[{lo}, {hi}]"


def misses(rows: list[dict[str, Any]]) -> list[str]:
    """Every broken module the family spec did not reject: its defect's signature measurement
    against its healthy twin (the same serial) and the family window, and each combined check's
    T² over its limit: how far inside the healthy spread the defect left it."""
    from tecctl.acceptance import load_spec

    missed = [r for r in rows if r["defect"] and r["verdict"] not in ("reject", "n/a")
              and r["family"] in _builtin() and r.get("physical")]
    if not missed:
        return []
    out = ["## The misses: each broken module not rejected", "",
           "The defect's signature measurement on the module and on its healthy twin (same "
           "serial), the family's window, and each combined check's T² over its limit.", "",
           "| family | defect | module | measurement | healthy twin | broken | family window "
           "| combined T² / limit |", "|---|---|---|---|---|---|---|---|"]
    for r in missed:
        key, spec = SIGNATURE[r["defect"]], load_spec(r["family"])
        twin = next((t for t in rows if t["family"] == r["family"] and t["serial"] == r["serial"]
                     and t["defect"] is None), None)
        ratios = ", ".join(f"{g} {t / c.max_t2:.2f}" for g, c in spec.combined.items()
                           if (t := c.t2(r["physical"])) is not None)
        healthy = (twin or {}).get("physical", {}).get(key)
        window = spec.physical.get(key)
        out.append(f"| {r['family']} | {r['defect']} | {r['serial']} | {key} | "
                   f"{'—' if healthy is None else f'{healthy:.4g}'} | "
                   f"{r['physical'][key]:.4g} | {_window_text(window)} | {ratios or '—'} |")
    return [*out, ""]


def _values(rows: list[dict[str, Any]], family: str, defect: str | None, key: str
            ) -> list[float]:
    return [r["physical"][key] for r in rows if r["family"] == family and r["defect"] == defect
            and (r.get("physical") or {}).get(key) is not None]


def _builtin() -> set[str]:
    from tecctl.acceptance import builtin_specs

    return set(builtin_specs())


def report(rows: list[dict[str, Any]], args: argparse.Namespace, took: float,
           command: str) -> str:
    fit = (f"a {args.budget} `arxk` fit {'with' if args.greybox else 'without'} the grey-box "
           "identification")
    sweeps = (f"`calibration-small` sweeps capped at {args.duration:g} s" if args.duration
              else "full `calibration-small` sweeps")
    reused = sum(bool(r.get("reused")) for r in rows)
    out = ["# Acceptance: healthy against deliberately broken modules", "",
           f"Written whole by `{command}` ({args.jobs} processes, {took / 60:.1f} min wall"
           + (f"; {reused} of {len(rows)} sweeps reused from --work" if reused else "")
           + "). "
           f"Per family: {sweeps} on sim of healthy modules SN0001-SN{args.healthy:04d} and of "
           f"each defect on SN0001-SN{args.broken:04d}, {fit}, then the acceptance spec. The "
           "specs' windows come from golden modules SN9001-SN9010 "
           "(`benchmarks/acceptance_spec.py`), never the modules judged here. A false reject is "
           "`reject` on a healthy module; `model-unidentified` is not a reject (no model "
           "validated: the module may be fine)" + ("" if args.greybox else
                                                   "; without the grey-box identification "
                                                   "`greybox_validated` and the closed loop "
                                                   "cannot run, so no module can pass: "
                                                   "what is measured is reject or not") + ".",
           "", f"## Spec: {args.spec}" + (" (each family its own)" if args.spec == "family"
                                          else ""), ""]
    out += rates(rows, "verdict", "failed")
    out += ["## Generic spec `default`, its physical windows alone", "",
            "The same sweeps against `profiles/acceptance/default.toml` (every family's golden "
            "window joined and widened), without a model: a module it does not reject is "
            "`model-unidentified`.", ""]
    out += rates(rows, "default_verdict", "default_failed")
    out += margins(rows)
    out += combined_margins(rows)
    out += misses(rows)
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--healthy", type=int, default=12)
    ap.add_argument("--broken", type=int, default=4)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--spec", default="family", help="'family' (each its own) or a spec name")
    ap.add_argument("--budget", default="3%", help="The fit's data budget.")
    ap.add_argument("--no-greybox", dest="greybox", action="store_false")
    ap.add_argument("--fast", action="store_true")
    ap.add_argument("--families", default=",".join(["paper", "butterfly", *FAMILIES]))
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--work", type=Path, default=None,
                    help="Keep the sweeps here and reuse complete ones (default: a temporary "
                         "directory).")
    args = ap.parse_args()
    command = " ".join(["python benchmarks/acceptance_bench.py", *sys.argv[1:]])
    families = args.families.split(",")
    args.duration = None
    if args.fast:
        families, args.healthy, args.broken, args.greybox = ["paper"], 1, 1, False
        args.duration, args.budget = FAST_DURATION, "10%"  # 3 % of a short sweep: too few
    out = args.out or (Path(tempfile.mkdtemp()) / "acceptance.md" if args.fast else REPORT)
    work = str(args.work or tempfile.mkdtemp(prefix="tecctl-accept-"))
    jobs = [(f, f"SN{k + 1:04d}", None) for f in families for k in range(args.healthy)]
    jobs += [(f, f"SN{k + 1:04d}", d) for f in families for d in DEFECTS
             for k in range(args.broken)]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(args.jobs) as pool:
        rows = list(pool.map(accept_one, *zip(*jobs, strict=True), *[[x] * len(jobs) for x in (
            work, args.spec, args.greybox, args.duration, args.budget)]))
    text = report(rows, args, time.perf_counter() - t0, command)
    out.write_text(text)
    print(text)
    print(f"wrote {out}", file=sys.stderr)


if __name__ == "__main__":
    main()
