"""The calibration record: one SQLite database (stdlib :mod:`sqlite3`) of every ``excite``, ``fit``
and ``control`` run, per module.

Where: ``tecctl.db`` in the working directory, or ``--db PATH`` / ``TECCTL_DB``; ``--db none``
turns recording off (bench work; the test suite's default).

Concurrency: the database is opened in WAL mode (readers never block the writer), with a busy
timeout; every write is one ``BEGIN IMMEDIATE`` transaction (the write lock is taken up front, so
two writers never deadlock upgrading a read lock) and is retried with jittered back-off when
SQLite still answers SQLITE_BUSY / "database is locked". Several stations or processes writing the
same file therefore serialise; none corrupts it or loses a record. (Use a local disk: SQLite's
locking is not safe on most network file systems.)

How long a writer waits: ``TECCTL_DB_TIMEOUT`` seconds in all (default :data:`BUSY_TIMEOUT_S`),
however many retries that takes; then the command fails with one line (exit 2) — a run whose
record cannot be written is not reported as a success.

Schema: versioned migrations (:data:`MIGRATIONS`), each applied once in its own transaction and
recorded in ``schema_version``. A database written by a newer tecctl (a version above
:data:`SCHEMA_VERSION`) is refused with a clear error, never used.

Nothing is ever deleted: refitting a module with ``--force`` adds a new fit record and marks the
previous ones ``superseded_by`` it. A module taken off the line is *retired* (hidden from
``modules list``, its runs kept; un-retiring brings it back); a wrong serial (a log directory
without a module field became one) is *corrected*: its runs move to the right serial, merged
with that module's if it has any, and ``serial_corrections`` keeps what was changed.
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import socket
import sqlite3
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, TypeVar

from tecctl import __version__
from tecctl.errors import ConfigError, DatabaseError
from tecctl.jsonable import json_default
from tecctl.serials import validate_serial

DEFAULT_DB = "tecctl.db"
KINDS = ("excite", "fit", "control")
BUSY_TIMEOUT_S = 10.0
RETRIES = 8

T = TypeVar("T")

#: (version, description, SQL). Append only; never edit a released step.
MIGRATIONS: list[tuple[int, str, str]] = [
    (1, "modules and runs", """
        CREATE TABLE modules (
            serial      TEXT PRIMARY KEY,
            lot         TEXT,
            first_seen  TEXT NOT NULL,
            last_seen   TEXT NOT NULL
        );
        CREATE TABLE runs (
            id              INTEGER PRIMARY KEY AUTOINCREMENT,
            kind            TEXT NOT NULL CHECK (kind IN ('excite', 'fit', 'control')),
            serial          TEXT,
            station         TEXT NOT NULL,
            lot             TEXT,
            status          TEXT NOT NULL CHECK (status IN ('ok', 'failed')),
            error           TEXT,
            log_path        TEXT,
            log_sha256      TEXT,
            model_path      TEXT,
            model_sha256    TEXT,
            budget          TEXT,
            metrics         TEXT NOT NULL DEFAULT '{}',
            verdict         TEXT CHECK (verdict IN ('pass', 'fail')),
            acceptance      TEXT,
            details         TEXT NOT NULL DEFAULT '{}',
            tecctl_version  TEXT NOT NULL,
            started_at      TEXT NOT NULL,
            finished_at     TEXT NOT NULL
        );
    """),
    (2, "refits supersede earlier fits; lookup indexes", """
        ALTER TABLE runs ADD COLUMN superseded_by INTEGER REFERENCES runs(id);
        CREATE INDEX runs_serial_kind ON runs (serial, kind, id);
        CREATE INDEX runs_log_path ON runs (log_path, id);
    """),
    (3, "modules can be retired; serial corrections", """
        ALTER TABLE modules ADD COLUMN retired_at TEXT;
        ALTER TABLE modules ADD COLUMN retired_reason TEXT;
        CREATE TABLE serial_corrections (
            id          INTEGER PRIMARY KEY AUTOINCREMENT,
            old_serial  TEXT NOT NULL,
            new_serial  TEXT NOT NULL,
            reason      TEXT,
            runs        INTEGER NOT NULL,
            station     TEXT NOT NULL,
            corrected_at TEXT NOT NULL
        );
    """),
    (4, "model versions of online adaptation, drift baselines, recalibration alerts", """
        CREATE TABLE model_versions (
            id              INTEGER PRIMARY KEY AUTOINCREMENT,
            serial          TEXT NOT NULL,
            base_sha256     TEXT NOT NULL,
            version         INTEGER NOT NULL,
            run_id          INTEGER REFERENCES runs(id),
            kind            TEXT NOT NULL,
            coef            TEXT NOT NULL,
            change          TEXT NOT NULL DEFAULT '{}',
            created_at      TEXT NOT NULL
        );
        CREATE INDEX model_versions_serial ON model_versions (serial, base_sha256, id);
        CREATE TABLE drift_baselines (
            id              INTEGER PRIMARY KEY AUTOINCREMENT,
            serial          TEXT NOT NULL,
            model_sha256    TEXT NOT NULL,
            run_id          INTEGER REFERENCES runs(id),
            baseline        TEXT NOT NULL,
            created_at      TEXT NOT NULL
        );
        CREATE TABLE alerts (
            id              INTEGER PRIMARY KEY AUTOINCREMENT,
            serial          TEXT NOT NULL,
            kind            TEXT NOT NULL,
            run_id          INTEGER REFERENCES runs(id),
            evidence        TEXT NOT NULL DEFAULT '{}',
            raised_at       TEXT NOT NULL
        );
        CREATE INDEX alerts_serial ON alerts (serial, id);
    """),
]
#: the alert a drift beyond its threshold raises; it stands until the module is refitted
NEEDS_RECALIBRATION = "needs recalibration"
SCHEMA_VERSION = MIGRATIONS[-1][0]

JSON_FIELDS = ("metrics", "acceptance", "details")


def now_iso() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


def default_db_path(given: str | Path | None = None) -> Path:
    """``--db`` if given, else ``TECCTL_DB``, else ``./tecctl.db``."""
    return Path(given or os.environ.get("TECCTL_DB") or DEFAULT_DB)


def default_timeout() -> float:
    """``TECCTL_DB_TIMEOUT`` (seconds a write may wait for the lock), else :data:`BUSY_TIMEOUT_S`."""
    raw = os.environ.get("TECCTL_DB_TIMEOUT")
    if not raw:
        return BUSY_TIMEOUT_S
    try:
        value = float(raw)
    except ValueError:
        value = -1.0
    if not (value >= 0 and value < 1e6):
        raise ConfigError(f"TECCTL_DB_TIMEOUT={raw!r}: give a number of seconds >= 0")
    return value


def default_station(given: str | None = None) -> str:
    return given or os.environ.get("TECCTL_STATION") or socket.gethostname()


def _hash_files(files: Iterable[Path], root: Path) -> str:
    h = hashlib.sha256()
    for f in files:
        h.update(f.relative_to(root).as_posix().encode() + b"\0")
        with f.open("rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
        h.update(b"\0")
    return h.hexdigest()


def sweep_sha256(log_dir: str | Path) -> str:
    """Content hash of a sweep log: sha256 over samples.csv then meta.json (names included)."""
    p = Path(log_dir)
    files = [p / "samples.csv", p / "meta.json"]
    missing = [f.name for f in files if not f.is_file()]
    if missing:
        raise ConfigError(f"{p}: not a tecctl log (missing {', '.join(missing)})")
    return _hash_files(files, p)


def artifact_sha256(model_dir: str | Path) -> str:
    """Content hash of a model artifact: every meta.json and model.safetensors under it (a model
    directory or a ``--model both`` directory), sorted by path; plots and reports are left out."""
    p = Path(model_dir)
    files = sorted(f for f in p.rglob("*") if f.is_file() and f.name in ("meta.json",
                                                                           "model.safetensors"))
    if not files:
        raise ConfigError(f"{p}: no model artifact to hash")
    return _hash_files(files, p)


def tensors_sha256(model_dir: str | Path) -> str:
    """Hash of a model's weights *values* (tensor names, dtypes, shapes and bytes, sorted). Unlike
    the file's sha256 it does not depend on the order safetensors writes its header metadata in,
    so two fits with the same seed give the same value on any worker."""
    from safetensors.numpy import load_file

    arrays = load_file(str(Path(model_dir) / "model.safetensors"))
    h = hashlib.sha256()
    for k in sorted(arrays):
        a = arrays[k]
        h.update(f"{k}:{a.dtype.str}:{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _busy(exc: sqlite3.OperationalError) -> bool:
    msg = str(exc).lower()
    return "locked" in msg or "busy" in msg


class CalibrationDB:
    """A connection to the calibration record. Use as a context manager (closes it)."""

    def __init__(self, path: str | Path | None = None, timeout_s: float | None = None,
                 retries: int = RETRIES) -> None:
        self.path = default_db_path(path)
        self.retries = retries
        timeout_s = default_timeout() if timeout_s is None else timeout_s
        self.timeout_s = timeout_s
        self._shortened = False
        if self.path.exists() and not self.path.is_file():
            raise DatabaseError(f"database {self.path} is not a file")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.conn = sqlite3.connect(str(self.path), timeout=timeout_s, isolation_level=None,
                                        check_same_thread=False)
        except (sqlite3.Error, OSError) as exc:
            raise DatabaseError(f"cannot open database {self.path}: {exc}") from None
        self.conn.row_factory = sqlite3.Row
        try:
            self.conn.execute(f"PRAGMA busy_timeout = {int(timeout_s * 1000)}")
            self._retry(lambda: self.conn.execute("PRAGMA journal_mode = WAL").fetchone())
            self.conn.execute("PRAGMA synchronous = NORMAL")
            self.conn.execute("PRAGMA foreign_keys = ON")
            self._migrate()
        except sqlite3.DatabaseError as exc:
            self.conn.close()
            raise DatabaseError(f"database {self.path}: {exc} (not a tecctl database?)") from None
        except BaseException:
            self.conn.close()
            raise

    # -- plumbing ------------------------------------------------------------------------------
    def close(self) -> None:
        self.conn.close()

    def __enter__(self) -> CalibrationDB:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _retry(self, fn: Callable[[], T]) -> T:
        """``fn()``, retried with jittered back-off while the file is busy, for at most
        :attr:`timeout_s` in all (SQLite's own busy wait included)."""
        delay = 0.02
        deadline = time.monotonic() + self.timeout_s
        try:
            return self._retry_until(fn, deadline, delay)
        finally:
            if self._shortened:  # the next call waits its full timeout again
                self._shortened = False
                self.conn.execute(f"PRAGMA busy_timeout = {int(self.timeout_s * 1000)}")

    def _retry_until(self, fn: Callable[[], T], deadline: float, delay: float) -> T:
        for attempt in range(self.retries + 1):
            try:
                return fn()
            except sqlite3.OperationalError as exc:
                left = deadline - time.monotonic()
                if not _busy(exc) or attempt == self.retries or left <= 0:
                    if _busy(exc):
                        raise DatabaseError(
                            f"database {self.path} stayed locked by another writer for "
                            f"{self.timeout_s:g} s (TECCTL_DB_TIMEOUT); nothing was "
                            "recorded") from None
                    raise
                time.sleep(min(left, delay * (1 + random.random())))
                delay = min(delay * 2, 1.0)
                self._shortened = True  # SQLite's own wait may not run past the deadline
                self.conn.execute(f"PRAGMA busy_timeout = "
                                  f"{max(1, int(1000 * (deadline - time.monotonic())))}")
        raise AssertionError("unreachable")  # pragma: no cover

    @contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        self.conn.execute("BEGIN IMMEDIATE")
        try:
            yield self.conn
        except BaseException:
            self.conn.execute("ROLLBACK")
            raise
        self.conn.execute("COMMIT")

    def transaction(self, fn: Callable[[sqlite3.Connection], T]) -> T:
        """Run ``fn(conn)`` in one write transaction, retried as a whole while the file is busy."""
        def once() -> T:
            with self._tx() as c:
                return fn(c)
        return self._retry(once)

    # -- schema --------------------------------------------------------------------------------
    def schema_version(self) -> int:
        c = self.conn
        have = c.execute("SELECT name FROM sqlite_master WHERE type='table' AND "
                         "name='schema_version'").fetchone()
        if have is None:
            return 0
        row = c.execute("SELECT MAX(version) FROM schema_version").fetchone()
        return int(row[0] or 0)

    def _migrate(self) -> None:
        current = self._retry(self.schema_version)
        self._check_newer(current)
        for version, desc, sql in MIGRATIONS:
            if version <= current:
                continue

            def step(c: sqlite3.Connection, version: int = version, desc: str = desc,
                     sql: str = sql) -> None:
                c.execute("CREATE TABLE IF NOT EXISTS schema_version (version INTEGER PRIMARY "
                          "KEY, description TEXT NOT NULL, applied_at TEXT NOT NULL, "
                          "tecctl_version TEXT NOT NULL)")
                got = self.schema_version()  # another process may have migrated meanwhile
                self._check_newer(got)
                if got >= version:
                    return
                for stmt in (s.strip() for s in sql.split(";")):
                    if stmt:
                        c.execute(stmt)
                c.execute("INSERT INTO schema_version VALUES (?, ?, ?, ?)",
                          (version, desc, now_iso(), __version__))

            self.transaction(step)

    def _check_newer(self, version: int) -> None:
        if version > SCHEMA_VERSION:
            raise DatabaseError(
                f"database {self.path} has schema version {version}, newer than this tecctl "
                f"{__version__} understands ({SCHEMA_VERSION}); upgrade tecctl to use it (it was "
                "not modified)")

    # -- writes --------------------------------------------------------------------------------
    def record(self, kind: str, *, serial: str | None, station: str | None = None,
               lot: str | None = None, status: str = "ok", error: str | None = None,
               log_path: str | Path | None = None, log_sha256: str | None = None,
               model_path: str | Path | None = None, model_sha256: str | None = None,
               budget: str | None = None, metrics: dict[str, Any] | None = None,
               verdict: str | None = None, acceptance: dict[str, Any] | None = None,
               details: dict[str, Any] | None = None, started_at: str | None = None,
               supersede: bool = False) -> int:
        """Insert one run (and its module) in one transaction; returns the run id. With
        ``supersede`` (a ``--force`` refit), the module's earlier current fits point at it."""
        if kind not in KINDS:
            raise ValueError(f"kind {kind!r}")
        if serial is not None:
            validate_serial(serial, "record: module serial")
        finished = now_iso()
        station = default_station(station)

        def write(c: sqlite3.Connection) -> int:
            lot_ = lot
            if serial is not None:
                row = c.execute("SELECT lot FROM modules WHERE serial = ?", (serial,)).fetchone()
                if row is None:
                    c.execute("INSERT INTO modules (serial, lot, first_seen, last_seen) "
                              "VALUES (?, ?, ?, ?)",
                              (serial, lot, finished, finished))
                else:
                    lot_ = lot if lot is not None else row["lot"]
                    c.execute("UPDATE modules SET lot = ?, last_seen = ? WHERE serial = ?",
                              (lot_, finished, serial))
            cur = c.execute(
                "INSERT INTO runs (kind, serial, station, lot, status, error, log_path, "
                "log_sha256, model_path, model_sha256, budget, metrics, verdict, acceptance, "
                "details, tecctl_version, started_at, finished_at) VALUES "
                "(?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (kind, serial, station, lot_, status, error, _abs(log_path), log_sha256,
                 _abs(model_path), model_sha256, budget, _dumps(metrics or {}), verdict,
                 None if acceptance is None else _dumps(acceptance), _dumps(details or {}),
                 __version__, started_at or finished, finished))
            rid = int(cur.lastrowid or 0)
            if supersede and kind == "fit" and serial is not None and status == "ok":
                c.execute("UPDATE runs SET superseded_by = ? WHERE kind = 'fit' AND serial = ? "
                          "AND status = 'ok' AND superseded_by IS NULL AND id <> ?",
                          (rid, serial, rid))
            return rid

        return self.transaction(write)

    def _known(self, c: sqlite3.Connection, serial: str) -> sqlite3.Row:
        row = c.execute("SELECT * FROM modules WHERE serial = ?", (serial,)).fetchone()
        if row is None:
            raise ConfigError(f"module {serial} is not in {self.path}")
        return row

    def retire(self, serial: str, reason: str | None = None) -> None:
        """Take a module off the list (its runs stay); refused if it is not in the record or
        already retired."""
        validate_serial(serial)

        def write(c: sqlite3.Connection) -> None:
            row = self._known(c, serial)
            if row["retired_at"] is not None:
                raise ConfigError(f"module {serial} was already retired on {row['retired_at']}")
            c.execute("UPDATE modules SET retired_at = ?, retired_reason = ? WHERE serial = ?",
                      (now_iso(), reason, serial))

        self.transaction(write)

    def unretire(self, serial: str) -> None:
        """Bring a retired module back onto the list."""
        validate_serial(serial)

        def write(c: sqlite3.Connection) -> None:
            if self._known(c, serial)["retired_at"] is None:
                raise ConfigError(f"module {serial} is not retired")
            c.execute("UPDATE modules SET retired_at = NULL, retired_reason = NULL WHERE "
                      "serial = ?", (serial,))

        self.transaction(write)

    def correct_serial(self, old: str, new: str, reason: str | None = None,
                       station: str | None = None) -> int:
        """Move every run of module ``old`` to serial ``new`` (merged into ``new``'s record when
        it has one: the earliest first sighting, the latest last one, its lot unless it has
        none; of two standing fits the later stands, the earlier is superseded by it). The
        correction itself is kept in ``serial_corrections``. Returns the runs moved."""
        validate_serial(old, "old serial")
        validate_serial(new, "new serial")
        if old == new:
            raise ConfigError(f"module {old}: the corrected serial is the same")
        at, where = now_iso(), default_station(station)

        def write(c: sqlite3.Connection) -> int:
            was = self._known(c, old)
            moved = c.execute("UPDATE runs SET serial = ? WHERE serial = ?", (new, old)).rowcount
            into = c.execute("SELECT * FROM modules WHERE serial = ?", (new,)).fetchone()
            if into is None:
                c.execute("UPDATE modules SET serial = ? WHERE serial = ?", (new, old))
            else:
                c.execute("UPDATE modules SET lot = ?, first_seen = ?, last_seen = ? WHERE "
                          "serial = ?", (into["lot"] or was["lot"],
                                         min(into["first_seen"], was["first_seen"]),
                                         max(into["last_seen"], was["last_seen"]), new))
                c.execute("DELETE FROM modules WHERE serial = ?", (old,))  # now a duplicate
                standing = [r[0] for r in c.execute(
                    "SELECT id FROM runs WHERE kind = 'fit' AND serial = ? AND status = 'ok' "
                    "AND superseded_by IS NULL ORDER BY id", (new,))]
                for rid in standing[:-1]:
                    c.execute("UPDATE runs SET superseded_by = ? WHERE id = ?",
                              (standing[-1], rid))
            c.execute("INSERT INTO serial_corrections (old_serial, new_serial, reason, runs, "
                      "station, corrected_at) VALUES (?, ?, ?, ?, ?, ?)",
                      (old, new, reason, moved, where, at))
            return int(moved)

        return self.transaction(write)

    def corrections(self, serial: str | None = None) -> list[dict[str, Any]]:
        """The serial corrections (of or into ``serial``), oldest first."""
        if serial is None:
            return self._rows("SELECT * FROM serial_corrections ORDER BY id")
        return self._rows("SELECT * FROM serial_corrections WHERE old_serial = ? OR "
                          "new_serial = ? ORDER BY id", (serial, serial))

    # -- reads ---------------------------------------------------------------------------------
    def _rows(self, sql: str, args: tuple[Any, ...] = ()) -> list[dict[str, Any]]:
        return [row_dict(r) for r in self._retry(lambda: self.conn.execute(sql, args).fetchall())]

    def current_fit(self, serial: str) -> dict[str, Any] | None:
        """The module's fit that stands (recorded ok, not superseded), if any."""
        rows = self._rows("SELECT * FROM runs WHERE kind = 'fit' AND serial = ? AND status = 'ok' "
                          "AND superseded_by IS NULL ORDER BY id DESC LIMIT 1", (serial,))
        return rows[0] if rows else None

    def last_sweep_hash(self, log_path: str | Path) -> dict[str, Any] | None:
        """The latest run that recorded a hash of this sweep log (its excite, or a fit of it)."""
        rows = self._rows("SELECT id, kind, log_sha256, finished_at, station FROM runs WHERE "
                          "log_path = ? AND log_sha256 IS NOT NULL ORDER BY id DESC LIMIT 1",
                          (_abs(log_path),))
        return rows[0] if rows else None

    def runs(self, serial: str | None = None, kind: str | None = None) -> list[dict[str, Any]]:
        where, args = [], []
        if serial is not None:
            where.append("serial = ?")
            args.append(serial)
        if kind is not None:
            where.append("kind = ?")
            args.append(kind)
        sql = "SELECT * FROM runs" + (" WHERE " + " AND ".join(where) if where else "")
        return self._rows(sql + " ORDER BY id", tuple(args))

    def module(self, serial: str) -> dict[str, Any] | None:
        rows = self._rows("SELECT * FROM modules WHERE serial = ?", (serial,))
        return rows[0] if rows else None

    def modules(self, lot: str | None = None, retired: bool = False) -> list[dict[str, Any]]:
        """One summary row per module: lot, counts, the last sweep and the standing fit; the
        retired ones only with ``retired``."""
        where = ([] if retired else ["retired_at IS NULL"]) + (
            ["lot = ?"] if lot is not None else [])
        sql = "SELECT * FROM modules" + (" WHERE " + " AND ".join(where) if where else "")
        out = []
        for m in self._rows(sql + " ORDER BY serial", (lot,) if lot is not None else ()):
            m["alert"] = self.active_alert(m["serial"])
            runs = self.runs(m["serial"])
            sweeps = [r for r in runs if r["kind"] == "excite" and r["status"] == "ok"]
            fit = self.current_fit(m["serial"])
            out.append({**m, "runs": len(runs),
                        "sweeps": len(sweeps), "fits": sum(r["kind"] == "fit" for r in runs),
                        "failed_runs": sum(r["status"] == "failed" for r in runs),
                        "last_sweep": sweeps[-1]["finished_at"] if sweeps else None,
                        "fit": fit})
        return out


    # -- adaptation and drift (schema 3) ------------------------------------------------------
    def add_model_version(self, serial: str, base_sha256: str, version: int, kind: str,
                          coef: list[float], change: dict[str, Any], run_id: int | None) -> int:
        """One accepted update (or rollback) of the module's model: version ``version`` of the
        fit whose artifact hashes to ``base_sha256``, its coefficients and what changed (the
        data it was fitted and validated on, the validation before/after)."""
        def write(c: sqlite3.Connection) -> int:
            cur = c.execute("INSERT INTO model_versions (serial, base_sha256, version, run_id, "
                            "kind, coef, change, created_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                            (serial, base_sha256, version, run_id, kind, _dumps(coef),
                             _dumps(change), now_iso()))
            return int(cur.lastrowid or 0)
        return self.transaction(write)

    def model_versions(self, serial: str, base_sha256: str | None = None) -> list[dict[str, Any]]:
        where = "serial = ?" + (" AND base_sha256 = ?" if base_sha256 else "")
        args = (serial, base_sha256) if base_sha256 else (serial,)
        rows = self._rows(f"SELECT * FROM model_versions WHERE {where} ORDER BY id", args)
        for r in rows:
            r["coef"], r["change"] = json.loads(r["coef"]), json.loads(r["change"])
        return rows

    def latest_model_version(self, serial: str, base_sha256: str) -> dict[str, Any] | None:
        rows = self.model_versions(serial, base_sha256)
        return rows[-1] if rows else None

    def set_drift_baseline(self, serial: str, model_sha256: str, baseline: dict[str, Any],
                           run_id: int | None) -> None:
        self.transaction(lambda c: c.execute(
            "INSERT INTO drift_baselines (serial, model_sha256, run_id, baseline, created_at) "
            "VALUES (?, ?, ?, ?, ?)", (serial, model_sha256, run_id, _dumps(baseline), now_iso())))

    def drift_baseline(self, serial: str, model_sha256: str) -> dict[str, Any] | None:
        """The fresh module's drift baseline for this fitted model (the first one recorded)."""
        rows = self._rows("SELECT * FROM drift_baselines WHERE serial = ? AND model_sha256 = ? "
                          "ORDER BY id LIMIT 1", (serial, model_sha256))
        return json.loads(rows[0]["baseline"]) if rows else None

    def raise_alert(self, serial: str, evidence: dict[str, Any], run_id: int | None,
                    kind: str = NEEDS_RECALIBRATION) -> int:
        def write(c: sqlite3.Connection) -> int:
            cur = c.execute("INSERT INTO alerts (serial, kind, run_id, evidence, raised_at) "
                            "VALUES (?, ?, ?, ?, ?)", (serial, kind, run_id, _dumps(evidence),
                                                       now_iso()))
            return int(cur.lastrowid or 0)
        return self.transaction(write)

    def active_alert(self, serial: str) -> dict[str, Any] | None:
        """The module's latest alert raised after its standing fit (a refit clears it), if any.

        "After" by the record's order, not the clock: an alert raised by a run recorded after the
        fit (run ids grow), or without a run, one stamped no earlier than the fit's end (both
        stamps are milliseconds: the same one is no proof the refit came later)."""
        fit = self.current_fit(serial)
        rows = self._rows("SELECT * FROM alerts WHERE serial = ? ORDER BY id DESC LIMIT 1",
                          (serial,))
        if not rows:
            return None
        if fit is not None:
            raised_by = rows[0]["run_id"]
            if (raised_by < fit["id"] if raised_by is not None
                    else rows[0]["raised_at"] < (fit["finished_at"] or "")):
                return None
        rows[0]["evidence"] = json.loads(rows[0]["evidence"])
        return rows[0]


