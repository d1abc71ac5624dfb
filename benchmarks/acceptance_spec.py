"""Per-family acceptance specs from golden modules: the datasheet population of each product.

    python benchmarks/acceptance_spec.py [--golden 10] [--families paper,butterfly] [--work DIR]
                                         [--jobs 2]

Per family (paper, butterfly, the six foreign families): a ``calibration-small`` sweep of each
golden module (serials SN9001…, never the SN0001-SN0012 a benchmark evaluates), the physical
measurements of :mod:`tecctl.acceptance.physical`, and a window per measurement of
``mean ± max(K_SD sd, REL_FLOOR |mean|, ABS_FLOOR)``; writes ``profiles/acceptance/<family>.toml``
and the generic ``profiles/acceptance/default.toml`` (every family's window, joined and widened
by WIDEN, so that it holds every healthy module of every family). ~4 s per module per core.

Beside the boxes, each family's spec gets a ``[combined.<group>]`` table per group of GROUPS
(:mod:`tecctl.acceptance.combined`): the golden modules' mean and sample covariance of the
group's measurements (in log space where the spread is multiplicative) and a Hotelling T² limit
for one new module at a false-reject probability of FALSE_REJECT / len(GROUPS) each (Bonferroni:
at most FALSE_REJECT per healthy module over the combined checks together). The groups are
chosen from the physics (what a defect of one part of the package moves together), not fitted
to the modules any benchmark judges. The generic spec has none: a covariance across families is
no population. The limit is the F quantile for n golden modules; the covariance's diagonal also
carries the measurement scatter each box's floor stands for (floor half-width / K_SD), since the
golden sweeps share one profile and noise seed.
"""

from __future__ import annotations

import argparse
import math
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from tecctl.acceptance.combined import CombinedCheck, golden_check
from tecctl.acceptance.physical import MEASUREMENTS
from tecctl.plant.foreign import FAMILIES

ROOT = Path(__file__).resolve().parent.parent
K_SD = 6.0
REL_FLOOR = 0.05
#: the least half-width (units of the measurement): below it a window is tighter than the
#: sensor noise and the regressions' own scatter
ABS_FLOOR = {"sensor_offset_k": 0.1, "rest_tc_c": 0.2, "time_constant_s": 0.05,
             "sink_time_constant_s": 0.1}
WIDEN = 1.25
#: per healthy module, the false-reject probability the combined checks share (Bonferroni)
FALSE_REJECT = 1e-3
#: group -> (measurements, log space?) of the combined checks, each a pair that one part of the
#: package moves together, in log space (the module spread is multiplicative). hot_side: the
#: Joule heat R I² reaches the sink sensor through the hot side's path to the ambient, so the
#: sink's Joule gain is ∝ R × that path's thermal resistance; cold_side: the object's Joule gain
#: is ∝ R × the cold side's resistance, through the bond. R is in each pair so that its healthy
#: spread, which moves both gains, is not taken for a defect: the T² sees the gain per ohm. Pairs,
#: not larger groups: each added measurement raises the F limit (p = 3 at n = 10: 9.98 against
#: 7.5 in Mahalanobis units); the sink's time constant and the sensor offset, which the defects
#: move less than the healthy spread does, were left to their boxes after a development set
#: (SN8001-SN8003, weak-sink and weak-bond, never a module the bench judges).
GROUPS: dict[str, tuple[list[str], list[bool]]] = {
    "hot_side": (["tec_resistance_ohm", "sink_joule_gain_k_per_a2"], [True, True]),
    "cold_side": (["tec_resistance_ohm", "joule_gain_k_per_a2"], [True, True]),
}
FIT_TABLE = """[fit]
# a fit that does not validate is "model-unidentified" (exit 6), not a rejected module
min_validation_r2 = 0.95
# the grey-box free run on its held-out runs within 3x the sensor noise
greybox_validated = true
"""
LOOP_TABLE = """[closed_loop]
# on the module when a driver is attached (`fit --accept ... --driver`), else on the validated
# grey-box model's plant; never on an unvalidated twin (then skipped: model-unidentified)
controller = "surrogate+pid"
scenario = "step"
max_settling_s = 30.0
"""


def golden(family: str, serial: str, work: str) -> dict[str, float | None] | None:
    """One golden module's physical measurements; None when its sweep tripped a safety limit
    (the laser-safe window): a module the calibration cannot sweep is no golden module."""
    from tecctl.acceptance.physical import measure
    from tecctl.acceptance.simsweep import simulated_sweep
    from tecctl.errors import LimitTrip, LogError
    from tecctl.log import load_log

    where = Path(work) / family / serial
    try:  # a complete sweep from an earlier run of this script (same --work) is reused
        return measure(load_log(where))
    except LogError:
        try:
            return measure(simulated_sweep(family, serial, where))
        except LimitTrip:
            return None


def window(values: list[float], key: str) -> tuple[float, float]:
    v = np.asarray(values, dtype=float)
    mean, sd = float(np.mean(v)), float(np.std(v, ddof=1))
    half = max(K_SD * sd, REL_FLOOR * abs(mean), ABS_FLOOR.get(key, 0.0))
    return mean - half, mean + half


def _floats(values: tuple[float, ...]) -> str:
    return "[" + ", ".join(f"{v:.10g}" for v in values) + "]"


