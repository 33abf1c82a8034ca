"""Plain-JSON values from numpy scalars and non-finite floats."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["to_jsonable"]


def to_jsonable(value: Any, infinity: str | None = None) -> Any:
    """A copy of ``value`` that ``json.dumps(..., allow_nan=False)`` accepts.

    NaN becomes ``None``; infinities become ``None``, or ``"inf"``/``"-inf"`` when
    ``infinity="text"`` (for output a reader should see as unbounded, not missing).
    """
    if isinstance(value, dict):
        return {str(k): to_jsonable(v, infinity) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v, infinity) for v in value]
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, (float, np.floating)):
        v = float(value)
        if math.isfinite(v):
            return v
        if math.isinf(v) and infinity == "text":
            return "inf" if v > 0 else "-inf"
        return None
    return value