def _abs(p: str | Path | None) -> str | None:
    return None if p is None else str(Path(p).resolve())


def _dumps(d: Any) -> str:
    return json.dumps(d, sort_keys=True, default=json_default, allow_nan=True)


def row_dict(r: sqlite3.Row) -> dict[str, Any]:
    d = dict(r)
    for k in JSON_FIELDS:
        if isinstance(d.get(k), str):
            d[k] = json.loads(d[k])
    return d


def try_record(db: CalibrationDB | None, kind: str, **kw: Any) -> tuple[int | None, str | None]:
    """:meth:`CalibrationDB.record` for a command's ``finally``: (run id, None), or (None, why)
    when the record cannot be written, so a failed write never masks how the run itself ended."""
    if db is None:  # recording is off
        return None, None
    try:
        return db.record(kind, **kw), None
    except (DatabaseError, ConfigError, sqlite3.Error, OSError) as exc:
        return None, str(exc)


def recording_off(path: str | Path | None = None) -> bool:
    """``--db none`` (or ``TECCTL_DB=none``): run without a calibration record (bench work)."""
    return str(path or os.environ.get("TECCTL_DB") or "").lower() == "none"


def open_db(path: str | Path | None = None) -> CalibrationDB | None:
    """The calibration record at ``path`` (see :func:`default_db_path`), or None when recording
    is off (:func:`recording_off`)."""
    return None if recording_off(path) else CalibrationDB(path)


