"""The small model protocol that the MPC and the Kalman filters consume: an n-state right-hand side
whose state 0 is the measured temperature, with a heat-load input and a start state.

Identification (:mod:`tecctl.estimate.search`) may serve one of three structures:

* :class:`ThreeNodeModel` — the three-node network of :mod:`tecctl.plant.dynamics` itself
  (:class:`~tecctl.plant.params.PlantParams` unchanged; state (T_c, T_m, T_h));
* :class:`LaggedSensorModel` — the same network read through a first-order sensor lag, a 4th
  state ``s`` in front: state (s, T_c, T_m, T_h), ``s' = (T_c - s) / lag_s``, and ``s`` is what
  is measured (a thermistor in a bead of epoxy);
* :class:`LtiModel` — a data-driven continuous-time model ``z' = -λ z + β0 + β1 u + β2 u²`` in
  modal coordinates with real poles (an RC network has them), read as ``y = Σ z``; the state the
  consumers see is ``x = (y, z_1, ..., z_{n-1})`` so that state 0 is again the measurement.

The heat-load input ``q`` (W) adds to the cold node's load on the physical models; on the LTI
model, which knows no watts, it enters as an input offset on the current's linear term (A), so an
estimator's load disturbance is an input disturbance there (offset-free all the same).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from tecctl.plant.dynamics import make_rhs
from tecctl.plant.freerun import simulate_batch
from tecctl.plant.params import PlantParams
from tecctl.plant.states import rest_hidden


@runtime_checkable
class StateModel(Protocol):
    """What a model-based consumer needs: ``rhs(x, current, q, t_amb)`` with ``x`` of shape
    (n_states, ...) (columns broadcast with ``current``), state 0 the measured temperature (°C)."""

    @property
    def structure(self) -> str: ...
    @property
    def n_states(self) -> int: ...
    @property
    def q_laser(self) -> float: ...
    @property
    def t_amb(self) -> float: ...
    @property
    def noise_k(self) -> float: ...

    def rhs(self, x: np.ndarray, current: Any, q: Any, t_amb: Any) -> np.ndarray:
        """dx/dt, shape of ``x`` (K/s)."""
        ...

    def start_state(self, tc: float, current: float = 0.0) -> np.ndarray:
        """The state (n_states,) of a module held with its measurement at ``tc`` by ``current``
        (settled), or at rest around it where that does not solve."""
        ...

    def to_dict(self) -> dict[str, Any]:
        ...


@dataclass(frozen=True)
class ThreeNodeModel:
    """The three-node network (:mod:`tecctl.plant.dynamics`) through the protocol."""

    params: PlantParams

    @property
    def structure(self) -> str:
        return f"threenode-junction-{self.params.junction}"

    @property
    def n_states(self) -> int:
        return 3

    @property
    def q_laser(self) -> float:
        return float(self.params.q_laser)

    @property
    def t_amb(self) -> float:
        return float(self.params.t_amb)

    @property
    def noise_k(self) -> float:
        return float(self.params.noise_k)

    def rhs(self, x: np.ndarray, current: Any, q: Any, t_amb: Any) -> np.ndarray:
        return np.array(make_rhs(self.params)(x[0], x[1], x[2], current, q, t_amb))

    def start_state(self, tc: float, current: float = 0.0) -> np.ndarray:
        tm, th = rest_hidden(self.params, tc, current, fallback_to_rest=True)
        return np.array([tc, tm, th], dtype=float)

    def to_dict(self) -> dict[str, Any]:
        return {"structure": self.structure, "params": self.params.to_dict()}


@dataclass(frozen=True)
class LaggedSensorModel:
    """The three-node network read through a first-order sensor lag of ``lag_s`` seconds."""

    params: PlantParams
    lag_s: float

    @property
    def structure(self) -> str:
        return f"threenode-junction-{self.params.junction}-lag"

    @property
    def n_states(self) -> int:
        return 4

    @property
    def q_laser(self) -> float:
        return float(self.params.q_laser)

    @property
    def t_amb(self) -> float:
        return float(self.params.t_amb)

    @property
    def noise_k(self) -> float:
        return float(self.params.noise_k)

    def rhs(self, x: np.ndarray, current: Any, q: Any, t_amb: Any) -> np.ndarray:
        d = make_rhs(self.params)(x[1], x[2], x[3], current, q, t_amb)
        return np.array([(x[1] - x[0]) / self.lag_s, *d])

    def start_state(self, tc: float, current: float = 0.0) -> np.ndarray:
        tm, th = rest_hidden(self.params, tc, current, fallback_to_rest=True)
        return np.array([tc, tc, tm, th], dtype=float)

    def to_dict(self) -> dict[str, Any]:
        return {"structure": self.structure, "params": self.params.to_dict(), "lag_s": self.lag_s}


@dataclass(frozen=True)
class LtiModel:
    """Data-driven modal model: ``z_k' = -lam_k z_k + b0_k + b1_k u + b2_k u²``, ``y = Σ z``.

    :param lam: (n,) pole magnitudes (1/s, positive, distinct).
    :param b0, b1, b2: (n,) input gains of the constant, the current and its square.
    """

    lam: tuple[float, ...]
    b0: tuple[float, ...]
    b1: tuple[float, ...]
    b2: tuple[float, ...]
    noise_k: float = 0.002

    @property
    def q_laser(self) -> float:
        """The load input is an input offset (A) on this model: none nominally."""
        return 0.0

    @property
    def t_amb(self) -> float:
        """Unused by the model (its b0 holds the ambient); given to the consumers."""
        return 25.0

    @property
    def structure(self) -> str:
        return f"lti-{len(self.lam)}"

    @property
    def n_states(self) -> int:
        return len(self.lam)

    def rhs(self, x: np.ndarray, current: Any, q: Any, t_amb: Any) -> np.ndarray:
        lam, b0, b1, b2 = (np.asarray(v, dtype=float).reshape((-1,) + (1,) * (np.ndim(x) - 1))
                           for v in (self.lam, self.b0, self.b1, self.b2))
        x = np.asarray(x, dtype=float)
        z = x.copy()
        z[0] = x[0] - np.sum(x[1:], axis=0)
        u = np.asarray(current, dtype=float) + np.asarray(q, dtype=float)
        dz = -lam * z + b0 + b1 * u + b2 * (u * u)
        dx = dz.copy()
        dx[0] = np.sum(dz, axis=0)
        return dx

    def settled_modes(self, tc: Any) -> np.ndarray:
        """Modal states (n, *shape of tc) of the steady state that holds ``y = tc``: the holding
        current solves a quadratic; where none is real, the current nearest to it and the
        remainder put on the slowest mode."""
        tc = np.asarray(tc, dtype=float)
        lam, b0, b1, b2 = (np.asarray(v, dtype=float).reshape((-1,) + (1,) * tc.ndim)
                           for v in (self.lam, self.b0, self.b1, self.b2))
        return lti_settled(lam, b0, b1, b2, tc)

    def start_state(self, tc: float, current: float = 0.0) -> np.ndarray:
        z = self.settled_modes(np.asarray([tc]))[:, 0]
        return np.array([float(np.sum(z)), *z[1:]])

    def to_dict(self) -> dict[str, Any]:
        return {"structure": self.structure, "lam": list(self.lam), "b0": list(self.b0),
                "b1": list(self.b1), "b2": list(self.b2), "noise_k": self.noise_k}


def lti_settled(lam: np.ndarray, b0: np.ndarray, b1: np.ndarray, b2: np.ndarray, tc: np.ndarray
                ) -> np.ndarray:
    """Settled modal states of an LTI model (see :meth:`LtiModel.settled_modes`); ``lam`` ...
    ``b2`` of shape (n,) or (n, n_batch, 1), ``tc`` broadcasting against the trailing axes."""
    s0, s1, s2 = (np.sum(b / lam, axis=0) for b in (b0, b1, b2))
    a, b, c = s2, s1, s0 - tc
    with np.errstate(all="ignore"):
        disc = b * b - 4 * a * c
        root = np.sqrt(np.maximum(disc, 0.0))
        # the root of smaller magnitude (the holding current near zero), stable for a -> 0
        q = -0.5 * (b + np.copysign(root, b))
        u_lin = np.where(b != 0, -c / np.where(b != 0, b, 1.0), 0.0)
        u = np.where(np.abs(a) > 1e-12, np.where(q != 0, c / np.where(q != 0, q, 1.0), 0.0), u_lin)
        u = np.where(disc >= 0, u, -b / np.where(a != 0, 2 * a, 1.0))
    u = np.clip(np.nan_to_num(u), -3.0, 3.0)
    z = (b0 + b1 * u + b2 * u * u) / lam
    z = z + 0.0 * tc  # broadcast to the runs
    z[int(np.argmin(np.asarray(lam).reshape(len(lam), -1)[:, 0]))] += tc - np.sum(z, axis=0)
    return z


def model_from_dict(d: dict[str, Any]) -> ThreeNodeModel | LaggedSensorModel | LtiModel:
    """The serving model recorded by :meth:`StateModel.to_dict` (ValueError when unknown)."""
    structure = str(d.get("structure", ""))
    if structure.startswith("lti-"):
        return LtiModel(lam=tuple(d["lam"]), b0=tuple(d["b0"]), b1=tuple(d["b1"]),
                        b2=tuple(d["b2"]), noise_k=float(d.get("noise_k", 0.002)))
    if structure.startswith("threenode-"):
        p = PlantParams.from_dict(d["params"])
        if structure.endswith("-lag"):
            return LaggedSensorModel(p, float(d["lag_s"]))
        return ThreeNodeModel(p)
    raise ValueError(f"unknown model structure {structure!r}")


def as_state_model(model: PlantParams | StateModel) -> StateModel:
    """A :class:`PlantParams` as its :class:`ThreeNodeModel`; a protocol model as itself."""
    return ThreeNodeModel(model) if isinstance(model, PlantParams) else model


def simulate_lagged(p: PlantParams, lag_s: Any, tc0: np.ndarray, current: np.ndarray, dt: float,
                    substeps: int = 1) -> np.ndarray:
    """Free run of :class:`LaggedSensorModel`: the sensor reading at t_1..t_n, shape
    (n_steps, n_runs) or (n_steps, n_batch, n_runs) as :func:`tecctl.plant.freerun.
    simulate_batch` (parameters and ``lag_s`` may be arrays of shape (n_batch, 1)). Every run
    starts settled with the sensor at the node (``s = T_c = tc0``)."""
    return simulate_batch(p, tc0, current, dt, substeps, lag_s=lag_s)


def simulate_lti(lam: np.ndarray, b0: np.ndarray, b1: np.ndarray, b2: np.ndarray,
                 tc0: np.ndarray, current: np.ndarray, dt: float) -> np.ndarray:
    """Exact zero-order-hold free run of an LTI model from the settled state at ``tc0``.

    :param lam, b0, b1, b2: (n,) or (n, n_batch, 1).
    :param tc0: (n_runs,); :param current: (n_steps, n_runs).
    :returns: y at t_1..t_n, (n_steps, n_runs) or (n_steps, n_batch, n_runs).
    """
    z = lti_settled(lam, b0, b1, b2, tc0)
    decay = np.exp(-lam * dt)
    gain = (1.0 - decay) / lam
    out = np.empty((current.shape[0], *z.shape[1:]))
    for k in range(current.shape[0]):
        u = current[k]
        z = decay * z + gain * (b0 + b1 * u + b2 * (u * u))
        out[k] = np.sum(z, axis=0)
    return out


def lti_from_plant(model: StateModel, t0: float = 25.0) -> LtiModel | None:
    """An :class:`LtiModel` start from a physical model linearised at rest around ``t0``: its
    poles, and input gains matching its steady-state response to 0, ±0.5 A (None where the
    linearisation has complex or repeated poles)."""
    x0 = model.start_state(t0, 0.0)
    n = model.n_states
    eps = 1e-5
    jac = np.empty((n, n))
    for k in range(n):
        d = np.zeros(n)
        d[k] = eps
        jac[:, k] = (model.rhs(x0 + d, 0.0, model.q_laser, model.t_amb)
                     - model.rhs(x0 - d, 0.0, model.q_laser, model.t_amb)) / (2 * eps)
    ev, vec = np.linalg.eig(jac)
    if np.max(np.abs(ev.imag)) > 1e-9 or np.any(ev.real >= 0):
        return None
    ev, vec = ev.real, vec.real
    lam = -ev
    if len(np.unique(np.round(np.log(lam), 6))) < n:
        return None
    vinv = np.linalg.inv(vec)
    f0 = model.rhs(x0, 0.0, model.q_laser, model.t_amb)
    fp = model.rhs(x0, 0.5, model.q_laser, model.t_amb)
    fm = model.rhs(x0, -0.5, model.q_laser, model.t_amb)
    g1, g2 = (fp - fm) / 1.0, (fp + fm - 2 * f0) / 0.5
    c = vec[0]  # y = x_0 = Σ_k vec[0, k] w_k with modal w = vinv x
    scale = c
    beta1, beta2 = scale * (vinv @ g1), scale * (vinv @ g2)
    beta0 = lam * scale * (vinv @ x0) + scale * (vinv @ f0)
    if not (np.all(np.isfinite(beta0)) and math.isfinite(float(np.sum(beta1)))):
        return None
    order = np.argsort(lam)[::-1]
    return LtiModel(lam=tuple(float(v) for v in lam[order]), b0=tuple(float(v) for v in beta0[order]),
                    b1=tuple(float(v) for v in beta1[order]), b2=tuple(float(v) for v in beta2[order]),
                    noise_k=model.noise_k)
