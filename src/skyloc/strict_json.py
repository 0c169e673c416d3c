"""JSON that strict parsers read: NaN and infinities as null, NumPy scalars and arrays as plain values.

Python's own reader accepts `NaN`, so writing it goes unnoticed until another program reads the file; every JSON
a command writes goes through `dumps`, which refuses what is still not JSON (`allow_nan=False`).
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np


def clean(value: Any) -> Any:
    """The value with NaN/inf as None, NumPy scalars and arrays as Python ones, tuples as lists."""
    if isinstance(value, dict):
        return {k: clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [clean(v) for v in value]
    if isinstance(value, np.ndarray):
        return clean(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (np.floating, float)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


def dumps(value: Any, indent: int | None = 1) -> str:
    return json.dumps(clean(value), indent=indent, allow_nan=False)
