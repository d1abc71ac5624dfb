"""Several modules swept at once by one process (``tecctl excite --module A,B,C``): a station.

Modules sit on **buses**: the modules whose drivers name the same port share it (MeCom boards
at their own addresses on one RS-485 line); every other module is a bus of its own (its own
port, or a simulator). A bus carries one transaction at a time, so its modules take turns: the
loop's period is the profile's sample period, and a bus is accepted only when the sum of its
modules' :meth:`~tecctl.driver.Driver.cycle_cost_s` fits the share of a period a link may take
(:data:`tecctl.control.period.LINK_BUDGET_FRACTION`, the ``--period auto`` ladder's rule);
otherwise the error says how many modules the port carries and the fastest period of the ladder
that would carry them. Within a period the modules' turns are spread evenly (module j of n acts
at ``j/n`` of the period), so each module's samples stay on its own fixed grid and a module's
transactions never wait behind another's. Separate buses run at the same time, one thread each
(their links are independent; a thread blocks on its own port).

Each module runs exactly the single-module loop (:func:`tecctl.sweep.sweep_steps`, a designed
profile's probe :func:`tecctl.design.probe_steps`), writes its own log (``OUT/<serial>``) and its
own entry in the calibration record. A designed profile (``line``) probes every module at
once, designs each module's sweep from its own probe, then sweeps them all at once.

Safety, per module: every reading goes through the module's own driver (its Tc window, its
runaway watch). A module that fails (its link lost, a limit trip, too many late samples) has its
output disabled at once and its log kept, marked incomplete; the others sweep on — one bad module
does not scrap a station's batch — and the call ends with :class:`ModulesFailed` naming it. An
interrupt (Ctrl-C, SIGTERM) or an unexpected error stops every bus; every path out of
:func:`sweep_station` closes every driver, which disables its output.
"""

from __future__ import annotations

import contextlib
import gc
import heapq
import logging
import math
import threading
from collections.abc import Callable, Generator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tecctl.errors import ConfigError, DatabaseError, DriverError, LimitTrip, TecctlError
from tecctl.sweep import SLOT, START, At, Step

if TYPE_CHECKING:
    from tecctl.api import DriverSpec
    from tecctl.clock import Clock
    from tecctl.log.writer import LogWriter
    from tecctl.profiles import Profile

log = logging.getLogger(__name__)

#: ``progress(module, samples_done, samples_total, sample, current_a)`` of one module
StationProgress = Callable[[str, int, int, Any, float], None]
Say = Callable[[str], None]


class ModulesFailed(TecctlError):
    """Some modules of a station sweep failed (the others completed); the exit code is the first
    failure's (3 a driver or link fault, 4 a safety trip, ...)."""

    def __init__(self, message: str, exit_code: int, summary: StationSummary) -> None:
        super().__init__(message)
        self.exit_code = exit_code
        self.summary = summary


@dataclass
class StationModule:
    """One module of the station and how its sweep went."""

    serial: str
    spec: DriverSpec
    driver: Any
    bus: str
    writer: LogWriter | None = None
    profile: Profile | None = None
    probe_s: float = 0.0
    samples: int = 0
    duration_s: float = 0.0
    complete: bool = False
    error: BaseException | None = None
    reason: str = "interrupted"
    record_run: int | None = None
    log: Path | None = None

    @property
    def alive(self) -> bool:
        return self.error is None

    def fail(self, exc: BaseException) -> None:
        if self.error is None:
            self.error = exc
            self.reason = _reason(exc)

    def to_dict(self) -> dict[str, Any]:
        late = None if self.writer is None else self.writer.late_samples
        return {"module": self.serial, "log": None if self.log is None else str(self.log),
                "bus": self.bus, "samples": self.samples, "duration_s": round(self.duration_s, 3),
                "probe_s": round(self.probe_s, 3), "late_samples": late,
                "complete": self.complete, "error": None if self.complete else self.reason,
                "record_run": self.record_run}


@dataclass
class StationBus:
    """Modules sharing one link, their summed cycle cost (s) and the share of a period the link
    may take (s)."""

    name: str
    modules: list[StationModule]
    cycle_cost_s: float
    budget_s: float

    def to_dict(self) -> dict[str, Any]:
        return {"bus": self.name, "modules": [m.serial for m in self.modules],
                "cycle_cost_ms": 1e3 * self.cycle_cost_s, "budget_ms": 1e3 * self.budget_s}


