"""Acceptance: defects change what they name and nothing else; physical checks reject broken
modules and pass a healthy foreign one; verdicts, exit codes and skipped checks."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from tecctl.acceptance import evaluate, load_spec, verdict_of
from tecctl.acceptance.simsweep import simulated_sweep
from tecctl.errors import EXIT_MODEL_UNIDENTIFIED, ConfigError
from tecctl.plant.defects import DEFECTS, SENSOR_OFFSET_K, defect_network, defect_params
from tecctl.plant.foreign.families import family_network
from tecctl.plant.module import build_module
from tecctl.plant.params import module_params

PHYSICAL_ONLY = """name = "t"
[physical]
{body}
"""


def _changed(a: object, b: object) -> set[str]:
    return {f.name for f in dataclasses.fields(a)  # type: ignore[arg-type]
            if getattr(a, f.name) != getattr(b, f.name)}


def test_three_node_defects_change_only_their_parameter() -> None:
    p = module_params("paper", "SN0001")
    assert _changed(p, defect_params(p, "weak-sink")) == {"g_ha"}
    assert defect_params(p, "weak-sink").g_ha == pytest.approx(0.5 * p.g_ha)
    assert _changed(p, defect_params(p, "high-r")) == {"r_ref"}
    assert defect_params(p, "high-r").r_ref == pytest.approx(2.0 * p.r_ref)
    assert _changed(p, defect_params(p, "weak-bond")) == {"g_cm"}
    assert defect_params(p, "sensor-offset") == p


def test_foreign_defects_change_only_their_links() -> None:
    net = family_network("heavy-mount", "SN0001")
    weak = defect_network(net, "weak-sink")
    # hot 2 -- mount 3 and mount -- ambient halved; the laser's and the cold ceramic's untouched
    halved = [k for k, (a, b) in enumerate(zip(net.links, weak.links, strict=True)) if a != b]
    assert [(net.links[k].a, net.links[k].b) for k in halved] == [(2, 3), (3, None)]
    assert all(weak.links[k].g == pytest.approx(0.5 * net.links[k].g) for k in halved)
    assert _changed(net, weak) == {"links"}
    high = defect_network(net, "high-r")
    assert _changed(net, high) == {"tec"} and _changed(net.tec, high.tec) == {"r"}
    bond = defect_network(net, "weak-bond")
    assert [(a.a, a.b) for a, b in zip(net.links, bond.links, strict=True) if a != b] == [(0, 1)]
    with pytest.raises(ValueError, match="cold junction"):
        defect_network(family_network("lagged-sensor", "SN0001"), "weak-bond")


def test_sensor_offset_moves_the_reading_not_the_plant() -> None:
    ok = build_module("stray-path", "SN0003", noise_k=0.0)
    bad = build_module("stray-path", "SN0003", noise_k=0.0, defect="sensor-offset")
    assert bad.measure_tc() - ok.measure_tc() == pytest.approx(SENSOR_OFFSET_K)
    assert bad.truth(0.0) == ok.truth(0.0)
    with pytest.raises(ConfigError, match="unknown defect"):
        build_module("paper", "SN0001", defect="cracked")


@pytest.fixture(scope="module")
def butterfly_sweeps(tmp_path_factory: pytest.TempPathFactory) -> dict[str | None, object]:
    root = tmp_path_factory.mktemp("acc")
    # the whole calibration-small sweep (a second each on sim): the specs' windows are measured
    # on it, and a truncated sweep measures the sink's time constant differently (400 s: 3.40 s
    # against 2.60 s for the whole sweep on SN0002, outside the 30-golden window)
    return {d: simulated_sweep("butterfly", "SN0002", root / str(d), defect=d)
            for d in (None, *DEFECTS)}


def test_each_defect_is_rejected_by_the_family_spec(butterfly_sweeps: dict, tmp_path: Path
                                                    ) -> None:
    spec = load_spec("butterfly")
    healthy = evaluate(spec, {}, tmp_path, "SN0002", sweep=butterfly_sweeps[None])
    assert healthy["verdict"] != "reject", healthy["failed"]
    for d in DEFECTS:
        acc = evaluate(spec, {}, tmp_path, "SN0002", sweep=butterfly_sweeps[d])
        assert acc["verdict"] == "reject", (d, acc["physical"])
    acc = evaluate(spec, {}, tmp_path, "SN0002", sweep=butterfly_sweeps["high-r"])
    assert "tec_resistance_ohm" in acc["failed"]
    assert acc["physical"]["tec_resistance_ohm"] == pytest.approx(
        2 * healthy["physical"]["tec_resistance_ohm"], rel=0.15)


def test_a_healthy_foreign_module_is_not_rejected(tmp_path: Path) -> None:
    sweep = simulated_sweep("four-node", "SN0005", tmp_path / "s")
    acc = evaluate(load_spec("four-node"), {}, tmp_path, "SN0005", sweep=sweep)
    assert acc["verdict"] != "reject", [c for c in acc["checks"] if c["status"] == "fail"]
    # no fit, so no validated model: the closed loop is skipped, never run on a twin
    assert acc["verdict"] == "model-unidentified" and acc["closed_loop"] is None


def test_a_spec_with_every_check_skipped_is_not_a_pass(tmp_path: Path) -> None:
    p = tmp_path / "s.toml"
    p.write_text(PHYSICAL_ONLY.format(body="tec_resistance_ohm = [0.5, 2.0]"))
    acc = evaluate(load_spec(p), {}, tmp_path, None, sweep=None)
    assert acc["verdict"] == "unchecked" and acc["skipped"] == ["tec_resistance_ohm"]
    assert verdict_of([]) == "unchecked"


def test_unknown_spec_keys_are_one_line_errors(tmp_path: Path) -> None:
    p = tmp_path / "s.toml"
    p.write_text(PHYSICAL_ONLY.format(body="tec_resistence = [0.5, 2.0]"))
    with pytest.raises(ConfigError, match="unknown \\[physical\\] keys tec_resistence"):
        load_spec(p)
    p.write_text(PHYSICAL_ONLY.format(body="tec_resistance_ohm = [2.0, 0.5]"))
    with pytest.raises(ConfigError, match="above high"):
        load_spec(p)
    p.write_text('name = "x"\n[fit]\nmax_rmse = 1\n')
    with pytest.raises(ConfigError, match="unknown \\[fit\\] keys max_rmse"):
        load_spec(p)


def test_fit_accept_says_model_unidentified_with_its_exit_code(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from tecctl.cli import app

    simulated_sweep("paper", "SN0007", tmp_path / "sweep", duration=300.0)
    spec = tmp_path / "strict.toml"  # no surrogate reaches this R²: not identified, not rejected
    spec.write_text('name = "strict"\n[fit]\nmin_validation_r2 = 0.99999999\n')
    r = CliRunner().invoke(app, ["fit", str(tmp_path / "sweep"), "--out", str(tmp_path / "m"),
                                 "--model", "arxk", "--budget", "50%", "--no-greybox",
                                 "--accept", str(spec), "--json"])
    assert r.exit_code == EXIT_MODEL_UNIDENTIFIED, r.output
    out = json.loads(r.stdout)
    assert out["acceptance"]["verdict"] == "model-unidentified"
    assert out["acceptance"]["failed"] == ["validation_r2[arxk]"]


ROOT = Path(__file__).resolve().parent.parent


def _accept_cli(*args: str) -> tuple[int, str, str]:
    from typer.testing import CliRunner

    from tecctl.cli import app

    r = CliRunner().invoke(app, ["accept", *args])
    return r.exit_code, r.stdout, r.stderr


def test_accept_rejects_a_broken_module_from_its_sweep_alone(butterfly_sweeps: dict) -> None:
    from tecctl.errors import EXIT_REJECTED

    code, out, _ = _accept_cli(str(butterfly_sweeps["high-r"].path), "--accept", "butterfly",
                               "--json")
    assert code == EXIT_REJECTED
    acc = json.loads(out)["acceptance"]
    assert acc["verdict"] == "reject" and "tec_resistance_ohm" in acc["failed"]
    # no --model: the fit checks cannot pass, and the closed loop never ran on a twin
    assert "greybox_validated" in acc["skipped"] and acc["closed_loop"] is None


def test_accept_runs_the_closed_loop_on_the_module_through_the_driver(
        butterfly_sweeps: dict, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from tecctl.cli import app

    sweep = butterfly_sweeps[None].path
    r = CliRunner().invoke(app, ["fit", str(sweep), "--out", str(tmp_path / "m"), "--model",
                                 "arxk", "--budget", "30%", "--no-greybox", "--accept", "none"])
    assert r.exit_code == 0, r.output
    spec = tmp_path / "loop.toml"  # the family's windows, the fit's R², a step on the module
    body = load_spec("butterfly").physical
    spec.write_text('name = "loop"\n[fit]\nmin_validation_r2 = 0.9\n[physical]\n' + "".join(
        f"{k} = [{lo}, {hi}]\n" for k, (lo, hi) in body.items()) +
        '[closed_loop]\ncontroller = "surrogate+pid"\nscenario = "step"\nmax_settling_s = 30\n')
    code, out, err = _accept_cli(str(sweep), "--model", str(tmp_path / "m"), "--accept",
                                 str(spec), "--driver", "sim", "--json")
    acc = json.loads(out)["acceptance"]
    assert code == 0, (err, acc["failed"], acc["physical"], acc["closed_loop"])
    assert acc["verdict"] == "pass" and not acc["skipped"]
    loop = acc["closed_loop"]
    assert loop["run_on"] == "module" and loop["driver"] == "sim"
    assert loop["module"] == "SN0002" and loop["controller"] == "arxk+pid+pull"
    assert loop["settling_s"] <= 30
    # the report's note says "never settled" only on a loop that did not (it was on every row)
    settle = next(c for c in acc["checks"] if c["check"].startswith("settling_s["))
    assert settle["status"] == "pass" and settle["detail"] == ""
    # the same spec without --model: the controller's surrogate is missing, so not accepted
    code, out, _ = _accept_cli(str(sweep), "--accept", str(spec), "--driver", "sim", "--json")
    assert code == EXIT_MODEL_UNIDENTIFIED
    assert json.loads(out)["acceptance"]["closed_loop"] is None


def test_accept_bad_input_is_one_error_line(butterfly_sweeps: dict, tmp_path: Path,
                                           monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("TECCTL_ACCEPT")  # the tests' "none": the shipped default spec
    sweep = str(butterfly_sweeps[None].path)
    for args, says in [((str(tmp_path / "nope"),), "no such log"),
                       ((sweep, "--accept", "nope"), "no such file"),
                       ((sweep, "--accept", "none"), "needs a spec"),
                       ((sweep, "--module", "SN0003"), "sweep of module SN0002"),
                       ((sweep, "--model", str(tmp_path)), "no tecctl model"),
                       ((sweep, "--driver", "bogus"), "unknown driver"),
                       ((sweep, "--defect", "high-r"), "--driver sim")]:
        code, _, err = _accept_cli(*args)
        lines = err.strip().splitlines()
        assert code in (2, 3) and len(lines) == 1 and lines[0].startswith("error:"), (args, err)
        assert says in lines[0], (args, err)


def test_the_bench_fast_mode_writes_its_report(tmp_path: Path) -> None:
    """``acceptance_bench.py --fast`` end to end: one paper module of each kind on a short
    sweep. The windows are made for the full sweep, so only what a short sweep still measures
    well is asserted: each of the issue's three defects rejected on the check that names it."""
    import os
    import subprocess
    import sys

    out = tmp_path / "acceptance.md"
    r = subprocess.run([sys.executable, "benchmarks/acceptance_bench.py", "--fast", "--jobs",
                        "1", "--out", str(out), "--work", str(tmp_path / "w")], cwd=ROOT,
                       capture_output=True, text=True, timeout=600, env=dict(os.environ))
    assert r.returncode == 0, r.stderr[-2000:]
    text = out.read_text()
    assert text.startswith("# Acceptance") and "acceptance_bench.py --fast" in text
    family = text.split("## Generic spec")[0]
    rows = {line.split("|")[2].strip(): line for line in family.splitlines()
            if line.startswith("| paper |") and line.split("|")[2].strip() in DEFECTS}
    assert set(rows) == set(DEFECTS)
    for defect, check in [("high-r", "tec_resistance_ohm"), ("sensor-offset", "sensor_offset_k"),
                          ("weak-sink", "sink_")]:
        assert "| 1 | 1 | 100 % |" in rows[defect] and check in rows[defect], rows[defect]
    assert "False-reject rate: " in family and "Reject rate over every broken module" in family


