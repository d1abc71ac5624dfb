"""Drift detection (tecctl.estimate.drift) and its online front end (tecctl.estimate.online).

The monitor's model is fitted on a sweep of the fresh module; its baseline comes from a run on
the fresh module; then the *plant* is aged (tecctl.plant.aging) and the monitor, which knows
nothing of the aging, must flag it — and must not flag the fresh module on other noise.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from tecctl.cli import app
from tecctl.control.base import Controller
from tecctl.control.controllers import PidController
from tecctl.control.loop import run_closed_loop
from tecctl.control.scenarios import load_scenario
from tecctl.estimate.drift import DriftBaseline, DriftMonitor
from tecctl.estimate.online import RowStream, free_run
from tecctl.log import load_log
from tecctl.surrogate.efficient import fit_efficient
from tecctl.surrogate.features import build_dataset
from tecctl_drivers.sim import SimDriver


def test_row_stream_follows_the_dataset_recipe() -> None:
    """Rows built online equal the decimate / mean-u / lag / central-difference recipe computed
    here directly on the arrays."""
    dt, k = 0.01, 50
    rng = np.random.default_rng(0)
    n = 20 * k + 1
    temp = 25 + np.cumsum(rng.normal(0, 1e-3, n))
    held = rng.uniform(-1, 1, n)  # held[j]: the current over [t_j, t_j+1)
    st = RowStream(0.5, dt)
    for j in range(n):
        st.push(j * dt, temp[j], held[j - 1] if j else 0.0)
    rows, y = st.last(100)
    dec_t = temp[::k]
    mean_u = held[: (n - 1)].reshape(-1, k).mean(axis=1)  # over [t_m, t_m+1) of each Δ
    m = np.arange(2, len(dec_t) - 1)
    expect = np.column_stack([m * k * dt, dec_t[m], mean_u[m], dec_t[m - 1], mean_u[m - 1],
                              dec_t[m - 2], mean_u[m - 2]])
    assert rows.shape == expect.shape
    assert np.allclose(rows, expect) and np.allclose(y, (dec_t[m + 1] - dec_t[m - 1]) / 1.0)


class Watched(Controller):
    """The paper's PID with the drift monitor fed each cycle (what ``--adapt`` wires)."""

    def __init__(self, monitor: DriftMonitor) -> None:
        super().__init__()
        self.inner, self.monitor, self.name = PidController(), monitor, "pid"

    def reset(self, measurement: float, current: float) -> None:
        self.inner.reset(measurement, current)

    def update(self, setpoint: float, measurement: float, current: float, dt: float) -> float:
        u = self.inner.update(setpoint, measurement, current, dt)
        self.monitor.observe(measurement, current, dt)
        return u


@pytest.fixture(scope="module")
def arxk(tmp_path_factory: pytest.TempPathFactory) -> Any:
    out = tmp_path_factory.mktemp("driftsweep") / "SN0001"
    res = CliRunner().invoke(app, ["excite", "--profile", "calibration", "--module", "SN0001",
                                   "--duration", "300", "--out", str(out), "--db", "none"])
    assert res.exit_code == 0, res.output
    from tecctl.surrogate.efficient_model import EfficientModel

    fit = fit_efficient(build_dataset(load_log(out)), "arxk", "60%", seed=0)
    assert isinstance(fit.model, EfficientModel)
    return fit.model


def _hold(model: Any, aging: str, seed: int, baseline: DriftBaseline | None) -> DriftMonitor:
    drv = SimDriver(preset="paper", module="SN0001", aging=aging, seed=seed)
    mon = DriftMonitor(model, baseline=baseline, hours=lambda: drv.operating_hours)
    with drv:
        run_closed_loop(drv, Watched(mon), load_scenario("aging-hold"))
    return mon


@pytest.fixture(scope="module")
def baseline(arxk: Any) -> DriftBaseline:
    mon = _hold(arxk, "none", 5, None)
    assert mon.alert is None  # no baseline, no verdict
    base = mon.finish()
    assert base is not None and set(base.bias) == {24.0, 25.0, 26.0, 27.0}
    assert DriftBaseline.from_dict(base.to_dict()) == DriftBaseline(base.bias, base.rows, "this run")
    return base


def test_fresh_module_raises_no_alert(arxk: Any, baseline: DriftBaseline) -> None:
    mon = _hold(arxk, "none", 6, baseline)
    assert mon.alert is None
    biases = [w.held_bias for w in mon.windows]
    assert len(biases) >= 8 and np.nanmax(np.abs(biases)) < mon.bias_limit


def due_window(model: Any, family: str, module: str, profile: str) -> tuple[float, float, float]:
    """(first, due, bound) operating hours of the aging-hold scenario on ``profile``, from the
    true plant without noise (:func:`crossing_hours` per degree), not from any run: *first*,
    the first hour at which the degree held is past its crossing (no alert may come before);
    *due*, the hour from which every degree held is (inf: one held at the end never is); the
    alert is due by ``due + bound`` (PERSIST + 1 windows of run time, or more for SKIP_S)."""
    from tecctl.estimate.drift import PERSIST, SKIP_S, WINDOW_S, crossing_hours

    scen = load_scenario("aging-hold")
    degrees = sorted({float(sp) for _, sp in scen.setpoints})
    _, by_degree = crossing_hours(model, family, module, profile, degrees)
    rate = scen.aging_hours_per_s
    ends = [t for t, _ in scen.setpoints[1:]] + [scen.duration]
    held = [(a * rate, b * rate, by_degree[float(sp)])
            for (a, sp), b in zip(scen.setpoints, ends, strict=True)]
    first = min((max(a, c) for a, b, c in held if c < b), default=np.inf)
    due = max((min(b, c) for a, b, c in held if c > a), default=0.0)
    windows = PERSIST + max(1, int(np.ceil(SKIP_S / WINDOW_S)))
    return first, (np.inf if due >= scen.duration * rate else due), windows * WINDOW_S * rate