@dataclass
class StationSummary:
    """What :func:`sweep_station` did. ``to_dict()`` is ``tecctl excite --json`` for several
    modules (command ``excite station``)."""

    out: Path
    driver: str
    profile: str
    period_s: float
    modules: list[StationModule]
    buses: list[StationBus] = field(default_factory=list)

    @property
    def complete(self) -> bool:
        return all(m.complete for m in self.modules)

    @property
    def failed(self) -> list[StationModule]:
        return [m for m in self.modules if not m.complete]

    def to_dict(self) -> dict[str, Any]:
        return {"out": str(self.out), "driver": self.driver, "profile": self.profile,
                "period_s": self.period_s, "complete": self.complete,
                "failed": len(self.failed), "modules": [m.to_dict() for m in self.modules],
                "buses": [b.to_dict() for b in self.buses]}


def _reason(exc: BaseException) -> str:
    """A log's ``end_reason`` for how a module's sweep ended (what ``api.sweep`` writes)."""
    if isinstance(exc, LimitTrip):
        return f"limit trip: {exc}"
    if isinstance(exc, TecctlError):
        return f"{type(exc).__name__}: {exc}"
    if isinstance(exc, KeyboardInterrupt):
        return str(getattr(exc, "reason", None) or "interrupted (Ctrl-C)")
    return f"unexpected {type(exc).__name__}: {exc}"


# -- the bus loop -------------------------------------------------------------------------------
class MetaWrites:
    """The modules' run-boundary ``meta.json`` writes (durable: fsynced, each a few to tens of ms
    on a busy disk), done in order by a thread of their own: in a module's turn they would hold
    up the turns of the others on its bus. :meth:`close` waits for every one and raises the
    first that failed."""

    def __init__(self) -> None:
        import queue

        self._queue: queue.Queue[tuple[Path, str] | None] = queue.Queue()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._serve, name="meta writes", daemon=True)
        self._thread.start()

    def __call__(self, path: Path, text: str) -> None:
        if self._error is not None:
            raise self._error
        self._queue.put((path, text))

    def _serve(self) -> None:
        from tecctl.durable import atomic_write_text

        while (item := self._queue.get()) is not None:
            try:
                if self._error is None:
                    atomic_write_text(*item)
            except BaseException as exc:  # raised in the module's next write, or at close
                self._error = exc

    def close(self) -> None:
        self._queue.put(None)
        self._thread.join()
        if self._error is not None:
            raise self._error


def _disable(module: StationModule) -> None:
    """Output off now, for a module that failed (its driver's close does it again at the end).
    Sent once, without retries: its link has just failed its retries, and every retry would
    hold up the other modules on the bus (a lost reply to the off command does not mean the
    board did not hear it)."""
    drv = module.driver
    if isinstance(getattr(drv, "retries", None), int):
        drv.retries = 0
    try:
        drv.disable_output()
    except DriverError as exc:  # the link may be what failed; the board's watchdog remains
        log.warning("%s: could not disable the output: %s", module.serial, exc)


def run_bus(programs: list[tuple[StationModule, Generator[Step, float, Any]]], clock: Clock,
            period: float, stop: threading.Event | None = None) -> dict[str, Any]:
    """Run the modules' steps on one bus until every one has finished or failed; returns each
    module's result by serial (a failed module's is absent, its error in ``module.error``).

    Module j of n acts on its own grid, ``j/n`` of a period after the bus's start: its first
    :data:`~tecctl.sweep.SLOT` there, every later SLOT one period after its previous turn,
    :data:`~tecctl.sweep.START` the turn after (the run's first sample), ``At(t)`` at ``t``. The
    turns are taken in time order on the bus's one clock. A module whose steps raise an
    :class:`Exception` fails alone (output disabled at once); anything else (an interrupt)
    ends the bus at once and propagates. ``stop`` (set by another bus's thread) ends it too."""
    n = len(programs)
    origin = clock.now()
    heap: list[tuple[float, int]] = []
    last: dict[int, float] = {}
    results: dict[str, Any] = {}
    gens = {j: gen for j, (_, gen) in enumerate(programs)}

    def due(j: int, step: Step) -> float:
        if isinstance(step, At):
            return step.t
        if step == SLOT:
            return last[j] + period if j in last else origin + j * period / n
        raise ValueError(f"unknown step {step!r}")

    def advance(j: int, value: float | None) -> None:
        module, gen = programs[j]
        try:
            step = next(gen) if value is None else gen.send(value)
            while step == START:  # the run's first sample: this module's next turn
                step = gen.send(last[j] + period)
        except StopIteration as done:
            results[module.serial] = done.value
            del gens[j]
            return
        except Exception as exc:
            module.fail(exc)
            log.warning("%s failed: %s", module.serial, exc)
            del gens[j]
            _disable(module)
            return
        heapq.heappush(heap, (due(j, step), j))

    try:
        for j in range(n):
            advance(j, None)
        while heap:
            if stop is not None and stop.is_set():
                break
            t, j = heapq.heappop(heap)
            clock.sleep_until(t)
            last[j] = t
            advance(j, t)
    finally:
        for j, gen in list(gens.items()):  # stopped early: each program's own cleanup runs
            try:
                gen.close()
            except Exception as exc:
                log.warning("%s: %s while stopping", programs[j][0].serial, exc)
    return results


