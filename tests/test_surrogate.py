"""The surrogate pipeline (tecctl.surrogate) and `tecctl fit`: fast, seeded, tiny epoch caps."""

from __future__ import annotations

import builtins
import json
import pickle
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner, Result

from tecctl.cli import app
from tecctl.errors import ConfigError
from tecctl.log import load_log
from tecctl.log.loader import SweepLog
from tecctl.plant.onenode import OneNodeParams, calibrate_onenode, onenode_dtdt
from tecctl.surrogate.features import (
    MIN_BUDGET,
    build_dataset,
    feature_names,
    parse_budget,
    train_val_split,
)

torch = pytest.importorskip("torch")

from tecctl.surrogate.artifact import find_models, load_model, save_model  # noqa: E402
from tecctl.surrogate.infer import NumpySurrogate  # noqa: E402
from tecctl.surrogate.models import Surrogate, count_parameters  # noqa: E402
from tecctl.surrogate.train import FitResult, TrainConfig, fit_surrogate, predict  # noqa: E402

TINY = TrainConfig(max_epochs=3)


# ---- fixtures ----------------------------------------------------------------------------------

def synthetic_log(lengths: tuple[int, ...] = (40, 33, 27), truth: bool = True) -> SweepLog:
    """Runs whose Tc encodes (run, sample index): Tc = 100·run + 0.01·k, so any lag that crossed a
    run boundary would show up as a jump of ~100."""
    cols: dict[str, list[np.ndarray]] = {c: [] for c in ("run", "t_s", "tc_c", "i_set_a",
                                                          "i_meas_a", "sim_tc_c")}
    for r, n in enumerate(lengths):
        k = np.arange(n, dtype=float)
        cols["run"].append(np.full(n, r, dtype=float))
        cols["t_s"].append(0.1 * k)
        cols["tc_c"].append(100.0 * r + 0.01 * k + 0.001 * k**2)
        cols["i_set_a"].append(r + 0.001 * k)
        cols["i_meas_a"].append(r + 0.001 * k)
        cols["sim_tc_c"].append(100.0 * r + 0.02 * k)
    data = {c: np.concatenate(v) for c, v in cols.items()}
    if truth:
        for c in ("sim_tm_c", "sim_th_c", "sim_q_w", "sim_dtc_dt_ks"):
            data[c] = np.zeros_like(data["t_s"])
    else:
        del data["sim_tc_c"]
    meta = {"sample_period_s": 0.1, "module": "SYN", "device": {"plant": {"t_amb": 22.0}}}
    return SweepLog(path=Path("/nonexistent"), meta=meta, data=data)


@pytest.fixture(scope="module")
def runner() -> CliRunner:
    return CliRunner()


