"""Type checks of setting values, shared by every config of the project (one definition each)."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["is_int", "is_number"]


def is_int(x) -> bool:
    """True for a Python or numpy integer (not a bool)."""
    return isinstance(x, (int, np.integer)) and not isinstance(x, bool)


def is_number(x) -> bool:
    """True for a finite Python or numpy real number (not a bool)."""
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, bool) and math.isfinite(x)
