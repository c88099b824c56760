"""The log of the long-running commands (``amadeo emulator``, ``amadeo proxy``,
``amadeo console``): a rotating file (``--log-file``), UTC timestamps, one line per
record; for the emulator and the proxy, the same records on stderr too (rich's handler
on a terminal, plain lines otherwise).

The live status stays on stderr's last line or the screen; the log keeps what
happened: the start with its settings, a status line every ``STATUS_EVERY_S``
(emulator, proxy), the console's alarms as they come and go, failures, the end.
"""

from __future__ import annotations

import logging
import logging.handlers
import re
import time
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from rich.console import Console

LOGGER = "amadeo"
logging.getLogger(LOGGER).addHandler(logging.NullHandler())  # silent until a log is opened
MAX_BYTES = 10 * 1024 * 1024
"""A log file rotates at this size, keeping ``BACKUPS`` older files (``FILE.1`` ...)."""
BACKUPS = 5
STATUS_EVERY_S = 60.0
"""How often a long-running command logs its status line, s."""


class _UTCFormatter(logging.Formatter):
    converter = time.gmtime

    def formatTime(self, record: logging.LogRecord, datefmt: str | None = None) -> str:  # noqa: N802
        stamp = time.strftime("%Y-%m-%dT%H:%M:%S", self.converter(record.created))
        return f"{stamp}.{int(record.msecs):03d}Z"


def open_log(
    path: Path | None,
    max_bytes: int = MAX_BYTES,
    backups: int = BACKUPS,
    stream: Console | None = None,
) -> logging.Logger:
    """The ``amadeo`` logger, writing to ``path`` (rotating at ``max_bytes``, keeping
    ``backups`` old files) and to ``stream`` (rich's handler if it is a terminal, the
    bare messages otherwise); with neither, nowhere. A file that cannot be opened is an
    OSError (a one-line error at the command line)."""
    logger = logging.getLogger(LOGGER)
    logger.setLevel(logging.INFO)
    logger.propagate = False
    for handler in list(logger.handlers):
        logger.removeHandler(handler)
        handler.close()
    if stream is not None:
        logger.addHandler(_stream_handler(stream))
    if path is None:
        if stream is None:
            logger.addHandler(logging.NullHandler())
        return logger
    try:
        handler = logging.handlers.RotatingFileHandler(
            path, maxBytes=max_bytes, backupCount=backups, encoding="utf-8"
        )
    except OSError as exc:
        raise OSError(f"cannot open the log file {path}: {exc.strerror or exc}") from None
    handler.setFormatter(_UTCFormatter("%(asctime)s %(levelname)s %(message)s"))
    logger.addHandler(handler)
    return logger


def _stream_handler(stream: Console) -> logging.Handler:
    if stream.is_terminal:
        from rich.logging import RichHandler

        return RichHandler(
            console=stream, show_path=False, markup=False, log_time_format="%H:%M:%S"
        )
    handler = logging.StreamHandler(stream.file)
    handler.setFormatter(_BareFormatter())
    return handler


class _BareFormatter(logging.Formatter):
    """The message alone; a warning or an error says so first (``warning: ...``)."""

    def format(self, record: logging.LogRecord) -> str:
        message = record.getMessage()
        if record.levelno >= logging.WARNING:
            return f"{record.levelname.lower()}: {message}"
        return message


_KIND = re.compile(r"[A-Z][A-Z ]*[A-Z]")


def alarm_kind(alarm: str) -> str:
    """An alarm's kind, its leading capitals (``LINK LOST``, ``SESSION NOT ANSWERING``):
    the rest of its text may change while it lasts (seconds, counts)."""
    m = _KIND.match(alarm)
    return m.group(0) if m else alarm


def log_alarms(log: logging.Logger, shown: set[str], alarms: tuple[str, ...]) -> set[str]:
    """Log the alarms that came up since ``shown`` (their kinds) as warnings, with their
    text, and those that went as cleared; returns the kinds shown now."""
    now = {alarm_kind(a): a for a in alarms}
    for kind, text in now.items():
        if kind not in shown:
            log.warning("alarm: %s", text)
    for kind in sorted(shown - now.keys()):
        log.info("alarm cleared: %s", kind)
    return set(now)