# -- deployments (``tecctl deploy``): what was written into a board's own loop ------------------
#: its own table, created on first use (self-contained beside the versioned runs schema: a
#: record that never deployed has none, and older tecctl versions ignore it). ``status``: ok,
#: failed (the verify or the read-back), error (it did not finish: a link lost, a safety trip)
DEPLOYMENT_STATUSES = ("ok", "failed", "error")
DEPLOYMENTS_SQL = """
    CREATE TABLE IF NOT EXISTS deployments (
        id              INTEGER PRIMARY KEY AUTOINCREMENT,
        serial          TEXT,
        station         TEXT NOT NULL,
        board           TEXT NOT NULL DEFAULT '{}',
        gains_path      TEXT,
        gains_sha256    TEXT,
        written         TEXT NOT NULL DEFAULT '{}',
        read_back       TEXT NOT NULL DEFAULT '{}',
        verify          TEXT NOT NULL DEFAULT '{}',
        passed          INTEGER NOT NULL CHECK (passed IN (0, 1)),
        flashed         INTEGER NOT NULL CHECK (flashed IN (0, 1)),
        left_running    INTEGER NOT NULL CHECK (left_running IN (0, 1)),
        status          TEXT NOT NULL CHECK (status IN ('ok', 'failed', 'error')),
        error           TEXT,
        tecctl_version  TEXT NOT NULL,
        started_at      TEXT NOT NULL,
        finished_at     TEXT NOT NULL
    )"""


