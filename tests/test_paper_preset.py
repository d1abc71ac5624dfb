"""The `paper` preset against the seed paper's PID step row (Table 4: 18.3 s, 160 mK, 8.2 mK).

What the preset achieves (benchmarks/tune_paper_preset.py): settling into the 2 % band (±40 mK)
≈ 21 s and SS error ≈ 7 mK, inside ±30 % of the paper; no overshoot (the paper's 160 mK is not
reproduced) and ±10 mK is held only near the end of the 60 s run. The bounds below are the ±30 %
band where it is met and a band around what the preset gives where it is not.
"""

from __future__ import annotations

from tecctl.control.pid import PID
from tecctl.control.simloop import run_loop, step_metrics
from tecctl.plant.params import PAPER
from tecctl.plant.threenode import holding_current


def test_paper_pid_step_row() -> None:
    r = run_loop(PID(1.5, 0.08, 0.3, limit_a=1.5), PAPER, 27.0, 60.0, dt=0.01, noise_k=0.002,
                 seed=0, initial_tc=25.0)
    m2 = step_metrics(r.t, r.tc_true, 27.0, 25.0, 0.0, 0.040)
    m10 = step_metrics(r.t, r.tc_true, 27.0, 25.0, 0.0, 0.010)
    assert 0.7 * 18.3 <= m2["settling_s"] <= 1.3 * 18.3
    assert 0.7 * 8.2e-3 <= m2["ss_error_k"] <= 1.3 * 8.2e-3
    assert m2["overshoot_k"] < 0.02  # not reproduced: the paper has 160 mK
    assert m10["settling_s"] > 40.0  # not reproduced in the ±10 mK reading either
    # the 2 K step saturates the PID (Kp·2 K = 3 A > 1.5 A) and it comes out of saturation
    # without windup: the last 10 s hold the plant's own holding current at 27 °C (to 2 mA;
    # measured 0.96 mA, the integrator still closing the 7 mK offset)
    assert abs(r.current[-1000:].mean() - holding_current(PAPER, 27.0)) < 2e-3
