"""The pipeline's log: stage by stage, with timestamps; to stderr on a terminal, else to a file (cron).

Off a terminal (cron, CI, ``> out.txt``) the lines are appended to ``<store>/logs/pipeline.log``,
or to ``--log-file FILE``, as ``2026-01-31T04:00:02Z pid 4242 INFO chain lander: fit ran ...``
(UTC). Errors also reach stderr through the CLI's one-line error, which is what cron mails.
"""

from __future__ import annotations

import contextlib
import logging
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

from midle_cli.artifacts.store import unwritable
from midle_cli.errors import UsageError

LOG_FILE = Path("logs") / "pipeline.log"
FILE_FORMAT = "%(asctime)s pid %(process)d %(levelname)s %(message)s"


class _LogFile(logging.FileHandler):
    """A log file that remembers a failed write (a full disk) instead of printing a traceback per line."""

    failure: OSError | None = None

    def handleError(self, record: logging.LogRecord) -> None:  # noqa: N802 - logging's name
        """Keep the first write error; the run reports it once, at its end."""
        exc = sys.exc_info()[1]
        if self.failure is None and isinstance(exc, OSError):
            self.failure = exc


class LogFileError(UsageError):
    """The log file took no more lines (a full disk) while the run went on (exit 2)."""


def log_path(root: Path, log_file: Path | None) -> Path:
    """Where the log goes off a terminal: --log-file, else <store>/logs/pipeline.log."""
    return log_file if log_file is not None else root / LOG_FILE


@contextlib.contextmanager
def open_log(root: Path, log_file: Path | None, terminal: bool | None = None) -> Iterator[logging.Logger]:
    """A logger for one pipeline run: stderr on a terminal, the log file otherwise (and always when --log-file is given)."""
    terminal = sys.stderr.isatty() if terminal is None else terminal
    logger = logging.getLogger(f"midle.pipeline.{uuid.uuid4().hex[:8]}")
    logger.setLevel(logging.INFO)
    logger.propagate = False
    handlers: list[logging.Handler] = []
    if terminal:
        screen = logging.StreamHandler(sys.stderr)
        screen.setFormatter(logging.Formatter("%(asctime)s %(message)s", "%H:%M:%S"))
        screen.addFilter(lambda record: record.levelno < logging.ERROR)  # errors reach the terminal as the CLI's one line
        handlers.append(screen)
    if log_file is not None or not terminal:
        path = log_path(root, log_file)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            file = _LogFile(path, mode="a", encoding="utf-8")
        except OSError as exc:
            if log_file is None:  # the default log is the store's own: a store that cannot be written (exit 4)
                raise unwritable(root, exc) from None
            raise UsageError(f"cannot write the log file {path} ({exc.strerror}); fix: give --log-file a writable file") from None
        stamp = logging.Formatter(FILE_FORMAT, "%Y-%m-%dT%H:%M:%SZ")
        stamp.converter = time.gmtime
        file.setFormatter(stamp)
        handlers.append(file)
    for handler in handlers:
        logger.addHandler(handler)
    try:
        yield logger
    finally:
        for handler in handlers:
            logger.removeHandler(handler)
            with contextlib.suppress(OSError):
                handler.close()
        logging.Logger.manager.loggerDict.pop(logger.name, None)
    failed = next((h for h in handlers if isinstance(h, _LogFile) and h.failure is not None), None)
    if failed is not None:
        reason = failed.failure.strerror if failed.failure and failed.failure.strerror else failed.failure
        raise LogFileError(f"cannot write the log file {failed.baseFilename} ({reason}); the run itself finished and its "
                           "artifacts are in the store; fix: free space there, or give --log-file a writable file")


def _duration(seconds: float) -> str:
    """12s, 3m05s, 1h02m: short enough for a progress line."""
    s = int(round(seconds))
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s // 3600}h{s % 3600 // 60:02d}m"


class ProgressLines:
    """A stage's progress as one line per milestone (an epoch, a PPO update): what it reached, elapsed time and ETA.

    Calls without ``info`` only move a bar and write nothing, so a line marks real work done, not every step.
    """

    def __init__(self, label: str, write: Callable[[str], None], clock: Callable[[], float] = time.monotonic) -> None:
        self.label, self.write, self.clock = label, write, clock
        self.start = clock()

    def __call__(self, done: int, total: int | None, info: str = "") -> None:
        """Write ``label: info (done/total, elapsed, ETA)`` when ``info`` is given."""
        if not info:
            return
        elapsed = self.clock() - self.start
        if total and done > 0:
            eta = _duration(elapsed * max(total - done, 0) / done)
            where = f"{done}/{total}, elapsed {_duration(elapsed)}, ETA {eta}"
        else:
            where = f"{done}/{total or '?'}, elapsed {_duration(elapsed)}"
        self.write(f"{self.label}: {info} ({where})")
