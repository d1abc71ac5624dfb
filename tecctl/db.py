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
previous ones ``superseded_by`` it.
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
]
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
                    c.execute("INSERT INTO modules VALUES (?, ?, ?, ?)",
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

    def modules(self, lot: str | None = None) -> list[dict[str, Any]]:
        """One summary row per module: lot, counts, the last sweep and the standing fit."""
        sql = "SELECT * FROM modules" + (" WHERE lot = ?" if lot is not None else "")
        out = []
        for m in self._rows(sql + " ORDER BY serial", (lot,) if lot is not None else ()):
            runs = self.runs(m["serial"])
            sweeps = [r for r in runs if r["kind"] == "excite" and r["status"] == "ok"]
            fit = self.current_fit(m["serial"])
            out.append({**m, "runs": len(runs),
                        "sweeps": len(sweeps), "fits": sum(r["kind"] == "fit" for r in runs),
                        "failed_runs": sum(r["status"] == "failed" for r in runs),
                        "last_sweep": sweeps[-1]["finished_at"] if sweeps else None,
                        "fit": fit})
        return out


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
