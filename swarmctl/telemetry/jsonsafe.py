"""Strict JSON for telemetry and summaries: NaN and infinities become null.

``json.dumps`` writes ``NaN`` by default, which is not JSON and breaks consumers
in other languages; this module owns the one encoding every topic and file uses.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

__all__ = ["clean", "dumps"]


def clean(value: Any) -> Any:
    """A copy of ``value`` with non-finite floats as None and numpy scalars/arrays as Python."""
    if isinstance(value, float | np.floating):
        f = float(value)
        return f if math.isfinite(f) else None
    if isinstance(value, bool | np.bool_):
        return bool(value)
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, Mapping):
        return {str(k): clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple | np.ndarray):
        return [clean(v) for v in value]
    return value


def dumps(value: Any, *, indent: int | None = None) -> str:
    separators = (",", ":") if indent is None else (",", ": ")
    try:
        # fast path: plain finite data needs no copy (telemetry encodes hundreds per second)
        return json.dumps(value, allow_nan=False, indent=indent, separators=separators)
    except (ValueError, TypeError):
        return json.dumps(clean(value), allow_nan=False, indent=indent, separators=separators)
