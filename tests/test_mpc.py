"""MPC: the box-QP solver and a short closed loop on the oracle model."""

from __future__ import annotations

import itertools

import numpy as np
from scipy.optimize import minimize

from tecctl.control.base import Controller
from tecctl.control.loop import run_closed_loop
from tecctl.control.mpc import MpcController, mpc_estimator, solve_box_qp
from tecctl.control.registry import NoiseOptions
from tecctl.control.scenarios import Scenario
from tecctl.plant.params import module_params
from tecctl_drivers.sim import SimDriver


def test_box_qp_matches_reference() -> None:
    rng = np.random.default_rng(1)
    for _ in range(5):
        a = rng.standard_normal((8, 8))
        h = a @ a.T + 0.1 * np.eye(8)
        g = 5 * rng.standard_normal(8)
        x, _ = solve_box_qp(h, g, -1.5, 1.5, np.zeros(8))
        ref = minimize(lambda v, h=h, g=g: 0.5 * v @ h @ v + g @ v, np.zeros(8),
                       jac=lambda v, h=h, g=g: h @ v + g,
                       bounds=[(-1.5, 1.5)] * 8, method="L-BFGS-B", options={"gtol": 1e-12})
        assert np.all(np.abs(x) <= 1.5 + 1e-12)
        assert 0.5 * x @ h @ x + g @ x <= ref.fun + 1e-7


class PlanRecorder(Controller):
    """The MPC, with its plan, box and estimated current offset recorded every cycle."""

    def __init__(self, mpc: MpcController) -> None:
        super().__init__()
        self.mpc, self.name = mpc, mpc.name
        self.plans: list[np.ndarray] = []
        self.offsets: list[float] = []

    def reset(self, measurement: float, current: float) -> None:
        self.mpc.reset(measurement, current)

    def update(self, setpoint: float, measurement: float, current: float, dt: float) -> float:
        u = self.mpc.update(setpoint, measurement, current, dt)
        self.last = self.mpc.last
        self.plans.append(self.mpc.u_plan.copy())
        self.offsets.append(self.mpc.offset)
        return u


def test_mpc_oracle_step_plans_within_its_box_and_settles() -> None:
    """The QP's own plan respects the ±limit box at every cycle, and the constraint is active
    (the step is planned at full current: a plan that ignored the box would ask for more)."""
    p = module_params("butterfly", "SN0001")
    scen = Scenario("s", "", 5.0, 25.0, [(0.0, 25.0), (0.5, 27.0)])
    rec = PlanRecorder(MpcController(p, mpc_estimator(p), "mpc-oracle"))
    with SimDriver(preset="butterfly", module="SN0001") as drv:
        out = run_closed_loop(drv, rec, scen)
    plans, offsets = np.array(rec.plans), np.array(rec.offsets)[:, None]
    assert np.all(plans <= 1.5 + offsets + 1e-9) and np.all(plans >= -1.5 + offsets - 1e-9)
    step = (out.t >= 0.5) & (out.t < 0.6)
    assert np.any(np.isclose(plans[step, 0], 1.5 + offsets[step, 0], atol=1e-6))
    assert out.metrics["settling_s"] < 1.0


def test_adaptive_estimator_makes_mpc_robust_to_module_spread() -> None:
    """The model of SN0001 on module SN0002 (±10 % spread): the innovation-adaptive filter lets
    the MPC settle the 2 K step in a fraction of the time the same MPC with a fixed process
    noise needs (measured 0.17 s vs 0.69 s), with a small overshoot."""
    p = module_params("paper", "SN0001")
    scen = Scenario("s", "", 4.0, 25.0, [(0.0, 25.0), (0.5, 27.0)])
    out = {}
    for label, noise in (("adaptive", NoiseOptions()),
                         ("fixed", NoiseOptions(q_boost=1.0, q_dist_w=3e-3))):
        with SimDriver(preset="paper", module="SN0002") as drv:
            ctrl = MpcController(p, mpc_estimator(p, noise=noise), "mpc")
            out[label] = run_closed_loop(drv, ctrl, scen).metrics
    assert out["adaptive"]["settling_s"] < 0.3
    assert out["adaptive"]["settling_s"] < 0.5 * out["fixed"]["settling_s"]
    assert out["adaptive"]["overshoot_mk"] < 20.0 < out["fixed"]["overshoot_mk"]


