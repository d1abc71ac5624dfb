"""JSON for reports and records: numpy scalars and arrays become plain numbers and lists, anything
else its ``str`` (a path, a dataclass). Model artifacts use a strict encoder of their own."""

from __future__ import annotations

from typing import Any


def json_default(o: Any) -> Any:
    """``default=`` for :func:`json.dumps`."""
    try:
        import numpy as np

        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
    except ImportError:  # pragma: no cover - numpy is a dependency
        pass
    return str(o)