def test_the_shipped_default_holds_every_family_window() -> None:
    """The generic spec is the join of every family's golden window: a healthy module of any
    family that its own spec passes, the default passes too (benchmarks/acceptance_spec.py)."""
    from tecctl.acceptance import builtin_specs
    from tecctl.acceptance.physical import MEASUREMENTS
    from tecctl.plant.foreign import FAMILIES

    default = load_spec("default").physical
    assert set(default) == set(MEASUREMENTS)
    families = {"paper", "butterfly", *FAMILIES}
    assert families <= set(builtin_specs())
    for fam in families:
        own = load_spec(fam).physical
        assert set(own) == set(MEASUREMENTS), fam
        for key, (lo, hi) in own.items():
            d_lo, d_hi = default[key]
            assert d_lo is not None and d_hi is not None and lo is not None and hi is not None
            assert d_lo <= lo and hi <= d_hi, (fam, key)


# --- combined checks (tecctl.acceptance.combined) ------------------------------------------

COMBINED = """name = "c"
[physical]
tec_resistance_ohm = [0.5, 2.0]
[combined.hot_side]
measurements = ["tec_resistance_ohm", "sink_joule_gain_k_per_a2"]
log = [true, true]
mean = [0.0, 0.3]
covariance = [[0.0025, 0.002], [0.002, 0.004]]
max_t2 = 30.0
{extra}
"""


