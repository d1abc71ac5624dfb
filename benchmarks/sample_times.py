"""Issue 17's third goal, measured: under every fault kind of the emulators' fault matrix, no
logged sample time differs from when the sample was taken by more than the stated tolerance
without being marked, and ``fit`` on such a log reproduces the fit on a clean log of the same
module within its seed spread, or refuses.

Each sweep is ``tecctl excite`` (the CLI in-process, its commissioning check included) against an
emulated board (MeCom, ASCII, CAN) on a virtual clock (the tests' links,
:mod:`tests.virtual_boards`: the board's protocol end to end, nothing sleeps). The truth comes
from the emulator, not from tecctl: every sensor reading the board takes (its clock, its value)
and every current its output stage is set to. Each log row is matched to the reading its
temperature came from (the latest board reading with the row's value, to the wire's resolution)
and to the first time the board applied the row's current. Per row, with ``tol`` the log's
``late_tolerance_s``:

- **measured time wrong**: ``|t_meas_s - taken| > tol`` (the measured column is not the truth),
  counted apart for rows marked ``late`` (which ``fit`` refuses whatever their time says);
- **unmarked late**: a row not marked ``late`` whose reading was taken, or whose current was
  applied, more than ``tol`` off its scheduled ``t_s`` (the time axis ``fit`` trains on).

The goal's first half holds where both unmarked counts are 0.

Each fault fires once, 40 % into the sweep by the board's clock (``NAME@Ts``), and ``lossy``
loses one reply (a status frame on CAN) every 0.5 s from there on. Every log is then given to
``fit``'s loader (:func:`tecctl.fitting.load_fit_inputs`); where it accepts it, the default model
(arxk, every row) is fitted and scored by its dT/dt RMSE on a noise-free reference sweep of the
same module with another excitation (the fitted logs never see it). The seed spread is that of
the clean logs' fits (the emulator's noise seed varied: a fault that changes what follows it, a
lost CAN frame for one, gives the rest of the sweep another noise realisation); a log's fit
*reproduces* when its RMSE is at most the clean fits' mean plus three of their standard
deviations. A clean log of one more seed, outside the spread, is judged the same way (the
control: the criterion passes an unfaulted log).

    python benchmarks/sample_times.py [--fast] [--seeds 8] [--duration 240] \
        [--out benchmarks/reports/sample_times.md]
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))  # virtual_boards, scripted_port: the virtual-time links

import pytest  # noqa: E402  (its MonkeyPatch points the CLI's drivers at a rig's clock)
from typer.testing import CliRunner  # noqa: E402
from virtual_boards import Rig, make_rig, virtual_links  # noqa: E402

from tecctl.cli import app  # noqa: E402
from tecctl.errors import TecctlError  # noqa: E402
from tecctl.fitting import FitOptions, load_fit_inputs  # noqa: E402
from tecctl.log import load_log  # noqa: E402
from tecctl.surrogate.efficient import fit_efficient  # noqa: E402
from tecctl.surrogate.features import build_dataset  # noqa: E402
from tecctl_drivers.emulators import ascii_emu, can_emu, mecom_emu  # noqa: E402
from tecctl_drivers.registry import get_driver_class  # noqa: E402

BOARDS = ("mecom", "ascii", "can")
SUPPORTED = {"mecom": mecom_emu.SUPPORTED_FAULTS, "ascii": ascii_emu.SUPPORTED_FAULTS,
             "can": can_emu.SUPPORTED_FAULTS}
#: the resolution of the temperature on each wire (FLOAT32 of ~25 °C, '%.4f', the DBC's 1 mK),
#: widened a little: a row's value matches a board reading within it
WIRE_TC = {"mecom": 1e-5, "ascii": 6e-5, "can": 6e-4}
#: an error code the driver retries (a busy board) and one it stops on, per protocol
ERRORS = {"mecom": ("error2", "error5"), "ascii": ("error103",), "can": ("error3",)}
MODULE = "SN1701"
PROFILE = "calibration-small"
REFERENCE_PROFILE_SEED = 99  # the reference sweep's excitation (the fitted logs use the profile's)
FAULT_AT = 0.4  # of the sweep's duration, after the board's first request (the check included)
LOSSY_EVERY_S = 0.5


def fault_cases(board: str, at_s: float, duration: float) -> list[tuple[str, list[str]]]:
    """(label, --fault specs) for every fault kind ``board``'s emulator supports."""
    cases: list[tuple[str, list[str]]] = []
    for kind in sorted(SUPPORTED[board]):
        if kind == "error":
            cases += [(code, [f"{code}@{at_s:g}s"]) for code in ERRORS[board]]
        else:
            cases.append((kind, [f"{kind}@{at_s:g}s"]))
    n = int((duration - at_s) / LOSSY_EVERY_S)
    cases.append(("lossy", [f"drop@{at_s + LOSSY_EVERY_S * k:g}s" for k in range(n)]))
    return cases


