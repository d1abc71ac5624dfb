"""Aging, online adaptation and drift alerts (issue 19): the default pipeline's controllers on fresh
and aged modules, the fitted model fixed vs adapted online, in the same runs.

    python benchmarks/adaptation.py                          # the full run: SN0001 per family
    python benchmarks/adaptation.py --modules 2 --workers 2  # two modules per family, two cores
    python benchmarks/adaptation.py --fast --out /tmp/ad     # paper, SN0001, combined, short
    python benchmarks/adaptation.py --report-only            # rebuild the report from the cache

Per family (``paper``, ``butterfly`` and the foreign ``stray-path`` and ``heavy-mount``) and
module (SN0001…), through the library, as the CLI runs it:

1. sweep ``calibration-small`` on the fresh module, fit at ``tecctl fit``'s defaults with a 3 %
   budget, ``tecctl tune`` at its defaults (the stages of ``benchmarks/robustness.py``, imported);
2. **fresh**: ``tecctl control``'s default controller (``auto``, read from the command's option
   default; it says what it ran) and ``arxk+pid+pull`` on ``step``, ``tracking`` and
   ``disturbance`` (:func:`eval_scenarios`), under the online supervisor as the command runs
   them;
3. a **baseline hold** (:func:`hold_scenario`: the ``aging-hold`` scenario's pattern over
   :data:`HOLD_S`) on the fresh module with the drift monitor beside ``arxk+pid+pull``: the
   fresh baseline the calibration record would keep; then :data:`FRESH_HOLDS` more fresh holds
   (noise seeds of their own) with ``--adapt`` and the monitor on that baseline (false alerts,
   updates on a fresh module);
4. per drift trajectory (:data:`TRAJECTORIES`, :mod:`tecctl.plant.aging`): one **aged hold**
   across 0 → 20 000 operating hours with ``--adapt`` and the monitor (the alert's hour, the
   updates accepted / rejected / rolled back), then at 20 000 h the three scenarios again with the
   **fixed** fitted model and with the **adapted** one (the hold's last version, adapting on, as
   ``tecctl control --adapt`` resumes the record's latest version). ``auto`` runs what it picks
   (``mpc`` on a validated three-node model, else the searched / tuned PID): none of those holds
   a closed-form surrogate, so ``--adapt`` leaves its model as fitted (the command says "the drift
   monitor only") and its adapted row is its fixed row, the same run;
5. **misleading stretches** (the first module of each family): an aged hold with a frozen sensor
   and a 1 K offset over stated windows (:data:`FAULTS`), and a flat non-exciting hold — the
   updates accepted whose data (fitted rows or held-back window) overlap the stretch;
6. the **cost**: in every adapted run the adaptation is timed apart from the controller and the
   monitor (wall and thread-CPU time per cycle), beside the same run's controller.

Where the drift crosses the monitor's threshold is computed apart from the monitor, on the true
plant without noise: the fitted model's held bias (what the monitor alarms on) at the holding
current of the aged plant, per degree the hold visits, against the fresh plant's
(:func:`threshold_crossing`); with the hold's schedule that gives the hour the alert is *due*
(every degree held from then on is past its crossing) and the *first* hour it may come
(:func:`due_hour`). The alert's latency is the alert's operating hour minus the due hour.
The monitor's constants were chosen on other serials (``benchmarks/drift_tuning.py``).

Every stage is cached in ``OUT/runs/*.json`` as it finishes, so an interrupted run resumes;
the report is written entirely from the cache. No constant of the adaptation was chosen on the
modules evaluated here.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import sys
import time
from collections.abc import Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import robustness as rob

FAMILIES = ("paper", "butterfly", "stray-path", "heavy-mount")
FAST_FAMILIES = ("paper",)
TRAJECTORIES = ("combined", "contact-creep", "electrical", "laser-wear")
FAST_TRAJECTORIES = ("combined",)
ADAPTIVE = "arxk+pid+pull"
EVAL = rob.SCENARIOS
AGED_H = 20_000.0
#: the aged hold: the aging-hold scenario's pattern at its own length (a 480 s compression
#: put 8000 h in each 120 s monitor window: three windows per hold, and a stated latency of
#: three windows longer than the whole 20 000 h of aging)
HOLD_S = 1200.0
FAST_HOLD_S = 360.0
#: the part of the hold over which the module ages 0 -> 20 000 h (it holds that age after:
#: the monitor needs PERSIST windows past a late crossing to say so)
AGING_PART = 0.625
#: fresh holds per module (false alerts), noise seeds FRESH_SEED0 + FRESH_HOLDS * index + j
#: (distinct seeds across modules)
FRESH_SEED0 = 1
FRESH_HOLDS = 2
#: misleading stretches of the faulty hold: (kind, start as a fraction of the hold, seconds).
#: A frozen reading in closed loop drives the TEC blind (a 48 s one tripped the cold-side limit
#: on butterfly and the runaway check on heavy-mount): 5 s; an offset only moves the hold: 30 s
FAULTS = (("frozen", 0.30, 5.0), ("offset", 0.62, 30.0))
FLAT_S = 300.0
OFFSET_K = 1.0
#: the issue's goals
SETTLING_RATIO = 1.2
OVERSHOOT_DELTA_MK = 20.0
COST_MEDIAN_MS = 0.1


# -- the runs -----------------------------------------------------------------------------------
def hold_scenario(fast: bool) -> Any:
    """``aging-hold`` (setpoint changes, heat-load and current disturbances, 0 → 20 000 h)
    with its times scaled to :data:`HOLD_S` and its aging rate raised to keep the 20 000 h."""
    from tecctl.control.scenarios import load_scenario

    base = load_scenario("aging-hold")
    k = (FAST_HOLD_S if fast else HOLD_S) / base.duration
    return replace(base, name=f"aging-hold-{round(base.duration * k)}s",
                   duration=base.duration * k,
                   setpoints=[(t * k, sp) for t, sp in base.setpoints],
                   disturbances=[replace(d, start=d.start * k) for d in base.disturbances],
                   aging_hours_per_s=AGED_H / (AGING_PART * base.duration * k))


def eval_scenarios(fast: bool) -> dict[str, Any]:
    """``step``, ``tracking``, ``disturbance``: robustness.py's shortened copies (they leave a
    settling controller >= 10 s in the band), the step with 30 s after its change (an aged
    module may settle slower) unless ``fast``."""
    scens = dict(rob.scenarios(True))
    if not fast:
        scens["step"] = replace(scens["step"], duration=35.0)
    return scens


def flat_scenario() -> Any:
    from tecctl.control.scenarios import Scenario

    return Scenario("flat", "hold 25 °C, nothing else", FLAT_S, 25.0, [(0.0, 25.0)], [])


class Timed:
    """An observer (the adaptation) timed per call: wall and thread-CPU seconds, (n_cycles,)."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.wall: list[float] = []
        self.cpu: list[float] = []

    def observe(self, measurement: float, current: float, dt: float) -> None:
        c0, w0 = time.thread_time(), time.perf_counter()
        self.inner.observe(measurement, current, dt)
        self.wall.append(time.perf_counter() - w0)
        self.cpu.append(time.thread_time() - c0)


