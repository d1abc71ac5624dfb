"""The data-efficient surrogates (tecctl.surrogate.efficient): fit, artifact, numpy inference,
the controller interface, the `tecctl fit` default, and a tiny-budget comparison with the NN."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from tecctl.cli import app
from tecctl.errors import ConfigError
from tecctl.log import load_log
from tecctl.surrogate.efficient import (
    DEFAULT_VARIANT,
    EFFICIENT_VARIANTS,
    EfficientModel,
    fit_efficient,
    load_efficient,
    save_efficient,
)
from tecctl.surrogate.features import build_dataset
from tecctl.surrogate.infer import load_predictor


@pytest.fixture(scope="module")
def sweep(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("effsweep") / "SN0001"
    res = CliRunner().invoke(app, ["excite", "--profile", "calibration", "--module", "SN0001",
                                   "--duration", "300", "--out", str(out), "--json"])
    assert res.exit_code == 0, res.output
    return out


@pytest.fixture(scope="module")
def dataset(sweep: Path) -> Any:
    return build_dataset(load_log(sweep))


@pytest.mark.parametrize("variant", EFFICIENT_VARIANTS)
def test_fit_save_reload_numpy_equals_training(tmp_path: Path, dataset: Any, variant: str) -> None:
    res = fit_efficient(dataset, variant, "50%", seed=1)
    assert res.metrics["r2"] > 0.99 and np.isfinite(res.metrics["mse"])
    assert res.budget["n_monitor"] == 0 and len(res.budget_idx) == res.budget["n"]
    assert not set(res.budget_idx) & set(res.val_idx)
    out = tmp_path / variant
    save_efficient(res, out)
    assert sorted(p.name for p in out.iterdir()) == ["meta.json", "model.safetensors"]
    meta = json.loads((out / "meta.json").read_text())
    assert meta["variant"] == variant and meta["target_stencil"] == "central"
    model = load_predictor(out)
    assert isinstance(model, EfficientModel) and model.variant == variant
    # the loaded predictor against an evaluation of the saved files written here from the
    # method's formulas (not through EfficientModel / base_matrix / the kernel helpers)
    cols = {k: v[res.val_idx] for k, v in dataset.cols.items()}
    expected = independent_prediction(out, cols)
    scale = float(np.abs(expected).max())
    np.testing.assert_allclose(model.predict(cols)[0], expected, rtol=0, atol=1e-10 * scale)
    rows = np.stack([dataset.cols[k][res.val_idx] for k in
                     ("t", "T", "u", "T_lag1", "u_lag1", "T_lag2", "u_lag2")], axis=-1)
    np.testing.assert_allclose(model.predict_raw(rows), expected, rtol=0, atol=1e-10 * scale)
    np.testing.assert_allclose(res.train_pred, expected, rtol=0, atol=1e-10 * scale)


def hand_regressors(c: dict[str, np.ndarray], ta: float) -> dict[str, np.ndarray]:
    """Every regressor the arx / ridge bases may use, written out from the module docstring."""
    d0, d1, d2 = c["T"] - ta, c["T_lag1"] - ta, c["T_lag2"] - ta
    u0, u1, u2 = c["u"], c["u_lag1"], c["u_lag2"]
    return {"1": np.ones_like(d0), "dT": d0, "dT_lag1": d1, "dT_lag2": d2, "u": u0,
            "u_lag1": u1, "u_lag2": u2, "u2": u0**2, "u2_lag1": u1**2, "u2_lag2": u2**2,
            "u_dT": u0 * d0, "u_dT_lag1": u1 * d1, "u_dT_lag2": u2 * d2, "dT_sq": d0**2}


def independent_prediction(model_dir: Path, cols: dict[str, np.ndarray]) -> np.ndarray:
    """dT/dt of a saved arx / ridge / arxk directory, evaluated from its meta.json and
    safetensors by hand: w · (φ − μ)/σ + Σ_j α_j exp(−|z − c_j|² / 2ℓ²)."""
    from safetensors.numpy import load_file

    meta = json.loads((model_dir / "meta.json").read_text())
    arrays = load_file(str(model_dir / "model.safetensors"))
    phi = hand_regressors(cols, meta["t_amb"])
    base = meta["base"]
    pred = np.zeros_like(phi["1"])
    for j, name in enumerate(base["regressors"]):
        pred = pred + arrays["base.coef"][j] * (phi[name] - base["mean"][j]) / base["std"][j]
    k = meta["kernel"]
    if k is not None:
        z = np.column_stack([(cols[name] - k["mean"][j]) / k["std"][j]
                             for j, name in enumerate(k["inputs"])])
        two_l2 = 2.0 * k["length_scale"] ** 2
        for centre, alpha in zip(arrays["kernel.centers"], arrays["kernel.alpha"], strict=True):
            pred = pred + alpha * np.exp(-np.sum((z - centre) ** 2, axis=1) / two_l2)
    return pred


@pytest.mark.parametrize("variant", EFFICIENT_VARIANTS)
def test_fit_solves_its_normal_equations_on_the_budget(dataset: Any, variant: str) -> None:
    """The fitted base is the ridge estimate of its budget rows at the λ it reports: the
    centred normal equations (AᵀA + λn·I) w = Aᵀ(y − ȳ), solved here directly (not by SVD);
    for arxk the kernel weights solve (KnmᵀKnm + λ Kmm) α = Knmᵀ r on the base's residual."""
    res = fit_efficient(dataset, variant, "30%", seed=2)
    mdl, b = res.model, res.budget_idx
    cols = {k: v[b] for k, v in dataset.cols.items()}
    y = dataset.y[b]
    phi = hand_regressors(cols, mdl.t_amb)
    a = (np.column_stack([phi[n] for n in mdl.base_names]) - mdl.base_mean) / mdl.base_std
    ac = a[:, 1:] - a[:, 1:].mean(axis=0)
    lam_n = mdl.meta["base_fit"]["lambda_rel"] * len(y)
    w = np.linalg.solve(ac.T @ ac + lam_n * np.eye(ac.shape[1]), ac.T @ (y - y.mean()))
    intercept = y.mean() - a[:, 1:].mean(axis=0) @ w
    np.testing.assert_allclose(mdl.coef, np.concatenate([[intercept], w]), rtol=1e-6,
                               atol=1e-9 * float(np.abs(w).max()))
    if mdl.kernel is not None:
        kern = mdl.kernel
        z = np.column_stack([(cols[n] - kern["mean"][j]) / kern["std"][j]
                             for j, n in enumerate(("T", "T_lag1", "T_lag2", "u", "u_lag1",
                                                    "u_lag2"))])
        centres = kern["centers"]
        d2 = ((z[:, None, :] - centres[None, :, :]) ** 2).sum(axis=-1)
        knm = np.exp(-d2 / (2.0 * kern["length_scale"] ** 2))
        c2 = ((centres[:, None, :] - centres[None, :, :]) ** 2).sum(axis=-1)
        kmm = np.exp(-c2 / (2.0 * kern["length_scale"] ** 2)) + 1e-8 * np.eye(len(centres))
        resid = y - a @ mdl.coef
        rhs = knm.T @ resid
        lhs = (knm.T @ knm + kern["lam"] * kmm) @ kern["alpha"]
        assert np.linalg.norm(lhs - rhs) <= 1e-6 * np.linalg.norm(rhs)
    # and it generalises: the held-out rows are predicted far better than by their mean
    assert res.metrics["r2"] > 0.99


