"""Online adaptation of the module's closed-form surrogate from the running loop's data.

What adapts: the **linear part** of an ``arx``/``arxk`` model (:mod:`tecctl.surrogate.efficient`),
the coefficients w of dT/dt = z(x)·w + g(x) over its standardised regressors z (intercept, the
three temperatures, the three currents, u²); the kernel correction g stays as fitted. Aging
moves exactly what those coefficients hold — the heat load (intercept), the conductances (the
temperature terms), R and α (the current terms) — so a drifted module is a drifted w.

How (per row of :class:`~tecctl.estimate.online.RowStream`, one every Δ = 0.5 s):

1. **Held back first.** A new row waits in a held-back window of :data:`HOLDOUT_S` before the
   estimator sees it: every candidate is validated on data it was not fitted on.
2. **Fault screen.** A row whose residual under the active model is an outlier (beyond
   :data:`OUTLIER_K` K/s plus :data:`OUTLIER_REL` of the larger of the measured and predicted
   rate — a transient's own model error is not a fault; a jump while the model predicts a hold
   is: an offset appearing, a glitch), or a stretch of
   :data:`FROZEN_CYCLES` bit-identical readings (a frozen sensor: real readings carry noise),
   *quarantines* the adaptation for :data:`QUARANTINE_S`: the estimator is reset to the active
   model, the held-back rows are dropped, and no candidate is considered until it ends.
3. **Persistence of excitation.** Rows enter the estimator only from a stretch that excites
   it (:func:`excitation`): over the last :data:`PE_WINDOW_S`, the measured temperature and the
   current must both move (σ_T ≥ :data:`PE_T_K`, σ_u ≥ :data:`PE_U_A`) and not along one line
   (|corr(T, u)| ≤ :data:`PE_MAX_CORR`, so a steady gain and the load can be told apart). A flat
   hold, or a disturbance the loop rejects (the current moves, T does not), is not exciting: the
   estimator then neither updates nor forgets (no covariance wind-up).
4. **RLS with forgetting** (factor :data:`FORGETTING` per row, a memory of ~Δ/(1−λ) = 250 s),
   started from the active coefficients with a prior covariance :data:`PRIOR_VAR` (the fit's
   coefficients are in standardised units, so one prior serves every module). Targets are the
   rows' y − g (the kernel correction removed). Cost: one 8x8 rank-one update per row.
5. **Candidates**, at most every :data:`CANDIDATE_EVERY_S` and only when the estimator took at
   least :data:`MIN_ROWS` exciting rows since the last one: the RLS coefficients are compared with
   the active ones on the held-back window (itself exciting, fault-free): the one-step MSE of y
   and the free-run RMS error over :data:`HORIZON_S` segments
   (:func:`~tecctl.estimate.online.free_run`). Accepted when the free-run RMS error falls by at
   least :data:`MIN_GAIN` and the one-step MSE is no worse; else rejected. **Rate limit:** at most one
   accepted update per :data:`MIN_ACCEPT_INTERVAL_S`, and each moves every coefficient by at most
   :data:`MAX_STEP` (standardised units) from the active one (a bigger move is clipped, then
   validated as clipped).
6. **Rollback.** At each later candidate check the active version is validated against the one
   it replaced on the new held-back window; when it is worse (one-step MSE above the
   predecessor's by :data:`MIN_GAIN`), it is rolled back to the predecessor.

Every accepted update (and rollback) is an :class:`Update`: what changed (the coefficients
before/after), on what data (the rows and times fitted on, the held-back window), and the
validation before/after — the calibration record stores each as a model version.

Where the work runs: **amortised on the control cycle**, nothing in a worker thread (a thread
would contend for the interpreter with the loop, and its results would land on cycles that
depend on the scheduler: a run would not repeat). Per cycle it is the row stream's few float
operations and a frozen-reading compare; once per row (every 50 cycles) the screen and an 8x8
RLS update; a candidate check (every :data:`CANDIDATE_EVERY_S`) is a *generator*
(:meth:`Adaptation._check`) that snapshots the held-back window, the RLS coefficients and the
row count when it starts, and is advanced **one slice per cycle** by :meth:`Adaptation.observe`
— a slice is one model prediction on the window (the one-step figure) or one step of a free
run (:func:`~tecctl.estimate.online.free_run_steps`, one prediction on a few segments' rows) —
and never in a cycle that built a row. A check of up to four validations thus spreads over
~4 × :data:`HORIZON_S`/Δ ≈ 120 cycles (~1.2 s, far inside the 60 s between checks); one that
is due while the last still runs is skipped, a quarantine drops one under way. The per-cycle
figures (median, p99, max added beside the non-adaptive loop) are measured in
``benchmarks/adaptation.py``.

The grey-box re-identification of the MPC's model is not here (see the report); the drift
monitor (:mod:`tecctl.estimate.drift`) always watches the *fitted* model, never this one.
"""