def combined_table(group: str, check: CombinedCheck) -> list[str]:
    n = check.golden_modules
    return [f"[combined.{group}]",
            f"# Hotelling T² against the golden mean and covariance; the limit: one new module "
            f"of the same normal population at a false-reject probability of "
            f"{check.false_reject:.3g} (F({len(check.measurements)}, {n} - "
            f"{len(check.measurements)}) quantile)",
            "measurements = [" + ", ".join(f'"{k}"' for k in check.measurements) + "]",
            "log = [" + ", ".join("true" if b else "false" for b in check.log) + "]",
            f"mean = {_floats(check.mean)}",
            "covariance = [" + ", ".join(_floats(r) for r in check.covariance) + "]",
            f"max_t2 = {check.max_t2:.10g}", f"golden_modules = {n}",
            f"false_reject = {check.false_reject:.6g}", ""]


def toml_spec(name: str, description: str, windows: dict[str, tuple[float, float]],
              combined: dict[str, CombinedCheck] | None = None) -> str:
    lines = [f"# written by benchmarks/acceptance_spec.py: {description}", f'name = "{name}"',
             f'description = "{description}"', "", FIT_TABLE,
             "[physical]", "# measurement = [low, high] (tecctl.acceptance.physical)"]
    lines += [f"{k} = [{lo:.6g}, {hi:.6g}]" for k, (lo, hi) in windows.items()]
    lines.append("")
    for group, check in (combined or {}).items():
        lines += combined_table(group, check)
    return "\n".join([*lines, LOOP_TABLE])


def combined_checks(values: list[dict[str, float | None]]) -> dict[str, CombinedCheck]:
    """Each group of GROUPS whose measurements every golden module has (positive where in log
    space), from those golden modules' ``values``."""
    out = {}
    for group, (keys, log) in GROUPS.items():
        ok = all(v[k] is not None and math.isfinite(float(v[k] or 0.0)) and
                 (not lg or float(v[k] or 0.0) > 0) for v in values
                 for k, lg in zip(keys, log, strict=True))
        if ok:
            # the scatter each box's floor stands for (half-width / K_SD) as a measurement sd
            scatter = {k: max(REL_FLOOR * abs(float(np.mean([float(v[k] or 0.0)
                                                             for v in values]))),
                              ABS_FLOOR.get(k, 0.0)) / K_SD for k in keys}
            out[group] = golden_check(values, keys, log, FALSE_REJECT / len(GROUPS), scatter)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--golden", type=int, default=10)
    ap.add_argument("--families", default=",".join(["paper", "butterfly", *FAMILIES]))
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--work", type=Path, default=None)
    ap.add_argument("--out", type=Path, default=ROOT / "profiles" / "acceptance")
    args = ap.parse_args()
    families = args.families.split(",")
    work = str(args.work or tempfile.mkdtemp(prefix="tecctl-golden-"))
    serials = [f"SN{9001 + k}" for k in range(args.golden)]
    with ProcessPoolExecutor(args.jobs) as pool:
        futures = {(f, s): pool.submit(golden, f, s, work) for f in families for s in serials}
        swept = {key: fut.result() for key, fut in futures.items()}
    measured = {key: m for key, m in swept.items() if m is not None}
    joined: dict[str, tuple[float, float]] = {}
    for fam in families:
        used = [s for s in serials if (fam, s) in measured]
        tripped = [s for s in serials if (fam, s) not in measured]
        windows: dict[str, tuple[float, float]] = {}
        for key in MEASUREMENTS:
            vals = [measured[fam, s][key] for s in used]
            if any(v is None or not math.isfinite(v) for v in vals):
                continue  # not measurable on this family: no window
            windows[key] = window([float(v) for v in vals if v is not None], key)
            lo, hi = joined.get(key, windows[key])
            joined[key] = (min(lo, windows[key][0]), max(hi, windows[key][1]))
        combined = combined_checks([measured[fam, s] for s in used])
        skipped = (f" ({', '.join(tripped)} excluded: the calibration sweep tripped the "
                   "laser-safe window)" if tripped else "")
        desc = (f"{fam}: golden modules {serials[0]}-{serials[-1]}{skipped}, mean ± max({K_SD:g} sd, "
                f"{100 * REL_FLOOR:g} %); Hotelling T² of {', '.join(combined) or 'no group'} "
                f"at {FALSE_REJECT:g} false rejects per module")
        (args.out / f"{fam}.toml").write_text(toml_spec(fam, desc, windows, combined))
        print(f"{fam}: {len(windows)} windows, {len(combined)} combined -> "
              f"{args.out / f'{fam}.toml'}")
    generic = {k: (lo - (WIDEN - 1) * (hi - lo) / 2, hi + (WIDEN - 1) * (hi - lo) / 2)
               for k, (lo, hi) in joined.items()}
    every = {"paper", "butterfly", *FAMILIES}
    if set(families) != every:  # a generic window must hold every family's healthy modules
        print(f"default: not every family measured ({', '.join(sorted(every - set(families)))} "
              "missing): written without [physical] windows")
        generic = {}
    desc = (f"generic: every family's golden window joined and widened x{WIDEN:g} "
            f"({', '.join(families)})")
    (args.out / "default.toml").write_text(toml_spec("default", desc, generic))
    print(f"default: {len(generic)} windows")


if __name__ == "__main__":
    main()