class FaultySensor:
    """A sim driver whose reported T_c freezes, or reads :data:`OFFSET_K` high, over windows
    (s since the output was enabled)."""

    def __init__(self, drv: Any, windows: list[tuple[str, float, float]]) -> None:
        self.drv, self.windows = drv, windows
        self._held: Any = None
        self._t0 = 0.0

    def __getattr__(self, name: str) -> Any:
        return getattr(self.drv, name)

    def __enter__(self) -> FaultySensor:
        self.drv.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self.drv.__exit__(*exc)

    def enable_output(self) -> None:
        self._t0 = self.drv.clock.now()
        self.drv.enable_output()

    def read(self) -> Any:
        s = self.drv.read()
        t = self.drv.clock.now() - self._t0
        kind = next((k for k, a, b in self.windows if a <= t < b), None)
        if kind == "frozen":
            self._held = s.tc if self._held is None else self._held
            return replace(s, tc=self._held)
        self._held = None
        return replace(s, tc=s.tc + OFFSET_K) if kind == "offset" else s


def _stats(xs: Iterable[float]) -> dict[str, float]:
    a = 1e3 * np.asarray(list(xs), dtype=float)
    if a.size == 0:
        return {}
    return {"p50_ms": float(np.median(a)), "p99_ms": float(np.percentile(a, 99)),
            "max_ms": float(a.max()), "n": int(a.size)}


def run(name: str, resources: Any, scen: Any, family: str, module: str, *, aging: str | None,
        hours: float, seed: int = 0, adapt: bool = False, coef: list[float] | None = None,
        monitor_model: Any = None, baseline: Any = None, faults: list[Any] | None = None,
        version: int = 0, keep_rows: bool = False) -> dict[str, Any]:
    """One closed-loop run as ``tecctl control`` makes it (``--aging``/``--hours`` on sim, the
    supervisor on), with the drift monitor (``monitor_model``) and ``--adapt`` beside it:
    the metrics, the adaptation's and the monitor's summaries, the cost per cycle."""
    import copy

    from tecctl.commands.control import control
    from tecctl.control.adaptive import Observed, surrogate_of
    from tecctl.control.build import build_controller, choose_auto
    from tecctl.control.loop import run_closed_loop
    from tecctl.control.registry import AUTO
    from tecctl.driver import Limits
    from tecctl.estimate.adapt import Adaptation, monitor_copy
    from tecctl.estimate.drift import DriftMonitor
    from tecctl_drivers.sim import SimDriver

    # the run's own surrogate objects: the hybrids share resources.surrogates, and the
    # adaptation rebinds the coefficients of the one its controller holds
    resources = copy.copy(resources)
    resources.surrogates = {k: copy.copy(v) for k, v in resources.surrogates.items()}
    out: dict[str, Any] = {}
    try:
        if name == AUTO:
            used, why = choose_auto(resources)
            out.update(controller_used=used, fallback_reason=why)
        ctrl = build_controller(name, resources)
        if not rob.cli_default(control, "no_supervisor"):
            from tecctl.control.base import Gains
            from tecctl.control.supervisor import Supervisor

            tuned = resources.tuning
            safe = None if tuned is None else Gains(tuned.kp, tuned.ki, tuned.kd, tuned.limit_a)
            ctrl = Supervisor(ctrl, safe, safe_name="pid" if tuned is None else "autotuned-pid",
                              disturbance_windows=tuple((d.start, d.start + d.duration)
                                                        for d in scen.disturbances))
        sur = surrogate_of(ctrl)
        if coef is not None and sur is not None:
            sur.coef = np.asarray(coef, dtype=float)
        limits = Limits(current_a=1.5, tc_min_c=-5.0, tc_max_c=85.0)
        drv: Any = SimDriver(preset=family, module=module, seed=seed, limits=limits,
                             aging=aging, hours=hours)
        sim = drv

        def op_hours() -> float:
            return float(sim.operating_hours)

        if faults:
            drv = FaultySensor(drv, faults)
        monitor = (None if monitor_model is None else
                   DriftMonitor(monitor_copy(monitor_model), baseline=baseline, hours=op_hours))
        ad = Adaptation(sur, hours=op_hours, version=version) if adapt and sur is not None else None
        timed = None if ad is None else Timed(ad)
        inner: Any = ctrl if monitor is None else Observed(ctrl, None, monitor)
        loop_ctrl = inner if timed is None else Observed(inner, timed, None)
        with drv:
            res = run_closed_loop(drv, loop_ctrl, scen)
    except Exception as exc:  # a failure is a result, reported
        return {**out, **rob._failure(exc)}
    from tecctl.control.metrics import BAND_K

    comp = np.asarray(res.compute_s)
    tc = res.tc_true if res.tc_true is not None else res.tc_meas
    off = np.flatnonzero(np.abs(tc - res.setpoint) > BAND_K)
    held = scen.duration if off.size == 0 else float(scen.duration - res.t[off[-1]] - 0.01)
    out.update({**res.metrics, **res.timing(), "held_s": held, "adapt": ad is not None,
                "surrogate": sur is not None})
    if timed is not None:
        added = np.asarray(timed.wall[: len(comp)])
        out["cost"] = {"adaptation": _stats(added), "adaptation_cpu": _stats(timed.cpu),
                       "loop_without": _stats(comp[: len(added)] - added)}
    else:
        out["cost"] = {"loop": _stats(comp)}
    if ad is not None:
        s = ad.summary()
        out["adaptation"] = {"counts": s["counts"], "version": s["version"], "coef": s["coef"],
                             "updates": [{k: u[k] for k in ("kind", "version", "t_s", "hours",
                                                            "data", "validation")}
                                         for u in s["updates"]],
                             # every check's verdict with its figures (why candidates fail)
                             "decisions": [{"t_s": d["t_s"], "outcome": d["outcome"],
                                            "reason": d["reason"],
                                            **{k: d["validation"][k] for k in ("before", "after")
                                               if k in d["validation"]}}
                                           for d in s["decisions"]]}
    if monitor is not None:
        m = monitor.summary()
        base = monitor.finish()  # None where a baseline was given
        out["drift"] = {"alert": m["alert"], "windows": len(m["windows"]),
                        "per_window": [{k: w[k] for k in ("t_end_s", "hours", "held_bias",
                                                          "drifting")} for w in m["windows"]],
                        "baseline": None if base is None else base.to_dict()}
        if keep_rows:  # the monitor's rows and targets, for replaying rules offline
            rows, y = monitor.stream.last(len(monitor.stream.rows))
            out["drift"]["rows"] = np.column_stack([rows, y]).round(6).tolist()
    return out


