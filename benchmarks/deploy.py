"""Issue 17 item 4's goal, measured: after ``deploy``, the board's own loop settles a 2 K step in
the emulator within 1.5x what the host loop achieves with the same gains (the host with its full
2-DOF tuning, prefilter included: what tecctl would otherwise run), and its verify passes at the
default criteria.

Per module (serials seed the ±10 % spread; paper preset), on one emulated MeCom board (the MeCom
protocol end to end on a virtual clock: the tests' ``script://`` link, :mod:`tests.virtual_boards`,
so nothing sleeps):

1. **tune** on the board (``tecctl tune``'s pipeline: relay test, AMIGO, closed-loop check,
   no search);
2. **host loop**: the tuning as tecctl runs it (``autotuned-pid``: setpoint weight b and its
   prefilter), 100 Hz over MeCom, target 25 °C -> 27 °C -> 25 °C, 20 s each after a 30 s
   pre-roll; and the same gains as a plain PID (b = 1, no prefilter: what the board's PID is);
3. **board loop**: :func:`tecctl.deploy.deploy_to_board` starting from the same gains (Kp,
   Ti = Kp/Ki, Td = Kd/Kp), with its default board search (Kp/Ti/Td in x1.25 steps at the
   fastest ramp, then the ramp ladder while nothing passes; at most 10 verify steps), the
   same step pattern on the board's own 10 ms loop, read at 100 Hz.

Then, on the first module, the board's verify at a range of fixed ramp rates: why no single
rate gives both the overshoot and the settling.

Both are scored on the measured object temperature (a board reports no truth) with
:mod:`tecctl.control.metrics` (settling into ±10 mK, held 2 s). Ratio = board / host settling of
the 2 K step (up), and of the worse of the two changes.

    python benchmarks/deploy.py [--modules SN1001,SN1002,SN1003,SN1004] [--out benchmarks/reports/deploy.md]
    python benchmarks/deploy.py --fast --out /tmp/deploy.md     # SN1001, two ramp rates

``--fast`` (the test suite's smoke run): one module (:data:`FAST_MODULES`) and the rate sweep at
:data:`FAST_SWEEP_RATES` only; the same stages otherwise.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))  # virtual_boards, scripted_port: the virtual-time links

from virtual_boards import make_rig, virtual_links  # noqa: E402

from tecctl.control.tunepipe import tune_verified  # noqa: E402
from tecctl.control.verify import check_scenario, score_try  # noqa: E402
from tecctl.deploy import deploy_criteria, deploy_to_board, host_step, plan_deploy  # noqa: E402
from tecctl.driver import Limits  # noqa: E402

GOAL_RATIO = 1.5
TARGET_C = 25.0
STEP_K = 2.0
HOLD_S = 20.0
PREROLL_S = 30.0


def one_module(serial: str) -> dict[str, Any]:
    rig = make_rig("mecom", module=serial, initial_tc=TARGET_C)
    try:
        limits = Limits(current_a=1.5)
        with rig.driver(limits=limits) as drv:
            tuning = tune_verified(drv, "relay", "amigo", TARGET_C,
                                   {"preroll_s": 10.0, "relay_a": 0.3, "hysteresis_k": 0.01},
                                   limit_a=1.5, search=False)
        plan = plan_deploy(tuning, "rule", TARGET_C, step_k=STEP_K)
        scen = check_scenario(TARGET_C, STEP_K, HOLD_S)
        criteria = deploy_criteria(STEP_K, HOLD_S)
        with rig.driver(limits=limits) as drv:
            t, tc = host_step(drv, tuning, scen, PREROLL_S)
        host, _ = score_try(t, tc, scen, criteria)
        with rig.driver(limits=limits) as drv:
            t, tc = host_step(drv, plan.plain_tuning(tuning), scen, PREROLL_S)
        plain, _ = score_try(t, tc, scen, criteria)
        with rig.driver(limits=limits) as drv:
            res = deploy_to_board(drv, plan, step_k=STEP_K, hold_s=HOLD_S, preroll_s=PREROLL_S,
                                  criteria=criteria)
        board = res.metrics
        return {"serial": serial, "plan": res.plan, "file_plan": plan, "host": host, "plain": plain, "board": board,
                "tries": res.tries, "tuning": tuning,
                "b": tuning.setpoint_weight, "error": res.error,
                "passed": res.passed, "failures": res.failures,
                "off": not rig.output_live()}
    finally:
        rig.close()


SWEEP_RATES = (1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 10.0, 20.0, 50.0)
#: --fast: the module and the rates swept
FAST_MODULES = "SN1001"
FAST_SWEEP_RATES = (1.0, 50.0)
REPORT = ROOT / "benchmarks" / "reports" / "deploy.md"


def rate_sweep(serial: str, tuning: Any, rates: tuple[float, ...] = SWEEP_RATES
               ) -> list[tuple[float, dict[str, Any], bool]]:
    """The board's verify at each of ``rates`` (K/s), no search: (rate, metrics, passed)
    each."""
    rig = make_rig("mecom", module=serial, initial_tc=TARGET_C)
    out = []
    try:
        for rate in rates:
            plan = plan_deploy(tuning, "rule", TARGET_C, step_k=STEP_K, ramp_k_per_s=rate)
            with rig.driver(limits=Limits(current_a=1.5)) as drv:
                res = deploy_to_board(drv, plan, step_k=STEP_K, hold_s=HOLD_S,
                                      preroll_s=PREROLL_S, criteria=deploy_criteria(STEP_K,
                                                                                    HOLD_S),
                                      search_ramp=False, board_search=False)
            out.append((rate, res.metrics, res.passed))
    finally:
        rig.close()
    return out


def _ratio(a: float, b: float) -> float:
    return a / b if b > 0 and math.isfinite(a) and math.isfinite(b) else math.nan


def _pair(m: dict[str, Any], key: str, fmt: str) -> str:
    return " / ".join(format(v, fmt) for v in m[key])


def report(rows: list[dict[str, Any]], sweep: list[tuple[float, dict[str, Any], bool]],
           took_s: float, command: str = "python benchmarks/deploy.py") -> str:
    lines = [
        "# Deploy: the board's own loop (gains searched on it, with its setpoint ramp) vs the host loop on the file's gains",
        "",
        f"Generated by `{command}` (emulated MeCom board on a virtual clock; "
        f"{took_s:.0f} s). Per module: tuned on the board (relay, AMIGO, checked), then a "
        f"{TARGET_C:g} -> {TARGET_C + STEP_K:g} -> {TARGET_C:g} °C pattern ({HOLD_S:g} s each "
        "after a 30 s pre-roll) on the host (100 Hz over MeCom) with the full tuning "
        "(`autotuned-pid`: b and its prefilter) and with the same gains as a plain PID, and on "
        "the board's own 10 ms loop after `deploy` (plain PID + Coarse Temp Ramp, with the "
        "board search: from the file's gains, Kp/Ti/Td in x1.25 steps on the board's loop at "
        "the fastest ramp, then the rule's ramp ladder while nothing passes; the fastest pass "
        "kept; at most 10 verify steps). Settling "
        "into ±10 mK of the measured object temperature (s), up / down; overshoot (mK). Ratio: "
        "board settling / host settling, the larger of the up step's and the worse change's, "
        "against the host's 2-DOF loop and against the host's plain PID with the file's gains.",
        "",
        "| module | file Kp / Ti (A/K, s) | b | board Kp / Ti / ramp kept (A/K, s, K/s) | "
        "trials (passed) | host 2-DOF settle (s) | host plain settle (s) | board settle (s) | "
        "ratio vs 2-DOF | ratio vs plain | host 2-DOF / plain / board overshoot (mK) | "
        "verify | output off after |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    ratios: dict[str, list[float]] = {"2-DOF": [], "plain": []}
    for r in rows:
        s, h, p, b = r["plan"].settings, r["host"], r["plain"], r["board"]
        both = []
        for name, ref in (("2-DOF", h), ("plain", p)):
            up = _ratio(b["settling_each_s"][0], ref["settling_each_s"][0])
            worst = _ratio(b["settling_worst_s"], ref["settling_worst_s"])
            x = max(up, worst) if not (math.isnan(up) or math.isnan(worst)) else math.nan
            ratios[name].append(x)
            both.append(x)
        verdict = "pass" if r["passed"] else "fail: " + "; ".join(r["failures"] or [r["error"]])
        file_plan = r["file_plan"].settings
        ramp = "none" if s.ramp_k_per_s is None else f"{s.ramp_k_per_s:.3g}"
        n_pass = sum(t["passed"] for t in r["tries"])
        lines.append(
            f"| {r['serial']} | {file_plan.kp_a_per_k:.3g} / {file_plan.ti_s:.3g} | "
            f"{r['b']:.2g} | {s.kp_a_per_k:.3g} / {s.ti_s:.3g} / {ramp} | "
            f"{len(r['tries'])} ({n_pass}) | "
            f"{_pair(h, 'settling_each_s', '.2f')} | {_pair(p, 'settling_each_s', '.2f')} | "
            f"{_pair(b, 'settling_each_s', '.2f')} | {both[0]:.2f} | {both[1]:.2f} | "
            f"{_pair(h, 'overshoot_each_mk', '.0f')} ; {_pair(p, 'overshoot_each_mk', '.0f')} ; "
            f"{_pair(b, 'overshoot_each_mk', '.0f')} | {verdict} | "
            f"{'yes' if r['off'] else 'NO'} |")
    passed = sum(r["passed"] for r in rows)
    lines += ["", f"Verify at the default criteria (overshoot ≤ 5 % of the step, settling ≤ "
                  f"half the hold): **{passed} of {len(rows)} pass**.", ""]
    for name, what in (("2-DOF", "the host's full 2-DOF loop (b and its prefilter)"),
                       ("plain", "the host's plain PID with the file's (original) gains")):
        xs = ratios[name]
        worst_ratio = max(xs) if xs and not any(map(math.isnan, xs)) else math.nan
        met = bool(xs) and all(x <= GOAL_RATIO for x in xs)
        lines.append(f"- Goal \"board ≤ {GOAL_RATIO:g}x host (same gains)\" against {what}: "
                     f"**{'met' if met else 'NOT met'}** (largest ratio, up step or worst "
                     f"change: {worst_ratio:.2f}).")
    if sweep:
        lines += ["", f"## Why: the board's verify at fixed ramp rates ({rows[0]['serial']}, "
                      "no search)", "",
                  "| ramp (K/s) | settle up / down (s) | overshoot up / down (mK) | verify |",
                  "|---|---|---|---|"]
        for rate, m, ok in sweep:
            lines.append(f"| {rate:g} | {_pair(m, 'settling_each_s', '.2f')} | "
                         f"{_pair(m, 'overshoot_each_mk', '.0f')} | "
                         f"{'pass' if ok else 'fail'} |")
        lines += ["", "A ramp is not the prefilter: the prefilter 1/(Tr s + 1) with Tr = Ti "
                      "cancels the PI zero, a rate limit cannot. Up to where the current "
                      "saturates, the overshoot after a ramp grows about in proportion to its "
                      "rate, and falls back once a ramp is fast enough to saturate the current; on "
                      "some modules even that (and the plain PID on the host) overshoots the down "
                      "step beyond the limit, and only a ramp slow enough to take about a second "
                      "passes. Where the fastest rate passes, no slower one settles sooner: "
                      "so the board search steps the gains at the fastest rate first (the "
                      "board's plain PID wants other gains than the host's 2-DOF loop), and "
                      "goes down the ramp ladder only while nothing passes."]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--modules", default=None,
                    help=f"default SN1001,SN1002,SN1003,SN1004 (--fast: {FAST_MODULES})")
    ap.add_argument("--out", type=Path, default=None,
                    help="the report; default benchmarks/reports/deploy.md (--fast: "
                         "deploy_fast.md in the temporary directory)")
    ap.add_argument("--fast", action="store_true",
                    help=f"one module, the ramp sweep at {', '.join(map(str, FAST_SWEEP_RATES))} "
                         "K/s only (the test suite's smoke run)")
    args = ap.parse_args()
    modules = args.modules or (FAST_MODULES if args.fast else "SN1001,SN1002,SN1003,SN1004")
    if args.out is None:
        args.out = Path(tempfile.gettempdir()) / "deploy_fast.md" if args.fast else REPORT
    rates = FAST_SWEEP_RATES if args.fast else SWEEP_RATES
    t0 = time.perf_counter()
    with virtual_links():
        rows = [one_module(s.strip()) for s in modules.split(",") if s.strip()]
        sweep = rate_sweep(rows[0]["serial"], rows[0]["tuning"], rates) if rows else []
    text = report(rows, sweep, time.perf_counter() - t0,
                  "python benchmarks/deploy.py" + "".join(f" {a}" for a in sys.argv[1:]))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
