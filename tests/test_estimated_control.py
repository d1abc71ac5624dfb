"""Estimator in the loop: `tecctl fit` stores the grey-box model, `tecctl control` runs the
ukf/ekf-fed controllers on it and scores the hidden-node estimates on sim."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from tecctl.cli import app
from tecctl.control.build import build_controller
from tecctl.control.estimated import EstimatedHybridController, FilteredController
from tecctl.control.loop import run_closed_loop
from tecctl.control.registry import ControllerResources, available_controllers
from tecctl.control.scenarios import load_scenario
from tecctl.errors import ConfigError
from tecctl.estimate.greybox import GreyBoxResult
from tecctl.plant.params import module_params
from tecctl_drivers.sim import SimDriver

runner = CliRunner()


@pytest.fixture(scope="module")
def fitted(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    """A 10-minute calibration sweep of SN0001 (paper preset) and a quick fit on 50 % of it
    (2 epochs for the PINN; the grey-box fit is the real one)."""
    root = tmp_path_factory.mktemp("est")
    sweep = root / "sweep"
    res = runner.invoke(app, ["excite", "--profile", "calibration", "--module", "SN0001",
                              "--duration", "600", "--out", str(sweep), "--json"])
    assert res.exit_code == 0, res.output
    out = root / "model"
    res = runner.invoke(app, ["fit", str(sweep), "--budget", "50%", "--model", "pinn", "--out",
                              str(out), "--max-epochs", "2", "--threads", "1", "--seed", "1", "--json"])
    assert res.exit_code == 0, res.output
    return out, json.loads(res.stdout)


def test_fit_stores_and_reloads_the_greybox_model(fitted: tuple[Path, dict[str, Any]],
                                                  tmp_path: Path) -> None:
    from tecctl.surrogate.artifact import load_greybox

    out, summary = fitted
    gb = summary["greybox"]
    assert gb["ok"] and math.isfinite(gb["validation_rmse_mk"])
    assert gb["validation_rmse_mk"] < 5.0  # 2 mK sensor noise; measured ~2.1 mK
    assert 0.3 < gb["fraction_used"] <= 0.5 + 1e-9 and gb["segments"] >= 1
    assert "alpha_ref" in gb["fixed"] and isinstance(gb["regularised"], list)
    assert gb["at_bounds"] == [] and gb["fit_time_s"] > 0
    assert abs(gb["param_errors"]["c_c"]) < 0.1  # on sim: errors against the true module
    meta = json.loads((out / "meta.json").read_text())
    back = load_greybox(out)
    assert isinstance(back, GreyBoxResult)
    assert back.params.to_dict() == meta["greybox"]["params"]
    # the --json figures are the stored ones to its 7 significant digits (tecctl.outputs)
    from tecctl.outputs import rounded

    assert rounded(meta["greybox"]["params"]) == gb["params"]
    # a `--model both` layout: found through OUT/pinn
    both = tmp_path / "both"
    shutil.copytree(out, both / "pinn")
    assert load_greybox(both).params == back.params


def test_ukf_controller_runs_and_reports_hidden_node_errors(
        fitted: tuple[Path, dict[str, Any]]) -> None:
    """On the step, ukf+ff+pid (identified model, filtered Tc) settles within ±10 mK in ~1.3 s
    where the paper's PID needs ~57 s (paper preset SN0001, seed 0); Tm / Th are estimated to
    ~5 / ~6 mK RMSE against the simulator's hidden nodes."""
    out, _ = fitted
    res = runner.invoke(app, ["control", "--compare", "pid,ukf+ff+pid", "--model", str(out),
                              "-s", "step", "--module", "SN0001", "--json"])
    assert res.exit_code == 0, res.output
    rows = json.loads(res.stdout)["controllers"]
    pid, ukf = rows["pid"], rows["ukf+ff+pid"]
    assert "tm_est_rmse_mk" not in pid
    assert 0 < ukf["tm_est_rmse_mk"] < 20.0 and 0 < ukf["th_est_rmse_mk"] < 20.0
    assert ukf["settling_s"] < 5.0 < 0.25 * pid["settling_s"]
    assert ukf["ss_error_mk"] < pid["ss_error_mk"]
    # the table shows the estimation errors too
    res = runner.invoke(app, ["control", "-c", "ekf+ff+pid", "--model", str(out), "-s", "step",
                              "--meas-noise-mk", "3", "--q-dist", "0.005"])
    assert res.exit_code == 0, res.output
    assert "hidden-node estimation RMSE" in res.stdout and "ekf+ff+pid Tm" in res.stdout


def test_estimator_option_filters_other_controllers(fitted: tuple[Path, dict[str, Any]],
                                                    tmp_path: Path) -> None:
    out, _ = fitted
    short = tmp_path / "short.toml"
    short.write_text('name = "short"\ndescription = "25 -> 26 °C at 2 s"\nduration = 12.0\n'
                     'initial_tc = 25.0\nsetpoints = [[0.0, 25.0], [2.0, 26.0]]\n')
    res = runner.invoke(app, ["control", "-c", "pinn+pid", "--estimator", "ukf", "--model",
                              str(out), "-s", str(short), "--json"])
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    assert set(data["controllers"]) == {"pinn+pid+ukf"}
    assert data["estimator"] == {"meas_std_k": 0.002}  # the estimator's own noise defaults
    assert "tm_est_rmse_mk" in data["controllers"]["pinn+pid+ukf"]


