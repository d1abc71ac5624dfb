"""A lumped thermal network with one Peltier module, a sensor model and its own integrator.

Written independently of :mod:`tecctl.plant.threenode` (it shares no code, law or integrator with
it), so that a plant built here is "foreign" to the model tecctl identifies.

Physics, with I > 0 heating the laser side (tecctl's sign convention), node temperatures T_k in °C
and T0 = 25 °C the reference of every law::

    C_k dT_k/dt = sum_links G_kl(T) (T_l - T_k)  + [q_laser on the load node]
                  + K(T̄) (T_h - T_c)        on the cold junction node c (and the reverse on h)
                  + α(T_c) I T_c,K + ½ I² R(T̄)   on c
                  - α(T_h) I T_h,K + ½ I² R(T̄)   on h

    α(T) = α0 (1 + s_α (T - T0))             linear Seebeck
    R(T̄) = R0 (T̄_K / T0_K)^n                 power-law resistance at the mean junction temperature
    K(T̄) = K0 (1 + s_K (T̄ - T0))             module conduction
    G(T̄) = G0 (1 + s_G (T̄ - T0))             each link, at the mean of its two ends

The electrical power is I·V with V = I R(T̄) + α(T_c) T_c,K − α(T_h) T_h,K (the Seebeck EMF with
the Thomson heat lumped into the junctions), so the stored plus rejected heat equals the
electrical power plus the laser load exactly, for any coefficients (tested). For constant α this
is the usual V = I R + α (T_c − T_h).

The sensor sees one node through an optional first-order lag (a state of its own, no heat
capacity) and an optional dead time of whole integration periods (the ADC's pipeline).

Integration: fixed-step classical RK4 with the inputs held over the period, in ``substeps`` equal
steps chosen so that h ≤ 0.3·τ_min (the fastest time constant of the linearised network,
sensor lag included): local error ~(h/τ)^5/120 < 3e-5 of a transient per step.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np

ZERO_C_IN_K = 273.15
T0_C = 25.0
T0_K = T0_C + ZERO_C_IN_K
#: largest step as a fraction of the fastest time constant
STEP_PER_TAU = 0.3
#: the drive's range; a holding current beyond it does not hold
DRIVE_LIMIT_A = 1.5


@dataclass(frozen=True)
class Link:
    """Conduction between nodes ``a`` and ``b`` (``b`` None: the ambient) of ``g`` W/K at T0,
    changing by ``slope`` (1/K) with the mean temperature of its ends."""

    a: int
    b: int | None
    g: float
    slope: float = 0.0


@dataclass(frozen=True)
class Peltier:
    """The TEC module between its cold junction node ``cold`` and hot junction node ``hot``.

    :param alpha: Seebeck coefficient (V/K) at T0; ``alpha_slope`` its linear change (1/K).
    :param r: electrical resistance (Ω) at T0; ``r_exponent`` the power of T_K/T0_K it scales by.
    :param k: thermal conductance (W/K) between the junctions at T0; ``k_slope`` (1/K).
    """

    cold: int
    hot: int
    alpha: float
    r: float
    k: float
    alpha_slope: float = 0.0
    r_exponent: float = 0.0
    k_slope: float = 0.0


@dataclass(frozen=True)
class Sensor:
    """The thermistor on ``node``: first-order lag ``lag_s`` (s, 0: none) and a dead time of
    ``dead_steps`` integration periods."""

    node: int
    lag_s: float = 0.0
    dead_steps: int = 0


@dataclass(frozen=True)
class Network:
    """One module of a family: nodes, links, TEC, sensor and loads.

    :param nodes: node names, shape (n,); ``c`` their heat capacities (J/K), shape (n,).
    :param load: the laser node (the heat load lands there; ``truth()['tc']`` reports it).
    :param roles: the nodes reported as ``tc``, ``tm``, ``th`` (the three-node model's nearest
        analogues: the laser, the node between it and the TEC, the hot side).
    """

    family: str
    nodes: tuple[str, ...]
    c: tuple[float, ...]
    links: tuple[Link, ...]
    tec: Peltier
    sensor: Sensor
    load: int
    roles: tuple[int, int, int]
    q_laser: float = 0.15
    t_amb: float = 25.0
    noise_k: float = 0.002

    def __post_init__(self) -> None:
        n = len(self.nodes)
        if len(self.c) != n or any(not c > 0 for c in self.c):
            raise ValueError(f"{self.family}: one positive heat capacity per node")
        used = {self.tec.cold, self.tec.hot, self.sensor.node, self.load, *self.roles}
        for link in self.links:
            used.update({link.a} if link.b is None else {link.a, link.b})
            if not link.g > 0:
                raise ValueError(f"{self.family}: conductances must be positive")
        if not all(0 <= k < n for k in used):
            raise ValueError(f"{self.family}: a node index is out of range")
        if not any(link.b is None for link in self.links):
            raise ValueError(f"{self.family}: no path to the ambient (no steady state)")

    @property
    def n(self) -> int:
        return len(self.nodes)

    def constant(self) -> Network:
        """The same network with every coefficient frozen at its T0 value."""
        return replace(self, links=tuple(replace(link, slope=0.0) for link in self.links),
                       tec=replace(self.tec, alpha_slope=0.0, r_exponent=0.0, k_slope=0.0))

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["model"] = "foreign-network"
        return d


Rhs = Callable[[Sequence[float], float, float, float], list[float]]


def make_rhs(net: Network) -> Rhs:
    """``rhs(x, current, q_laser, t_amb) -> dx/dt``: ``x`` holds the node temperatures (°C),
    shape (n,), then the sensor's lagged reading where the sensor has a lag, shape (n + 1,)."""
    n = net.n
    inv_c = [1.0 / c for c in net.c]
    links = [(ln.a, -1 if ln.b is None else ln.b, ln.g, ln.slope) for ln in net.links]
    tec = net.tec
    cold, hot = tec.cold, tec.hot
    a0, sa, r0, rn, k0, sk = tec.alpha, tec.alpha_slope, tec.r, tec.r_exponent, tec.k, tec.k_slope
    load = net.load
    lag, s_node = net.sensor.lag_s, net.sensor.node
    rng = range(n)

    def rhs(x: Sequence[float], i: float, q: float, ta: float) -> list[float]:
        p = [0.0] * n
        for a, b, g, s in links:
            xa = x[a]
            xb = ta if b < 0 else x[b]
            if s:
                g = g * (1.0 + s * (0.5 * (xa + xb) - T0_C))
            f = g * (xb - xa)
            p[a] += f
            if b >= 0:
                p[b] -= f
        tc, th = x[cold], x[hot]
        tbar = 0.5 * (tc + th)
        f = k0 * (1.0 + sk * (tbar - T0_C)) * (th - tc)
        r = r0 * ((tbar + ZERO_C_IN_K) / T0_K) ** rn if rn else r0
        joule = 0.5 * i * i * r
        p[cold] += f + a0 * (1.0 + sa * (tc - T0_C)) * i * (tc + ZERO_C_IN_K) + joule
        p[hot] += -f - a0 * (1.0 + sa * (th - T0_C)) * i * (th + ZERO_C_IN_K) + joule
        p[load] += q
        d = [p[k] * inv_c[k] for k in rng]
        if lag:
            d.append((x[s_node] - x[n]) / lag)
        return d

    return rhs