@dataclass
class Truth:
    """What the emulated board did, on its own clock: every sensor reading (time, value) and
    every current its output stage was set to (time, amps); the driver's reads and writes, in
    order, with where the board's lists stood."""

    readings: list[tuple[float, float]] = field(default_factory=list)
    commands: list[tuple[float, float]] = field(default_factory=list)
    reads: list[tuple[float, float, int]] = field(default_factory=list)  # (s.t, s.tc, n readings)
    writes: list[tuple[int, int]] = field(default_factory=list)  # commands before, after
    events: list[tuple[str, int]] = field(default_factory=list)  # ("read"|"write", index)

    def attach(self, rig: Rig, mp: pytest.MonkeyPatch) -> None:
        plant = rig.plant
        reading, command = plant._sensor_reading, plant.set_command

        def sensor() -> float:
            v = reading()
            self.readings.append((plant.clock.now(), v))
            return v

        def set_command(amps: float) -> None:
            self.commands.append((plant.clock.now(), float(amps)))
            command(amps)

        mp.setattr(plant, "_sensor_reading", sensor)
        mp.setattr(plant, "set_command", set_command)
        cls = get_driver_class(rig.kind)
        read, write = cls.read, cls.set_current

        def driver_read(drv: Any) -> Any:
            s = read(drv)
            self.events.append(("read", len(self.reads)))
            self.reads.append((float(s.t), float(s.tc), len(self.readings)))
            return s

        def driver_write(drv: Any, amps: float) -> float:
            before = len(self.commands)
            out = write(drv, amps)
            self.events.append(("write", len(self.writes)))
            self.writes.append((before, len(self.commands)))
            return out

        mp.setattr(cls, "read", driver_read)
        mp.setattr(cls, "set_current", driver_write)


def sweep(board: str, out: Path, seed: int, faults: list[str], duration: float,
          noise: bool = True, profile_seed: int | None = None) -> tuple[Any, Truth]:
    """``tecctl excite`` (its check included) against an emulated ``board``; the CLI's result and
    the board's truth."""
    truth = Truth()
    with virtual_links():
        rig = make_rig(board, faults=faults, module=MODULE, seed=seed, noise=noise)
        try:
            with pytest.MonkeyPatch.context() as mp:
                rig.drive_the_cli(mp)
                truth.attach(rig, mp)
                args = ["excite", "--driver", board, *rig.cli_options, "--profile", PROFILE,
                        "--duration", f"{duration:g}", "--out", str(out), "--force",
                        "--db", "none"]
                if profile_seed is not None:
                    args += ["--seed", str(profile_seed)]
                result = CliRunner().invoke(app, args)
        finally:
            rig.close()
    return result, truth


def audit_rows(board: str, log_dir: Path, truth: Truth) -> dict[str, Any]:
    """Each log row against the board's truth (module docstring)."""
    import csv
    import json

    meta = json.loads((log_dir / "meta.json").read_text())
    with (log_dir / "samples.csv").open() as f:
        rows = list(csv.DictReader(f))
    tol = float(meta["late_tolerance_s"])
    q = WIRE_TC[board]
    write_after = {}  # read index -> the write that followed it
    last_read = None
    for kind, k in truth.events:
        if kind == "read":
            last_read = k
        elif last_read is not None and last_read not in write_after:
            write_after[last_read] = k
    j = 0
    unmatched = wrong_meas = wrong_marked = unmarked = late_rows = 0
    worst_meas = worst_unmarked = 0.0
    for row in rows:
        tc, t_s, t_meas = float(row["tc_c"]), float(row["t_s"]), float(row["t_meas_s"])
        late = row["late"] == "1"
        late_rows += late
        while j < len(truth.reads) and abs(truth.reads[j][1] - tc) > 1.5e-6:
            j += 1
        if j == len(truth.reads):
            unmatched += 1
            break
        s_t, s_tc, n = truth.reads[j]
        # the latest board reading with this value before the driver returned
        taken = next((t for t, v in reversed(truth.readings[:n]) if abs(v - s_tc) <= q), None)
        w = write_after.get(j)
        j += 1
        if taken is None or w is None:
            unmatched += 1
            continue
        t0 = s_t - t_meas  # the run's start on the host's clock (same epoch as the board's)
        err_meas = t_meas - (taken - t0)
        worst_meas = max(worst_meas, abs(err_meas))
        if abs(err_meas) > tol:
            wrong_marked += late
            wrong_meas += not late
        before, after = truth.writes[w]
        applied = truth.commands[before][0] - t0 if after > before else None
        lag_taken = (taken - t0) - t_s
        lag_applied = (applied - t_s) if applied is not None else 0.0
        if not late:
            lag = max(abs(lag_taken), lag_applied)
            worst_unmarked = max(worst_unmarked, lag)
            unmarked += lag > tol
    return {"rows": len(rows), "late": late_rows, "tol_s": tol, "unmatched": unmatched,
            "wrong_meas": wrong_meas, "wrong_marked": wrong_marked,
            "worst_meas_ms": 1e3 * worst_meas,
            "unmarked": unmarked, "worst_unmarked_ms": 1e3 * worst_unmarked,
            "complete": bool(meta.get("complete")), "end": str(meta.get("end_reason", ""))}


