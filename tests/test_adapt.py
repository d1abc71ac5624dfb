"""Online adaptation (tecctl.estimate.adapt), the drift monitor beside ``tecctl control``, and
what the calibration record keeps of both.

The adapted model is checked against an independent reference: an ARX fitted on an open-loop
*sweep of the aged module* (the plant's data, not the adaptation's), compared through the
figure the feedforward uses, the current that holds a temperature.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from tecctl.cli import app
from tecctl.control.adaptive import Observed
from tecctl.control.controllers import PidController
from tecctl.control.loop import run_closed_loop
from tecctl.control.scenarios import load_scenario
from tecctl.estimate.adapt import Adaptation, excitation
from tecctl.log import load_log
from tecctl.surrogate.efficient import fit_efficient
from tecctl.surrogate.features import build_dataset
from tecctl_drivers.sim import SimDriver


def sweep_fit(tmp: Path, variant: str, aging: str | None = None, hours: float = 0.0) -> Any:
    """The ``variant`` model fitted on a 300 s calibration sweep of SN0001 (aged if asked)."""
    from tecctl.driver import Limits
    from tecctl.log.writer import LogWriter
    from tecctl.profiles import load_profile
    from tecctl.sweep import SENSOR_COLUMNS, run_sweep

    prof = load_profile("calibration", seed=0, duration=300, max_current=1.5)
    out = tmp / f"sweep-{aging}"
    drv = SimDriver(preset="paper", module="SN0001", aging=aging, hours=hours, seed=0,
                    limits=Limits(current_a=1.5, tc_min_c=-5.0, tc_max_c=80.0))
    writer = LogWriter(out, {"kind": "sweep", "module": "SN0001", "driver": "sim",
                             "preset": "paper", "profile": prof.name,
                             "sample_period_s": prof.sample_period},
                       with_truth=True, extra_columns=list(SENSOR_COLUMNS))
    with drv:
        run_sweep(drv, prof, writer)
    writer.close(True, "completed")
    return fit_efficient(build_dataset(load_log(out)), variant, "60%", seed=0).model


@pytest.fixture(scope="module")
def models(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    tmp = tmp_path_factory.mktemp("adapt")
    return {"fresh": sweep_fit(tmp, "arx"),
            "aged": sweep_fit(tmp, "arx", "combined", 20000.0)}


def _watched_hold(model: Any, aging: str | None, hours: float, scenario: Any, seed: int = 3
                  ) -> Adaptation:
    drv = SimDriver(preset="paper", module="SN0001", aging=aging, hours=hours, seed=seed)
    ad = Adaptation(model)
    with drv:
        run_closed_loop(drv, Observed(PidController(), ad), scenario)
    return ad


def _aged_rows(model: Any, seed: int) -> np.ndarray:
    """Rows of a closed-loop run (paper PID, the tracking scenario) on the aged module."""
    from tecctl.estimate.drift import DriftMonitor

    mon = DriftMonitor(model)  # no baseline: it only collects the rows
    drv = SimDriver(preset="paper", module="SN0001", aging="combined", hours=20000.0, seed=seed)
    with drv:
        run_closed_loop(drv, Observed(PidController(), None, mon), load_scenario("tracking"))
    return mon.stream.last(len(mon.stream.rows))[0]


def test_rls_moves_the_model_to_the_aged_plant(models: dict[str, Any]) -> None:
    """Closed-loop data of the aged module (paper PID, setpoint steps) move the fitted model's
    free run, on another aged closed-loop run, at least half way from the fresh model's error to
    that of an ARX fitted on an open-loop sweep of the aged module."""
    import copy

    from tecctl.estimate.online import free_run_rmse_k

    model = copy.copy(models["fresh"])
    ad = _watched_hold(model, "combined", 20000.0, load_scenario("aging-hold"))
    assert ad.counts["rows_fitted"] > 200
    rows = _aged_rows(models["fresh"], 9)
    fresh = free_run_rmse_k(models["fresh"], rows, 30)
    aged = free_run_rmse_k(models["aged"], rows, 30)
    rls = free_run_rmse_k(models["fresh"], rows, 30, ad.theta)
    assert aged < 0.7 * fresh  # the aging is visible in this figure
    assert rls - aged < 0.5 * (fresh - aged), (fresh, rls, aged)


def test_pe_gate_rejects_a_flat_hold() -> None:
    """A hold at one setpoint (sensor noise only) is not exciting; a step is."""
    rng = np.random.default_rng(0)
    n = 60
    hold = np.column_stack([np.arange(n) * 0.5, 25 + rng.normal(0, 2e-3, n),
                            0.1 + rng.normal(0, 1e-3, n), *(np.zeros((4, n)))])
    assert not excitation(hold)["exciting"]
    temp = 25 + 2 * (1 - np.exp(-np.arange(n) / 10.0))
    cur = 0.1 + 0.8 * np.exp(-np.arange(n) / 6.0)
    step = hold.copy()
    step[:, 1], step[:, 2] = temp, cur
    assert excitation(step)["exciting"]


def test_flat_hold_makes_no_update(models: dict[str, Any]) -> None:
    """A long non-exciting hold on an aged module: the estimator takes no row, nothing is
    accepted, the model is untouched."""
    import copy

    from tecctl.control.scenarios import Scenario

    model = copy.copy(models["fresh"])
    before = model.coef.copy()
    flat = Scenario("flat", "hold 25 °C", 300.0, 25.0, [(0.0, 25.0)], [])
    ad = _watched_hold(model, "combined", 20000.0, flat)
    assert ad.counts["rows_fitted"] == 0 and ad.counts["accepted"] == 0
    assert np.array_equal(model.coef, before)


class FaultySensor:
    """A sim driver whose reported T_c freezes, then reads 1 K high, over stated windows."""

    def __init__(self, drv: SimDriver, frozen: tuple[float, float], offset: tuple[float, float]
                 ) -> None:
        self.drv, self.frozen, self.offset = drv, frozen, offset
        self._held: Any = None

    def __getattr__(self, name: str) -> Any:
        return getattr(self.drv, name)

    def __enter__(self) -> FaultySensor:
        self.drv.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self.drv.__exit__(*exc)

    def read(self) -> Any:
        from dataclasses import replace

        s = self.drv.read()
        t = self.drv.clock.now() - self._t0
        if self.frozen[0] <= t < self.frozen[1]:
            self._held = self._held if self._held is not None else s.tc
            return replace(s, tc=self._held)
        self._held = None
        if self.offset[0] <= t < self.offset[1]:
            return replace(s, tc=s.tc + 1.0)
        return s

    def enable_output(self) -> None:
        self._t0 = self.drv.clock.now()
        self.drv.enable_output()


def test_sensor_faults_cause_no_accepted_update(models: dict[str, Any]) -> None:
    """A frozen stretch and an offset stretch (each 60 s, inside the steps of a hold on the
    fresh module): both quarantine the adaptation; no update is accepted."""
    import copy

    model = copy.copy(models["fresh"])
    drv = SimDriver(preset="paper", module="SN0001", seed=4)
    faulty = FaultySensor(drv, frozen=(200.0, 260.0), offset=(430.0, 490.0))
    ad = Adaptation(model)
    scen = load_scenario("aging-hold")
    with faulty:
        run_closed_loop(faulty, Observed(PidController(), ad), scen)  # type: ignore[arg-type]
    reasons = [d.reason for d in ad.decisions if d.outcome == "quarantine"]
    assert any("frozen" in r for r in reasons) and any("outlier" in r for r in reasons)
    fault_t = [(200.0, 260.0 + 120.0), (430.0, 490.0 + 120.0)]
    for up in ad.updates:
        assert not any(a <= up.t_s <= b for a, b in fault_t), up
    assert ad.counts["quarantines"] >= 2


def test_a_worse_version_is_rolled_back(models: dict[str, Any]) -> None:
    """An active version that validates worse than its predecessor on new data is rolled back
    (here planted: the active coefficients are the fitted ones with the intercept corrupted)."""
    import copy

    model = copy.copy(models["fresh"])
    good = model.coef.copy()
    bad = good.copy()
    bad[0] += 0.05  # +50 mK/s of phantom heat
    model.coef = bad
    drv = SimDriver(preset="paper", module="SN0001", seed=5)
    ad = Adaptation(model)
    ad.history.append(good)  # what "bad" replaced
    with drv:
        run_closed_loop(drv, Observed(PidController(), ad), load_scenario("aging-hold"))
    assert ad.counts["rolled_back"] >= 1
    assert ad.updates[0].kind == "rollback" and ad.updates[0].coef_after == good.tolist()


HOLD = """name = "short-hold"
description = "whole-degree holds, for the drift monitor's windows"
duration = 300.0
initial_tc = 25.0
setpoints = [[0.0, 25.0], [60.0, 26.0], [120.0, 25.0], [180.0, 24.0], [240.0, 25.0]]
"""


def test_control_records_versions_alert_and_exits_10(tmp_path: Path) -> None:
    """``tecctl control``: a fresh run records the drift baseline (exit 0); a run on the aged
    module raises "needs recalibration" (exit 10), shown in ``modules list/show``; with
    ``--adapt`` every accepted update is a model version in the record."""
    runner = CliRunner()
    db, sweep, mdir = tmp_path / "rec.db", tmp_path / "sw", tmp_path / "model"
    scen = tmp_path / "hold.toml"
    scen.write_text(HOLD)
    r = runner.invoke(app, ["excite", "--profile", "calibration", "--module", "SN0001",
                            "--duration", "300", "--out", str(sweep), "--db", str(db)])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["fit", str(sweep), "--out", str(mdir), "--no-greybox",
                            "--db", str(db)])
    assert r.exit_code == 0, r.output
    base = ["control", "-c", "arxk+pid+pull", "--model", str(mdir), "--module", "SN0001",
            "--scenario", str(scen), "--db", str(db), "--json"]
    r = runner.invoke(app, base)
    assert r.exit_code == 0, r.output
    from tecctl.db import CalibrationDB, artifact_sha256

    with CalibrationDB(db) as cdb:
        assert cdb.drift_baseline("SN0001", artifact_sha256(mdir)) is not None
        assert cdb.active_alert("SN0001") is None
    r = runner.invoke(app, [*base, "--aging", "combined", "--hours", "20000", "--adapt"])
    assert r.exit_code == 10, r.output
    import json

    out = json.loads(r.stdout[r.stdout.index("{"):])
    row = out["controllers"]["arxk+pid+pull"]
    assert row["drift"]["alert"] is not None and "held bias" in row["drift"]["alert"]["reason"]
    with CalibrationDB(db) as cdb:
        alert = cdb.active_alert("SN0001")
        assert alert is not None and alert["evidence"]["evidence"]
        versions = cdb.model_versions("SN0001")
    n_versions = row["adaptation"]["accepted"] + row["adaptation"]["rolled_back"]
    assert len(versions) == n_versions
    for v in versions:
        val = v["change"]["validation"]
        assert val["after"]["free_run_mk"] <= val["before"]["free_run_mk"] or v["kind"] == "rollback"
    r = runner.invoke(app, ["modules", "list", "--db", str(db)])
    assert r.exit_code == 0 and "NEEDS RECALIBRATION" in r.output
    r = runner.invoke(app, ["modules", "show", "SN0001", "--db", str(db)])
    assert r.exit_code == 0 and "NEEDS RECALIBRATION" in r.output
    # a refit clears it
    r = runner.invoke(app, ["fit", str(sweep), "--out", str(tmp_path / "m2"), "--no-greybox", "--force",
                            "--db", str(db)])
    assert r.exit_code == 0, r.output
    with CalibrationDB(db) as cdb:
        assert cdb.active_alert("SN0001") is None


def test_candidate_check_is_spread_over_cycles(models: dict[str, Any]) -> None:
    """No cycle pays for a whole candidate check: the model is evaluated at most twice in any
    cycle (a row's screen, the held-back window's snapshot), while each check's validations
    (one-step figures and free runs) spread over many cycles."""
    import copy

    from tecctl.control.scenarios import load_scenario

    model = copy.copy(models["fresh"])
    calls = [0]
    correction = model.correction

    def counted(cols: Any) -> Any:
        calls[0] += 1
        return correction(cols)

    model.correction = counted
    ad = Adaptation(model)
    per_cycle: list[int] = []
    busy = 0

    class Counting:
        def observe(self, m: float, u: float, dt: float) -> None:
            nonlocal busy
            before = calls[0]
            ad.observe(m, u, dt)
            per_cycle.append(calls[0] - before)
            busy += ad._job is not None

    from dataclasses import replace

    scen = replace(load_scenario("aging-hold"), duration=400.0, aging_hours_per_s=0.0)
    drv = SimDriver(preset="paper", module="SN0001", aging="combined", hours=20000.0, seed=6)
    with drv:
        run_closed_loop(drv, Observed(PidController(), Counting()), scen)
    decided = [d for d in ad.decisions if d.outcome in ("accepted", "rejected", "rolled-back")]
    assert decided, ad.decisions  # checks with validations ran
    assert max(per_cycle) <= 2
    # each decided check took >= 2 validations of a 15 s free run (30 steps) each
    assert busy >= 60 * len(decided)
