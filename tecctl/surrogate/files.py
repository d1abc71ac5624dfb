"""Durable, deterministic file writes for model artifacts (no torch; safetensors + stdlib).

* :func:`write_durable` — a crash leaves the old file or the new one, never a torn one.
* :func:`safetensors_bytes` — the safetensors encoding of a set of arrays with its header in one
  canonical order. The library keeps ``__metadata__`` in a hash map whose iteration order changes
  from process to process, so the same fit used to give one of two files at random (identical
  tensors, different sha256); sorting the metadata keys makes the bytes a function of the fit.
"""

from __future__ import annotations

import contextlib
import json
import os
import struct
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from tecctl.errors import ConfigError


def safetensors_bytes(arrays: Mapping[str, np.ndarray], metadata: Mapping[str, str]) -> bytes:
    """The safetensors file of ``arrays`` with text ``metadata``, its ``__metadata__`` keys
    sorted (everything else as the library writes it: tensor entries, offsets, padding)."""
    from safetensors.numpy import save

    raw = save(dict(arrays), metadata=dict(metadata))
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8:8 + n])
    header["__metadata__"] = dict(sorted(header.get("__metadata__", {}).items()))
    text = json.dumps(header, separators=(",", ":"), ensure_ascii=False).encode()
    if len(text) > n:  # cannot happen (same keys, same values); keep the library's bytes
        return raw
    return raw[:8] + text.ljust(n, b" ") + raw[8 + n:]


def write_durable(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path``: a temporary file in the same directory, fsync, rename over
    ``path``, fsync the directory. An OS error is a one-line :class:`ConfigError`."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o666)  # umask applies
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise ConfigError(f"cannot write {path}: {exc.strerror or exc}") from None
    with contextlib.suppress(OSError):  # not every platform / file system can fsync a directory
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
