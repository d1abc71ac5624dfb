"""Excitation profiles: the built-ins, the calibration recipe, overrides and bad input."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from tecctl.errors import ConfigError
from tecctl.profiles import (
    WAVEFORMS,
    Profile,
    build_profile,
    builtin_profile_files,
    list_profiles,
    load_profile,
)

BUILTINS = sorted(builtin_profile_files())


def test_the_paper_families_and_more_are_built_in() -> None:
    assert {"step", "sine", "ramp", "telegraph", "chirp", "random_walk", "prbs", "multisine",
            "calibration"} <= set(BUILTINS)


def build(name: str, max_current: float = 1.5) -> Profile:
    """A built-in profile; a designed one (``line``) from a probe of a simulated module."""
    from tecctl.design import design_profile, is_designed, run_probe

    doc = tomllib.loads(builtin_profile_files()[name].read_text())
    if not is_designed(doc):
        return load_profile(name, max_current=max_current)
    from tecctl_drivers.sim import SimDriver

    with SimDriver(preset="paper", module="SN0001") as drv:
        return design_profile(doc, name, run_probe(drv, max_current), max_current)[0]


@pytest.mark.parametrize("name", BUILTINS)
def test_builtin_profile_builds_within_limits(name: str) -> None:
    doc = tomllib.loads(builtin_profile_files()[name].read_text())
    prof = build(name)
    assert prof.name == doc["name"] == name
    assert prof.description
    assert prof.sample_period == doc.get("sample_period", 0.1)
    assert prof.runs
    for run in prof.runs:
        assert run.kind in WAVEFORMS
        assert run.current.ndim == 1 and len(run.current) >= 2
        assert np.all(np.isfinite(run.current))
        assert np.max(np.abs(run.current)) <= 1.5
        assert len(run.current) * prof.sample_period == pytest.approx(run.duration)
        assert np.ptp(run.current) > 0  # every run actually excites


@pytest.mark.parametrize("name", BUILTINS)
def test_builtin_profile_is_reproducible(name: str) -> None:
    a, b = build(name), build(name)
    for ra, rb in zip(a.runs, b.runs, strict=True):
        np.testing.assert_array_equal(ra.current, rb.current)


def test_list_profiles_describes_every_builtin() -> None:
    rows = dict(list_profiles())
    assert sorted(rows) == BUILTINS
    assert all(rows.values())


# ---------------------------------------------------------------------------- calibration recipe
def test_calibration_follows_the_paper_recipe() -> None:
    prof = load_profile("calibration")
    assert prof.sample_period == pytest.approx(0.1)
    assert len(prof.runs) == 80
    assert all(30.0 <= r.duration <= 120.0 for r in prof.runs)
    assert all(r.initial_tc is not None and 15.0 <= r.initial_tc <= 40.0 for r in prof.runs)
    n = sum(len(r.current) for r in prof.runs)
    assert 58_000 <= n <= 62_000
    assert prof.duration == pytest.approx(n * 0.1)
    assert {r.kind for r in prof.runs} == {"step", "sine", "ramp", "telegraph", "chirp",
                                           "random_walk"}
    peak = max(float(np.max(np.abs(r.current))) for r in prof.runs)
    assert 1.0 < peak <= 1.5  # it uses the range
    # the draws are spread, not clustered
    durations = np.array([r.duration for r in prof.runs])
    tc0 = np.array([r.initial_tc for r in prof.runs], dtype=float)
    assert durations.min() < 45 and durations.max() > 105
    assert tc0.min() < 18 and tc0.max() > 37


def test_run_info_is_json_ready() -> None:
    import json

    prof = load_profile("calibration")
    info = prof.runs[0].info()
    assert json.loads(json.dumps(info)) == info
    assert info["kind"] == prof.runs[0].kind and info["initial_tc_c"] == prof.runs[0].initial_tc


# ------------------------------------------------------------------------------------ overrides
def test_seed_override() -> None:
    a = load_profile("calibration", seed=1)
    b = load_profile("calibration", seed=1)
    c = load_profile("calibration")
    assert a.seed == 1 and c.seed == 2026
    assert [r.duration for r in a.runs] == [r.duration for r in b.runs]
    assert [r.duration for r in a.runs] != [r.duration for r in c.runs]
    np.testing.assert_array_equal(a.runs[3].current, b.runs[3].current)


@pytest.mark.parametrize("cap", [5.0, 30.0, 100.0, 333.3, 1000.0])
def test_duration_override_truncates(cap: float) -> None:
    full = load_profile("calibration")
    prof = load_profile("calibration", duration=cap)
    assert prof.duration == pytest.approx(cap, abs=0.2)
    assert 1 <= len(prof.runs) < len(full.runs)
    # whole runs before the cap are untouched; only the last one is shortened
    for short, long in zip(prof.runs[:-1], full.runs, strict=False):
        np.testing.assert_array_equal(short.current, long.current)
    assert prof.runs[-1].duration <= full.runs[len(prof.runs) - 1].duration


def test_duration_override_longer_than_the_profile() -> None:
    prof = load_profile("step", duration=1e6)
    assert prof.duration == pytest.approx(60.0)


def test_duration_override_at_a_run_boundary() -> None:
    """A cap that falls a hair past a run's end must not leave a sliver of a run."""
    full = load_profile("calibration")
    two = full.runs[0].duration + full.runs[1].duration
    for cap in (two, two + 0.01, two + 0.1):
        prof = load_profile("calibration", duration=cap)
        assert prof.duration == pytest.approx(cap, abs=0.2)
        assert all(len(r.current) >= 2 for r in prof.runs)