from __future__ import annotations

import copy
from collections import deque
from collections.abc import Generator
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from tecctl.estimate.online import RowStream, free_run_steps, regressors, rmse_k

HOLDOUT_S = 30.0
PE_WINDOW_S = 30.0
PE_T_K = 0.1
PE_U_A = 0.02
PE_MAX_CORR = 0.995
FORGETTING = 0.998
PRIOR_VAR = 1e-2
CANDIDATE_EVERY_S = 60.0
MIN_ROWS = 40
MIN_GAIN = 0.10
MIN_ACCEPT_INTERVAL_S = 120.0
MAX_STEP = 0.2
OUTLIER_K = 0.35
OUTLIER_REL = 0.3
FROZEN_CYCLES = 25
QUARANTINE_S = 120.0
HORIZON_S = 15.0


def excitation(rows: np.ndarray) -> dict[str, float | bool]:
    """The persistence-of-excitation figures of rows (n, 7): σ_T (K), σ_u (A), corr(T, u) and
    the verdict ``exciting``."""
    if len(rows) < 4:
        return {"sigma_t_k": 0.0, "sigma_u_a": 0.0, "corr": 1.0, "exciting": False}
    temp, cur = rows[:, 1], rows[:, 2]
    st, su = float(temp.std()), float(cur.std())
    corr = 1.0
    if st > 0 and su > 0:
        corr = float(np.mean((temp - temp.mean()) * (cur - cur.mean())) / (st * su))
    ok = st >= PE_T_K and su >= PE_U_A and abs(corr) <= PE_MAX_CORR
    return {"sigma_t_k": st, "sigma_u_a": su, "corr": corr, "exciting": bool(ok)}


@dataclass
class Update:
    """One accepted update or rollback: a new model version."""

    kind: str  # "rls" or "rollback"
    version: int
    t_s: float
    coef_before: list[float]
    coef_after: list[float]
    data: dict[str, Any]
    validation: dict[str, Any]
    hours: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class Decision:
    """One candidate check (accepted, rejected, or the reason none was made)."""

    t_s: float
    outcome: str  # accepted / rejected / rolled-back / kept
    reason: str
    validation: dict[str, Any] = field(default_factory=dict)