@pytest.mark.parametrize("profile", ["combined", "contact-creep"])
def test_aged_module_is_flagged_with_evidence(arxk: Any, baseline: DriftBaseline,
                                             profile: str) -> None:
    """An alert no earlier than the drift crossed at a degree held and, where every degree
    held crosses, by the stated latency after; never one on a module whose drift stays under
    the threshold everywhere it is held."""
    mon = _hold(arxk, profile, 6, baseline)
    first, due, bound = due_window(arxk, "paper", "SN0001", profile)
    if np.isfinite(due):
        assert mon.alert is not None and mon.alert.hours is not None
        assert first <= mon.alert.hours <= due + bound
    if mon.alert is None:
        assert not np.isfinite(due)
        return
    assert mon.alert.hours is not None and first <= mon.alert.hours
    ev = mon.alert.to_dict()
    assert len(ev["evidence"]) == mon.persist and "held bias" in ev["reason"]
    assert all(abs(w["held_bias"]) > mon.bias_limit for w in ev["evidence"])


def test_free_run_of_the_fitted_model_tracks_a_fresh_run(arxk: Any, baseline: DriftBaseline
                                                         ) -> None:
    """The free run (evidence only) is started from the data and driven by the currents alone:
    over 30 s segments of a fresh hold it stays within a few tens of mK of the measurement."""
    mon = _hold(arxk, "none", 8, baseline)
    rows, _ = mon.stream.last(480)
    sim, meas = free_run(arxk, rows, 60)
    assert sim.shape == meas.shape == (8, 60)
    assert np.all(sim[:, 0] == meas[:, 0])
    assert float(np.sqrt(np.mean((sim - meas) ** 2))) < 0.2


def test_no_verdict_before_a_full_window() -> None:
    """Without a full window no figures and no alert (a short run is no evidence)."""

    class Flat:
        lag_s = 0.5

    mon = DriftMonitor(Flat(), baseline=DriftBaseline({25.0: 0.0}, {25.0: 100}))
    for _ in range(1000):
        mon.observe(25.0, 0.0, 0.01)
    assert mon.windows == [] and mon.alert is None


# -- a foreign family: a structure neither the monitor nor the fitted model assumes --------------
FOREIGN = ("stray-path", "SN0401")  # a serial no benchmark evaluates or tunes on


@pytest.fixture(scope="module")
def foreign_arxk(tmp_path_factory: pytest.TempPathFactory) -> Any:
    """The default pipeline's closed-form surrogate of a fresh stray-path module: fitted on the
    calibration sweep ``tecctl excite`` writes (the plant's own simulator, not the model)."""
    from tecctl.acceptance.simsweep import simulated_sweep
    from tecctl.surrogate.efficient_model import EfficientModel

    log = simulated_sweep(*FOREIGN, tmp_path_factory.mktemp("foreign") / FOREIGN[1])
    fit = fit_efficient(build_dataset(log), "arxk", "60%", seed=0)
    assert isinstance(fit.model, EfficientModel)
    return fit.model


def _foreign_hold(model: Any, aging: str, seed: int, baseline: DriftBaseline | None
                  ) -> DriftMonitor:
    drv = SimDriver(preset=FOREIGN[0], module=FOREIGN[1], aging=aging, seed=seed)
    mon = DriftMonitor(model, baseline=baseline, hours=lambda: drv.operating_hours)
    with drv:
        run_closed_loop(drv, Watched(mon), load_scenario("aging-hold"))
    return mon


def test_foreign_module_alert_follows_the_crossing_and_fresh_stays_quiet(foreign_arxk: Any
                                                                         ) -> None:
    """On a stray-path module (a slow parasitic path the three-node plant lacks): no alert on
    fresh holds of other noise seeds; on the `combined` aging an alert, raised no earlier than
    the drift crossed the threshold at a degree the hold holds, and within the stated latency
    (PERSIST + 1 windows, plus the skipped start) of the hour from which every degree held has
    crossed — both hours computed on the true plant without noise (crossing_hours), not from
    the run or the fitted model's own data."""
    first = _foreign_hold(foreign_arxk, "none", 0, None)
    base = first.finish()
    assert base is not None and len(base.bias) >= 3
    for seed in (1, 2):
        fresh = _foreign_hold(foreign_arxk, "none", seed, base)
        assert fresh.alert is None, fresh.alert and fresh.alert.to_dict()["reason"]
        assert any(np.isfinite(w.held_bias) for w in fresh.windows)  # it did judge windows
    first_h, due_h, bound = due_window(foreign_arxk, *FOREIGN, "combined")
    assert np.isfinite(due_h)  # the drift does cross at every degree held
    aged = _foreign_hold(foreign_arxk, "combined", 0, base)
    assert aged.alert is not None and aged.alert.hours is not None
    assert first_h <= aged.alert.hours <= due_h + bound
    assert all(abs(w.held_bias) > aged.bias_limit for w in aged.alert.evidence)