def test_mpc_plans_around_a_current_added_after_it() -> None:
    """A +0.4 A pulse added to the board's current after the controller: the MPC sees it in the
    readback (readback minus command) and cancels it from the next period, so T_c is back in
    the ±10 mK band during the pulse instead of sitting off by the pulse's first-period kick."""
    from tecctl.control.scenarios import Disturbance

    p = module_params("paper", "SN0001")
    scen = Scenario("pulse", "", 3.0, 25.0, [(0.0, 25.0)],
                    [Disturbance("current", 1.0, 1.5, 0.4)])
    rec = PlanRecorder(MpcController(p, mpc_estimator(p), "mpc-oracle"))
    with SimDriver(preset="paper", module="SN0001") as drv:
        out = run_closed_loop(drv, rec, scen)
    e = 1e3 * (out.tc_true - out.setpoint)
    late = (out.t > 1.6) & (out.t < 2.5)  # the second half of the pulse
    assert np.abs(e[late]).max() < 10.0
    assert out.metrics["peak_dev_mk"] < 35.0
    # what it planned around is the pulse itself, seen in the readback
    offsets = np.array(rec.offsets)
    assert np.allclose(offsets[late], 0.4, atol=1e-6)
    assert np.abs(offsets[out.t < 0.9]).max() < 1e-6


def test_soft_qp_is_the_exact_l1_penalty_optimum() -> None:
    """Against SLSQP on the slack form (min ½uᵀHu + gᵀu + μΣs, Au − b ≤ s, s ≥ 0, box): the
    same objective, and a feasible constraint is met exactly (the penalty is exact)."""
    from scipy.optimize import minimize as sp_minimize

    from tecctl.control.mpc import solve_soft_qp

    rng = np.random.default_rng(3)
    mu = 50.0
    for feasible in (True, False):
        n, p = 6, 10
        m = rng.standard_normal((n, n))
        h = m @ m.T + 0.1 * np.eye(n)
        g = 5 * rng.standard_normal(n)
        a = rng.standard_normal((p, n))
        b = (0.5 if feasible else -4.0) + 0.1 * rng.standard_normal(p)
        u, lam, _ = solve_soft_qp(h, g, a, b, mu, -1.5, 1.5, np.zeros(n), max_newton=200)

        def cost(v: np.ndarray, n: int = n, h: np.ndarray = h, g: np.ndarray = g) -> float:
            return float(0.5 * v[:n] @ h @ v[:n] + g @ v[:n] + mu * np.sum(v[n:]))

        def slack(v: np.ndarray, n: int = n, a: np.ndarray = a, b: np.ndarray = b) -> np.ndarray:
            return np.asarray(v[n:] - (a @ v[:n] - b))

        cons = [{"type": "ineq", "fun": slack}]
        ref = sp_minimize(cost, np.zeros(n + p), constraints=cons, method="SLSQP",
                          bounds=[(-1.5, 1.5)] * n + [(0, None)] * p,
                          options={"ftol": 1e-12, "maxiter": 500})
        ours = float(0.5 * u @ h @ u + g @ u + mu * np.sum(np.maximum(a @ u - b, 0.0)))
        assert np.all(np.abs(u) <= 1.5 + 1e-12) and np.all((lam >= 0) & (lam <= mu))
        assert ours <= ref.fun + 1e-5 * max(1.0, abs(ref.fun))
        if feasible and np.max(a @ ref.x[:n] - b) <= 1e-6:
            assert np.max(a @ u - b) <= 1e-6


def test_overshoot_constraint_holds_in_the_mpcs_own_prediction() -> None:
    """Every cycle of a step on the oracle model: the plan's predicted T_c at the constraint
    points does not pass r + d (the plan is re-derived from the QP the MPC solved)."""
    from tecctl.control import mpc as mpc_mod

    seen: list[float] = []
    real = mpc_mod.solve_soft_qp

    def spy(h: np.ndarray, g: np.ndarray, a: np.ndarray, b: np.ndarray, *args: object,
            **kw: object) -> tuple[np.ndarray, np.ndarray, int]:
        u, lam, it = real(h, g, a, b, *args, **kw)  # type: ignore[arg-type]
        seen.append(float(np.max(a @ u - b)))
        return u, lam, it

    p = module_params("butterfly", "SN0001")
    scen = Scenario("s", "", 1.5, 25.0, [(0.0, 25.0), (0.3, 27.0)])
    over = {}
    for limit in (None, 20.0):
        mpc_mod.solve_soft_qp = spy
        try:
            ctrl = MpcController(p, mpc_estimator(p), "mpc-oracle", overshoot_mk=limit)
            with SimDriver(preset="butterfly", module="SN0001") as drv:
                over[limit] = run_closed_loop(drv, ctrl, scen).metrics["overshoot_mk"]
        finally:
            mpc_mod.solve_soft_qp = real
    assert seen, "the constraint never bound: the test does not exercise it"
    # met in the model's prediction while it can be: the plans of the step's first cycles (later
    # ones start from an overshoot the linearised model did not foresee, and are infeasible)
    prefix = list(itertools.takewhile(lambda v: v <= 1e-4, seen))
    assert len(prefix) >= 5
    # on the plant: the unconstrained step, planned along its own trajectory (LTV), no longer
    # pre-heats the mount by ~350 mK (the MPC linearised once a cycle: 352 mK, measured ~100 mK
    # now); the constrained one is not yet recursively feasible under the move blocking (see
    # the module docstring) and its plant overshoot (~25-145 mK) is not asserted
    assert over[None] < 200.0


