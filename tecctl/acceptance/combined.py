"""Combined checks: a Hotelling T² distance over a group of physical measurements that share a
physical cause, against the golden modules' mean and covariance.

A defect moves a measurement against the others it is physically tied to (a weak heat sink raises
the sink's Joule gain, a weak cold-side bond the object's, each against the TEC's resistance),
and a family's healthy spread is correlated (every Joule gain scales with R): one box per
measurement misses a defect that a distance in the group's own metric sees. A spec's
``[combined.<name>]`` table::

    [combined.hot_side]
    measurements = ["tec_resistance_ohm", "sink_joule_gain_k_per_a2"]
    log = [true, true]             # per measurement: compared in log space (a multiplicative spread)
    mean = [0.12, 0.25]            # the golden modules' mean of the (log) values, shape (p,)
    covariance = [[...], ...]      # their sample covariance (ddof 1), shape (p, p)
    max_t2 = 56.3                  # the limit on T² = (x − mean)ᵀ covariance⁻¹ (x − mean)
    golden_modules = 10            # n, what the limit was derived for (documentation)
    false_reject = 5e-4            # the limit's false-reject probability per module (documentation)

The limit (:func:`t2_limit`) is the prediction bound for one new module from the same normal
population as n golden modules: ``n (n − p) T² / (p (n − 1) (n + 1))`` is F(p, n − p), so
``max_t2 = p (n − 1) (n + 1) / (n (n − p)) · F⁻¹(1 − false_reject; p, n − p)`` — the price of a
covariance estimated from only n modules is in the F quantile, not in a hand-picked factor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from tecctl.acceptance.physical import MEASUREMENTS
from tecctl.errors import ConfigError

_KEYS = {"measurements", "log", "mean", "covariance", "max_t2", "golden_modules", "false_reject"}


@dataclass(frozen=True)
class CombinedCheck:
    """One group's T² check; ``mean`` shape (p,), ``covariance`` shape (p, p), both of the
    transformed values (log where ``log`` says so)."""

    measurements: tuple[str, ...]
    log: tuple[bool, ...]
    mean: tuple[float, ...]
    covariance: tuple[tuple[float, ...], ...]
    max_t2: float
    golden_modules: int | None = None
    false_reject: float | None = None

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CombinedCheck:
        return cls(measurements=tuple(d["measurements"]), log=tuple(d["log"]),
                   mean=tuple(d["mean"]), covariance=tuple(tuple(r) for r in d["covariance"]),
                   max_t2=float(d["max_t2"]), golden_modules=d.get("golden_modules"),
                   false_reject=d.get("false_reject"))

    def t2(self, measured: dict[str, float | None]) -> float | None:
        """T² of one module's measurements; None when one is missing or its log undefined (not
        a positive number): the check is then skipped, never passed."""
        x = []
        for key, in_log in zip(self.measurements, self.log, strict=True):
            v = measured.get(key)
            if v is None or not math.isfinite(v) or (in_log and v <= 0.0):
                return None
            x.append(math.log(v) if in_log else v)
        d = np.asarray(x) - np.asarray(self.mean)
        return float(d @ np.linalg.solve(np.asarray(self.covariance), d))


def t2_limit(p: int, n: int, false_reject: float) -> float:
    """The T² limit for one new module against n golden ones in p measurements at a
    ``false_reject`` probability (normal population; see the module docstring)."""
    from scipy import stats

    if not n > p >= 1 or not 0.0 < false_reject < 1.0:
        raise ValueError(f"need n > p >= 1 and 0 < false_reject < 1, got n={n}, p={p}, "
                         f"false_reject={false_reject}")
    return p * (n - 1) * (n + 1) / (n * (n - p)) * float(
        stats.f.ppf(1.0 - false_reject, p, n - p))


def golden_check(values: list[dict[str, float | None]], measurements: list[str],
                 log: list[bool], false_reject: float,
                 scatter_sd: dict[str, float] | None = None) -> CombinedCheck:
    """The check of one group from the golden modules' measurements (``values``, one dict per
    module): their mean and sample covariance and the limit of :func:`t2_limit`.

    :param scatter_sd: measurement -> the sd (its units) of the measurement's own scatter on
        one module, added to the covariance's diagonal as an independent variance (the golden
        sweeps share one profile and noise seed, so their spread leaves it out; in log space
        it is taken relative to the golden mean). More variance: fewer rejects, never more.
    """
    x = np.array([[math.log(float(v[k])) if lg else float(v[k])  # type: ignore[arg-type]
                   for k, lg in zip(measurements, log, strict=True)] for v in values])
    n, p = x.shape
    cov = np.atleast_2d(np.cov(x.T, ddof=1))
    for j, (k, lg) in enumerate(zip(measurements, log, strict=True)):
        sd = (scatter_sd or {}).get(k, 0.0)
        if lg:  # relative to the measurement's golden (geometric) mean
            sd /= math.exp(float(x[:, j].mean()))
        cov[j, j] += sd * sd
    return CombinedCheck(measurements=tuple(measurements), log=tuple(log),
                         mean=tuple(float(m) for m in x.mean(axis=0)),
                         covariance=tuple(tuple(float(c) for c in row) for row in cov),
                         max_t2=t2_limit(p, n, false_reject), golden_modules=n,
                         false_reject=false_reject)


def _fail(where: str, what: str) -> ConfigError:
    return ConfigError(f"{where}: {what}")


def _numbers(v: Any, n: int, key: str, where: str) -> tuple[float, ...]:
    if not isinstance(v, list) or len(v) != n or not all(
            isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)
            for x in v):
        raise _fail(where, f"{key} must be a list of {n} finite numbers, got {v!r}")
    return tuple(float(x) for x in v)


def parse_combined(table: Any, source: str) -> dict[str, CombinedCheck]:
    """The spec's ``[combined]`` table: one :class:`CombinedCheck` per sub-table, each validated
    (unknown keys, shapes, a symmetric positive-definite covariance, a positive limit)."""
    if not isinstance(table, dict):
        raise ConfigError(f"acceptance spec {source}: [combined] must be a table of tables")
    out: dict[str, CombinedCheck] = {}
    for name, t in table.items():
        where = f"acceptance spec {source}: [combined.{name}]"
        if not isinstance(t, dict):
            raise _fail(where, "must be a table")
        bad = set(t) - _KEYS
        if bad:
            raise _fail(where, f"unknown keys {', '.join(sorted(bad))} (known: "
                               f"{', '.join(sorted(_KEYS))})")
        missing = {"measurements", "log", "mean", "covariance", "max_t2"} - set(t)
        if missing:
            raise _fail(where, f"missing {', '.join(sorted(missing))}")
        names = t["measurements"]
        if not isinstance(names, list) or not names or not all(isinstance(k, str)
                                                               for k in names):
            raise _fail(where, f"measurements must be a list of names, got {names!r}")
        unknown = [k for k in names if k not in MEASUREMENTS]
        if unknown or len(set(names)) != len(names):
            raise _fail(where, f"measurements must be distinct names of "
                               f"{', '.join(MEASUREMENTS)}; got {names!r}")
        p = len(names)
        log = t["log"]
        if not isinstance(log, list) or len(log) != p or not all(isinstance(b, bool)
                                                                 for b in log):
            raise _fail(where, f"log must be a list of {p} true/false, got {log!r}")
        mean = _numbers(t["mean"], p, "mean", where)
        rows = t["covariance"]
        if not isinstance(rows, list) or len(rows) != p:
            raise _fail(where, f"covariance must be {p} rows of {p} numbers")
        cov = tuple(_numbers(r, p, "each covariance row", where) for r in rows)
        c = np.asarray(cov)
        if not np.allclose(c, c.T, rtol=1e-9, atol=0.0) or np.linalg.eigvalsh(c).min() <= 0:
            raise _fail(where, "covariance must be symmetric positive definite")
        limit = t["max_t2"]
        if isinstance(limit, bool) or not isinstance(limit, int | float) or not (
                math.isfinite(limit) and limit > 0):
            raise _fail(where, f"max_t2 must be a positive number, got {limit!r}")
        n = t.get("golden_modules")
        if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n <= p):
            raise _fail(where, f"golden_modules must be an integer above {p}, got {n!r}")
        fr = t.get("false_reject")
        if fr is not None and (isinstance(fr, bool) or not isinstance(fr, int | float)
                               or not 0.0 < fr < 1.0):
            raise _fail(where, f"false_reject must be in (0, 1), got {fr!r}")
        out[str(name)] = CombinedCheck(measurements=tuple(names), log=tuple(log), mean=mean,
                                       covariance=cov, max_t2=float(limit), golden_modules=n,
                                       false_reject=None if fr is None else float(fr))
    return out
