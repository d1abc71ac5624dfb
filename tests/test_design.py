"""The designed ``line`` profile (tecctl.design) and the sweep-time budget (``fit --budget 120s``)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from tecctl.acceptance.simsweep import simulated_sweep
from tecctl.cli import app
from tecctl.design import DesignSpec, ProbeFit, band_hz, run_probe
from tecctl.design import _linear_gain as linear_gain
from tecctl.driver import Limits
from tecctl.errors import ConfigError
from tecctl.plant.foreign.families import STATED_TIME_CONSTANTS_S
from tecctl.surrogate.features import (
    budget_rows,
    build_dataset,
    parse_budget,
    parse_time_budget,
    train_val_split,
)

LIMIT_A = 1.5
#: the probe's time constants are within this factor of the plant's stated ones
TAU_FACTOR = 2.0
#: the fastest stated constant the probe is held to: the 0.1 s sampling resolves nothing faster
TAU_RESOLVED_S = 0.05


@pytest.fixture(scope="module")
def line_logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    root = tmp_path_factory.mktemp("line")
    return {fam: simulated_sweep(fam, "SN0002", root / fam, profile="line", duration=60.0,
                                 current_limit=LIMIT_A)
            for fam in ("paper", "junction-ceramic")}


@pytest.mark.parametrize("family", ["paper", "junction-ceramic"])
def test_designed_sweep_keeps_the_current_limit_and_the_window(line_logs: dict[str, object],
                                                               family: str) -> None:
    log = line_logs[family]
    design = log.meta["design"]  # type: ignore[attr-defined]
    spec = DesignSpec()
    runs = log.runs()  # type: ignore[attr-defined]
    assert len(runs) == len(design["runs"]) >= 2  # the grey-box holds one out
    for run, planned in zip(runs, design["runs"], strict=True):
        op = planned["operating_point_c"]
        # measured and true cold side, the whole run, inside the window around its point
        assert np.max(np.abs(run["tc_c"] - op)) <= spec.window_k
        assert np.max(np.abs(run["sim_tc_c"] - op)) <= spec.window_k
        assert np.max(np.abs(run["i_set_a"])) <= spec.limit_fraction * LIMIT_A + 1e-9
        # and it does excite the module: the cold side moves by more than the sensor noise
        assert np.ptp(run["sim_tc_c"]) > 0.2
    assert log.meta["probe"]["samples"]["tc_c"]  # type: ignore[attr-defined]


@pytest.mark.parametrize("family", ["paper", "junction-ceramic"])
def test_designed_spectrum_covers_the_stated_band(line_logs: dict[str, object],
                                                  family: str) -> None:
    log = line_logs[family]
    design = log.meta["design"]  # type: ignore[attr-defined]
    lo, hi = design["band_hz"]
    run_s = design["run_s"]
    assert lo <= hi <= 0.5 + 1e-9
    for run in log.runs():  # type: ignore[attr-defined]
        u = run["i_set_a"] - run["i_set_a"].mean()
        power = np.abs(np.fft.rfft(u)) ** 2
        f = np.fft.rfftfreq(len(u), log.period)  # type: ignore[attr-defined]
        inside = (f >= lo - 1e-6) & (f <= hi + 1e-6)
        # the clipping of the crest-factor iteration spills a little; the rest is in the band
        assert power[inside].sum() >= 0.95 * power[1:].sum()
    # the criterion: flat in the *predicted cold side*: each tone's current amplitude times the
    # probe model's gain there is the same, within the crest-factor clipping's distortion (6 dB)
    fit = probe_fit(log.meta["probe"])  # type: ignore[attr-defined]
    tones = np.asarray(design["tones_hz"])
    assert tones.min() <= lo + 1.0 / run_s and tones.max() >= hi - 1.0 / run_s
    for run, planned in zip(log.runs(), design["runs"], strict=True):  # type: ignore[attr-defined]
        u = run["i_set_a"] - run["i_set_a"].mean()
        spec_u = np.abs(np.fft.rfft(u))
        f = np.fft.rfftfreq(len(u), log.period)  # type: ignore[attr-defined]
        bins = np.searchsorted(f, tones - 1e-9)
        tc_amp = spec_u[bins] * linear_gain(fit, tones, planned["hold_a"])
        assert tc_amp.max() <= 4.0 * tc_amp.min()


@pytest.mark.parametrize("family", sorted(STATED_TIME_CONSTANTS_S))
def test_probe_time_constants_within_a_factor_of_the_plants(family: str) -> None:
    from tecctl_drivers.sim import SimDriver

    stated = STATED_TIME_CONSTANTS_S[family]
    drv = SimDriver(preset=family, seed=3, limits=Limits(current_a=LIMIT_A))  # nominal module
    with drv:
        probe = run_probe(drv, LIMIT_A)
    fit = probe.fit
    slow = max(stated)
    fast = min(t for t in stated if t >= TAU_RESOLVED_S)
    assert slow / TAU_FACTOR <= fit.tau_slow_s <= slow * TAU_FACTOR
    assert fast / TAU_FACTOR <= fit.tau_fast_s <= fast * TAU_FACTOR
    assert probe.duration_s < 40.0  # a probe, not a sweep
    lo, hi = band_hz(fit, 30.0)
    assert lo < hi


def test_a_designed_profile_needs_the_probe() -> None:
    from tecctl.profiles import load_profile

    with pytest.raises(ConfigError, match="designed per module"):
        load_profile("line")


def probe_fit(d: dict[str, object]) -> ProbeFit:
    """The probe's model as the log's meta.json records it."""
    return ProbeFit(tau_s=np.array([d["tau_fast_s"], d["tau_slow_s"]], dtype=float),
                    b_lin=np.asarray(d["b_lin"], dtype=float),
                    b_quad=np.asarray(d["b_quad"], dtype=float),
                    t_rest_c=float(d["t_rest_c"]),  # type: ignore[arg-type]
                    rmse_mk=float(d["rmse_mk"]))  # type: ignore[arg-type]


# -- the sweep-time budget --------------------------------------------------------------------
@pytest.fixture(scope="module")
def recipe_log(tmp_path_factory: pytest.TempPathFactory) -> object:
    return simulated_sweep("paper", "SN0001", tmp_path_factory.mktemp("rec") / "sweep",
                           profile="calibration-small", duration=400.0)


def test_time_budget_selects_the_rows_of_the_sweeps_first_seconds(recipe_log: object) -> None:
    ds = build_dataset(recipe_log)
    pool, _ = train_val_split(ds.n)
    rows = budget_rows(ds, pool, "120s", seed=0)
    # independently of Dataset.t_sweep: each row's run start from the log's run lengths, and the
    # last sample a row needs is T(k+1), one decimated step (0.5 s) after its own time
    runs = recipe_log.runs()  # type: ignore[attr-defined]
    period = recipe_log.period  # type: ignore[attr-defined]
    starts = np.cumsum([0] + [len(r["t_s"]) for r in runs])[:-1] * period
    end = starts[ds.run] + ds.cols["t"] + ds.step_s + period
    want = np.sort(pool[end[pool] <= 120.0 + 1e-9])
    assert np.array_equal(rows, want)
    assert 0 < len(rows) < len(pool)
    assert parse_budget("120s", len(pool), ds.t_sweep[pool]) == len(rows)  # type: ignore[index]
    assert parse_time_budget("2min") == 120.0 and parse_time_budget("3%") is None
    # the same rows whatever the seed: a time budget draws nothing
    assert np.array_equal(budget_rows(ds, pool, "2min", seed=5), rows)


def test_time_budget_cuts_the_greybox_segments(recipe_log: object) -> None:
    from tecctl.estimate.segments import select_segments

    runs = recipe_log.runs()  # type: ignore[attr-defined]
    segs, hold = select_segments(runs, None, 0, 0.2, period=0.1, budget_s=120.0)
    full, hold_full = select_segments(runs, None, 0, 0.2, period=0.1)
    assert hold == hold_full  # the same validation runs
    start = 0
    ends = {}
    for k, r in enumerate(runs):
        ends[k] = (start, start + len(r["t_s"]))
        start += len(r["t_s"])
    for s in segs:
        assert s.run not in hold
        assert ends[s.run][0] + s.length <= 1200  # samples of the first 120 s only
    assert sum(s.length for s in segs) < sum(s.length for s in full)


def test_fit_budget_by_time_on_the_cli(recipe_log: object, tmp_path: Path) -> None:
    log = str(recipe_log.path)  # type: ignore[attr-defined]
    res = CliRunner().invoke(app, ["fit", log, "--out", str(tmp_path / "m"), "--budget", "120s",
                                   "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    ds = build_dataset(recipe_log)
    pool, _ = train_val_split(ds.n)
    assert out["models"]["arxk"]["budget"]["n"] == len(budget_rows(ds, pool, "120s", 0))
    assert out["models"]["arxk"]["budget"]["spec"] == "120s"
    assert out["greybox"]["fraction_used"] < 120.0 / 400.0 + 1e-9


@pytest.mark.parametrize("bad", ["0s", "-5s", "5s", "12q", "s", "1e3s", "100000s!"])
def test_bad_time_budgets_are_one_error_line(recipe_log: object, tmp_path: Path,
                                             bad: str) -> None:
    res = CliRunner().invoke(app, ["fit", str(recipe_log.path),  # type: ignore[attr-defined]
                                   "--out", str(tmp_path / "m"), "--budget", bad,
                                   "--no-greybox"])
    assert res.exit_code != 0
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), res.output
    assert "Traceback" not in res.output
    assert not (tmp_path / "m").exists()


def test_excite_profile_line_probes_designs_and_logs_both(tmp_path: Path) -> None:
    out = tmp_path / "sweep"
    res = CliRunner().invoke(app, ["excite", "--profile", "line", "--preset", "butterfly",
                                   "--module", "SN0004", "--duration", "40", "--out", str(out),
                                   "--json"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["duration_s"] == pytest.approx(40.0) and summary["runs"] == 2
    meta = json.loads((out / "meta.json").read_text())
    assert summary["probe_s"] == pytest.approx(meta["probe"]["duration_s"])
    assert meta["probe"]["duration_s"] > 0
    assert meta["complete"] and meta["profile"] == "line"
    assert len(meta["design"]["runs"]) == 2 and meta["design"]["band_hz"][0] > 0


def test_a_bad_design_table_is_one_error_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "bad"\n[design]\nwindow_k = -1\n')
    res = CliRunner().invoke(app, ["excite", "--profile", str(bad), "--out",
                                   str(tmp_path / "o")])
    assert res.exit_code != 0
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and "design" in lines[0], res.output


def test_a_probe_of_a_module_that_does_not_respond_is_refused() -> None:
    from tecctl.design import fit_probe, probe_current

    rng = np.random.default_rng(0)
    cur = probe_current(0.1, 0.1, LIMIT_A)
    with pytest.raises(ConfigError, match="did not respond"):
        fit_probe(25.0 + 0.002 * rng.standard_normal(len(cur)), cur, 0.1)