def threshold_crossing(family: str, module: str, model: Any, aging_name: str,
                       degrees: list[float], step_h: float = 100.0) -> dict[str, Any]:
    """Where the drift crosses the monitor's threshold on the *true* plant
    (:func:`tecctl.estimate.drift.crossing_hours`): ``mean_h`` for the mean over ``degrees``,
    ``by_degree`` per degree (inf: never within 20 000 h)."""
    from tecctl.estimate.drift import crossing_hours

    mean, by_degree = crossing_hours(model, family, module, aging_name, degrees, step_h=step_h,
                                     horizon_h=AGED_H)
    return {"mean_h": mean, "by_degree": {str(k): v for k, v in by_degree.items()}}


def due_hour(scen: Any, by_degree: dict[str, float | None]) -> tuple[float, float]:
    """(first, due) operating hours of a hold against each degree's crossing (``by_degree``,
    None: never). *first*: the first hour at which the degree held is past its crossing (an
    alert before it is raised on more than the drift); *due*: from then to the end of the hold
    every degree held is past its own crossing, so every window the monitor judges holds only
    drifted degrees (inf: a degree held at the end never crosses: no alert is due, one is
    allowed after *first*). A module's drift depends on the degree it holds (at ambient a
    contact carries little heat) and a monitor sees only what is held: a mean over degrees not
    held is not what any window measures."""
    rate = scen.aging_hours_per_s
    ends = [t for t, _ in scen.setpoints[1:]] + [scen.duration]
    first, latest = math.inf, 0.0  # run times: first crossed instant, last uncrossed one
    for (start, sp), end in zip(scen.setpoints, ends, strict=True):
        c = by_degree.get(str(float(sp)))
        tau = math.inf if c is None else c / rate  # run time at which the hours reach it
        if tau < end:
            first = min(first, max(start, tau))
        if tau > start:
            latest = max(latest, min(end, tau))
    return first * rate, (math.inf if latest >= scen.duration else latest * rate)


def _write(path: Path, data: dict[str, Any]) -> None:
    rob._write(path, data)


def prepare(family: str, module: str, out: Path, fast: bool, cost: dict[str, float]
            ) -> tuple[Any, Any] | None:
    """Sweep, fit and tune one module (cached in ``OUT/runs``): (the controllers' resources,
    the fit's ``arxk`` the drift monitor watches), None when the fit failed."""
    from tecctl.control.registry import requirements
    from tecctl.control.resources import load_model_resources
    from tecctl.control.tuning import TuneResult
    from tecctl.driver import Limits
    from tecctl_drivers.sim import SimDriver

    runs, work = out / "runs", out / "work" / family / module
    runs.mkdir(parents=True, exist_ok=True)
    work.mkdir(parents=True, exist_ok=True)
    path = {k: runs / f"{rob.key(family, module, k)}.json" for k in ("ident", "tune")}
    if path["ident"].is_file():
        ident = json.loads(path["ident"].read_text())
    else:
        ident = rob.identify(family, module, work, fast, cost)
        _write(path["ident"], ident)
    if path["tune"].is_file():
        tune = json.loads(path["tune"].read_text())
    else:
        t0 = time.process_time()
        limits = Limits(current_a=1.5, tc_min_c=-5.0, tc_max_c=85.0)
        tune = rob.tune_module(family, module,
                               lambda seed: SimDriver(preset=family, module=module, seed=seed,
                                                      limits=limits))
        cost["tune_cpu_s"] = time.process_time() - t0
        _write(path["tune"], tune)
    if "failure" in ident:
        return None
    model_dir = work / "model"
    tuning = TuneResult.from_dict(tune["gains"]) if "gains" in tune else None
    res = rob.controller_resources([rob.default_controller(), ADAPTIVE], model_dir, tuning)
    res.surrogates = load_model_resources(requirements([ADAPTIVE], None), model_dir).surrogates
    from tecctl.control.watch import load_closed_form

    return res, load_closed_form(model_dir)  # the monitor's model: the fit's arxk