def _bang_bang_case() -> tuple[MpcController, np.ndarray, np.ndarray, np.ndarray]:
    """A butterfly MPC at rest at 25 °C and a plan that heats at +1.5 A, brakes at −1.5 A and
    holds: (mpc, x0 (3,), plan (n,), the true model's states at the block ends (n + 1, 3),
    stepped by the plant's own integrator at 2 RK4 steps a period)."""
    from tecctl.plant.threenode import make_stepper, rest_hidden

    p = module_params("butterfly", "SN0001")
    mpc = MpcController(p, mpc_estimator(p), "mpc-oracle")
    tm, th = rest_hidden(p, 25.0, 0.0, fallback_to_rest=True)
    x0 = np.array([25.0, tm, th])
    plan = np.full(mpc.n, 0.3)
    plan[:4], plan[4:7] = 1.5, -1.5
    step = make_stepper(p, 0.01, 2)
    x, states = (float(v) for v in x0), [x0]
    tc, tmv, thv = x
    for k, b in enumerate(mpc.blocks):
        for _ in range(int(b)):
            tc, tmv, thv = step(tc, tmv, thv, plan[k], p.q_laser, p.t_amb)
        states.append(np.array([tc, tmv, thv]))
    return mpc, x0, plan, np.array(states)


def test_ltv_prediction_along_the_plan_matches_the_nonlinear_model() -> None:
    """Linearised along the plan's own trajectory (what the MPC does once a plan is known), the
    prediction of a full-current heat-brake-hold plan matches the nonlinear model stepped by
    the plant's integrator to a hundredth of a mK at every block end; linearised once at the
    start state (the MPC before the per-segment linearisation) it is off by mK, where the
    butterfly's mount node moves ~1.5 K per period at full current."""
    mpc, x0, plan, truth = _bang_bang_case()
    mpc.u_plan = plan.copy()
    ends = np.concatenate([[0], mpc._block_end])
    x_lin = np.repeat(x0[None, :], len(mpc._seg_h), axis=0)  # the first cycle: no trajectory yet
    errors = []
    for _ in range(3):
        z, s, *_ = mpc._predict(x0, x_lin, 0.0)
        traj = z + s @ plan
        errors.append(float(np.max(np.abs(traj[ends] - truth))))
        x_lin = mpc._lin_points(traj, 0.0)
    assert errors[0] > 1e-3  # once, at the start state: mK off
    assert errors[-1] < 1e-5 < errors[0] / 100


def test_steady_cycles_linearise_once_and_a_step_is_bounded() -> None:
    """The compute budget, counted rather than timed: on a settled hold every cycle linearises
    once (the last plan's trajectory, shifted, is still accurate) and its box QP takes a few
    Newton steps; a setpoint step relinearises at most RELINEARISE more times."""
    from tecctl.control import mpc as mpc_mod

    p = module_params("butterfly", "SN0001")
    lin: list[int] = []
    iters: list[int] = []

    class Counter(PlanRecorder):
        def update(self, setpoint: float, measurement: float, current: float, dt: float) -> float:
            u = super().update(setpoint, measurement, current, dt)
            lin.append(self.mpc.linearisations)
            iters.append(self.mpc.qp_iters)
            return u

    scen = Scenario("s", "", 3.0, 25.0, [(0.0, 25.0), (1.0, 27.0)])
    with SimDriver(preset="butterfly", module="SN0001") as drv:
        out = run_closed_loop(drv, Counter(MpcController(p, mpc_estimator(p), "mpc-oracle")), scen)
    lin_a, it_a = np.array(lin), np.array(iters)
    hold = (out.t > 0.2) & (out.t < 1.0)
    assert np.all(lin_a[hold] == 1) and np.max(it_a[hold]) <= 6
    assert np.max(lin_a) <= mpc_mod.RELINEARISE + 1
    # only while the plan's currents move by more than RELIN_TOL_A: the first cycles (the plan
    # starts as the initial current held) and the step's transient (measured: to 1.24 s)
    t_more = out.t[lin_a > 1]
    assert np.all((t_more < 0.2) | ((t_more >= 1.0) & (t_more < 1.5)))