def test_bad_input_is_one_line(fitted: tuple[Path, dict[str, Any]], tmp_path: Path) -> None:
    out, _ = fitted
    bare = tmp_path / "bare"
    shutil.copytree(out, bare)
    meta = json.loads((bare / "meta.json").read_text())
    meta["greybox"] = None  # what `tecctl fit --no-greybox` writes
    (bare / "meta.json").write_text(json.dumps(meta))
    for args in (["-c", "pid", "--estimator", "ukf", "--model", str(bare)],
                 ["-c", "ukf+ff+pid", "--model", str(bare)],
                 ["-c", "ukf+ff+pid"],
                 ["-c", "pid", "--estimator", "kf", "--model", str(out)],
                 ["-c", "ukf+ff+pid", "--estimator", "ekf", "--model", str(out)],
                 ["-c", "ukf+ff+pid", "--model", str(out), "--meas-noise-mk", "0"],
                 ["--model", str(out), "--q-boost", "0.5"],
                 ["--model", str(out), "--q-dist", "-1"]):
        res = runner.invoke(app, ["control", "-s", "step", *args])
        assert res.exit_code == 2, (args, res.output)
        text = res.stderr.strip()
        assert text.startswith("error: ") and text.count("error:") == 1, (args, res.stderr)
        assert "Traceback" not in res.output
    res = runner.invoke(app, ["control", "-c", "ukf+ff+pid", "--model", str(bare)])
    assert "grey" in res.stderr and "--no-greybox" in res.stderr


def test_fit_no_greybox_and_warning_at_bounds(fitted: tuple[Path, dict[str, Any]],
                                              tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                                              ) -> None:
    import tecctl.estimate.greybox as gbmod

    out, _ = fitted
    sweep = out.parent / "sweep"
    res = runner.invoke(app, ["fit", str(sweep), "--budget", "200", "--out", str(tmp_path / "a"),
                              "--max-epochs", "1", "--threads", "1", "--no-greybox", "--json"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["greybox"] is None
    assert json.loads((tmp_path / "a" / "meta.json").read_text())["greybox"] is None

    real = gbmod.identify

    def at_bounds(*a: Any, **kw: Any) -> GreyBoxResult:
        r = real(*a, **kw)
        r.fit["at_bounds"] = ["g_ch"]
        return r

    monkeypatch.setattr(gbmod, "identify", at_bounds)
    res = runner.invoke(app, ["fit", str(sweep), "--budget", "200", "--out", str(tmp_path / "b"),
                              "--max-epochs", "1", "--threads", "1", "--json"])
    assert res.exit_code == 0, res.output
    warn = [ln for ln in res.stderr.splitlines() if ln.startswith("warning:")]
    assert len(warn) == 1 and "g_ch" in warn[0]

    def broken(*a: Any, **kw: Any) -> GreyBoxResult:
        raise np.linalg.LinAlgError("SVD did not converge")

    monkeypatch.setattr(gbmod, "identify", broken)
    res = runner.invoke(app, ["fit", str(sweep), "--budget", "200", "--out", str(tmp_path / "c"),
                              "--max-epochs", "1", "--threads", "1", "--json"])
    assert res.exit_code == 0, res.output
    assert "grey-box identification failed" in res.stderr
    assert json.loads(res.stdout)["greybox"]["ok"] is False


def test_controllers_registered_and_feedforward_model() -> None:
    assert {"ukf+ff+pid", "ekf+ff+pid"} <= set(available_controllers())
    p = module_params("paper", "SN0001")
    with pytest.raises(ConfigError, match="identified three-node model"):
        build_controller("ukf+ff+pid", ControllerResources())
    ctrl = build_controller("ukf+ff+pid", ControllerResources(greybox=p))
    assert isinstance(ctrl, EstimatedHybridController) and ctrl.name == "ukf+ff+pid"
    # the quadratic the inversion searches is the stepped model's rate to < 1e-3 K/s
    u = np.linspace(-1.5, 1.5, 61)
    for x in ((25.0, 25.1, 25.1, 0.0), (27.0, 30.0, 31.0, 0.02), (20.0, 27.0, 28.0, -0.02)):
        ctrl.state.est.reset(x[0], x[1], x[2], x[3])
        m = ctrl.model
        assert np.max(np.abs(m.rates(u, 0.0, x[0], ctrl.history) - m.exact(u))) < 1e-3
    same = build_controller("ukf+ff+pid", ControllerResources(greybox=p, estimator="ukf"))
    assert isinstance(same, EstimatedHybridController) and same.name == "ukf+ff+pid"
    with pytest.raises(ConfigError, match="does not take --estimator ekf"):
        build_controller("ukf+ff+pid", ControllerResources(greybox=p, estimator="ekf"))
    wrapped = build_controller("pid", ControllerResources(greybox=p, estimator="ekf"))
    assert isinstance(wrapped, FilteredController) and wrapped.name == "pid+ekf"


def test_true_model_estimates_hidden_nodes_in_the_loop() -> None:
    """With the true module as the model, the loop records the estimates each cycle and they
    track the hidden nodes (disturbance scenario: ±0.4 A current pulses)."""
    p = module_params("paper", "SN0001")
    sc = load_scenario("disturbance")
    drv = SimDriver(preset="paper", module="SN0001", seed=3)
    with drv:
        res = run_closed_loop(drv, build_controller("ekf+ff+pid", ControllerResources(greybox=p)), sc)
    assert res.tm_est is not None and res.th_est is not None and len(res.tm_est) == len(res.t)
    # measured: Tm 5.1, Th 7.2 mK (the q_dist state trades against the hidden nodes in transients)
    assert res.metrics["tm_est_rmse_mk"] < 10.0 and res.metrics["th_est_rmse_mk"] < 10.0