def test_safetensors_bytes_do_not_depend_on_the_process(tmp_path: Path) -> None:
    """The library orders its header metadata by a per-process hash; the artifact's writer
    must not (the same fit gives the same file on any worker)."""
    import subprocess
    import sys

    code = ("import sys, numpy as np; from tecctl.surrogate.files import safetensors_bytes; "
            "a = {'base.coef': np.arange(8.0), 'kernel.alpha': np.ones(3)}; "
            "sys.stdout.buffer.write(safetensors_bytes(a, {'format': 'f', 'variant': 'arxk'}))")
    outs = {subprocess.run([sys.executable, "-c", code], capture_output=True, check=True,
                           timeout=60).stdout for _ in range(8)}
    assert len(outs) == 1
    from safetensors.numpy import load

    np.testing.assert_array_equal(load(outs.pop())["base.coef"], np.arange(8.0))


def test_controller_interface(tmp_path: Path, dataset: Any) -> None:
    from tecctl.control.hybrid import SurrogateRateModel

    res = fit_efficient(dataset, "arxk", "40%", seed=0)
    save_efficient(res, tmp_path / "m")
    p = load_predictor(tmp_path / "m")
    assert p.lag_s == 0.5 and p.u_mode == "mean" and p.meta["variant"] == "arxk"
    u = np.linspace(-1.5, 1.5, 7)
    y = p.dtdt(t=3.0, T=26.0, u=u, T_lag1=25.9, u_lag1=0.2, T_lag2=25.8, u_lag2=0.1)
    assert y.shape == (7,)
    one = [float(p.dtdt(t=3.0, T=26.0, u=v, T_lag1=25.9, u_lag1=0.2, T_lag2=25.8, u_lag2=0.1))
           for v in u]
    np.testing.assert_allclose(y, one, atol=1e-12)
    adapter = SurrogateRateModel(p)
    assert adapter.central and adapter.mean_u and adapter.variant == "arxk"
    with pytest.raises(ConfigError):
        p.dtdt(t=0.0, T=25.0, u=0.0)