def run_buses(buses: list[StationBus], programs: dict[str, Generator[Step, float, Any]],
              period: float) -> dict[str, Any]:
    """:func:`run_bus` on every bus that has a program, at the same time (one thread a bus;
    one bus runs in the calling thread). An interrupt or an unexpected error in any bus stops
    them all and is raised here, once every thread has ended."""
    work = [(b, [(m, programs[m.serial]) for m in b.modules if m.serial in programs])
            for b in buses]
    work = [(b, p) for b, p in work if p]
    results: dict[str, Any] = {}
    if len(work) == 1:
        _, progs = work[0]
        results.update(run_bus(progs, progs[0][0].driver.clock, period))
        return results
    stop = threading.Event()
    raised: list[BaseException] = []

    def serve(progs: list[tuple[StationModule, Generator[Step, float, Any]]]) -> None:
        try:
            results.update(run_bus(progs, progs[0][0].driver.clock, period, stop))
        except BaseException as exc:  # carried to the main thread
            raised.append(exc)
            stop.set()

    threads = [threading.Thread(target=serve, args=(p,), name=f"bus {b.name}", daemon=True)
               for b, p in work]
    try:
        for th in threads:
            th.start()
        for th in threads:
            while th.is_alive():
                th.join(0.1)  # short joins: Ctrl-C and SIGTERM reach the main thread
    finally:
        stop.set()
        for th in threads:
            th.join(10.0)  # a bus ends within one request's retries
    if raised:
        raise raised[0]
    return results


# -- the station --------------------------------------------------------------------------------
def plan_buses(modules: list[StationModule], period: float) -> list[StationBus]:
    """Group the modules by the port their drivers name and check every bus carries its modules
    at ``period`` (ConfigError otherwise, saying what would). The drivers of one bus share the
    first one's clock (their transactions are ordered on it)."""
    from tecctl.control.period import LINK_BUDGET_FRACTION, PERIOD_LADDER, link_name

    groups: dict[str, list[StationModule]] = {}
    for m in modules:
        port = getattr(m.driver, "port", None)
        groups.setdefault(str(port) if port else f"{m.serial} (own link)", []).append(m)
    buses = []
    budget = LINK_BUDGET_FRACTION * period
    for name, members in groups.items():
        first = members[0].driver
        if len(members) > 1:
            if not getattr(first, "share_port", False):
                raise ConfigError(f"driver {members[0].spec.name!r} cannot put several modules "
                                  f"on one port ({name}): give each module its own --port")
            for m in members[1:]:
                m.driver.clock = first.clock
            # a request waits for its reply at most one module's turn (a period's n-th): a
            # module that stops answering then holds up the others on its line by its own
            # turns, not by the driver's stand-alone timeout (0.25 s on MeCom, 2.5 periods)
            for m in members:
                if "timeout" not in m.spec.link:
                    m.driver.timeout = min(m.driver.timeout, period / len(members))
        cost = sum(float(m.driver.cycle_cost_s()) for m in members)
        if cost > budget + 1e-12:
            each = cost / len(members)
            fit = max(0, math.floor(budget / each + 1e-9)) if each > 0 else len(members)
            need = next((p for p in PERIOD_LADDER if LINK_BUDGET_FRACTION * p >= cost), None)
            raise ConfigError(
                f"{len(members)} modules on {name} ({link_name(members[0].spec.name, first)}) "
                f"need {1e3 * cost:.1f} ms of the link a cycle together; a {1e3 * period:g} ms "
                f"sweep period lets the link take {1e3 * budget:.0f} ms: put at most {fit} "
                "modules on one port (more ports, or a faster baud)"
                + (f", or a profile sampled at {need:g} s" if need is not None else ""))
        for m in members:
            m.bus = name
        buses.append(StationBus(name, members, cost, budget))
    return buses