def terminal_voltage(net: Network, temps: Sequence[float], current: float) -> float:
    """V (volts) across the module at node temperatures ``temps`` (°C, shape (n,))."""
    tec = net.tec
    tc, th = temps[tec.cold], temps[tec.hot]
    tbar = 0.5 * (tc + th)
    r = tec.r * ((tbar + ZERO_C_IN_K) / T0_K) ** tec.r_exponent
    emf = tec.alpha * ((1.0 + tec.alpha_slope * (tc - T0_C)) * (tc + ZERO_C_IN_K)
                       - (1.0 + tec.alpha_slope * (th - T0_C)) * (th + ZERO_C_IN_K))
    return current * r + emf


def _newton(f: Callable[[np.ndarray], np.ndarray], x0: np.ndarray, what: str,
            tol: float = 1e-12, max_iter: int = 80) -> np.ndarray:
    """Newton's method with a central-difference Jacobian and a step cap of 20 K (the balances
    are smooth; the cap keeps a first step from a far guess out of the laws' nonsense range)."""
    x = np.array(x0, dtype=float)
    for _ in range(max_iter):
        fx = f(x)
        if not np.all(np.isfinite(fx)):
            break
        if np.max(np.abs(fx)) < tol:
            return x
        jac = np.empty((len(fx), len(x)))
        for k in range(len(x)):
            e = np.zeros(len(x))
            e[k] = 1e-6
            jac[:, k] = (f(x + e) - f(x - e)) / 2e-6
        step = np.linalg.solve(jac, -fx)
        x = x + step * min(1.0, 20.0 / max(float(np.max(np.abs(step))), 1e-300))
    raise RuntimeError(f"{what} did not converge")