def run_module(family: str, module: str, out: Path, fast: bool, index: int) -> dict[str, float]:
    """Every stage of one module (skipping what the cache holds); seconds per stage."""
    from tecctl.estimate.drift import DriftBaseline

    runs = out / "runs"
    cost: dict[str, float] = {}
    prepared = prepare(family, module, out, fast, cost)
    if prepared is None:
        return cost
    res, fitted = prepared
    default = rob.default_controller()
    scens = eval_scenarios(fast)
    hold = hold_scenario(fast)
    t_loops = time.process_time()

    def stage(name: str, make: Any) -> dict[str, Any]:
        p = runs / f"{rob.key(family, module, name)}.json"
        if p.is_file():
            return dict(json.loads(p.read_text()))
        row = {"family": family, "module": module, "stage": name, **make()}
        _write(p, row)
        return row

    # the holds first (the drift monitor's and the adaptation's figures), then the short runs
    base_row = stage("baseline-hold", lambda: run(ADAPTIVE, res, hold, family, module,
                                                  aging=None, hours=0.0, monitor_model=fitted))
    base_doc = (base_row.get("drift") or {}).get("baseline")
    baseline = DriftBaseline.from_dict(base_doc) if base_doc else None
    for j in range(1 if fast else FRESH_HOLDS):
        seed = FRESH_SEED0 + FRESH_HOLDS * index + j
        stage(f"fresh-hold-{seed}", lambda seed=seed: run(
            ADAPTIVE, res, hold, family, module, aging=None, hours=0.0, seed=seed, adapt=True,
            monitor_model=fitted, baseline=baseline))
    degrees = sorted({float(sp) for _, sp in hold.setpoints})
    trajectories = FAST_TRAJECTORIES if fast else TRAJECTORIES
    aged = {traj: stage(f"aged-hold-{traj}", lambda traj=traj: {
        **run(ADAPTIVE, res, hold, family, module, aging=traj, hours=0.0, adapt=True,
              monitor_model=fitted, baseline=baseline),
        "crossing": threshold_crossing(family, module, fitted, traj, degrees)})
        for traj in trajectories}
    for c in (default, ADAPTIVE):
        for s, scen in scens.items():
            stage(f"fresh-{s}-{c}", lambda c=c, scen=scen: run(c, res, scen, family, module,
                                                                aging=None, hours=0.0))
    for traj in trajectories:
        ada = aged[traj].get("adaptation") or {}
        for s, scen in scens.items():
            stage(f"aged-{traj}-{s}-{default}", lambda traj=traj, scen=scen: run(
                default, res, scen, family, module, aging=traj, hours=AGED_H, adapt=True))
            stage(f"aged-{traj}-{s}-{ADAPTIVE}-fixed", lambda traj=traj, scen=scen: run(
                ADAPTIVE, res, scen, family, module, aging=traj, hours=AGED_H))
            stage(f"aged-{traj}-{s}-{ADAPTIVE}-adapted", lambda traj=traj, scen=scen, ada=ada: run(
                ADAPTIVE, res, scen, family, module, aging=traj, hours=AGED_H, adapt=True,
                coef=ada.get("coef"), version=int(ada.get("version", 0))))
    if index == 0:
        windows = [(k, a * hold.duration, a * hold.duration + d) for k, a, d in FAULTS]
        stage("misleading-faults", lambda: {"windows": windows, **run(
            ADAPTIVE, res, hold, family, module, aging="combined", hours=AGED_H, seed=7,
            adapt=True, faults=windows)})
        stage("misleading-flat", lambda: run(ADAPTIVE, res, flat_scenario(), family, module,
                                             aging="combined", hours=AGED_H, seed=8, adapt=True))
    cost["loops_cpu_s"] = time.process_time() - t_loops
    cpath = runs / f"{rob.key(family, module, 'cost')}.json"
    have = json.loads(cpath.read_text()) if cpath.is_file() else {}
    new = {k: v for k, v in cost.items() if v > 0.5}
    if "loops_cpu_s" in new:  # a resumed run adds what it ran to what was measured before
        new["loops_cpu_s"] += float(have.get("loops_cpu_s", 0.0))
    _write(cpath, {**have, **new})
    return cost


def run_all(families: list[str], modules: list[str], out: Path, fast: bool, workers: int) -> None:
    jobs = [(f, m, k) for f in families for k, m in enumerate(modules)]
    if workers <= 1:
        for f, m, k in jobs:
            print(f"{f} {m}: {rob._fmt_cost(run_module(f, m, out, fast, k))}", flush=True)
        return
    with ProcessPoolExecutor(max_workers=workers) as pool:
        futures = {pool.submit(run_module, f, m, out, fast, k): (f, m) for f, m, k in jobs}
        for fut in as_completed(futures):
            f, m = futures[fut]
            print(f"{f} {m}: {rob._fmt_cost(fut.result())}", flush=True)


# -- the report ---------------------------------------------------------------------------------
def load(out: Path) -> dict[tuple[str, str, str], dict[str, Any]]:
    data: dict[tuple[str, str, str], dict[str, Any]] = {}
    for p in sorted((out / "runs").glob("*.json")):
        parts = p.stem.split("__")
        if len(parts) == 3:
            data[(parts[0], parts[1], parts[2])] = json.loads(p.read_text())
    return data


def fmt(v: Any, nd: int = 2) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    return f"{v:.{nd}f}"


def _med(xs: Iterable[Any]) -> float | None:
    v = [x for x in xs if isinstance(x, int | float) and math.isfinite(x)]
    return statistics.median(v) if v else None


def _max(xs: Iterable[Any]) -> float | None:
    v = [x for x in xs if isinstance(x, int | float) and math.isfinite(x)]
    return max(v) if v else None


METRICS = (("step", "settling_s", "step settling (s)", 2), ("step", "overshoot_mk",
           "overshoot (mK)", 1), ("tracking", "rmse_mk", "tracking RMSE (mK)", 1),
           ("disturbance", "peak_dev_mk", "disturbance peak (mK)", 1),
           ("step", "stability_mk", "steady-state p-p (mK)", 1))


def _settling(row: dict[str, Any] | None) -> float | None:
    return rob.step_settling(row) if row is not None and "failure" not in row else None


def _metric(row: dict[str, Any] | None, key: str) -> float | None:
    if row is None or "failure" in row:
        return None
    if key == "settling_s":
        return _settling(row)
    v = row.get(key)
    return v if isinstance(v, int | float) else None


