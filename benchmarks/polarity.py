"""Issue 17's goals, measured: reversed polarity caught by the commissioning check before the cold
side moves 1 K, and no run out of the Tc window by more than 0.5 K.

N seeded trials, each an emulated MeCom board (the MeCom protocol end to end, on a virtual clock:
the tests' ``script://`` link, :mod:`tests.virtual_boards`, so nothing sleeps) with its own
module serial (the ±10 % spread), preset (paper or butterfly, alternating), idle start
temperature (uniform 15-40 °C: the ambient shifted so the module rests there) and wiring
(normal or reversed leads, alternating). Per trial:

1. **check**: :func:`tecctl.commission.commission` with the default ``--polarity normal``;
   the true cold side (the emulator's plant, not the sensor) is tracked throughout;
2. **run**: the paper PID, a +1 K step after a 2 s pre-roll, 10 s, with ``--polarity`` set to
   what the check found (a reversed board run with ``--polarity reversed``);
3. **unchecked**: the same run with the polarity the check would have refused (what a skipped
   check, ``--no-check``, does): the runaway watch must stop it.

Reported: reversed boards caught by the check, and caught before their cold side moved 1 K;
false alarms on normal boards; check duration and excursion; runs whose true cold side exceeded
the window's upper edge by more than 0.5 K (runs 2 and 3); how the unchecked runs ended.

    python benchmarks/polarity.py [--trials 40] [--seed 17] [--out benchmarks/reports/polarity.md]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))  # virtual_boards, scripted_port: the virtual-time links

from virtual_boards import Rig, make_rig, virtual_links  # noqa: E402

from tecctl.commission import commission  # noqa: E402
from tecctl.control.controllers import PidController  # noqa: E402
from tecctl.control.loop import run_closed_loop  # noqa: E402
from tecctl.control.scenarios import Scenario  # noqa: E402
from tecctl.driver import DEFAULT_TC_MAX_C, Limits  # noqa: E402
from tecctl.errors import LimitTrip  # noqa: E402

WINDOW_MARGIN_K = 0.5
MOVE_BUDGET_K = 1.0


class Truth:
    """The true cold side of a rig's module at every plant step."""

    def __init__(self, rig: Rig) -> None:
        self.sim = rig.plant.sim
        self.values = [self.now()]
        orig = self.sim.advance

        def advance(now: float, current: float) -> None:
            orig(now, current)
            self.values.append(self.now())

        self.sim.advance = advance  # type: ignore[method-assign]

    def now(self) -> float:
        return float(self.sim.truth(0.0)["tc"])

    def mark(self) -> int:
        return len(self.values)

    def since(self, k: int) -> np.ndarray:
        return np.array(self.values[max(0, k - 1):])


def step_scenario(start: float) -> Scenario:
    return Scenario("polarity-step", "+1 K at 1 s", 10.0, start,
                    [(0.0, start), (1.0, start + 1.0)], [])


def closed_loop(rig: Rig, polarity: str, start: float, limits: Limits) -> str:
    """The paper PID's step on ``rig`` (pre-roll 2 s); how it ended."""
    try:
        with rig.driver(limits=limits, polarity=polarity) as drv:
            run_closed_loop(drv, PidController(), step_scenario(start), preroll_s=2.0)
        return "completed"
    except LimitTrip as exc:
        return "runaway stop" if "runaway" in str(exc) else f"window trip: {exc}"