@pytest.fixture(scope="module")
def sweep(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sweep") / "SN0001"
    res = CliRunner().invoke(app, ["excite", "--profile", "calibration", "--module", "SN0001",
                                   "--duration", "300", "--out", str(out), "--json"])
    assert res.exit_code == 0, res.output
    return out


@pytest.fixture(scope="module")
def dataset(sweep: Path) -> Any:
    return build_dataset(load_log(sweep))


@pytest.fixture(scope="module")
def pinn_fit(dataset: Any) -> FitResult:
    return fit_surrogate(dataset, "pinn", "60%", seed=3, config=TINY, threads=1)


# ---- features ----------------------------------------------------------------------------------

def test_decimation_lags_and_stencil_stay_inside_runs() -> None:
    log = synthetic_log()
    ds = build_dataset(log, u_mode="point")
    assert ds.step_s == pytest.approx(0.5) and ds.lag_steps == 1 and ds.t_amb == 22.0
    expected_rows = 0
    for r, n in enumerate((40, 33, 27)):
        nd = len(range(0, n, 5))
        k = np.arange(2, nd - 1)  # both lags and a full central stencil
        expected_rows += len(k)
        sel = ds.run == r
        raw_k = 5 * k  # decimation keeps every 5th raw sample from the run's start
        tc = 100.0 * r + 0.01 * raw_k + 0.001 * raw_k**2
        np.testing.assert_allclose(ds.cols["T"][sel], tc)
        np.testing.assert_allclose(ds.cols["t"][sel], 0.1 * raw_k)
        np.testing.assert_allclose(ds.cols["u"][sel], r + 0.001 * raw_k)
        lag1, lag2 = raw_k - 5, raw_k - 10
        np.testing.assert_allclose(ds.cols["T_lag1"][sel], 100.0 * r + 0.01 * lag1 + 0.001 * lag1**2)
        np.testing.assert_allclose(ds.cols["u_lag2"][sel], r + 0.001 * lag2)
        # central difference over the decimated neighbours, h = 0.5 s
        up, dn = raw_k + 5, raw_k - 5
        central = ((0.01 * up + 0.001 * up**2) - (0.01 * dn + 0.001 * dn**2)) / 1.0
        np.testing.assert_allclose(ds.y[sel], central)
        np.testing.assert_allclose(ds.y_true[sel], 0.02 * 10 / 1.0)  # type: ignore[index]
    assert ds.n == expected_rows
    # nothing crosses a run boundary: every lag is within 1 K of the present value
    assert np.max(np.abs(ds.cols["T"] - ds.cols["T_lag2"])) < 1.0


def test_no_truth_gives_no_noise_free_target() -> None:
    assert build_dataset(synthetic_log(truth=False)).y_true is None


def test_engineered_features() -> None:
    ds = build_dataset(synthetic_log())
    names = feature_names("pinn")
    assert names[:7] == feature_names("nn") and len(names) == 12
    x = ds.features(names)
    c = ds.cols
    np.testing.assert_allclose(x[:, names.index("uT")], c["u"] * c["T"])
    np.testing.assert_allclose(x[:, names.index("u2")], c["u"] ** 2)
    np.testing.assert_allclose(x[:, names.index("T_minus_Ta")], c["T"] - 22.0)
    np.testing.assert_allclose(x[:, names.index("dT1")], c["T"] - c["T_lag1"])
    np.testing.assert_allclose(x[:, names.index("dT2")], c["T"] - c["T_lag2"])
    assert feature_names("nn", lags=False) == ["t", "T", "u"]
    assert feature_names("pinn", lags=False) == ["t", "T", "u", "uT", "u2", "T_minus_Ta"]


def test_u_mean_decimation() -> None:
    ds = build_dataset(synthetic_log(), u_mode="mean")
    sel = ds.run == 0
    raw_k = 5 * np.arange(2, 7)
    np.testing.assert_allclose(ds.cols["u"][sel], 0.001 * (raw_k + 2.0))


def test_budget_parsing_and_too_small() -> None:
    assert parse_budget("3%", 9767) == 293
    assert parse_budget("293", 9767) == 293
    assert parse_budget("100%", 9767) == 9767
    assert parse_budget(" 2.5 % ", 10000) == 250
    for bad in ("0%", "120%", "abc", "-5", "3 percent"):
        with pytest.raises(ConfigError):
            parse_budget(bad, 9767)
    with pytest.raises(ConfigError, match="too few"):
        parse_budget(str(MIN_BUDGET - 1), 9767)
    with pytest.raises(ConfigError, match="too few"):
        parse_budget("1%", 1000)
    with pytest.raises(ConfigError, match="exceeds"):
        parse_budget("20000", 9767)


def test_split_is_fixed_and_disjoint() -> None:
    a, b = train_val_split(1000)
    a2, b2 = train_val_split(1000)
    np.testing.assert_array_equal(a, a2)
    np.testing.assert_array_equal(b, b2)
    assert len(b) == 200 and not set(a) & set(b) and len(set(a) | set(b)) == 1000


# ---- models ------------------------------------------------------------------------------------

def test_parameter_counts_match_table_1() -> None:
    assert count_parameters(Surrogate(12)) == 76_033
    assert count_parameters(Surrogate(7)) == 75_393
    pinn = Surrogate(12, OneNodeParams(0.01, 0.5, 0.2, 0.3))
    assert count_parameters(pinn) == 76_033  # the frozen physics adds no trainable parameter


def test_untrained_pinn_outputs_the_physics() -> None:
    p = OneNodeParams(0.012, 0.9, 0.25, 0.2, 25.0)
    model = Surrogate(12, p, generator=torch.Generator().manual_seed(0))
    x = torch.randn(500, 12, generator=torch.Generator().manual_seed(1))
    t = torch.linspace(15, 40, 500)
    u = torch.linspace(-1.5, 1.5, 500)
    with torch.no_grad():
        pred, g = model(x, t, u)
    base = onenode_dtdt(p, t.numpy().astype(float), u.numpy().astype(float))
    np.testing.assert_allclose(pred.numpy() - g.numpy(), base, rtol=1e-5, atol=1e-5)
    assert float(g.abs().max()) < 0.25 and float(g.abs().mean()) < 0.1


def test_training_is_reproducible(dataset: Any, pinn_fit: FitResult) -> None:
    again = fit_surrogate(dataset, "pinn", "60%", seed=3, config=TINY, threads=1)
    for a, b in zip(pinn_fit.model.net.parameters(), again.model.net.parameters(), strict=True):
        assert torch.equal(a, b)
    assert again.metrics["r2"] == pinn_fit.metrics["r2"]


# ---- no leak -----------------------------------------------------------------------------------

def test_no_leak_validation_never_seen(dataset: Any, pinn_fit: FitResult) -> None:
    r = pinn_fit
    assert r.val_idx is not None and r.fit_idx is not None and r.monitor_idx is not None
    val = set(r.val_idx.tolist())
    assert not val & set(r.fit_idx.tolist()) and not val & set(r.monitor_idx.tolist())
    assert not set(r.fit_idx.tolist()) & set(r.monitor_idx.tolist())
    np.testing.assert_array_equal(np.sort(np.concatenate([r.fit_idx, r.monitor_idx])),
                                  r.budget_idx)
    assert len(r.budget_idx) == r.budget["n"] == parse_budget("60%", r.budget["pool"])  # type: ignore[arg-type]
    # the one-node physics is calibrated on exactly the budget rows
    b = r.budget_idx
    ref = calibrate_onenode(dataset.cols["T"][b], dataset.cols["u"][b], dataset.y[b],
                            dataset.t_amb)
    assert r.physics == ref
    # changing every validation target changes nothing the fit learned
    import copy

    ds2 = copy.deepcopy(dataset)
    ds2.y[r.val_idx] += 5.0
    r2 = fit_surrogate(ds2, "pinn", "60%", seed=3, config=TINY, threads=1)
    assert r2.physics == r.physics
    np.testing.assert_array_equal(r2.normaliser.mean, r.normaliser.mean)
    for a, c in zip(r.model.net.parameters(), r2.model.net.parameters(), strict=True):
        assert torch.equal(a, c)


def test_small_budget_calibrates_on_its_own_rows(dataset: Any) -> None:
    small = fit_surrogate(dataset, "pinn", str(MIN_BUDGET), seed=0, config=TrainConfig(max_epochs=1))
    assert small.budget["n"] == MIN_BUDGET
    b = small.budget_idx
    assert small.physics == calibrate_onenode(dataset.cols["T"][b], dataset.cols["u"][b],
                                              dataset.y[b], dataset.t_amb)
    with pytest.raises(ConfigError, match="too few"):
        fit_surrogate(dataset, "nn", "3", config=TINY)


# ---- artifact and numpy inference --------------------------------------------------------------

def test_artifact_roundtrip_without_pickle(tmp_path: Path, pinn_fit: FitResult,
                                           monkeypatch: pytest.MonkeyPatch) -> None:
    out = save_model(pinn_fit, tmp_path / "m")
    assert sorted(p.name for p in out.iterdir()) == ["meta.json", "model.safetensors"]
    meta = json.loads((out / "meta.json").read_text())
    for key in ("module", "variant", "features", "normalisation", "physics", "lag_s", "budget",
                "metrics", "tecctl_version", "data"):
        assert key in meta
    assert meta["data"]["training_rows_sha256"] and meta["lag_s"] == pytest.approx(0.5)
    assert meta["architecture"]["parameters"] == 76_033

    def refuse(*a: Any, **k: Any) -> Any:
        raise AssertionError("unpickling attempted")

    monkeypatch.setattr(pickle, "loads", refuse)
    monkeypatch.setattr(pickle, "load", refuse)
    monkeypatch.setattr(torch, "load", refuse)
    art = load_model(out)
    for k, v in pinn_fit.model.net.state_dict().items():
        np.testing.assert_array_equal(art.arrays[k], v.numpy())
    assert find_models(out) == {"pinn": out}
    with pytest.raises(ConfigError):
        save_model(pinn_fit, out)  # exists, no force
    save_model(pinn_fit, out, force=True)


@pytest.mark.parametrize("edit, match", [
    (lambda m: m.update(features=m["features"][:-1]), "features"),
    (lambda m: m.update(tecctl_version="9.9.0"), "tecctl 9.9.0"),
    (lambda m: m.update(format="tecctl-surrogate/0"), "format"),
    (lambda m: m.update(variant="gru"), "variant"),
    (lambda m: m.pop("normalisation"), "missing keys normalisation"),
    (lambda m: m.pop("lag_s"), "missing keys lag_s"),
])
def test_mismatched_artifact_is_rejected(tmp_path: Path, pinn_fit: FitResult, edit: Any,
                                         match: str) -> None:
    out = save_model(pinn_fit, tmp_path / "m")
    meta = json.loads((out / "meta.json").read_text())
    edit(meta)
    (out / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ConfigError, match=match):
        load_model(out)


def test_expected_features_and_corrupt_weights(tmp_path: Path, pinn_fit: FitResult) -> None:
    out = save_model(pinn_fit, tmp_path / "m")
    with pytest.raises(ConfigError, match="expected"):
        load_model(out, expect_features=feature_names("nn"))
    (out / "model.safetensors").write_bytes(b"\x80\x04not a safetensors file")
    with pytest.raises(ConfigError):
        load_model(out)
    with pytest.raises(ConfigError, match="not a tecctl model"):
        load_model(tmp_path / "missing")


def test_loading_and_numpy_inference_never_import_torch(tmp_path: Path, pinn_fit: FitResult,
                                                       dataset: Any) -> None:
    """In a fresh interpreter: the artifact module, the numpy forward pass and the loader (for a
    paper model and a closed-form one) leave torch (and matplotlib) out of sys.modules."""
    import subprocess
    import sys

    from tecctl.surrogate.efficient import fit_efficient, save_efficient

    save_model(pinn_fit, tmp_path / "pinn")
    save_efficient(fit_efficient(dataset, "arxk", "30%", seed=0), tmp_path / "arxk")
    code = f"""
import sys
import tecctl.surrogate, tecctl.surrogate.artifact, tecctl.surrogate.infer
from tecctl.surrogate.artifact import load_greybox, load_model
from tecctl.surrogate.infer import load_predictor
for d in ("pinn", "arxk"):
    p = load_predictor({str(tmp_path)!r} + "/" + d)
    p.dtdt_grid([0.0, 0.5], 1.0, 25.0, 25.0, 0.0, 25.0, 0.0)
load_model({str(tmp_path)!r} + "/pinn")
bad = sorted(m for m in sys.modules if m.split(".")[0] in ("torch", "matplotlib"))
print(" ".join(bad) or "clean")
"""
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "clean"


def rewrite_weights(model_dir: Path, edit: Any) -> None:
    """Apply ``edit`` to the saved tensors and store them with a matching checksum, so that only
    the content check can refuse them."""
    import hashlib

    from safetensors.numpy import load_file, save_file

    arrays = dict(load_file(str(model_dir / "model.safetensors")))
    edit(arrays)
    save_file(arrays, str(model_dir / "model.safetensors"))
    meta = json.loads((model_dir / "meta.json").read_text())
    meta["weights_sha256"] = hashlib.sha256((model_dir / "model.safetensors").read_bytes()
                                            ).hexdigest()
    (model_dir / "meta.json").write_text(json.dumps(meta))


def edit_meta(model_dir: Path, edit: Any) -> None:
    meta = json.loads((model_dir / "meta.json").read_text())
    edit(meta)
    (model_dir / "meta.json").write_text(json.dumps(meta))


def _nan_weight(a: dict[str, np.ndarray]) -> None:
    a["b1a.weight"][3, 5] = np.nan


def _inf_bias(a: dict[str, np.ndarray]) -> None:
    a["out.bias"][0] = np.inf


def _wrong_shape(a: dict[str, np.ndarray]) -> None:
    a["mid.weight"] = np.ascontiguousarray(a["mid.weight"][:, :-1])


def _zero_std(m: dict[str, Any]) -> None:
    m["normalisation"]["std"][2] = 0.0


def _negative_std(m: dict[str, Any]) -> None:
    m["normalisation"]["std"][0] = -1.0


def _nan_mean(m: dict[str, Any]) -> None:
    m["normalisation"]["mean"][1] = float("nan")


def _nan_physics(m: dict[str, Any]) -> None:
    m["physics"]["k"] = float("nan")


@pytest.mark.parametrize("weights, meta_edit, match", [
    (_nan_weight, None, "b1a.weight has non-finite"),
    (_inf_bias, None, "out.bias has non-finite"),
    (_wrong_shape, None, r"mid.weight has shape \(64, 127\), the schema needs \(64, 128\)"),
    (None, _zero_std, "normalisation.std has zero or negative"),
    (None, _negative_std, "normalisation.std has zero or negative"),
    (None, _nan_mean, "normalisation.mean has non-finite"),
    (None, _nan_physics, "physics.k"),
])
def test_degenerate_artifact_is_refused_in_one_line(tmp_path: Path, pinn_fit: FitResult,
                                                    weights: Any, meta_edit: Any,
                                                    match: str) -> None:
    from tecctl.surrogate.infer import load_predictor

    out = save_model(pinn_fit, tmp_path / "m")
    if weights is not None:
        rewrite_weights(out, weights)
    if meta_edit is not None:
        edit_meta(out, meta_edit)
    for load in (load_model, load_predictor):
        with pytest.raises(ConfigError, match=match) as exc:
            load(out)
        assert "\n" not in str(exc.value) and str(exc.value).startswith(str(out))


def test_degenerate_closed_form_artifact_is_refused(tmp_path: Path, dataset: Any) -> None:
    from tecctl.surrogate.efficient import fit_efficient, load_efficient, save_efficient

    res = fit_efficient(dataset, "arxk", "30%", seed=0)
    cases = [
        (lambda a: a["kernel.alpha"].__setitem__(0, np.nan), None, "kernel.alpha has non-finite"),
        (lambda a: a.update({"kernel.centers": np.ascontiguousarray(a["kernel.centers"][:, :5])}),
         None, "kernel.centers has shape"),
        (None, lambda m: m["base"]["std"].__setitem__(1, 0.0), "base.std has zero"),
        (None, lambda m: m["kernel"]["std"].__setitem__(0, 0.0), "kernel.std has zero"),
        (None, lambda m: m["kernel"].update(length_scale=0.0), "length_scale"),
    ]
    for weights, meta_edit, match in cases:
        out = save_efficient(res, tmp_path / "m", force=True)
        if weights is not None:
            rewrite_weights(out, weights)
        if meta_edit is not None:
            edit_meta(out, meta_edit)
        with pytest.raises(ConfigError, match=match) as exc:
            load_efficient(out)
        assert "\n" not in str(exc.value)


def test_schema_describes_the_torch_net() -> None:
    from tecctl.surrogate.schema import NET

    for d_in in (7, 12):
        net = Surrogate(d_in).net
        assert {k: tuple(v.shape) for k, v in net.state_dict().items()} == NET.shapes(d_in)
        assert NET.parameters(d_in) == count_parameters(net)
    assert NET.hidden == [128, 128, 128, 64]


@pytest.mark.parametrize("variant", ["pinn", "physfeat", "nn"])
def test_numpy_inference_equals_torch(tmp_path: Path, dataset: Any, variant: str,
                                      monkeypatch: pytest.MonkeyPatch) -> None:
    res = fit_surrogate(dataset, variant, "50%", seed=1, config=TrainConfig(max_epochs=2))
    out = save_model(res, tmp_path / variant)
    idx = np.arange(min(dataset.n, 400))
    x = dataset.features(res.features, idx)
    ref_pred, ref_g = predict(res.model, res.normaliser, x, dataset.cols["T"][idx],
                              dataset.cols["u"][idx])
    real_import = builtins.__import__

    def no_torch(name: str, *a: Any, **k: Any) -> Any:
        if name == "torch" or name.startswith("torch."):
            raise ImportError("torch is not allowed on the numpy path")
        return real_import(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_torch)
    s = NumpySurrogate.load(out)
    pred, g = s.predict({k: v[idx] for k, v in dataset.cols.items()})
    scale = max(1.0, float(np.abs(ref_pred).max()))
    np.testing.assert_allclose(pred, ref_pred, atol=2e-6 * scale)
    np.testing.assert_allclose(g, ref_g, atol=2e-6 * scale)
    # vectorised over candidate currents with scalar history (the control loop's use)
    u = np.linspace(-1.5, 1.5, 7)
    batch = s.dtdt(t=1.0, T=25.0, u=u, T_lag1=25.0, u_lag1=0.0, T_lag2=25.0, u_lag2=0.0)
    single = [s.dtdt(1.0, 25.0, float(v), 25.0, 0.0, 25.0, 0.0) for v in u]
    np.testing.assert_allclose(batch, np.ravel(single), rtol=1e-12)
    # the control loop's float32 grid path agrees with the float64 one
    grid = s.dtdt_grid(np.linspace(-1.5, 1.5, 33), 12.0, 26.1, 25.9, 0.3, 25.6, 0.2)
    ref = s.dtdt(t=12.0, T=26.1, u=np.linspace(-1.5, 1.5, 33), T_lag1=25.9, u_lag1=0.3,
                 T_lag2=25.6, u_lag2=0.2)
    np.testing.assert_allclose(grid, ref, atol=1e-5 * scale)


# ---- the CLI -----------------------------------------------------------------------------------

def assert_clean_error(result: Result, code: int = 2) -> None:
    assert result.exit_code == code, result.output
    text = result.stderr.strip()  # one message (rich may wrap it at the terminal width)
    assert text.startswith("error: ") and text.count("error:") == 1, result.stderr
    assert "Traceback" not in result.output


def test_fit_cli_json_and_artifact(runner: CliRunner, sweep: Path, tmp_path: Path) -> None:
    out = tmp_path / "models" / "SN0001"
    res = runner.invoke(app, ["fit", str(sweep), "--budget", "50%", "--model", "pinn", "--out",
                              str(out), "--seed", "2", "--max-epochs", "3", "--threads", "1",
                              "--json", "--plots", str(tmp_path / "plots")])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    m = summary["models"]["pinn"]
    assert m["parameters"] == 76_033 and m["budget"]["n"] > 0
    for key in ("mse", "rmse_ks", "mae_ks", "r2", "mean_abs_correction_ks", "physics_r2",
                "r2_true"):
        assert np.isfinite(m["metrics"][key])
    assert load_model(out).meta["module"] == "SN0001"
    assert sorted(p.name for p in (tmp_path / "plots").iterdir()) == [
        "correction_pinn.png", "scatter_pinn.png"]
    # an existing --out without --force
    again = runner.invoke(app, ["fit", str(sweep), "--budget", "50%", "--out", str(out),
                                "--max-epochs", "1"])
    assert_clean_error(again)
    assert "--force" in again.stderr.replace("\n", " ")


def test_fit_cli_both_and_table(runner: CliRunner, sweep: Path, tmp_path: Path) -> None:
    out = tmp_path / "both"
    res = runner.invoke(app, ["fit", str(sweep), "--budget", "100", "--model", "both", "--out",
                              str(out), "--max-epochs", "2", "--threads", "1"])
    assert res.exit_code == 0, res.output
    assert "R²" in res.stdout and "phys R²" in res.stdout and "0." in res.stdout
    found = find_models(out)
    assert set(found) == {"pinn", "nn"}
    assert load_model(found["nn"]).meta["architecture"]["parameters"] == 75_393


def test_fit_cli_bad_input(runner: CliRunner, sweep: Path, tmp_path: Path) -> None:
    out = str(tmp_path / "m")
    assert_clean_error(runner.invoke(app, ["fit", str(sweep), "--budget", "5", "--out", out]))
    assert not (tmp_path / "m").exists()
    assert_clean_error(runner.invoke(app, ["fit", str(sweep), "--budget", "lots", "--out", out]))
    assert_clean_error(runner.invoke(app, ["fit", str(sweep), "--model", "gru", "--out", out]))
    assert_clean_error(runner.invoke(app, ["fit", str(tmp_path / "nope"), "--out", out]))
    # an incomplete sweep
    bad = tmp_path / "incomplete"
    bad.mkdir()
    (bad / "samples.csv").write_text((sweep / "samples.csv").read_text())
    meta = json.loads((sweep / "meta.json").read_text())
    meta.update(complete=False, end_reason="interrupted (Ctrl-C)")
    (bad / "meta.json").write_text(json.dumps(meta))
    res = runner.invoke(app, ["fit", str(bad), "--out", out])
    assert_clean_error(res)
    assert "incomplete" in res.stderr
    # an invalid one (malformed csv row)
    (bad / "samples.csv").write_text("run,t_s,tc_c,i_set_a,i_meas_a\n0,0.0,25.0,x,0\n")
    meta.update(complete=True)
    (bad / "meta.json").write_text(json.dumps(meta))
    assert_clean_error(runner.invoke(app, ["fit", str(bad), "--out", out]))
