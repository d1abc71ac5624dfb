"""Per-family acceptance specs from golden modules: the datasheet population of each product.

    python benchmarks/acceptance_spec.py [--golden 10] [--families paper,butterfly] [--work DIR]
                                         [--jobs 2]

Per family (paper, butterfly, the six foreign families): a ``calibration-small`` sweep of each
golden module (serials SN9001…, never the SN0001-SN0012 a benchmark evaluates), the physical
measurements of :mod:`tecctl.acceptance.physical`, and a window per measurement of
``mean ± max(K_SD sd, REL_FLOOR |mean|, ABS_FLOOR)``; writes ``profiles/acceptance/<family>.toml``
and the generic ``profiles/acceptance/default.toml`` (every family's window, joined and widened
by WIDEN, so that it holds every healthy module of every family). ~4 s per module per core.
"""

from __future__ import annotations

import argparse
import math
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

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


def golden(family: str, serial: str, work: str) -> dict[str, float | None]:
    from tecctl.acceptance.physical import measure
    from tecctl.acceptance.simsweep import simulated_sweep
    from tecctl.errors import LogError
    from tecctl.log import load_log

    where = Path(work) / family / serial
    try:  # a complete sweep from an earlier run of this script (same --work) is reused
        return measure(load_log(where))
    except LogError:
        return measure(simulated_sweep(family, serial, where))


def window(values: list[float], key: str) -> tuple[float, float]:
    v = np.asarray(values, dtype=float)
    mean, sd = float(np.mean(v)), float(np.std(v, ddof=1))
    half = max(K_SD * sd, REL_FLOOR * abs(mean), ABS_FLOOR.get(key, 0.0))
    return mean - half, mean + half


def toml_spec(name: str, description: str, windows: dict[str, tuple[float, float]]) -> str:
    lines = [f"# written by benchmarks/acceptance_spec.py: {description}", f'name = "{name}"',
             f'description = "{description}"', "", FIT_TABLE,
             "[physical]", "# measurement = [low, high] (tecctl.acceptance.physical)"]
    lines += [f"{k} = [{lo:.6g}, {hi:.6g}]" for k, (lo, hi) in windows.items()]
    return "\n".join([*lines, "", LOOP_TABLE])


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
        measured = {key: fut.result() for key, fut in futures.items()}
    joined: dict[str, tuple[float, float]] = {}
    for fam in families:
        windows: dict[str, tuple[float, float]] = {}
        for key in MEASUREMENTS:
            vals = [measured[fam, s][key] for s in serials]
            if any(v is None or not math.isfinite(v) for v in vals):
                continue  # not measurable on this family: no window
            windows[key] = window([float(v) for v in vals if v is not None], key)
            lo, hi = joined.get(key, windows[key])
            joined[key] = (min(lo, windows[key][0]), max(hi, windows[key][1]))
        desc = (f"{fam}: golden modules {serials[0]}-{serials[-1]}, mean ± max({K_SD:g} sd, "
                f"{100 * REL_FLOOR:g} %)")
        (args.out / f"{fam}.toml").write_text(toml_spec(fam, desc, windows))
        print(f"{fam}: {len(windows)} windows -> {args.out / f'{fam}.toml'}")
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
