"""Time values of any unit to seconds since the episode's first sample, without losing precision.

Units: ``s``, ``ms``, ``us``, ``ns`` (durations) and ``epoch_s``, ``epoch_ms``, ``epoch_us``,
``epoch_ns`` (absolute times since 1970, read as the durations are), and
``iso8601`` strings (naive times are UTC). Integer times are shifted by their first value in
exact integer arithmetic before they become floats, so epoch nanoseconds keep their precision.
"""

from __future__ import annotations

from contextlib import suppress
from datetime import datetime, timezone
from typing import Any

import numpy as np

FACTOR = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}


def base_unit(unit: str) -> str:
    """The duration unit of a time unit (epoch_ms -> ms; iso8601 -> ns)."""
    if unit == "iso8601":
        return "ns"
    return unit.removeprefix("epoch_")


def _iso_ns(text: str) -> int:
    stamp = datetime.fromisoformat(text.strip().replace("Z", "+00:00"))
    if stamp.tzinfo is None:
        stamp = stamp.replace(tzinfo=timezone.utc)
    delta = stamp - datetime(1970, 1, 1, tzinfo=timezone.utc)
    return (delta.days * 86_400 + delta.seconds) * 1_000_000_000 + delta.microseconds * 1000


def _number(cell: Any, unit: str) -> int | float | None:
    if cell is None or isinstance(cell, bool):
        return None
    if unit == "iso8601":
        try:
            return _iso_ns(str(cell))
        except (ValueError, TypeError, OverflowError):
            return None
    if isinstance(cell, (int, np.integer)):
        return int(cell)
    text = str(cell).strip()
    with suppress(ValueError):
        return int(text)
    try:
        value = float(text)
    except (ValueError, OverflowError):
        return None
    return value if np.isfinite(value) else None


def relative_seconds(cells: list[Any] | np.ndarray, unit: str, origin: int | float | None = None) -> tuple[np.ndarray, int | float | None]:
    """Seconds since ``origin`` (default: the smallest valid value) and that origin; NaN where unreadable."""
    if isinstance(cells, np.ndarray) and cells.dtype.kind in "fiu" and unit != "iso8601":
        return _relative_array(cells, unit, origin)
    numbers = [_number(c, unit) for c in cells]
    valid = [v for v in numbers if v is not None]
    if origin is None:
        origin = min(valid) if valid else None
    factor = FACTOR[base_unit(unit)]
    out = np.full(len(numbers), np.nan)
    if origin is not None:
        for i, v in enumerate(numbers):
            if v is not None:
                with suppress(OverflowError):  # an integer time further from the origin than a float reaches: unreadable
                    out[i] = float(v - origin) * factor
    return out, origin


def _relative_array(values: np.ndarray, unit: str, origin: int | float | None) -> tuple[np.ndarray, int | float | None]:
    factor = FACTOR[base_unit(unit)]
    if values.dtype.kind in "iu":
        if origin is None:
            origin = int(values.min()) if len(values) else None
        return ((values.astype(np.int64) - int(origin or 0)).astype(np.float64) * factor), origin
    floats = values.astype(np.float64)
    finite = np.isfinite(floats)
    if origin is None:
        origin = float(floats[finite].min()) if finite.any() else None
    out = np.where(finite, (floats - (origin or 0.0)) * factor, np.nan)
    return out, origin
