"""Durable writes and safe outputs: nothing lost, nothing overwritten that tecctl did not write.

* :func:`atomic_write_bytes` / :func:`atomic_write_text` / :func:`atomic_write_json` — a
  temporary file in the same directory, fsync, rename over the target, fsync the directory: a
  crash leaves the old file or the new one, never a torn one.
* :func:`check_output` — the refusals every output directory goes through before tecctl writes
  it: the working directory or one of its ancestors, an input (or a directory holding one), a
  file, a non-empty directory without ``--force``, and (even with ``--force``) a directory
  holding files tecctl did not write. tecctl marks what it writes with :data:`MARKER`; an older
  output without one is recognised by its own ``meta.json`` and known file names.
* :func:`staged_dir` — a new output directory is built in a temporary sibling and swapped in
  only once complete (``renameat2(RENAME_EXCHANGE)`` where the kernel has it, else two renames);
  the old one is removed only after the new one is in place, so a failed run leaves it intact.
* :func:`file_lock` — an exclusive ``fcntl.flock`` that refuses at once when another process
  holds it (a second writer of the same output or module gets one line, not a race).
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import fcntl
import json
import os
import shutil
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from tecctl.errors import ConfigError

#: Written into every output directory tecctl creates; ``--force`` replaces only such outputs.
MARKER = ".tecctl-output"
#: ``meta.json`` formats of tecctl's own directories (a sweep / control log, a model).
KNOWN_FORMATS = ("tecctl-log/1", "tecctl-surrogate/1")
#: Entries an unmarked (older) tecctl output may hold, besides its meta.json.
KNOWN_ENTRIES = {"meta.json", "samples.csv", "model.safetensors", "pinn", "nn", "physfeat", MARKER}


def fsync_dir(path: str | Path) -> None:
    """Make a rename or a new entry in ``path`` durable (skipped where directories cannot be
    fsynced)."""
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` durably and atomically; an OS error is one
    :class:`ConfigError` line and leaves ``path`` as it was."""
    p = Path(path)
    tmp = p.with_name(f".{p.name}.{os.getpid()}.tmp")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o666)  # umask applies
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, p)
    except OSError as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise ConfigError(f"cannot write {p}: {exc.strerror or exc}") from None
    fsync_dir(p.parent)


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def atomic_write_json(path: str | Path, data: Any, **dumps: Any) -> None:
    atomic_write_text(path, json.dumps(data, indent=2, **dumps) + "\n")


def write_marker(directory: str | Path, kind: str) -> None:
    """Mark ``directory`` as a tecctl output of ``kind`` (what ``--force`` may replace)."""
    from tecctl import __version__

    atomic_write_json(Path(directory) / MARKER, {"kind": kind, "tecctl_version": __version__})


def is_tecctl_output(directory: str | Path) -> bool:
    """Whether ``directory`` is one tecctl wrote: it has :data:`MARKER`, or (older outputs) a
    tecctl ``meta.json`` here or in a ``pinn``/``nn``/``physfeat`` subdirectory and nothing
    but tecctl's own file names."""
    d = Path(directory)
    if (d / MARKER).is_file():
        return True
    names = {e.name for e in d.iterdir()}
    if not names <= KNOWN_ENTRIES:
        return False
    metas = [d / "meta.json", *(d / v / "meta.json" for v in ("pinn", "nn", "physfeat"))]
    for m in metas:
        try:
            if json.loads(m.read_text()).get("format") in KNOWN_FORMATS:
                return True
        except (OSError, ValueError, AttributeError):
            continue
    return False


def _same_or_below(path: Path, root: Path) -> bool:
    return path == root or root in path.parents


