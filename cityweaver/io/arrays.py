"""Small numpy helpers shared by the readers and the geometry layers."""

from __future__ import annotations

import numpy as np


def sorted_unique(values: np.ndarray) -> np.ndarray:
    """``np.unique(values)`` of an array of integers (or finite floats): its distinct values,
    flattened and sorted.

    Why not ``np.unique``: its plain form checks for masked arrays and so imports
    ``numpy.ma`` on first use, ~25 ms of every command's start-up (issue 21).
    """
    s = np.sort(np.ravel(values))
    if s.size == 0:
        return s
    keep = np.empty(s.shape, dtype=bool)
    keep[0] = True
    np.not_equal(s[1:], s[:-1], out=keep[1:])
    return s[keep]


__all__ = ["sorted_unique"]