def sweep_station(specs: list[DriverSpec], profile: str, out: str | Path, *,
                  seed: int | None = None, duration: float | None = None, force: bool = False,
                  check: bool = True, station: str | None = None, lot: str | None = None,
                  record: Any = "default", progress: StationProgress | None = None,
                  say: Say | None = None) -> StationSummary:
    """Sweep every module of ``specs`` (one :class:`~tecctl.api.DriverSpec` each, with its
    serial) at once through ``profile``, each into ``OUT/<serial>`` and the calibration record
    (``record`` as :func:`tecctl.api.sweep` takes it). See the module docstring.

    :returns: the :class:`StationSummary` when every module completed.
    :raises ModulesFailed: some modules failed (their logs kept, marked incomplete; the summary
        is the exception's ``summary``).
    """
    from tecctl.api import _record_db, _stderr
    from tecctl.control.period import require_sweep_period
    from tecctl.db import sweep_sha256, try_record
    from tecctl.design import choose_profile, design_profile, probe_steps
    from tecctl.log.writer import LogWriter
    from tecctl.sweep import SENSOR_COLUMNS, sweep_steps

    say = say or _stderr
    out = Path(out)
    if duration is not None and not duration > 0:
        raise ConfigError("--duration must be positive")
    serials = [s.module for s in specs]
    if any(sn is None for sn in serials) or len(set(serials)) != len(serials):
        raise ConfigError("a station sweep needs one distinct --module serial per module")
    if len({s.name for s in specs}) != 1:
        raise ConfigError("a station sweep drives one kind of driver")
    spec0 = specs[0]
    limits, name, cls = spec0.limits, spec0.name, spec0.cls
    chosen = choose_profile(profile, seed=seed, duration=duration, max_current=limits.current_a)
    doc, source, period = chosen.doc, chosen.source, chosen.period
    prof_name, prof_seed = chosen.name, chosen.seed
    common, designed = chosen.profile, chosen.profile is None
    modules = [StationModule(str(s.module), s, s.build(seed=prof_seed), bus="") for s in specs]
    for m in modules:
        require_sweep_period(m.driver, period, name)  # each module's own link first
    buses = plan_buses(modules, period)
    summary = StationSummary(out, name, prof_name, period, modules, buses)
    with _record_db(record) as db:
        try:
            for m in modules:
                meta = {"kind": "sweep", "module": m.serial, "driver": name,
                        "preset": m.spec.preset if cls.simulated else None,
                        "defect": m.spec.link.get("defect"), "profile": prof_name,
                        "profile_source": source, "profile_seed": prof_seed,
                        "sample_period_s": period, "limits": limits.__dict__,
                        "station_bus": m.bus,
                        "station_modules": [x.serial for x in modules]}
                m.writer = LogWriter(out / m.serial, meta, with_truth=cls.simulated, force=force,
                                     extra_columns=list(SENSOR_COLUMNS))
                m.profile = common
        except BaseException:
            for m in modules:
                if m.writer is not None:
                    m.writer.discard()
            raise
        metas = MetaWrites()
        for m in modules:
            assert m.writer is not None
            m.writer.meta_writer = metas
        # what exists now (imports, profiles, drivers) leaves the collector's generations: a
        # full collection among them would pause every bus for milliseconds mid-period
        gc.collect()
        gc.freeze()
        try:
            with contextlib.ExitStack() as stack:
                stack.callback(metas.close)  # outputs off first (LIFO), then the last writes
                stack.callback(gc.unfreeze)
                _open_all(modules, stack, check, say)
                if designed:
                    probes = run_buses(buses, {m.serial: probe_steps(m.driver, limits.current_a,
                                                                     period)
                                               for m in modules if m.alive}, period)
                    for m in modules:
                        if m.serial not in probes:
                            continue
                        probe = probes[m.serial]
                        m.probe_s = probe.duration_s
                        assert m.writer is not None
                        m.writer.meta["probe"] = probe.to_dict()
                        try:
                            m.profile, design = design_profile(doc, source, probe,
                                                               limits.current_a, seed=prof_seed,
                                                               duration=duration)
                        except TecctlError as exc:
                            m.fail(exc)
                            continue
                        m.writer.meta["design"] = design
                programs = {m.serial: sweep_steps(m.driver, m.profile, m.writer,
                                                  progress=_progress(m, progress))
                            for m in modules if m.alive and m.profile is not None
                            and m.writer is not None}
                swept = run_buses(buses, programs, period)
                for m in modules:
                    if m.serial in swept:
                        m.samples, m.duration_s = swept[m.serial].samples, swept[
                            m.serial].duration_s
                        m.complete, m.reason = True, "completed"
        except BaseException as exc:  # an interrupt or a bug: every unfinished module ends so
            for m in modules:
                if not m.complete:
                    m.fail(exc)
            raise
        finally:  # every driver is closed (outputs off) by now; logs closed, each recorded
            _close_and_record(modules, db, station, lot, prof_name, prof_seed, say,
                              try_record, sweep_sha256)
    lost = [m for m in modules if m.record_run is None and db is not None and m.log is not None]
    if lost:
        raise DatabaseError(f"{len(lost)} sweeps written under {out} but not recorded in the "
                            f"calibration record ({', '.join(m.serial for m in lost)})")
    if summary.failed:
        first = summary.failed[0]
        code = int(getattr(first.error, "exit_code", 1))
        raise ModulesFailed(
            f"{len(summary.failed)} of {len(modules)} modules failed: "
            + "; ".join(f"{m.serial}: {m.reason}" for m in summary.failed), code, summary)
    return summary