def test_corrupt_artifact_is_rejected(tmp_path: Path, dataset: Any) -> None:
    out = tmp_path / "m"
    save_efficient(fit_efficient(dataset, "arxk", "30%", seed=0), out)
    meta = json.loads((out / "meta.json").read_text())
    meta["base"]["regressors"] = meta["base"]["regressors"][:-1]
    (out / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ConfigError, match="regressors"):
        load_efficient(out)
    save_efficient(fit_efficient(dataset, "arxk", "30%", seed=0), out, force=True)
    raw = bytearray((out / "model.safetensors").read_bytes())
    raw[-1] ^= 0xFF
    (out / "model.safetensors").write_bytes(bytes(raw))
    with pytest.raises(ConfigError, match="checksum"):
        load_efficient(out)


def test_fit_default_is_arxk(sweep: Path, tmp_path: Path) -> None:
    assert DEFAULT_VARIANT == "arxk"
    out = tmp_path / "model"
    res = CliRunner().invoke(app, ["fit", str(sweep), "--budget", "20%", "--out", str(out),
                                   "--no-greybox", "--json", "--plots", str(tmp_path / "plots")])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert list(summary["models"]) == ["arxk"]
    m = summary["models"]["arxk"]["metrics"]
    for key in ("mse", "rmse_ks", "mae_ks", "r2", "mean_abs_correction_ks", "physics_r2"):
        assert np.isfinite(m[key])
    assert load_predictor(out).variant == "arxk"
    assert sorted(p.name for p in (tmp_path / "plots").iterdir()) == [
        "correction_arxk.png", "scatter_arxk.png"]
    bad = CliRunner().invoke(app, ["fit", str(sweep), "--out", str(tmp_path / "x"), "--no-lags",
                                   "--no-greybox"])
    assert bad.exit_code != 0 and "lag" in bad.stderr


def test_beats_the_nn_at_a_tiny_budget(dataset: Any) -> None:
    from tecctl.surrogate.train import fit_surrogate

    for seed in (0, 1):
        ours = fit_efficient(dataset, "arxk", "60", seed=seed)
        nn = fit_surrogate(dataset, "nn", "60", seed=seed, threads=1)
        assert ours.metrics["mse"] < 0.5 * nn.metrics["mse"], (ours.metrics, nn.metrics)
        assert ours.metrics["r2"] > 0.99
