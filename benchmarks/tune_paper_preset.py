"""Tune the ``paper`` plant preset so the paper's fixed PID reproduces its step row (Table 4).

Target (Yin & Sun 2026, Table 4, "Step / PID"): settling 18.3 s, overshoot 160 mK, steady-state
error 8.2 mK, for a 2 K step 25 -> 27 °C under Kp 1.5 A/K, Ki 0.08 A/(K·s), Kd 0.3 A·s/K,
±1.5 A, 100 Hz, 2 mK sensor noise.

Scenario and figures (the paper defines neither; these are tecctl's definitions):

- the plant starts in the steady state holding 25 °C, the PID's integrator at that holding
  current (bumpless start); the setpoint is 27 °C from t = 0; the run lasts 60 s (Fig. 5);
- figures are computed on the *true* cold-side temperature (the 2 mK noise on the measurement
  would otherwise make a ±10 mK band a noise statistic);
- settling: time after the step until |error| stays within the band to the end of the run, for
  two bands: ±10 mK (the DWDM budget) and 2 % of the step (±40 mK);
- overshoot: largest excursion above 27 °C; steady-state error: mean |error| over the last 10 s.

``python benchmarks/tune_paper_preset.py`` prints the figures of the committed preset (the scalar
closed loop of :mod:`tecctl.control.simloop`, the same one the test runs). ``--search N`` first
runs a vectorised random search over N candidate plants per batch (a few seconds per 500) around
the given centre and prints the best ones; it is how the preset was found.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np

from tecctl.control.pid import PID
from tecctl.control.simloop import run_loop, step_metrics
from tecctl.plant.params import PAPER, PlantParams
from tecctl.plant.threenode import holding_current, make_rhs, make_stepper, time_constants

TARGET = {"settling_s": 18.3, "overshoot_k": 0.160, "ss_error_k": 0.0082}
T0, T1, DURATION, DT = 25.0, 27.0, 60.0, 0.01
FIELDS = ("c_c", "c_m", "c_h", "g_cm", "g_mh", "g_ch", "g_ha", "g_ca")


def paper_pid(**kw: Any) -> PID:
    return PID(1.5, 0.08, 0.3, limit_a=1.5, **kw)


def figures(p: PlantParams, seed: int = 0, **pid_kw: Any) -> dict[str, float]:
    """Step figures of the paper PID on plant ``p`` (scalar loop)."""
    r = run_loop(paper_pid(**pid_kw), p, T1, DURATION, dt=DT, noise_k=0.002, seed=seed,
                 initial_tc=T0)
    m10 = step_metrics(r.t, r.tc_true, T1, T0, 0.0, 0.010)
    m2 = step_metrics(r.t, r.tc_true, T1, T0, 0.0, 0.02 * abs(T1 - T0))
    meas = step_metrics(r.t, r.tc_meas, T1, T0, 0.0, 0.010)
    return {"settling_10mk_s": m10["settling_s"], "settling_2pct_s": m2["settling_s"],
            "overshoot_mk": 1e3 * m10["overshoot_k"], "ss_error_mk": 1e3 * m10["ss_error_k"],
            "ss_error_meas_mk": 1e3 * meas["ss_error_k"],
            "i_hold_25": holding_current(p, T0), "i_final": float(np.mean(r.current[-1000:]))}


# -- vectorised search ------------------------------------------------------------------------
def stack(base: PlantParams, cand: dict[str, np.ndarray]) -> PlantParams:
    n = len(next(iter(cand.values())))
    d: dict[str, Any] = {k: np.full(n, float(v)) for k, v in base.to_dict().items()
                         if k != "junction"}
    d.update({k: np.asarray(v, dtype=float) for k, v in cand.items()})
    return PlantParams(**d, junction=base.junction)


def holding_states(ps: PlantParams, tc: float) -> tuple[np.ndarray, ...]:
    """Vectorised Newton: (tm, th, current) holding the cold node at ``tc`` for every candidate."""
    rhs = make_rhs(ps)
    n = np.asarray(ps.c_c).size
    caps = np.stack([ps.c_c, ps.c_m, ps.c_h], axis=1)

    def f(x: np.ndarray) -> np.ndarray:
        d = rhs(np.full(n, tc), x[:, 0], x[:, 1], x[:, 2], ps.q_laser, ps.t_amb)
        return np.stack(d, axis=1) * caps

    x = np.stack([np.full(n, tc), np.full(n, float(np.mean(ps.t_amb))), np.zeros(n)], axis=1)
    for _ in range(40):
        fx = f(x)
        if np.max(np.abs(fx)) < 1e-10:
            break
        jac = np.empty((n, 3, 3))
        for k in range(3):
            dx = np.zeros(3)
            dx[k] = 1e-6
            jac[:, :, k] = (f(x + dx) - fx) / 1e-6
        x = x + np.clip(np.linalg.solve(jac, -fx[:, :, None])[:, :, 0], -20, 20)
    return x[:, 0], x[:, 1], x[:, 2]


def batch_time_constants(ps: PlantParams, tc: np.ndarray, tm: np.ndarray, th: np.ndarray,
                         i: np.ndarray) -> np.ndarray:
    rhs = make_rhs(ps)
    n = len(tc)
    x0 = np.stack([tc, tm, th], axis=1)
    jac = np.empty((n, 3, 3))
    for k in range(3):
        d = np.zeros(3)
        d[k] = 1e-5
        xp, xm = x0 + d, x0 - d
        fp = np.stack(rhs(xp[:, 0], xp[:, 1], xp[:, 2], i, ps.q_laser, ps.t_amb), axis=1)
        fm = np.stack(rhs(xm[:, 0], xm[:, 1], xm[:, 2], i, ps.q_laser, ps.t_amb), axis=1)
        jac[:, :, k] = (fp - fm) / 2e-5
    ev = np.linalg.eigvals(jac)
    return np.sort(-1.0 / ev.real, axis=1)


def batch_step(ps: PlantParams, seed: int = 0, **pid_kw: Any) -> dict[str, np.ndarray]:
    """The paper-PID step on every candidate at once (same noise sequence for all)."""
    n = np.asarray(ps.c_c).size
    tm, th, i0 = holding_states(ps, T0)
    tc = np.full(n, T0)
    step = make_stepper(ps, DT)
    pid = paper_pid(**pid_kw)
    pid.reset(i0)
    steps = round(DURATION / DT)
    noise = 0.002 * np.random.default_rng(seed).standard_normal(steps)
    err = np.empty((steps, n))
    sp = np.full(n, T1)
    for k in range(steps):
        err[k] = tc - T1
        u = np.clip(pid.update(sp, tc + noise[k], DT), -1.5, 1.5)
        tc, tm, th = step(tc, tm, th, u, ps.q_laser, ps.t_amb)
    t = np.arange(steps) * DT
    out: dict[str, np.ndarray] = {}
    for name, band in (("settling_10mk_s", 0.010), ("settling_2pct_s", 0.040)):
        outside = np.abs(err) > band
        last = steps - 1 - np.argmax(outside[::-1], axis=0)
        s = np.where(outside.any(axis=0), t[np.minimum(last + 1, steps - 1)], 0.0)
        out[name] = np.asarray(np.where(outside[-1], np.inf, s))
    out["overshoot_mk"] = 1e3 * np.maximum(0.0, err.max(axis=0))
    out["ss_error_mk"] = 1e3 * np.abs(err[t >= DURATION - 10.0 + 1e-9]).mean(axis=0)
    out["finite"] = np.asarray(np.isfinite(err).all(axis=0))
    return out


def score(m: dict[str, np.ndarray], settle_key: str, overshoot_weight: float = 1.0
          ) -> np.ndarray:
    """Worst relative deviation from the paper's row (0.3 = the ±30 % band); the overshoot's
    deviation is scaled by ``overshoot_weight`` (0 ignores it)."""
    return np.maximum.reduce([
        np.abs(m[settle_key] / TARGET["settling_s"] - 1),
        overshoot_weight * np.abs(m["overshoot_mk"] / (1e3 * TARGET["overshoot_k"]) - 1),
        np.abs(m["ss_error_mk"] / (1e3 * TARGET["ss_error_k"]) - 1)])


def search(base: PlantParams, start: dict[str, float], n: int, rounds: int, spread: float, seed: int, settle_key: str,
           max_tau: float, margin: float, overshoot_weight: float, pid_kw: dict[str, Any]
           ) -> PlantParams:
    rng = np.random.default_rng(seed)
    centre = {k: float(start.get(k, getattr(base, k))) for k in FIELDS}
    best_score = np.inf
    for r in range(rounds):
        t0 = time.time()
        cand = {k: v * np.exp(rng.uniform(-spread, spread, n)) for k, v in centre.items()}
        for k in cand:  # keep the centre itself in the batch
            cand[k][0] = centre[k]
        ps = stack(base, cand)
        tm, th, i0 = holding_states(ps, T0)
        taus = batch_time_constants(ps, np.full(n, T0), tm, th, i0)
        # safety of the calibration profile: +-1.5 A held from ambient must stay in -5..85 °C
        _, _, i_hi = holding_states(ps, 80.0)
        _, _, i_lo = holding_states(ps, 0.0)
        ok = (taus[:, 0] > 0.05) & (taus[:, -1] < max_tau) & (i_hi > 1.5) & (i_lo < -1.5)
        ok &= np.abs(i0) < 1.0
        m = batch_step(ps, **pid_kw)
        # margin: a module 10 % lighter on the cold side (the spread is ±10 %) must still settle
        # (the overshoot comes from the limit where Kd = 0.3 A·s/K with a 10 ms sample
        # destabilises a light cold node)
        light = batch_step(stack(base, {**cand, "c_c": (1 - margin) * cand["c_c"]}), **pid_kw)
        ok &= light["finite"] & (light["settling_2pct_s"] < 0.8 * DURATION)
        ok &= light["overshoot_mk"] < 2.0 * m["overshoot_mk"] + 20.0
        sc = np.where(ok & m["finite"], score(m, settle_key, overshoot_weight), np.inf)
        j = int(np.argmin(sc))
        print(f"round {r}: {ok.sum()}/{n} admissible, best score {sc[j]:.3f} "
              f"({time.time() - t0:.1f} s): settle10 {m['settling_10mk_s'][j]:.1f} "
              f"settle2% {m['settling_2pct_s'][j]:.1f} os {m['overshoot_mk'][j]:.0f} "
              f"ss {m['ss_error_mk'][j]:.2f} taus {np.round(taus[j], 2)}")
        if sc[j] < best_score:
            best_score = sc[j]
            centre = {k: float(cand[k][j]) for k in FIELDS}
        spread *= 0.8
    print("centre:", {k: round(v, 4) for k, v in centre.items()})
    return PlantParams.from_dict({**base.to_dict(), **centre})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--search", type=int, default=0, help="candidates per round (0: no search)")
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--spread", type=float, default=1.0, help="log-uniform half-width")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--start", default="", help="search centre: k=v,k=v (default: PAPER)")
    ap.add_argument("--band", choices=["10mk", "2pct"], default="2pct")
    ap.add_argument("--max-tau", type=float, default=6.0, help="slowest plant time constant, s")
    ap.add_argument("--margin", type=float, default=0.10,
                    help="a module this much lighter on the cold side must still settle")
    ap.add_argument("--overshoot-weight", type=float, default=1.0,
                    help="weight of the overshoot in the score (0: match settling + SS only)")
    ap.add_argument("--no-antiwindup", action="store_true",
                    help="paper PID without back-calculation (only the integrator clamp)")
    args = ap.parse_args()
    pid_kw: dict[str, Any] = {"tracking_time_s": np.inf} if args.no_antiwindup else {}
    p = PAPER
    if args.search:
        start = {k: float(v) for k, v in (kv.split("=") for kv in args.start.split(",") if kv)}
        p = search(PAPER, start, args.search, args.rounds, args.spread, args.seed,
                   f"settling_{args.band}_s", args.max_tau, args.margin,
                   args.overshoot_weight, pid_kw)
    print("plant:", {k: getattr(p, k) for k in FIELDS})
    print("time constants at 25 °C hold (s):",
          np.round(time_constants(p, figures(p)["i_hold_25"]), 3))
    print("paper row: settling 18.3 s, overshoot 160 mK, SS error 8.2 mK")
    variants: tuple[tuple[str, dict[str, Any]], ...] = (
        ("PID (back-calculation AW)", {}),
        ("PID (no back-calculation)", {"tracking_time_s": np.inf}))
    for label, kw in variants:
        f = figures(p, **kw)
        print(f"{label}: settling ±10 mK {f['settling_10mk_s']:.2f} s (held "
              f"{DURATION - f['settling_10mk_s']:.1f} s before the {DURATION:.0f} s record ends), "
              f"2 % (±40 mK) {f['settling_2pct_s']:.2f} s (held "
              f"{DURATION - f['settling_2pct_s']:.1f} s), overshoot {f['overshoot_mk']:.1f} mK, SS error "
              f"{f['ss_error_mk']:.2f} mK (on the measurement {f['ss_error_meas_mk']:.2f} mK), "
              f"holding {f['i_hold_25']:+.3f} -> {f['i_final']:+.3f} A")


if __name__ == "__main__":
    main()