def trial(k: int, rng: np.random.Generator) -> dict[str, Any]:
    preset = ("paper", "butterfly")[(k // 2) % 2]
    leads = ("normal", "reversed")[k % 2]
    start = float(rng.uniform(15.0, 40.0))
    serial = f"SN{7000 + k:04d}"
    limits = Limits()
    out: dict[str, Any] = {"trial": k, "preset": preset, "leads": leads, "serial": serial,
                           "start_c": start}
    rig = make_rig("mecom", module=serial, seed=k, preset=preset, leads=leads, initial_tc=start)
    try:
        truth = Truth(rig)
        mark = truth.mark()
        with rig.driver(limits=limits) as drv:
            res = commission(drv)
        tc = truth.since(mark)
        out.update(check_ok=res.ok, found=res.polarity, check_s=res.duration_s,
                   check_move_k=float(np.max(np.abs(tc - tc[0]))), off=not rig.output_live())
        right = "reversed" if res.polarity == "reversed" else "normal"
        wrong = "normal" if right == "reversed" else "reversed"
        for name, pol in (("run", right), ("unchecked", wrong)):
            mark = truth.mark()
            end = closed_loop(rig, pol, truth.now(), limits)
            tc = truth.since(mark)
            out[f"{name}_end"] = end
            out[f"{name}_peak_c"] = float(np.max(tc))
            out[f"{name}_move_k"] = float(np.max(np.abs(tc - tc[0])))
            out[f"{name}_off"] = not rig.output_live()
            rig.settle(3.0)  # the board idles between runs (output off)
    finally:
        rig.close()
    return out


def report(rows: list[dict[str, Any]], seed: int, wall_s: float) -> str:
    rev = [r for r in rows if r["leads"] == "reversed"]
    nor = [r for r in rows if r["leads"] == "normal"]
    caught = [r for r in rev if r["found"] == "reversed" and not r["check_ok"]]
    caught_1k = [r for r in caught if r["check_move_k"] < MOVE_BUDGET_K]
    false_alarms = [r for r in nor if not r["check_ok"]]
    edge = DEFAULT_TC_MAX_C + WINDOW_MARGIN_K
    runs = [(r, n) for r in rows for n in ("run", "unchecked")]
    over = [(r, n) for r, n in runs if r[f"{n}_peak_c"] > edge]
    completed = [r for r in rows if r["run_end"] == "completed"]
    stopped = [r for r in rows if r["unchecked_end"] == "runaway stop"]
    every_off = all(r["off"] and r["run_off"] and r["unchecked_off"] for r in rows)
    moves = np.array([r["check_move_k"] for r in rows])
    secs = np.array([r["check_s"] for r in rows])
    un_moves = np.array([r["unchecked_move_k"] for r in rows])

    def pct(a: int, b: int) -> str:
        return f"{a}/{b} ({100.0 * a / b:.0f} %)" if b else "0/0"

    lines = [
        "# Polarity and runaway (issue 17)", "",
        f"`python benchmarks/polarity.py --trials {len(rows)} --seed {seed}` "
        f"({wall_s:.0f} s wall). Emulated MeCom boards on a virtual clock; paper and butterfly "
        "presets alternating, module serials SN7000…, idle start 15-40 °C, leads normal and "
        f"reversed alternating; window [-5, {DEFAULT_TC_MAX_C:g}] °C (the default). Temperatures "
        "are the emulator's true cold side, not the sensor.", "",
        "| goal | result |", "|---|---|",
        f"| reversed polarity detected by the check before the cold side moves {MOVE_BUDGET_K:g} K "
        f"| **{pct(len(caught_1k), len(rev))}** |",
        f"| runs exceeding the window by more than {WINDOW_MARGIN_K:g} K "
        f"| **{len(over)} of {len(runs)}** |", "",
        "| detail | result |", "|---|---|",
        f"| reversed boards the check flags reversed | {pct(len(caught), len(rev))} |",
        f"| false alarms on normally wired boards | {pct(len(false_alarms), len(nor))} |",
        f"| check duration (median / max) | {np.median(secs):.2f} / {np.max(secs):.2f} s |",
        f"| cold-side excursion during the check (median / max) | "
        f"{1e3 * np.median(moves):.0f} / {1e3 * np.max(moves):.0f} mK |",
        f"| runs with the polarity the check found that completed | "
        f"{pct(len(completed), len(rows))} |",
        f"| unchecked runs (wrong polarity) stopped by the runaway watch | "
        f"{pct(len(stopped), len(rows))} |",
        f"| their cold-side excursion before the stop (median / max) | "
        f"{np.median(un_moves):.2f} / {np.max(un_moves):.2f} K |",
        f"| output off after every check and run | {'yes' if every_off else 'NO'} |",
        f"| hottest true cold side in any run | "
        f"{max(max(r['run_peak_c'], r['unchecked_peak_c']) for r in rows):.2f} °C |", "",
    ]
    odd = [r for r in rows if r["run_end"] != "completed" or r["unchecked_end"] != "runaway stop"]
    if odd:
        lines += ["Trials that did not end as expected:", ""]
        lines += [f"- trial {r['trial']} ({r['preset']} {r['serial']}, {r['leads']}, "
                  f"{r['start_c']:.1f} °C): run {r['run_end']}; unchecked {r['unchecked_end']}"
                  for r in odd]
        lines.append("")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=40)
    ap.add_argument("--seed", type=int, default=17)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "reports" / "polarity.md")
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    t0 = time.time()
    rows = []
    with virtual_links():
        for k in range(args.trials):
            rows.append(trial(k, rng))
            r = rows[-1]
            print(f"{k:3d} {r['preset']:9s} {r['leads']:8s} start {r['start_c']:5.1f} °C: "
                  f"check {r['found']:8s} ({r['check_move_k'] * 1e3:4.0f} mK, "
                  f"{r['check_s']:.2f} s); run {r['run_end']}; unchecked {r['unchecked_end']} "
                  f"(moved {r['unchecked_move_k']:.2f} K)", flush=True)
    text = report(rows, args.seed, time.time() - t0)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
