"""Acceptance: defects change what they name and nothing else; physical checks reject broken
modules and pass a healthy foreign one; verdicts, exit codes and skipped checks."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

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
    return {d: simulated_sweep("butterfly", "SN0002", root / str(d), defect=d, duration=400.0)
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
    sweep = simulated_sweep("four-node", "SN0005", tmp_path / "s", duration=400.0)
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
