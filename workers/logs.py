"""Structured worker logs: one line per event, human-readable or JSON (``--log-json``).

Every event is logged through :func:`emit` as ``logger.log(level, event, extra={"fields": {...}})``.
The JSON form, one object per line, is what the test harness parses to build its ledger of trials the
server acknowledged::

    {"ts": 1718000000.123, "level": "INFO", "event": "trial_posted", "worker": "pc-3/1", "claim_id": 4, ...}
"""

from __future__ import annotations

import json
import logging
import sys
import time
from typing import Any, Protocol

LOGGER_NAME = "fabloop.worker"


class TextSink(Protocol):
    """Where log lines go: a text stream, or anything with ``write`` and ``flush``."""

    def write(self, text: str, /) -> object: ...

    def flush(self) -> object: ...


log = logging.getLogger(LOGGER_NAME)


def emit(level: int, event: str, **fields: Any) -> None:
    """Log one event with its fields (never pass secrets)."""
    log.log(level, event, extra={"fields": fields})


class JsonFormatter(logging.Formatter):
    """``{"ts", "level", "event", **fields}`` on one line; exceptions go in ``"exc"``."""

    def format(self, record: logging.LogRecord) -> str:
        """Render ``record`` as one JSON line."""
        out: dict[str, Any] = {
            "ts": round(record.created, 6),
            "level": record.levelname,
            "event": record.getMessage(),
        }
        fields = getattr(record, "fields", None)
        if isinstance(fields, dict):
            for key, value in fields.items():
                out.setdefault(key, value)
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return json.dumps(out, default=str)


class TextFormatter(logging.Formatter):
    """``HH:MM:SS LEVEL event key=value ...`` on one line."""

    def format(self, record: logging.LogRecord) -> str:
        """Render ``record`` as one human-readable line."""
        stamp = time.strftime("%H:%M:%S", time.localtime(record.created)) + f".{int(record.msecs):03d}"
        parts = [stamp, f"{record.levelname:<7}", record.getMessage()]
        fields = getattr(record, "fields", None)
        if isinstance(fields, dict):
            parts.extend(f"{k}={v}" for k, v in fields.items())
        line = " ".join(parts)
        if record.exc_info:
            line += "\n" + self.formatException(record.exc_info)
        return line


def configure_logging(
    *, json_lines: bool, level: str = "INFO", stream: TextSink | None = None
) -> logging.Handler:
    """Send the worker's events to ``stream`` (stderr by default), replacing earlier handlers.

    Returns:
        The installed handler.
    """
    handler = logging.StreamHandler(stream or sys.stderr)
    handler.setFormatter(JsonFormatter() if json_lines else TextFormatter())
    for old in list(log.handlers):
        log.removeHandler(old)
    log.addHandler(handler)
    log.setLevel(level)
    log.propagate = False
    return handler
