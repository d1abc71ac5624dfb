"""Durable, deterministic file writes for model artifacts (no torch; safetensors + stdlib).

* durable writes are :func:`tecctl.durable.atomic_write_bytes`
  — a crash leaves the old file or the new one, never a torn one.
* :func:`safetensors_bytes` — the safetensors encoding of a set of arrays with its header in one
  canonical order. The library keeps ``__metadata__`` in a hash map whose iteration order changes
  from process to process, so the same fit used to give one of two files at random (identical
  tensors, different sha256); sorting the metadata keys makes the bytes a function of the fit.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Mapping

import numpy as np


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