def fit_score(log_dir: Path, reference: Any) -> tuple[float | None, str]:
    """The arxk fit's dT/dt RMSE (K/s) on the reference dataset, or None and why fit refused."""
    try:
        inputs = load_fit_inputs(log_dir, FitOptions(budget="100%", model="arxk"))
    except TecctlError as exc:
        return None, str(exc).replace(str(log_dir) + ": ", "")
    res = fit_efficient(inputs.dataset, "arxk", "100%", seed=0)
    pred, _ = res.model.predict(reference.cols)
    return float(np.sqrt(np.mean((pred - reference.y) ** 2))), ""


def run_board(board: str, seeds: int, duration: float, work: Path) -> dict[str, Any]:
    ref_dir = work / f"{board}-reference"
    r, _ = sweep(board, ref_dir, seed=1000, faults=[], duration=duration, noise=False,
                 profile_seed=REFERENCE_PROFILE_SEED)
    if r.exit_code != 0:
        raise SystemExit(f"error: the {board} reference sweep failed: {r.output[-400:]}")
    reference = build_dataset(load_log(ref_dir))
    cases: list[dict[str, Any]] = []
    clean_rmse = []
    for seed in range(seeds + 1):  # the last: the held-out control
        d = work / f"{board}-clean-{seed}"
        r, truth = sweep(board, d, seed=seed, faults=[], duration=duration)
        audit = audit_rows(board, d, truth)
        rmse, why = fit_score(d, reference)
        if r.exit_code != 0 or rmse is None:
            raise SystemExit(f"error: clean {board} sweep seed {seed} failed: exit "
                             f"{r.exit_code}, {why or r.output[-400:]}")
        held_out = seed == seeds
        if not held_out:
            clean_rmse.append(rmse)
        cases.append({"fault": f"none (seed {seed}{', held out' if held_out else ''})",
                      "exit": r.exit_code, **audit, "rmse": rmse, "refused": ""})
        print(f"{board} clean seed {seed}: {audit['rows']} rows, rmse {rmse:.4g}", flush=True)
    at_s = FAULT_AT * duration
    for label, specs in fault_cases(board, at_s, duration):
        d = work / f"{board}-{label}"
        r, truth = sweep(board, d, seed=0, faults=specs, duration=duration)
        if not (d / "samples.csv").exists():
            cases.append({"fault": label, "exit": r.exit_code, "rows": 0, "late": 0,
                          "tol_s": float("nan"), "unmatched": 0, "wrong_meas": 0,
                          "wrong_marked": 0,
                          "worst_meas_ms": 0.0, "unmarked": 0, "worst_unmarked_ms": 0.0,
                          "complete": False, "end": "no log", "rmse": None,
                          "refused": "no log"})
            continue
        audit = audit_rows(board, d, truth)
        rmse, why = fit_score(d, reference)
        cases.append({"fault": label, "exit": r.exit_code, **audit, "rmse": rmse,
                      "refused": why})
        print(f"{board} {label}: exit {r.exit_code}, {audit['rows']} rows, {audit['late']} late, "
              f"unmarked {audit['unmarked']}, wrong t_meas {audit['wrong_meas']}, "
              f"fit {'refused' if rmse is None else f'{rmse:.4g}'}", flush=True)
    return {"board": board, "cases": cases, "clean": clean_rmse}


def spread_limit(clean: list[float]) -> float:
    """The worst RMSE (K/s) a fit within the clean seed spread has: mean + 3 sd."""
    return float(np.mean(clean) + 3.0 * np.std(clean, ddof=1))


def verdict(case: dict[str, Any], clean: list[float]) -> str:
    if case["fault"].startswith("none") and "held out" not in case["fault"]:
        return "clean"
    if case["rmse"] is None:
        return "refused"
    return ("reproduces" if case["rmse"] <= spread_limit(clean)
            else "OUTSIDE the seed spread")


