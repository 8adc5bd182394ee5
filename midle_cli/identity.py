"""Which settings an artifact's id counts, and which the files that record settings hold: one mechanism, on the field.

Two kinds of setting must not enter an id: one added after artifacts were made, at the value every
older artifact implicitly had (so that their ids, and the files that record them, stay as they
were), and one the chosen variant ignores (so that a planner's id does not depend on PPO's
step count). Both are said where the setting is defined, as the condition under which it counts:

    ensemble: int = field(default=1, metadata=counts(lambda c: c.ensemble != 1))

``recorded(obj)`` is the dataclass as plain values with every field whose condition does not hold
left out (a nested settings dataclass likewise); ids hash it, and model.json and policy.json hold it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

COUNTS = "counts"


def counts(when: Callable[[Any], bool]) -> dict[str, Any]:
    """Field metadata: the setting counts (in ids and recorded settings) only where ``when(config)`` holds."""
    return {COUNTS: when}


def never(config: Any) -> bool:
    """The condition of a setting that never changes a result (how jobs are run): it never counts."""
    return False


def counted(obj: Any, name: str) -> bool:
    """Whether the field ``name`` of the dataclass ``obj`` counts at its value."""
    field = next(f for f in dataclasses.fields(obj) if f.name == name)
    when = field.metadata.get(COUNTS)
    return when is None or bool(when(obj))


def recorded(obj: Any) -> dict[str, Any]:
    """The dataclass as ``dataclasses.asdict`` gives it, without the fields that do not count (nested dataclasses likewise)."""
    plain = dataclasses.asdict(obj)
    out: dict[str, Any] = {}
    for field in dataclasses.fields(obj):
        if not counted(obj, field.name):
            continue
        value = getattr(obj, field.name)
        out[field.name] = recorded(value) if dataclasses.is_dataclass(value) and not isinstance(value, type) else plain[field.name]
    return out