def check_output(out: str | Path, *, force: bool, inputs: Iterable[str | Path] = (),
                 what: str = "output") -> None:
    """Refuse (one :class:`ConfigError` line, exit 2) an output directory tecctl must not write:

    * the working directory or an ancestor of it (replacing it would delete the caller's files);
    * one of ``inputs``, or a directory holding one (the run would delete what it reads);
    * an existing file, or a non-empty directory without ``force``;
    * with ``force``, a non-empty directory tecctl did not write (:func:`is_tecctl_output`).
    """
    p = Path(out)
    res = p.resolve()
    if _same_or_below(Path.cwd().resolve(), res):
        raise ConfigError(f"{what} {p} is the working directory or holds it; refusing to write "
                          "there (name a new directory)")
    for src in inputs:
        s = Path(src).resolve()
        if _same_or_below(s, res):
            rel = "is" if s == res else "holds"
            raise ConfigError(f"{what} {p} {rel} the input {src}; refusing to overwrite it "
                              "(name another directory)")
    if not p.exists():
        return
    if not p.is_dir():
        raise ConfigError(f"{what} {p} exists and is not a directory")
    if not any(p.iterdir()):
        return
    if not force:
        raise ConfigError(f"{what} {p} exists and is not empty (use --force to overwrite)")
    if not is_tecctl_output(p):
        raise ConfigError(f"{what} {p} holds files tecctl did not write (no {MARKER}); refusing "
                          "to replace it even with --force (empty or remove it yourself)")


_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two directory entries (Linux ``renameat2``); False where unsupported."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    rc = fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE)
    if rc == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP):
        return False
    raise OSError(err, os.strerror(err), str(a))


def swap_in(new: Path, dest: Path) -> None:
    """Put the complete directory ``new`` at ``dest``; the old ``dest`` (if any) is removed only
    once ``new`` is in place. An OS error is one :class:`ConfigError` line."""
    try:
        if dest.exists() and not dest.is_symlink():
            if _exchange(new, dest):
                fsync_dir(dest.parent)
                shutil.rmtree(new)  # now holds the old output
                return
            old = dest.with_name(f".{dest.name}.tecctl-old-{os.getpid()}")
            os.rename(dest, old)
            os.rename(new, dest)
            fsync_dir(dest.parent)
            shutil.rmtree(old)
            return
        os.rename(new, dest)
        fsync_dir(dest.parent)
    except OSError as exc:
        raise ConfigError(f"cannot put the new output in place at {dest}: "
                          f"{exc.strerror or exc}") from None


def staging_path(dest: str | Path) -> Path:
    d = Path(dest)
    return d.with_name(f".{d.name}.tecctl-new-{os.getpid()}")


@contextlib.contextmanager
def staged_dir(dest: str | Path, kind: str) -> Iterator[Path]:
    """Build the output ``dest`` in a fresh temporary sibling (yielded); on a clean exit mark it
    (:data:`MARKER`) and :func:`swap_in`; on any exception remove it and leave ``dest`` as it
    was. Holds :func:`output_lock` on ``dest`` throughout."""
    d = Path(dest)
    with output_lock(d):
        tmp = staging_path(d)
        try:
            if tmp.exists():
                shutil.rmtree(tmp)
            tmp.mkdir(parents=True)
        except OSError as exc:
            raise ConfigError(f"cannot write to {d.parent}: {exc.strerror or exc}") from None
        try:
            yield tmp
            write_marker(tmp, kind)
            swap_in(tmp, d)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise


@contextlib.contextmanager
def file_lock(path: str | Path, busy: str) -> Iterator[None]:
    """Hold an exclusive ``flock`` on ``path`` (created; removed on release); if another process
    holds it, refuse at once with :class:`ConfigError` ``busy`` (plus the holder's pid)."""
    p = Path(path)
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"cannot create the lock {p}: {exc.strerror or exc}") from None
    while True:
        try:
            fd = os.open(p, os.O_RDWR | os.O_CREAT, 0o666)
        except OSError as exc:
            raise ConfigError(f"cannot create the lock {p}: {exc.strerror or exc}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
            os.close(fd)
            raise ConfigError(f"{busy} (pid {holder} holds {p})") from None
        # the file may have been removed by a holder releasing it between our open and flock
        try:
            same = os.fstat(fd).st_ino == os.stat(p).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield
    finally:
        with contextlib.suppress(OSError):
            p.unlink()
        os.close(fd)


def output_lock(dest: str | Path) -> contextlib.AbstractContextManager[None]:
    """The lock of output ``dest``: a dot-file beside it."""
    d = Path(dest)
    return file_lock(d.with_name(f".{d.name}.tecctl-lock"),
                     f"output {d} is being written by another tecctl process")
