"""Errors a user can cause, and the exit code each maps to.

Every error raised for bad input is a ``MidleError`` subclass whose message names the
file / row / option, what was expected, what was found and the fix. The CLI prints the
message on stderr in one or two lines and exits with ``exit_code``; nothing else maps
exceptions to exit codes.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

EXIT_OK = 0
EXIT_INTERNAL = 1
EXIT_USAGE = 2
EXIT_INVALID_INPUT = 3
EXIT_ARTIFACT = 4
EXIT_INTERRUPTED = 130
CONTROL = re.compile(r"[\x00-\x1f\x7f-\x9f\u2028\u2029]")  # characters a terminal or a log would take for a line break or a command


class MidleError(Exception):
    """Base class of every error the user can cause; ``exit_code`` is what the CLI returns."""

    exit_code: int = EXIT_INTERNAL


class UsageError(MidleError):
    """A bad flag, option, config key or config value (exit 2)."""

    exit_code = EXIT_USAGE


class InvalidInputError(MidleError):
    """Input data that cannot be used: a malformed file, NaN values, unstabilisable systems (exit 3)."""

    exit_code = EXIT_INVALID_INPUT


class DareError(InvalidInputError):
    """The Riccati equation has no certified stabilising solution for some systems (exit 3)."""

    def __init__(self, message: str, failed_indices: list[tuple[int, ...]], reasons: dict[str, int]):
        super().__init__(message)
        self.failed_indices = failed_indices
        self.reasons = reasons

    def __reduce__(self) -> tuple[type, tuple[str, list[tuple[int, ...]], dict[str, int]]]:
        """Pickle with every argument, so the error survives the trip back from a worker process."""
        return (type(self), (str(self), self.failed_indices, self.reasons))


class SimulationError(InvalidInputError):
    """A physics simulation that became unstable (NaN/Inf accelerations) for the given inputs (exit 3)."""


class RenderBackendError(UsageError):
    """Offscreen rendering was asked for on a machine without a usable GL backend (exit 2)."""


class ArtifactError(MidleError):
    """A missing, ambiguous, tampered or unreadable artifact, or a store that cannot be used (exit 4)."""

    exit_code = EXIT_ARTIFACT


class LockTimeoutError(ArtifactError):
    """Another process held the store's lock for longer than the timeout (exit 4)."""


def require(ok: bool, setting: str, rule: str, got: object, fix: str = "") -> None:
    """A UsageError ``SETTING must be RULE, got GOT; fix: FIX`` unless ``ok`` (the shape of a range check's message)."""
    if not ok:
        raise UsageError(f"{setting} must be {rule}, got {got}" + (f"; fix: {fix}" if fix else ""))


def one_of(setting: str, value: object, choices: Sequence[str], fix: str = "") -> None:
    """``require`` for a choice: ``SETTING must be one of A, B, got 'VALUE'`` unless ``value`` is in ``choices``."""
    require(value in choices, setting, f"one of {', '.join(choices)}", f"'{value}'", fix)


def install_extra(extra: str) -> str:
    """The command that adds an optional extra: the editable form for a clone (the usual install), then the package form."""
    return f"pip install -e '.[{extra}]' in the midle clone (or pip install 'midle-cli[{extra}]' where it was installed as a package)"


def escape(value: object, limit: int = 60) -> str:
    """A value from a file or the command line as a short quoted one-line text: control characters escaped, cut at ``limit``."""
    text = value if isinstance(value, str) else str(value)
    return repr(text[:limit]) + ("..." if len(text) > limit else "")


def one_line(message: str) -> str:
    """A message as one line: every line break or other control character written as its escape (a value a user gave may hold them)."""
    return CONTROL.sub(lambda m: m.group().encode("unicode_escape").decode("ascii"), message)