def _deployments_table(c: sqlite3.Connection) -> None:
    """Create the table, or widen a first version's status check (ok, failed) to take
    ``error`` too: SQLite cannot alter a CHECK, so its rows move to a new table (in the
    caller's transaction, ids kept)."""
    row = c.execute("SELECT sql FROM sqlite_master WHERE type = 'table' AND "
                    "name = 'deployments'").fetchone()
    if row is not None and "'error'" not in row[0]:
        c.execute("ALTER TABLE deployments RENAME TO deployments_v1")
        c.execute(DEPLOYMENTS_SQL)
        c.execute("INSERT INTO deployments SELECT * FROM deployments_v1")
        c.execute("DROP TABLE deployments_v1")
    else:
        c.execute(DEPLOYMENTS_SQL)
DEPLOYMENT_JSON = ("board", "written", "read_back", "verify")


def record_deployment(db: CalibrationDB, *, serial: str | None, station: str | None = None,
                      board: dict[str, Any], gains_path: str | Path | None,
                      gains_sha256: str | None, written: dict[str, Any],
                      read_back: dict[str, Any], verify: dict[str, Any], passed: bool,
                      flashed: bool, left_running: bool, status: str = "ok",
                      error: str | None = None, started_at: str | None = None) -> int:
    """Insert one deployment (and touch its module) in one transaction; returns its id.
    ``written``: the parameters sent to the board, as it stores them; ``read_back``: what it
    answered; ``verify``: the closed-loop step's metrics, criteria and failures."""
    if serial is not None:
        validate_serial(serial, "record: module serial")
    finished = now_iso()
    station = default_station(station)

    if status not in DEPLOYMENT_STATUSES:
        raise ValueError(f"deployment status {status!r}: one of {DEPLOYMENT_STATUSES}")

    def write(c: sqlite3.Connection) -> int:
        _deployments_table(c)
        if serial is not None:
            if c.execute("SELECT 1 FROM modules WHERE serial = ?", (serial,)).fetchone() is None:
                c.execute("INSERT INTO modules (serial, lot, first_seen, last_seen) "
                          "VALUES (?, NULL, ?, ?)", (serial, finished, finished))
            else:
                c.execute("UPDATE modules SET last_seen = ? WHERE serial = ?", (finished, serial))
        cur = c.execute(
            "INSERT INTO deployments (serial, station, board, gains_path, gains_sha256, written, "
            "read_back, verify, passed, flashed, left_running, status, error, tecctl_version, "
            "started_at, finished_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (serial, station, _dumps(board), _abs(gains_path), gains_sha256, _dumps(written),
             _dumps(read_back), _dumps(verify), int(passed), int(flashed), int(left_running),
             status, error, __version__, started_at or finished, finished))
        return int(cur.lastrowid or 0)

    return db.transaction(write)