def _measured_from(check: object, z: list[float]) -> dict[str, float]:
    """The measurements at transformed coordinates ``z`` of ``check``'s group (exp where log)."""
    return {k: (float(np.exp(v)) if lg else float(v))
            for k, lg, v in zip(check.measurements, check.log, z, strict=True)}  # type: ignore[attr-defined]


def test_the_t2_limit_holds_its_stated_false_reject_rate() -> None:
    """Seeded Monte Carlo, independent of the spec script: n golden draws and one new draw from
    the same normal population exceed the limit at the stated rate (here 5 %, to count it)."""
    from tecctl.acceptance.combined import t2_limit

    rng = np.random.default_rng(7)
    n, p, trials, rate = 10, 3, 20000, 0.05
    mix = np.array([[1.0, 0.0, 0.0], [0.8, 0.6, 0.0], [-0.3, 0.2, 0.9]])  # correlated
    golden = rng.standard_normal((trials, n, p)) @ mix.T
    new = rng.standard_normal((trials, p)) @ mix.T
    mean = golden.mean(axis=1)
    dev = golden - mean[:, None, :]
    cov = np.einsum("tni,tnj->tij", dev, dev) / (n - 1)
    d = new - mean
    t2 = np.einsum("ti,ti->t", d, np.linalg.solve(cov, d[..., None])[..., 0])
    exceeded = float(np.mean(t2 > t2_limit(p, n, rate)))
    assert exceeded == pytest.approx(rate, abs=4 * np.sqrt(rate * (1 - rate) / trials))
    # a wrong formula (the known-covariance chi-square limit) would exceed far more often
    from scipy import stats

    assert np.mean(t2 > stats.chi2.ppf(1 - rate, p)) > 2 * rate