def summarise(out: Path, families: list[str], trajectories: list[str],
              modules: list[str], hold: Any) -> dict[str, Any]:
    """The report's figures from the cache (``hold``: the hold scenario the aged holds ran)."""
    data = {k: v for k, v in load(out).items() if k[1] in modules}
    default = rob.default_controller()
    cname = {default: default, ADAPTIVE: ADAPTIVE.replace("+", "_")}
    table: list[dict[str, Any]] = []
    for fam in families:
        mods = sorted({k[1] for k in data if k[0] == fam and k[2] == "ident"})
        for traj in trajectories:
            for c, kinds in ((default, ("fixed",)), (ADAPTIVE, ("fixed", "adapted"))):
                cn = cname[c]
                row: dict[str, Any] = {"family": fam, "trajectory": traj, "controller": c,
                                       "modules": mods, "figures": {}}
                for sc, key, _, _ in METRICS:
                    fresh = [_metric(data.get((fam, m, f"fresh-{sc}-{cn}")), key) for m in mods]
                    fig = {"fresh": fresh}
                    for kind in kinds:
                        stem = (f"aged-{traj}-{sc}-{cn}" if c == default
                                else f"aged-{traj}-{sc}-{cn}-{kind}")
                        fig[kind] = [_metric(data.get((fam, m, stem)), key) for m in mods]
                    if c == default:
                        fig["adapted"] = fig["fixed"]  # the same run: --adapt leaves its model
                    row["figures"][key] = fig
                used = [data.get((fam, m, f"aged-{traj}-step-{cn}" if c == default else
                                  f"fresh-step-{cn}"), {}).get("controller_used") for m in mods]
                row["used"] = sorted({u for u in used if u})
                holds = [data.get((fam, m, f"aged-hold-{traj}"), {}) for m in mods]
                counts = [h.get("adaptation", {}).get("counts", {}) for h in holds]
                row["updates"] = {k: sum(c_.get(k, 0) for c_ in counts)
                                  for k in ("accepted", "rejected", "rolled_back")}
                table.append(row)
    alerts: list[dict[str, Any]] = []
    false_alerts: list[dict[str, Any]] = []
    misleading: list[dict[str, Any]] = []
    costs: dict[str, list[dict[str, Any]]] = {"adaptation": [], "adaptation_cpu": [],
                                              "loop_without": [], "loop": []}
    worse: list[str] = []
    for (fam, m, stage), d in sorted(data.items()):
        if fam not in families:
            continue
        for k, v in (d.get("cost") or {}).items():
            if v and k in costs:
                costs[k].append(v)
        for u in (d.get("adaptation") or {}).get("updates", []):
            val = u["validation"]
            if u["kind"] == "rls" and not (val["after"]["free_run_mk"]
                                           <= val["before"]["free_run_mk"]
                                           and val["after"]["one_step_mse"]
                                           <= val["before"]["one_step_mse"]):
                worse.append(f"{fam} {m} {stage} v{u['version']}")
        if stage.startswith("aged-hold-"):
            traj = stage.removeprefix("aged-hold-")
            if traj not in trajectories:
                continue
            alert = (d.get("drift") or {}).get("alert")
            crossing = d.get("crossing") or {}
            mean = crossing.get("mean_h")
            alerts.append({"family": fam, "module": m, "trajectory": traj,
                           **dict(zip(("first_h", "crossing_h"),
                                      due_hour(hold, crossing.get("by_degree") or {}),
                                      strict=True)),
                           "mean_h": mean if mean is not None else math.inf,
                           "alert_h": None if alert is None else alert.get("operating_hours"),
                           "evidence": [] if alert is None else [
                               (w.get("hours"), w["held_bias"]) for w in alert["evidence"]],
                           "windows": [(w.get("hours"), w["held_bias"]) for w in
                                       (d.get("drift") or {}).get("per_window", [])],
                           "failure": d.get("failure")})
        elif stage.startswith("fresh-hold-") or stage == "baseline-hold":
            alert = (d.get("drift") or {}).get("alert")
            if stage != "baseline-hold":
                biases = [abs(w["held_bias"]) for w in (d.get("drift") or {}).get(
                    "per_window", []) if w["held_bias"] is not None]
                false_alerts.append({"family": fam, "module": m,
                                     "seed": stage.removeprefix("fresh-hold-"),
                                     "alert": alert is not None, "failure": d.get("failure"),
                                     "largest": max(biases) if biases else None,
                                     "updates": (d.get("adaptation") or {}).get("counts", {})})
        elif stage.startswith("misleading-"):
            ups = (d.get("adaptation") or {}).get("updates", [])
            acc = [u for u in ups if u["kind"] == "rls"]
            windows = d.get("windows") or [["flat", 0.0, math.inf]]
            inside: list[dict[str, Any]] = []
            if "failure" in d:  # a run that tripped says nothing about its stretches
                windows = []
            for kind, a, b in windows:
                hit = [u for u in acc
                       if u["t_s"] >= a and min(u["data"].get("fitted_from_s") or math.inf,
                                                u["data"]["held_back_s"][0]) <= b]
                inside.append({"kind": kind, "start_s": a, "end_s": b, "accepted": len(hit)})
            counts = (d.get("adaptation") or {}).get("counts", {})
            misleading.append({"family": fam, "module": m, "stage": stage, "stretches": inside,
                               "counts": counts, "failure": d.get("failure")})
    return {"table": table, "alerts": alerts, "false_alerts": false_alerts,
            "misleading": misleading, "costs": costs, "worse": worse, "default": default}


def _ratio(aged: list[float | None], fresh: list[float | None]) -> float | None:
    r = [a / f for a, f in zip(aged, fresh, strict=True) if a is not None and f]
    return max(r) if r else None


def _delta(aged: list[float | None], fresh: list[float | None]) -> float | None:
    r = [a - f for a, f in zip(aged, fresh, strict=True) if a is not None and f is not None]
    return max(r) if r else None


def goals(s: dict[str, Any], strongest: str) -> list[tuple[str, str, str, str]]:
    rows: list[tuple[str, str, str, str]] = []
    for c in (s["default"], ADAPTIVE):
        sel = [r for r in s["table"] if r["controller"] == c and r["trajectory"] == strongest]
        if not sel:
            continue
        ratios = {k: [_ratio(r["figures"]["settling_s"][k], r["figures"]["settling_s"]["fresh"])
                      for r in sel] for k in ("fixed", "adapted")}
        deltas = {k: [_delta(r["figures"]["overshoot_mk"][k],
                             r["figures"]["overshoot_mk"]["fresh"]) for r in sel]
                  for k in ("fixed", "adapted")}
        worst_r = {k: _max(v) for k, v in ratios.items()}
        worst_d = {k: _max(v) for k, v in deltas.items()}
        unsettled = sum(x is None for r in sel for x in r["figures"]["settling_s"]["adapted"])
        met = (worst_r["adapted"] is not None and worst_r["adapted"] <= SETTLING_RATIO
               and worst_d["adapted"] is not None and worst_d["adapted"] <= OVERSHOOT_DELTA_MK
               and unsettled == 0)
        note = " (adaptation does not touch its model: adapted = fixed)" if c == s["default"] else ""
        rows.append((f"`{c}` after `{strongest}` at 20 000 h, adapted: worst step settling "
                     f"aged/fresh and overshoot aged − fresh over families × modules{note}",
                     f"adapted {fmt(worst_r['adapted'])}x / {fmt(worst_d['adapted'], 1)} mK "
                     f"({unsettled} unsettled); fixed {fmt(worst_r['fixed'])}x / "
                     f"{fmt(worst_d['fixed'], 1)} mK",
                     f"≤ {SETTLING_RATIO}x and ≤ {OVERSHOOT_DELTA_MK:g} mK",
                     "yes" if met else "NOT met"))
    rows.append(("accepted updates that validated worse than the model they replaced",
                 f"{len(s['worse'])}", "0", "yes" if not s["worse"] else "NOT met"))
    n_mis = sum(x["accepted"] for m in s["misleading"] for x in m["stretches"])
    n_str = sum(len(m["stretches"]) for m in s["misleading"])
    n_failed = sum(bool(m["failure"]) for m in s["misleading"])
    rows.append(("accepted updates on data of a misleading stretch (frozen sensor, 1 K offset, "
                 "flat hold)", f"{n_mis} in {n_str} stretches"
                 + (f"; {n_failed} run(s) failed (not judged)" if n_failed else ""), "0",
                 "yes" if n_mis == 0 and n_str and not n_failed else "NOT met"))
    ad = s["costs"]["adaptation"]
    med = _med(c["p50_ms"] for c in ad)
    rows.append(("adaptation's added cost per cycle, median (worst run)",
                 f"{fmt(_max(c['p50_ms'] for c in ad), 4)} ms (max in any cycle "
                 f"{fmt(_max(c['max_ms'] for c in ad), 2)} ms wall, "
                 f"{fmt(_max(c['max_ms'] for c in s['costs']['adaptation_cpu']), 2)} ms CPU)",
                 f"≤ {COST_MEDIAN_MS} ms", "yes" if med is not None and
                 (_max(c['p50_ms'] for c in ad) or 1.0) <= COST_MEDIAN_MS else "NOT met"))
    due = [a for a in s["alerts"] if math.isfinite(a["crossing_h"])]
    raised = [a for a in due if a["alert_h"] is not None]
    lat = [a["alert_h"] - a["crossing_h"] for a in raised]
    bound = latency_bound_h(s)
    late = [x for x in lat if x > bound]
    # raised before the drift had crossed at any degree held: on more than the drift
    early = [a for a in s["alerts"] if a["alert_h"] is not None
             and not a["alert_h"] >= a["first_h"]]
    before = [a for a in s["alerts"] if a["alert_h"] is not None
              and any(h is not None and h < a["first_h"] for h, _ in a["evidence"])]
    rows.append(("drift alert on aged modules whose drift crosses the threshold at every degree "
                 "held, within the stated latency of that hour "
                 f"({latency_windows()} monitor windows of operation = {bound:.0f} h at this "
                 "fast-forward)",
                 f"{len(raised) - len(late)}/{len(due)} (worst latency "
                 f"{fmt(_max(lat), 0)} h); {len(early)} of {len(s['alerts'])} aged holds alerted "
                 "before the drift crossed at a degree held; "
                 f"{len(before)} on evidence windows that ended before that",
                 "100 %, none early", "yes" if due and len(raised) - len(late) == len(due)
                 and not early else "NOT met"))
    fa = s["false_alerts"]
    n_fa = sum(x["alert"] for x in fa)
    rows.append(("false alerts on fresh modules (several seeds)", f"{n_fa}/{len(fa)} runs", "0 %",
                 "yes" if fa and n_fa == 0 else "NOT met"))
    return rows