def heat_balance(net: Network, current: float, q_laser: float, t_amb: float
                 ) -> Callable[[np.ndarray], np.ndarray]:
    """``f(temps) -> net heat into each node`` (W), shape (n,) -> (n,); zero at a steady state."""
    rhs = make_rhs(replace(net, sensor=Sensor(net.sensor.node)))
    c = np.asarray(net.c)
    return lambda t: np.asarray(rhs(list(t), current, q_laser, t_amb)) * c


def steady_state(net: Network, current: float, q_laser: float | None = None,
                 t_amb: float | None = None) -> np.ndarray:
    """Node temperatures (°C), shape (n,), at rest under a constant ``current``."""
    q = net.q_laser if q_laser is None else q_laser
    ta = net.t_amb if t_amb is None else t_amb
    return _newton(heat_balance(net, current, q, ta), np.full(net.n, ta), "steady state")


def holding_state(net: Network, tc: float, q_laser: float | None = None,
                  t_amb: float | None = None) -> tuple[float, np.ndarray]:
    """(holding current A, node temperatures °C shape (n,)) of the steady state with the sensor's
    node at ``tc``: one Newton solve for the temperatures and the current together."""
    q = net.q_laser if q_laser is None else q_laser
    ta = net.t_amb if t_amb is None else t_amb
    s = net.sensor.node
    n = net.n

    def f(x: np.ndarray) -> np.ndarray:
        bal = heat_balance(net, float(x[n]), q, ta)(x[:n])
        return np.append(bal, x[s] - tc)

    x = _newton(f, np.append(np.full(n, tc), 0.0), f"holding {tc} °C")
    current = float(x[n])
    if abs(current) > DRIVE_LIMIT_A:
        raise ValueError(f"holding {tc} °C needs {current:+.2f} A, beyond ±{DRIVE_LIMIT_A} A")
    return current, x[:n]


def jacobian(net: Network, temps: Sequence[float] | np.ndarray, current: float) -> np.ndarray:
    """d(dT/dt)/dT (1/s) of the heat network at node temperatures ``temps`` (°C), shape (n, n),
    by central differences (the sensor lag left out)."""
    rhs = make_rhs(replace(net, sensor=Sensor(net.sensor.node)))
    x0 = np.asarray(temps, dtype=float)
    jac = np.empty((net.n, net.n))
    for k in range(net.n):
        e = np.zeros(net.n)
        e[k] = 1e-5
        jac[:, k] = (np.asarray(rhs(list(x0 + e), current, net.q_laser, net.t_amb))
                     - np.asarray(rhs(list(x0 - e), current, net.q_laser, net.t_amb))) / 2e-5
    return jac


def time_constants(net: Network, current: float = 0.0) -> np.ndarray:
    """Time constants (s) of the heat network linearised at the steady state of ``current``,
    ascending, shape (n,) (the sensor lag, where there is one, is ``net.sensor.lag_s`` on top)."""
    jac = jacobian(net, steady_state(net, current), current)
    return np.sort(-1.0 / np.linalg.eigvals(jac).real)


def choose_substeps(net: Network, dt: float) -> int:
    """RK4 steps per period so that each is at most ``STEP_PER_TAU`` of the fastest local time
    scale, 1/max|eigenvalue| of the Jacobian, over the operating range (every node at −5, 25 or
    85 °C, current −1.5, 0 or +1.5 A: the T-dependent coefficients and the Peltier term move it;
    heating may have no steady state at all, so these are not equilibria)."""
    fastest = max(float(np.max(np.abs(np.linalg.eigvals(jacobian(net, [t] * net.n, i)))))
                  for t in (-5.0, T0_C, 85.0) for i in (-DRIVE_LIMIT_A, 0.0, DRIVE_LIMIT_A))
    if net.sensor.lag_s:
        fastest = max(fastest, 1.0 / net.sensor.lag_s)
    return max(1, math.ceil(dt * fastest / STEP_PER_TAU))