class Adaptation:
    """RLS adaptation of an ``arx``/``arxk`` model's linear part (see the module docstring).

    :param model: the model the controller uses; its ``coef`` is *rebound* (never written in
        place) on every accepted update or rollback, so a copy taken before (the drift
        monitor's) keeps the fitted coefficients.
    :param dt: control period (s).
    :param hours: a callable giving the module's operating hours (for the record), or None.
    :param version: the version number of the coefficients the model starts with (a run that
        resumes the record's latest version passes its number).
    """

    def __init__(self, model: Any, dt: float = 0.01, hours: Any = None, version: int = 0,
                 forgetting: float = FORGETTING, prior_var: float = PRIOR_VAR) -> None:
        if getattr(model, "variant", None) not in ("arx", "arxk", "ridge"):
            raise ValueError("adaptation needs a closed-form (arx/arxk/ridge) model")
        self.model = model
        self.fitted_coef = np.array(model.coef, dtype=float)
        lag = RowStream(model.lag_s, dt).lag_s
        self.holdout = max(8, round(HOLDOUT_S / lag))
        self.pe_window = max(8, round(PE_WINDOW_S / lag))
        # only the rows the screen and the PE test look back on are kept
        self.stream = RowStream(model.lag_s, dt, keep=self.pe_window + self.holdout)
        self.dt = dt
        self.horizon = max(4, round(HORIZON_S / lag))
        self.candidate_every = max(1, round(CANDIDATE_EVERY_S / lag))
        self.forgetting, self.prior_var = forgetting, prior_var
        self.hours = hours
        self.version = version
        self.history: list[np.ndarray] = []  # predecessors of the active coefficients
        self.updates: list[Update] = []
        self.decisions: list[Decision] = []
        self.counts = {"accepted": 0, "rejected": 0, "rolled_back": 0, "quarantines": 0,
                       "rows_fitted": 0, "rows_not_exciting": 0, "checks_skipped": 0}
        self._pending: deque[tuple[int, np.ndarray, np.ndarray, float, float]] = deque()
        self._rows_since_check = 0
        self._fitted_since_check = 0
        self._first_fitted: float | None = None
        self._t = 0.0
        self._last_accept_t = -np.inf
        self._quarantine_until = -np.inf
        self._last_meas: float | None = None
        self._same = 0
        self._job: Generator[None, None, None] | None = None
        self._reset_estimator()

    # -- the estimator ---------------------------------------------------------------------
    def _reset_estimator(self) -> None:
        n = len(self.model.coef)
        self.theta = np.array(self.model.coef, dtype=float)
        self.p_mat = self.prior_var * np.eye(n)
        self._fitted_since_check = 0
        self._first_fitted = None

    def _rls(self, z: np.ndarray, y: float) -> None:
        lam = self.forgetting
        pz = self.p_mat @ z
        gain = pz / (lam + float(z @ pz))
        self.theta = self.theta + gain * (y - float(z @ self.theta))
        self.p_mat = (self.p_mat - np.outer(gain, pz)) / lam
        self.p_mat = 0.5 * (self.p_mat + self.p_mat.T)

    # -- per cycle ---------------------------------------------------------------------------
    @property
    def quarantined(self) -> bool:
        return self._t < self._quarantine_until

    def _quarantine(self, why: str) -> None:
        if not self.quarantined:
            self.counts["quarantines"] += 1
            self.decisions.append(Decision(self._t, "quarantine", why))
        self._quarantine_until = self._t + QUARANTINE_S
        self._job = None  # a check under way judged data the fault may be in: dropped
        self._pending.clear()
        self._reset_estimator()

    def observe(self, measurement: float, current: float, dt: float) -> None:
        """One control cycle (a few float operations; a row's work once every Δ)."""
        m = float(measurement)
        if m == self._last_meas:
            self._same += 1
            if self._same == FROZEN_CYCLES:
                self._quarantine(f"frozen sensor: {FROZEN_CYCLES} identical readings")
        else:
            self._same = 0
        self._last_meas = m
        if self.stream.push(self._t, m, current):
            self._row()
        elif self._job is not None:  # a row's work and a check's slice never share a cycle
            self._advance_job()
        self._t += dt

    def _row(self) -> None:
        rows, y = self.stream.last(1)
        z, g = regressors(self.model, rows)
        pred = float(z[0] @ self.model.coef + g[0])
        resid = float(y[0]) - pred
        if abs(resid) > OUTLIER_K + OUTLIER_REL * max(abs(pred), abs(float(y[0]))):
            self._quarantine(f"outlier row: residual {resid:+.3f} K/s at t={rows[0, 0]:.1f} s")
            return
        if self._same >= FROZEN_CYCLES or self.quarantined:
            return
        self._pending.append((self.stream.count - 1, z[0], rows[0], float(y[0] - g[0]),
                              float(rows[0, 0])))
        self._rows_since_check += 1
        while len(self._pending) > self.holdout:  # out of the held-back window: fit on it
            _, zr, _, target, t_row = self._pending.popleft()
            recent, _ = self.stream.last(self.pe_window + self.holdout)
            pe = excitation(recent[: self.pe_window])
            if pe["exciting"]:
                self._rls(zr, target)
                self.counts["rows_fitted"] += 1
                self._fitted_since_check += 1
                if self._first_fitted is None:
                    self._first_fitted = t_row
            else:
                self.counts["rows_not_exciting"] += 1
        if self._rows_since_check >= self.candidate_every:
            self._rows_since_check = 0
            self._start_check()

    # -- candidates, rollback -----------------------------------------------------------------
    def validate(self, coef: np.ndarray, rows: np.ndarray, y: np.ndarray) -> dict[str, float]:
        """One-step MSE ((K/s)²) and free-run RMSE (mK) of ``coef`` on rows (n, 7), targets (n,)."""
        return _run(self._validate_steps(coef, rows, y))

    def _validate_steps(self, coef: np.ndarray, rows: np.ndarray, y: np.ndarray
                        ) -> Generator[None, None, dict[str, float]]:
        """:meth:`validate` a model step at a time (yields after the one-step figure and after
        each free-run step)."""
        z, g = regressors(self.model, rows)
        e = y - (z @ coef + g)
        yield
        sim, meas = yield from free_run_steps(self.model, rows, self.horizon, coef)
        return {"one_step_mse": float(np.mean(e * e)), "free_run_mk": 1e3 * rmse_k(sim, meas)}

    def _held_back(self) -> tuple[np.ndarray, np.ndarray] | None:
        if len(self._pending) < self.holdout:
            return None
        rows = np.array([p[2] for p in self._pending])
        y = np.array([p[3] for p in self._pending])
        # the kernel part was removed from the targets; put it back for the validation
        _, g = regressors(self.model, rows)
        return rows, y + g

    def _start_check(self) -> None:
        """A candidate check is due: snapshot what it judges (the held-back window, the RLS
        coefficients, the rows fitted so far) and start it as a job that :meth:`observe` advances
        one slice per cycle."""
        if self._job is not None:  # the last one still runs (a check takes ~1 s of 60)
            self.counts["checks_skipped"] += 1
            return
        held = self._held_back()
        if held is None or self.quarantined:
            self.counts["checks_skipped"] += 1
            return
        self._job = self._check(*held, self.theta.copy(), self._fitted_since_check,
                                self._first_fitted)

    def _advance_job(self) -> None:
        assert self._job is not None
        try:
            next(self._job)
        except StopIteration:
            self._job = None

    def _check(self, rows: np.ndarray, y: np.ndarray, theta: np.ndarray, fitted: int,
               first_fitted: float | None) -> Generator[None, None, None]:
        """One candidate check over ``rows`` (n, 7) / ``y`` (n,), the held-back window when it
        started, with ``theta`` the RLS coefficients then and ``fitted`` the exciting rows they
        took since the last check. A generator: each ``yield`` ends a slice."""
        pe = excitation(rows)
        active = np.array(self.model.coef, dtype=float)
        if self.history:  # rollback: is the active version still better than its predecessor?
            prev = self.history[-1]
            va = yield from self._validate_steps(active, rows, y)
            vp = yield from self._validate_steps(prev, rows, y)
            if pe["exciting"] and (va["free_run_mk"] > (1 + MIN_GAIN) * vp["free_run_mk"]
                                   or va["one_step_mse"] > (1 + MIN_GAIN) * vp["one_step_mse"]):
                self._commit("rollback", prev, {"before": va, "after": vp, "excitation": pe},
                             rows, fitted=None)
                self.history.pop()
                self.counts["rolled_back"] += 1
                self.decisions.append(Decision(self._t, "rolled-back",
                                               "the active version validated worse than its "
                                               "predecessor", {"active": va, "previous": vp}))
                self._reset_estimator()
                return
        if not pe["exciting"]:
            self.counts["checks_skipped"] += 1
            self.decisions.append(Decision(self._t, "kept", "held-back window not exciting",
                                           {"excitation": pe}))
            return
        if fitted < MIN_ROWS:
            self.counts["checks_skipped"] += 1
            self.decisions.append(Decision(self._t, "kept", f"{fitted} "
                                           f"exciting rows fitted (< {MIN_ROWS})"))
            return
        if self._t - self._last_accept_t < MIN_ACCEPT_INTERVAL_S:
            self.counts["checks_skipped"] += 1
            self.decisions.append(Decision(self._t, "kept", "rate limit"))
            return
        cand = active + np.clip(theta - active, -MAX_STEP, MAX_STEP)
        self.last_theta_step = (theta - active).tolist()
        vb = yield from self._validate_steps(active, rows, y)
        vc = yield from self._validate_steps(cand, rows, y)
        val = {"before": vb, "after": vc, "excitation": pe}
        better = (vc["free_run_mk"] <= (1 - MIN_GAIN) * vb["free_run_mk"]
                  and not vc["one_step_mse"] > vb["one_step_mse"])
        if not better:
            self.counts["rejected"] += 1
            self.decisions.append(Decision(self._t, "rejected", "did not validate better", val))
            return
        self.history.append(active)
        self._commit("rls", cand, val, rows, fitted=(first_fitted, fitted))
        self.counts["accepted"] += 1
        self._last_accept_t = self._t
        self.decisions.append(Decision(self._t, "accepted", "validated better", val))
        # the rows fitted while the check ran count towards the next one
        self._fitted_since_check = max(0, self._fitted_since_check - fitted)
        self._first_fitted = None

    def _commit(self, kind: str, coef: np.ndarray, val: dict[str, Any], rows: np.ndarray,
                fitted: tuple[float | None, int] | None) -> None:
        before = np.array(self.model.coef, dtype=float)
        self.model.coef = np.array(coef, dtype=float)  # rebind: copies keep theirs
        self.version += 1
        data: dict[str, Any] = {"held_back_s": [float(rows[0, 0]), float(rows[-1, 0])],
                                "held_back_rows": len(rows)}
        if fitted is not None:
            data.update({"fitted_from_s": fitted[0], "rows_fitted": fitted[1],
                         "forgetting": self.forgetting})
        self.updates.append(Update(kind, self.version, self._t, before.tolist(),
                                   self.model.coef.tolist(), data, val,
                                   None if self.hours is None else float(self.hours())))

    def summary(self) -> dict[str, Any]:
        return {"counts": dict(self.counts), "version": self.version,
                "coef": np.asarray(self.model.coef).tolist(),
                "fitted_coef": self.fitted_coef.tolist(),
                "updates": [u.to_dict() for u in self.updates],
                "decisions": [asdict(d) for d in self.decisions]}


def _run(steps: Generator[None, None, Any]) -> Any:
    """Run a sliced job to its end at once: its return value."""
    while True:
        try:
            next(steps)
        except StopIteration as done:
            return done.value


def monitor_copy(model: Any) -> Any:
    """A copy of ``model`` for the drift monitor: shares the arrays (nothing writes them in
    place) but not the ``coef`` binding the adaptation rebinds."""
    return copy.copy(model)