def missing_stages(out: Path, families: list[str], trajectories: list[str], modules: list[str],
                   fast: bool) -> dict[str, list[str]]:
    """Per module ("family serial"), the stages :func:`run_module` runs that the cache lacks."""
    data = load(out)
    default, cn = rob.default_controller(), ADAPTIVE.replace("+", "_")
    missing: dict[str, list[str]] = {}
    for fam in families:
        for k, mod in enumerate(modules):
            want = ["ident", "tune", "baseline-hold",
                    *(f"fresh-hold-{FRESH_SEED0 + FRESH_HOLDS * k + j}"
                      for j in range(1 if fast else FRESH_HOLDS)),
                    *(f"aged-hold-{t}" for t in trajectories),
                    *(f"fresh-{s}-{c}" for c in (default, cn) for s in EVAL),
                    *(f"aged-{t}-{s}-{x}" for t in trajectories for s in EVAL
                      for x in (default, f"{cn}-fixed", f"{cn}-adapted")),
                    *(("misleading-faults", "misleading-flat") if k == 0 else ())]
            if "failure" in data.get((fam, mod, "ident"), {}):
                continue
            gone = [w for w in want if (fam, mod, w) not in data]
            if gone:
                missing[f"{fam} {mod}"] = gone
    return missing


def latency_windows() -> int:
    """The stated latency in monitor windows: the alert needs PERSIST drifting windows and the
    crossing may fall anywhere in the window before them, or before the end of the run's
    start the monitor skips (SKIP_S)."""
    from tecctl.estimate.drift import PERSIST, SKIP_S, WINDOW_S

    return PERSIST + max(1, math.ceil(SKIP_S / WINDOW_S))


def latency_bound_h(s: dict[str, Any]) -> float:
    """:func:`latency_windows` of run time in operating hours at the hold's fast-forward."""
    from tecctl.estimate.drift import WINDOW_S

    return latency_windows() * WINDOW_S * s["hours_per_s"]


def _fig(vals: list[float | None], nd: int) -> str:
    return " / ".join(fmt(v, nd) for v in vals)