class ForeignPlant:
    """One module of a foreign family, stepped at a fixed period ``dt`` (s); satisfies
    :class:`tecctl.plant.protocol.ModulePlant`.

    The state ``x`` is a list: node temperatures (°C), shape (n,), then the sensor's lagged
    reading where the sensor has a lag. Starts at rest under zero current.
    """

    def __init__(self, network: Network, dt: float = 0.01, substeps: int | None = None) -> None:
        self.network = network
        self.dt = dt
        self.q_laser = network.q_laser
        self.t_amb = network.t_amb
        self.noise_k = network.noise_k
        self.substeps = choose_substeps(network, dt) if substeps is None else substeps
        self._rhs = make_rhs(network)
        self._lagged = network.sensor.lag_s > 0
        self._delay: deque[float] = deque(maxlen=network.sensor.dead_steps + 1)
        self.time = 0.0
        self.x: list[float] = []
        self._set_rest(steady_state(network, 0.0))

    def _set_rest(self, temps: np.ndarray) -> None:
        """Nodes at ``temps``; the sensor's lag and delay line settled on its node."""
        self.x = [float(v) for v in temps]
        reading = self.x[self.network.sensor.node]
        if self._lagged:
            self.x.append(reading)
        self._delay.clear()
        self._delay.extend([reading] * self._delay.maxlen)  # type: ignore[operator]
        self.time = 0.0

    @property
    def temperatures(self) -> list[float]:
        """Node temperatures (°C), shape (n,), in ``network.nodes`` order."""
        return self.x[:self.network.n]

    def reset(self, tc: float) -> None:
        net = self.network
        s = net.sensor.node
        others = [k for k in range(net.n) if k != s]
        balance = heat_balance(net, 0.0, self.q_laser, self.t_amb)

        def f(y: np.ndarray) -> np.ndarray:
            t = np.empty(net.n)
            t[s] = tc
            t[others] = y
            return balance(t)[others]

        y = _newton(f, np.full(len(others), tc), f"rest around {tc} °C")
        temps = np.empty(net.n)
        temps[s] = tc
        temps[others] = y
        self._set_rest(temps)

    def settle(self, tc: float) -> float:
        current, temps = holding_state(self.network, tc, self.q_laser, self.t_amb)
        self._set_rest(temps)
        return current

    def step(self, current: float, duration: float | None = None) -> list[float]:
        n = 1 if duration is None else max(1, round(duration / self.dt))
        rhs, q, ta, i = self._rhs, self.q_laser, self.t_amb, float(current)
        h = self.dt / self.substeps
        h2, h6 = 0.5 * h, h / 6.0
        x = self.x
        m = len(x)
        idx = range(m)
        sensor = self.network.sensor.node if not self._lagged else self.network.n
        push = self._delay.append
        for _ in range(n):
            for _ in range(self.substeps):
                k1 = rhs(x, i, q, ta)
                k2 = rhs([x[j] + h2 * k1[j] for j in idx], i, q, ta)
                k3 = rhs([x[j] + h2 * k2[j] for j in idx], i, q, ta)
                k4 = rhs([x[j] + h * k3[j] for j in idx], i, q, ta)
                x = [x[j] + h6 * (k1[j] + 2.0 * (k2[j] + k3[j]) + k4[j]) for j in idx]
            push(x[sensor])
        self.x = x
        self.time += n * self.dt
        return self.temperatures

    def measured_tc(self) -> float:
        return self._delay[0]

    def derivatives(self, current: float) -> list[float]:
        """dx/dt (K/s) at the present state under ``current``, shape like ``x``."""
        return self._rhs(self.x, float(current), self.q_laser, self.t_amb)

    def truth(self, current: float) -> dict[str, float]:
        # ``tc`` is the true temperature of the node the thermistor sits on (what a controller is
        # asked to hold: the laser's wavelength is set through the thermistor setpoint, and a
        # steady chip-to-thermistor gradient is part of that calibration); ``laser`` the chip.
        laser, tm, th = self.network.roles
        s = self.network.sensor.node
        x = self.x
        return {"tc": x[s], "tm": x[tm], "th": x[th], "laser": x[laser], "q_load": self.q_laser,
                "dtc_dt": self.derivatives(current)[s]}

    def terminal_voltage(self, current: float) -> float:
        return terminal_voltage(self.network, self.x, current)

    def snapshot(self) -> tuple[tuple[float, ...], tuple[float, ...], float, float, float]:
        """(state, delay line, time, q_laser, t_amb), all immutable."""
        return (tuple(self.x), tuple(self._delay), self.time, self.q_laser, self.t_amb)

    def restore(self, snapshot: tuple[tuple[float, ...], tuple[float, ...], float, float, float]
                ) -> None:
        x, delay, self.time, self.q_laser, self.t_amb = snapshot
        self.x = list(x)
        self._delay.clear()
        self._delay.extend(delay)

    def set_parameters(self, network: Network) -> None:
        """Carry on from the present state with ``network``'s coefficients (an aging module,
        :mod:`tecctl.plant.aging`: same nodes and sensor, so the state and delay line still fit;
        the substeps stay those chosen for the module as built, which aging only slows)."""
        if network.n != self.network.n or network.sensor != self.network.sensor:
            raise ValueError("set_parameters: the network's nodes and sensor must not change")
        self.network = network
        self._rhs = make_rhs(network)

    def describe(self) -> dict[str, Any]:
        return {**self.network.to_dict(), "integration_substeps": self.substeps,
                "time_constants_s": [round(float(t), 4) for t in time_constants(self.network)]}