def deployments(db: CalibrationDB, serial: str | None = None) -> list[dict[str, Any]]:
    """Every deployment (of ``serial``), oldest first; none where nothing was ever deployed."""
    have = db._rows("SELECT name FROM sqlite_master WHERE type = 'table' AND "
                    "name = 'deployments'")
    if not have:
        return []
    sql = "SELECT * FROM deployments" + (" WHERE serial = ?" if serial is not None else "")
    rows = db._rows(sql + " ORDER BY id", (serial,) if serial is not None else ())
    for r in rows:
        for k in DEPLOYMENT_JSON:
            if isinstance(r.get(k), str):
                r[k] = json.loads(r[k])
        for k in ("passed", "flashed", "left_running"):
            r[k] = bool(r[k])
    return rows


# -- tune runs (``tecctl tune``): the gains a module was tuned to and how they were checked ------
#: its own table, created on first use like ``deployments`` (a record that never tuned has none)
TUNES_SQL = """
    CREATE TABLE IF NOT EXISTS tunes (
        id              INTEGER PRIMARY KEY AUTOINCREMENT,
        serial          TEXT,
        station         TEXT NOT NULL,
        lot             TEXT,
        method          TEXT,
        rule            TEXT,
        gains_path      TEXT,
        gains_sha256    TEXT,
        gains           TEXT NOT NULL DEFAULT '{}',
        verification    TEXT NOT NULL DEFAULT '{}',
        device          TEXT NOT NULL DEFAULT '{}',
        passed          INTEGER NOT NULL CHECK (passed IN (0, 1)),
        status          TEXT NOT NULL CHECK (status IN ('ok', 'failed')),
        error           TEXT,
        tecctl_version  TEXT NOT NULL,
        started_at      TEXT NOT NULL,
        finished_at     TEXT NOT NULL
    )"""