def test_combined_check_rejects_an_outlier_that_every_box_passes(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """On the shipped paper spec: a module moved along the hot side's least-varying healthy
    direction (R and the sink's Joule gain against each other), to 1.5 times the T² limit,
    stays inside every box yet is rejected on ``combined[hot_side]``; the T² is recomputed
    here from the spec's numbers."""
    import tecctl.acceptance.physical as physical

    spec = load_spec("paper")
    hot = spec.combined["hot_side"]
    cov, mean = np.asarray(hot.covariance), np.asarray(hot.mean)
    eigval, eigvec = np.linalg.eigh(cov)
    step = eigvec[:, 0] * np.sqrt(1.5 * hot.max_t2 * eigval[0])  # T² = 1.5 max_t2 along it
    measured = {k: 0.5 * (lo + hi) for k, (lo, hi) in spec.physical.items()}  # type: ignore[operator]
    measured.update(_measured_from(hot, list(mean + step)))
    for k, (lo, hi) in spec.physical.items():
        assert lo <= measured[k] <= hi, (k, measured[k], lo, hi)  # type: ignore[operator]
    d = np.array([np.log(measured[k]) if lg else measured[k]
                  for k, lg in zip(hot.measurements, hot.log, strict=True)]) - mean
    expected = float(d @ np.linalg.inv(cov) @ d)
    assert expected == pytest.approx(1.5 * hot.max_t2)
    monkeypatch.setattr(physical, "measure", lambda sweep: dict(measured))
    acc = evaluate(spec, {}, None, "SN0001", sweep=object())
    # R is in both pairs, so the cold side may see it too; no box does
    assert acc["verdict"] == "reject" and "combined[hot_side]" in acc["failed"]
    assert all(f.startswith("combined[") for f in acc["failed"]), acc["failed"]
    entry = next(c for c in acc["checks"] if c["check"] == "combined[hot_side]")
    assert entry["value"] == pytest.approx(expected) and entry["limit"] == hot.max_t2
    # the same module at the golden mean of every group: every check passes, none rejects
    for check in spec.combined.values():
        measured.update(_measured_from(check, list(check.mean)))
    acc = evaluate(spec, {}, None, "SN0001", sweep=object())
    assert not acc["failed"] and acc["verdict"] == "model-unidentified"


def test_a_healthy_module_passes_the_combined_checks(butterfly_sweeps: dict,
                                                      tmp_path: Path) -> None:
    """A healthy butterfly module that is not a golden one (SN0002) passes every combined
    check of its family spec, measured on its own simulated sweep."""
    spec = load_spec("butterfly")
    acc = evaluate(spec, {}, tmp_path, "SN0002", sweep=butterfly_sweeps[None])
    combined = [c for c in acc["checks"] if c["check"].startswith("combined[")]
    assert {c["check"] for c in combined} == {f"combined[{g}]" for g in spec.combined}
    assert all(c["status"] == "pass" for c in combined), combined


def test_combined_spec_parsing(tmp_path: Path) -> None:
    p = tmp_path / "c.toml"
    p.write_text(COMBINED.format(extra="golden_modules = 10\nfalse_reject = 5e-4"))
    spec = load_spec(p)
    hot = spec.combined["hot_side"]
    assert hot.measurements == ("tec_resistance_ohm", "sink_joule_gain_k_per_a2")
    assert hot.max_t2 == 30.0 and hot.golden_modules == 10 and hot.false_reject == 5e-4
    # the spec travels to fit_module as a dict: the round trip keeps the combined check
    from tecctl.acceptance import AcceptanceSpec

    assert AcceptanceSpec.from_dict(spec.to_dict()) == spec
    # a missing measurement skips the check (never a pass); a log of a non-positive one too
    assert hot.t2({"tec_resistance_ohm": 1.0}) is None
    assert hot.t2({"tec_resistance_ohm": 1.0, "sink_joule_gain_k_per_a2": -0.1}) is None
    acc = evaluate(spec, {}, None, None, sweep=None)
    assert acc["verdict"] == "unchecked" and "combined[hot_side]" in acc["skipped"]
    for extra, says in [("max_tt = 3", "unknown keys max_tt"),
                        ("golden_modules = 2", "golden_modules must be an integer above 2"),
                        ("false_reject = 1.5", "false_reject must be in")]:
        p.write_text(COMBINED.format(extra=extra))
        with pytest.raises(ConfigError, match=says):
            load_spec(p)
    base = COMBINED.format(extra="")
    for old, new, says in [
            ("[[0.0025, 0.002], [0.002, 0.004]]", "[[0.0025, 0.006], [0.006, 0.004]]",
             "positive definite"),
            ("[[0.0025, 0.002], [0.002, 0.004]]", "[[0.0025, 0.002], [0.001, 0.004]]",
             "positive definite"),
            ("mean = [0.0, 0.3]", "mean = [0.0]", "mean must be a list of 2"),
            ('"sink_joule_gain_k_per_a2"]', '"sink_gain"]', "measurements must be distinct"),
            ("log = [true, true]", "log = [true, 1]", "log must be a list of 2"),
            ("max_t2 = 30.0", "max_t2 = -1", "max_t2 must be a positive"),
            ("max_t2 = 30.0", "", "missing max_t2")]:
        assert old in base
        p.write_text(base.replace(old, new))
        with pytest.raises(ConfigError, match=says):
            load_spec(p)
    p.write_text('name = "x"\ncombined = 3\n')
    with pytest.raises(ConfigError, match=r"combined: .*(dictionary|table of tables)"):
        load_spec(p)


def test_every_family_spec_has_its_combined_checks() -> None:
    """The family specs carry the hot- and cold-side T² checks from the golden modules at
    the stated Bonferroni share of 1e-3; the generic spec carries none (no one population)."""
    import re

    from tecctl.acceptance.combined import t2_limit
    from tecctl.plant.foreign import FAMILIES

    assert load_spec("default").combined == {}
    for fam in ("paper", "butterfly", *FAMILIES):
        spec = load_spec(fam)
        combined = spec.combined
        assert set(combined) == {"hot_side", "cold_side"}, fam
        # 30 golden modules, less those whose sweep tripped the laser-safe window (named)
        excluded = re.findall(r"SN9\d{3}", spec.description.split("excluded")[0].split("(")[-1]
                              ) if "excluded" in spec.description else []
        for check in combined.values():
            assert check.golden_modules == 30 - len(excluded), (fam, excluded)
            assert check.false_reject == pytest.approx(5e-4)
            assert check.max_t2 == pytest.approx(t2_limit(len(check.measurements),
                                                          check.golden_modules, 5e-4))


def test_the_closed_loop_check_reports_its_progress(tmp_path: Path) -> None:
    """`tecctl accept`'s closed loop takes seconds (a minute on a board): the library reports
    it as it runs, through the scenario from 0 to 1, named after the check."""
    from tecctl import api

    sweep = simulated_sweep("paper", "SN0004", tmp_path / "s", duration=400)
    api.fit(sweep.path, tmp_path / "m", model="arxk", greybox=False, accept="none", record=None)
    scen = tmp_path / "step10.toml"
    scen.write_text('name = "step10"\ndescription = "a 10 s step"\nduration = 10.0\n'
                    'initial_tc = 25.0\nsetpoints = [[0.0, 25.0], [1.0, 26.0]]\n')
    spec = tmp_path / "loop.toml"
    spec.write_text(f'name = "loop"\n[closed_loop]\ncontroller = "surrogate+pid"\n'
                    f'scenario = "{scen}"\nmax_settling_s = 30\n')
    seen: list[tuple[str, float]] = []
    acc = evaluate(load_spec(spec), {}, tmp_path / "m", "SN0004", "paper",
                   driver=api.driver("sim", module="SN0004").build(),
                   progress=lambda check, f: seen.append((check, f)))
    assert acc["closed_loop"] is not None and acc["closed_loop"]["run_on"] == "module"
    assert {c for c, _ in seen} == {"closed loop surrogate+pid " + str(scen)}
    fractions = [f for _, f in seen]
    assert fractions == sorted(fractions) and fractions[0] == 0.0 and fractions[-1] == 1.0
    assert len(set(fractions)) > 5  # it moves while the loop runs, not only at its ends
