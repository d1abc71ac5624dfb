"""Bounds: the noise floor agrees with its analytic RMS; the segment grid."""

from __future__ import annotations

import pytest

from tecctl.control.bounds import Grid, noise_floor


def test_noise_floor_matches_analytic() -> None:
    nf = noise_floor(1.0, duration_s=300.0)
    assert nf["rms_mk"] == pytest.approx(nf["analytic_rms_mk"], rel=0.1)
    assert nf["stability_pp_mk"] > nf["rms_mk"]
    assert noise_floor(2.0, duration_s=100.0)["rms_mk"] > nf["rms_mk"]


def test_grid_covers_horizon() -> None:
    g = Grid.make(0.01, 2.0, 4.0, 30.0)
    assert g.edges[0] == 0 and g.n_steps == g.edges[-1]
    assert g.expand(g.edges[:-1].astype(float)).shape == (g.n_steps,)