TUNE_JSON = ("gains", "verification", "device")


def file_sha256(path: str | Path) -> str:
    """The sha256 of one file's bytes (a gains file)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def record_tune(db: CalibrationDB, *, serial: str | None, station: str | None = None,
                lot: str | None = None, method: str | None, rule: str | None,
                gains_path: str | Path | None, gains_sha256: str | None,
                gains: dict[str, Any], verification: dict[str, Any], device: dict[str, Any],
                passed: bool, status: str = "ok", error: str | None = None,
                started_at: str | None = None) -> int:
    """Insert one tune run (and touch its module) in one transaction; returns its id.
    ``gains``: Kp, Ki, Kd, setpoint weight (A/K, A/(K·s), A·s/K); ``verification``: the
    closed-loop check (:meth:`~tecctl.control.verify.Verification.to_dict`); ``device``: the
    driver's ``describe()``."""
    if serial is not None:
        validate_serial(serial, "record: module serial")
    finished = now_iso()
    station = default_station(station)

    def write(c: sqlite3.Connection) -> int:
        c.execute(TUNES_SQL)
        if serial is not None:
            row = c.execute("SELECT lot FROM modules WHERE serial = ?", (serial,)).fetchone()
            if row is None:
                c.execute("INSERT INTO modules (serial, lot, first_seen, last_seen) "
                          "VALUES (?, ?, ?, ?)", (serial, lot, finished, finished))
            else:
                c.execute("UPDATE modules SET lot = ?, last_seen = ? WHERE serial = ?",
                          (lot if lot is not None else row["lot"], finished, serial))
        cur = c.execute(
            "INSERT INTO tunes (serial, station, lot, method, rule, gains_path, gains_sha256, "
            "gains, verification, device, passed, status, error, tecctl_version, started_at, "
            "finished_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (serial, station, lot, method, rule, _abs(gains_path), gains_sha256, _dumps(gains),
             _dumps(verification), _dumps(device), int(passed), status, error, __version__,
             started_at or finished, finished))
        return int(cur.lastrowid or 0)

    return db.transaction(write)


def tunes(db: CalibrationDB, serial: str | None = None) -> list[dict[str, Any]]:
    """Every tune run (of ``serial``), oldest first; none where nothing was ever tuned."""
    have = db._rows("SELECT name FROM sqlite_master WHERE type = 'table' AND name = 'tunes'")
    if not have:
        return []
    sql = "SELECT * FROM tunes" + (" WHERE serial = ?" if serial is not None else "")
    rows = db._rows(sql + " ORDER BY id", (serial,) if serial is not None else ())
    for r in rows:
        for k in TUNE_JSON:
            if isinstance(r.get(k), str):
                r[k] = json.loads(r[k])
        r["passed"] = bool(r["passed"])
    return rows