def _open_all(modules: list[StationModule], stack: contextlib.ExitStack, check: bool,
              say: Say) -> None:
    """Open every module's driver (its context on ``stack``: closing disables the output) and
    run its commissioning check; a module whose board does not open or fails the check fails
    alone."""
    from tecctl.api import check_board

    def named(serial: str) -> Say:
        return lambda line: say(f"{serial}: {line}")

    for m in modules:
        try:
            stack.enter_context(m.driver)
            assert m.writer is not None
            m.writer.meta["device"] = m.driver.describe()
            checked = check_board(m.driver, skip=not check, say=named(m.serial))
            if checked is not None:
                m.writer.meta["check"] = checked.to_dict()
        except Exception as exc:
            m.fail(exc)
            say(f"[yellow]{m.serial}: {_reason(exc)}[/]")


def _progress(m: StationModule, progress: StationProgress | None
              ) -> Callable[[int, Any, float], None] | None:
    if progress is None or m.profile is None:
        return None
    total = sum(len(r.current) for r in m.profile.runs)

    def show(n: int, s: Any, i: float) -> None:
        progress(m.serial, n, total, s, i)

    return show


def _close_and_record(modules: list[StationModule], db: Any, station: str | None,
                      lot: str | None, prof_name: str, prof_seed: int, say: Say,
                      try_record: Any, sweep_sha256: Any) -> None:
    """Close each module's log (a module that never took a sample leaves nothing) and record
    it, one entry per module."""
    for m in modules:
        w = m.writer
        if w is None:
            continue
        w.meta_writer = None  # the closing meta.json is written here, durably
        if not m.complete and w.n_samples == 0:
            w.discard()
            m.log = None
        else:
            w.close(m.complete, m.reason,
                    extra={"clamped_commands": m.driver.clamped_commands})
            m.log = w.path
        rid, why = try_record(db, "excite", serial=m.serial, station=station, lot=lot,
                              status="ok" if m.complete else "failed",
                              error=None if m.complete else m.reason, log_path=m.log,
                              log_sha256=None if m.log is None else sweep_sha256(m.log),
                              metrics={"samples": w.n_samples},
                              details={"driver": m.spec.name, "profile": prof_name,
                                       "profile_seed": prof_seed, "preset": w.meta["preset"],
                                       "station_bus": m.bus})
        m.record_run = rid
        if why is not None:
            say(f"[yellow]warning: {m.serial}'s sweep not recorded in the calibration "
                f"record: {why}[/]")
        if not m.complete and m.log is not None:
            say(f"[yellow]{m.serial}: {w.n_samples} samples kept in {m.log} (marked "
                f"incomplete): {m.reason}[/]")

