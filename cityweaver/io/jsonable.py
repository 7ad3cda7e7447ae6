"""Values made plain for JSON: what every report and output header is written through."""

from __future__ import annotations

import math
from typing import Any

import numpy as np


def jsonable(value: Any) -> Any:
    """``value`` as plain JSON data: numpy scalars become Python numbers, NaN and infinities
    ``null`` (standard JSON has neither), tuples lists, dict keys strings; any other object
    its ``str`` (a path, an enum)."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    return value if isinstance(value, str) or value is None else str(value)


__all__ = ["jsonable"]