def report(results: list[dict[str, Any]], args: argparse.Namespace, wall_s: float,
           cpu_s: float) -> str:
    cmd = "python benchmarks/sample_times.py" + (" --fast" if args.fast else "")
    lines = [
        "# True sample times and fit under every fault (issue 17, goal 3)",
        "",
        f"Generated by `{cmd}` (seeds {args.seeds}, sweeps of {args.duration:g} s of the "
        f"`{PROFILE}` profile on module {MODULE}, faults at {FAULT_AT:.0%} of the sweep; "
        f"{wall_s:.0f} s wall, {cpu_s:.0f} s CPU). Method: the script's docstring.",
        "",
    ]
    total_unmarked = sum(c["unmarked"] for r in results for c in r["cases"])
    total_wrong = sum(c["wrong_meas"] for r in results for c in r["cases"])
    total_wrong_marked = sum(c["wrong_marked"] for r in results for c in r["cases"])
    total_rows = sum(c["rows"] for r in results for c in r["cases"])
    total_unmatched = sum(c["unmatched"] for r in results for c in r["cases"])
    outside = [(r["board"], c["fault"]) for r in results for c in r["cases"]
               if verdict(c, r["clean"]) == "OUTSIDE the seed spread"
               and not c["fault"].startswith("none")]
    n_faults = sum(1 for r in results for c in r["cases"] if not c["fault"].startswith("none"))
    controls = [(r["board"], verdict(c, r["clean"])) for r in results for c in r["cases"]
                if "held out" in c["fault"]]
    lines += [
        "## Summary",
        "",
        f"- rows audited: {total_rows} ({total_unmatched} not matched to a board reading)",
        f"- rows not marked late whose measured time is off the truth by more than the "
        f"tolerance: {total_wrong}",
        f"- rows marked late whose measured time is off the truth by more than the tolerance "
        f"(refused by fit; the measured time is when the reply arrived): {total_wrong_marked}",
        f"- rows taken or commanded later than the tolerance and not marked late: "
        f"{total_unmarked}",
        f"- faulted logs whose fit is outside the clean seed spread (neither reproduced nor "
        f"refused): {len(outside)} of {n_faults}"
        + (": " + ", ".join(f"{b} {f}" for b, f in outside) if outside else ""),
        "- the held-out clean log (the criterion's control): "
        + ", ".join(f"{b} {v}" for b, v in controls),
        "",
    ]
    for r in results:
        clean = r["clean"]
        lines += [
            f"## {r['board']}",
            "",
            f"Clean fits' RMSE on the reference: {min(clean):.4g} to {max(clean):.4g} K/s "
            f"(mean {np.mean(clean):.4g}, sd {np.std(clean, ddof=1):.2g}, {len(clean)} seeds): "
            f"a fit reproduces at or below {spread_limit(clean):.4g} K/s.",
            "",
            "| fault | exit | rows | late | tol (ms) | unmatched | t_meas off (unmarked / "
            "marked) | worst t_meas error (ms) | unmarked late | worst unmarked lag (ms) | "
            "log end | fit RMSE (K/s) | verdict |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for c in r["cases"]:
            end = "complete" if c["complete"] else c["end"][:60].replace("|", "/")
            rmse = "-" if c["rmse"] is None else f"{c['rmse']:.4g}"
            v = verdict(c, clean)
            if v == "refused":
                v = "refused: " + c["refused"][:90].replace("|", "/")
            lines.append(
                f"| {c['fault']} | {c['exit']} | {c['rows']} | {c['late']} | "
                f"{1e3 * c['tol_s']:.0f} | {c['unmatched']} | {c['wrong_meas']} / "
                f"{c['wrong_marked']} | "
                f"{c['worst_meas_ms']:.1f} | {c['unmarked']} | {c['worst_unmarked_ms']:.1f} | "
                f"{end} | {rmse} | {v} |")
        lines.append("")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fast", action="store_true", help="2 seeds, 60 s sweeps (the test's)")
    ap.add_argument("--seeds", type=int, default=None)
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--boards", default=",".join(BOARDS))
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "reports")
    args = ap.parse_args()
    args.seeds = args.seeds or (2 if args.fast else 8)
    args.duration = args.duration or (60.0 if args.fast else 240.0)
    boards = [b.strip() for b in args.boards.split(",") if b.strip()]
    if not boards or any(b not in BOARDS for b in boards):
        raise SystemExit(f"error: --boards takes some of {', '.join(BOARDS)}")
    t0, c0 = time.time(), time.process_time()
    work = Path(tempfile.mkdtemp(prefix="tecctl-sample-times-"))
    try:
        results = [run_board(b, args.seeds, args.duration, work) for b in boards]
    finally:
        shutil.rmtree(work, ignore_errors=True)
    text = report(results, args, time.time() - t0, time.process_time() - c0)
    out = args.out if args.out.suffix == ".md" else args.out / "sample_times.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
