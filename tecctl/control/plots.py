"""Figures as the paper's Figs. 5-7: temperature, tracking error, control signal, and a zoom of the
steady-state error inside the ±10 mK band. matplotlib (Agg) is imported only when plotting."""

from __future__ import annotations

from pathlib import Path

from tecctl.control.loop import LoopResult


def plot_runs(runs: dict[str, LoopResult], title: str, path: str | Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(12, 7.5), constrained_layout=True)
    (a_t, a_e), (a_u, a_z) = axes
    first = next(iter(runs.values()))
    a_t.plot(first.t, first.setpoint, "k--", lw=1, label="setpoint")
    for name, r in runs.items():
        tc = r.tc_true if r.tc_true is not None else r.tc_meas
        e_mk = 1e3 * (tc - r.setpoint)
        a_t.plot(r.t, tc, lw=1.2, label=name)
        a_e.plot(r.t, e_mk, lw=1)
        a_u.plot(r.t, r.current, lw=1, label=name)
        a_z.plot(r.t, e_mk, lw=0.8)
    a_t.set(title="(a) cold-side temperature", xlabel="t (s)", ylabel="T_c (°C)")
    a_e.set(title="(b) tracking error", xlabel="t (s)", ylabel="e (mK)")
    a_e.set_yscale("symlog", linthresh=10.0)
    a_u.set(title="(c) TEC current", xlabel="t (s)", ylabel="I (A)")
    a_z.axhspan(-10, 10, color="g", alpha=0.08, label="±10 mK DWDM budget")
    a_z.set(title="(d) steady-state error (zoom)", xlabel="t (s)", ylabel="e (mK)", ylim=(-25, 25))
    a_t.legend(fontsize=8)
    a_z.legend(fontsize=8, loc="upper right")
    for a in axes.flat:
        a.grid(alpha=0.3)
    fig.suptitle(title)
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
