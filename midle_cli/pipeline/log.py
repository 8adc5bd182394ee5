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
from collections.abc import Iterator
from pathlib import Path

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
        raise UsageError(f"cannot write the log file {failed.baseFilename} ({reason}); the run itself finished and its "
                         "artifacts are in the store; fix: free space there, or give --log-file a writable file")
