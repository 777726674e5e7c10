"""Argument checks shared by the environments' constructors (one-line errors naming the
argument)."""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["int_arg"]


def int_arg(name: str, value: Any, low: int, high: int = 2**32 - 1) -> int:
    """``value`` as an ``int`` in ``[low, high]``: ``TypeError`` for a non-integer (``bool``
    included), ``ValueError`` outside the range, each naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name} must be an int, got {type(value).__name__}")
    if value < low:
        raise ValueError(f"{name} must be >= {low}, got {value}")
    if value > high:
        raise ValueError(f"{name} must be <= {high}, got {value}")
    return int(value)