def test_max_current_clips_every_waveform() -> None:
    for name in BUILTINS:
        prof = build(name, max_current=0.25)
        assert max(float(np.max(np.abs(r.current))) for r in prof.runs) <= 0.25


# ------------------------------------------------------------------------------------ waveforms
def _one(kind: str, duration: float = 60.0, period: float = 0.1, seed: int = 0,
         **params: object) -> np.ndarray:
    doc = {"name": "t", "sample_period": period, "seed": seed,
           "runs": [{"kind": kind, "duration": duration, **params}]}
    return build_profile(doc, "test.toml").runs[0].current


def test_step_waveform() -> None:
    x = _one("step", duration=10.0, amplitude=0.5, at=2.0, offset=-0.1)
    assert np.all(x[:20] == pytest.approx(-0.1)) and np.all(x[20:] == pytest.approx(0.4))
    levels = _one("step", duration=4.0, levels=[0.1, -0.2, 0.3, 0.0])
    np.testing.assert_allclose(levels[::10], [0.1, -0.2, 0.3, 0.0])


def test_sine_ramp_and_chirp_amplitudes() -> None:
    s = _one("sine", duration=100.0, amplitude=0.8, frequency=0.1)
    assert np.max(s) == pytest.approx(0.8, abs=1e-3) and np.min(s) == pytest.approx(-0.8, abs=1e-3)
    r = _one("ramp", duration=10.0, start=-1.0, stop=0.5)
    assert r[0] == -1.0 and r[-1] == 0.5 and np.all(np.diff(r) > 0)
    c = _one("chirp", duration=60.0, amplitude=0.7, f0=0.01, f1=1.0)
    assert np.max(np.abs(c)) <= 0.7 + 1e-12 and np.max(np.abs(c)) > 0.69


def test_telegraph_and_random_walk_stay_bounded() -> None:
    t = _one("telegraph", duration=120.0, amplitude=0.6, dwell=2.0, seed=3)
    assert set(np.round(t, 9)) == {0.6, -0.6}
    w = _one("random_walk", duration=300.0, amplitude=0.4, sigma=0.5, seed=4)
    assert np.max(np.abs(w)) <= 0.4 and np.ptp(w) > 0.4


def test_prbs_is_maximum_length() -> None:
    x = _one("prbs", duration=254.0, period=1.0, amplitude=1.0, bit_period=1.0, order=7, seed=9)
    assert set(x) == {1.0, -1.0}
    np.testing.assert_array_equal(x[:127], x[127:254])  # period 2^7 − 1
    assert sum(x[:127] > 0) == 64  # an m-sequence has one more 1 than 0
    with pytest.raises(ConfigError, match=r"order must be 2\.\.16"):
        _one("prbs", order=40)


def test_multisine_peak_is_the_amplitude() -> None:
    x = _one("multisine", duration=100.0, amplitude=0.9)
    assert np.max(np.abs(x)) == pytest.approx(0.9)


# ------------------------------------------------------------------------------------ bad input
def test_unknown_profile_lists_the_builtins() -> None:
    with pytest.raises(ConfigError, match="unknown profile 'nope'; built-in: calibration"):
        load_profile("nope")


def test_missing_profile_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        load_profile(str(tmp_path / "absent.toml"))


def test_malformed_toml_is_a_config_error(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "bad"\n[[runs]\nkind = "sine"\n')
    with pytest.raises(ConfigError, match="malformed TOML"):
        load_profile(str(bad))


def test_a_copied_and_edited_profile_loads(tmp_path: Path) -> None:
    text = builtin_profile_files()["sine"].read_text().replace("amplitude = 0.8", "amplitude = 0.3")
    f = tmp_path / "mine.toml"
    f.write_text(text)
    prof = load_profile(str(f))
    assert np.max(np.abs(prof.runs[0].current)) == pytest.approx(0.3, abs=1e-3)
    assert prof.source == str(f)


@pytest.mark.parametrize(("doc", "match"), [
    ({"runs": [{"kind": "square", "duration": 10}]}, "unknown waveform 'square'"),
    ({"runs": [{"duration": 10}]}, "unknown waveform None"),
    ({"generate": {"runs": 2, "families": ["sine", "sawtooth"]}}, "unknown waveform 'sawtooth'"),
    ({"runs": [{"kind": "sine"}]}, "numeric duration"),
    ({"runs": [{"kind": "sine", "duration": "long"}]}, "numeric duration"),
    ({"runs": [{"kind": "sine", "duration": 0.1}]}, "shorter than two samples"),
    ({"runs": [{"kind": "sine", "duration": 10, "amplitude": "big"}]}, "must be a number"),
    ({"runs": [{"kind": "sine", "duration": 10, "amplitude": True}]}, "must be a number"),
    ({"runs": []}, "no runs"),
    ({"name": "x"}, r"needs \[\[runs\]\] or a \[generate\] table"),
    ({"sample_period": 0.0, "runs": [{"kind": "sine", "duration": 10}]}, "sample_period"),
    ({"generate": {"duration": [30]}}, r"bad \[generate\] table"),
    ({"generate": {"amplitude": "big"}}, r"bad \[generate\] table"),
])
def test_bad_documents_are_config_errors(doc: dict[str, object], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        build_profile(doc, "bad.toml")


def test_duration_override_below_two_samples_is_refused() -> None:
    with pytest.raises(ConfigError, match="shorter than two samples"):
        load_profile("step", duration=0.1)