def write_report(out: Path, report: Path, families: list[str], trajectories: list[str],
                 meta: dict[str, Any]) -> None:
    from tecctl.estimate import adapt as A
    from tecctl.estimate.drift import BIAS_LIMIT, PERSIST, SETTLE_S, SKIP_S, WINDOW_S

    hold = hold_scenario(meta["fast"])
    s = summarise(out, families, trajectories, meta["modules"], hold)
    s["hours_per_s"] = hold.aging_hours_per_s
    default = s["default"]
    L: list[str] = ["# Aging, online adaptation and drift alerts (issue 19)", ""]
    L.append(f"Generated by `{meta['command']}` on {meta['date']} ({meta['machine']}); the "
             f"1-min load average was {meta['load']} when this invocation started; it took "
             f"{meta['wall']} wall. Cache: `{out}/runs/*.json`; every number below comes from it.")
    L.append("")
    L.append(f"Families {', '.join(families)}; modules {', '.join(meta['modules'])} "
             f"(SN0001…: none of the adaptation's constants was chosen on them); drift "
             f"trajectories {', '.join(f'`{t}`' for t in trajectories)} "
             "(tecctl/plant/aging.py, full change at 20 000 h). Per module: `calibration-small` "
             "sweep of the fresh module → `fit_module` at `tecctl fit`'s defaults with a 3 % budget "
             "→ `tecctl tune` defaults; `auto` is `tecctl control`'s default controller (read from "
             f"the command), `{ADAPTIVE}` the hybrid whose closed-form surrogate `--adapt` adapts; "
             "every run under the online supervisor, as the command runs it.")
    L.append("")
    L.append(f"**Aged** = the module at 20 000 h. The **adapted** model is the one an aged hold "
             f"(`{hold.name}`: the `aging-hold` pattern of setpoint changes and disturbances, "
             f"compressed to {hold.duration:.0f} s, aging 0 → 20 000 h over its first "
             f"{AGING_PART * hold.duration:.0f} s at {hold.aging_hours_per_s:.1f} h per "
             "simulated s, then holding that age) left with `--adapt`; the aged runs "
             "then adapt on from it (as `tecctl control --adapt` resumes the record's latest "
             "version). **Fixed** = the same scenario, seed and module with the fitted model. "
             f"`{default}` runs `mpc` on a validated three-node model or the searched / tuned PID: "
             "none of them holds a closed-form surrogate, so `--adapt` leaves its model as fitted "
             "(the drift monitor only: the grey-box re-identification is not built); its adapted "
             "figures are its fixed run's.")
    missing = missing_stages(out, families, trajectories, meta["modules"], meta["fast"])
    if missing:
        L.append("")
        L.append("**Incomplete cache** — stages not run yet (their cells read n/a, their rows are "
                 "left out; rerunning the same command resumes them): "
                 + "; ".join(f"{k} {len(v)} ({', '.join(v[:3])}{', …' if len(v) > 3 else ''})"
                             for k, v in missing.items()) + ".")
    L.append("")
    L.append("## Goals")
    L.append("")
    L.append("| goal | measured | target | met |")
    L.append("|---|---|---|---|")
    for g in goals(s, "combined" if "combined" in trajectories else trajectories[0]):
        L.append("| " + " | ".join(g) + " |")
    L.append("")
    L.append("## Fresh vs aged, fixed vs adapted")
    L.append("")
    L.append("Per family × trajectory × controller; each cell lists the modules in order "
             "(fresh → aged fixed → aged adapted); settling is the ±10 mK step settling "
             "(n/a: not settled within the record). Updates: the aged holds' accepted / "
             "rejected / rolled back, summed over the modules.")
    L.append("")
    head = " | ".join(label for _, _, label, _ in METRICS)
    L.append(f"| family | trajectory | controller | {head} | updates a/r/rb |")
    L.append("|---|---|---|" + "---|" * len(METRICS) + "---|")
    for r in s["table"]:
        cells = []
        for _, key, _, nd in METRICS:
            fg = r["figures"][key]
            cells.append(f"{_fig(fg['fresh'], nd)} → {_fig(fg['fixed'], nd)} → "
                         f"{_fig(fg['adapted'], nd)}")
        u = r["updates"]
        upd = (f"{u['accepted']}/{u['rejected']}/{u['rolled_back']}" if r["controller"] == ADAPTIVE
               else "n/a")
        used = f" (ran {', '.join(r['used'])})" if r["used"] else ""
        L.append(f"| {r['family']} | {r['trajectory']} | `{r['controller']}`{used} | "
                 + " | ".join(cells) + f" | {upd} |")
    L.append("")
    L.append("## Misleading stretches")
    L.append("")
    L.append(f"On the first module of each family, aged (`combined`, 20 000 h), `{ADAPTIVE}` "
             "with `--adapt`: a hold with a frozen sensor and a "
             f"{OFFSET_K:g} K offset (windows in s), and a flat {FLAT_S:.0f} s hold at 25 °C. An "
             "update counts against a stretch when its data (the rows it was fitted on or its "
             "held-back window) overlap it.")
    L.append("")
    L.append("| family | module | run | stretch | accepted in it | quarantines | accepted "
             "(whole run) | rows fitted |")
    L.append("|---|---|---|---|---|---|---|---|")
    for m in s["misleading"]:
        c = m["counts"]
        if m["failure"]:
            L.append(f"| {m['family']} | {m['module']} | {m['stage']} | run failed: "
                     f"{m['failure']} | n/a | n/a | n/a | n/a |")
        for x in m["stretches"]:
            span = (f"{x['start_s']:.0f}–{x['end_s']:.0f} s" if math.isfinite(x["end_s"])
                    else "whole run")
            L.append(f"| {m['family']} | {m['module']} | {m['stage']} | {x['kind']} {span} | "
                     f"{x['accepted']} | {c.get('quarantines', 'n/a')} | "
                     f"{c.get('accepted', 'n/a')} | {c.get('rows_fitted', 'n/a')} |")
    L.append("")
    L.append("## Cost per cycle")
    L.append("")
    L.append("Wall time per control cycle, in the same runs: the adaptation (timed apart: "
             "`Adaptation.observe`), and the rest of the cycle's compute (controller, supervisor, "
             "monitor) in those runs; CPU = the thread's CPU time (what the code costs without "
             "the host's preemptions). Medians over runs of each run's figure; max: the worst "
             "cycle of any run. The candidate check is a generator advanced one slice per "
             "cycle (tecctl/estimate/adapt.py), never in a cycle that builds a row.")
    L.append("")
    L.append("| what | runs | median p50 (ms) | median p99 (ms) | max (ms) |")
    L.append("|---|---|---|---|---|")
    for k, label in (("adaptation", "adaptation added (wall)"),
                     ("adaptation_cpu", "adaptation added (CPU)"),
                     ("loop_without", "the cycle without it, same runs"),
                     ("loop", "non-adaptive runs' cycle")):
        v = s["costs"][k]
        L.append(f"| {label} | {len(v)} | {fmt(_med(c['p50_ms'] for c in v), 4)} | "
                 f"{fmt(_med(c['p99_ms'] for c in v), 3)} | "
                 f"{fmt(_max(c['max_ms'] for c in v), 2)} |")
    L.append("")
    L.append("Per module, one core's CPU seconds as the cache recorded them (sweep + fit, "
             "tune, the closed-loop runs; a run interrupted before it wrote its figure leaves "
             "that share out):")
    L.append("")
    L.append("| family | module | sweep + fit (s) | tune (s) | runs (s) |")
    L.append("|---|---|---|---|---|")
    total = 0.0
    for fam in families:
        for mod in meta["modules"]:
            cp = out / "runs" / f"{rob.key(fam, mod, 'cost')}.json"
            c = json.loads(cp.read_text()) if cp.is_file() else {}
            fit = (c.get("sweep_cpu_s") or 0.0) + (c.get("fit_cpu_s") or 0.0)
            total += fit + (c.get("tune_cpu_s") or 0.0) + (c.get("loops_cpu_s") or 0.0)
            L.append(f"| {fam} | {mod} | {fmt(fit or None, 0)} | "
                     f"{fmt(c.get('tune_cpu_s'), 0)} | {fmt(c.get('loops_cpu_s'), 0)} |")
    L.append("")
    L.append(f"Recorded total: {total / 60:.1f} min of one core.")
    L.append("")
    L.append("## Drift alerts")
    L.append("")
    L.append(f"The monitor (tecctl/estimate/drift.py) alarms when the fitted `arxk`'s held bias "
             f"exceeds {1e3 * BIAS_LIMIT:g} mK/s in {PERSIST} consecutive {WINDOW_S:.0f} s "
             "windows. The held bias is, per degree held, the *median* residual against the "
             "fresh baseline's *median* there (a heat-load disturbance inside a hold moved the "
             "previous rule's mean-based baseline at that degree, and every later fresh window "
             "with it: the previous report's stray-path false alert), weighted over the "
             f"degrees by their rows; a held row counts once its degree has been held "
             f"{SETTLE_S:g} s (the slow modes of a plant settle after a setpoint change and move "
             f"the current that holds it), none in the first {SKIP_S:g} s of a run. The "
             "constants were chosen with `benchmarks/drift_tuning.py` on SN0101 of each family "
             "(benchmarks/reports/drift_tuning.md), never on the modules evaluated here.")
    L.append("")
    L.append("*Crossing*, per degree: the first hour (100 h grid) at which the held bias, "
             "computed on the true plant without noise at its aged holding current there, "
             "departs from the fresh plant's by more than the limit "
             "(`tecctl.estimate.drift.crossing_hours`). The drift depends on the degree held (at "
             "ambient a contact carries little heat), and a window measures only the degrees it "
             "holds, so: *first* = the first hour at which the degree being held is past its "
             "crossing (an alert before it is *early*: raised on more than the drift); *due* = "
             "the hour from which every degree the hold holds is past its crossing (∞: a degree "
             "held at the end never crosses: no alert is due, one after *first* is allowed). "
             "The mean-over-degrees crossing (what the previous report used) is shown beside "
             f"them. Stated latency after *due*: {latency_windows()} windows of run time = "
             f"{latency_bound_h(s):.0f} h at {s['hours_per_s']:.1f} h/s (in service, where hours "
             "pass slowly, the same windows are minutes). Fresh: the monitor on the baseline of "
             f"a first fresh hold (seed 0), then {FRESH_HOLDS} more fresh holds per module with "
             "`--adapt` (seeds of their own).")
    L.append("")
    L.append("| family | module | trajectory | mean crossing (h) | first (h) | due (h) | "
             "alert (h) | after due (h) | held bias per window (mK/s; alert's evidence in bold) |")
    L.append("|---|---|---|---|---|---|---|---|---|")

    def hours(v: float | None) -> str:
        return "none" if v is None else "∞" if not math.isfinite(v) else f"{v:.0f}"

    for a in s["alerts"]:
        lat = (a["alert_h"] - a["crossing_h"] if a["alert_h"] is not None
               and math.isfinite(a["crossing_h"]) else None)
        ev = {h for h, _ in a["evidence"]}
        ws = ", ".join("·" if b is None else (f"**{1e3 * b:+.1f}**" if h in ev else
                                              f"{1e3 * b:+.1f}") for h, b in a["windows"])
        L.append(f"| {a['family']} | {a['module']} | {a['trajectory']} | "
                 f"{hours(a['mean_h'])} | {hours(a['first_h'])} | {hours(a['crossing_h'])} | "
                 f"{hours(a['alert_h'])} | {fmt(lat, 0)} | {ws} |")
    L.append("")
    L.append("| family | module | seed | alert | largest held bias (mK/s) | "
             "updates a/r/rb (fresh, --adapt) |")
    L.append("|---|---|---|---|---|---|")
    for x in s["false_alerts"]:
        u = x["updates"]
        L.append(f"| {x['family']} | {x['module']} | {x['seed']} | "
                 f"{'ALERT' if x['alert'] else 'none'} | "
                 f"{fmt(None if x['largest'] is None else 1e3 * x['largest'], 1)} | "
                 f"{u.get('accepted', 0)}/{u.get('rejected', 0)}/{u.get('rolled_back', 0)} |")
    L.append("")
    L.append("## Adaptation constants")
    L.append("")
    L.append(", ".join(f"{k} {getattr(A, k)}" for k in (
        "HOLDOUT_S", "PE_WINDOW_S", "FORGETTING", "CANDIDATE_EVERY_S", "MIN_ROWS", "MIN_GAIN",
        "MIN_ACCEPT_INTERVAL_S", "MAX_STEP", "QUARANTINE_S", "HORIZON_S"))
             + " (tecctl/estimate/adapt.py; none chosen on the modules above).")
    fails = [f"{k[0]} {k[1]} {k[2]}: {d['error']}" for k, d in load(out).items()
             if k[0] in families and k[1] in meta["modules"] and "failure" in d]
    if fails:
        L.append("")
        L.append("Failures: " + "; ".join(fails))
    L.append("")
    report.parent.mkdir(parents=True, exist_ok=True)
    report.write_text("\n".join(L))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("/tmp/adaptation-bench"))
    ap.add_argument("--report", type=Path, default=None,
                    help="default benchmarks/reports/adaptation.md (--fast: OUT/adaptation.md)")
    ap.add_argument("--families", default=None)
    ap.add_argument("--modules", default=None, help="a count (SN0001..) or serials; default 1")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--fast", action="store_true")
    ap.add_argument("--report-only", action="store_true")
    a = ap.parse_args(argv)
    families = (a.families.split(",") if a.families else
                list(FAST_FAMILIES if a.fast else FAMILIES))
    unknown = [f for f in families if f not in rob.FAMILIES]
    if unknown:
        sys.exit(f"error: unknown family {', '.join(unknown)}; choose from "
                 f"{', '.join(rob.FAMILIES)}")
    modules = rob.module_names(a.modules or "1")
    trajectories = list(FAST_TRAJECTORIES if a.fast else TRAJECTORIES)
    report = a.report or (a.out / "adaptation.md" if a.fast else
                          Path(__file__).resolve().parent / "reports" / "adaptation.md")
    load_avg = f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs"
    t0 = time.perf_counter()
    if not a.report_only:
        run_all(families, modules, a.out, a.fast, a.workers)
    wall = time.perf_counter() - t0
    cmd = "python benchmarks/adaptation.py" + "".join(f" {x}" for x in (argv or sys.argv[1:]))
    meta = {"command": cmd, "fast": a.fast, "modules": modules, "load": load_avg,
            "date": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
            "machine": f"{platform.node() or 'host'}, {platform.machine()}, "
                       f"{os.cpu_count()} CPUs, Python {platform.python_version()}, "
                       f"--workers {a.workers}",
            "wall": "report only" if a.report_only else f"{wall / 60:.1f} min"}
    write_report(a.out, report, families, trajectories, meta)
    print(f"wrote {report}")


if __name__ == "__main__":
    main()
